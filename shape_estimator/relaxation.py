"""The order-2 moment relaxation of the translation-free problem (12), built once per K.

Variables x = [c (K), r = vec(R) (9, column-major)]. The relaxation is the moment (dual)
form of the SOS programs of Prop. 9 (basis reduction, moment basis m2(x) = [1, c, r, c (x) r],
size 10K + 10, eq. (26)) and Prop. 6 (full order-2 basis [x]_2, eq. (21)):

    min_y  q(data) . y
    s.t.   y_0 = 1
           L(u * h_i) = 0      for the 15 SO(3) quadratics h_i of eq. (17), u in the multiplier basis
           M(y) >= 0           moment matrix on the moment basis
           L(g_k * b b^T) >= 0 localizing matrices of g_k = c_k and g_{K+k} = 1 - c_k^2 (eq. (18))

Only q depends on the data, so the conic data (A, b, cones) are built here once and the
solver is re-used with a new objective for every problem.

Trace bounds: every feasible y has tr M(y) <= ``moment_trace_bound`` and each localizing
matrix trace <= ``localizing_trace_bound`` (derived in the docstrings below from the
constraints). They turn any approximate dual into a valid lower bound (certificate.py).
"""
from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse as sp

from .problem import NormalizedProblem
from .rotations import project_to_so3, rotation_from_two_rows

Monomial = tuple  # sorted tuple of variable indices (with repetition); () is the constant 1


def so3_constraints(num_shapes: int) -> list[list[tuple[float, Monomial]]]:
    """The 15 quadratic equalities h_i(x) = 0 of Lemma 5, eq. (17), as lists of (coefficient, monomial)."""
    def column(i):
        return [num_shapes + 3 * i + d for d in range(3)]

    def sq(a, b):
        return tuple(sorted((a, b)))

    cols = [column(i) for i in range(3)]
    polys = []
    for i in range(3):  # h_1..3: 1 - ||r_i||^2
        polys.append([(1.0, ())] + [(-1.0, sq(a, a)) for a in cols[i]])
    for i, j in ((0, 1), (1, 2), (2, 0)):  # h_4..6: r_i . r_j
        polys.append([(1.0, sq(a, b)) for a, b in zip(cols[i], cols[j])])
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # h_7..15: r_i x r_j - r_k
        a, b, out = cols[i], cols[j], cols[k]
        for d in range(3):
            d1, d2 = (d + 1) % 3, (d + 2) % 3
            polys.append([(1.0, sq(a[d1], b[d2])), (-1.0, sq(a[d2], b[d1])), (-1.0, (out[d],))])
    return polys


def stiefel_constraints(num_shapes: int) -> list[list[tuple[float, Monomial]]]:
    """Orthonormality of the first two rows of R: 1 - ||R_1.||^2, 1 - ||R_2.||^2, R_1. . R_2.

    With the weak-perspective projection Pi = [[s_x, 0, 0], [0, s_y, 0]] the objective (12)
    involves only these two rows, and every orthonormal pair completes to a unique rotation
    (third row = cross product), so min over SO(3) equals min over this Stiefel manifold.
    Variables: entries (0,0), (1,0), (0,1), (1,1), (0,2), (1,2) of R, i.e. vec(R) without row 3.
    """
    first = [num_shapes + 2 * b for b in range(3)]
    second = [num_shapes + 2 * b + 1 for b in range(3)]

    def sq(a, b):
        return tuple(sorted((a, b)))

    return [[(1.0, ())] + [(-1.0, sq(a, a)) for a in first],
            [(1.0, ())] + [(-1.0, sq(a, a)) for a in second],
            [(1.0, sq(a, b)) for a, b in zip(first, second)]]


def _times(u: Monomial, v: Monomial) -> Monomial:
    return tuple(sorted(u + v))


class MomentRelaxation:
    """Conic data of the order-2 moment relaxation (reduced: Prop. 9, full: Prop. 6).

    ``stiefel=True`` (reduced only) relaxes over the first two rows of R instead of all of
    vec(R) (see stiefel_constraints): moment basis [1, c, r', c (x) r'] of size 7K + 7 with
    r' the 6 entries of those rows; the same problem, a smaller SDP.
    """

    def __init__(self, num_shapes: int, full: bool = False, stiefel: bool = False):
        if num_shapes < 1:
            raise ValueError('num_shapes must be >= 1')
        if full and stiefel:
            raise ValueError('the Stiefel variant exists for the reduced relaxation only')
        self.num_shapes = K = num_shapes
        self.full = full
        self.stiefel = stiefel
        # Which entries of vec(R) (column-major) are variables: all 9, or rows 1 and 2.
        self.rotation_entries = [j for j in range(9) if not (stiefel and j % 3 == 2)]
        self.num_rotation_vars = R_vars = len(self.rotation_entries)
        c_vars = list(range(K))
        r_vars = list(range(K, K + R_vars))
        if full:
            variables = c_vars + r_vars
            degree2 = [tuple(p) for p in itertools.combinations_with_replacement(variables, 2)]
            self.moment_basis = [()] + [(v,) for v in variables] + degree2
            self.localizing_basis = [()] + [(v,) for v in variables]
            self.multiplier_basis = list(self.moment_basis)
        else:
            self.moment_basis = ([()] + [(k,) for k in c_vars] + [(j,) for j in r_vars]
                                 + [(k, j) for k in c_vars for j in r_vars])
            self.localizing_basis = [()] + [(j,) for j in r_vars]
            self.multiplier_basis = ([()] + [(k,) for k in c_vars]
                                     + [tuple(p) for p in itertools.combinations_with_replacement(c_vars, 2)])

        self.index: dict[Monomial, int] = {(): 0}
        self.monomials: list[Monomial] = [()]

        def mono_id(m: Monomial) -> int:
            if m not in self.index:
                self.index[m] = len(self.monomials)
                self.monomials.append(m)
            return self.index[m]

        def id_matrix(basis, factor: Monomial = ()) -> np.ndarray:
            return np.array([[mono_id(_times(_times(a, b), factor)) for b in basis] for a in basis])

        self.moment_ids = id_matrix(self.moment_basis)
        in_moment_matrix = set(self.moment_ids.ravel().tolist())
        # Localizing matrices of c_k >= 0 and 1 - c_k^2 >= 0: each a list of (ids, coefficient).
        self.localizing = []
        for k in c_vars:
            self.localizing.append([(id_matrix(self.localizing_basis, (k,)), 1.0)])
        for k in c_vars:
            self.localizing.append([(id_matrix(self.localizing_basis), 1.0),
                                    (id_matrix(self.localizing_basis, (k, k)), -1.0)])
        equality_rows = []
        for u in self.multiplier_basis:
            for poly in (stiefel_constraints(K) if stiefel else so3_constraints(K)):
                equality_rows.append([(mono_id(_times(u, m)), coef) for coef, m in poly])
        missing = [m for m in self.monomials if self.index[m] not in in_moment_matrix]
        if missing:  # the residual folding of the lower bound needs every moment in M
            raise AssertionError(f'monomials outside the moment matrix: {missing[:3]}')
        self.num_moments = len(self.monomials)
        self._objective_ids_cache = None

        # --- SCS standard form: A x + s = b, s in {0}^z x PSD cones (svec, lower triangle by columns).
        rows, cols, vals = [0], [0], [1.0]            # y_0 = 1
        b = [1.0]
        for i, terms in enumerate(equality_rows, start=1):
            for mid, coef in terms:
                rows.append(i); cols.append(mid); vals.append(coef)
            b.append(0.0)
        self.num_equalities = len(equality_rows) + 1
        offset = self.num_equalities
        self.psd_sizes = [len(self.moment_basis)] + [len(self.localizing_basis)] * (2 * K)
        self._svec_slices = []
        for cone_terms in [[(self.moment_ids, 1.0)]] + self.localizing:
            n = cone_terms[0][0].shape[0]
            lower_i, lower_j = _svec_order(n)
            scale = np.where(lower_i == lower_j, 1.0, np.sqrt(2.0))
            count = len(lower_i)
            for ids, coef in cone_terms:
                rows.extend((offset + np.arange(count)).tolist())
                cols.extend(ids[lower_i, lower_j].tolist())
                vals.extend((-coef * scale).tolist())   # s = -A x = svec(matrix)
            b.extend([0.0] * count)
            self._svec_slices.append((offset, offset + count, lower_i, lower_j))
            offset += count
        self.A = sp.csc_matrix((vals, (rows, cols)), shape=(offset, self.num_moments))
        self.A.sum_duplicates()
        self.b = np.array(b)
        self.cone = {'z': self.num_equalities, 's': self.psd_sizes}
        self._moment_position_count = np.bincount(self.moment_ids.ravel(), minlength=self.num_moments)

        # Monomial table for evaluating the rank-one moment vector of a point.
        width = max(len(m) for m in self.monomials)
        pad = K + R_vars  # index of an extra entry equal to 1
        self._monomial_vars = np.array([list(m) + [pad] * (width - len(m)) for m in self.monomials])

    # ------------------------------------------------------------------ bounds on feasible moments
    @property
    def moment_trace_bound(self) -> float:
        """Upper bound on tr M(y) over the feasible set.

        Reduced: tr M = y(1) + sum_k y(c_k^2) + sum_j y(r_j^2) + sum_kj y(c_k^2 r_j^2)
        = 1 + sum_k y(c_k^2) + 3 + 3 sum_k y(c_k^2) <= 4K + 4, because the equalities
        h_1 + h_2 + h_3 times u in {1, c_k^2} give sum_j y(u r_j^2) = 3 y(u), and the
        localizing matrix of 1 - c_k^2 gives y(c_k^2) <= 1.
        Full: 1 + sum y(x_i^2) + sum_{i<=j} y(x_i^2 x_j^2) <= 1 + (K + 3) + K(K+1)/2 + 3K + 9,
        using in addition y(c_k^2 c_l^2) <= y(c_l^2) <= 1 and sum_ij y(r_i^2 r_j^2) = 9.
        """
        K = self.num_shapes
        if self.full:
            return 13.0 + 4.0 * K + K * (K + 1) / 2.0
        if self.stiefel:  # the same argument with sum_j y(u r_j^2) = 2 y(u)
            return 3.0 * K + 3.0
        return 4.0 * K + 4.0

    @property
    def localizing_trace_bound(self) -> float:
        """Upper bound on the trace of each localizing matrix over the feasible set.

        Reduced, basis [1, r]: tr L(c_k) = 4 y(c_k) <= 4 and tr L(1 - c_k^2) = 4 (1 - y(c_k^2)) <= 4
        (y(c_k)^2 <= y(c_k^2) <= 1 from M >= 0). Full, basis [x]_1: each gains
        sum_l y(c_k c_l^2) <= K or sum_l y(c_l^2 - c_k^2 c_l^2) <= K, so 4 + K.
        """
        if self.stiefel:
            return 3.0
        return 4.0 + (self.num_shapes if self.full else 0.0)

    # ------------------------------------------------------------------ data-dependent objective
    def _objective_ids(self):
        if self._objective_ids_cache is None:
            K = self.num_shapes
            position = {j: i for i, j in enumerate(self.rotation_entries)}
            # y = c (x) vec(R); entries of R that are not variables (row 3, Stiefel) carry zero
            # objective coefficients because Pi has a zero third column; map them to y_0 = 1
            # with the (zero) coefficient.
            lifted = [self.index[(k, K + position[j])] if j in position else 0
                      for k in range(K) for j in range(9)]
            pairs = np.array([[self.index[_times(self.monomials[a], self.monomials[b])] for b in lifted]
                              for a in lifted])
            coeff_ids = np.array([self.index[(k,)] for k in range(K)])
            self._objective_ids_cache = (np.array(lifted), pairs, coeff_ids)
        return self._objective_ids_cache

    def _objective_terms(self, problem: NormalizedProblem):
        """f_n = q_0 - 2 g . y + y^T H y + alpha . c with y = c (x) vec(R) (column-major), where
        q_0 = sum_i w_i ||z_i||^2, g_k = vec(Pi^T Z^T W D_k) and H_kl = (sum_i w_i D_ki D_li^T) (x) Pi^T Pi."""
        K = self.num_shapes
        w, z, D, Pi = problem.weights, problem.keypoints, problem.basis, problem.projection
        P = Pi.T @ Pi
        lifted_z = (w[:, None] * z) @ Pi                         # (N, 3): w_i Pi^T z_i
        g = np.einsum('na,knb->kab', lifted_z, D)                # (K, 3, 3): entry (a, b) multiplies R_ab
        g = g.transpose(0, 2, 1).reshape(K * 9)                  # column-major vec(R) ordering
        G = np.einsum('n,kna,lnb->kalb', w, D, D)                # (K, 3, K, 3)
        H = np.einsum('kalb,cd->kaclbd', G, P).reshape(K * 9, K * 9)
        return float(np.sum(w * np.sum(z ** 2, axis=1))), g, H

    def objective_vector(self, problem: NormalizedProblem) -> np.ndarray:
        """q with q . m(x) = f_n(x), the objective of eq. (12) in normalized units (see eq. (16))."""
        lifted, pairs, coeff_ids = self._objective_ids()
        q0, g, H = self._objective_terms(problem)
        q = np.zeros(self.num_moments)
        q[0] = q0
        np.add.at(q, lifted, -2.0 * g)
        q += np.bincount(pairs.ravel(), weights=H.ravel(), minlength=self.num_moments)
        q[coeff_ids] += problem.alpha
        if problem.prior_weight is not None:
            # lambda (c_k - m_k)^2 = lambda c_k^2 - 2 lambda m_k c_k + lambda m_k^2: moments of
            # degree <= 2 in c, all in the moment matrix of either basis.
            lam, mean = problem.prior_weight, problem.prior_mean
            q[0] += float(lam @ mean ** 2)
            q[coeff_ids] -= 2.0 * lam * mean
            q[self._square_ids()] += lam
        return q

    def _square_ids(self) -> np.ndarray:
        """Moment indices of c_k^2, k = 0..K-1."""
        return np.array([self.index[(k, k)] for k in range(self.num_shapes)])

    def objective_gram_dual(self, problem: NormalizedProblem) -> np.ndarray:
        """The dual vector (SCS form) of the trivial SOS certificate f_n >= 0.

        Eq. (12) is a sum of squares of polynomials linear in [1, c (x) r]:
        f_n = [1; y]^T [[q_0, -g^T], [-g, H]] [1; y] (+ alpha . c, put on the (1, c_k) entries, and
        the shape prior's own square on [1, c]), a Gram matrix Q on the moment basis. Y_M = Q with every other multiplier zero satisfies
        A^T d + q = 0 exactly, with value -b . d = 0; Q is PSD when alpha = 0. A dual certificate
        search started from the projection of this point onto a candidate's face starts much
        closer to the certificate than the least-norm point (dual_certificate.py).
        """
        K = self.num_shapes
        q0, g, H = self._objective_terms(problem)
        position = {m: i for i, m in enumerate(self.moment_basis)}
        rotation_position = {j: i for i, j in enumerate(self.rotation_entries)}
        lifted = np.array([position[(k, K + rotation_position[j])] if j in rotation_position else -1
                           for k in range(K) for j in range(9)])
        seen = lifted >= 0           # entries of R that are not variables have g = H = 0 (see _objective_ids)
        rows = lifted[seen]
        gram = np.zeros((len(self.moment_basis), len(self.moment_basis)))
        gram[0, 0] = q0
        gram[0, rows] = gram[rows, 0] = -g[seen]
        gram[np.ix_(rows, rows)] = H[np.ix_(seen, seen)]
        coefficient_rows = np.array([position[(k,)] for k in range(K)])
        gram[0, coefficient_rows] += problem.alpha / 2.0
        gram[coefficient_rows, 0] += problem.alpha / 2.0
        if problem.prior_weight is not None:
            # the prior's own sum of squares on [1, c]: [[lam . m^2, -(lam m)^T], [-lam m, diag(lam)]]
            lam, mean = problem.prior_weight, problem.prior_mean
            gram[0, 0] += float(lam @ mean ** 2)
            gram[0, coefficient_rows] -= lam * mean
            gram[coefficient_rows, 0] -= lam * mean
            gram[coefficient_rows, coefficient_rows] += lam
        dual = np.zeros(self.A.shape[0])
        start, stop, lower_i, lower_j = self._svec_slices[0]
        dual[start:stop] = gram[lower_i, lower_j] * np.where(lower_i == lower_j, 1.0, np.sqrt(2.0))
        return dual

    # ------------------------------------------------------------------ moments of a point
    def moment_vector(self, coefficients, rotation) -> np.ndarray:
        """The rank-one moment vector m(x) of the point x = (c, vec(R))."""
        entries = np.asarray(rotation, float).reshape(9, order='F')[self.rotation_entries]
        x = np.concatenate([np.asarray(coefficients, float), entries, [1.0]])
        return np.prod(x[self._monomial_vars], axis=1)

    def rotation_from_entries(self, entries) -> np.ndarray:
        """The rotation nearest to the rotation entries of a moment vector (Prop. 7's proj_h)."""
        entries = np.asarray(entries, dtype=float)
        if self.stiefel:
            return rotation_from_two_rows(entries.reshape(2, 3, order='F'))
        return project_to_so3(entries.reshape(3, 3, order='F'))

    def moment_matrix(self, y) -> np.ndarray:
        return np.asarray(y)[self.moment_ids]

    def split_dual(self, dual):
        """SCS dual vector -> (equality multipliers, [symmetric matrix per PSD cone])."""
        matrices = []
        for start, stop, lower_i, lower_j in self._svec_slices:
            n = int(lower_i.max()) + 1
            values = dual[start:stop] / np.where(lower_i == lower_j, 1.0, np.sqrt(2.0))
            Y = np.zeros((n, n))
            Y[lower_i, lower_j] = values
            Y[lower_j, lower_i] = values
            matrices.append(Y)
        return dual[:self.num_equalities], matrices

    def valid_lower_bound(self, q: np.ndarray, dual: np.ndarray) -> float:
        """A lower bound on min q . y over the feasible set, valid for ANY dual vector.

        For feasible y (A y + s = b, s in the cones) and any dual estimate d:
            q . y = -b . d + sum_cones <Y_c, S_c> + rho . y,   rho = q + A^T d (dual residual).
        y_0 = 1 absorbs rho_0; every other moment occurs in M(y), so rho . y = <D, M(y)> for a
        symmetric D spreading rho over those entries. With Y_M' = Y_M + D:
            q . y >= -b . d + rho_0 + min(lambda_min(Y_M'), 0) tr_M + sum_k min(lambda_min(Y_k), 0) tr_k.
        """
        dual = np.asarray(dual, dtype=float)
        residual = q + self.A.T @ dual
        _, matrices = self.split_dual(dual)
        fold = residual / np.maximum(self._moment_position_count, 1)
        fold_matrix = fold[self.moment_ids]
        fold_matrix[0, 0] = 0.0
        moment_dual = matrices[0] + fold_matrix
        bound = -float(self.b @ dual) + float(residual[0])
        bound += min(float(np.linalg.eigvalsh(moment_dual)[0]), 0.0) * self.moment_trace_bound
        if len(matrices) > 1:   # the localizing matrices all have one size: one batched call
            smallest = np.linalg.eigvalsh(np.stack(matrices[1:]))[:, 0]
            bound += float(np.sum(np.minimum(smallest, 0.0))) * self.localizing_trace_bound
        return bound


def _svec_order(n: int):
    """Row and column of each svec entry: lower triangle, column by column (SCS convention)."""
    lower_j, lower_i = [], []
    for j in range(n):
        for i in range(j, n):
            lower_i.append(i)
            lower_j.append(j)
    return np.array(lower_i), np.array(lower_j)
