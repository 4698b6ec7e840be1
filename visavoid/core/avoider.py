"""The avoidance core in one object: ``Avoider.step`` per camera frame.

    avoider = Avoider(AvoiderConfig(), CameraModel.from_file("cam.yaml"))
    out = avoider.step(own, [PixelMeasurement(u, v), ...], waypoint_ned_m)
    out.accel_cmd_ned_m_s2   # (3,) m/s² in F_L, north component 0 (paper's a_x = 0)

Per call: validate everything (bad input raises :class:`InputError` naming the field and
leaves the avoider unchanged) -> undistort pixels -> EKF predict with the previous
own-ship velocity/acceleration -> z-test + assignment -> updates and new tracks (outliers
of idle tracks dropped) -> collision criteria per track (estimate pulled in by its range
σ, hysteresis for the previous critical one) -> most critical = smallest time-to-go ->
aiming-point side check against the other tracks -> guidance (exact MEG through the
aiming point, PN to the waypoint when nothing is critical, escape when inside a safety
sphere) -> lateral acceleration limit. Each departure from the paper is a config field
whose docstring says how to switch it off.

Time is the vehicle clock ``own.time_s`` (s). Camera attitude R_CL = (R_LB @ R_BC)ᵀ.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mavlink_bridge.units import FT_TO_M, G_M_S2
from visavoid.core.aim_search import AimPlan, direct_clearance_m, search_aim
from visavoid.core.camera import CameraModel
from visavoid.core.criteria import MIN_SPEED_M_S, Criticality, assess, collision_cone
from visavoid.core.guidance import escape_accel, limit_lateral, meg_accel, pn_accel
from visavoid.core.tracker import ASSIGNMENTS, ESTIMATORS, MOTION_MODELS, Tracker
from visavoid.core.types import (
    DEFAULT_SIGMA_PX,
    InputError,
    OwnShipState,
    PixelMeasurement,
    as_rotation,
    as_vec3,
)

#: The paper's range guesses, in track-creation order: 300 ft and 800 ft.
PAPER_R0_GUESS_M = (300.0 * FT_TO_M, 800.0 * FT_TO_M)
#: PX4's default vertical speed limits (MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN), m/s
PX4_Z_VEL_MAX_UP_M_S = 3.0
PX4_Z_VEL_MAX_DN_M_S = 1.5
#: level_exit: a climb or descent to the aiming point is flyable if its average rate over
#: the time-to-go is at most this fraction of the limit (a minimum-effort profile peaks at
#: 1.5 times its average: 1/1.5 with some margin for the vehicle's lag)
LEVEL_EXIT_RATE_FRACTION = 0.6
#: manoeuvre_urgency: the vehicle's response to a new command plus the processing latency
#: (s): the attitude loop's lag (about 0.3 s) and the paper's 0.12 s image processor
MANOEUVRE_LAG_S = 0.5
#: aim_search: the side across the leg preferred for an obstacle dead ahead (y right)
_RIGHT_YZ = np.array([1.0, 0.0])


@dataclass(frozen=True)
class AvoiderConfig:
    """Parameters of the avoidance core (SI).

    d_m: minimum separation d (paper: 100 ft).
    margin_m: safety margin added to d for the cone and aiming point. Default 10 ft
      (3.048 m): the paper's bound on the estimation error at closest approach, so an
      estimate that far off still keeps the true separation at d; with margin 0 the
      flight passes at about d, a few tenths of a foot either side.
    T_s: time-to-go urgency threshold T (22).
    ztest_threshold: gate on (13).
    r0_guess_m: range (optical-axis depth) guess for initialisation (28), scalar or a
      sequence used in track-creation order (last value reused). sigma_r_m: its σ.
    sigma_px: detector noise 1σ per axis (px) when a measurement does not carry its own.
      Default 3 px, the detector class of error (DESIGN errata 3); with σ equal to the
      true noise the gate of 3 would reject 22% of correct pairs, (13) being χ²(2).
    sigma_X: process noise (m/√s), Q = σ_X²·dt·I (m²); the paper's 0.1.
    accel_limit_m_s2: bound on the lateral (east, down) command norm (default 0.5 g).
    assignment: "one_to_one" (gated linear_sum_assignment) or "greedy" (paper (14)).
    t_handover_s: an aiming point (or the waypoint) less than this many seconds ahead
      counts as reached: the obstacle stops being critical (the vehicle is at its
      tangent point) and PN takes over; near the waypoint the command is held at zero.
    hysteresis: the previous frame's most critical obstacle stays critical while inside
      the cone of radius (1 + hysteresis)·(d + margin) (aiming point still that of
      d + margin) and its time-to-go is below (1 + hysteresis)·T, so riding the cone's
      boundary, or a time-to-go hovering at T, does not flip MEG/PN every frame.
    escape_band_m: inside a safety sphere the escape acceleration grows linearly from 0
      at the boundary to the limit this deep.
    ztest_birth: birth gate — a measurement no track takes is dropped as an outlier
      (not started as a track) if its z-test with a track that took no measurement this
      frame is at most this (default 25, P(χ²₂ > 25) ≈ 4e-6; 0 = the paper's rule).
    side_check: when the most critical obstacle's aiming point (20) — the nearer tangent
      point — leads into another track's safety sphere (the legs vehicle -> aiming point
      -> waypoint pass within d + margin of it) and the other tangent point does not,
      aim at the other one (two obstacles with no gap between them; not in the paper,
      which looks at one obstacle only). False = the paper's rule.
    dead_ahead_deg: an obstacle in the cone less than this angle off the velocity is
      handled as the dead-ahead (X ∥ V) case: pass on the right, level, instead of on
      whichever side estimation noise makes nearer (0 = only the exact case).
    range_sigma_k: the criteria (cone, aiming point, time-to-go) use the estimate pulled
      towards the vehicle along its line of sight by this many range σ (√(x̂ᵀPx̂)), not
      nearer than 1.1·(d + margin). A bearing-only range is unobservable until the
      vehicle moves across the line of sight — for an obstacle dead ahead, until the
      avoidance itself starts — and the mean estimate can sit far beyond the obstacle
      (seen: +150 ft with σ 300 ft), which made the manoeuvre start too late (82 ft).
      Pulled in by 1σ the manoeuvre starts while the range is still uncertain and
      relaxes as it converges. 0 = the paper's rule (the mean estimate).
    confirm_updates: a track needs this many measurement updates (its first counts)
      before it can be critical; tentative_timeout_s: a tentative track not updated for
      this long is deleted. A single false detection, guessed at r0 and pulled in by its
      large range σ, would otherwise command an avoidance manoeuvre (1 = paper's rule).
    max_tracks: track-table size.
    keep_side: while an obstacle stays the critical one, its aiming point stays on the side
      (across the velocity) chosen at the first frame: when (20), a level exit or the
      cluster's enclosing sphere now picks the other tangent point, the one on the
      chosen side is taken if it is still ahead. The nearer tangent point flips with the
      estimate of an obstacle close to the line of flight; a random layout flipped five
      times in 1.6 s and passed its sphere at 27 ft. False = the paper's (20) each frame.
    cluster_merge: the critical obstacle and every track whose safety sphere leaves no way
      between it and the cluster (centres closer than 2(d + margin), transitively) are
      avoided as one obstacle: the sphere enclosing their safety spheres (centred between
      the two farthest, radius their farthest distance from it plus d + margin), its
      tangent point the aiming point. Aiming at one sphere's tangent point led into its
      neighbour (DESIGN errata 10; random layouts: 10 of 19 failures had a neighbour within
      2(d + margin) and good estimates). Between the spheres already, or past the
      enclosing tangent point, sphere by sphere as before. False = one sphere at a time.
    birth_shadow: no track is born from a measurement whose line of sight passes within
      d + margin of a confirmed track nearer than 2(d + margin) that took no measurement
      this frame (the tracker's shadow, :class:`~visavoid.core.tracker.Tracker`): close up, a
      sphere sweeping across the image fails its track's z-test, and each measurement
      had started a duplicate at r0 (19 tracks of one sphere in a flight that passed it
      at 20 ft). False = the paper's rule (every unmatched measurement starts a track).
    manoeuvre_urgency: an obstacle is critical from the time-to-go its manoeuvre needs, if
      that exceeds T: sqrt(3Δ/a) + MANOEUVRE_LAG_S for an aiming point Δ off the line of
      flight at the acceleration limit a (see :func:`visavoid.core.criteria.assess`). With the
      paper's T = 4 s an obstacle on the path (Δ = 33.5 m, 5.2 s needed at 4 m/s²) became
      critical too late: random layouts broke d at 50-90 ft with good estimates.
      False = the paper's fixed T.
    climb_rate_max_m_s, descent_rate_max_m_s: the autopilot's vertical speed limits
      (PX4's MPC_Z_VEL_MAX_UP / _DN; default PX4's 3 and 1.5 m/s), along F_L's z (down
      on a level leg). None = unlimited (the paper's point mass).
    level_exit: when the aiming point (20) asks for a climb or descent the vertical
      speed limits cannot fly by its time-to-go (more than LEVEL_EXIT_RATE_FRACTION of
      the limit on average; a minimum-effort climb peaks at 1.5x its average), aim in
      the vehicle's level plane instead: the tangent point of the circle in which the
      safety sphere cuts that plane (radius sqrt(d² - Z²) for a centre Z below or above),
      so the obstacle is passed beside at the same height and at >= d in 3-D. Once a
      track's exit is level it stays level while it is the critical one. Measured on 40
      random layouts (point mass): the vertical reference sat beyond the autopilot's
      limits in 20-50 % of the frames of most failed flights, which then broke d or
      missed the waypoint. False = the paper's rule.
    aim_search: the aiming point is searched among points on rings around the critical
      obstacle (:mod:`visavoid.core.aim_search`): the minimum-effort plan through each is
      checked against every track's safety sphere, the acceleration limit and the
      vertical speed limits, and the least-effort clear and flyable one is flown, its side
      kept from frame to frame. The critical obstacle is the confirmed one in the cone
      with the smallest time-to-go; it becomes critical when that is below T or when its
      plan asks for urgency_accel_fraction of what the vehicle can fly (acceleration or
      vertical speed, :attr:`~visavoid.core.aim_search.AimPlan.demand`), and stays critical
      until it is abeam or the direct plan to the waypoint clears every track by
      hysteresis·(d + margin). This replaces cluster_merge, side_check, level_exit,
      keep_side and manoeuvre_urgency (which then do nothing). Measured on random layouts
      (point mass with the vehicle's lag, in process): see docs/performance.md. False =
      the paper's (20) and the choices above.
    urgency_accel_fraction: see aim_search.
    motion_model: "static" (the paper's stationary obstacles) or "constant_velocity"
      (moving obstacles: each track also estimates the obstacle's velocity, see
      :mod:`visavoid.core.tracker`; the cone, the time-to-go, the critical choice and the
      aiming-point search then use the motion relative to the vehicle, and the aiming
      point is the point beside the obstacle's predicted position at the time the
      vehicle reaches it). Needs aim_search. sigma_v_m_s: the prior σ of an obstacle's
      velocity per axis (m/s); sigma_accel_m_s: its change, a white acceleration of
      this density (m/s per √s).
    closing_sigma_k: constant_velocity only: the criteria use the obstacle's velocity
      moved towards the vehicle along the line of sight by this many σ of the velocity
      estimate along it (with the position pulled in by range_sigma_k). Until the
      vehicle has manoeuvred, an intruder's range and velocity are set by the priors
      (:mod:`visavoid.core.tracker`): seen head-on, its closing speed was estimated at 50 ft/s
      for a true 108 ft/s, its time-to-go twice the truth, and the avoidance started too
      late (58 ft). Assumed closing faster by its uncertainty, the obstacle becomes
      critical early; the manoeuvre then makes range and velocity observable and the
      assumption relaxes as σ shrinks. 0 = the mean estimate.
    estimator: the per-track filter, "ekf" (the hand-written EKF of
      :mod:`visavoid.core.tracker`) or "ukf" (filterpy's UnscentedKalmanFilter,
      :mod:`visavoid.core.ukf_track`): same state, models and noise. The EKF stays the
      default: on the same flights (docs/estimators.md) it matched the UKF on the paper
      flight, lost fewer tracks in clutter and cost 4.6x less per tracker step.
    """

    d_m: float = 100.0 * FT_TO_M
    margin_m: float = 10.0 * FT_TO_M
    T_s: float = 4.0
    ztest_threshold: float = 3.0
    r0_guess_m: float | tuple[float, ...] = 100.0
    sigma_r_m: float = 50.0 * FT_TO_M
    sigma_px: float = DEFAULT_SIGMA_PX
    sigma_X: float = 0.1
    accel_limit_m_s2: float = 0.5 * G_M_S2
    assignment: str = "one_to_one"
    t_handover_s: float = 0.2
    hysteresis: float = 0.1
    escape_band_m: float = 3.0
    ztest_birth: float = 25.0
    side_check: bool = True
    dead_ahead_deg: float = 1.15  # asin(0.02)
    range_sigma_k: float = 1.0
    confirm_updates: int = 3
    tentative_timeout_s: float = 1.0
    max_tracks: int = 32
    manoeuvre_urgency: bool = True
    birth_shadow: bool = True
    cluster_merge: bool = True
    keep_side: bool = True
    climb_rate_max_m_s: float | None = PX4_Z_VEL_MAX_UP_M_S
    descent_rate_max_m_s: float | None = PX4_Z_VEL_MAX_DN_M_S
    level_exit: bool = True
    aim_search: bool = True
    urgency_accel_fraction: float = 0.5
    motion_model: str = "static"
    sigma_v_m_s: float = 6.0
    sigma_accel_m_s: float = 0.1
    closing_sigma_k: float = 1.0
    estimator: str = "ekf"

    def __post_init__(self) -> None:
        def pos(name: str, allow_zero: bool = False) -> None:
            v = getattr(self, name)
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise InputError(f"AvoiderConfig.{name}: not a number ({v!r})") from None
            if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
                rel = ">= 0" if allow_zero else "> 0"
                raise InputError(f"AvoiderConfig.{name}: must be finite and {rel}, got {v}")

        for name in (
            "d_m",
            "T_s",
            "ztest_threshold",
            "sigma_r_m",
            "sigma_px",
            "accel_limit_m_s2",
            "urgency_accel_fraction",
        ):
            pos(name)
        for name in ("climb_rate_max_m_s", "descent_rate_max_m_s"):
            if getattr(self, name) is not None:
                pos(name)
        for name in (
            "margin_m",
            "sigma_X",
            "t_handover_s",
            "hysteresis",
            "escape_band_m",
            "dead_ahead_deg",
            "sigma_v_m_s",
            "sigma_accel_m_s",
            "closing_sigma_k",
        ):
            pos(name, allow_zero=True)
        if self.motion_model not in MOTION_MODELS:
            raise InputError(
                f"AvoiderConfig.motion_model: must be one of {MOTION_MODELS}, "
                f"got {self.motion_model!r}"
            )
        if self.estimator not in ESTIMATORS:
            raise InputError(
                f"AvoiderConfig.estimator: must be one of {ESTIMATORS}, got {self.estimator!r}"
            )
        if self.motion_model != "static" and not self.aim_search:
            raise InputError(
                "AvoiderConfig.motion_model: moving obstacles need aim_search = True "
                "(the paper's aiming point (20) assumes a stationary obstacle)"
            )
        try:
            zb = float(self.ztest_birth)
        except (TypeError, ValueError):
            raise InputError(
                f"AvoiderConfig.ztest_birth: not a number ({self.ztest_birth!r})"
            ) from None
        if math.isnan(zb) or zb < 0.0:
            raise InputError(f"AvoiderConfig.ztest_birth: must be >= 0, got {zb}")
        r0 = self.r0_guess_m
        try:
            seq = (float(r0),) if np.ndim(r0) == 0 else tuple(np.asarray(r0).ravel().tolist())
        except (TypeError, ValueError):
            raise InputError(
                f"AvoiderConfig.r0_guess_m: not a number or sequence ({r0!r})"
            ) from None
        if not seq:
            raise InputError("AvoiderConfig.r0_guess_m: empty sequence")
        for k, v in enumerate(seq):
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise InputError(f"AvoiderConfig.r0_guess_m[{k}]: not a number ({v!r})") from None
            if not math.isfinite(fv) or fv <= 0.0:
                raise InputError(
                    f"AvoiderConfig.r0_guess_m[{k}]: range guess must be > 0, got {fv}"
                )
        if np.ndim(r0) != 0:
            object.__setattr__(self, "r0_guess_m", tuple(float(v) for v in seq))
        if self.assignment not in ASSIGNMENTS:
            raise InputError(
                f"AvoiderConfig.assignment: must be one of {ASSIGNMENTS}, got {self.assignment!r}"
            )
        if int(self.confirm_updates) < 1:
            raise InputError(
                f"AvoiderConfig.confirm_updates: must be >= 1, got {self.confirm_updates}"
            )
        if int(self.max_tracks) < 1:
            raise InputError(f"AvoiderConfig.max_tracks: must be >= 1, got {self.max_tracks}")

    @property
    def d_eff_m(self) -> float:
        """The radius the criteria use: d + margin (m)."""
        return self.d_m + self.margin_m

    @classmethod
    def paper(cls, **overrides: object) -> AvoiderConfig:
        """The paper's parameters (Sec. VI.B) in SI: d 100 ft, T 4 s, r0 300/800 ft, σ_r 50 ft."""
        kw: dict[str, object] = dict(r0_guess_m=PAPER_R0_GUESS_M)
        kw.update(overrides)
        return cls(**kw)  # type: ignore[arg-type]


@dataclass(frozen=True)
class TrackInfo:
    """One track after a step.

    track_id; position_rel_ned_m (3,): estimated X_obs - X_v in F_L (m);
    covariance_ned_m2 (3,3); obstacle_position_ned_m (3,): own position + estimate;
    n_updates; updated (took a measurement this step); born (started this step);
    critical: (19) and (22) hold; in_cone: (19) alone; cone_kind: "regular" | "parallel"
    | "inside" | "no_speed"; t_go_s: seconds to its aiming point (eq. 21 minus t_k;
    inf when undefined); aiming_point_ned_m (3,) absolute in F_L; velocity_ned_m_s (3,):
    the obstacle's estimated velocity in F_L (m/s; zero for the static model).
    """

    track_id: int
    position_rel_ned_m: np.ndarray
    covariance_ned_m2: np.ndarray
    obstacle_position_ned_m: np.ndarray
    n_updates: int
    updated: bool
    born: bool
    critical: bool
    in_cone: bool
    cone_kind: str
    t_go_s: float
    aiming_point_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))


def _pulled_in(x: np.ndarray, P: np.ndarray, k: float, r_floor: float) -> np.ndarray:
    """x (3,) moved towards the vehicle along its line of sight by k·σ_range (σ_range² =
    x̂ᵀ P x̂), not below r_floor (nor below |x| if |x| is already smaller)."""
    r = math.sqrt(float(x @ x))
    if r <= 0.0:
        return x
    xh = x / r
    s = math.sqrt(max(0.0, float(xh @ P @ xh)))
    r_new = max(r - k * s, min(r, r_floor))
    return x * (r_new / r)


def _closing_faster(x: np.ndarray, v: np.ndarray, C_vv: np.ndarray, k: float) -> np.ndarray:
    """The obstacle velocity v (3,) m/s moved towards the vehicle along the line of sight
    x (3,) m (obstacle relative to the vehicle) by k·σ (σ² = x̂ᵀ C_vv x̂, C_vv (3,3) m²/s²)."""
    r = math.sqrt(float(x @ x))
    if r <= 0.0:
        return v
    xh = x / r
    return v - (k * math.sqrt(max(0.0, float(xh @ C_vv @ xh)))) * xh


def _cluster(best: int, centres: list[np.ndarray], d_eff: float) -> set[int]:
    """The tracks (indices) whose safety spheres chain to ``best``'s with no gap the vehicle
    could pass through at d from both: centres closer than 2·d_eff, transitively."""
    out, todo = {best}, [best]
    while todo:
        k = todo.pop()
        for j, c in enumerate(centres):
            if j not in out and float(np.linalg.norm(c - centres[k])) < 2.0 * d_eff:
                out.add(j)
                todo.append(j)
    return out


def _enclosing(centres: list[np.ndarray], d_eff: float) -> tuple[np.ndarray, float]:
    """A sphere (centre (3,), radius m) enclosing the safety spheres (radius d_eff) around
    ``centres``: centred between the two farthest apart, radius the farthest centre's
    distance from it plus d_eff (not the smallest such sphere, but never smaller)."""
    pts = np.asarray(centres, dtype=float)
    diff = pts[:, None, :] - pts[None, :, :]
    i, j = np.unravel_index(int(np.argmax((diff**2).sum(axis=2))), (len(pts), len(pts)))
    c = 0.5 * (pts[i] + pts[j])
    return c, float(np.linalg.norm(pts - c, axis=1).max()) + d_eff


def _segment_distance(c: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance (m) from point c to the segment [a, b], all (3,) in F_L."""
    ab = b - a
    L2 = float(ab @ ab)
    t = 0.0 if L2 <= 0.0 else min(1.0, max(0.0, float((c - a) @ ab) / L2))
    m = a + t * ab - c
    return math.sqrt(float(m @ m))


@dataclass(frozen=True)
class AvoiderStep:
    """The result of one :meth:`Avoider.step`.

    accel_cmd_ned_m_s2 (3,): commanded acceleration in F_L (m/s²), north component 0.
    mode: "meg" (through an aiming point, then the waypoint), "pn_aim" (aiming point at
    or beyond the waypoint: PN to it), "escape" (inside a safety sphere), "pn" (nothing
    critical: PN (25) to the waypoint), "coast" (no command possible: waypoint reached
    or passed, or no north speed; zero).
    critical_track_id: the most critical track (smallest time-to-go) or None;
    aiming_point_ned_m (3,) and t_go_s (s, relative to now) of that track, else None.
    t_f_s: absolute terminal time used (vehicle clock, s; inf if undefined).
    saturated: the acceleration limit was hit; accel_unlimited_ned_m_s2 (3,) before it.
    tracks: per-track :class:`TrackInfo`. ztest (n_meas, n_cols): z-test values of this
    frame's measurements against the predicted tracks whose ids are ztest_track_ids
    (inf: track not measurable). measurement_track_ids: per measurement, the track it
    updated or started (None: unused). born_track_ids: tracks started this step.
    outlier_measurements: indices of measurements dropped as outliers of an idle track.
    aim_side_switched: the aiming point is the far tangent point (see side_check).
    dropped_track_ids: tentative tracks deleted this step (see confirm_updates).
    """

    time_s: float
    accel_cmd_ned_m_s2: np.ndarray
    mode: str
    critical_track_id: int | None
    aiming_point_ned_m: np.ndarray | None
    t_go_s: float | None
    t_f_s: float
    saturated: bool
    accel_unlimited_ned_m_s2: np.ndarray
    tracks: tuple[TrackInfo, ...]
    ztest: np.ndarray
    ztest_track_ids: tuple[int, ...]
    measurement_track_ids: tuple[int | None, ...]
    born_track_ids: tuple[int, ...] = field(default=())
    outlier_measurements: tuple[int, ...] = field(default=())
    aim_side_switched: bool = False
    dropped_track_ids: tuple[int, ...] = field(default=())

    def track(self, track_id: int) -> TrackInfo:
        """The :class:`TrackInfo` of ``track_id`` (KeyError if absent)."""
        for t in self.tracks:
            if t.track_id == track_id:
                return t
        raise KeyError(track_id)


class Avoider:
    """Tracker + collision criteria + guidance, driven once per camera frame.

    config: :class:`AvoiderConfig`; camera: :class:`CameraModel` (its ``R_BC`` mounts it).
    """

    def __init__(self, config: AvoiderConfig, camera: CameraModel) -> None:
        if not isinstance(config, AvoiderConfig):
            raise InputError(f"config: expected AvoiderConfig, got {type(config).__name__}")
        if not isinstance(camera, CameraModel):
            raise InputError(f"camera: expected CameraModel, got {type(camera).__name__}")
        self.config = config
        self.camera = camera
        self.tracker = Tracker(
            camera,
            ztest_threshold=config.ztest_threshold,
            sigma_X=config.sigma_X,
            sigma_r_m=config.sigma_r_m,
            r0_guess_m=config.r0_guess_m,
            assignment=config.assignment,
            max_tracks=config.max_tracks,
            ztest_birth=config.ztest_birth,
            confirm_updates=config.confirm_updates,
            tentative_timeout_s=config.tentative_timeout_s,
            shadow_range_m=2.0 * config.d_eff_m if config.birth_shadow else 0.0,
            shadow_radius_m=config.d_eff_m,
            motion_model=config.motion_model,
            sigma_v_m_s=config.sigma_v_m_s,
            sigma_accel=config.sigma_accel_m_s,
            estimator=config.estimator,
        )
        self._prev: OwnShipState | None = None
        self._last_critical_id: int | None = None
        #: the critical track whose exit was made level (config.level_exit), or None
        self._level_exit_id: int | None = None
        #: the urgency threshold (s) the critical track became critical with
        self._urgency_s = 0.0
        #: (track id, unit vector across the velocity towards its aiming point) of the last
        #: critical track (config.keep_side), or None
        self._side: tuple[int, np.ndarray] | None = None
        #: (track id, side across the leg (y, z)) of the last plan (config.aim_search)
        self._plan_side: tuple[int, np.ndarray] | None = None
        #: the last step's plan (config.aim_search), for diagnostics
        self.last_plan: AimPlan | None = None

    # ---------------------------------------------------------------- validation
    def _check_measurements(
        self, measurements: Sequence[PixelMeasurement]
    ) -> tuple[np.ndarray, np.ndarray]:
        cam = self.camera
        n = len(measurements)
        uv = np.empty((n, 2))
        sig = np.empty(n)
        for i, m in enumerate(measurements):
            try:
                u, v = float(m.u_px), float(m.v_px)
                s = self.config.sigma_px if m.sigma_px is None else float(m.sigma_px)
            except (AttributeError, TypeError, ValueError):
                raise InputError(
                    f"measurements[{i}]: expected PixelMeasurement with numeric "
                    f"u_px, v_px, sigma_px, got {m!r}"
                ) from None
            if not math.isfinite(u):
                raise InputError(f"measurements[{i}].u_px: non-finite value {u}")
            if not math.isfinite(v):
                raise InputError(f"measurements[{i}].v_px: non-finite value {v}")
            if not (math.isfinite(s) and s > 0.0):
                raise InputError(f"measurements[{i}].sigma_px: must be finite and > 0, got {s}")
            if not cam.pixel_in_image(u, v):
                raise InputError(
                    f"measurements[{i}]: pixel ({u:.2f}, {v:.2f}) outside the "
                    f"{cam.width_px}x{cam.height_px} image"
                )
            uv[i] = u, v
            sig[i] = s
        return uv, sig

    # ---------------------------------------------------------------------- step
    def step(
        self,
        own: OwnShipState,
        measurements: Sequence[PixelMeasurement],
        waypoint_ned_m: np.ndarray,
        t_f_s: float | None = None,
    ) -> AvoiderStep:
        """Process one camera frame and return the guidance command and diagnostics.

        own: own-ship state at the frame's capture time (vehicle clock, F_L, body->L).
        measurements: raw (distorted) pixel detections of that frame, any order.
        waypoint_ned_m (3,): the waypoint in F_L (m). t_f_s: absolute time (vehicle clock)
        at which the waypoint is reached; None = eq. (24), t_k + (X_wp - X_v)/U.
        Raises :class:`InputError` (naming the field) on non-finite or malformed input,
        a pixel outside the image or time running backwards; the avoider is then unchanged.
        """
        cfg = self.config
        if not isinstance(own, OwnShipState):
            raise InputError(f"own: expected OwnShipState, got {type(own).__name__}")
        t_k = own.time_s
        prev = self._prev
        if prev is not None and t_k < prev.time_s:
            raise InputError(f"own.time_s: time went backwards ({t_k} < previous {prev.time_s})")
        wp = as_vec3(waypoint_ned_m, "waypoint_ned_m")
        if t_f_s is not None:
            t_f_s = float(t_f_s)
            if not math.isfinite(t_f_s):
                raise InputError(f"t_f_s: non-finite value {t_f_s}")
        uv, sig = self._check_measurements(measurements)
        R_CL = (own.R_LB @ self.camera.R_BC).T
        z = self.camera.undistort_px(uv) if len(uv) else uv
        if not np.isfinite(z).all():
            raise InputError("measurements: undistortion produced non-finite coordinates")

        # ---- tracker (predict with the previous frame's V, a: eq. 10)
        if prev is None:
            dt, V_prev, a_prev = 0.0, own.velocity_ned_m_s, own.accel_ned_m_s2
        else:
            dt, V_prev, a_prev = t_k - prev.time_s, prev.velocity_ned_m_s, prev.accel_ned_m_s2
        assoc = self.tracker.step(t_k, dt, V_prev, a_prev, z, sig, R_CL)
        self._prev = own

        # ---- collision criteria
        pos, vel = own.position_ned_m, own.velocity_ned_m_s
        U = float(vel[0])
        if t_f_s is None:
            t_f_rel = (float(wp[0]) - float(pos[0])) / U if U > MIN_SPEED_M_S else math.inf
        else:
            t_f_rel = t_f_s - t_k
        d_eff = cfg.d_eff_m
        crits: list[Criticality] = []
        best: int | None = None
        best_key = (math.inf, math.inf)
        d_stay = d_eff * (1.0 + cfg.hysteresis)
        dead_ahead = math.radians(cfg.dead_ahead_deg)
        x_evals: list[np.ndarray] = []
        #: the obstacles' velocities the criteria use (see closing_sigma_k)
        v_evals: list[np.ndarray] = []
        urgencies: list[float] = []
        for k, tr in enumerate(self.tracker.tracks):
            was = tr.track_id == self._last_critical_id
            stay = d_stay if was else None
            # the urgency it became critical with stays, as T does (manoeuvre_urgency's
            # time shrinks as the vehicle starts to move aside)
            T_stay = max(cfg.T_s, self._urgency_s) * (1.0 + cfg.hysteresis) if was else None
            x_eval = tr.x
            if cfg.range_sigma_k > 0.0:
                x_eval = _pulled_in(tr.x, tr.P, cfg.range_sigma_k, 1.1 * d_eff)
            x_evals.append(x_eval)
            v_eval = tr.v
            if tr.C is not None and cfg.closing_sigma_k > 0.0:
                v_eval = _closing_faster(x_eval, tr.v, tr.C[3:, 3:], cfg.closing_sigma_k)
            v_evals.append(v_eval)
            c = assess(
                x_eval,
                pos,
                vel - v_eval,  # the motion relative to the obstacle (0 if static)
                d_eff,
                cfg.T_s,
                t_f_rel,
                cfg.t_handover_s,
                stay,
                dead_ahead,
                T_stay,
                cfg.accel_limit_m_s2 if cfg.manoeuvre_urgency and not cfg.aim_search else None,
                MANOEUVRE_LAG_S,
            )
            urgencies.append(c.urgency_s)
            if c.critical and tr.n_updates < cfg.confirm_updates:  # tentative: not yet
                c = Criticality(c.cone, c.aiming_point_ned_m, c.t_go_rel_s, False)
            crits.append(c)
            if c.critical and not cfg.aim_search:
                key = (c.t_go_rel_s, float(tr.x @ tr.x))
                if key < best_key:
                    best, best_key = k, key
        self.last_plan = None
        if cfg.aim_search:
            best = self._search_critical(crits, x_evals, v_evals, pos, vel, wp, t_f_rel)

        # ---- safety spheres with no way between them: one obstacle, their enclosing sphere
        d_crit = d_eff
        cluster = {best} if best is not None else set()
        search = cfg.aim_search
        merge = cfg.cluster_merge and not search
        if best is not None and merge and crits[best].cone.kind != "inside":
            cluster = _cluster(best, x_evals, d_eff)
            if len(cluster) > 1:
                centre, radius = _enclosing([x_evals[k] for k in cluster], d_eff)
                c = assess(
                    centre, pos, vel, radius, cfg.T_s, t_f_rel, cfg.t_handover_s, None,
                    dead_ahead, None,
                )  # fmt: skip
                if c.cone.kind in ("regular", "parallel") and c.t_go_rel_s > cfg.t_handover_s:
                    crits[best] = Criticality(c.cone, c.aiming_point_ned_m, c.t_go_rel_s, True)
                    d_crit = radius
                else:  # between them already, or past the enclosing tangent: sphere by sphere
                    cluster = {best}

        # ---- a level exit where the climb or descent to (20)'s point cannot be flown
        level = False
        if best is not None and cfg.level_exit and not search:
            tid = self.tracker.tracks[best].track_id
            alt = self._level_exit(crits[best], pos, vel, d_crit, tid == self._level_exit_id)
            if alt is not None:
                crits[best], level = alt, True
        self._level_exit_id = (
            self.tracker.tracks[best].track_id if best is not None and level else None
        )

        # ---- aiming-point side: the paper's (20) unless it leads into another obstacle
        side_switched = False
        if best is not None and cfg.side_check and not search and len(crits) > len(cluster):
            alt = self._clear_side(best, crits, pos, vel, wp, d_eff, t_f_rel, cluster)
            if alt is not None:
                crits[best], side_switched = alt, True

        # ---- the side chosen for the critical obstacle is kept while it stays critical
        if best is not None and cfg.keep_side and not search:
            crits[best] = self._kept_side(self.tracker.tracks[best].track_id, crits[best], pos, vel)
        else:
            self._side = None

        # ---- guidance
        th = cfg.t_handover_s
        if best is not None:
            c = crits[best]
            tr = self.tracker.tracks[best]
            if c.cone.kind == "inside":
                mode = "escape"
                depth = d_eff - float(np.sqrt(tr.x @ tr.x))
                a_raw = escape_accel(tr.x, cfg.accel_limit_m_s2, depth, cfg.escape_band_m)
            else:
                t1 = c.t_go_rel_s
                t2 = t_f_rel - t1
                if t2 > th:
                    mode = "meg"
                    a_raw = meg_accel(pos, vel, c.aiming_point_ned_m, wp, t1, t2)
                else:
                    mode = "pn_aim"
                    a_raw = pn_accel(pos, vel, c.aiming_point_ned_m, t1)
        elif th < t_f_rel < math.inf:
            mode = "pn"
            a_raw = pn_accel(pos, vel, wp, t_f_rel)
        else:
            mode = "coast"
            a_raw = np.zeros(3)
        if not np.isfinite(a_raw).all():  # cannot happen with validated input; never emit NaN
            mode, a_raw = "coast", np.zeros(3)
        a_cmd, saturated = limit_lateral(a_raw, cfg.accel_limit_m_s2)

        # ---- diagnostics
        updated = set(assoc.updated_ids)
        born = set(assoc.born_ids)
        infos = []
        for tr, c in zip(self.tracker.tracks, crits, strict=True):
            infos.append(
                TrackInfo(
                    track_id=tr.track_id,
                    position_rel_ned_m=tr.x,
                    covariance_ned_m2=tr.P,
                    obstacle_position_ned_m=pos + tr.x,
                    n_updates=tr.n_updates,
                    updated=tr.track_id in updated,
                    born=tr.track_id in born,
                    critical=c.critical,
                    in_cone=c.cone.in_cone,
                    cone_kind=c.cone.kind,
                    t_go_s=c.t_go_rel_s,
                    aiming_point_ned_m=c.aiming_point_ned_m,
                    velocity_ned_m_s=tr.v,
                )
            )
        crit_id = None if best is None else self.tracker.tracks[best].track_id
        if crit_id is None:
            self._urgency_s = 0.0
        elif crit_id != self._last_critical_id or not math.isfinite(self._urgency_s):
            self._urgency_s = urgencies[best]
        self._last_critical_id = crit_id
        return AvoiderStep(
            time_s=t_k,
            accel_cmd_ned_m_s2=a_cmd,
            mode=mode,
            critical_track_id=crit_id,
            aiming_point_ned_m=None if best is None else crits[best].aiming_point_ned_m,
            t_go_s=None if best is None else crits[best].t_go_rel_s,
            t_f_s=t_k + t_f_rel,
            saturated=saturated,
            accel_unlimited_ned_m_s2=a_raw,
            tracks=tuple(infos),
            ztest=assoc.ztest,
            ztest_track_ids=assoc.ztest_track_ids,
            measurement_track_ids=assoc.measurement_track_ids,
            born_track_ids=assoc.born_ids,
            outlier_measurements=assoc.outliers,
            aim_side_switched=side_switched,
            dropped_track_ids=assoc.dropped_ids,
        )

    def _search_critical(
        self,
        crits: list[Criticality],
        x_evals: list[np.ndarray],
        v_evals: list[np.ndarray],
        pos: np.ndarray,
        vel: np.ndarray,
        wp: np.ndarray,
        t_f_rel: float,
    ) -> int | None:
        """config.aim_search: the index of the critical track (its entry in ``crits``
        replaced by the searched aiming point), or None. See AvoiderConfig.aim_search."""
        cfg = self.config
        tracks = self.tracker.tracks
        D = cfg.d_eff_m
        confirmed = [k for k, tr in enumerate(tracks) if tr.n_updates >= cfg.confirm_updates]
        inside = [k for k in confirmed if crits[k].cone.kind == "inside"]
        if inside:  # escape from the nearest
            self._plan_side = None
            return min(inside, key=lambda k: float(x_evals[k] @ x_evals[k]))
        U = float(vel[0])
        if U <= MIN_SPEED_M_S:
            return None
        prev_id = self._last_critical_id
        eligible = []
        t_gos = {}
        for k in confirmed:
            c = crits[k]
            if c.cone.kind not in ("regular", "parallel"):
                continue
            closing = U - float(v_evals[k][0])  # along the leg; U for a static obstacle
            if closing <= MIN_SPEED_M_S:
                continue  # moving away along the leg as fast as the vehicle, or faster
            t_go = float(x_evals[k][0]) / closing
            was = tracks[k].track_id == prev_id
            if cfg.t_handover_s < t_go < t_f_rel and (c.cone.in_cone or was):
                eligible.append(k)
                t_gos[k] = t_go
        if not eligible:
            self._plan_side = None
            return None
        best = min(eligible, key=lambda k: t_gos[k])
        tid = tracks[best].track_id
        was = tid == prev_id
        side = self._plan_side
        prev_dir = side[1] if side is not None and side[0] == tid else None
        if prev_dir is None:  # nearly dead ahead, the side is noise: the defined right
            X, V_rel = x_evals[best], vel - v_evals[best]
            cos_a = float(X @ V_rel) / math.sqrt(float(X @ X) * float(V_rel @ V_rel))
            if cos_a > math.cos(math.radians(cfg.dead_ahead_deg)):
                prev_dir = _RIGHT_YZ
        others = np.array([x_evals[j] for j in confirmed if j != best]).reshape(-1, 3)
        v_others = np.array([v_evals[j] for j in confirmed if j != best]).reshape(-1, 3)
        plan = search_aim(
            x_evals[best],
            others,
            vel,
            wp - pos,
            t_f_rel,
            D,
            cfg.accel_limit_m_s2,
            cfg.climb_rate_max_m_s,
            cfg.descent_rate_max_m_s,
            prev_dir,
            v_evals[best],
            v_others,
        )
        if plan is None:
            self._plan_side = None
            return None
        if was:  # stays critical until the direct plan to the waypoint is clear
            direct = direct_clearance_m(
                np.array([x_evals[j] for j in confirmed]),
                vel,
                wp - pos,
                t_f_rel,
                D,
                np.array([v_evals[j] for j in confirmed]),
            )
            critical = direct < cfg.hysteresis * D
        else:
            critical = plan.t1_s < cfg.T_s or plan.demand >= cfg.urgency_accel_fraction
        if not critical:
            self._plan_side = None
            return None
        self.last_plan = plan
        self._plan_side = (tid, plan.direction_yz)
        c = crits[best]
        crits[best] = Criticality(c.cone, pos + plan.aim_rel_m, plan.t1_s, True, c.urgency_s)
        return best

    def _kept_side(self, tid: int, c: Criticality, pos: np.ndarray, vel: np.ndarray) -> Criticality:
        """config.keep_side: if (20) now picks the other tangent point of the obstacle
        that was critical at the previous frame, the one on the side chosen before (when
        it is still ahead); remembers the side of what is returned."""
        speed = math.sqrt(float(vel @ vel))
        if speed <= MIN_SPEED_M_S or c.cone.kind not in ("regular", "parallel"):
            self._side = None
            return c
        v = vel / speed

        def across(rel: np.ndarray) -> np.ndarray:
            return rel - float(rel @ v) * v

        rel = c.aiming_point_ned_m - pos
        side = self._side
        if side is not None and side[0] == tid and float(across(rel) @ side[1]) < 0.0:
            for other in (c.cone.p1, c.cone.p2):
                t_go = float(other[0]) / float(vel[0]) if vel[0] > MIN_SPEED_M_S else -1.0
                if float(across(other) @ side[1]) > 0.0 and t_go > self.config.t_handover_s:
                    c, rel = Criticality(c.cone, pos + other, t_go, True), other
                    break
        a = across(rel)
        n = math.sqrt(float(a @ a))
        self._side = (tid, a / n) if n > 1e-9 else None
        return c

    def _level_exit(
        self, c: Criticality, pos: np.ndarray, vel: np.ndarray, d_eff: float, keep: bool
    ) -> Criticality | None:
        """The level-plane aiming point for the critical obstacle (config.level_exit), or
        None to keep (20)'s. ``keep``: this track's exit was level at the previous frame."""
        cfg = self.config
        if c.cone.kind not in ("regular", "parallel"):
            return None
        U = float(vel[0])
        if U <= MIN_SPEED_M_S:
            return None
        if not keep:
            dz = float(c.cone.aim_rel[2])  # > 0: below (F_L z is down on a level leg)
            limit = cfg.descent_rate_max_m_s if dz > 0.0 else cfg.climb_rate_max_m_s
            if limit is None or abs(dz) <= LEVEL_EXIT_RATE_FRACTION * limit * c.t_go_rel_s:
                return None
        X = c.cone.p1 - d_eff * c.cone.u1  # the obstacle centre relative to the vehicle
        rho2 = d_eff * d_eff - float(X[2]) ** 2
        X2 = np.array([float(X[0]), float(X[1]), 0.0])
        V2 = np.array([U, float(vel[1]), 0.0])
        if rho2 <= (0.05 * d_eff) ** 2:
            # the sphere (nearly) misses the level plane: fly level past it
            aim_rel = np.array([float(X[0]), 0.0, 0.0])
            cone = c.cone
        else:
            cone = collision_cone(X2, V2, math.sqrt(rho2))
            aim_rel = cone.aim_rel
        t_go = float(aim_rel[0]) / U
        if not (cfg.t_handover_s < t_go):
            return None
        return Criticality(cone, pos + aim_rel, t_go, True)

    def _clear_side(
        self,
        best: int,
        crits: list[Criticality],
        pos: np.ndarray,
        vel: np.ndarray,
        wp: np.ndarray,
        d_eff: float,
        t_f_rel: float,
        cluster: set[int] | None = None,
    ) -> Criticality | None:
        """The other tangent point of the most critical obstacle, if (20)'s choice is blocked
        and the other is not; else None. A choice is blocked when the straight legs
        vehicle -> aiming point -> waypoint pass within d + margin of another track."""
        c = crits[best]
        if c.cone.kind not in ("regular", "parallel"):
            return None
        skip = cluster or {best}
        others = [pos + tr.x for k, tr in enumerate(self.tracker.tracks) if k not in skip]

        def blocked(aim: np.ndarray) -> bool:
            return any(
                _segment_distance(o, pos, aim) < d_eff or _segment_distance(o, aim, wp) < d_eff
                for o in others
            )

        if not blocked(c.aiming_point_ned_m):
            return None
        other_rel = c.cone.p2 if c.cone.b <= c.cone.a else c.cone.p1  # (20) chose p1 iff b <= a
        other = pos + other_rel
        U = float(vel[0])
        if U <= MIN_SPEED_M_S:
            return None
        t_go = float(other_rel[0]) / U
        if not (self.config.t_handover_s < t_go < t_f_rel) or blocked(other):
            return None
        return Criticality(c.cone, other, t_go, True)

    def rotate_frame(self, R_new_old: np.ndarray) -> None:
        """Re-express everything held in F_L in a new F_L (the next leg's frame).

        R_new_old: (3,3) rotation, old-frame vectors -> new-frame vectors. The tracks'
        relative positions and covariances rotate (they are relative, so the move of the
        origin does not enter); so do the stored previous own-ship state's vectors, which
        the next prediction uses (its position, unused by the prediction, rotates about
        the old origin)."""
        R = as_rotation(R_new_old, "R_new_old")
        for tr in self.tracker.tracks:
            tr.rotate(R)
        if self._side is not None:
            self._side = (self._side[0], R @ self._side[1])
        self._plan_side = None  # a side across the old leg
        prev = self._prev
        if prev is not None:
            self._prev = OwnShipState.derived(
                prev.time_s,
                R @ prev.position_ned_m,
                R @ prev.velocity_ned_m_s,
                R @ prev.accel_ned_m_s2,
                R @ prev.R_LB,
            )

    def reset(self) -> None:
        """Forget all tracks and the previous own-ship state."""
        self.tracker.tracks.clear()
        self.tracker.n_created = 0
        self._prev = None
        self._last_critical_id = None
        self._level_exit_id = None
        self._side = None
        self._plan_side = None
        self._urgency_s = 0.0
