"""The tracks kept across a companion restart (``visavoid run --state FILE``).

A companion that dies and is restarted finds the vehicle holding where it was and rejoins
the mission from there (:func:`visavoid.companion.mission_runner.rejoin_leg`), but it
knew of obstacles only what its tracks held: a sphere being passed, beside the vehicle
and out of the camera's view, was forgotten, and the rejoined leg could run into it
(regression layout 3 under ``companion_restart``: passed at 94.9 ft). So the companion
writes its tracks to a small JSON file every ``CHECKPOINT_PERIOD_S`` of vehicle time, and
a restarted one that finds a fresh file for the same mission takes them back.

The file holds each track in NED, absolute, at the checkpoint's vehicle time: the
obstacle's position (own-ship position + R_NL·x) and covariance, its velocity (moving
model) and, for an inverse-depth track (mount states), its anchor point and anchor frame
in NED with its state y and covariance C as they are (they live in the anchor's frame).
Restoring re-expresses them in the rejoined leg's frame at the vehicle's position then:
exact for a static obstacle; a moving one is carried along its estimated velocity over
the gap (its covariance is not grown: the gap is a few seconds). The file is written
whole to a temporary name and renamed over the old one, so a kill mid-write leaves the
previous checkpoint. A file that is missing, unreadable, of another mission or older than
``CHECKPOINT_MAX_AGE_S`` is not used (the caller logs why); the restarted companion then
starts with no tracks, as before.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from visavoid.core.legs import LegFrame
from visavoid.core.tracker import Track, Tracker, idp_position

#: vehicle seconds between checkpoints
CHECKPOINT_PERIOD_S = 0.5
#: a checkpoint older than this (vehicle s) when a restarted companion reads it is stale
CHECKPOINT_MAX_AGE_S = 30.0
#: the file's format version
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message says why."""


def mission_digest(path: Path) -> str:
    """SHA-256 (hex) of the mission file's bytes: a checkpoint is for that mission only."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass(frozen=True)
class Checkpoint:
    """The tracks at one vehicle time: ``time_s`` (vehicle clock, s), ``leg`` (index of
    the leg flown then), ``n_created`` (the tracker's count of tracks made), ``tracks``
    (one dict per track, NED, module doc), ``leg_origin_ned_m`` (the origin of the leg's
    frame, NED m, so that a rejoined leg goes on in the same frame; None in a file
    written without it)."""

    time_s: float
    leg: int
    n_created: int
    tracks: tuple[dict, ...]
    leg_origin_ned_m: tuple[float, float, float] | None = None


def _arr(a) -> list:
    return np.asarray(a, dtype=float).tolist()


def snapshot(tracker: Tracker, frame: LegFrame, p_own_ned_m: np.ndarray) -> list[dict]:
    """Every track of ``tracker`` (states in the leg frame ``frame``) as NED dicts, the
    vehicle at ``p_own_ned_m`` (3,) NED m. The states turn to NED by :meth:`Track.rotate`
    (on a copy); positions become absolute."""
    p = np.asarray(p_own_ned_m, dtype=float)
    out = []
    for tr in tracker.tracks:
        t = dataclasses.replace(tr)
        t.rotate(frame.R_NL)
        d: dict = {
            "track_id": t.track_id,
            "created_s": t.created_s,
            "last_update_s": t.last_update_s,
            "n_updates": t.n_updates,
            "r0_m": t.r0_m,
            "moving": t.moving,
            "position_ned_m": _arr(p + t.x),
            "P_ned_m2": _arr(t.P),
            "velocity_ned_m_s": _arr(t.v),
        }
        if t.y is not None:  # inverse-depth track: anchor and its frame in NED
            assert t.anchor_m is not None and t.R_LA is not None and t.C is not None
            d.update(y=_arr(t.y), C=_arr(t.C), anchor_ned_m=_arr(p + t.anchor_m), R_NA=_arr(t.R_LA))
        elif t.C is not None:  # constant velocity: the [x, v] covariance
            d["C_ned"] = _arr(t.C)
        out.append(d)
    return out


def write_checkpoint(
    path: Path,
    digest: str,
    time_s: float,
    leg: int,
    tracker: Tracker,
    frame: LegFrame,
    p_own_ned_m: np.ndarray,
) -> None:
    """Write the tracks (:func:`snapshot`) at vehicle time ``time_s`` to ``path``: whole,
    to a temporary file renamed over it. ``digest``: :func:`mission_digest`."""
    doc = {
        "version": CHECKPOINT_VERSION,
        "mission_sha256": digest,
        "time_s": float(time_s),
        "leg": int(leg),
        "n_created": int(tracker.n_created),
        "leg_origin_ned_m": _arr(frame.origin_ned_m),
        "tracks": snapshot(tracker, frame, p_own_ned_m),
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, path)


def read_checkpoint(path: Path, digest: str, now_s: float) -> Checkpoint:
    """The checkpoint at ``path`` for the mission of ``digest``, read at vehicle time
    ``now_s``; :class:`CheckpointError` if missing, unreadable, of another version or
    mission, from the future, or older than CHECKPOINT_MAX_AGE_S."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no checkpoint") from None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{path}: unreadable: {e}") from None
    if not isinstance(doc, dict) or doc.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: not a version {CHECKPOINT_VERSION} checkpoint")
    if doc.get("mission_sha256") != digest:
        raise CheckpointError(f"{path}: written for another mission file")
    try:
        t = float(doc["time_s"])
        origin = doc.get("leg_origin_ned_m")
        if origin is not None:
            origin = tuple(float(c) for c in origin)
            if len(origin) != 3 or not all(math.isfinite(c) for c in origin):
                raise ValueError(f"leg_origin_ned_m {doc['leg_origin_ned_m']!r}")
        ck = Checkpoint(t, int(doc["leg"]), int(doc["n_created"]), tuple(doc["tracks"]), origin)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: malformed: {e}") from None
    age = now_s - t
    if not (math.isfinite(age) and 0.0 <= age <= CHECKPOINT_MAX_AGE_S):
        raise CheckpointError(
            f"{path}: {age:.1f} s old at vehicle time {now_s:.2f} s "
            f"(used if 0-{CHECKPOINT_MAX_AGE_S:.0f} s)"
        )
    return ck


def restore(
    ck: Checkpoint, tracker: Tracker, frame: LegFrame, p_own_ned_m: np.ndarray, now_s: float
) -> int:
    """Put the checkpoint's tracks into ``tracker`` (replacing its tracks), re-expressed in
    ``frame`` with the vehicle at ``p_own_ned_m`` (3,) NED m at vehicle time ``now_s``;
    returns how many. :class:`CheckpointError` for a track that does not parse or whose
    kind (mount states, motion model) this tracker does not carry; the tracker is then
    left unchanged."""
    p = np.asarray(p_own_ned_m, dtype=float)
    gap = max(0.0, now_s - ck.time_s)
    mount = tracker.mount_sigma_rad > 0.0
    tracks = []
    try:
        for d in ck.tracks:
            if bool(d["moving"]) != tracker.moving or ("y" in d) != mount:
                raise CheckpointError("a track of another kind than this tracker's")
            v_ned = np.asarray(d["velocity_ned_m_s"], float).reshape(3)
            X = np.asarray(d["position_ned_m"], float).reshape(3) + v_ned * gap
            # relative to the vehicle now, in NED; then turned into the leg frame
            tr = Track(
                int(d["track_id"]),
                X - p,
                np.asarray(d["P_ned_m2"], float).reshape(3, 3),
                float(d["created_s"]),
                float(d["last_update_s"]),
                int(d["n_updates"]),
                float(d["r0_m"]),
                v=v_ned,
                moving=bool(d["moving"]),
            )
            if "y" in d:
                tr.y = np.asarray(d["y"], float)
                tr.C = np.asarray(d["C"], float)
                tr.anchor_m = np.asarray(d["anchor_ned_m"], float).reshape(3) - p
                tr.R_LA = np.asarray(d["R_NA"], float).reshape(3, 3)
            elif "C_ned" in d:
                tr.C = np.asarray(d["C_ned"], float).reshape(6, 6)
                tr.P = tr.C[:3, :3]
            tr.rotate(frame.R_NL.T)
            if tr.y is not None:
                assert tr.C is not None and tr.anchor_m is not None and tr.R_LA is not None
                tr.x, tr.P = idp_position(tr.y, tr.C, tr.anchor_m, tr.R_LA)
            states = [tr.x, tr.P] + ([tr.C] if tr.C is not None else [])
            if not all(np.isfinite(s).all() for s in states):
                raise CheckpointError(f"track {tr.track_id}: a state is not finite")
            tracks.append(tr)
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"a track does not parse: {e}") from None
    tracker.tracks = tracks
    tracker.n_created = max([ck.n_created] + [t.track_id + 1 for t in tracks])
    return len(tracks)


__all__ = [
    "CHECKPOINT_MAX_AGE_S",
    "CHECKPOINT_PERIOD_S",
    "Checkpoint",
    "CheckpointError",
    "mission_digest",
    "read_checkpoint",
    "restore",
    "snapshot",
    "write_checkpoint",
]
