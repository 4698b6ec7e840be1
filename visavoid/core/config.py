"""The avoidance core's parameters: :class:`AvoiderConfig`, SI, validated on construction
(an :class:`~visavoid.core.types.InputError` names the field), with the paper's values
as :meth:`AvoiderConfig.paper` and each departure from the paper a named choice."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavlink_bridge.units import FT_TO_M, G_M_S2
from visavoid.core.tracker import ASSIGNMENTS, ESTIMATORS, MOTION_MODELS, mount_states_supported
from visavoid.core.types import DEFAULT_SIGMA_PX, InputError

#: The paper's range guesses, in track-creation order: 300 ft and 800 ft.
PAPER_R0_GUESS_M = (300.0 * FT_TO_M, 800.0 * FT_TO_M)
#: PX4's default vertical speed limits (MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN), m/s
PX4_Z_VEL_MAX_UP_M_S = 3.0
PX4_Z_VEL_MAX_DN_M_S = 1.5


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
    depth_order: a measurement the assignment gives to one track goes instead to a
      confirmed track that took none this frame, also gates it and is surely nearer
      (the tracker's front-first rule, :class:`~visavoid.core.tracker.Tracker`): a sphere
      hidden behind a nearer one has no blob of its own, and its track had taken the near
      sphere's measurements (random layouts: 4-54 association errors a flight); a blob
      both tracks are predicted inside (its radius known) goes to neither. False = the
      assignment's choice (the paper's rule for one_to_one / greedy).
    reopen_frames: a confirmed track whose sphere's measurements fall just outside its
      gate (outliers, 3 < z <= ztest_birth) this many frames in a row has its covariance
      scaled up so that they gate again (the tracker's re-opening,
      :class:`~visavoid.core.tracker.Tracker`): a confidently wrong estimate otherwise
      never recovers (random layouts: a sphere estimated 39 m short, σ 8 m, its
      measurements dropped as outliers for 25 s). 0 = never (the tracks as before).
    miss_delete_frames: a confirmed track with fewer than ``tracker.MISS_MAX_UPDATES``
      updates, predicted well inside the image with no measurement and no other track
      near its pixel, this many frames in a row, is deleted: nothing is there (a red box
      on the ground the detector took for a sphere in three frames, confirmed, then
      coasting with σ ~80 m into the criteria: three waypoint misses in the first 49
      layouts under the distractors preset); so is one predicted outside the image that
      many frames in a row (a glimpse at the border that left the view), unless its
      position σ is within ``d_m`` (the glimpse placed it). Established tracks are kept,
      in view or out of it, as the paper keeps them. 0 = never.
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
    mount_sigma_rad: the camera mount's calibration uncertainty, 1σ per axis (rad; the
      mission's camera_mount_sigma_deg). 0 = a perfect mount (the paper's).
    mount_states: how that uncertainty is carried. True: each track estimates the mount's
      error as three states of an inverse-depth track (:mod:`visavoid.core.tracker`; static
      model and EKF only). False: as white pixel noise of fx·σ added to every measurement
      (the companion's frame step does it), which averages a fixed error away as if it
      were noise: the paper flight with its mount 1 deg off in pitch and yaw, stated as
      1 deg, passed a sphere at 118 ft with an estimate 36 m off at closest, its track
      having lost its measurements to the z-test.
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
    depth_order: bool = True
    reopen_frames: int = 5
    miss_delete_frames: int = 15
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
    mount_sigma_rad: float = 0.0
    mount_states: bool = True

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
            "mount_sigma_rad",
        ):
            pos(name, allow_zero=True)
        if (
            self.mount_states
            and self.mount_sigma_rad > 0.0
            and not mount_states_supported(self.motion_model, self.estimator)
        ):
            raise InputError(
                "AvoiderConfig.mount_states: the mount states are the static model's, with "
                f"the ekf; with {self.motion_model!r} and {self.estimator!r} set "
                "mount_states = False (white pixel noise)"
            )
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
        if int(self.reopen_frames) < 0:
            raise InputError(f"AvoiderConfig.reopen_frames: must be >= 0, got {self.reopen_frames}")
        if int(self.miss_delete_frames) < 0:
            raise InputError(
                f"AvoiderConfig.miss_delete_frames: must be >= 0, got {self.miss_delete_frames}"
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


__all__ = ["PAPER_R0_GUESS_M", "PX4_Z_VEL_MAX_DN_M_S", "PX4_Z_VEL_MAX_UP_M_S", "AvoiderConfig"]
