"""The companion log's per-frame rows: frames.csv and the avoider step's tables.

``log_frame`` fills one frames.csv row (own-ship state, references and commands in NED,
the own-ship position in the leg frame F_L) and ``log_step`` the step's diagnostics
(measurements, z-tests, tracks: converted from the leg frame to NED). Columns:
:mod:`visavoid.companion.complog`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from mavlink_bridge.rotations import R_to_euler
from visavoid.companion.complog import GUIDANCE_MODES, CompanionLog
from visavoid.companion.setpoints import GuidanceCommand
from visavoid.core.legs import LegFrame

if TYPE_CHECKING:
    from visavoid.core.avoider import AvoiderStep
    from visavoid.core.types import OwnShipState, PixelMeasurement

# frames.csv keys of the 3-vectors (complog.FRAME_COLUMNS), F_L north, east, down
_POS_KEYS = ("pos_n_m", "pos_e_m", "pos_d_m")
_VEL_KEYS = ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")
_ACC_KEYS = ("acc_n_m_s2", "acc_e_m_s2", "acc_d_m_s2")
_VREF_KEYS = ("vref_n_m_s", "vref_e_m_s", "vref_d_m_s")
_ACMD_KEYS = ("acmd_n_m_s2", "acmd_e_m_s2", "acmd_d_m_s2")
# the own-ship position in the current leg frame F_L: along, right of, below the leg
_LEG_KEYS = ("leg_x_m", "leg_y_m", "leg_z_m")


def _put3(row: dict, keys: tuple[str, str, str], v) -> None:
    """row[keys[i]] = float(v[i]) for a 3-vector v (one conversion for the three)."""
    row.update(zip(keys, np.asarray(v, dtype=float).tolist(), strict=True))


def log_frame(
    log: CompanionLog,
    row: dict,
    own: OwnShipState | None,
    step: AvoiderStep | None,
    meas: list[PixelMeasurement],
    cmd: GuidanceCommand,
    frame: LegFrame | None,
) -> None:
    """frames.csv (NED, and the leg frame's coordinates on avoiding legs) and the step's
    tables; ``own``: the own-ship state (NED m, m/s, m/s²) or None; ``frame``: the leg
    frame the step was computed in (or None)."""
    if own is not None:
        r, p, y = R_to_euler(own.R_LB)
        _put3(row, _POS_KEYS, own.position_ned_m)
        _put3(row, _VEL_KEYS, own.velocity_ned_m_s)
        _put3(row, _ACC_KEYS, own.accel_ned_m_s2)
        row.update(roll_rad=r, pitch_rad=p, yaw_rad=y)
        if frame is not None:
            _put3(row, _LEG_KEYS, frame.point_to_leg(own.position_ned_m))
    if cmd.velocity_ned_m_s is not None:
        _put3(row, _VREF_KEYS, cmd.velocity_ned_m_s)
    if cmd.accel_ned_m_s2 is not None:
        _put3(row, _ACMD_KEYS, cmd.accel_ned_m_s2)
    if cmd.yaw_rad is not None:
        row["yaw_sp_rad"] = float(cmd.yaw_rad)
    if step is not None and frame is not None:
        log_step(log, row, step, meas, frame)
    log.frame(row)


def _sigmas(var: np.ndarray) -> list[float]:
    """Standard deviations from variances (a variance a hair below 0 from rounding: 0)."""
    return [math.sqrt(v) if v >= 0 else (math.nan if math.isnan(v) else 0.0) for v in var]


def log_step(
    log: CompanionLog, row: dict, step: AvoiderStep, meas: list[PixelMeasurement], frame: LegFrame
) -> None:
    """Write an AvoiderStep's diagnostics (tracks, z-tests, assignments) to the log,
    unflushed: :meth:`CompanionLog.frame` writes the frame's row and flushes them all.
    The step is in the leg frame ``frame``; the log is in NED."""
    seq, t = row["seq"], row["t_s"]
    row["n_tracks"] = len(step.tracks)
    row["critical_track"] = -1 if step.critical_track_id is None else int(step.critical_track_id)
    if step.aiming_point_ned_m is not None:
        aim = frame.point_to_ned(step.aiming_point_ned_m)
        row.update(aim_n_m=float(aim[0]), aim_e_m=float(aim[1]), aim_d_m=float(aim[2]))
    row["t_go_s"] = math.nan if step.t_go_s is None else float(step.t_go_s)
    row["t_f_s"] = float(step.t_f_s) if math.isfinite(step.t_f_s) else math.nan
    row["guidance"] = GUIDANCE_MODES.get(step.mode, -1)
    born = set(step.born_track_ids)
    for i, m in enumerate(meas):
        tid = step.measurement_track_ids[i] if i < len(step.measurement_track_ids) else None
        log.measurements.row(
            {
                "seq": seq,
                "t_s": t,
                "meas": i,
                "u_px": m.u_px,
                "v_px": m.v_px,
                "sigma_px": math.nan if m.sigma_px is None else m.sigma_px,
                "track": -1 if tid is None else int(tid),
                "new_track": int(tid is not None and tid in born),
            },
            flush=False,
        )
    z = np.asarray(step.ztest, dtype=float)
    if z.ndim == 2 and z.size:
        for i, zi in enumerate(z.tolist()):
            for j, tid in enumerate(step.ztest_track_ids):
                log.ztest.row(
                    {"seq": seq, "t_s": t, "meas": i, "track": int(tid), "ztest": zi[j]},
                    flush=False,
                )
    R_NL = frame.R_NL
    for tr in step.tracks:
        rel = frame.to_ned(tr.position_rel_ned_m).tolist()
        P_L = np.asarray(tr.covariance_ned_m2, dtype=float)
        sig = _sigmas(np.diagonal(R_NL @ P_L @ R_NL.T))
        sig_L = _sigmas(np.diagonal(P_L))
        obs = frame.point_to_ned(tr.obstacle_position_ned_m).tolist()
        w = frame.to_ned(tr.velocity_ned_m_s).tolist()
        log.tracks.row(
            {
                "obs_vel_n_m_s": w[0],
                "obs_vel_e_m_s": w[1],
                "obs_vel_d_m_s": w[2],
                "mount_roll_rad": float(tr.mount_rad[0]),
                "mount_pitch_rad": float(tr.mount_rad[1]),
                "mount_yaw_rad": float(tr.mount_rad[2]),
                "seq": seq,
                "t_s": t,
                "track": int(tr.track_id),
                "rel_n_m": rel[0],
                "rel_e_m": rel[1],
                "rel_d_m": rel[2],
                "obs_n_m": obs[0],
                "obs_e_m": obs[1],
                "obs_d_m": obs[2],
                "sigma_n_m": sig[0],
                "sigma_e_m": sig[1],
                "sigma_d_m": sig[2],
                "sigma_x_m": sig_L[0],
                "sigma_y_m": sig_L[1],
                "sigma_z_m": sig_L[2],
                "updated": int(tr.updated),
                "critical": int(tr.critical),
            },
            flush=False,
        )
