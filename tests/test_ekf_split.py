"""The EKF's module split: public names still importable from fusion.ekf, modules small, and the
fast record / measurement builders identical to the dataclass constructors they replace."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

import fusion.ekf as ekf
from fusion import ekf_guards, ekf_kernels, ekf_model
from fusion.models import PositionMeasurement, position_measurement, vision_fix_measurement
from fusion.types import UpdateDiagnostics, VisionFix

PUBLIC = ("INPUT_CORRELATION_S", "IX_BIAS", "IX_EAST", "IX_NORTH", "IX_SCALE", "IX_WIND_E",
          "IX_WIND_N", "MAX_VARIANCE", "MIN_VARIANCE", "SCALE_LIMITS", "STATE_DIM", "STATE_NAMES",
          "Ekf", "ProcessInputs", "ProcessNoise", "ground_velocity", "initial_covariance",
          "predict_state", "process_jacobian", "process_noise_matrix", "repair_covariance")


@pytest.mark.parametrize("name", PUBLIC)
def test_every_public_name_is_importable_from_fusion_ekf_and_is_the_modules_object(name: str) -> None:
    obj = getattr(ekf, name)
    owners = [m for m in (ekf_model, ekf_guards) if hasattr(m, name)]
    assert name == "Ekf" or any(getattr(m, name) is obj for m in owners)


def test_each_ekf_module_stays_under_500_lines() -> None:
    root = Path(ekf.__file__).parent
    for path in sorted(root.glob("ekf*.py")):
        assert len(path.read_text(encoding="utf-8").splitlines()) < 500, path.name


def test_fast_diagnostics_record_equals_the_constructor_and_the_type_has_exactly_its_fields() -> None:
    # GIVEN the field list the fast builder sets slot by slot
    fields = tuple(f.name for f in dataclasses.fields(UpdateDiagnostics))
    # THEN the record type has exactly those fields and no __post_init__ the builder would skip
    assert fields == ekf_kernels.DIAGNOSTICS_FIELDS
    assert not hasattr(UpdateDiagnostics, "__post_init__")
    args = (1.5, "vision", (1.0, 2.0), (0.5, 0.25), (0.1, -0.2), (0.7, 0.4), 0.3, False, True)
    fast = ekf_kernels.diagnostics(*args)
    assert type(fast) is UpdateDiagnostics and fast == UpdateDiagnostics(*args)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.t_s = 2.0  # type: ignore[misc]


def test_fast_position_measurement_equals_the_dataclass_constructor() -> None:
    z, R = np.array([3.0, -4.0]), np.diag([2.0, 3.0])
    fast = position_measurement(2.0, "vision", z, R)
    slow = PositionMeasurement(2.0, "vision", z, R)
    assert type(fast) is PositionMeasurement
    assert all(getattr(fast, f.name) is getattr(slow, f.name)
               for f in dataclasses.fields(PositionMeasurement))
    fix = VisionFix(2.0, 3.0, -4.0, R)
    m = vision_fix_measurement(fix, 0.3)
    assert isinstance(m, PositionMeasurement) and m.t_s == 2.0 and m.source == "vision"
    assert np.array_equal(m.z, z) and np.array_equal(m.R, R) and not m.z.flags.writeable


def test_bound_kernels_give_the_same_step_as_the_plain_model() -> None:
    """One predict through the bound scalar kernel equals F P Fᵀ + Q and the Euler step."""
    noise = ekf.ProcessNoise(0.5, 0.004, 0.0025, 1e-7, 1e-6)
    x0 = np.array([1.0, 2.0, -1.5, 0.5, math.radians(3.0), 1.02])
    P0 = ekf.initial_covariance(4.0, 2.0, math.radians(5.0), 0.05)
    f = ekf.Ekf(x0, P0, noise, 5.0)
    u = ekf.ProcessInputs(19.0, 0.05, 1.1)
    f.predict(u, 0.2)
    F = ekf.process_jacobian(x0, u, 0.2)
    expected = F @ P0 @ F.T + ekf.process_noise_matrix(x0, u, 0.2, noise)
    assert np.allclose(f.covariance, expected, rtol=1e-12, atol=1e-12)
    assert np.allclose(f.state, ekf.predict_state(x0, u, 0.2), rtol=0, atol=1e-12)
