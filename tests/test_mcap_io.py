"""MCAP recording: round trip, Foxglove schemas, ENU covariance, determinism, crash recovery."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from fusion.errors import InputError
from fusion.types import AttitudeSample, GpsSample
from logs import mcap_io as ch

COV_NE = np.array([[4.0, 1.5], [1.5, 9.0]])  # north var 4, east var 9, NE 1.5


def _write_run(path: Path, n: int = 50, flush_interval_s: float = 1.0,
               chunk_size: int = ch.DEFAULT_CHUNK_SIZE) -> None:
    with ch.McapRecorder(path, chunk_size=chunk_size, flush_interval_s=flush_interval_s,
                         json_schemas=ch.JSON_SCHEMAS, topic_schema=ch.TOPIC_SCHEMAS) as rec:
        rec.add_metadata("frame", {"origin_lat_deg": "60.0", "note": {"a": 1}})
        for k in range(n):
            t = 10.0 + 0.1 * k
            rec.write_json(ch.ATTITUDE, ch.sample_record(
                AttitudeSample(t, 0.1, -0.05, 1.0 + 0.01 * k, rollspeed_rps=None)), t)
            rec.write_proto(ch.NAV_FIX, ch.location_fix(t, "fbnav", 60.0 + 1e-6 * k, 22.0, 100.0,
                                                        COV_NE, 4.0), t, t + 0.05)
            if k % 10 == 0:
                rec.write_proto(ch.IMAGE, ch.compressed_image(t, b"\xff\xd8fakejpeg" + bytes([k % 256])), t)


def test_round_trip_with_foxglove_schemas_and_enu_covariance(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_run(path)
    with path.open("rb") as fh:  # an ordinary reader accepts the file and sees the schemas
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        topics = {c.topic: c.message_encoding for c in summary.channels.values()}
        assert summary.statistics is not None and summary.statistics.message_count == 105
    assert schemas["foxglove.LocationFix"] == "protobuf"
    assert schemas["foxglove.CompressedImage"] == "protobuf"
    assert schemas["fbnav.Attitude"] == "jsonschema"
    assert topics == {ch.ATTITUDE: "json", ch.NAV_FIX: "protobuf", ch.IMAGE: "protobuf"}
    assert ch.topic_counts(path) == {ch.ATTITUDE: 50, ch.NAV_FIX: 50, ch.IMAGE: 5}
    msgs = list(ch.read_messages(path, [ch.NAV_FIX]))
    fix = msgs[3].decode()
    assert msgs[3].log_time_ns == 10_300_000_000 and msgs[3].publish_time_ns == 10_350_000_000
    assert fix.position_covariance_type == fix.PositionCovarianceType.KNOWN
    assert fix.timestamp.seconds == 10 and fix.timestamp.nanos == 300_000_000
    C = np.array(fix.position_covariance).reshape(3, 3)
    # ENU: east first (var 9), north second (var 4), up last; the cross term is symmetric
    np.testing.assert_allclose(C, [[9.0, 1.5, 0.0], [1.5, 4.0, 0.0], [0.0, 0.0, 4.0]])
    att = next(iter(ch.read_messages(path, [ch.ATTITUDE]))).decode()
    assert att["rollspeed_rps"] is None and att["yaw_deg"] == pytest.approx(math.degrees(1.0))
    img = next(iter(ch.read_messages(path, [ch.IMAGE]))).decode()
    assert img.format == "jpeg" and img.data.startswith(b"\xff\xd8")
    meta = ch.read_metadata(path)
    assert meta["frame"] == {"origin_lat_deg": "60.0", "note": '{"a": 1}'}


def test_json_is_deterministic_and_never_nan() -> None:
    a = ch.json_bytes({"b": float("nan"), "a": (1, np.float64(2.5)), "c": np.array([np.inf])})
    assert a == b'{"a":[1,2.5],"b":null,"c":[null]}'
    g = GpsSample(1.0, 60.0, 22.0, 50.0, fix_type=3, h_acc_m=None, hdop=0.9)
    assert ch.json_bytes(ch.sample_record(g, used=True)) == ch.json_bytes(
        ch.sample_record(g, used=True))
    # the direct path (plain values) and the cleaning path (numpy / NaN) give the same bytes
    rng = np.random.default_rng(4)
    for _ in range(50):
        values = rng.normal(size=4) * 10.0 ** rng.integers(-8, 8, size=4)
        plain = {"x": [float(v) for v in values], "ok": True, "n": None, "k": 3, "s": "é"}
        numpyish = {"x": values, "ok": np.bool_(True), "n": None, "k": np.int64(3), "s": "é"}
        assert ch.json_bytes(plain) == ch.json_bytes(numpyish) == json.dumps(
            plain, sort_keys=True, separators=(",", ":")).encode()


def test_the_fast_message_path_writes_the_same_file_as_the_mcap_library(tmp_path: Path) -> None:
    """McapRecorder appends messages itself (``fast_message_adder``); the file must be the one
    ``mcap``'s own ``Writer.add_message`` writes: same chunks, indexes, statistics, bytes."""
    rng = np.random.default_rng(7)
    plan = []  # (topic, t_s, size, flush after) in arrival order, times not monotonic
    for k in range(3000):
        topic = (ch.ATTITUDE, ch.GPS, ch.TIMING, ch.IMAGE)[int(rng.integers(4))]
        t = max(0.0, 0.01 * k + float(rng.normal(0.0, 0.05)))
        size = int(rng.integers(20_000, 90_000)) if topic == ch.IMAGE else int(rng.integers(1, 9))
        plan.append((topic, t, size, rng.random() < 0.01))
    files = []
    for fast in (True, False):
        path = tmp_path / f"{'fast' if fast else 'library'}.mcap"
        rec = ch.fbnav_recorder(path, flush_interval_s=math.inf, chunk_size=64 * 1024)
        assert (rec._add_message is not rec._writer.add_message) is True  # the fast path is on
        if not fast:
            rec._add_message = rec._writer.add_message
        data_rng = np.random.default_rng(8)
        for topic, t, size, flush in plan:
            if topic == ch.IMAGE:
                jpeg = data_rng.integers(0, 256, size, dtype=np.uint8).tobytes()
                rec.write_proto(topic, ch.compressed_image(t, jpeg), t, t + 0.2, sequence=size)
            else:
                rec.write_json(topic, {"t_s": t, "x": list(range(size))}, t)
            if flush:
                rec.flush()
        rec.finish()
        files.append(path.read_bytes())
    assert files[0] == files[1]
    assert ch.scan_mcap(tmp_path / "fast.mcap").messages == len(plan)


def test_negative_or_nan_log_time_is_an_error(tmp_path: Path) -> None:
    with ch.fbnav_recorder(tmp_path / "x.mcap") as rec:
        with pytest.raises(InputError, match="log time"):
            rec.write_json(ch.TIMING, {"kind": "run"}, -0.1)
        with pytest.raises(InputError, match="log time"):
            rec.write_json(ch.TIMING, {"kind": "run"}, float("nan"))
        with pytest.raises(InputError, match="no schema"):
            rec.write_json("/unknown", {}, 1.0)


def test_flush_interval_puts_messages_on_disk_before_finish(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    rec = ch.fbnav_recorder(path, flush_interval_s=0.0)  # flush after every message
    for k in range(20):
        rec.write_json(ch.TIMING, {"kind": "frame", "t_s": k}, float(k))
    assert not ch.is_complete(path)
    report = ch.scan_mcap(path)  # what a killed process would leave
    assert report.messages == 20 and not report.complete
    rec.finish()
    assert ch.is_complete(path)


def test_without_flushing_a_chunk_stays_in_memory(tmp_path: Path) -> None:
    """The reason for the flush interval: the writer alone keeps the whole chunk in memory."""
    path = tmp_path / "held.mcap"
    rec = ch.fbnav_recorder(path, flush_interval_s=math.inf)
    for k in range(20):
        rec.write_json(ch.TIMING, {"kind": "frame", "t_s": k}, float(k))
    report = ch.scan_mcap(path)
    assert report.messages == 0
    rec.flush()
    report = ch.scan_mcap(path)
    assert report.messages == 20
    rec.finish()


@pytest.mark.parametrize("keep_fraction", [0.35, 0.7, 0.99])
def test_recover_salvages_every_complete_chunk_of_a_truncated_file(
        tmp_path: Path, keep_fraction: float) -> None:
    full = tmp_path / "full.mcap"
    _write_run(full, n=300, chunk_size=2048)  # many small chunks
    data = full.read_bytes()
    footer = len(data) - 8 - 29  # footer record: opcode, length, summary_start, offsets, crc
    summary_start = struct.unpack("<Q", data[footer + 9:footer + 17])[0]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(summary_start * keep_fraction)])  # inside the data section
    assert not ch.is_complete(cut)
    with pytest.raises(InputError, match="incomplete"):
        list(ch.read_messages(cut))
    out = tmp_path / "recovered.mcap"
    report = ch.recover_mcap(cut, out)
    assert not report.complete and report.trailing_bytes > 0 and report.bad_chunks == 0
    assert ch.is_complete(out)
    original = [(m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, m.data)
                for m in ch.read_messages(full)]
    recovered = [(m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, m.data)
                 for m in ch.read_messages(out)]
    assert report.messages == len(recovered) > 0
    assert recovered == original[: len(recovered)]  # a prefix, in order, bit for bit
    # everything in chunks that ended before the cut is back: the loss is less than 2 chunks
    per_msg = summary_start / len(original)  # bytes per message in the data section (compressed)
    lost_budget = (1.0 - keep_fraction) * summary_start / per_msg + 2048 / per_msg
    assert len(original) - len(recovered) <= lost_budget + 1
    assert ch.read_metadata(out)["frame"]["origin_lat_deg"] == "60.0"
    # read-time recovery gives the same messages without rewriting
    assert len(list(ch.read_messages(cut, allow_truncated=True))) == len(recovered)


def test_a_damaged_chunk_is_skipped_and_the_rest_recovered(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    _write_run(full, n=300, chunk_size=2048)
    data = bytearray(full.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = ch.recover_mcap(bad, tmp_path / "ok.mcap")
    total = sum(ch.topic_counts(full).values())
    assert report.bad_chunks >= 1
    assert 0.7 * total < report.messages < total


def test_recover_errors(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    with pytest.raises(InputError, match="not an MCAP"):
        ch.recover_mcap(junk, tmp_path / "o.mcap")
    with pytest.raises(InputError, match="must differ"):
        ch.recover_mcap(junk, junk)
    with pytest.raises(InputError, match="not found"):
        list(ch.read_messages(tmp_path / "missing.mcap"))
