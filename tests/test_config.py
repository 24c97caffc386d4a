"""The configuration schema: defaults documented, round trip, one-line errors."""

from __future__ import annotations

import dataclasses
import math

import pytest

from fusion.config import FbnavConfig, config_from_toml, config_to_toml, override
from fusion.errors import ConfigError


def test_every_field_is_documented() -> None:
    cfg = FbnavConfig()
    for section in dataclasses.fields(cfg):
        value = getattr(cfg, section.name)
        fields = dataclasses.fields(value) if dataclasses.is_dataclass(value) else [section]
        for f in fields:
            assert f.metadata.get("doc"), f"{section.name}.{f.name} has no doc"


def test_toml_round_trip_including_inf() -> None:
    cfg = override(FbnavConfig(), "filter.gate_sigma", 4.0)
    text = config_to_toml(cfg)
    assert "gps_denied_from_s = inf" in text
    back = config_from_toml(text)
    assert back == cfg
    assert math.isinf(back.replay.gps_denied_from_s)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[filter]\ngate_sigma = 'five'", "filter.gate_sigma: expected a number"),
        ("[filter]\ngate_sigma = -1.0", "below the minimum"),
        ("[filter]\ngate_sgma = 3.0", "unknown key"),
        ("[nonsense]\nx = 1", "unknown key"),
        ("[vision]\nmatcher = 'magic'", "not one of"),
        ("[vision]\npaper_canny_t1 = 0.2", "paper_canny_t1 must be below"),
        ("seed = 1.5", "expected an integer"),
        ("[smoother]\nenabled = 1", "true/false"),
        ("[filter\n", "not valid TOML"),
        ("[filter]\ngate_sigma = nan", "NaN"),
    ],
)
def test_nonsense_configuration_is_one_line_error(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as exc:
        config_from_toml(text, "run.toml")
    assert str(exc.value).startswith("run.toml: ")
    assert "\n" not in str(exc.value)
