"""Small rotation helpers shared by the solvers."""
from __future__ import annotations

import math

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
    x, y, z = (float(value) for value in np.asarray(omega, dtype=float).reshape(3))
    theta_sq = x * x + y * y + z * z
    theta = math.sqrt(theta_sq)
    if not math.isfinite(theta):                 # as numpy would: no rotation, NaN throughout
        return np.full((3, 3), np.nan)
    # I + a [w]_x + b [w]_x^2 with [w]_x^2 = w w^T - theta^2 I, written out (this is called in
    # every step of the solvers' inner loops); below 1e-12 rad, I + [w]_x.
    a, b = (1.0, 0.0) if theta < 1e-12 else (math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta_sq)
    return np.array([[1.0 + b * (x * x - theta_sq), b * x * y - a * z, b * x * z + a * y],
                     [b * x * y + a * z, 1.0 + b * (y * y - theta_sq), b * y * z - a * x],
                     [b * x * z - a * y, b * y * z + a * x, 1.0 + b * (z * z - theta_sq)]])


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
