"""Certify a candidate instead of solving the SDP blind (the dual-certificate route).

The certificate is the one of Theorem 8 (Yang & Carlone 2020): a dual (SOS) point of the
relaxation whose value equals the candidate's objective, i.e. a zero relative gap, eq. (24).

For a feasible point x* of eq. (12) with moment vector m = m(x*) (rank-one, primal feasible
for the relaxation of relaxation.py), a dual vector d of the SCS form (A y + s = b, s in the
cones; dual: A^T d + q = 0, d in the cones) proves f(x*) optimal when, in addition,
complementary slackness holds:

    Y_M u_M = 0                  u_M = the moment basis at x*   (the SOS Gram matrix S_0 of
                                                                  Prop. 9 annihilates m2(x*))
    Y_g u_g = 0                  u_g = [1, r*], for every localizing matrix whose polynomial
                                 g (c_k or 1 - c_k^2) is positive at x*

(for active constraints, c_k = 0, the multiplier is free). These equalities and A^T d = -q
are linear in d and imply -b . d = f(x*), the exact bound. What remains is to find a point
of that affine set whose blocks are positive semidefinite. The feasible directions are
orthogonal to u, so the search works on the blocks restricted to u's complement; L-BFGS
minimizes the squared negative part of their spectra and stops at the first point with none.
The affine set is handled exactly by an orthogonal projector built from the inverse of A^T A
(block diagonal with small blocks, so sparse; once per relaxation) and a small Gram matrix of
the face equations (per candidate).

Whatever the search reaches, the bound reported is relaxation.valid_lower_bound of the final d
(the dual residual and any negative eigenvalue are charged against it), so a wrong or
inaccurate candidate gives a weak bound, never a false one. On the Sec. 7.1 protocol 7 to 10
spectra certify a globally optimal candidate; a non-optimal candidate (a local minimum) makes
the face-restricted set empty and the search ends without a certificate (STALL_CHECK_AFTER).
From the least-norm point of the affine set, an ill-conditioned basis (the shipped car
exemplars) makes the search creep too; started from the trivial certificate f >= 0
(MomentRelaxation.objective_gram_dual, projected onto the face) it certifies noisy car views in
40-150 spectra. With ``target_gap`` it stops once the spectra imply a bound within that gap.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .relaxation import MomentRelaxation

# A coefficient at or below this (normalized units, box [0, 1]) is treated as the active
# constraint c_k = 0: its localizing multiplier is left free. Callers snap such entries to 0.
ACTIVE_COEFFICIENT = 1e-9
# The search stops when, after STALL_CHECK_AFTER spectra, the penalty is still above
# STALL_RATIO times its first value and fell by less than STALL_PROGRESS over the last
# STALL_WINDOW spectra (see certify). Measured: certifiable candidates fall 50-100x per 5
# spectra near the end (Prop. 9 needs 20-30 spectra), the car basis about 8x.
STALL_CHECK_AFTER = 15
STALL_RATIO = 1e-8
STALL_WINDOW = 5
STALL_PROGRESS = 0.05
# found: the valid bound is within FOUND_GAP of the objective, relative to
# max(|objective|, FOUND_FLOOR * q_0) as in certificate.relative_gap.
FOUND_GAP = 1e-4
FOUND_FLOOR = 1e-6


@dataclass(frozen=True)
class CandidateCertificate:
    lower_bound: float        # valid lower bound of the relaxation (normalized units)
    objective: float          # q . m(x*), the candidate's objective
    dual: np.ndarray          # the SCS-form dual vector d found
    evaluations: int          # spectra computed by the search
    found: bool               # the face spectra became PSD and lower_bound reaches the objective (FOUND_GAP)
    seconds: float
    start_penalty: float = float('nan')   # the search's penalty at its start (its first spectrum)


@dataclass(frozen=True)
class CandidateFace:
    """Where a candidate's certificate must lie (CandidateCertifier.face): d = point + s with
    project(s) = s, and the blocks, restricted to the faces below, positive semidefinite."""
    objective: float          # q . m(x*)
    scale: float              # the denominator of relative gaps: max(|objective|, FOUND_FLOOR q_0)
    constrained: np.ndarray   # localizing blocks whose multiplier must annihilate [1, r*]
    moment_face: np.ndarray   # orthonormal basis of the complement of m2(x*) (columns)
    localizing_face: np.ndarray   # ... of [1, r*]
    point: np.ndarray         # a point of the affine set
    project: Callable         # orthogonal projection onto its direction space
    least_norm: np.ndarray | None = None   # the least-norm point of the affine set

    def nearest(self, start: np.ndarray) -> np.ndarray:
        """The point of the affine set nearest ``start`` (a dual vector of the SCS form)."""
        base = self.point if self.least_norm is None else self.least_norm
        return base + self.project(np.asarray(start, dtype=float) - base)


class CandidateCertifier:
    """Dual certificate search for candidates of one MomentRelaxation (built once per K)."""

    def __init__(self, relaxation: MomentRelaxation):
        self.relaxation = relaxation
        A = relaxation.A.tocsc()
        self._A = A
        self._AT = A.T.tocsr()
        # A^T A is block diagonal with small blocks (each moment couples only to the few others
        # that share an equality or a localizing entry), so its inverse is sparse and exact.
        self._gram_inverse = _block_diagonal_inverse((self._AT @ A).tocsr())
        self._A_gram_inverse = (A @ self._gram_inverse).tocsr()
        self.num_duals = A.shape[0]
        slices = relaxation._svec_slices
        # Block 0 is the moment matrix; blocks 1..2K the localizing matrices of c_k and
        # 1 - c_k^2, all of one size and stored one after the other.
        self._moment = _BlockLayout(*slices[0])
        self._localizing = _BlockLayout(*slices[1])
        self._localizing_start = slices[1][0]
        self._localizing_count = len(slices) - 1
        self._localizing_stop = slices[-1][1]
        assert self._localizing_stop - self._localizing_start == self._localizing_count * self._localizing.length
        self._moment_basis_ids = np.array([relaxation.index[m] for m in relaxation.moment_basis])
        self._localizing_basis_ids = np.array([relaxation.index[m] for m in relaxation.localizing_basis])

    # ------------------------------------------------------------------ linear algebra
    def _project_null(self, v: np.ndarray) -> np.ndarray:
        """Orthogonal projection onto {d : A^T d = 0}."""
        return v - self._A_gram_inverse @ (self._AT @ v)

    def _face_map(self, moment_u: np.ndarray, localizing_u: np.ndarray, constrained: np.ndarray):
        """Sparse F with F d = [Y_M u_M; Y_g u_g for each constrained localizing block]."""
        moment, localizing = self._moment, self._localizing
        blocks = np.flatnonzero(constrained)
        m_rows, m_entries, m_u, m_weight = moment.face_pattern
        l_rows, l_entries, l_u, l_weight = localizing.face_pattern
        rows = np.concatenate([m_rows, (moment.size + localizing.size * np.arange(len(blocks)))[:, None]
                               + l_rows[None]], axis=None)
        cols = np.concatenate([moment.start + m_entries, (self._localizing_start + localizing.length * blocks)[:, None]
                               + l_entries[None]], axis=None)
        vals = np.concatenate([moment_u[m_u] * m_weight, np.tile(localizing_u[l_u] * l_weight, len(blocks))])
        return sp.csr_matrix((vals, (rows, cols)), shape=(moment.size + localizing.size * len(blocks), self.num_duals))

    def _face_map_gram(self, moment_u: np.ndarray, localizing_u: np.ndarray, constrained: np.ndarray) -> np.ndarray:
        """F F^T in closed form: block diagonal, (|u|^2 I + u u^T) / 2 per block (each svec entry
        (i, j) of a block enters rows i and j of Y u, with weights u_j and u_i, over sqrt(2) when
        i != j)."""
        def block(u):
            return 0.5 * (np.eye(len(u)) * (u @ u) + np.outer(u, u))

        count, n, m = int(np.count_nonzero(constrained)), len(moment_u), len(localizing_u)
        gram = np.zeros((n + count * m, n + count * m))
        gram[:n, :n] = block(moment_u)
        tail = gram[n:, n:].reshape(count, m, count, m)
        diagonal = np.arange(count)
        tail[diagonal, :, diagonal, :] = block(localizing_u)
        return gram

    # ------------------------------------------------------------------ the candidate's face
    def face(self, q: np.ndarray, coefficients, rotation, start: np.ndarray | None = None) -> 'CandidateFace':
        """The affine set a certificate of the candidate lies in (A^T d = -q and the
        complementary slackness equations of the module docstring), its orthogonal projector,
        and the point of it nearest ``start`` (default: its least-norm point). Normalized
        coefficients; entries <= ACTIVE_COEFFICIENT are taken as c_k = 0."""
        relaxation = self.relaxation
        K = relaxation.num_shapes
        coefficients = np.where(np.asarray(coefficients, dtype=float) <= ACTIVE_COEFFICIENT, 0.0, coefficients)
        moments = relaxation.moment_vector(coefficients, rotation)
        objective = float(q @ moments)
        moment_u = moments[self._moment_basis_ids]
        localizing_u = moments[self._localizing_basis_ids]
        # Localizing blocks 0..K-1 belong to c_k >= 0 (constrained unless c_k = 0), K..2K-1 to
        # 1 - c_k^2 >= 0 (constrained: the candidate lies inside the box).
        constrained = np.concatenate([coefficients > 0.0, np.ones(K, dtype=bool)])
        F = self._face_map(moment_u, localizing_u, constrained)
        # The projector onto {A^T d = 0, F d = 0} is P_A (I - F^T (F P_A F^T)^-1 F P_A), with
        # P_A the projector onto null(A^T); F P_A F^T = F F^T - (F A) (A^T A)^-1 (F A)^T.
        FA = F @ self._A
        face_gram = (self._face_map_gram(moment_u, localizing_u, constrained)
                     - (FA @ self._gram_inverse @ FA.T).toarray())
        # The face equations are dependent (a few zero eigenvalues): a tiny ridge keeps the
        # Cholesky factor defined; along those directions P_A F^T is ~0, so nothing changes.
        face_gram += np.eye(len(face_gram)) * (1e-11 * np.trace(face_gram) / len(face_gram) + 1e-300)
        factor = scipy.linalg.cho_factor(face_gram)
        Ft = F.T

        def project(v):
            v_null = self._project_null(v)
            return self._project_null(v - Ft @ scipy.linalg.cho_solve(factor, F @ v_null, check_finite=False))

        # The least-norm d with A^T d = -q, then moved inside null(A^T) until F d = 0.
        point = -self._A_gram_inverse @ q
        point = point - self._project_null(Ft @ scipy.linalg.cho_solve(factor, F @ point))
        least_norm = point
        if start is not None:
            point = point + project(np.asarray(start, dtype=float) - point)
        return CandidateFace(objective=objective,
                             scale=max(abs(objective), FOUND_FLOOR * abs(float(q[0])), 1e-300),
                             constrained=constrained, moment_face=_complement(moment_u),
                             localizing_face=_complement(localizing_u), point=point, project=project,
                             least_norm=least_norm)

    # ------------------------------------------------------------------ the search
    def _spectra(self, face: 'CandidateFace', d: np.ndarray, margin: float = 0.0, gradient: bool = True):
        """The search's penalty at dual d: (sum of squared parts of the face-restricted spectra
        below ``margin``, the smallest face eigenvalue, what the negative eigenvalues cost the
        bound (each block's smallest times its trace bound, as relaxation.valid_lower_bound
        charges them), and the penalty's gradient in d before projection, or None). One
        spectrum."""
        relaxation = self.relaxation
        constrained, free = face.constrained, ~face.constrained
        moment_face, localizing_face = face.moment_face, face.localizing_face
        total, smallest = 0.0, np.inf
        moment_block = self._moment.unpack(d[self._moment.start:self._moment.stop][None])[0]
        localizing_blocks = self._localizing.unpack(
            d[self._localizing_start:self._localizing_stop].reshape(self._localizing_count, -1))
        derivatives = []
        # The moment block: only the eigenpairs below the margin matter (LAPACK's MRRR
        # subset is about twice as fast as the full decomposition here).
        reduced = moment_face.T @ moment_block @ moment_face
        spectrum, basis = scipy.linalg.eigh(reduced, subset_by_value=(-np.inf, margin), driver='evr',
                                            check_finite=False)
        if len(spectrum):
            smallest = float(spectrum[0])
            negative = spectrum - margin
            total += float(negative @ negative)
            if gradient:
                basis = moment_face @ basis
                derivatives.append(((basis * (2.0 * negative)) @ basis.T)[None])
        elif gradient:
            derivatives.append(np.zeros((1, self._moment.size, self._moment.size)))
        charge = max(-smallest, 0.0) * relaxation.moment_trace_bound if len(spectrum) else 0.0
        for blocks, block_face in ((localizing_blocks[constrained], localizing_face[None]),
                                   (localizing_blocks[free], None)):
            if len(blocks) == 0:
                derivatives.append(blocks)
                continue
            if block_face is None:
                spectra, bases = np.linalg.eigh(blocks)
            else:
                spectra, bases = np.linalg.eigh(np.swapaxes(block_face, 1, 2) @ blocks @ block_face)
                bases = block_face @ bases
            smallest = min(smallest, float(spectra[:, 0].min()))
            charge += float(np.sum(np.maximum(-spectra[:, 0], 0.0))) * relaxation.localizing_trace_bound
            negative = np.minimum(spectra - margin, 0.0)
            total += float(np.sum(negative ** 2))
            if gradient:
                derivatives.append((bases * (2.0 * negative)[:, None, :]) @ np.swapaxes(bases, 1, 2))
        if not gradient:
            return total, smallest, charge, None
        full = np.zeros_like(d)
        full[self._moment.start:self._moment.stop] = self._moment.pack(derivatives[0])[0]
        localizing = np.empty((self._localizing_count, self._localizing.length))
        localizing[constrained] = self._localizing.pack(derivatives[1])
        localizing[free] = self._localizing.pack(derivatives[2])
        full[self._localizing_start:self._localizing_stop] = localizing.ravel()
        return total, smallest, charge, full

    def start_penalty(self, face: 'CandidateFace', start: np.ndarray | None = None) -> float:
        """The search's penalty (margin 0) where it would start from ``start`` (projected onto
        the face's affine set; None: the face's own point): one spectrum. Lets a caller choose
        between starts before searching (ShapeStar's dual warm start)."""
        point = face.point if start is None else face.nearest(start)
        return self._spectra(face, point, gradient=False)[0]

    def certify(self, q: np.ndarray, coefficients, rotation, max_evaluations: int = 30,
                margin: float = 0.0, start: np.ndarray | None = None,
                target_gap: float | None = None, stall_check: bool = True,
                deadline: float = np.inf, face: 'CandidateFace | None' = None) -> CandidateCertificate:
        """Search a dual certificate for the candidate (normalized coefficients in [0, 1); entries
        <= ACTIVE_COEFFICIENT are taken as c_k = 0).

        ``margin`` asks the face spectra to exceed it. ``start`` is a dual vector to start from
        (projected onto the face's affine set), e.g. relaxation.objective_gram_dual; by default
        the least-norm point of that set. ``target_gap`` stops the search as soon as the bound
        that the spectra imply is within that relative gap of the objective (PSD spectra are not
        needed for a bound within the caller's tolerance); ``found`` then means the valid bound
        is within it, else within FOUND_GAP. ``stall_check`` False searches the whole budget
        (an ill-conditioned basis makes the penalty creep for a long time before it closes the
        gap); ``deadline`` (time.perf_counter) ends the search too. ``face``: the candidate's
        face (:meth:`face` of the same q and candidate) when the caller has it already."""
        tic = time.perf_counter()
        relaxation = self.relaxation
        if face is None:
            face = self.face(q, coefficients, rotation, start)
        elif start is not None:
            face = dataclasses.replace(face, point=face.nearest(start))
        d0, project = face.point, face.project
        objective, scale = face.objective, face.scale
        evaluations = 0
        found = {}
        history = []

        class Feasible(Exception):
            pass

        def penalty(s):
            nonlocal evaluations
            evaluations += 1
            # L-BFGS steps are combinations of projected gradients, so s stays in the range of
            # the projector (up to round-off, which the final valid bound absorbs).
            d = d0 + s
            total, smallest, charge, gradient = self._spectra(face, d, margin)
            history.append(total)
            # A certifiable candidate's penalty falls superlinearly (to 0 within 10-30 spectra
            # here); an ill-conditioned or non-optimal one creeps: give up early.
            stalled = (stall_check and evaluations >= STALL_CHECK_AFTER and total > STALL_RATIO * history[0]
                       and total > STALL_PROGRESS * history[-1 - STALL_WINDOW])
            stalled = stalled or time.perf_counter() > deadline
            close_enough = target_gap is not None and charge <= target_gap * scale
            if smallest >= margin or close_enough or evaluations >= max_evaluations or stalled:
                found['d'] = d
                raise Feasible
            return total, project(gradient)

        try:
            point = _lbfgs(penalty, np.zeros_like(d0), max_evaluations)
            found['d'] = d0 + point   # the line search failed first
        except Feasible:
            pass
        d = found['d']
        lower = relaxation.valid_lower_bound(q, d)
        # PSD face spectra alone prove nothing when the face equations were inconsistent (a
        # candidate that is not a KKT point: the ridge above then makes the projection inexact);
        # found means the valid bound itself reaches the candidate's objective.
        reached = (objective - lower) / scale <= (FOUND_GAP if target_gap is None else target_gap)
        return CandidateCertificate(lower_bound=lower, objective=objective, dual=d, evaluations=evaluations,
                                    found=bool(reached), seconds=time.perf_counter() - tic,
                                    start_penalty=history[0] if history else float('nan'))


class _BlockLayout:
    """svec layout of one PSD cone of the SCS data (lower triangle by columns, off-diagonal
    entries times sqrt(2)); unpack/pack work on stacks of blocks."""

    def __init__(self, start, stop, lower_i, lower_j):
        self.start, self.stop = int(start), int(stop)
        self.lower_i, self.lower_j = lower_i, lower_j
        self.size = int(lower_i.max()) + 1
        self.length = len(lower_i)
        self.scale = np.where(lower_i == lower_j, 1.0, np.sqrt(2.0))
        # F d = Y u for this block (CandidateCertifier._face_map): svec entry e = (i, j) adds
        # u_j d_e / scale_e to row i and, off the diagonal, u_i d_e / scale_e to row j.
        off = lower_i != lower_j
        entries = np.arange(self.length)
        self.face_pattern = (np.concatenate([lower_i, lower_j[off]]), np.concatenate([entries, entries[off]]),
                             np.concatenate([lower_j, lower_i[off]]),
                             1.0 / np.concatenate([self.scale, self.scale[off]]))

    def unpack(self, entries: np.ndarray) -> np.ndarray:
        blocks = np.zeros((len(entries), self.size, self.size))
        values = entries / self.scale
        blocks[:, self.lower_i, self.lower_j] = values
        blocks[:, self.lower_j, self.lower_i] = values
        return blocks

    def pack(self, derivatives: np.ndarray) -> np.ndarray:
        """Gradient in svec entries of a function whose gradient in the symmetric blocks is given."""
        return derivatives[:, self.lower_i, self.lower_j] * self.scale


def _complement(u: np.ndarray) -> np.ndarray:
    """An orthonormal basis (columns) of the complement of u: the Householder reflection that
    maps e_0 to -+u/|u| has it as its other columns."""
    w = u / np.linalg.norm(u)
    w[0] += 1.0 if w[0] >= 0 else -1.0
    w /= np.linalg.norm(w)
    return (np.eye(len(u)) - 2.0 * np.outer(w, w))[:, 1:]


def _block_diagonal_inverse(matrix: sp.csr_matrix) -> sp.csr_matrix:
    """The inverse of a sparse symmetric positive definite matrix whose graph splits into small
    connected components, inverted block by block."""
    count, labels = connected_components(matrix, directed=False)
    order = np.argsort(labels, kind='stable')
    boundaries = np.flatnonzero(np.diff(labels[order])) + 1
    rows, cols, vals = [], [], []
    dense = matrix.tocsc()
    for members in np.split(order, boundaries):
        block = dense[members][:, members].toarray()
        inverse = np.linalg.inv(block)
        rows.append(np.repeat(members, len(members)))
        cols.append(np.tile(members, len(members)))
        vals.append(inverse.ravel())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=matrix.shape)


def _lbfgs(function, x, max_evaluations: int, memory: int = 8):
    """Minimize a C^1 function by L-BFGS (two-loop recursion) with Armijo backtracking from
    the unit step; returns the last point when the line search fails. The caller stops it
    (by an exception from ``function``) once a point is good enough or after
    ``max_evaluations`` calls. Small and free of scipy's per-call set-up, which costs as much
    as a few spectra at K = 5."""
    value, gradient = function(x)
    steps, changes = [], []
    for _ in range(max_evaluations):
        direction = -gradient
        alphas = []
        for s, y in reversed(list(zip(steps, changes))):
            alpha = (s @ direction) / (y @ s)
            alphas.append(alpha)
            direction = direction - alpha * y
        if steps:
            s, y = steps[-1], changes[-1]
            direction = direction * ((s @ y) / (y @ y))
        else:   # first step: the Gauss-Newton length for a squared penalty, value / |gradient|^2
            direction = direction * (value / max(gradient @ gradient, 1e-300))
        for (s, y), alpha in zip(zip(steps, changes), reversed(alphas)):
            beta = (y @ direction) / (y @ s)
            direction = direction + (alpha - beta) * s
        slope = gradient @ direction
        if slope >= 0:   # not a descent direction: restart from steepest descent
            steps, changes = [], []
            direction, slope = -gradient, -(gradient @ gradient)
        step = 1.0
        # With curvature pairs, a direction that needs many halvings is stale (the penalty is
        # only piecewise smooth: eigenvalues cross): drop the memory and take a gradient step.
        smallest_step = 1e-3 if steps else 1e-10
        while True:
            candidate = x + step * direction
            new_value, new_gradient = function(candidate)
            if new_value <= value + 1e-4 * step * slope:
                break
            step *= 0.25
            if step < smallest_step:
                break
        if step < smallest_step:
            if not steps:
                return x
            steps, changes = [], []
            continue
        s, y = candidate - x, new_gradient - gradient
        if s @ y > 1e-16 * (s @ s):
            steps.append(s)
            changes.append(y)
            if len(steps) > memory:
                steps.pop(0)
                changes.pop(0)
        x, value, gradient = candidate, new_value, new_gradient
    return x
