"""``visavoid run``'s command line: parse, build the parts, warm up, run the loop.

``main`` loads the mission and the camera calibration, opens the frame source, the
MAVLink link (signing, vehicle lock) and the detector (:class:`MultiScaleDetector`, its
noise floored by the mission's sigma_px), warms up the detector and avoider, and runs
:class:`visavoid.companion.run.Companion` until the mission ends; it returns the exit code
(``EXIT_*`` in :mod:`visavoid.companion.params`). ``visavoid.companion.run.main`` is this.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mavlink_bridge import px4
from mavlink_bridge.link import (
    ConnectionStringError,
    MavUdp,
    SigningConfig,
    SigningKeyError,
    VehicleLock,
    load_signing_key,
    parse_host_port,
)
from mavlink_bridge.rotations import euler_to_R
from visavoid.companion.complog import CompanionLog
from visavoid.companion.intake import _counts_text
from visavoid.companion.mission import Mission, MissionError, load_mission
from visavoid.companion.params import EXIT_OK, EXIT_USAGE, LINK_TIMEOUT_S
from visavoid.vision.sources import StreamAdapter, open_source

if TYPE_CHECKING:
    from visavoid.core.avoider import Avoider
    from visavoid.core.camera import CameraModel

#: the first paragraph of :mod:`visavoid.companion.run`'s docstring: the --help text
RUN_DESCRIPTION = "``visavoid run``: the companion-computer process."


@dataclass(frozen=True)
class _Det:
    """What the companion takes of a detection: the centre (raw px), its σ (px) floored by
    the mission's, the blob's area (px²) and radius (px, from its equivalent diameter; NaN
    for a disc cut by the border)."""

    u_px: float
    v_px: float
    sigma_px: float
    area_px: float = math.nan
    radius_px: float = math.nan


def make_avoider(mission: Mission, camera: CameraModel) -> Avoider:
    """The mission's avoidance parameters -> an :class:`~visavoid.core.avoider.Avoider`."""
    from visavoid.core.avoider import Avoider, AvoiderConfig

    p = mission.avoidance
    cfg = AvoiderConfig(
        d_m=p.d_m,
        margin_m=p.margin_m,
        T_s=p.time_to_go_threshold_s,
        ztest_threshold=p.ztest_threshold,
        r0_guess_m=tuple(p.r0_m),
        sigma_r_m=p.sigma_r_m,
        sigma_px=p.sigma_px,
        sigma_X=p.sigma_process_m,
        accel_limit_m_s2=p.accel_limit_m_s2,
        assignment=p.assignment,
        aim_search=p.aim_search,
        motion_model=p.obstacle_motion,
        sigma_v_m_s=p.obstacle_speed_sigma_m_s,
        sigma_accel_m_s=p.obstacle_accel_sigma_m_s,
        estimator=p.estimator,
        mount_sigma_rad=mission.camera_mount_sigma_rad,
        mount_states=p.mount_states,
        climb_rate_max_m_s=mission.climb_rate_max_m_s,
        descent_rate_max_m_s=mission.descent_rate_max_m_s,
    )
    return Avoider(cfg, camera)


def warm_up(mission: Mission, camera: CameraModel, detect: Callable[[object], list]) -> None:
    """Run decode, detection and a throwaway avoider once before the vehicle is heard,
    so the first frames are not slowed by first-call imports and caches (in lockstep a
    first frame that took longer than the simulator's timeout would be a stall)."""
    import cv2

    from visavoid.core.types import OwnShipState, PixelMeasurement
    from visavoid.vision.frames import JpegImage

    W, H = camera.width_px, camera.height_px
    img = np.zeros((H, W, 3), np.uint8)
    img[H // 2 - 20 : H // 2 + 20, W // 2 - 20 : W // 2 + 20] = (30, 30, 220)  # a big blob
    big = img.copy()
    img[10:13, 10:13] = (30, 30, 220)  # and a small one: both of the detector's paths
    for im in (img, big):
        ok, buf = cv2.imencode(".jpg", im)
        images = [im] + ([JpegImage(buf.tobytes(), W, H)] if ok else [])
        for x in images:
            try:
                detect(x)
            except Exception:  # a detector fault is handled per frame in flight
                pass
    av = make_avoider(mission, camera)
    wp = np.array([100.0, 0.0, 0.0])  # a leg frame's waypoint
    for k in range(3):
        own = OwnShipState(k / 30.0, [k * 0.5, 0.0, 0.0], [15.0, 0.0, 0.0], [0.0] * 3, np.eye(3))
        av.step(own, [PixelMeasurement(camera.cx + 3.0, camera.cy, 2.0)], wp)


def build_parser() -> argparse.ArgumentParser:
    """The ``visavoid run`` argument parser."""
    ap = argparse.ArgumentParser(prog="visavoid run", description=RUN_DESCRIPTION)
    ap.add_argument(
        "--mavlink",
        default="udpin:0.0.0.0:14540",
        help="MAVLink connection (default: PX4 SITL's offboard link, udpin:0.0.0.0:14540)",
    )
    ap.add_argument(
        "--camera",
        default="sim:0.0.0.0:5600",
        help="frame source: sim:HOST:PORT (the simulator's stream), a device index, "
        "a video file or URL (OpenCV VideoCapture)",
    )
    ap.add_argument("--calibration", help="camera calibration file (default: the mission's)")
    ap.add_argument("--mission", required=True, help="mission TOML file")
    ap.add_argument("--log", help="directory for the companion log")
    ap.add_argument(
        "--signing-key",
        help="MAVLink 2 signing key file (64 hex digits, as visavoid-sim serve --signing-key): "
        "sign what we send, accept only signed packets from the vehicle",
    )
    ap.add_argument(
        "--vehicle-address",
        help="HOST:PORT of the vehicle: listen to it only (default: the first sender of a "
        "HEARTBEAT from system 1)",
    )
    ap.add_argument(
        "--state",
        help="file for the tracks' checkpoint, written every 0.5 s of vehicle time; a "
        "companion restarted while the vehicle holds in its mission takes the tracks back "
        "(visavoid.companion.checkpoint)",
    )
    ap.add_argument("--max-wall-s", type=float, default=None, help="give up after this long")
    ap.add_argument(
        "--check", action="store_true", help="only validate the mission and calibration, then exit"
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """``visavoid run`` entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    from visavoid.companion.run import Companion  # the loop (imports this module)

    stop_early: list[int] = []  # a signal before the loop is up still stops cleanly

    def _early(signum, _frame):
        stop_early.append(signum)

    signal.signal(signal.SIGINT, _early)
    signal.signal(signal.SIGTERM, _early)
    try:
        mission = load_mission(args.mission)
    except MissionError as e:
        print(f"visavoid run: {e}", file=sys.stderr)
        return EXIT_USAGE
    from visavoid.core.camera import CameraModel

    cal = Path(args.calibration) if args.calibration else mission.calibration
    if not cal.is_file():
        print(f"visavoid run: --calibration: file not found: {cal}", file=sys.stderr)
        return EXIT_USAGE
    try:
        camera = CameraModel.from_file(
            cal, R_BC=euler_to_R(*np.radians(mission.camera_mount_rpy_deg))
        )
    except ValueError as e:
        print(f"visavoid run: --calibration: {e}", file=sys.stderr)
        return EXIT_USAGE
    if args.check:
        print(f"visavoid run: mission {mission.source} and calibration {cal} are valid")
        return EXIT_OK
    comp_ref: list[Companion] = []

    def vehicle_clock_usec() -> int:
        # live cameras are stamped on our monotonic clock; TIMESYNC maps it to the vehicle's
        now_ns = time.monotonic_ns()
        ts = comp_ref[0].timesync if comp_ref else None
        if ts is None or ts.offset_ns is None:
            return now_ns // 1000
        return int(ts.remote_ns(now_ns)) // 1000

    try:
        source = StreamAdapter(
            open_source(args.camera, vehicle_clock_usec, mission.camera_latency_s),
            stamps_by_companion=not args.camera.startswith("sim:"),
        )
    except (ValueError, OSError) as e:
        print(f"visavoid run: --camera: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        signing = SigningConfig(load_signing_key(args.signing_key)) if args.signing_key else None
    except SigningKeyError as e:
        print(f"visavoid run: --signing-key: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        address = parse_host_port(args.vehicle_address) if args.vehicle_address else None
        lock = VehicleLock(
            system=1,
            component=px4.MAV_COMP_ID_AUTOPILOT1,
            address=address,
            silence_s=LINK_TIMEOUT_S,
        )
    except ValueError as e:
        print(f"visavoid run: --vehicle-address: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        link = MavUdp(
            args.mavlink,
            source_system=1,
            source_component=px4.MAV_COMP_ID_ONBOARD_COMPUTER,
            signing=signing,
            vehicle_lock=lock,
        )
    except (ConnectionStringError, OSError) as e:
        print(f"visavoid run: --mavlink: {e}", file=sys.stderr)
        return EXIT_USAGE
    from visavoid.vision.detector import MultiScaleDetector

    detector = MultiScaleDetector(camera)
    floor = mission.avoidance.sigma_px

    def detect(image):
        # the detector's own noise estimate, floored by the mission's sigma_px: it
        # models shading/JPEG/motion errors the detector cannot see in one image
        out = []
        for d in detector.detect(image):
            r = math.nan if d.edge_cut else 0.5 * float(d.diameter_px)
            out.append(_Det(d.u_px, d.v_px, max(float(d.sigma_px), floor), float(d.area_px), r))
        return out

    warm_up(mission, camera, detect)
    detector.frames_half = detector.frames_full = detector.frames_plain = 0
    log = CompanionLog(args.log) if args.log else None
    comp = Companion(mission, link, source, camera, detect, make_avoider(mission, camera), log)
    if args.state:
        from visavoid.companion.checkpoint import mission_digest

        comp.state_path = Path(args.state)
        comp.state_digest = mission_digest(mission.source)
    comp_ref.append(comp)

    if stop_early:
        comp.stop_requested = True

    def _stop(signum, _frame):
        comp.stop_requested = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    print(
        f"visavoid run: mission {mission.name}, MAVLink {args.mavlink}, camera {args.camera}",
        flush=True,
    )
    try:
        code = comp.run(args.max_wall_s)
    finally:
        if log is not None:
            log.close()
        link.close()
        source.close()
    lat = np.array(comp.latencies_ms) if comp.latencies_ms else np.array([math.nan])
    print(
        f"visavoid run: exit {code}; {comp.frames_processed} frames, "
        f"latency median {np.median(lat):.2f} ms p99 {np.percentile(lat, 99):.2f} ms; "
        f"detector: {detector.frames_half} JPEG frames measured at half resolution, "
        f"{detector.frames_full} at full, {detector.frames_plain} plain images; "
        f"camera frames dropped: {_counts_text(comp.camera_drops(), nonzero=True)}; "
        f"MAVLink datagrams dropped: {_counts_text(link.stats.drops(), nonzero=True)}",
        flush=True,
    )
    return code
