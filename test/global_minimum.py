"""An independent upper estimate of the global minimum of eq. (11) (with its optional shape
prior), for checking certificates without the moment relaxation: for a fixed rotation the
problem is a convex least squares in c >= 0 (the translation eliminated by centring, the
prior's ridge as extra rows), solved exactly by NNLS; the rotation is searched by many random
starts and the best few polished by Nelder-Mead on the rotation vector. A certificate's lower
bound must not exceed the value found, and a certified objective must not lie above it by
more than the gap."""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize, nnls

from shape_estimator.problem import ShapeProblem
from shape_estimator.rotations import exp_so3, random_rotation


def coefficients_for(problem: ShapeProblem, rotation) -> tuple[np.ndarray, float]:
    """argmin over c >= 0 (and t) of the problem's objective at this rotation, and its value."""
    w = problem.weights
    visible = w > 0
    mean = (w / w.sum())
    z = problem.keypoints - mean @ problem.keypoints
    basis = problem.basis - np.einsum('n,knd->kd', mean, problem.basis)[:, None, :]
    projected = np.einsum('knd,ed->kne', basis, problem.projection @ rotation)      # (K, N, 2)
    sqrt_w = np.sqrt(w[visible])[:, None]
    A = (projected[:, visible] * sqrt_w[None]).reshape(problem.num_shapes, -1).T
    b = (z[visible] * sqrt_w).ravel()
    if problem.prior_weight > 0:
        root = np.sqrt(problem.prior_weight)
        A = np.vstack([A, root * np.eye(problem.num_shapes)])
        b = np.concatenate([b, root * problem.prior_centre])
    if problem.alpha > 0:   # alpha . c on c >= 0: complete the square, A^T A c - A^T b + alpha / 2
        gram = A.T @ A
        chol = np.linalg.cholesky(gram + 1e-12 * np.trace(gram) * np.eye(len(gram)))
        A, b = chol.T, np.linalg.solve(chol, A.T @ b - problem.alpha / 2.0)
    c, _ = nnls(A, b, maxiter=50 * problem.num_shapes)
    translation = problem.optimal_translation(rotation, c)
    return c, problem.objective(rotation, translation, c)


def brute_force_minimum(problem: ShapeProblem, rng: np.random.Generator, starts: int = 3000,
                        polished: int = 6, extra_rotations=()) -> tuple[float, np.ndarray]:
    """(the lowest objective found, its rotation)."""
    rotations = [random_rotation(rng) for _ in range(starts)] + [np.asarray(r, float) for r in extra_rotations]
    values = np.array([coefficients_for(problem, R)[1] for R in rotations])
    best_value, best_rotation = np.inf, None
    for index in np.argsort(values)[:polished]:
        base = rotations[index]
        result = minimize(lambda v: coefficients_for(problem, exp_so3(v) @ base)[1], np.zeros(3),
                          method='Nelder-Mead', options=dict(xatol=1e-9, fatol=1e-12, maxiter=600))
        if result.fun < best_value:
            best_value, best_rotation = float(result.fun), exp_so3(result.x) @ base
    return best_value, best_rotation
