"""Unit factors both processes use, named once (as JSBSim's tests name theirs).

Scenario and mission files, JSBSim and the paper speak feet and knots; everything
inside the project is SI. Convert at the edge with these factors, never with a literal.
"""

from __future__ import annotations

FT_TO_M = 0.3048  # international foot, m
M_TO_FT = 1.0 / FT_TO_M
KT_TO_M_S = 0.514444  # international knot, m/s
G_M_S2 = 9.80665  # standard gravity, m/s^2
US_PER_S = 1_000_000  # MAVLink time_usec per second
MS_PER_S = 1_000
NS_PER_S = 1_000_000_000

__all__ = ["FT_TO_M", "G_M_S2", "KT_TO_M_S", "MS_PER_S", "M_TO_FT", "NS_PER_S", "US_PER_S"]
