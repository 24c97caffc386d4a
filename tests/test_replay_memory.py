"""What the replay does to hold less memory gives the same results: telemetry held as columns
(logs.flight_log.SampleColumns) rebuilds equal samples of the same field types, gtsam is imported
only with the smoother, the tlog reader lets pymavlink's last connection go, and all-valid map
tiles share one read-only validity mask per pyramid level without changing a ground crop."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from fusion.types import AirDataSample, AttitudeSample, GpsSample
from logs import mcap_io as ch
from logs.flight_log import SampleColumns, compact_log, read_flight_log
from tests.conftest import REPO_ROOT, shared_path
from vision.maps import GeoMap
from vision.maps.base import MapTile


def _gps(k: int) -> GpsSample:
    return GpsSample(0.2 * k, 60.0 + 1e-7 * k, 22.0 - 1e-7 * k, 30.5 + k, 3 if k % 7 else 2,
                     None if k % 3 else 1.5 + 0.01 * k, 0.9, -0.0 if k == 4 else 12.25 - k,
                     None, None if k % 5 == 0 else k % 13)


def test_columns_rebuild_equal_samples_with_the_same_field_types() -> None:
    samples = [_gps(k) for k in range(2500)]  # more than two iteration blocks
    cols = SampleColumns(samples)
    assert len(cols) == 2500 and cols == tuple(samples) and tuple(samples) == cols
    for a, b in zip(cols, samples, strict=True):
        assert a == b
        assert [type(getattr(a, f)) for f in a.__slots__] == \
            [type(getattr(b, f)) for f in b.__slots__]
        assert ch.json_bytes(ch.sample_record(a)) == ch.json_bytes(ch.sample_record(b))
    assert cols[4].vel_n_mps == 0.0 and np.signbit(cols[4].vel_n_mps)  # -0.0 kept
    assert cols[-1] == samples[-1] and cols[1023:1026] == tuple(samples[1023:1026])
    with pytest.raises(IndexError):
        cols[2500]
    assert cols != tuple(samples[:-1]) and cols != tuple(samples[:-1]) + (_gps(1),)


def test_columns_keep_values_that_are_not_plain_floats_or_ints_as_they_are() -> None:
    odd = [AttitudeSample(1.0, 0.1, 0.2, 0.3), AttitudeSample(2.0, 0.1, 0.2, 3)]  # an int yaw
    odd.append(AttitudeSample(3.0, np.float64(0.5), 0.0, 0.0, 2**70))  # numpy scalar, huge int
    cols = SampleColumns(odd)
    assert list(cols) == odd
    assert type(cols[1].yaw_rad) is int and type(cols[0].yaw_rad) is float
    assert type(cols[2].roll_rad) is np.float64 and cols[2].rollspeed_rps == 2**70
    assert len(SampleColumns([])) == 0 and list(SampleColumns([])) == []
    with pytest.raises(TypeError, match="one class"):
        SampleColumns([AttitudeSample(1.0, 0.0, 0.0, 0.0), AirDataSample(1.0, 10.0, 5.0)])


@pytest.mark.parametrize("parts", [("flights", "alfa_carbonz_2018-07-18_engine_failure.tlog"),
                                   ("tlogs", "arduplane_sitl_uavlogviewer.tlog"),
                                   ("dataflash", "arduplane_ground_pyflightcoach_0004.bin")])
def test_a_real_log_compacts_to_the_same_samples(parts: tuple[str, str]) -> None:
    log = read_flight_log(shared_path(*parts))
    compact = compact_log(log)
    for got, want in ((compact.attitude, log.attitude), (compact.air_data, log.air_data),
                      (compact.gps, log.gps)):
        assert len(got) == len(want) and list(got) == list(want)
        assert [ch.json_bytes(ch.sample_record(s)) for s in got] == \
            [ch.json_bytes(ch.sample_record(s)) for s in want]
    assert compact.report is log.report and len(compact.attitude) > 100


def test_the_replay_imports_gtsam_only_for_the_smoother() -> None:
    code = ("import sys, logs.replay, logs.replay_run, logs.bench_replay; "
            "assert 'gtsam' not in sys.modules, 'gtsam imported'; "
            "from fusion.smoother import FixedLagSmootherNavigator; "
            "assert 'gtsam' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO_ROOT)


def test_the_tlog_reader_lets_pymavlinks_last_connection_go() -> None:
    from pymavlink import mavutil

    read_flight_log(shared_path("flights", "alfa_carbonz_2018-07-18_engine_failure.tlog"))
    assert mavutil.mavfile_global is None


def _tile(name: str, image: np.ndarray, corners: list[list[float]],
          valid: np.ndarray | None) -> MapTile:
    return MapTile(name, np.array(corners), image.shape[1], image.shape[0], image, valid)


def test_all_valid_tiles_share_read_only_masks_and_crop_as_with_an_explicit_mask() -> None:
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (301, 257, 3), dtype=np.uint8) for _ in range(2)]
    corners = [[[60.001, 22.0], [60.001, 22.002], [60.0, 22.002], [60.0, 22.0]],
               [[60.001, 22.002], [60.001, 22.004], [60.0, 22.004], [60.0, 22.002]]]
    shared = GeoMap("m", [_tile(f"t{k}", images[k], corners[k], None) for k in range(2)])
    explicit = GeoMap("m", [_tile(f"t{k}", images[k], corners[k], np.ones((301, 257), bool))
                            for k in range(2)])
    n0, n1, e0, e1 = shared.bounds_ne
    for gsd in (0.2, 0.9, 3.1, 7.0):  # pyramid levels 0 to 4 (0.43 m tiles)
        a = shared.ground_crop(n0 - 5, n1 + 5, e0 - 5, e1 + 5, gsd)
        b = explicit.ground_crop(n0 - 5, n1 + 5, e0 - 5, e1 + 5, gsd)
        assert np.array_equal(a.image, b.image) and np.array_equal(a.valid, b.valid)
    t0, t1 = shared.tiles
    for k in range(len(t0._pyramid)):
        m0, m1, mx = t0.level(k)[1], t1.level(k)[1], explicit.tiles[0].level(k)[1]
        assert m0 is m1 and not m0.flags.writeable and np.array_equal(m0, mx)
