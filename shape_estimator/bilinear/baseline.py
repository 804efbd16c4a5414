"""The traditional baseline of Sec. 4.3 / 6.1: linear regression followed by SVD.

Substituting beta_qi = a_q alpha_i (q = 3 r + k over both camera rows) makes the image linear in
beta; the weighted linear least squares of eq. (11) is solved on centred data (the offset is
not part of the regression), beta is arranged as a 6 x m matrix and its rank-1 part
sigma_1 u_1 v_1^T gives the camera and the coefficients up to a common factor. Sec. 6.1 fixes
the sign and scale by demanding alpha >= 0 and, after the fit, sum(alpha) = 1: here
alpha = v_1 / sum(v_1) (sum 1, and the sign making most of the weight positive), then negative
entries are set to 0 and alpha renormalized; the camera is sigma_1 u_1 sum(v_1) (so that
camera alpha^T reproduces the rank-1 matrix before the clipping) and the offset is the
least-squares offset of that camera and alpha. With fewer visible keypoints than 3 m the
regression is underdetermined and the minimum-norm solution is used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..problem import ShapeProblem
from .model import BilinearProblem


@dataclass(frozen=True)
class BilinearFit:
    """camera (2, 3): rows in row-scaled image units (pixels when sx = sy = 1) per model unit,
    so that keypoints ~ diag(sx, sy) camera S(alpha) + offset; offset (2,) pixels; alpha (m,)."""

    camera: np.ndarray
    offset: np.ndarray
    alpha: np.ndarray


def svd_normalized(problem: BilinearProblem) -> tuple[np.ndarray, np.ndarray]:
    """eq. (11) + SVD on a normalized problem: (camera (6,), alpha (m,)) in normalized units."""
    X, u, omega = problem.exemplars, problem.image, problem.weights
    m, n, _ = X.shape
    design = X.transpose(1, 2, 0).reshape(n, 3 * m)            # column k m + i: X_ijk
    beta = np.empty((6, m))
    for row in range(2):
        root = np.sqrt(omega[:, row])
        solution = np.linalg.lstsq(design * root[:, None], u[:, row] * root, rcond=None)[0]
        beta[3 * row:3 * row + 3] = solution.reshape(3, m)
    left, singular, right = np.linalg.svd(beta, full_matrices=False)
    v = right[0]
    total = float(v.sum())
    if abs(total) < 1e-9 * np.abs(v).sum():                  # no usable sign: fall back to |v|
        v = np.abs(v)
        total = float(v.sum())
    camera = singular[0] * left[:, 0] * total
    alpha = np.maximum(v / total, 0.0)
    alpha = alpha / alpha.sum() if alpha.sum() > 0 else np.full(m, 1.0 / m)
    return camera, alpha


def linear_regression_svd(keypoints, basis, weights=None, sx: float = 1.0, sy: float = 1.0) -> BilinearFit:
    """The baseline of Sec. 6.1 on caller inputs (keypoints N x 2 pixels, basis K x N x 3,
    weights N, 0 = missing)."""
    problem = BilinearProblem.create(ShapeProblem.create(keypoints, basis, weights, 0.0, sx, sy), 'l2')
    camera, alpha = svd_normalized(problem)
    caller_camera = problem.caller_camera(camera)
    return BilinearFit(caller_camera, problem.caller_offset(caller_camera, alpha), alpha)
