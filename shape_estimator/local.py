"""Local solvers for the translation-free problem (12) in normalized units.

They are fast and certify nothing. Shape* uses :func:`refine` to polish its rounded
solution; Shape# can use them as its inner solver; the benchmarks use :func:`altern` as
the "Altern" baseline of Zhou et al. (alternating minimization from the mean shape,
ref. [49] of Yang & Carlone 2020); :class:`Altern` is that baseline as a registered solver.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear

from .certificate import Certificate
from .estimate import Estimate, estimate_from_normalized
from .problem import NormalizedProblem, ShapeProblem, validate_basis, validate_parameters
from .rotations import exp_so3, random_rotation, rotation_from_two_rows


@dataclass(frozen=True)
class LocalSolution:
    coefficients: np.ndarray   # normalized units
    rotation: np.ndarray
    objective: float           # f_n
    iterations: int


def _shape(problem: NormalizedProblem, coefficients) -> np.ndarray:
    return np.tensordot(coefficients, problem.basis, axes=1)


def solve_coefficients(problem: NormalizedProblem, rotation, upper=np.inf) -> np.ndarray:
    """argmin over 0 <= c <= upper of f_n(c, R) for fixed R: a bounded least squares (NNLS).

    The lasso term and the shape prior are folded in by completing the square: with
    A^T A + Lambda = L L^T,
    ||A c - b||^2 + alpha . c + (c - m)^T Lambda (c - m)
        = ||L^T c - L^{-1} (A^T b + Lambda m - alpha / 2)||^2 + const.
    """
    sqrt_w = np.sqrt(problem.weights)[:, None]
    columns = np.einsum('knd,ed->kne', problem.basis, problem.projection @ rotation)   # (K, N, 2)
    A = (columns * sqrt_w[None]).reshape(problem.num_shapes, -1).T
    b = (problem.keypoints * sqrt_w).ravel()
    gram = A.T @ A
    linear = A.T @ b - problem.alpha / 2.0
    if problem.prior_weight is not None:
        gram += np.diag(problem.prior_weight)
        linear += problem.prior_weight * problem.prior_mean
    gram += np.eye(len(gram)) * (1e-12 * np.trace(gram) / len(gram) + 1e-300)
    chol = np.linalg.cholesky(gram)
    target = np.linalg.solve(chol, linear)
    upper_bounds = np.broadcast_to(np.asarray(upper, float), (problem.num_shapes,))
    return lsq_linear(chol.T, target, bounds=(np.zeros(problem.num_shapes), upper_bounds),
                      method='bvls').x


def project_rotation(problem: NormalizedProblem, coefficients) -> np.ndarray:
    """The R step of Altern: unconstrained 2 x 3 least squares for Pi R, projected to SO(3)."""
    shape = _shape(problem, coefficients)                   # (N, 3)
    w = problem.weights
    cross = (w[:, None] * problem.keypoints).T @ shape      # 2 x 3
    second = (w[:, None] * shape).T @ shape                 # 3 x 3
    rows = cross @ np.linalg.pinv(second)
    rows /= np.diag(problem.projection)[:2, None]
    return rotation_from_two_rows(rows)


def mean_shape_coefficients(problem: NormalizedProblem) -> np.ndarray:
    """Normalized coefficients of the caller's mean shape, c_k = 1 / K."""
    return problem.to_normalized_coefficients(np.full(problem.num_shapes, 1.0 / problem.num_shapes))


def altern(problem: NormalizedProblem, coefficients=None, rotation=None, upper=np.inf,
           max_iterations: int = 200, tolerance: float = 1e-10) -> LocalSolution:
    """Alternating minimization: R by projection, c by NNLS, from the mean shape by default."""
    c = mean_shape_coefficients(problem) if coefficients is None else np.asarray(coefficients, float)
    c = np.clip(c, 0.0, upper)
    R = project_rotation(problem, c) if rotation is None else np.asarray(rotation, float)
    previous = problem.objective(R, c)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        c = solve_coefficients(problem, R, upper)
        R = project_rotation(problem, c)
        value = problem.objective(R, c)
        if previous - value <= tolerance * max(abs(previous), 1e-300):
            break
        previous = value
    return LocalSolution(c, R, problem.objective(R, c), iterations)


def projection_jacobian(basis, rotated, projection, rotation) -> np.ndarray:
    """(N, 2, 3 + K): the Jacobian of the residuals e_i = z_i - Pi R S_i in (omega, c) for the
    perturbation R <- exp([omega]_x) R, with ``rotated`` = R S_i (N x 3) and Pi diagonal:
    d(Pi [omega]_x R S_i)/d omega = -Pi [R S_i]_x, so de_i/d omega = Pi [R S_i]_x (the first two
    rows of the skew matrix), and de_i/dc_k = -Pi R D_ki."""
    K, N = basis.shape[:2]
    sx, sy = projection[0, 0], projection[1, 1]
    jac = np.zeros((N, 2, 3 + K))
    jac[:, 0, 1], jac[:, 0, 2] = -sx * rotated[:, 2], sx * rotated[:, 1]
    jac[:, 1, 0], jac[:, 1, 2] = sy * rotated[:, 2], -sy * rotated[:, 0]
    jac[:, :, 3:] = -(basis.reshape(K * N, 3) @ (projection @ rotation).T).reshape(K, N, 2).transpose(1, 2, 0)
    return jac


def _jacobian(problem: NormalizedProblem, coefficients, rotation):
    """Weighted residuals e_i = sqrt(w_i) (z_i - Pi R S_i) and their Jacobian in (omega, c),
    for the perturbation R <- exp([omega]_x) R; with a shape prior, its K residuals
    sqrt(lambda_k) (c_k - m_k) after them."""
    sqrt_w = np.sqrt(problem.weights)
    Pi = problem.projection
    K = problem.num_shapes
    rotated = _shape(problem, coefficients) @ rotation.T                     # (N, 3): R S_i
    residuals = ((problem.keypoints - rotated @ Pi.T) * sqrt_w[:, None]).ravel()
    jac = (projection_jacobian(problem.basis, rotated, Pi, rotation) * sqrt_w[:, None, None]).reshape(-1, 3 + K)
    if problem.prior_weight is not None:
        sqrt_lam = np.sqrt(problem.prior_weight)
        prior_jac = np.zeros((K, 3 + K))
        prior_jac[:, 3:] = np.diag(sqrt_lam)
        residuals = np.concatenate([residuals, sqrt_lam * (np.asarray(coefficients, float) - problem.prior_mean)])
        jac = np.vstack([jac, prior_jac])
    return residuals, jac


def box_quadratic_minimum(gram, gradient, lower, upper):
    """argmin_d 0.5 d^T G d + g . d subject to lower <= d <= upper (lower <= 0 <= upper, entries
    may be infinite), G positive definite, by the primal active-set method (Nocedal & Wright,
    Alg. 16.3) from d = 0: free variables solve the reduced Newton system; a step that would
    leave the box stops at the first bound it meets, which joins the working set; a bound leaves
    it when its multiplier says the objective decreases inside the box. Exact to round-off, and
    a few iterations for n = 3 + K (a variant that clipped every violated variable at once
    cycled up to its iteration cap on some car problems, 0.3 s per refine)."""
    n = len(gradient)
    x = np.zeros(n)
    at_lower, at_upper = lower >= 0.0, upper <= 0.0
    for _ in range(10 * n + 10):
        working = at_lower | at_upper
        free = np.flatnonzero(~working)
        if len(free):
            bound = np.flatnonzero(working)
            rhs = -gradient[free]
            if len(bound):
                rhs = rhs - gram[np.ix_(free, bound)] @ x[bound]
            step = np.linalg.solve(gram[np.ix_(free, free)], rhs) - x[free]
            # the largest fraction of the step that stays in the box, and the bound that limits it
            room = np.where(step < 0, lower[free], upper[free]) - x[free]
            moving = step != 0
            ratios = np.full(len(free), np.inf)
            ratios[moving] = np.maximum(room[moving] / step[moving], 0.0)
            blocking = int(np.argmin(ratios))
            if ratios[blocking] < 1.0:
                x[free] += ratios[blocking] * step
                index = free[blocking]
                if step[blocking] < 0:
                    at_lower[index], x[index] = True, lower[index]
                else:
                    at_upper[index], x[index] = True, upper[index]
                continue
            x[free] += step
        multiplier = gram @ x + gradient
        # at a lower bound the multiplier must be >= 0, at an upper bound <= 0
        wrong = np.where(at_lower, -multiplier, 0.0) + np.where(at_upper, multiplier, 0.0)
        worst = int(np.argmax(wrong))
        if wrong[worst] <= 1e-14 * (np.abs(multiplier).max() + 1e-300):
            return x
        at_lower[worst] = at_upper[worst] = False
    return np.clip(x, lower, upper)


def refine(problem: NormalizedProblem, coefficients, rotation, upper=np.inf,
           max_iterations: int = 100, tolerance: float = 1e-14) -> LocalSolution:
    """Levenberg-Marquardt on SO(3) x [0, upper]^K from a starting point; never increases f_n.

    Each step solves the bounded damped Gauss-Newton problem
        min ||e + J d||^2 + a . d + lam ||d||^2   (a = lasso gradient), -c <= d_c <= upper - c
    with the perturbation R <- exp([d_omega]_x) R.
    """
    K = problem.num_shapes
    c = np.clip(np.asarray(coefficients, float), 0.0, upper)
    R = np.asarray(rotation, float)
    value = problem.objective(R, c)
    linear = np.concatenate([np.zeros(3), problem.alpha])
    upper_c = np.broadcast_to(np.asarray(upper, float), (K,))
    damping = 1e-6
    iterations = 0
    residuals, jac = _jacobian(problem, c, R)
    for iterations in range(1, max_iterations + 1):
        gram = jac.T @ jac
        gram_scale = max(float(np.max(np.diag(gram))), 1e-300)
        gradient = jac.T @ residuals + linear / 2.0
        lower = np.concatenate([np.full(3, -np.inf), -c])
        upper_step = np.concatenate([np.full(3, np.inf), upper_c - c])
        step = box_quadratic_minimum(gram + damping * gram_scale * np.eye(3 + K), gradient, lower, upper_step)
        # The Gauss-Newton model's decrease for this step: at round-off level the point is
        # stationary (rejected steps there would only raise the damping, up to 20 of them).
        predicted = -float(gradient @ step + 0.5 * step @ gram @ step)
        if predicted <= tolerance * max(value, 1e-300):
            break
        c_new = np.clip(c + step[3:], 0.0, upper_c)
        R_new = exp_so3(step[:3]) @ R
        value_new = problem.objective(R_new, c_new)
        if value_new <= value:
            improvement = value - value_new
            c, R, value = c_new, R_new, value_new
            damping = max(damping / 10.0, 1e-12)
            if improvement <= tolerance * max(value, 1e-300) or np.linalg.norm(step) < 1e-13:
                break
            if iterations < max_iterations:   # (the last iteration needs no new Jacobian)
                residuals, jac = _jacobian(problem, c, R)
        else:
            damping *= 10.0
            if damping > 1e8:
                break
    return LocalSolution(c, R, value, iterations)


def multistart(problem: NormalizedProblem, starts: int, rng: np.random.Generator,
               upper=np.inf) -> LocalSolution:
    """Best of Altern + refine from random rotations (and from the mean shape)."""
    best = None
    for start in range(starts):
        rotation = None if start == 0 else random_rotation(rng)
        coarse = altern(problem, rotation=rotation, upper=upper, max_iterations=50)
        solution = refine(problem, coarse.coefficients, coarse.rotation, upper=upper)
        if best is None or solution.objective < best.objective:
            best = solution
    return best


class Altern:
    """Baseline "Altern" (Zhou et al., ref. [49] of Yang & Carlone 2020): alternating
    minimization of eq. (11) from the mean shape, R by projection and c by NNLS, then a
    Levenberg-Marquardt polish. Local: it certifies nothing."""

    name = 'altern'

    def __init__(self, basis, alpha: float = 0.0, sx: float = 1.0, sy: float = 1.0,
                 max_iterations: int = 200):
        self.basis = validate_basis(basis)
        self.alpha, self.sx, self.sy = validate_parameters(alpha, sx, sy)
        self.max_iterations = int(max_iterations)

    def solve(self, keypoints, weights=None) -> Estimate:
        problem = ShapeProblem.create(keypoints, self.basis, weights, self.alpha, self.sx, self.sy)
        return self.solve_problem(problem)

    def solve_problem(self, problem: ShapeProblem) -> Estimate:
        start = time.perf_counter()
        normalized = NormalizedProblem.from_problem(problem)
        coarse = altern(normalized, upper=np.inf, max_iterations=self.max_iterations)
        local = refine(normalized, coarse.coefficients, coarse.rotation, upper=np.inf)
        return estimate_from_normalized(normalized, local.coefficients, local.rotation,
                                        Certificate.none('local solver: no certificate'), self.name,
                                        time.perf_counter() - start, iterations=coarse.iterations)
