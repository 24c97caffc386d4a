"""The ``fbnav`` command line: exit codes, one-line errors, and the demo on a tiny scenario."""

from __future__ import annotations

from pathlib import Path

import pytest

from fusion.config import FbnavConfig, config_from_toml
from logs.cli import main


def test_config_show_prints_parseable_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "show"]) == 0
    assert config_from_toml(capsys.readouterr().out) == FbnavConfig()


def test_config_show_with_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "run.toml"
    cfg.write_text("[filter]\ngate_sigma = 4.0\n")
    assert main(["config", "show", "--config", str(cfg)]) == 0
    assert "gate_sigma = 4.0" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["config", "show", "--config", "/nonexistent/run.toml"], "cannot read config"),
        (["simulate", "--out", "x"], "needs --scenario, --flight TLOG or --pattern"),
        (["simulate", "--out", "x", "--pattern", "orbit", "--wind", "3"], "--wind expects two numbers"),
        (["simulate", "--out", "x", "--pattern", "orbit", "--agl", "-5"], "agl_m"),
        (["simulate", "--out", "x", "--scenario", "/nonexistent.toml"], "cannot read scenario"),
        (["simulate", "--out", "x", "--flight", "/nonexistent.tlog"], "nonexistent.tlog"),
        (["simulate", "--out", "x", "--pattern", "orbit", "--map", "/nonexistent/map.csv"], "map.csv"),
        (["scenario", "check", "no_such_scenario"], "unknown scenario"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("fbnav: error:")]
    assert len(errors) == 1 and needle in errors[0], err


def test_scenario_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenario", "list"]) == 0
    out = capsys.readouterr().out
    assert "alfa_turku_perturbed" in out and "lawnmower_turku_hard" in out


def test_demo_runs_on_a_tiny_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    code = main(["demo", "--out", str(out), "--duration", "4", "--quiet",
                 "--map", "builtin:procedural?size_m=700x700&gsd_m=0.5"])
    assert code == 0
    text = capsys.readouterr().out
    assert "frames with >= 80 % of the footprint on valid imagery" in text
    assert (out / "video.mp4").stat().st_size > 0
    assert (out / "frame_vs_reference.png").stat().st_size > 0
