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

from visavoid.core.aim_search import AimPlan, direct_clearance_m, search_aim
from visavoid.core.camera import CameraModel
from visavoid.core.config import PAPER_R0_GUESS_M, AvoiderConfig
from visavoid.core.criteria import MIN_SPEED_M_S, Criticality, assess, collision_cone
from visavoid.core.guidance import escape_accel, limit_lateral, meg_accel, pn_accel
from visavoid.core.tracker import Tracker, range_and_sigma
from visavoid.core.types import (
    InputError,
    OwnShipState,
    PixelMeasurement,
    as_rotation,
    as_vec3,
)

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
class TrackInfo:
    """One track after a step.

    track_id; position_rel_ned_m (3,): estimated X_obs - X_v in F_L (m);
    covariance_ned_m2 (3,3); obstacle_position_ned_m (3,): own position + estimate;
    n_updates; updated (took a measurement this step); born (started this step);
    critical: (19) and (22) hold; in_cone: (19) alone; cone_kind: "regular" | "parallel"
    | "inside" | "no_speed"; t_go_s: seconds to its aiming point (eq. 21 minus t_k;
    inf when undefined); aiming_point_ned_m (3,) absolute in F_L; velocity_ned_m_s (3,):
    the obstacle's estimated velocity in F_L (m/s; zero for the static model);
    mount_rad (3,): the camera-mount error this track estimates (rad about F_C's roll,
    pitch, yaw axes; zero without mount states, AvoiderConfig.mount_states).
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
    mount_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))


def _pulled_in(x: np.ndarray, P: np.ndarray, k: float, r_floor: float) -> np.ndarray:
    """x (3,) moved towards the vehicle along its line of sight by k·σ_range (σ_range² =
    x̂ᵀ P x̂), not below r_floor (nor below |x| if |x| is already smaller)."""
    r, s = range_and_sigma(x, P)
    if r <= 0.0:
        return x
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
            mount_sigma_rad=config.mount_sigma_rad if config.mount_states else 0.0,
            depth_order=config.depth_order,
            reopen_frames=config.reopen_frames,
            miss_delete_frames=config.miss_delete_frames,
            # a glimpse that placed its obstacle within d is kept out of view
            miss_keep_sigma_m=config.d_m,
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
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cam = self.camera
        n = len(measurements)
        uv = np.empty((n, 2))
        sig = np.empty(n)
        rad = np.full(n, math.nan)
        for i, m in enumerate(measurements):
            try:
                u, v = float(m.u_px), float(m.v_px)
                s = self.config.sigma_px if m.sigma_px is None else float(m.sigma_px)
                r = getattr(m, "radius_px", None)
                r = math.nan if r is None else float(r)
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
            if not (math.isnan(r) or (math.isfinite(r) and r > 0.0)):
                raise InputError(
                    f"measurements[{i}].radius_px: must be None or finite and > 0, got {r}"
                )
            if not cam.pixel_in_image(u, v):
                raise InputError(
                    f"measurements[{i}]: pixel ({u:.2f}, {v:.2f}) outside the "
                    f"{cam.width_px}x{cam.height_px} image"
                )
            uv[i] = u, v
            sig[i] = s
            rad[i] = r
        return uv, sig, rad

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
        uv, sig, rad = self._check_measurements(measurements)
        R_CL = (own.R_LB @ self.camera.R_BC).T
        z = self.camera.undistort_px(uv) if len(uv) else uv
        if not np.isfinite(z).all():
            raise InputError("measurements: undistortion produced non-finite coordinates")

        # ---- tracker (predict with the previous frame's V, a: eq. 10)
        if prev is None:
            dt, V_prev, a_prev = 0.0, own.velocity_ned_m_s, own.accel_ned_m_s2
        else:
            dt, V_prev, a_prev = t_k - prev.time_s, prev.velocity_ned_m_s, prev.accel_ned_m_s2
        assoc = self.tracker.step(t_k, dt, V_prev, a_prev, z, sig, R_CL, radius_px=rad)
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
            Pv = tr.velocity_cov
            if Pv is not None and cfg.closing_sigma_k > 0.0:
                v_eval = _closing_faster(x_eval, tr.v, Pv, cfg.closing_sigma_k)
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
                    mount_rad=tr.mount_rad,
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


__all__ = ["PAPER_R0_GUESS_M", "Avoider", "AvoiderConfig", "AvoiderStep", "TrackInfo"]
