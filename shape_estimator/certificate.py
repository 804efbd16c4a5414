"""Rounding (Prop. 7) and the certificate of global optimality (Theorem 8, eq. (24))."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


# Relative gaps are measured against max(f_hat, ABSOLUTE_GAP_FLOOR * f_0), where f_0 is the
# objective of the zero shape (the data's weighted energy): eq. (24) divides by f_hat, which
# is meaningless when a noise-free problem drives f_hat to round-off.
ABSOLUTE_GAP_FLOOR = 1e-6


@dataclass(frozen=True)
class Certificate:
    """What is proven about an estimate.

    ``certified`` is True only when ``lower_bound`` (valid whatever the numerical solver did)
    is within ``gap_tolerance`` of the estimate's objective, relative as in eq. (24). When the
    coefficient box of eq. (18) is active at the estimate, the relaxation's bound says nothing
    about eq. (11) and ``lower_bound`` is the trivial 0, which certifies exact fits only.
    """

    certified: bool
    lower_bound: float                 # caller's units (same as the objective of eq. (11))
    relative_gap: float                # eq. (24) with the valid lower bound
    eig_ratio: float                   # lambda_1 / lambda_2 of the moment matrix
    rank: int                          # numerical rank of the moment matrix
    gap_tolerance: float
    coefficient_bound: np.ndarray = field(default_factory=lambda: np.zeros(0))  # caller's units
    coefficient_bound_active: bool = False
    solver_status: str = ''
    reason: str = ''

    @classmethod
    def none(cls, reason: str) -> 'Certificate':
        """An honest 'not certified' for solvers that prove nothing."""
        return cls(False, float('-inf'), float('inf'), float('nan'), 0, 0.0, reason=reason)

    def to_dict(self) -> dict:
        return {
            'certified': bool(self.certified),
            'lower_bound': _finite_or_none(self.lower_bound),
            'relative_gap': _finite_or_none(self.relative_gap),
            'eig_ratio': _finite_or_none(self.eig_ratio),
            'rank': int(self.rank),
            'gap_tolerance': float(self.gap_tolerance),
            'coefficient_bound': [float(v) for v in self.coefficient_bound],
            'coefficient_bound_active': bool(self.coefficient_bound_active),
            'solver_status': self.solver_status,
            'reason': self.reason,
        }


def _finite_or_none(value):
    return float(value) if np.isfinite(value) else None


def relative_gap(objective: float, lower_bound: float, reference: float) -> float:
    """eq. (24), eta = (f_hat - f_lower) / f_hat, with the floor described at ABSOLUTE_GAP_FLOOR."""
    if not np.isfinite(lower_bound):
        return float('inf')
    return max(objective - lower_bound, 0.0) / max(objective, ABSOLUTE_GAP_FLOOR * reference, 1e-300)


def moment_spectrum(moment_matrix: np.ndarray):
    """Eigen-decomposition of the moment matrix: (eigenvalues descending, eigenvectors)."""
    values, vectors = np.linalg.eigh((moment_matrix + moment_matrix.T) / 2.0)
    return values[::-1], vectors[:, ::-1]


def eigenvalue_ratio(values: np.ndarray) -> float:
    return float(values[0] / max(abs(values[1]), 1e-300)) if len(values) > 1 else float('inf')


def numerical_rank(values: np.ndarray, relative_tolerance: float = 1e-6) -> int:
    return int(np.count_nonzero(values > relative_tolerance * max(values[0], 1e-300)))


def round_moment_matrix(values, vectors, relaxation, upper: float = 1.0):
    """Prop. 7, eq. (22): take the leading eigenvector v of the moment matrix scaled so that
    v_0 = 1, clip its c entries to [0, upper] and project its rotation entries onto SO(3).
    (The moment-form counterpart of the null vector of S_0 in the SOS form.)"""
    v = vectors[:, 0] * np.sqrt(max(values[0], 0.0))
    if abs(v[0]) > 1e-12:
        v = v / v[0]
    num_shapes = relaxation.num_shapes
    coefficients = np.clip(v[1:1 + num_shapes], 0.0, upper)
    rotation = relaxation.rotation_from_entries(v[1 + num_shapes:1 + num_shapes + relaxation.num_rotation_vars])
    return coefficients, rotation
