"""Problem types for shape reconstruction from 2D keypoints, their validation, and the
translation elimination and normalization that every solver shares.

The caller's problem is eq. (11) of Yang & Carlone (2020):

    min_{c >= 0, t, R in SO(3)}  sum_i w_i || z_i - Pi R (sum_k c_k B_ki) - t ||^2 + alpha sum_k c_k

with keypoints z_i in pixels, weights w_i >= 0 (0 = missing), basis shapes B_k (K x N x 3)
and the weak-perspective projection Pi = [[s_x, 0, 0], [0, s_y, 0]] (eq. (10)); optionally
plus a shape prior lambda ||c - c_bar||^2 (a ridge toward a mean shape: the prior that the
camera pipeline fits its estimates with, so that what is certified is the problem it solves).
The prior is a quadratic in c, so the order-2 moment relaxation represents it exactly
(relaxation.py), and it makes the problem strictly convex in the coefficients, which the
nearly collinear exemplar bases are not.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class ProblemError(ValueError):
    """Invalid input. ``field`` names the offending input (keypoints, basis, weights, ...)."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f'{field_name}: {message}')
        self.field = field_name


def _finite_array(value, field_name: str, ndim: int) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise ProblemError(field_name, f'not a numeric array ({error})') from None
    if array.size == 0:
        raise ProblemError(field_name, 'is empty')
    if array.ndim != ndim:
        raise ProblemError(field_name, f'expected {ndim} dimensions, got shape {array.shape}')
    if not np.all(np.isfinite(array)):
        raise ProblemError(field_name, 'contains NaN or Inf')
    return array


def validate_basis(basis) -> np.ndarray:
    """Return the basis as a float array (K, N, 3), or raise ProblemError('basis', ...)."""
    array = _finite_array(basis, 'basis', 3)
    if array.shape[2] != 3:
        raise ProblemError('basis', f'expected shape (K, N, 3), got {array.shape}')
    if array.shape[0] < 1:
        raise ProblemError('basis', 'needs at least one basis shape (K >= 1)')
    if array.shape[1] < 3:
        raise ProblemError('basis', f'needs at least 3 keypoints, got N = {array.shape[1]}')
    spread = np.max(np.linalg.norm(array - array.mean(axis=1, keepdims=True), axis=2), axis=1)
    degenerate = np.flatnonzero(spread <= 1e-12 * max(1.0, float(np.max(np.abs(array)))))
    if degenerate.size:
        raise ProblemError('basis', f'basis shape {int(degenerate[0])} has all keypoints at one point')
    return array


def validate_parameters(alpha: float, sx: float, sy: float) -> tuple[float, float, float]:
    """Check the lasso weight alpha >= 0 and the scales s_x, s_y > 0 of eq. (10)."""
    values = {}
    for name, value in (('alpha', alpha), ('sx', sx), ('sy', sy)):
        try:
            values[name] = float(value)
        except (TypeError, ValueError):
            raise ProblemError(name, f'must be a number, got {value!r}') from None
        if not np.isfinite(values[name]):
            raise ProblemError(name, 'must be finite')
    if values['alpha'] < 0:
        raise ProblemError('alpha', f'must be >= 0, got {alpha}')
    for name in ('sx', 'sy'):
        if values[name] <= 0:
            raise ProblemError(name, f'weak-perspective scales must be > 0, got {values[name]}')
    return values['alpha'], values['sx'], values['sy']


def minimum_visible_keypoints(num_shapes: int) -> int:
    """Fewest keypoints with nonzero weight that determine the unknowns.

    Each keypoint gives two scalar equations; the unknowns are K coefficients, a rotation
    (3 degrees of freedom) and a 2D translation: 2 n >= K + 5, and never fewer than 3.
    """
    return max(3, (num_shapes + 5 + 1) // 2)


@dataclass(frozen=True)
class ShapeProblem:
    """A validated instance of eq. (11). Build it with :meth:`create`."""

    keypoints: np.ndarray          # (N, 2) pixels
    basis: np.ndarray              # (K, N, 3) caller's units (metres for shipped models)
    weights: np.ndarray            # (N,) >= 0; 0 marks a missing keypoint
    alpha: float = 0.0             # lasso weight of eq. (11)
    sx: float = 1.0                # weak-perspective scales of eq. (10)
    sy: float = 1.0
    prior_weight: float = 0.0      # lambda of the shape prior lambda ||c - prior_mean||^2 (0: none)
    prior_mean: np.ndarray | None = None   # (K,) c_bar, caller units; None: 0

    @property
    def num_shapes(self) -> int:
        return self.basis.shape[0]

    @property
    def num_keypoints(self) -> int:
        return self.basis.shape[1]

    @property
    def projection(self) -> np.ndarray:
        """Pi of eq. (10), 2 x 3."""
        return np.array([[self.sx, 0.0, 0.0], [0.0, self.sy, 0.0]])

    @property
    def prior_centre(self) -> np.ndarray:
        """c_bar of the shape prior, (K,)."""
        return np.zeros(self.num_shapes) if self.prior_mean is None else np.asarray(self.prior_mean, float)

    def prior(self, coefficients) -> float:
        """lambda ||c - c_bar||^2."""
        if self.prior_weight == 0.0:
            return 0.0
        return float(self.prior_weight * np.sum((np.asarray(coefficients, float) - self.prior_centre) ** 2))

    @classmethod
    def create(cls, keypoints, basis, weights=None, alpha: float = 0.0,
               sx: float = 1.0, sy: float = 1.0, prior_weight: float = 0.0, prior_mean=None) -> 'ShapeProblem':
        basis = validate_basis(basis)
        num_shapes, num_points, _ = basis.shape
        keypoints = _finite_array(keypoints, 'keypoints', 2)
        if keypoints.shape != (num_points, 2):
            raise ProblemError('keypoints', f'expected shape ({num_points}, 2) to match the basis '
                               f'(N = {num_points}), got {keypoints.shape}')
        if weights is None:
            weights = np.ones(num_points)
        weights = _finite_array(weights, 'weights', 1)
        if weights.shape != (num_points,):
            raise ProblemError('weights', f'expected {num_points} weights, got {weights.shape[0]}')
        if np.any(weights < 0):
            raise ProblemError('weights', 'must be >= 0')
        visible = weights > 0
        if not np.any(visible):
            raise ProblemError('weights', 'all weights are zero: no keypoint is visible')
        needed = minimum_visible_keypoints(num_shapes)
        if np.count_nonzero(visible) < needed:
            raise ProblemError('weights', f'{np.count_nonzero(visible)} keypoints with nonzero weight, '
                               f'but {needed} are needed to determine {num_shapes + 5} unknowns')
        visible_points = keypoints[visible]
        spread = np.max(np.linalg.norm(visible_points - visible_points.mean(axis=0), axis=1))
        if spread <= 1e-9 * max(1.0, float(np.max(np.abs(visible_points)))):
            raise ProblemError('keypoints', 'all visible keypoints are at one point')
        alpha, sx, sy = validate_parameters(alpha, sx, sy)
        try:
            prior_weight = float(prior_weight)
        except (TypeError, ValueError):
            raise ProblemError('prior_weight', f'must be a number, got {prior_weight!r}') from None
        if not (np.isfinite(prior_weight) and prior_weight >= 0):
            raise ProblemError('prior_weight', f'must be finite and >= 0, got {prior_weight}')
        if prior_mean is not None:
            prior_mean = _finite_array(prior_mean, 'prior_mean', 1)
            if prior_mean.shape != (num_shapes,):
                raise ProblemError('prior_mean', f'expected {num_shapes} coefficients, got {prior_mean.shape[0]}')
        return cls(keypoints, basis, weights, alpha, sx, sy, prior_weight, prior_mean)

    def shape(self, coefficients) -> np.ndarray:
        """S = sum_k c_k B_k, (N, 3)."""
        return np.tensordot(np.asarray(coefficients, dtype=float), self.basis, axes=1)

    def residuals(self, rotation, translation, coefficients) -> np.ndarray:
        """Per-keypoint reprojection residual vectors z_i - Pi R S_i - t, (N, 2)."""
        projected = self.shape(coefficients) @ (self.projection @ rotation).T
        return self.keypoints - projected - np.asarray(translation)

    def objective(self, rotation, translation, coefficients) -> float:
        """The value of eq. (11), plus the shape prior."""
        residuals = self.residuals(rotation, translation, coefficients)
        return float(np.sum(self.weights * np.sum(residuals ** 2, axis=1))
                     + self.alpha * np.sum(np.abs(coefficients)) + self.prior(coefficients))

    def optimal_translation(self, rotation, coefficients) -> np.ndarray:
        """eq. (15): t* = z_bar^w - Pi R (sum_k c_k B_bar_k^w)."""
        w = self.weights / self.weights.sum()
        z_bar = w @ self.keypoints
        shape_bar = w @ self.shape(coefficients)
        return z_bar - self.projection @ rotation @ shape_bar


@dataclass(frozen=True)
class NormalizedProblem:
    """The translation-free problem (12) in normalized units (Theorem 4 and Sec. 5.1).

    Keypoints are centred on their weighted centroid (eq. (13)) and divided by
    ``keypoint_scale`` so that the visible ones lie in the unit circle; each basis shape is
    centred (eq. (14)) and scaled so that the coefficient box 0 <= c_n <= 1 of eq. (18)
    corresponds to 0 <= c_k <= coefficient_scale[k] in the caller's units.

    The objective is exact under this change of variables:
        f_caller(c, R) = objective_scale * f_n(c / coefficient_scale, R)
    where f_n(c_n, R) = sum_i w_n,i ||z_n,i - Pi R sum_k c_n,k D_k,i||^2 + sum_k alpha_n,k c_n,k
                        + sum_k lambda_n,k (c_n,k - m_n,k)^2   (the shape prior, if any).
    """

    problem: ShapeProblem
    keypoints: np.ndarray          # z_n (N, 2), centred and scaled
    basis: np.ndarray              # D (K, N, 3), centred and scaled
    weights: np.ndarray            # w_n (N,), max 1
    alpha: np.ndarray              # alpha_n (K,)
    keypoint_scale: float
    coefficient_scale: np.ndarray  # (K,): c_k = coefficient_scale[k] * c_n,k
    objective_scale: float
    bound_factor: float            # the box is c_n <= 1, i.e. c_k <= bound_factor * (Sec. 5.1 scale)
    projection: np.ndarray = field(repr=False)   # Pi / max(s_x, s_y)
    prior_weight: np.ndarray | None = None       # lambda_n (K,); None: no prior
    prior_mean: np.ndarray | None = None         # m_n (K,)

    @classmethod
    def from_problem(cls, problem: ShapeProblem, bound_factor: float = 1.0) -> 'NormalizedProblem':
        if not bound_factor > 0:
            raise ProblemError('coefficient_bound', 'must be > 0')
        w = problem.weights / problem.weights.sum()
        visible = problem.weights > 0
        z_centred = problem.keypoints - w @ problem.keypoints
        keypoint_scale = float(np.max(np.linalg.norm(z_centred[visible], axis=1)))
        basis_centred = problem.basis - np.einsum('n,knd->kd', w, problem.basis)[:, None, :]
        basis_radius = np.max(np.linalg.norm(basis_centred[:, visible], axis=2), axis=1)
        projection_scale = max(problem.sx, problem.sy)
        # Sec. 5.1: keypoints in the unit circle, each shape in the unit sphere, so that the
        # coefficients of a shape that fits the image are about at most 1 (not guaranteed).
        coefficient_scale = bound_factor * keypoint_scale / (basis_radius * projection_scale)
        weight_scale = float(np.max(problem.weights))
        objective_scale = weight_scale * keypoint_scale ** 2
        return cls(
            problem=problem,
            keypoints=z_centred / keypoint_scale,
            basis=basis_centred * (coefficient_scale[:, None, None] * projection_scale / keypoint_scale),
            weights=problem.weights / weight_scale,
            alpha=problem.alpha * coefficient_scale / objective_scale,
            keypoint_scale=keypoint_scale,
            coefficient_scale=coefficient_scale,
            objective_scale=objective_scale,
            bound_factor=float(bound_factor),
            projection=problem.projection / projection_scale,
            # lambda ||c - c_bar||^2 with c = coefficient_scale * c_n, divided by objective_scale
            prior_weight=(problem.prior_weight * coefficient_scale ** 2 / objective_scale
                          if problem.prior_weight > 0 else None),
            prior_mean=problem.prior_centre / coefficient_scale if problem.prior_weight > 0 else None,
        )

    @property
    def num_shapes(self) -> int:
        return self.basis.shape[0]

    def objective(self, rotation, coefficients_n) -> float:
        """f_n of eq. (12) in normalized units (with the shape prior, if any)."""
        shape = np.tensordot(coefficients_n, self.basis, axes=1)
        residuals = self.keypoints - shape @ (self.projection @ rotation).T
        return float(np.sum(self.weights * np.sum(residuals ** 2, axis=1)) + self.alpha @ coefficients_n
                     + self.prior(coefficients_n))

    def prior(self, coefficients_n) -> float:
        """sum_k lambda_n,k (c_n,k - m_n,k)^2 (0 without a prior)."""
        if self.prior_weight is None:
            return 0.0
        return float(self.prior_weight @ (np.asarray(coefficients_n, float) - self.prior_mean) ** 2)

    def to_caller_coefficients(self, coefficients_n) -> np.ndarray:
        return np.asarray(coefficients_n) * self.coefficient_scale

    def to_normalized_coefficients(self, coefficients) -> np.ndarray:
        return np.asarray(coefficients) / self.coefficient_scale
