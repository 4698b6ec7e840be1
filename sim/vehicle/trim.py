"""Trim of the JSBSim rotorcraft: our own Newton solve on controls and attitude.

JSBSim's built-in ``do_trim`` does not converge for this externally-forced
model, so :func:`trim_flight` solves for the six unknowns

    x = (collective, lon cyclic, lat cyclic, pedal, pitch, roll)

that zero the six body-axis derivatives (u', v', w', p', q', r') at a given
position, NED velocity and heading. Each evaluation writes the initial
conditions, settles every FCS lag exactly (:meth:`GTMaxFdm.settle`) and reads
JSBSim's derivatives; the Jacobian is a central finite difference. The rotor is
engaged (armed) and body rates are zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.vehicle.fdm import GTMaxFdm


class TrimError(RuntimeError):
    """Trim did not converge; the message gives the residual."""


@dataclass(frozen=True)
class TrimResult:
    """A trimmed flight condition.

    controls: (collective, lon, lat, pedal), normalised. euler_rad: (roll,
    pitch, yaw). residual_accel_m_s2: body (u', v', w') after trim, m/s^2;
    residual_ang_accel_rad_s2: (p', q', r'), rad/s^2. iterations: Newton steps.
    """

    controls: tuple[float, float, float, float]
    euler_rad: tuple[float, float, float]
    residual_accel_m_s2: tuple[float, float, float]
    residual_ang_accel_rad_s2: tuple[float, float, float]
    iterations: int


def _evaluate(fdm: GTMaxFdm, p, v, yaw, x) -> np.ndarray:
    fdm.set_controls(x[0], x[1], x[2], x[3])
    fdm.set_initial_state(p, v, (x[5], x[4], yaw))
    fdm.settle()
    r = fdm.body_accel_residuals()
    # angular accelerations weighted so ~1e-4 rad/s^2 counts like 1e-3 m/s^2
    return np.array([r[0], r[1], r[2], 10.0 * r[3], 10.0 * r[4], 10.0 * r[5]])


def trim_flight(
    fdm: GTMaxFdm,
    position_ned_m,
    velocity_ned_m_s,
    yaw_rad: float,
    *,
    tol_m_s2: float = 1e-6,
    max_iter: int = 30,
) -> TrimResult:
    """Trim ``fdm`` at ``position_ned_m`` (F_L, m) flying ``velocity_ned_m_s``
    (F_L, m/s) with heading ``yaw_rad``; leaves the FDM at that trimmed state.

    Raises TrimError if the largest residual stays above ``tol_m_s2`` (m/s^2,
    rad/s^2 scaled by 10) or a control would leave [-1, 1].
    """
    fdm.set_rotor_engaged(True)
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    r = _evaluate(fdm, position_ned_m, velocity_ned_m_s, yaw_rad, x)
    steps = (1e-4, 1e-4, 1e-4, 1e-4, 1e-5, 1e-5)
    it = 0
    while np.max(np.abs(r)) > tol_m_s2 and it < max_iter:
        J = np.empty((6, 6))
        for j, h in enumerate(steps):
            xp = x.copy()
            xm = x.copy()
            xp[j] += h
            xm[j] -= h
            J[:, j] = (
                _evaluate(fdm, position_ned_m, velocity_ned_m_s, yaw_rad, xp)
                - _evaluate(fdm, position_ned_m, velocity_ned_m_s, yaw_rad, xm)
            ) / (2 * h)
        dx = np.linalg.lstsq(J, -r, rcond=None)[0]
        # damped step: never move a control more than 0.2 or an angle more than 0.2 rad
        scale = min(1.0, 0.2 / max(1e-12, float(np.max(np.abs(dx)))))
        x = x + scale * dx
        r = _evaluate(fdm, position_ned_m, velocity_ned_m_s, yaw_rad, x)
        it += 1
    if np.max(np.abs(r)) > tol_m_s2 or np.any(np.abs(x[:4]) > 1.0):
        raise TrimError(
            f"trim did not converge after {it} iterations: controls {x[:4]}, "
            f"pitch {math.degrees(x[4]):.2f} deg, roll {math.degrees(x[5]):.2f} deg, "
            f"residual {r}"
        )
    res = fdm.body_accel_residuals()
    return TrimResult(
        controls=(float(x[0]), float(x[1]), float(x[2]), float(x[3])),
        euler_rad=(float(x[5]), float(x[4]), float(yaw_rad)),
        residual_accel_m_s2=(res[0], res[1], res[2]),
        residual_ang_accel_rad_s2=(res[3], res[4], res[5]),
        iterations=it,
    )
