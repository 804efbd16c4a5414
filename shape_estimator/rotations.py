"""Small rotation helpers shared by the solvers."""
from __future__ import annotations

import numpy as np


def project_to_so3(matrix) -> np.ndarray:
    """Closest rotation in Frobenius norm (SVD with the determinant fixed to +1)."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=float).reshape(3, 3))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def rotation_from_two_rows(rows) -> np.ndarray:
    """Rotation whose first two rows are the orthonormal projection of a 2 x 3 matrix."""
    u, _, vt = np.linalg.svd(np.asarray(rows, dtype=float), full_matrices=False)
    top = u @ vt
    return np.vstack([top, np.cross(top[0], top[1])])


def exp_so3(omega) -> np.ndarray:
    """Rodrigues' formula: the rotation exp([omega]_x)."""
    omega = np.asarray(omega, dtype=float)
    theta = float(np.linalg.norm(omega))
    k = np.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + np.sin(theta) / theta * k + (1 - np.cos(theta)) / theta ** 2 * k @ k


def rotation_angle_deg(rotation_a, rotation_b) -> float:
    """Geodesic distance between two rotations, in degrees."""
    relative = np.asarray(rotation_a).T @ np.asarray(rotation_b)
    # atan2 of sine and cosine stays accurate near 0 and 180 degrees, where arccos does not.
    sine = np.linalg.norm([relative[2, 1] - relative[1, 2], relative[0, 2] - relative[2, 0],
                           relative[1, 0] - relative[0, 1]]) / 2.0
    cosine = (np.trace(relative) - 1.0) / 2.0
    return float(np.degrees(np.arctan2(sine, cosine)))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation uniformly distributed on SO(3) (from a uniform unit quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
