"""The shim's parameter server: PX4 parameters a client may read and set.

Owns PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET (answered with PARAM_VALUE).
Settable: COM_OF_LOSS_T, COM_OBL_RC_ACT (0 Position, 3 Return, 4 Land, 5 Hold),
MIS_TAKEOFF_ALT, RTL_RETURN_ALT, MPC_XY_CRUISE, GF_ACTION, RTL_TYPE; read-only:
MAV_SYS_ID, MAV_TYPE. A refused PARAM_SET is answered with the old value and a
STATUSTEXT. Integer values travel as floats (C-cast encoding; the shim does not claim
PARAM_ENCODE_BYTEWISE).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from sim.autopilot import fence
from sim.autopilot.modes import OBL_ACTIONS, OBL_RC_ACT

if TYPE_CHECKING:
    from sim.autopilot.shim import AutopilotShim

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
PARAM_REAL = ("COM_OF_LOSS_T", "MIS_TAKEOFF_ALT", "RTL_RETURN_ALT", "MPC_XY_CRUISE")
PARAM_MESSAGES = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")


class ParamServer:
    """The parameters (:attr:`values`, name -> value) of one shim and their protocol."""

    def __init__(self, ap: AutopilotShim):
        self.ap = ap
        cfg = ap.cfg
        self.values: dict[str, float] = {
            "COM_OF_LOSS_T": float(cfg.com_of_loss_t_s),
            "COM_OBL_RC_ACT": float(OBL_RC_ACT[cfg.loss_action]),
            "MIS_TAKEOFF_ALT": float(cfg.takeoff_alt_m),
            "RTL_RETURN_ALT": float(cfg.rtl_return_alt_m),
            "MPC_XY_CRUISE": float(cfg.xy_cruise_m_s),
            "GF_ACTION": float(fence.GF_ACTION_DEFAULT),
            "RTL_TYPE": float(fence.RTL_TYPE_CLOSEST),
            "MAV_SYS_ID": float(cfg.system_id),
            "MAV_TYPE": float(cfg.mav_type),
        }

    def _param_value(self, name: str):
        names = list(self.values)
        ptype = MAV_PARAM_TYPE_REAL32 if name in PARAM_REAL else MAV_PARAM_TYPE_INT32
        return mavlink2.MAVLink_param_value_message(
            name.encode(), self.values[name], ptype, len(names), names.index(name)
        )

    def handle(self, link: str, msg) -> None:
        """One PARAM_* message for this system (the shim checked the target)."""
        ap = self.ap
        t = msg.get_type()
        if t == "PARAM_REQUEST_LIST":
            for name in self.values:
                ap._send(link, self._param_value(name))
            return
        pid = (
            msg.param_id.decode("ascii", "replace")
            if isinstance(msg.param_id, bytes)
            else msg.param_id
        )
        pid = pid.rstrip("\x00")
        if t == "PARAM_REQUEST_READ":
            names = list(self.values)
            if pid in self.values:
                ap._send(link, self._param_value(pid))
            elif pid == "" and 0 <= msg.param_index < len(names):
                ap._send(link, self._param_value(names[msg.param_index]))
            return
        # PARAM_SET: answered with PARAM_VALUE (the new value, or the old one if refused)
        if pid not in self.values:
            ap.statustext(px4.MAV_SEVERITY_WARNING, f"Unknown parameter {pid[:16]}", True)
            return
        err = check_param(pid, float(msg.param_value))
        if err is None:
            self.values[pid] = float(msg.param_value)
            ap.log(f"t={ap.now_s:.3f}s param {pid} = {self.values[pid]:g}")
        else:
            ap.statustext(px4.MAV_SEVERITY_WARNING, f"{pid}: {err}", True)
        ap._send(link, self._param_value(pid))


def check_param(name: str, v: float) -> str | None:
    """Why ``v`` may not be set as parameter ``name`` (None: it may)."""
    if not math.isfinite(v):
        return "not finite"
    if name == "COM_OF_LOSS_T" and not 0.05 <= v <= 60.0:
        return "must be within 0.05..60 s"
    if name == "COM_OBL_RC_ACT" and v not in OBL_ACTIONS:
        return f"supported: {sorted(OBL_ACTIONS)}"
    if name in ("MIS_TAKEOFF_ALT", "RTL_RETURN_ALT") and not 0.5 <= v <= 1000.0:
        return "must be within 0.5..1000 m"
    if name == "MPC_XY_CRUISE" and not 0.5 <= v <= 20.0:
        return "must be within 0.5..20 m/s"
    if name == "GF_ACTION" and v not in fence.GF_ACTIONS:
        return f"supported: {list(fence.GF_ACTIONS)}"
    if name == "RTL_TYPE" and v not in fence.RTL_TYPES:
        return f"supported: {list(fence.RTL_TYPES)}"
    if name in ("MAV_SYS_ID", "MAV_TYPE"):
        return "read-only here"
    return None
