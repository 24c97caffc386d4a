"""``fbnav locate``: JSON fields, exit codes 0 (fix) / 3 (no fix) / 2 (bad input)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion.rotations import nav_R_body_from_euler
from logs.cli import main
from vision.camera import CameraModel
from vision.maps import load_map
from vision.simcam import CameraSource, SimulatedCamera

MAP = "builtin:procedural?size_m=700x700&gsd_m=0.5&seed=3"
TRUE_NE = (20.0, -30.0)
ATT_DEG = (5.0, 2.0, 60.0)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("locate")
    geo_map = load_map(MAP)
    camera = CameraModel.default()
    (d / "camera.toml").write_text(camera.to_toml())
    source = CameraSource.build(geo_map, "perturbed", seed=1, area_ne=(-300, 300, -300, 300))
    R = nav_R_body_from_euler(*(math.radians(a) for a in ATT_DEG))
    image, _ = SimulatedCamera(camera, source).render(R, TRUE_NE, 90.0, np.random.default_rng(0))
    cv2.imwrite(str(d / "frame.png"), image)
    cv2.imwrite(str(d / "grey.png"), np.full_like(image, 128))
    lat, lon = geo_map.latlon_from_ne(np.array([TRUE_NE[0] + 12.0, TRUE_NE[1] - 9.0]))
    return {"dir": str(d), "prior": f"{lat:.8f},{lon:.8f},20", "truth": json.dumps(TRUE_NE)}


def _args(scene: dict[str, str], image: str, *extra: str) -> list[str]:
    return ["locate", "--map", MAP, "--image", str(Path(scene["dir"]) / image),
            "--camera", str(Path(scene["dir"]) / "camera.toml"),
            "--attitude", ",".join(str(a) for a in ATT_DEG), "--agl", "90",
            "--prior", scene["prior"], *extra]


def test_fix_prints_json_with_stated_covariance_order(scene, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(_args(scene, "frame.png", "--json")) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("lat_deg", "lon_deg", "north_m", "east_m", "yaw_deg", "covariance", "eph_m",
                "inliers", "inlier_ratio", "reprojection_rms_px", "time_ms", "status", "reason"):
        assert key in out, key
    assert out["status"] == "fix" and out["reason"] is None
    assert "north_m, east_m, yaw_rad" in out["covariance_order"]
    cov = np.array(out["covariance"])
    err = np.array([out["north_m"] - TRUE_NE[0], out["east_m"] - TRUE_NE[1]])
    # the fix is not pulled to the prior (12 m, 9 m off) and truth is inside its 99.9 % ellipse
    assert float(err @ np.linalg.solve(cov[:2, :2], err)) < 13.8
    assert np.hypot(*err) < 3.0


def test_featureless_image_is_no_fix_exit_3(scene, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(_args(scene, "grey.png", "--json")) == 3
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "no_fix" and out["reason"] == "featureless"


@pytest.mark.parametrize(
    ("change", "needle"),
    [(("--attitude", "1,2"), "--attitude expects 3"), (("--agl", "-3"), "--agl"),
     (("--prior", "60.6"), "--prior expects 2 or 3"), (("--image", "/nonexistent.png"), "not found")],
)
def test_bad_input_is_exit_2(scene, capsys, change, needle) -> None:  # type: ignore[no-untyped-def]
    argv = _args(scene, "frame.png")
    argv[argv.index(change[0]) + 1] = change[1]
    assert main(argv) == 2
    assert needle in capsys.readouterr().err
