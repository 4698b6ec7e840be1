"""The shim's command server: COMMAND_LONG, COMMAND_INT and SET_MODE, answered by COMMAND_ACK.

Commands for another system or component are ignored (counted); the others are seen
by the ``on_command`` hook (the vehicle's ULog), then decoded and handed to the service
that decides them:

* MAV_CMD_COMPONENT_ARM_DISARM (400), MAV_CMD_DO_SET_MODE (176, and the SET_MODE
  message, which PX4 acks as DO_SET_MODE), MAV_CMD_NAV_TAKEOFF (22), MAV_CMD_NAV_LAND
  (21), MAV_CMD_NAV_RETURN_TO_LAUNCH (20): :mod:`sim.autopilot.modes`;
* MAV_CMD_DO_REPOSITION (192): :mod:`sim.autopilot.navigator`; MAV_CMD_DO_ORBIT (34):
  :mod:`sim.autopilot.orbit`;
* MAV_CMD_REQUEST_MESSAGE (512), MAV_CMD_SET_MESSAGE_INTERVAL (511),
  MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (520), MAV_CMD_GET_HOME_POSITION (410):
  :mod:`sim.autopilot.telemetry`;
* anything else: MAV_RESULT_UNSUPPORTED.

COMMAND_INT is handled as COMMAND_LONG (x, y, z as params 5-7).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from sim.autopilot.telemetry import MSG_NAMES

if TYPE_CHECKING:
    from sim.autopilot.shim import AutopilotShim


class CommandServer:
    """Commands to one :class:`~sim.autopilot.shim.AutopilotShim` and their acks."""

    def __init__(self, ap: AutopilotShim):
        self.ap = ap

    def ack(self, link: str, command: int, result: int, src=None) -> None:
        """COMMAND_ACK on ``link`` to the sender of ``src``."""
        ts, tc = (src.get_srcSystem(), src.get_srcComponent()) if src is not None else (0, 0)
        self.ap._send(link, mavlink2.MAVLink_command_ack_message(command, result, 0, 0, ts, tc))

    def on_set_mode(self, link: str, msg) -> None:
        """SET_MODE: PX4 turns it into DO_SET_MODE and acks it as that command."""
        if msg.target_system in (0, self.ap.cfg.system_id):
            main, sub = px4.decode_custom_mode(msg.custom_mode)
            if not msg.base_mode & px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = px4.MAV_RESULT_UNSUPPORTED
            else:
                try:
                    result = self.ap.modes.request_mode(px4.mode_from_pair(main, sub))
                except px4.ModeError:
                    result = px4.MAV_RESULT_DENIED
            self.ack(link, px4.MAV_CMD_DO_SET_MODE, result, msg)

    def on_command(self, link: str, msg) -> None:
        """COMMAND_LONG or COMMAND_INT."""
        ap = self.ap
        if msg.target_system not in (0, ap.cfg.system_id) or msg.target_component not in (
            0,
            ap.cfg.component_id,
        ):
            ap.counters.commands_wrong_target += 1
            return
        ap.counters.commands += 1
        cmd = int(msg.command)
        if ap.on_command is not None:  # the vehicle's log (sim.flights.ulog) sees every command
            xyz = (msg.x, msg.y, msg.z) if msg.get_type() == "COMMAND_INT" else (
                msg.param5, msg.param6, msg.param7
            )  # fmt: skip
            ap.on_command(
                cmd,
                (msg.param1, msg.param2, msg.param3, msg.param4, *xyz),
                (msg.get_srcSystem(), msg.get_srcComponent()),
                (msg.target_system, msg.target_component),
            )
        if cmd == px4.MAV_CMD_DO_REPOSITION:
            self.ack(link, cmd, ap.navigator.reposition_command(msg), msg)
            return
        if cmd == px4.MAV_CMD_DO_ORBIT:
            self.ack(link, cmd, ap.orbit.command(msg), msg)
            return
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)]
        if msg.get_type() == "COMMAND_INT":
            p += [float(msg.x), float(msg.y), float(msg.z)]
        else:
            p += [float(msg.param5), float(msg.param6), float(msg.param7)]
        result = self._command(link, cmd, p)
        if result is not None:
            self.ack(link, cmd, result, msg)

    def _command(self, link: str, cmd: int, p: list[float]) -> int | None:
        ap = self.ap
        modes, tel = ap.modes, ap.telemetry
        if cmd == px4.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return px4.MAV_RESULT_DENIED
            force = math.isfinite(p[1]) and round(p[1]) == px4.ARM_FORCE_MAGIC
            return modes.arm(p[0] == 1.0, force=force)
        if cmd == px4.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]):
                return px4.MAV_RESULT_DENIED
            if not int(p[0]) & px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return px4.MAV_RESULT_UNSUPPORTED
            try:
                mode = px4.mode_from_pair(int(p[1]), int(p[2]))
            except (px4.ModeError, ValueError):
                return px4.MAV_RESULT_DENIED
            return modes.request_mode(mode)
        if cmd == px4.MAV_CMD_NAV_TAKEOFF:
            return modes.takeoff(p[6])
        if cmd == px4.MAV_CMD_NAV_LAND:
            return modes.request_mode(px4.AUTO_LAND)
        if cmd == px4.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return modes.request_mode(px4.AUTO_RTL)
        if cmd == px4.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, p[0])
        if cmd == px4.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            ap._send(link, tel.autopilot_version())
            return px4.MAV_RESULT_ACCEPTED
        if cmd == px4.MAV_CMD_GET_HOME_POSITION:
            ap._send(link, tel.build("HOME_POSITION"))
            return px4.MAV_RESULT_ACCEPTED
        if cmd == px4.MAV_CMD_SET_MESSAGE_INTERVAL:
            return tel.set_interval(link, p[0], p[1])
        return px4.MAV_RESULT_UNSUPPORTED

    def _request_message(self, link: str, msg_id_f: float) -> int:
        if not math.isfinite(msg_id_f):
            return px4.MAV_RESULT_DENIED
        name = MSG_NAMES.get(int(msg_id_f))
        if name == "AUTOPILOT_VERSION":
            self.ap._send(link, self.ap.telemetry.autopilot_version())
        elif name is not None and name != "TIMESYNC":
            self.ap._send(link, self.ap.telemetry.build(name))
        else:
            return px4.MAV_RESULT_DENIED
        return px4.MAV_RESULT_ACCEPTED
