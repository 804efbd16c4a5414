"""The value every solver returns."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .certificate import Certificate


@dataclass(frozen=True)
class Estimate:
    """Pose and shape in the caller's units, with what is proven about them.

    rotation (3 x 3), translation (2,) in pixels (weak perspective, eq. (15)), coefficients (K,),
    objective: the value of eq. (11); certificate: see Certificate. Robust solvers also fill
    inliers (N booleans), weights (N,) and iterations.
    """

    rotation: np.ndarray
    translation: np.ndarray
    coefficients: np.ndarray
    objective: float
    certificate: Certificate
    solver: str
    solve_time_s: float = 0.0
    inliers: np.ndarray | None = None
    weights: np.ndarray | None = None
    iterations: int = 0
    inner_solver: str = ''
    # ShapeStar: the final dual of its certificate search (shape_star.DualState, to warm-start
    # the search on a nearby problem: solve_problem(..., dual_start=...)); None when no search ran.
    dual_state: object | None = None

    def shape(self, basis) -> np.ndarray:
        """The estimated 3D keypoints S = sum_k c_k B_k, (N, 3), in the model frame."""
        return np.tensordot(self.coefficients, np.asarray(basis, dtype=float), axes=1)

    def to_dict(self) -> dict:
        result = {
            'rotation': np.asarray(self.rotation).tolist(),
            'translation': np.asarray(self.translation).tolist(),
            'coefficients': np.asarray(self.coefficients).tolist(),
            'objective': float(self.objective),
            'certificate': self.certificate.to_dict(),
            'solve_time_s': float(self.solve_time_s),
            'solver': self.solver,
        }
        if self.inner_solver:
            result['inner_solver'] = self.inner_solver
        if self.inliers is not None:
            result['inliers'] = [bool(v) for v in self.inliers]
            result['weights'] = [float(v) for v in self.weights]
            result['iterations'] = int(self.iterations)
        return result


def estimate_from_normalized(normalized, coefficients_n, rotation, certificate,
                             solver: str, elapsed: float, **extra) -> Estimate:
    """Map a solution of a NormalizedProblem back to the caller's units (eq. (15) for the translation)."""
    problem = normalized.problem
    coefficients = normalized.to_caller_coefficients(coefficients_n)
    translation = problem.optimal_translation(rotation, coefficients)
    return Estimate(rotation=np.asarray(rotation), translation=translation, coefficients=coefficients,
                    objective=problem.objective(rotation, translation, coefficients),
                    certificate=certificate, solver=solver, solve_time_s=elapsed, **extra)
