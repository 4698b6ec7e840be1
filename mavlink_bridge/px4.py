"""PX4 constants: flight modes (custom_mode encoding), heartbeat flags, commands, results.

PX4 packs its mode into HEARTBEAT.custom_mode as ``main_mode << 16 | sub_mode << 24``
(px4_custom_mode.h: a union of {uint16 reserved, uint8 main_mode, uint8 sub_mode}).
Numbers here are the MAVLink / PX4 values, named once so that no other module
writes a bare ``176`` or ``1 << 16``.
"""

from __future__ import annotations

from dataclasses import dataclass

# ---- identities -------------------------------------------------------------
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_HELICOPTER = 4
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_TYPES = {"quadrotor": MAV_TYPE_QUADROTOR, "helicopter": MAV_TYPE_HELICOPTER}
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_COMP_ID_MISSIONPLANNER = 190

# ---- HEARTBEAT.base_mode flags (MAV_MODE_FLAG) ------------------------------
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_TEST_ENABLED = 2
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_HIL_ENABLED = 32
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128

# ---- HEARTBEAT.system_status (MAV_STATE) ------------------------------------
MAV_STATE_UNINIT = 0
MAV_STATE_BOOT = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

# ---- PX4 main modes and AUTO sub-modes --------------------------------------
MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7
SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6
#: POSCTL sub-modes (px4_custom_mode.h PX4_CUSTOM_SUB_MODE_POSCTL): PX4 reports its
#: multicopter Orbit mode (NAVIGATION_STATE_ORBIT) as POSCTL with sub-mode ORBIT
SUB_POSCTL_POSCTL = 0
SUB_POSCTL_ORBIT = 1


class ModeError(ValueError):
    """A custom_mode / (main, sub) pair that is not a PX4 mode."""


@dataclass(frozen=True)
class Px4Mode:
    """A PX4 flight mode: main_mode and (for AUTO) sub_mode, with a display name."""

    main_mode: int
    sub_mode: int
    name: str

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode for this mode."""
        return encode_custom_mode(self.main_mode, self.sub_mode)


MANUAL = Px4Mode(MAIN_MANUAL, 0, "MANUAL")
ALTCTL = Px4Mode(MAIN_ALTCTL, 0, "ALTCTL")
POSCTL = Px4Mode(MAIN_POSCTL, 0, "POSCTL")
ACRO = Px4Mode(MAIN_ACRO, 0, "ACRO")
OFFBOARD = Px4Mode(MAIN_OFFBOARD, 0, "OFFBOARD")
STABILIZED = Px4Mode(MAIN_STABILIZED, 0, "STABILIZED")
AUTO_READY = Px4Mode(MAIN_AUTO, SUB_AUTO_READY, "AUTO.READY")
AUTO_TAKEOFF = Px4Mode(MAIN_AUTO, SUB_AUTO_TAKEOFF, "AUTO.TAKEOFF")
AUTO_LOITER = Px4Mode(MAIN_AUTO, SUB_AUTO_LOITER, "AUTO.LOITER")
AUTO_MISSION = Px4Mode(MAIN_AUTO, SUB_AUTO_MISSION, "AUTO.MISSION")
AUTO_RTL = Px4Mode(MAIN_AUTO, SUB_AUTO_RTL, "AUTO.RTL")
AUTO_LAND = Px4Mode(MAIN_AUTO, SUB_AUTO_LAND, "AUTO.LAND")
POSCTL_ORBIT = Px4Mode(MAIN_POSCTL, SUB_POSCTL_ORBIT, "POSCTL.ORBIT")

ALL_MODES: tuple[Px4Mode, ...] = (
    MANUAL,
    ALTCTL,
    POSCTL,
    ACRO,
    OFFBOARD,
    STABILIZED,
    AUTO_READY,
    AUTO_TAKEOFF,
    AUTO_LOITER,
    AUTO_MISSION,
    AUTO_RTL,
    AUTO_LAND,
    POSCTL_ORBIT,
)
_BY_PAIR = {(m.main_mode, m.sub_mode): m for m in ALL_MODES}
_BY_NAME = {m.name: m for m in ALL_MODES}


def encode_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """(main_mode, sub_mode) -> HEARTBEAT.custom_mode (uint32): main << 16 | sub << 24."""
    if not (0 <= main_mode <= 255 and 0 <= sub_mode <= 255):
        raise ModeError(f"main_mode/sub_mode must be 0..255, got {main_mode}/{sub_mode}")
    return (main_mode << 16) | (sub_mode << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """HEARTBEAT.custom_mode -> (main_mode, sub_mode); the low 16 bits are ignored."""
    custom_mode = int(custom_mode) & 0xFFFFFFFF
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_from_custom(custom_mode: int) -> Px4Mode:
    """HEARTBEAT.custom_mode -> the PX4 mode; raises ModeError if it is none.

    For main modes other than AUTO and POSCTL PX4 ignores the sub-mode, and so does
    this; POSCTL's sub-mode ORBIT is the Orbit mode, any other POSCTL sub-mode POSCTL.
    """
    main, sub = decode_custom_mode(custom_mode)
    return mode_from_pair(main, sub)


def mode_from_pair(main_mode: int, sub_mode: int = 0) -> Px4Mode:
    """(main_mode, sub_mode) -> the PX4 mode; sub_mode matters for AUTO, and for POSCTL
    (ORBIT)."""
    if main_mode == MAIN_AUTO:
        key = (main_mode, sub_mode)
    elif main_mode == MAIN_POSCTL and sub_mode == SUB_POSCTL_ORBIT:
        key = (main_mode, sub_mode)
    else:
        key = (main_mode, 0)
    if key not in _BY_PAIR:
        raise ModeError(f"not a PX4 mode: main_mode={main_mode} sub_mode={sub_mode}")
    return _BY_PAIR[key]


def mode_by_name(name: str) -> Px4Mode:
    """'OFFBOARD', 'POSCTL', 'AUTO.LOITER', ... -> the mode (case-insensitive)."""
    m = _BY_NAME.get(name.upper())
    if m is None:
        raise ModeError(f"unknown PX4 mode name {name!r}; known: {sorted(_BY_NAME)}")
    return m


def base_mode_for(mode: Px4Mode, armed: bool) -> int:
    """HEARTBEAT.base_mode PX4 reports for ``mode`` (rotary wing): CUSTOM_MODE_ENABLED,
    SAFETY_ARMED when armed, plus the mode's manual/stabilize/guided/auto flags."""
    flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        flags |= MAV_MODE_FLAG_SAFETY_ARMED
    manual, stab, guided, auto = (
        MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
        MAV_MODE_FLAG_STABILIZE_ENABLED,
        MAV_MODE_FLAG_GUIDED_ENABLED,
        MAV_MODE_FLAG_AUTO_ENABLED,
    )
    if mode.main_mode == MAIN_ACRO:
        flags |= manual
    elif mode.main_mode in (MAIN_MANUAL, MAIN_STABILIZED, MAIN_ALTCTL):
        flags |= manual | stab
    elif mode.main_mode == MAIN_POSCTL:
        flags |= manual | stab | guided
    elif mode.main_mode in (MAIN_AUTO, MAIN_OFFBOARD):
        flags |= auto | stab | guided
    return flags


# ---- commands (MAV_CMD) ------------------------------------------------------
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_DO_ORBIT = 34
MAV_CMD_NAV_FENCE_RETURN_POINT = 5000
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION = 5003
MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION = 5004
MAV_CMD_NAV_RALLY_POINT = 5100
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_REPOSITION = 192
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_GET_HOME_POSITION = 410
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_PROTOCOL_VERSION = 519
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
ARM_FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that forces (dis)arming

# ---- DO_ORBIT param3 (ORBIT_YAW_BEHAVIOUR) --------------------------------------
ORBIT_YAW_HOLD_FRONT_TO_CENTER = 0
ORBIT_YAW_HOLD_INITIAL_HEADING = 1
ORBIT_YAW_UNCONTROLLED = 2
ORBIT_YAW_HOLD_FRONT_TANGENT = 3
ORBIT_YAW_RC_CONTROLLED = 4
ORBIT_YAW_UNCHANGED = 5

# ---- mission protocol plan types (MAV_MISSION_TYPE) ----------------------------
MAV_MISSION_TYPE_MISSION = 0
MAV_MISSION_TYPE_FENCE = 1
MAV_MISSION_TYPE_RALLY = 2
MAV_MISSION_TYPE_ALL = 255

# ---- SET_ATTITUDE_TARGET.type_mask (ATTITUDE_TARGET_TYPEMASK) -------------------
ATT_IGNORE_ROLL_RATE = 1
ATT_IGNORE_PITCH_RATE = 2
ATT_IGNORE_YAW_RATE = 4
ATT_THRUST_BODY_SET = 32
ATT_IGNORE_THROTTLE = 64
ATT_IGNORE_ATTITUDE = 128

# ---- COMMAND_ACK results (MAV_RESULT) ----------------------------------------
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_RESULT_IN_PROGRESS = 5

# ---- STATUSTEXT severities (MAV_SEVERITY) -------------------------------------
MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_ERROR = 3
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6

# ---- EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE) -----------------------
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4
MAV_VTOL_STATE_UNDEFINED = 0

# ---- coordinate frames (MAV_FRAME) ------------------------------------------
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_OFFSET_NED = 9
MAV_FRAME_BODY_FRD = 12
