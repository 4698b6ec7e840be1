"""The companion's leg frames as the flight report's axes (:class:`LegView`).

Vectors are shown in the frame of the leg flown at the time (``companion/legs.csv``:
along the leg, right of it, below it; a rotation of NED, so a level leg to the north reads
north, east, down, as in the paper); positions over the ground (along the route, right of
the leg, height above home). Times s, positions m, vectors in their own units.
"""

from __future__ import annotations

import math

import numpy as np

AX = ("north", "east", "down")


class LegView:
    """The companion's leg frames (``companion/legs.csv``) as the report's axes.

    A vector (NED) at time t is shown in the frame of the leg in use then, F_L: along
    the leg (x), right of it (y) and below it (z), a rotation only, in which the filter
    and the guidance work. A position is shown over the ground instead
    (:meth:`position`): along the route, right of the leg, height above home. A level leg
    flown to the east then reads like the paper's leg to the north (north, east, down).
    Before the first leg frame (a take-off) the first leg's frame; without any (no
    avoiding leg) plain NED.
    """

    AXES = ("along-track", "cross-track (right)", "below")
    NED_AXES = AX
    #: the axes of :meth:`position`
    POSITION_AXES = ("along the route", "cross-track (right)", "height")

    def __init__(self, legs: dict[str, np.ndarray]):
        if not legs or not len(np.atleast_1d(legs["t_s"])):
            self.t0_s, self.legs = np.array([-math.inf]), np.array([-1])
            self.R_LN = self.R_HN = np.eye(3)[None]
            self.origin_m, self.route_m = np.zeros((1, 3)), np.zeros(1)
            self.axes = self.NED_AXES
            return
        t = np.atleast_1d(legs["t_s"]).astype(float)
        x = np.stack([np.atleast_1d(legs[f"x_{a}"]) for a in "ned"], axis=1)
        y = np.stack([np.atleast_1d(legs[f"y_{a}"]) for a in "ned"], axis=1)
        z = np.cross(x, y)
        self.R_LN = np.stack([x, y, z], axis=1)  # rows: the leg's axes in NED
        # the heading frame: the leg's along and right axes made horizontal (positions)
        xh = np.stack([x[:, 0], x[:, 1], np.zeros(len(x))], axis=1)
        xh /= np.linalg.norm(xh, axis=1, keepdims=True)
        self.R_HN = np.stack([xh, y, np.tile([0.0, 0.0, 1.0], (len(x), 1))], axis=1)
        self.t0_s = np.where(np.isfinite(t), t, -math.inf)
        self.legs = np.atleast_1d(legs["leg"]).astype(int)
        self.axes = self.AXES
        self.origin_m = np.stack([np.atleast_1d(legs[f"origin_{a}_m"]) for a in "ned"], axis=1)
        # distance along the route (over the ground) at each frame's origin: the first
        # leg's from home, as the paper's north; each leg after the previous one's end
        ground = np.atleast_1d(legs["length_m"]).astype(float) * np.hypot(x[:, 0], x[:, 1])
        self.route_m = np.zeros(len(t))
        for i in range(len(t)):
            if i == 0:
                self.route_m[i] = float(self.origin_m[0] @ self.R_HN[0, 0])
            elif self.legs[i] == self.legs[i - 1]:
                d = self.origin_m[i] - self.origin_m[i - 1]
                self.route_m[i] = self.route_m[i - 1] + float(d @ self.R_HN[i - 1, 0])
            else:
                self.route_m[i] = self.route_m[i - 1] + float(ground[i - 1])

    def _rows(self, t_s) -> np.ndarray:
        return np.clip(np.searchsorted(self.t0_s, np.asarray(t_s), side="right") - 1, 0, None)

    def rotate(self, t_s: np.ndarray, V_ned: np.ndarray) -> np.ndarray:
        """(N,) times (s), (N, 3) NED vectors -> (N, 3) in the leg frame in use then."""
        k = self._rows(t_s)
        return np.einsum("kij,kj->ki", self.R_LN[k], np.asarray(V_ned, dtype=float))

    def position(self, t_s: np.ndarray, P_ned_m: np.ndarray, row: int | None = None) -> np.ndarray:
        """(N, 3) NED positions (m) at (N,) times -> (along the route, right of the leg,
        height) in m, over the ground: the distance along the route's legs (the paper's
        north for a leg to the north from home), the offset to the right of the leg's
        line, and the height above home (a climbing leg climbs in it). ``row``: use that
        frame for every position instead of the one in use at t."""
        P = np.atleast_2d(np.asarray(P_ned_m, dtype=float))
        k = self._rows(t_s) if row is None else np.full(len(P), row)
        Q = np.einsum("kij,kj->ki", self.R_HN[k], P - self.origin_m[k])
        return np.stack([Q[:, 0] + self.route_m[k], Q[:, 1], -P[:, 2]], axis=1)

    def windows(self, t_end_s: float) -> list[tuple[int, float, float, int]]:
        """Per mission leg: (leg, from s, to s, the row of its last frame)."""
        out = []
        idx = sorted(set(self.legs.tolist()))
        for n, leg in enumerate(idx):
            rows = np.flatnonzero(self.legs == leg)
            t_from = -math.inf if n == 0 else float(self.t0_s[rows[0]])
            later = [float(self.t0_s[np.flatnonzero(self.legs == j)[0]]) for j in idx[n + 1 :]]
            out.append((leg, t_from, later[0] if later else t_end_s, int(rows[-1])))
        return out
