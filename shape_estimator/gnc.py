"""Shape#: outlier-robust shape reconstruction by graduated non-convexity (Yang & Carlone
2020, Sec. 6, Algorithm 1 and Sec. 13 of the supplementary material), and a robust local
baseline.

Shape# minimizes the truncated least squares problem eq. (27),
    sum_i rho_cbar(r_i) + alpha sum_k c_k,   rho_cbar(r) = min(r^2, cbar^2),
through the GNC surrogate eq. (A33) with control parameter mu: it alternates the weighted
least squares problem eq. (11) with fixed weights (the inner solver) and the closed-form
weight update eq. (A40), increasing mu until the weights are binary.
"""
from __future__ import annotations

import time

import numpy as np

from .certificate import Certificate
from .estimate import Estimate, estimate_from_normalized
from .local import altern, projection_jacobian
from .rotations import exp_so3
from .problem import NormalizedProblem, ProblemError, ShapeProblem, validate_basis, validate_parameters
from .shape_star import ShapeStar

INNER_SOLVERS = ('local', 'shape_star')
# Noise-bound multipliers of the continuation retried after a collapse (loose to exact).
COLLAPSE_RETRY_BOUND_FACTORS = (10.0, 3.0, 1.0)
# Altern iterations and Gauss-Newton steps of the local first solve (one Altern iteration from
# the mean shape gets close, Gauss-Newton converges). Measured (Sec. 7.1 K = 5 at 50-70 %
# outliers, 40 problems; car at 30 and 50 %, human at 30 %, 30 scenes each): 1 and 5 Altern
# iterations reach the same estimates, 1 in 10 % less time.
FIRST_ALTERN_ITERATIONS = 1
FIRST_GAUSS_NEWTON_STEPS = 10


def gnc_weights(residuals_sq: np.ndarray, noise_bound_sq: float, mu: float) -> np.ndarray:
    """The closed-form weight update eq. (A40) for the TLS surrogate eq. (A33)."""
    lower = mu / (mu + 1.0) * noise_bound_sq
    upper = (mu + 1.0) / mu * noise_bound_sq
    with np.errstate(over='ignore'):   # r = 0 gives inf here, replaced by 1 below
        weights = np.sqrt(noise_bound_sq * mu * (mu + 1.0) / np.maximum(residuals_sq, 1e-300)) - mu
    weights = np.where(residuals_sq <= lower, 1.0, weights)
    weights = np.where(residuals_sq >= upper, 0.0, weights)
    return np.clip(weights, 0.0, 1.0)


def initial_mu(residuals_sq: np.ndarray, noise_bound_sq: float) -> float:
    """mu_0 = cbar^2 / (2 r_max^2 - cbar^2): the surrogate is convex over all residuals seen
    (Yang et al., GNC, RA-L 2020). Large when every residual is already below cbar."""
    denominator = 2.0 * float(np.max(residuals_sq)) - noise_bound_sq
    return noise_bound_sq / denominator if denominator > 0 else 1e6


def tls_objective(residuals_sq: np.ndarray, noise_bound_sq: float, prior: np.ndarray) -> float:
    """eq. (27) without the lasso term, over the keypoints with nonzero prior weight."""
    return float(np.sum(np.where(prior > 0, np.minimum(residuals_sq, noise_bound_sq), 0.0)))


def gauss_newton_step(problem: ShapeProblem, rotation, coefficients, steps: int = 1):
    """Damped Gauss-Newton steps on eq. (11) (translation eliminated by eq. (15)) over
    (R, c >= 0), R <- exp([omega]_x) R: the warm-started inner solve of Shape#. One fused
    pass per step, in the caller's units, with Marquardt scaling; coefficients at 0 whose
    gradient pushes them out stay at 0. Never increases the objective. Returns (R, c, the N x 2
    residuals z_i - Pi R S_i - t* with the translation t* of eq. (15) for these weights)."""
    w, z, D, Pi = problem.weights, problem.keypoints, problem.basis, problem.projection
    K, N = D.shape[:2]
    flat_basis = D.reshape(K, 3 * N)
    share = w / w.sum()
    sqrt_w = np.sqrt(w)
    R, c = np.asarray(rotation, float), np.asarray(coefficients, float)

    def residuals(R, c):
        e = z - (c @ flat_basis).reshape(N, 3) @ (Pi @ R).T
        return e - share @ e                                            # eq. (15): optimal t removed

    def objective(e, c):
        return float(w @ np.einsum('ij,ij->i', e, e) + problem.alpha * np.sum(c))   # c >= 0

    e = residuals(R, c)
    value = objective(e, c)
    damping = 1e-4
    for _ in range(steps):
        rotated = (c @ flat_basis).reshape(N, 3) @ R.T                  # (N, 3): R S_i
        # centred like e (the translation of eq. (15) depends on R and c too)
        flat = projection_jacobian(D, rotated, Pi, R).reshape(N, -1)
        flat = (flat - share @ flat) * sqrt_w[:, None]
        jac = flat.reshape(2 * N, 3 + K)
        gram = jac.T @ jac
        gradient = jac.T @ (e * sqrt_w[:, None]).ravel()
        gradient[3:] += problem.alpha / 2.0
        free = np.ones(3 + K, dtype=bool)
        free[3:] = (c > 0) | (gradient[3:] < 0)
        reduced_gram, reduced_gradient = gram[free][:, free], gradient[free]
        scaling = np.diag(reduced_gram) + 1e-300
        for _ in range(8):
            step = np.zeros(3 + K)
            step[free] = np.linalg.solve(reduced_gram + damping * np.diag(scaling), -reduced_gradient)
            if -(reduced_gradient @ step[free] + 0.5 * step[free] @ reduced_gram @ step[free]) <= 1e-14 * value:
                return R, c, e   # converged: the model's decrease is at round-off level
            R_new = exp_so3(step[:3]) @ R
            c_new = np.maximum(c + step[3:], 0.0)
            e_new = residuals(R_new, c_new)
            value_new = objective(e_new, c_new)
            if value_new <= value:
                R, c, e, value = R_new, c_new, e_new, value_new
                damping = max(damping / 10.0, 1e-12)
                break
            damping *= 10.0
        else:
            break
    return R, c, e


class ShapeSharp:
    """Shape# (Algorithm 1): GNC-TLS around a weighted least squares solver, then Shape* on
    the final weights, whose certificate is the one reported.

    noise_bound: cbar of eq. (27), the largest inlier residual, in pixels.
    inner_solver: 'local' (default: damped Gauss-Newton warm-started from the previous iterate,
    gauss_newton_step, ``inner_iterations`` steps per GNC iteration; the weights change a
    little per iteration, so one step tracks the minimizer) or 'shape_star' (a Shape* solve at
    every iteration, as in the paper; slower). first_solver: the first iteration (all weights
    1) with 'local' (Altern from the mean shape + Gauss-Newton; default) or 'shape_star' (a
    global solve). Measured at 70 % outliers, K = 5, 20 seeded trials: the truth is reached in
    19 and 18 of 20 trials, the local start in a third of the time (README, Shape#).
    mu_growth (1.4) and the initial mu follow the authors' GNC settings: mu_0 makes the
    surrogate convex for the first residuals, and growth 1.4 trades speed against the risk of
    freezing weights too early. Stops when the weights are binary and the TLS cost no longer
    changes, or after max_iterations.
    retry_on_collapse: at high outlier rates GNC sometimes keeps only a near-minimal subset
    that the model fits exactly; it then runs again with a graduated noise bound
    (COLLAPSE_RETRY_BOUND_FACTORS) and keeps the lower TLS cost. A result that is still
    collapsed is returned uncertified, without the (slow, meaningless) final SDP.
    """

    name = 'shape_sharp'

    def __init__(self, basis, noise_bound: float, alpha: float = 0.0, sx: float = 1.0, sy: float = 1.0,
                 inner_solver: str = 'local', mu_growth: float = 1.4, max_iterations: int = 100,
                 tolerance: float = 1e-6, inlier_threshold: float = 0.5, retry_on_collapse: bool = True,
                 inner_iterations: int = 1, first_solver: str = 'local', **shape_star_options):
        self.basis = validate_basis(basis)
        if not (np.isfinite(noise_bound) and noise_bound > 0):
            raise ProblemError('noise_bound', f'must be a positive number of pixels, got {noise_bound}')
        if inner_solver not in INNER_SOLVERS:
            raise ProblemError('inner_solver', f'unknown inner solver {inner_solver!r}; choose one of {INNER_SOLVERS}')
        if not mu_growth > 1.0:
            raise ProblemError('mu_growth', f'must be > 1, got {mu_growth}')
        if max_iterations < 1:
            raise ProblemError('max_iterations', 'must be >= 1')
        if not 0.0 < inlier_threshold < 1.0:
            raise ProblemError('inlier_threshold', 'must be in (0, 1)')
        if inner_iterations < 1:
            raise ProblemError('inner_iterations', 'must be >= 1')
        if first_solver not in INNER_SOLVERS:
            raise ProblemError('first_solver', f'unknown solver {first_solver!r}; choose one of {INNER_SOLVERS}')
        self.first_solver = first_solver
        self.inner_iterations = int(inner_iterations)
        self.noise_bound = float(noise_bound)
        self.inner_solver = inner_solver
        self.mu_growth = float(mu_growth)
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        self.inlier_threshold = float(inlier_threshold)
        self.retry_on_collapse = bool(retry_on_collapse)
        self.certifier = ShapeStar(self.basis, alpha=alpha, sx=sx, sy=sy, **shape_star_options)
        self.alpha, self.sx, self.sy = self.certifier.alpha, self.certifier.sx, self.certifier.sy

    def solve(self, keypoints, weights=None) -> Estimate:
        problem = ShapeProblem.create(keypoints, self.basis, weights, self.alpha, self.sx, self.sy)
        return self.solve_problem(problem)

    def _inner(self, problem: ShapeProblem, gnc_weights_now, previous):
        """Weighted least squares eq. (A37) with the current weights: (R, c, residuals^2)."""
        weighted = ShapeProblem(problem.keypoints, problem.basis, problem.weights * gnc_weights_now,
                                problem.alpha, problem.sx, problem.sy)
        if self.inner_solver == 'shape_star' or (previous is None and self.first_solver == 'shape_star'):
            estimate = self.certifier.solve_problem(weighted)
            rotation, coefficients = estimate.rotation, estimate.coefficients
            translation = weighted.optimal_translation(rotation, coefficients)
            residuals = problem.residuals(rotation, translation, coefficients)
        elif previous is None:   # Altern from the mean shape, then Gauss-Newton
            normalized = NormalizedProblem.from_problem(weighted)
            coarse = altern(normalized, max_iterations=FIRST_ALTERN_ITERATIONS)
            rotation, coefficients, residuals = gauss_newton_step(
                weighted, coarse.rotation, normalized.to_caller_coefficients(coarse.coefficients),
                FIRST_GAUSS_NEWTON_STEPS)
        else:
            rotation, coefficients, residuals = gauss_newton_step(weighted, previous[0], previous[1],
                                                                  self.inner_iterations)
        return rotation, coefficients, np.sum(residuals ** 2, axis=1)

    def _gnc_pass(self, problem: ShapeProblem, noise_sq: float, weights, state):
        """Algorithm 1 from the given weights: inner solve, residuals, eq. (A40), mu growth.
        Returns (weights, state = (R, c), iterations, TLS cost eq. (27))."""
        prior = problem.weights
        mu = None
        previous_cost = cost = np.inf
        iterations = 0
        for iterations in range(1, self.max_iterations + 1):
            try:
                rotation, coefficients, residuals_sq = self._inner(problem, weights, state)
            except ProblemError:
                break   # too few keypoints keep weight: stop with the last iterate
            state = (rotation, coefficients)
            if mu is None:
                mu = initial_mu(residuals_sq[prior > 0], noise_sq)
            weights = np.where(prior > 0, gnc_weights(residuals_sq, noise_sq, mu), 0.0)
            cost = tls_objective(residuals_sq, noise_sq, prior)
            binary = np.all(np.minimum(weights, 1.0 - weights) < 1e-6)
            if binary and abs(previous_cost - cost) <= self.tolerance * max(cost, 1e-300):
                break
            previous_cost = cost
            mu *= self.mu_growth
        return weights, state, iterations, cost

    def _collapsed(self, problem: ShapeProblem, weights) -> bool:
        """GNC's typical failure at high outlier rates: it keeps a near-minimal subset that the
        K-shape model fits (almost) exactly. Suspect when the kept keypoints' 2 n equations exceed
        the K + 5 unknowns by less than max(4, (K + 5) / 2)."""
        kept = np.count_nonzero((weights > self.inlier_threshold) & (problem.weights > 0))
        unknowns = problem.num_shapes + 5
        return 2 * kept < unknowns + max(4, unknowns // 2)

    def graduated(self, problem: ShapeProblem):
        """Algorithm 1 with the collapse retry, without the final Shape* solve: (GNC weights,
        (R, c) in caller units, iterations). Also the GNC hypothesis of
        shape_estimator.perspective.CameraShapeSharp."""
        noise_sq = self.noise_bound ** 2
        weights, state, iterations, cost = self._gnc_pass(problem, noise_sq, np.ones_like(problem.weights), None)
        # A retry can only escape a collapse that the visible keypoints can: when even all of
        # them kept would be one (a car entering the image with 9 of its keypoints in view: 18
        # equations for K + 5 = 17 unknowns), no weights can, and the three passes of the retry
        # were two thirds of such a frame's solve (80 ms) for no other estimate (20 such car
        # frames of the stream benchmark: the same rotations without it).
        if (self.retry_on_collapse and self._collapsed(problem, weights)
                and not self._collapsed(problem, np.ones_like(problem.weights))):
            # Deterministic retry: graduate the noise bound too (continuation from a loose bound,
            # binarizing the weights between stages), and keep whichever result has the lower
            # TLS cost eq. (27).
            retry_weights, retry_state = np.ones_like(problem.weights), None
            for factor in COLLAPSE_RETRY_BOUND_FACTORS:
                retry_weights, retry_state, used, retry_cost = self._gnc_pass(
                    problem, noise_sq * factor ** 2, retry_weights, retry_state)
                iterations += used
                if factor != COLLAPSE_RETRY_BOUND_FACTORS[-1]:
                    retry_weights = np.where(retry_weights > self.inlier_threshold, 1.0, 0.0)
            if retry_state is not None and retry_cost < cost:
                weights, state, cost = retry_weights, retry_state, retry_cost
        return weights, state, iterations

    def solve_problem(self, problem: ShapeProblem) -> Estimate:
        start = time.perf_counter()
        weights, state, iterations = self.graduated(problem)
        inliers = (weights > self.inlier_threshold) & (problem.weights > 0)
        if self._collapsed(problem, weights):
            return self._uncertified(problem, weights, inliers, iterations, state, start,
                                     f'GNC kept {np.count_nonzero(inliers)} inliers, barely more than the '
                                     'unknowns: a near-exact fit of a few keypoints, not trusted')
        final_weights = np.where(inliers, 1.0, 0.0)
        return self._final_estimate(problem, final_weights, inliers, weights, iterations, state, start)

    def _uncertified(self, problem, weights, inliers, iterations, state, start, reason):
        """The last GNC iterate, reported with an honest 'not certified'."""
        kept = problem.weights * weights if np.any(problem.weights * weights > 0) else problem.weights
        normalized = NormalizedProblem.from_problem(ShapeProblem(
            problem.keypoints, problem.basis, kept, problem.alpha, problem.sx, problem.sy))
        return estimate_from_normalized(
            normalized, normalized.to_normalized_coefficients(state[1]), state[0],
            Certificate.none(reason), self.name, time.perf_counter() - start,
            inliers=inliers, weights=weights, iterations=iterations, inner_solver=self.inner_solver)

    def _final_estimate(self, problem, final_weights, inliers, weights, iterations, state, start):
        """Shape* on the final weights: its certificate is the one Shape# reports."""
        extra = dict(inliers=inliers, weights=weights, iterations=iterations,
                     inner_solver=self.inner_solver)
        try:
            final = ShapeProblem.create(problem.keypoints, problem.basis, problem.weights * final_weights,
                                        problem.alpha, problem.sx, problem.sy)
        except ProblemError as error:
            if state is None:
                raise
            return self._uncertified(problem, weights, inliers, iterations, state, start,
                                     f'too few inliers to certify ({error})')
        estimate = self.certifier.solve_problem(final, initial_guess=state)
        return Estimate(rotation=estimate.rotation, translation=estimate.translation,
                        coefficients=estimate.coefficients, objective=estimate.objective,
                        certificate=estimate.certificate, solver=self.name,
                        solve_time_s=time.perf_counter() - start, **extra)


class RobustAltern:
    """Baseline "Altern+Robust": Altern (alternating minimization from the mean shape) inside
    iteratively reweighted least squares for the robust L1 cost sum_i r_i, with weights
    1 / max(r_i, noise_bound) — the convex robust loss Zhou et al. (ref. [50]) use, here as
    IRLS. Local and certifies nothing; inliers are the keypoints with r_i <= noise_bound."""

    name = 'robust_altern'

    def __init__(self, basis, noise_bound: float, alpha: float = 0.0, sx: float = 1.0, sy: float = 1.0,
                 max_iterations: int = 30, tolerance: float = 1e-6):
        self.basis = validate_basis(basis)
        if not (np.isfinite(noise_bound) and noise_bound > 0):
            raise ProblemError('noise_bound', f'must be a positive number of pixels, got {noise_bound}')
        self.noise_bound = float(noise_bound)
        self.alpha, self.sx, self.sy = validate_parameters(alpha, sx, sy)
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)

    def solve(self, keypoints, weights=None) -> Estimate:
        problem = ShapeProblem.create(keypoints, self.basis, weights, self.alpha, self.sx, self.sy)
        return self.solve_problem(problem)

    def solve_problem(self, problem: ShapeProblem) -> Estimate:
        start = time.perf_counter()
        irls = np.ones_like(problem.weights)
        state = None
        previous = np.inf
        iterations = 0
        for iterations in range(1, self.max_iterations + 1):
            weighted = ShapeProblem(problem.keypoints, problem.basis, problem.weights * irls,
                                    problem.alpha, problem.sx, problem.sy)
            normalized = NormalizedProblem.from_problem(weighted)
            if state is None:
                local = altern(normalized, upper=np.inf)
            else:
                local = altern(normalized, normalized.to_normalized_coefficients(state[1]), state[0],
                               upper=np.inf, max_iterations=20)
            coefficients = normalized.to_caller_coefficients(local.coefficients)
            state = (local.rotation, coefficients)
            translation = weighted.optimal_translation(local.rotation, coefficients)
            residuals = np.linalg.norm(problem.residuals(local.rotation, translation, coefficients), axis=1)
            cost = float(np.sum(problem.weights * residuals))
            irls = 1.0 / np.maximum(residuals, self.noise_bound)
            if abs(previous - cost) <= self.tolerance * max(cost, 1e-300):
                break
            previous = cost
        inliers = (residuals <= self.noise_bound) & (problem.weights > 0)
        # Report in the last reweighted problem, so that outliers do not drag the translation.
        return estimate_from_normalized(
            normalized, local.coefficients, local.rotation,
            Certificate.none('local solver: no certificate'), self.name, time.perf_counter() - start,
            inliers=inliers, weights=irls / np.max(irls), iterations=iterations)
