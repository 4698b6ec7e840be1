"""Companion mission files (TOML): waypoints, cruise speed, avoidance parameters.

Everything is converted to SI here, once. Lengths take ``_m`` or ``_ft``,
speeds ``_m_s`` or ``_ft_s``, accelerations ``_m_s2`` or ``_ft_s2``; giving both
units, an unknown key, a missing key or a bad value raises :class:`MissionError`
whose message names the file and the key, before anything flies.

Schema (see ``sim/scenarios/missions/paper.toml`` for the paper's mission)::

    name = "paper"
    calibration = "../../data/cameras/default_640x480.yaml"  # relative to this file
    camera_mount_rpy_deg = [0, 0, 0]  # F_C relative to body FRD (roll, pitch, yaw)
    camera_latency_s = 0.0            # exposure -> frame delivered, for a real camera
    camera_mount_sigma_deg = 0.0      # mount calibration uncertainty, 1 sigma per axis
    on_offboard_loss = "hold"         # after PX4's offboard-loss failsafe: "hold" | "reengage"
    arm = false                       # arm the vehicle if it is disarmed
    cruise_speed_ft_s = 50.0          # along avoiding legs (a_x = 0)
    yaw_rate_deg_s = 30.0             # turning to face a leg (<= 45, MPC_YAWRAUTO_MAX)
    climb_rate_max_m_s = 3.0          # the autopilot's vertical speed limits: PX4's
    descent_rate_max_m_s = 1.5        # MPC_Z_VEL_MAX_UP / _DN (defaults as PX4's)
    hold_at_end = true                # hand back to the autopilot's Hold at the end

    [[waypoints]]                     # flown in order, positions in F_L (NED)
    position_ft = [1800.0, 0.0, -400.0]
    avoid = true                      # avoidance guidance (PN / MEG) on this leg
    [[waypoints]]
    position_ft = [2000.0, 0.0, -400.0]
    avoid = false                     # basic guidance: decelerate and stop

A leg with ``transit = true`` (and ``avoid = false``) is flown without avoidance on
a straight line, starting and ending at rest: from the ground it is the take-off and
climb to the avoiding leg's start (a PX4 SITL vehicle starts landed). Its speed
along the line peaks at ``transit_speed`` (default 5 m/s), and at
``transit_climb_rate`` / ``transit_descent_rate`` (defaults 2.5 / 1.0 m/s, under
PX4's MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN of 3 / 1.5) in height; once settled
there the next leg begins. A transit leg last in the list ends the mission there.

    [avoidance]
    d_ft = 100.0                      # minimum separation
    margin_ft = 0.0                   # added to d by the avoider
    time_to_go_threshold_s = 4.0      # T of eq. (22)
    ztest_threshold = 3.0
    r0_ft = [300.0, 800.0]            # range guess per new track, creation order
                                      # (the last one repeats); tracks born in one
                                      # frame are created largest blob first
    sigma_r_ft = 50.0                 # initial range sigma
    sigma_px = 2.0                    # measurement noise, pixels
    sigma_process_m = 0.03            # process noise sigma_X, m per sqrt(s)
    accel_limit_m_s2 = 4.0            # guidance command bound
    assignment = "one_to_one"         # or "greedy" (the paper's rule 14)
    aim_search = true                 # aiming points weighed against every track
                                      # (false: the paper's eq. 20 and earlier choices)
    obstacle_motion = "static"        # or "constant_velocity": tracks also estimate
                                      # each obstacle's velocity (moving obstacles)
    obstacle_speed_sigma_ft_s = 20.0  # constant_velocity: prior sigma per axis
    obstacle_accel_sigma_m_s = 0.1    # constant_velocity: velocity change, m/s per sqrt(s)
    estimator = "ekf"                 # or "ukf": filterpy's UnscentedKalmanFilter per track
    mount_states = true               # camera_mount_sigma_deg carried as 3 states a track
                                      # (false: as white pixel noise; the ukf and
                                      # constant_velocity need false)
    return_accel_fraction = 0.0       # > 0: with nothing critical, slow down along the
                                      # leg while the return to the waypoint would need
                                      # more than this fraction of accel_limit (0: the
                                      # paper's a_x = 0, the cruise speed throughout)
    return_within_vertical_limits = false  # true: slow down so, too, while the return
                                      # would end faster vertically than the limits

``camera_latency_s`` is how long a real camera's frame takes from exposure to reaching
the companion (USB cameras: tens of ms); a VideoCapture frame is stamped that much before
it arrived, so the own-ship pose is taken at the exposure. The simulator's stream carries
its capture times and ignores it.

An avoiding leg is flown at the cruise speed along the leg, from where it starts (the
vehicle's position for the first leg, else the previous waypoint) to its waypoint, facing
along it (the leg frame F_L of :mod:`visavoid.core.legs`: the paper's a_x = 0 along the leg).
Legs may climb and descend, but a leg of zero length or a (nearly) vertical one has no
heading to face and is refused before anything flies. Between avoiding legs that turn by
more than a few degrees the vehicle stops at the waypoint and turns to face the next leg
at ``yaw_rate_deg_s`` (default 30; at most PX4's default MPC_YAWRAUTO_MAX, 45 deg/s,
else the yaw cannot be reached as asked and the mission is refused).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavlink_bridge.toml_table import ACCEL_UNITS, LENGTH_UNITS, SPEED_UNITS, TomlTable
from mavlink_bridge.units import FT_TO_M

#: PX4's default MPC_YAWRAUTO_MAX (deg/s): the fastest an autopilot turns to a yaw setpoint
PX4_YAW_RATE_MAX_DEG_S = 45.0
DEFAULT_YAW_RATE_DEG_S = 30.0
#: what the companion does after the autopilot's offboard-loss failsafe (Mission.on_offboard_loss)
OFFBOARD_LOSS_ANSWERS = ("hold", "reengage")
ASSIGNMENTS = ("one_to_one", "greedy")
#: the tracks' motion models (visavoid.core.tracker.MOTION_MODELS)
OBSTACLE_MOTIONS = ("static", "constant_velocity")
#: the per-track estimators (visavoid.core.tracker.ESTIMATORS)
ESTIMATORS = ("ekf", "ukf")


class MissionError(ValueError):
    """A mission file that cannot be flown; the message names the file and the key."""


@dataclass(frozen=True)
class Waypoint:
    """One mission waypoint. position_ned_m: (3,) in F_L; avoid: avoidance leg."""

    position_ned_m: np.ndarray
    avoid: bool
    #: a non-avoiding leg flown from rest to rest, then on to the next leg (module doc)
    transit: bool = False


@dataclass(frozen=True)
class AvoidanceParams:
    """Avoidance parameters, SI. r0_m: range guesses per new track (creation order;
    the last repeats). sigma_process_m: process noise σ_X in m/√s."""

    d_m: float
    margin_m: float
    time_to_go_threshold_s: float
    ztest_threshold: float
    r0_m: tuple[float, ...]
    sigma_r_m: float
    sigma_px: float
    sigma_process_m: float
    accel_limit_m_s2: float
    assignment: str
    aim_search: bool = True
    #: "static" | "constant_velocity" (visavoid.core.avoider.AvoiderConfig.motion_model)
    obstacle_motion: str = "static"
    #: constant_velocity: prior σ of an obstacle's velocity per axis (m/s) and its change
    #: (white acceleration density, m/s per √s)
    obstacle_speed_sigma_m_s: float = 20.0 * FT_TO_M
    obstacle_accel_sigma_m_s: float = 0.1
    #: "ekf" | "ukf" (visavoid.core.avoider.AvoiderConfig.estimator)
    estimator: str = "ekf"
    #: the mount's uncertainty as track states (AvoiderConfig.mount_states)
    mount_states: bool = True
    #: > 0: the return to the waypoint may slow the vehicle along the leg so that it needs
    #: at most this fraction of accel_limit_m_s2 (MissionRunner; 0: the paper's a_x = 0)
    return_accel_fraction: float = 0.0
    #: the return may slow the vehicle along the leg so that PN ends within the vertical
    #: speed limits (Mission.climb_rate_max_m_s / descent_rate_max_m_s)
    return_within_vertical_limits: bool = False

    def r0_for_track(self, index: int) -> float:
        """Range guess (m) for the ``index``-th track created (0-based)."""
        return self.r0_m[min(index, len(self.r0_m) - 1)]


@dataclass(frozen=True)
class Mission:
    """A whole mission, SI. ``source`` is the file it came from."""

    name: str
    source: Path
    calibration: Path
    camera_mount_rpy_deg: tuple[float, float, float]
    arm: bool
    cruise_speed_m_s: float
    hold_at_end: bool
    waypoints: tuple[Waypoint, ...]
    avoidance: AvoidanceParams
    #: transit legs' speed limits (m/s): along the line, and up / down
    transit_speed_m_s: float = 5.0
    transit_climb_rate_m_s: float = 2.5
    transit_descent_rate_m_s: float = 1.0
    #: real camera, exposure -> frame delivered (s): subtracted from VideoCapture stamps
    camera_latency_s: float = 0.0
    #: rate (rad/s) at which the vehicle is turned to face an avoiding leg
    yaw_rate_rad_s: float = math.radians(30.0)
    #: the autopilot's vertical speed limits (m/s): PX4's MPC_Z_VEL_MAX_UP / _DN
    climb_rate_max_m_s: float = 3.0
    descent_rate_max_m_s: float = 1.5
    #: 1-sigma uncertainty (rad) of the camera mount per axis, as calibrated: carried as
    #: three states a track ([avoidance] mount_states, the default), or as measurement
    #: noise (f x sigma px, in quadrature with the detector's)
    camera_mount_sigma_rad: float = 0.0
    #: when the autopilot's offboard-loss failsafe took the vehicle: "hold" hands it over
    #: (the companion stops, exit 3, as for a pilot), "reengage" asks for OFFBOARD again
    #: once the vehicle hears the setpoints and flies on
    on_offboard_loss: str = "hold"


class _T(TomlTable):
    """A mission file's table: the shared unit-suffix reader, raising MissionError and
    rejecting unknown units (``d_yd``)."""

    error = MissionError
    reject_unknown_units = True


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file (schema in the module docstring) -> Mission (SI)."""
    path = Path(path)
    if not path.is_file():
        raise MissionError(f"mission file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise MissionError(f"{path}: not valid TOML: {e}") from None
    top = _T(data, "", path)

    cal_s = top.string("calibration")
    cal = Path(cal_s)
    if not cal.is_absolute():
        cal = path.parent / cal
    if not cal.is_file():
        raise top.err("calibration", f"file not found: {cal}")
    mount = top.numbers("camera_mount_rpy_deg", 3, [0.0, 0.0, 0.0])
    latency = top.number("camera_latency_s", 0.0, nonneg=True)
    mount_sigma = top.number("camera_mount_sigma_deg", 0.0, nonneg=True)
    if not 0.0 <= mount_sigma <= 10.0:
        raise top.err("camera_mount_sigma_deg", f"must be within [0, 10] deg, got {mount_sigma!r}")
    on_loss = top.raw("on_offboard_loss", "hold")
    if on_loss not in OFFBOARD_LOSS_ANSWERS:
        raise top.err(
            "on_offboard_loss", f"must be one of {list(OFFBOARD_LOSS_ANSWERS)}, got {on_loss!r}"
        )
    yaw_rate = top.number("yaw_rate_deg_s", DEFAULT_YAW_RATE_DEG_S, positive=True)
    if yaw_rate > PX4_YAW_RATE_MAX_DEG_S:
        raise top.err(
            "yaw_rate_deg_s",
            f"{yaw_rate!r} deg/s cannot be reached: the autopilot turns at most "
            f"{PX4_YAW_RATE_MAX_DEG_S:g} deg/s (PX4's MPC_YAWRAUTO_MAX)",
        )
    if latency >= 1.0:
        raise top.err("camera_latency_s", f"must be < 1 s, got {latency!r}")

    wps_raw = top.raw("waypoints")
    if not isinstance(wps_raw, list) or not wps_raw:
        raise top.err("waypoints", "must be a non-empty array of tables [[waypoints]]")
    waypoints = []
    for i, w in enumerate(wps_raw):
        t = _T(w, f"waypoints[{i}]", path)
        wp = Waypoint(
            position_ned_m=t.quantity_vec("position", LENGTH_UNITS, n=3),
            avoid=t.boolean("avoid", True),
            transit=t.boolean("transit", False),
        )
        if wp.transit and wp.avoid:
            raise t.err("transit", "a transit leg is flown without avoidance: set avoid = false")
        waypoints.append(wp)
        t.finish()
    _check_legs_between_waypoints(path, waypoints)

    a = _T(top.raw("avoidance", {}), "avoidance", path)
    assignment = a.string("assignment", "one_to_one")
    if assignment not in ASSIGNMENTS:
        raise a.err("assignment", f"must be one of {list(ASSIGNMENTS)}, got {assignment!r}")
    r0 = a.quantity_vec("r0", LENGTH_UNITS, n=None)
    if np.any(r0 <= 0):
        raise a.err("r0", f"range guesses must be > 0, got {r0.tolist()}")
    avoid = AvoidanceParams(
        d_m=a.quantity("d", LENGTH_UNITS, positive=True),
        margin_m=a.quantity("margin", LENGTH_UNITS, 0.0, nonneg=True),
        time_to_go_threshold_s=a.number("time_to_go_threshold_s", 4.0, positive=True),
        ztest_threshold=a.number("ztest_threshold", 3.0, positive=True),
        r0_m=tuple(float(x) for x in r0),
        sigma_r_m=a.quantity("sigma_r", LENGTH_UNITS, positive=True),
        sigma_px=a.number("sigma_px", 2.0, positive=True),
        sigma_process_m=a.quantity("sigma_process", LENGTH_UNITS, 0.03, nonneg=True),
        accel_limit_m_s2=a.quantity("accel_limit", ACCEL_UNITS, 4.0, positive=True),
        assignment=assignment,
        aim_search=a.boolean("aim_search", True),
        obstacle_motion=a.string("obstacle_motion", "static"),
        obstacle_speed_sigma_m_s=a.quantity(
            "obstacle_speed_sigma", SPEED_UNITS, 20.0 * FT_TO_M, nonneg=True
        ),
        obstacle_accel_sigma_m_s=a.number("obstacle_accel_sigma_m_s", 0.1, nonneg=True),
        estimator=a.string("estimator", "ekf"),
        mount_states=a.boolean("mount_states", True),
        return_accel_fraction=a.number("return_accel_fraction", 0.0, nonneg=True),
        return_within_vertical_limits=a.boolean("return_within_vertical_limits", False),
    )
    if avoid.return_accel_fraction > 1.0:
        raise a.err(
            "return_accel_fraction",
            f"must be within [0, 1] (of accel_limit), got {avoid.return_accel_fraction}",
        )
    if avoid.estimator not in ESTIMATORS:
        raise a.err("estimator", f"must be one of {list(ESTIMATORS)}, got {avoid.estimator!r}")
    if avoid.obstacle_motion not in OBSTACLE_MOTIONS:
        raise a.err(
            "obstacle_motion",
            f"must be one of {list(OBSTACLE_MOTIONS)}, got {avoid.obstacle_motion!r}",
        )
    if avoid.obstacle_motion != "static" and not avoid.aim_search:
        raise a.err("obstacle_motion", "moving obstacles need aim_search = true")
    for key, val in (
        ("obstacle_speed_sigma", avoid.obstacle_speed_sigma_m_s),
        ("obstacle_accel_sigma_m_s", avoid.obstacle_accel_sigma_m_s),
    ):
        if not (math.isfinite(val) and val >= 0.0):
            raise a.err(key, f"must be finite and >= 0, got {val}")
    if (
        mount_sigma > 0.0
        and avoid.mount_states
        and (avoid.estimator != "ekf" or avoid.obstacle_motion != "static")
    ):
        raise a.err(
            "mount_states",
            "the mount states are the static model's, with the ekf: with obstacle_motion "
            f"{avoid.obstacle_motion!r}, estimator {avoid.estimator!r} and "
            "camera_mount_sigma_deg > 0 set mount_states = false (white pixel noise)",
        )
    a.finish()

    m = Mission(
        name=top.string("name", path.stem),
        source=path.resolve(),
        calibration=cal.resolve(),
        camera_mount_rpy_deg=(mount[0], mount[1], mount[2]),
        arm=top.boolean("arm", False),
        cruise_speed_m_s=top.quantity("cruise_speed", SPEED_UNITS, positive=True),
        hold_at_end=top.boolean("hold_at_end", True),
        waypoints=tuple(waypoints),
        avoidance=avoid,
        transit_speed_m_s=top.quantity("transit_speed", SPEED_UNITS, 5.0, positive=True),
        transit_climb_rate_m_s=top.quantity("transit_climb_rate", SPEED_UNITS, 2.5, positive=True),
        transit_descent_rate_m_s=top.quantity(
            "transit_descent_rate", SPEED_UNITS, 1.0, positive=True
        ),
        camera_latency_s=latency,
        yaw_rate_rad_s=math.radians(yaw_rate),
        climb_rate_max_m_s=top.quantity("climb_rate_max", SPEED_UNITS, 3.0, positive=True),
        descent_rate_max_m_s=top.quantity("descent_rate_max", SPEED_UNITS, 1.5, positive=True),
        camera_mount_sigma_rad=math.radians(mount_sigma),
        on_offboard_loss=on_loss,
    )
    top.finish()
    return m


def _check_legs_between_waypoints(path: Path, waypoints: list[Waypoint]) -> None:
    """The avoiding legs that start at a waypoint (all but the first, which starts where
    the vehicle is: :func:`check_avoid_legs`) must have a direction and a heading."""
    from visavoid.core.legs import LegFrame
    from visavoid.core.types import InputError

    for i in range(1, len(waypoints)):
        if waypoints[i].avoid:
            try:
                LegFrame.between(waypoints[i - 1].position_ned_m, waypoints[i].position_ned_m)
            except InputError as e:
                raise MissionError(
                    f"{path}: key 'waypoints[{i}].position': the avoiding leg from "
                    f"waypoints[{i - 1}] cannot be flown: {e}"
                ) from None


def check_avoid_legs(mission: Mission, start_ned_m: np.ndarray) -> None:
    """Raise MissionError if an avoiding leg cannot be flown: shorter than
    ``legs.MIN_LEG_LENGTH_M`` or (nearly) vertical, so that it has no direction or no
    heading to face (the vehicle faces along its legs).

    start_ned_m: (3,) vehicle position (NED) when the mission begins: the first leg's start.
    """
    from visavoid.core.legs import LegFrame
    from visavoid.core.types import InputError

    prev = np.asarray(start_ned_m, dtype=float)
    for i, w in enumerate(mission.waypoints):
        if w.avoid:
            try:
                LegFrame.between(prev, w.position_ned_m)
            except InputError as e:
                start = "the vehicle's start" if i == 0 else f"waypoints[{i - 1}]"
                raise MissionError(
                    f"{mission.source}: key 'waypoints[{i}].position': the avoiding leg from "
                    f"{start} cannot be flown: {e}"
                ) from None
        prev = w.position_ned_m
