"""Elementary rotation matrices in the URDF convention, for the model generators' own
(numpy) forward kinematics: independent of Drake, so tests can check Drake against them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def rot_x(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (rad) about +x."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (rad) about +y."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (rad) about +z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw (3,) to a (3, 3) rotation ``RotZ(yaw) RotY(pitch) RotX(roll)``."""
    return rot_z(rpy[2]) @ rot_y(rpy[1]) @ rot_x(rpy[0])
