"""``visavoid detect IMAGE... [--json] [--calibration FILE]``: find red spheres in images.

With ``--json`` (the default output format, kept for scripts) each image gives one line::

    {"image": "path", "detections": [{"u_px": .., "v_px": .., "area_px": .., ...}]}

An image that cannot be read gives ``{"image": path, "error": "..."}`` on its line and the
exit code is 1; the other images are still processed. The centre is the estimate of the
sphere centre's projection, which needs the camera: ``--calibration FILE`` (an OpenCV
calibration of the same image size), else an ideal pinhole of ``--hfov-deg`` (default 60,
the simulator's default camera) for each image's size. ``--no-camera`` reports the plain
silhouette centroid instead (``method: "pixel_centroid"``, biased outwards off axis).
``--text`` prints a human-readable table instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2

from visavoid.vision.detector import RedSphereDetector


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    ap = argparse.ArgumentParser(prog="visavoid detect", description=__doc__.split("\n")[0])
    ap.add_argument("images", nargs="+", type=Path, metavar="IMAGE")
    ap.add_argument("--json", action="store_true", help="one JSON object per image (default)")
    ap.add_argument("--text", action="store_true", help="human-readable output")
    ap.add_argument("--calibration", type=Path, default=None, help="OpenCV calibration file")
    ap.add_argument("--hfov-deg", type=float, default=60.0, help="pinhole camera if no file")
    ap.add_argument("--no-camera", action="store_true", help="plain centroids, no camera")
    a = ap.parse_args(argv)
    camera = None
    if a.calibration is not None:
        from visavoid.core.camera import CalibrationError, CameraModel

        try:
            camera = CameraModel.from_file(a.calibration)
        except CalibrationError as e:
            print(f"visavoid detect: {e}", file=sys.stderr)
            return 2
    detectors: dict[tuple[int, int], RedSphereDetector] = {}
    rc = 0
    for p in a.images:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            rc = 1
            print(json.dumps({"image": str(p), "error": "cannot read image"}), flush=True)
            continue
        h, w = img.shape[:2]
        if camera is not None and (w, h) != (camera.width_px, camera.height_px):
            rc = 1
            msg = f"image is {w}x{h}, calibration is {camera.width_px}x{camera.height_px}"
            print(json.dumps({"image": str(p), "error": msg}), flush=True)
            continue
        det = detectors.get((w, h))
        if det is None:
            cam = camera
            if cam is None and not a.no_camera:
                from visavoid.core.camera import CameraModel

                cam = CameraModel.from_hfov(w, h, a.hfov_deg)
            det = detectors[(w, h)] = RedSphereDetector(cam)
        found = det.detect(img)
        if a.text and not a.json:
            print(f"{p}: {len(found)} detection(s)")
            for d in found:
                print(
                    f"  u={d.u_px:8.2f} v={d.v_px:8.2f} px  sigma={d.sigma_px:.2f} px  "
                    f"area={d.area_px} px  {d.method}{'  edge-cut' if d.edge_cut else ''}"
                    f"{'  merged' if d.merged else ''}"
                )
        else:
            doc = {"image": str(p), "detections": [d.to_json() for d in found]}
            print(json.dumps(doc), flush=True)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
