"""``visavoid-sim render SCENARIO --at T... --out DIR``: camera frames of a scenario as PNG.

Writes ``DIR/frame_<i>_t<T>.png`` for each time T (s, vehicle clock from the scenario start)
and ``DIR/truth.json`` with, per frame, the vehicle pose used and per sphere the true
distorted pixel projection of its centre and what the renderer drew (see
:class:`sim.camera.render.SphereTruth`); ``visavoid bench detect --frames DIR`` reads the same file.

Where the vehicle is at time T (``--motion``):

* ``straight`` (default): the scenario's start state flown forward in a straight line at the
  start velocity, attitude held at the start attitude. Nothing is simulated, so frames are
  instant and exactly reproducible; this is what the camera sees before any avoidance.
* ``vehicle``: the scenario's own vehicle model (``sim.vehicle.factory.make_vehicle``), stepped at
  its physics rate with nobody commanding it (an airborne start holds its start velocity).

Sensor noise is drawn from ``numpy.random.default_rng(--seed)`` (default: the scenario seed).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np

from mavlink_bridge.rotations import euler_to_quat
from sim.camera.in_loop import SimCamera
from sim.camera.render import SphereTruth
from sim.scenarios.scenario import ScenarioError, load_scenario
from sim.vehicle.base import VehicleTruth


def sphere_json(t: SphereTruth) -> dict:
    """A JSON-ready dict of one sphere's truth (pixels, m, deg; NaN -> null)."""

    def f(x: float):
        return None if not math.isfinite(x) else round(float(x), 4)

    off = math.degrees(math.acos(max(-1.0, min(1.0, t.p_C_m[0] / max(t.range_m, 1e-12)))))
    return {
        "name": t.name,
        "kind": t.kind,
        "u_px": f(t.u_px),
        "v_px": f(t.v_px),
        "p_C_m": [round(float(x), 4) for x in t.p_C_m],
        "range_m": f(t.range_m),
        "off_axis_deg": f(off),
        "angular_radius_rad": f(t.angular_radius_rad),
        "in_front": t.in_front,
        "centre_in_image": t.centre_in_image,
        "drawn": t.drawn,
        "edge_cut": t.edge_cut,
        "occluded": t.occluded,
        "camera_inside": t.camera_inside,
        "coverage_px": f(t.coverage_px),
        "bbox": list(t.bbox) if t.bbox is not None else None,
    }


def straight_line_truth(scenario, t_s: float) -> VehicleTruth:
    """The start state flown straight at the start velocity for ``t_s`` seconds."""
    st = scenario.start
    return VehicleTruth(
        time_s=t_s,
        position_ned_m=st.position_ned_m + st.velocity_ned_m_s * t_s,
        velocity_ned_m_s=st.velocity_ned_m_s.copy(),
        accel_ned_m_s2=np.zeros(3),
        q_LB=euler_to_quat(*(float(a) for a in st.attitude_rad)),
        rates_frd_rad_s=np.zeros(3),
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (2 on bad arguments or scenario)."""
    ap = argparse.ArgumentParser(prog="visavoid-sim render", description=__doc__.split("\n")[0])
    ap.add_argument("scenario", help="built-in scenario name (e.g. paper) or a .toml path")
    ap.add_argument(
        "--at",
        type=float,
        nargs="+",
        required=True,
        metavar="T",
        help="capture times, s since the scenario start (>= 0)",
    )
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument("--motion", choices=("straight", "vehicle"), default="straight")
    ap.add_argument("--seed", type=int, default=None, help="noise seed (default: scenario's)")
    a = ap.parse_args(argv)
    try:
        sc = load_scenario(a.scenario)
    except ScenarioError as e:
        print(f"visavoid-sim render: {e}")
        return 2
    times = list(a.at)
    bad = [t for t in times if not (math.isfinite(t) and t >= 0)]
    if bad:
        print(f"visavoid-sim render: --at times must be finite and >= 0, got {bad}")
        return 2
    order = sorted(range(len(times)), key=lambda i: times[i])
    cam = SimCamera(sc, np.random.default_rng(sc.seed if a.seed is None else a.seed))
    a.out.mkdir(parents=True, exist_ok=True)
    truths: dict[int, VehicleTruth] = {}
    if a.motion == "straight":
        for i in order:
            truths[i] = straight_line_truth(sc, times[i])
    else:
        from sim.vehicle.factory import make_vehicle

        veh = make_vehicle(sc)
        cur = veh.truth()
        t0 = cur.time_s
        for i in order:
            while cur.time_s - t0 < times[i] - 0.5 / veh.physics_hz:
                cur = veh.step()
            truths[i] = cur
    frames = []
    for i in range(len(times)):
        tr = truths[i]
        fr = cam.render(tr)
        name = f"frame_{i:03d}_t{times[i]:.3f}.png"
        if not cv2.imwrite(str(a.out / name), fr.image_bgr):
            print(f"visavoid-sim render: cannot write {a.out / name}")
            return 1
        frames.append(
            {
                "image": name,
                "time_s": times[i],
                "time_usec": fr.time_usec,
                "vehicle": {
                    "position_ned_m": [float(x) for x in tr.position_ned_m],
                    "q_LB": [float(x) for x in tr.q_LB],
                },
                "spheres": [sphere_json(s) for s in fr.truth],
            }
        )
    doc = {
        "scenario": str(sc.source),
        "calibration": str(cam.calibration.source),
        "motion": a.motion,
        "frames": frames,
    }
    (a.out / "truth.json").write_text(json.dumps(doc, indent=1))
    print(f"wrote {len(frames)} frames and truth.json to {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
