"""Euler angles <-> rotation matrices (ZYX: yaw, then pitch, then roll), as PX4 and
MAVLink's ATTITUDE define them. ``R = Rz(yaw)·Ry(pitch)·Rx(roll)`` maps body FRD vectors
into the local frame (R_LB)."""

from __future__ import annotations

import math

import numpy as np


def euler_to_R(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """ZYX Euler angles (rad) -> (3,3) R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    Rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def R_to_euler(R: np.ndarray) -> tuple[float, float, float]:
    """(3,3) rotation body -> the local frame -> (roll, pitch, yaw) rad, ZYX."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


__all__ = ["R_to_euler", "euler_to_R"]
