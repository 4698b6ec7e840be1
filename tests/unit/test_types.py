"""The avoidance core's input checks: a rotation must be proper and orthonormal."""

from __future__ import annotations

import numpy as np
import pytest

from visavoid.core.types import InputError, as_rotation


def _R(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (np.cos, np.sin))
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def test_rotations_pass_and_reflections_and_shears_are_named():
    rng = np.random.default_rng(4)
    for _ in range(50):
        R = _R(*rng.uniform(-np.pi, np.pi, 3))
        assert np.array_equal(as_rotation(R, "R_LB"), R)
        with pytest.raises(InputError, match=r"R_LB: not a proper rotation.*det = -1"):
            as_rotation(R @ np.diag([1.0, 1.0, -1.0]), "R_LB")
    shear = np.eye(3)
    shear[0, 1] = 1e-3
    with pytest.raises(InputError, match=r"R_LB: not a proper rotation"):
        as_rotation(shear, "R_LB")
    with pytest.raises(InputError, match=r"R_LB: non-finite"):
        as_rotation(np.full((3, 3), np.nan), "R_LB")
