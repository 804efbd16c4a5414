"""One registry of solvers by name, so that the node, the command line and the evaluation
tools pick a solver the same way. Every solver has ``solve(keypoints, weights=None) -> Estimate``.
"""
from __future__ import annotations

import time

import numpy as np

from .certificate import Certificate
from .estimate import Estimate
from .local import altern, refine
from .problem import NormalizedProblem, ProblemError, ShapeProblem, validate_basis, validate_parameters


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


def estimate_from_normalized(normalized: NormalizedProblem, coefficients_n, rotation, certificate,
                             solver: str, elapsed: float, **extra) -> Estimate:
    """Map a normalized solution back to the caller's units (eq. (15) for the translation)."""
    problem = normalized.problem
    coefficients = normalized.to_caller_coefficients(coefficients_n)
    translation = problem.optimal_translation(rotation, coefficients)
    return Estimate(rotation=np.asarray(rotation), translation=translation, coefficients=coefficients,
                    objective=problem.objective(rotation, translation, coefficients),
                    certificate=certificate, solver=solver, solve_time_s=elapsed, **extra)


def _shape_star(basis, **options):
    from .shape_star import ShapeStar
    return ShapeStar(basis, **options)


def _shape_sharp(basis, **options):
    from .gnc import ShapeSharp
    return ShapeSharp(basis, **options)


def _robust_altern(basis, **options):
    from .gnc import RobustAltern
    return RobustAltern(basis, **options)


def _bnb(norm):
    def factory(basis, **options):
        from .bilinear.solver import BilinearBnB
        return BilinearBnB(basis, norm=norm, **options)
    return factory


# Solvers with an outlier model take noise_bound (pixels); the SDP-based ones take
# gap_tolerance and time_limit_s.
ROBUST_SOLVERS = frozenset({'shape_sharp', 'robust_altern', 'bnb_l1'})
SDP_CERTIFIED_SOLVERS = frozenset({'shape_star', 'shape_sharp'})
# The branch-and-bound solvers take their gap as epsilon and a time limit too.
BNB_SOLVERS = frozenset({'bnb_l1', 'bnb_l2'})

SOLVERS = {
    'shape_star': _shape_star,
    'shape_sharp': _shape_sharp,
    'altern': Altern,
    'robust_altern': _robust_altern,
    'bnb_l1': _bnb('l1'),
    'bnb_l2': _bnb('l2'),
}


def make_solver(name: str, basis, **options):
    """Build the solver called ``name`` for a basis (K x N x 3). Unknown names raise ProblemError."""
    if name not in SOLVERS:
        raise ProblemError('solver', f'unknown solver {name!r}; choose one of {", ".join(sorted(SOLVERS))}')
    return SOLVERS[name](basis, **options)
