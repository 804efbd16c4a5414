"""The "textbook" Shape* SDP, written independently of shape_estimator.relaxation with cvxpy.

Prop. 9 of Yang & Carlone (2020) in moment form, as one would write it from the paper:
a PSD matrix variable X on the reduced basis m2(x) = [1, c, r, c (x) r] (r = vec(R),
column-major), equalities making entries of X that stand for the same monomial equal, the
15 SO(3) equalities of eq. (17) multiplied by [c]_2, and PSD localizing matrices of
c_k >= 0 and 1 - c_k^2 >= 0 on [1, r] (eq. (18)). Monomials are exponent vectors here, and
the objective is expanded from eq. (12) directly, so agreement with the product's
MomentRelaxation is an independent check of both.

The objective is a cvxpy Parameter (the problem is DPP), so a re-solve only re-applies the
cached compilation. The reported SDP value is NOT a valid lower bound (no correction for
solver inaccuracy); the benchmark compares it with Shape*'s valid bound.
"""
from __future__ import annotations

import time

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from shape_estimator.problem import NormalizedProblem
from shape_estimator.rotations import project_to_so3


def _exponent(num_vars: int, *indices: int) -> tuple:
    e = [0] * num_vars
    for i in indices:
        e[i] += 1
    return tuple(e)


def _add(a: tuple, b: tuple) -> tuple:
    return tuple(x + y for x, y in zip(a, b))


class TextbookShapeStar:
    """cvxpy model of the Prop. 9 relaxation for a given K; ``solve`` takes a NormalizedProblem."""

    def __init__(self, num_shapes: int, solver: str = 'SCS', **solver_options):
        self.num_shapes = K = num_shapes
        self.solver = solver
        self.solver_options = solver_options
        V = K + 9                                        # variables: c_1..c_K, r_1..r_9
        c = [_exponent(V, k) for k in range(K)]
        r = [_exponent(V, K + j) for j in range(9)]
        one = _exponent(V)
        basis = [one] + c + r + [_add(ck, rj) for ck in c for rj in r]
        n = self.size = len(basis)
        # One representative entry of X per distinct monomial (upper triangle).
        representative, duplicates = {}, []
        for i in range(n):
            for j in range(i, n):
                monomial = _add(basis[i], basis[j])
                if monomial in representative:
                    duplicates.append((representative[monomial], (i, j)))
                else:
                    representative[monomial] = (i, j)
        self.monomials = list(representative)
        position = {m: p for p, m in enumerate(self.monomials)}
        rows = np.array([representative[m][0] for m in self.monomials])
        cols = np.array([representative[m][1] for m in self.monomials])

        X = self.moment_matrix = cp.Variable((n, n), PSD=True)
        moments = X[rows, cols]                          # y_alpha, one per monomial
        constraints = [X[0, 0] == 1]
        if duplicates:
            first = np.array([d[0] for d in duplicates])
            second = np.array([d[1] for d in duplicates])
            constraints.append(X[first[:, 0], first[:, 1]] == X[second[:, 0], second[:, 1]])

        # eq. (17) on the columns r_(i) = R[:, i], i.e. variables r_{3i}, r_{3i+1}, r_{3i+2}.
        def col(i):
            return [K + 3 * i + d for d in range(3)]

        polynomials = []
        for i in range(3):
            polynomials.append({one: 1.0, **{_exponent(V, a, a): -1.0 for a in col(i)}})
        for i, j in ((0, 1), (1, 2), (2, 0)):
            polynomials.append({_exponent(V, a, b): 1.0 for a, b in zip(col(i), col(j))})
        for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):          # r_i x r_j = r_k
            for d in range(3):
                d1, d2 = (d + 1) % 3, (d + 2) % 3
                polynomial = {}
                for monomial, coefficient in ((_exponent(V, col(i)[d1], col(j)[d2]), 1.0),
                                              (_exponent(V, col(i)[d2], col(j)[d1]), -1.0),
                                              (_exponent(V, col(k)[d]), -1.0)):
                    polynomial[monomial] = polynomial.get(monomial, 0.0) + coefficient
                polynomials.append(polynomial)
        multipliers = [one] + c + [_add(c[a], c[b]) for a in range(K) for b in range(a, K)]
        eq_rows, eq_cols, eq_vals = [], [], []
        row = 0
        for u in multipliers:
            for polynomial in polynomials:
                for monomial, coefficient in polynomial.items():
                    eq_rows.append(row)
                    eq_cols.append(position[_add(u, monomial)])
                    eq_vals.append(coefficient)
                row += 1
        equalities = sp.csr_matrix((eq_vals, (eq_rows, eq_cols)), shape=(row, len(self.monomials)))
        constraints.append(equalities @ moments == 0)

        # Localizing matrices on [1, r]: L(g * b b^T) for g = c_k and g = 1 - c_k^2.
        local_basis = [one] + r
        m = len(local_basis)
        for k in range(K):
            for terms in (((c[k], 1.0),), ((one, 1.0), (_add(c[k], c[k]), -1.0))):
                select_rows, select_cols, select_vals = [], [], []
                for a in range(m):
                    for b in range(m):
                        for monomial, coefficient in terms:
                            select_rows.append(a * m + b)
                            select_cols.append(position[_add(_add(local_basis[a], local_basis[b]), monomial)])
                            select_vals.append(coefficient)
                selector = sp.csr_matrix((select_vals, (select_rows, select_cols)), shape=(m * m, len(self.monomials)))
                localizing = cp.Variable((m, m), PSD=True)
                constraints.append(cp.vec(localizing, order='C') == selector @ moments)

        self._position = position
        self.objective_parameter = cp.Parameter(len(self.monomials))
        self.problem = cp.Problem(cp.Minimize(self.objective_parameter @ moments), constraints)
        self._c_slice = slice(1, 1 + K)
        self._r_slice = slice(1 + K, 10 + K)

    def objective_coefficients(self, normalized: NormalizedProblem) -> np.ndarray:
        """eq. (12) expanded: sum_i w_i ||z_i - L_i u||^2 + alpha . c with u = c (x) vec(R),
        (L_i)_{d, 9k + 3b + a} = Pi_{d a} D_{k i b} (the coefficient of c_k R_ab)."""
        K, V = self.num_shapes, self.num_shapes + 9
        w, z, D, Pi = normalized.weights, normalized.keypoints, normalized.basis, normalized.projection
        L = np.einsum('da,kib->idkba', Pi, D).reshape(len(w), 2, 9 * K)
        g = np.einsum('i,id,idp->p', w, z, L)
        G = np.einsum('i,idp,idq->pq', w, L, L)
        lifted = [_exponent(V, k, K + 3 * b + a) for k in range(K) for b in range(3) for a in range(3)]
        q = np.zeros(len(self.monomials))
        q[self._position[_exponent(V)]] = float(np.sum(w * np.sum(z ** 2, axis=1)))
        for p, monomial in enumerate(lifted):
            q[self._position[monomial]] -= 2.0 * g[p]
            for s, other in enumerate(lifted):
                q[self._position[_add(monomial, other)]] += G[p, s]
        for k in range(K):
            q[self._position[_exponent(V, k)]] += normalized.alpha[k]
        return q

    def solve(self, normalized: NormalizedProblem) -> dict:
        """Solve; returns the reported SDP value, the rounded point (Prop. 7) and its f_n, times."""
        self.objective_parameter.value = self.objective_coefficients(normalized)
        start = time.perf_counter()
        self.problem.solve(solver=self.solver, **self.solver_options)
        elapsed = time.perf_counter() - start
        X = self.moment_matrix.value
        values, vectors = np.linalg.eigh((X + X.T) / 2.0)
        leading = vectors[:, -1] * np.sqrt(max(values[-1], 0.0))
        leading = leading / leading[0]
        coefficients = np.clip(leading[self._c_slice], 0.0, 1.0)
        rotation = project_to_so3(leading[self._r_slice].reshape(3, 3, order='F'))
        return dict(sdp_value=float(self.problem.value), status=self.problem.status, solve_time_s=elapsed,
                    coefficients=coefficients, rotation=rotation,
                    rounded_value=normalized.objective(rotation, coefficients),
                    eig_ratio=float(values[-1] / max(abs(values[-2]), 1e-300)))
