"""Local solvers of the bilinear program (no certificate): the upper bounds of the search.

With the camera fixed the problem is convex in (alpha, t): a linear program (L1) or a
simplex-constrained least squares (L2); with alpha fixed it is convex in (camera, t). Sec. 4.3
refines the bound "within the rectangle" by descent; here the point found in a box is refined
by alternating the two convex steps over the whole space, which only ever lowers the upper
bound and so keeps the branch and bound's certificate valid (any feasible point is a valid
upper bound). Orthographic cameras (rows s R_12) are refined with the Shape* local solver
(Levenberg-Marquardt on SO(3) x c >= 0, shape_estimator.local.refine), iteratively reweighted
for L1.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog, nnls

from ..local import refine
from ..problem import NormalizedProblem, ShapeProblem
from ..rotations import rotation_from_two_rows
from .model import BilinearProblem


@dataclass(frozen=True)
class LocalPoint:
    camera: np.ndarray      # (6,) normalized units
    alpha: np.ndarray       # (m,)
    objective: float        # normalized objective


def orthographic_camera(camera) -> np.ndarray:
    """The closest camera s R_12 (orthonormal rows times the mean singular value), (6,)."""
    rows = np.asarray(camera, dtype=float).reshape(2, 3)
    singular = np.linalg.svd(rows, compute_uv=False)
    return (0.5 * singular.sum() * rotation_from_two_rows(rows)[:2]).ravel()


def fit_alpha(problem: BilinearProblem, camera) -> tuple[np.ndarray, float]:
    """argmin over alpha in the simplex (and t) for a fixed camera, and the objective."""
    images = problem.exemplar_images(camera).reshape(problem.num_exemplars, -1).T   # (2n, m)
    u = problem.image.reshape(-1)
    omega = problem.weights.reshape(-1)
    m = problem.num_exemplars
    if problem.norm == 'l2':
        # exact: the images and u are centred with the weights, so t = 0; sum(alpha) = 1 is
        # enforced by a heavily weighted row, then alpha is renormalized
        root = np.sqrt(omega)[:, None]
        design, target = images * root, u * root[:, 0]
        heavy = 1e4 * max(np.linalg.norm(design), 1.0)
        alpha, _ = nnls(np.vstack([design, heavy * np.ones((1, m))]), np.r_[target, heavy], maxiter=50 * m)
    else:
        entries = len(u)
        offsets = sp.csr_matrix((np.ones(entries), (np.arange(entries), np.arange(entries) % 2)), shape=(entries, 2))
        identity = sp.identity(entries, format='csr')
        equality = sp.vstack([sp.hstack([sp.csr_matrix(images), offsets, identity, -identity]),
                              sp.hstack([sp.csr_matrix(np.ones((1, m))), sp.csr_matrix((1, 2 + 2 * entries))])])
        cost = np.r_[np.zeros(m + 2), omega, omega]
        bounds = [(0, None)] * m + [(None, None)] * 2 + [(0, None)] * (2 * entries)
        result = linprog(cost, A_eq=equality.tocsc(), b_eq=np.r_[u, 1.0], bounds=bounds, method='highs')
        alpha = result.x[:m] if result.status == 0 else np.full(m, 1.0 / m)
    alpha = np.maximum(alpha, 0.0)
    alpha = alpha / alpha.sum() if alpha.sum() > 0 else np.full(m, 1.0 / m)
    return alpha, problem.objective(camera, alpha)


def fit_camera(problem: BilinearProblem, alpha) -> np.ndarray:
    """argmin over the (affine) camera and t for fixed alpha, (6,)."""
    shape = problem.shape(alpha)                        # (n, 3), centred
    rows = []
    for row in range(2):
        omega, u = problem.weights[:, row], problem.image[:, row]
        if problem.norm == 'l2':
            root = np.sqrt(omega)
            rows.append(np.linalg.lstsq(shape * root[:, None], u * root, rcond=None)[0])
        else:
            n = len(u)
            identity = sp.identity(n, format='csr')
            equality = sp.hstack([sp.csr_matrix(np.hstack([shape, np.ones((n, 1))])), identity, -identity])
            result = linprog(np.r_[np.zeros(4), omega, omega], A_eq=equality.tocsc(), b_eq=u,
                             bounds=[(None, None)] * 4 + [(0, None)] * (2 * n), method='highs')
            rows.append(result.x[:3] if result.status == 0 else np.zeros(3))
    return np.concatenate(rows)


def alternate(problem: BilinearProblem, camera, alpha=None, iterations: int = 30,
              tolerance: float = 1e-10) -> LocalPoint:
    """Alternating minimization (affine camera): alpha | camera, camera | alpha."""
    camera = np.asarray(camera, dtype=float).ravel()
    if alpha is None:
        alpha, value = fit_alpha(problem, camera)
    else:
        value = problem.objective(camera, alpha)
    best = LocalPoint(camera, np.asarray(alpha, dtype=float), value)
    for _ in range(iterations):
        camera = fit_camera(problem, best.alpha)
        alpha, value = fit_alpha(problem, camera)
        if value >= best.objective - tolerance * max(best.objective, 1e-300):
            if value < best.objective:
                best = LocalPoint(camera, alpha, value)
            break
        best = LocalPoint(camera, alpha, value)
    return best


def refine_orthographic(problem: BilinearProblem, camera, alpha, reweightings: int = 4) -> LocalPoint:
    """Local refinement over orthographic cameras s R_12 and alpha, via c = s alpha >= 0 and the
    Shape* Levenberg-Marquardt (eq. (11) of Yang & Carlone with alpha = 0 is the L2 objective);
    for L1, iteratively reweighted (weights w / max(|res_j|_1, floor))."""
    caller = problem.problem
    camera = orthographic_camera(camera)
    rows = problem.caller_camera(camera)
    scale = float(np.linalg.norm(rows[0]))
    start = LocalPoint(camera, np.asarray(alpha, dtype=float), problem.objective(camera, alpha))
    if scale <= 0:
        return start
    best = start
    weights = caller.weights.copy()
    rotation = rotation_from_two_rows(rows / scale)
    coefficients = scale * np.asarray(alpha, dtype=float)
    for _ in range(1 if problem.norm == 'l2' else reweightings):
        shape_problem = ShapeProblem.create(caller.keypoints, caller.basis, weights, 0.0, caller.sx, caller.sy)
        normalized = NormalizedProblem.from_problem(shape_problem)
        local = refine(normalized, normalized.to_normalized_coefficients(coefficients), rotation)
        rotation = local.rotation
        coefficients = normalized.to_caller_coefficients(local.coefficients)
        total = float(coefficients.sum())
        if total <= 0:
            break
        candidate_camera = problem.normalized_camera(total * rotation[:2]).ravel()
        candidate_alpha = coefficients / total
        value = problem.objective(candidate_camera, candidate_alpha)
        if value < best.objective:
            best = LocalPoint(candidate_camera, candidate_alpha, value)
        if problem.norm == 'l1':
            offset = problem.caller_offset(total * rotation[:2], candidate_alpha)
            residual = np.abs(problem.caller_residuals(total * rotation[:2], candidate_alpha, offset)).sum(axis=1)
            floor = 1e-6 * max(float(np.max(residual)), 1e-300)
            weights = caller.weights / np.maximum(residual, floor)
    return best


def improve(problem: BilinearProblem, camera, alpha, orthographic: bool) -> LocalPoint:
    """The refinement used for upper bounds: alternation (affine) or the orthographic refinement."""
    if orthographic:
        return refine_orthographic(problem, camera, alpha)
    return alternate(problem, camera, alpha)
