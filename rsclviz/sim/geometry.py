"""Small rotation and trajectory helpers (numpy, float64).

Conventions: rotation matrices R are [3, 3] with the body axes as columns (world_from_body);
axis-angle vectors are [3] (unit axis * angle, rad).
"""

from __future__ import annotations

import numpy as np


def rot6d(R: np.ndarray) -> np.ndarray:
    """6D rotation [6]: the first two columns of R, column-major (R00, R10, R20, R01, R11, R21)."""
    return np.concatenate([R[:, 0], R[:, 1]])


def rot_from_6d(v: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] from a 6D vector (Gram-Schmidt of the two columns)."""
    a, b = np.asarray(v[:3], float), np.asarray(v[3:6], float)
    x = a / np.linalg.norm(a)
    b = b - x * (x @ b)
    y = b / np.linalg.norm(b)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def axis_angle_from_rot(R: np.ndarray) -> np.ndarray:
    """Axis-angle [3] of a rotation matrix (angle in [0, pi])."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w  # first order: R ~ I + [w]x
    if np.pi - angle < 1e-6:
        # near pi: axis from the largest diagonal entry of (R + I) / 2
        M = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(M)))
        axis = M[:, k] / np.sqrt(max(M[k, k], 1e-12))
        return axis / np.linalg.norm(axis) * angle
    return w / (2.0 * np.sin(angle)) * angle


def rot_from_axis_angle(v: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] of an axis-angle vector [3] (Rodrigues)."""
    v = np.asarray(v, float)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def rot_z(angle: float) -> np.ndarray:
    """Rotation [3, 3] about the world z axis."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def slerp_rot(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    """Geodesic interpolation between two rotations, s in [0, 1]."""
    return rot_from_axis_angle(axis_angle_from_rot(R1 @ R0.T) * s) @ R0


def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """v scaled down to norm `limit` if it is longer (a new array), else v itself."""
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def min_jerk(s: float) -> float:
    """Minimum-jerk time scaling of s in [0, 1] (zero velocity and acceleration at both ends)."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def look_at_axes(pos: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Unit x and y axes [3] of a camera at `pos` looking at `target` (MuJoCo cameras look along
    their -z axis with +y up in the image; z = x cross y)."""
    pos, target, up = (np.asarray(a, float) for a in (pos, target, up))
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    return x, np.cross(x, fwd)


def look_at_xyaxes(pos: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` string of `look_at_axes`."""
    return " ".join(f"{v:.6f}" for v in np.concatenate(look_at_axes(pos, target, up)))


def fmt(v) -> str:
    """Space-separated MJCF vector."""
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))
