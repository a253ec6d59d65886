"""Rigid poses: quaternions (x, y, z, w) and rotation matrices, in numpy (one implementation of each)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) (normalised here) -> (3, 3) rotation matrix."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix (columns: the rotated x, y, z axes) -> (4,) quaternion (x, y, z, w)."""
    return Rotation.from_matrix(np.asarray(rot, dtype=np.float64)).as_quat()


def rotation_about(axis: str, angle_deg: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_deg`` about the coordinate axis ``"x"``, ``"y"`` or ``"z"``."""
    return Rotation.from_euler(axis, angle_deg, degrees=True).as_matrix()


def to_frame(p_world: np.ndarray, frame_pos: np.ndarray, frame_quat: np.ndarray) -> np.ndarray:
    """(3,) point in the world -> the same point in the frame at (``frame_pos``, ``frame_quat``)."""
    return quat_to_matrix(frame_quat).T @ (np.asarray(p_world) - np.asarray(frame_pos))
