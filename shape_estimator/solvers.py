"""One registry of solvers by name, so that the node, the command line and the evaluation
tools pick a solver the same way. Every solver has ``solve(keypoints, weights=None) -> Estimate``.
The solvers live in their own modules; the registry imports them when one is built.
"""
from __future__ import annotations

from .local import Altern
from .problem import ProblemError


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
