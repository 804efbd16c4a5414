"""Convex relaxations of the bilinear program over a box (Chandraker & Kriegman 2008, Sec. 4).

For a camera box Q_a (6 entries a_q, q = 3 r + k) and a coefficient box Q_alpha, every product
a_q alpha_i is replaced by a variable gamma_qi held between its McCormick envelopes
conv(a_q alpha_i) <= gamma_qi <= conc(a_q alpha_i) (eqs. (5)-(6)). The residual of entry
l = 2 j + r is then linear: u_l - sum_{k,i} X_ijk gamma_(3r+k)i - t_r.

- L1: the linear program (7) in the mu form of eq. (8), one step further: with the signed
  residual s = D gamma + t - u, eq. (8)'s mu_j = t_j - s_j >= 0 and t_j = s_j + mu_j; writing
  e-_j = mu_j / 2 and e+_j = s_j + mu_j / 2 turns *both* inequalities of eq. (8) into simple
  bounds e+, e- >= 0 on an equality row u - D gamma - t = e+ - e-, minimizing
  sum omega (e+ + e-) = sum omega t_j (same value as (7) and (8)). Bounds are what a simplex
  solver handles for free (the point of eq. (8) for interior-point solvers). Solved with
  HiGHS (dual simplex, warm-started from the parent's basis).
- L2: the relaxation (10), minimizing the squared norm sum omega r^2 (same minimizer as the
  SOCP's norm) as a QP with Clarabel; the exact offset is zero because image and exemplars
  are centred with the same weights. The residuals of each image row enter through the QR
  factor of the weighted design (|b - R gamma|^2 plus a constant), which halves the
  interior-point work against the 2 N explicit residuals.

Two valid constraints strengthen the envelopes at no cost: sum_i gamma_qi = a_q (the product
of a_q with sum(alpha) = 1, an RLT constraint), and, in orthographic mode, McCormick
envelopes of a_1k a_2k and secant/tangent envelopes of a_q^2 with sum_k a_1k a_2k = 0 and
|a_1|^2 = |a_2|^2 (Sec. 4.3: orthogonality is bilinear; the equal-norm condition is relaxed
the same way). With sum(alpha) = 1, the RLT rows and alpha in [0, 1] the envelopes describe
the convex hull of {(a, alpha, a alpha^T)}, so no convex relaxation in these variables is
tighter; what tightens it further is shrinking the boxes (:meth:`McCormickRelaxation.tighten`).

Every bound returned is *safe*: it is recomputed from the solver's dual vector by weak duality
over the finite variable boxes (Neumaier & Shcherbina 2004), so it is a valid lower bound
whatever the solver's accuracy. Residuals are capped by the incumbent value U (a point with a
residual above the cap has objective > U and cannot improve on the incumbent), which makes
every variable bounded; the bound is then valid for the points of the box with objective <= U,
which is all the search needs.
"""
from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .model import BilinearProblem

INF = np.inf
MAX_LP_SECONDS = 1.0          # a single LP that takes longer is abandoned (its bound is not used)
_HIGHS_LOCK = threading.Lock()
_HIGHS_READY = False


def _new_highs():
    """A silent HiGHS instance. highspy prints its banner on the first construction in a
    process; it goes to the C-level stdout, so that fd is redirected once, here."""
    global _HIGHS_READY
    import highspy
    with _HIGHS_LOCK:
        if not _HIGHS_READY:
            saved = os.dup(1)
            try:
                with open(os.devnull, 'wb') as devnull:
                    os.dup2(devnull.fileno(), 1)
                    highs = highspy.Highs()
            finally:
                os.dup2(saved, 1)
                os.close(saved)
            _HIGHS_READY = True
        else:
            highs = highspy.Highs()
    highs.setOptionValue('output_flag', False)
    highs.setOptionValue('presolve', 'off')      # presolve would discard the warm-start basis
    # no scaling: the relaxation is already in normalized units (entries of order 1); on the
    # Sec. 6.1 target (m = 20, N = 100) the warm-started tightening LPs then take 7 % fewer
    # dual simplex iterations and each run skips the scaling pass (bounds stay safe: they are
    # recomputed from the duals whatever the solver's accuracy)
    highs.setOptionValue('simplex_scale_strategy', 0)
    return highs


@dataclass
class Box:
    """Camera entries a_q in [camera_lo, camera_hi] (normalized units), alpha_i in [alpha_lo, alpha_hi]."""

    camera_lo: np.ndarray
    camera_hi: np.ndarray
    alpha_lo: np.ndarray
    alpha_hi: np.ndarray

    def copy(self) -> 'Box':
        return Box(self.camera_lo.copy(), self.camera_hi.copy(), self.alpha_lo.copy(), self.alpha_hi.copy())

    @property
    def camera_centre(self) -> np.ndarray:
        return 0.5 * (self.camera_lo + self.camera_hi)

    @property
    def camera_width(self) -> np.ndarray:
        return self.camera_hi - self.camera_lo

    def split(self, index: int) -> tuple['Box', 'Box']:
        """Bisect camera entry ``index`` (Sec. 5: the longest camera edge)."""
        middle = 0.5 * (self.camera_lo[index] + self.camera_hi[index])
        low, high = self.copy(), self.copy()
        low.camera_hi[index] = middle
        high.camera_lo[index] = middle
        return low, high

    def intersect(self, variable: int, sign: float, value: float) -> None:
        """Apply the bound sign * x_variable >= value, variables 0-5 the camera entries, 6 on
        the coefficients (sign > 0: a lower bound value, else an upper bound -value)."""
        if variable < 6:
            low, high, index = self.camera_lo, self.camera_hi, variable
        else:
            low, high, index = self.alpha_lo, self.alpha_hi, variable - 6
        if sign > 0:
            low[index] = max(low[index], value)
        else:
            high[index] = min(high[index], -value)

    def is_empty(self) -> bool:
        return bool(np.any(self.camera_lo > self.camera_hi) or np.any(self.alpha_lo > self.alpha_hi)
                    or self.alpha_lo.sum() > 1.0 or self.alpha_hi.sum() < 1.0)


def orthographic_possible(box: Box) -> bool:
    """Can the box hold orthogonal camera rows of equal norm (end of Sec. 4.3)?

    Interval test: the ranges of a_1 . a_2 and of |a_1|^2 - |a_2|^2 over the box (both are sums
    of terms in disjoint entries, so their ranges are exact) must contain 0.
    """
    lo, hi = box.camera_lo, box.camera_hi
    products = np.stack([lo[:3] * lo[3:], lo[:3] * hi[3:], hi[:3] * lo[3:], hi[:3] * hi[3:]])
    dot_lo, dot_hi = products.min(axis=0).sum(), products.max(axis=0).sum()
    square_lo = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(lo ** 2, hi ** 2))
    square_hi = np.maximum(lo ** 2, hi ** 2)
    diff_lo = square_lo[:3].sum() - square_hi[3:].sum()
    diff_hi = square_hi[:3].sum() - square_lo[3:].sum()
    return bool(dot_lo <= 0.0 <= dot_hi and diff_lo <= 0.0 <= diff_hi)


def _bounds(box: Box) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the variables 0..5 (camera) and 6.. (alpha) of ``box``."""
    return np.r_[box.camera_lo, box.alpha_lo], np.r_[box.camera_hi, box.alpha_hi]


class TighteningRound:
    """One round of bound tightening over ``box``, shared by the threads that run it: the
    (variable, sign) LPs are handed out in order (min then max of each of ``variables``),
    every proven bound is intersected into the shared box at once, and each thread's
    Gauss-Seidel rebuild reads that box, so the threads see each other's bounds within the
    round. Every bound is valid for all the points of ``box`` with objective <= its LP's
    cutoff, so the intersection is valid for all the points with objective <= the smallest
    cutoff. ``check`` (callable(relaxation, box) -> True to stop) is run, by the thread that
    completed it, after every ``check_every``-th LP (0 = never): the search bounds the
    current box there and ends the round once that closes the gap."""

    def __init__(self, box: Box, variables, check_every: int = 0, check=None):
        self.box = box.copy()
        self.start_lo, self.start_hi = _bounds(box)
        self.tasks = [(int(v), sign) for v in variables for sign in (1.0, -1.0)]
        self.check_every = int(check_every) if check is not None else 0
        self.check = check
        self._lock = threading.Lock()
        self._position = 0
        self._completed = 0
        self._due = 0
        self.empty = False
        self.stopped = False
        self.checks = 0

    def next_task(self):
        with self._lock:
            if self.stopped or self.empty or self._position >= len(self.tasks):
                return None
            task = self.tasks[self._position]
            self._position += 1
            return task

    def publish(self, variable: int, sign: float, value: float) -> bool:
        """Intersect the bound sign * x_variable >= value; False when the box became empty."""
        with self._lock:
            box = self.box
            box.intersect(variable, sign, value)
            if box.is_empty():
                self.empty = True
            self._completed += 1
            if self.check_every and self._completed % self.check_every == 0:
                self._due += 1
            return not self.empty

    def prove_empty(self):
        with self._lock:
            self.empty = True

    def check_due(self) -> bool:
        with self._lock:
            if self._due and not self.stopped and not self.empty:
                self._due -= 1
                return True
            return False

    def run_check(self, relaxation: 'McCormickRelaxation'):
        box = self.snapshot()
        if box is None:
            return
        self.checks += 1
        if self.check(relaxation, box):
            with self._lock:
                self.stopped = True

    def snapshot(self) -> Box | None:
        """A copy of the current box (None once it is proven empty)."""
        with self._lock:
            return None if self.empty else self.box.copy()


@dataclass
class RelaxationResult:
    bound: float              # safe lower bound (normalized units); inf when the box holds nothing <= cutoff
    camera: np.ndarray | None  # the relaxation's camera (6,) and coefficients, for the upper bound
    alpha: np.ndarray | None
    status: str
    basis: object = None       # HiGHS basis (L1) for warm starts


class McCormickRelaxation:
    """The LP (L1) or QP (L2) relaxation of one problem, built once; per box only the
    envelope coefficients and bounds change (``set_box``)."""

    def __init__(self, problem: BilinearProblem, orthographic: bool = False):
        self.problem = problem
        self.norm = problem.norm
        self.orthographic = bool(orthographic)
        m, n = problem.num_exemplars, problem.num_points
        self.m, self.n = m, n
        if self.norm == 'l1':
            # residual rows: sum_{k,i} X_ijk gamma_(3r+k)i + t_r + e+_l - e-_l = u_l (l = 2 j + r)
            entries = np.arange(2 * n)
            point, row = entries // 2, entries % 2
            e_, k_, i_ = np.meshgrid(entries, np.arange(3), np.arange(m), indexing='ij')
            residual_rows = e_.ravel()
            residual_cols = ((3 * row[:, None, None] + k_) * m + i_).ravel()          # gamma index
            residual_vals = problem.exemplars[i_, point[:, None, None], k_].ravel()
            residual_rhs = problem.image.reshape(-1)
            self.omega = problem.weights.reshape(-1)
            self.entry_rows = row
            self.objective_offset = 0.0
        else:
            # L2, compressed: per image row r, sum_j omega_jr (u_jr - D_j gamma_r)^2 with the design
            # D_j = (X_ijk)_(k, i) equals |b_r - R_r gamma_r|^2 + c_r for the QR factorization
            # sqrt(omega_r) D = Q_r R_r, b_r = Q_r' sqrt(omega_r) u_r; the rows become
            # R_r gamma_r + z_r = b_r with the objective sum z^2 + c (no offset: everything is
            # centred with these weights)
            design = problem.exemplars.transpose(1, 2, 0).reshape(n, 3 * m)   # column k m + i
            residual_rows, residual_cols, residual_vals, residual_rhs = [], [], [], []
            offset, start_row = 0.0, 0
            for r in range(2):
                root = np.sqrt(problem.weights[:, r])
                q_factor, r_factor = np.linalg.qr(design * root[:, None])
                b = q_factor.T @ (root * problem.image[:, r])
                offset += float(np.sum((root * problem.image[:, r]) ** 2) - np.sum(b ** 2))
                rr, cc = np.nonzero(np.abs(r_factor) > 0)
                residual_rows.append(start_row + rr)
                residual_cols.append(3 * r * m + cc)
                residual_vals.append(r_factor[rr, cc])
                residual_rhs.append(b)
                start_row += len(b)
            residual_rows, residual_cols = np.concatenate(residual_rows), np.concatenate(residual_cols)
            residual_vals, residual_rhs = np.concatenate(residual_vals), np.concatenate(residual_rhs)
            self.omega = np.ones(len(residual_rhs))
            self.objective_offset = max(offset, 0.0)
            self.entry_rows = np.repeat([0, 1], len(residual_rhs) // 2)
        omega = self.omega
        entries_count = len(omega)
        # ---- variable layout
        index = 0
        self.i_camera = index; index += 6
        self.i_alpha = index; index += m
        self.i_gamma = index; index += 6 * m              # gamma index q * m + i
        self.i_offset = index
        if self.norm == 'l1':
            index += 2
        self.i_dot = index                                   # orthographic: a_1k a_2k (3), a_q^2 (6)
        if self.orthographic:
            index += 9
        self.i_residual = index
        index += 2 * entries_count if self.norm == 'l1' else entries_count
        self.num_vars = index
        # ---- rows: residual | McCormick (24 m) | RLT (6) | simplex (1) | orthographic | cutoff (L1)
        rows, cols, vals = [residual_rows], [self.i_gamma + residual_cols], [residual_vals]
        entries = np.arange(entries_count)
        if self.norm == 'l1':
            rows += [entries, entries, entries]
            cols += [self.i_offset + self.entry_rows, self.i_residual + entries,
                     self.i_residual + entries_count + entries]
            vals += [np.ones(entries_count), np.ones(entries_count), -np.ones(entries_count)]
        else:
            rows.append(entries)
            cols.append(self.i_residual + entries)
            vals.append(np.ones(entries_count))
        self.num_residual_rows = entries_count
        start = entries_count
        # McCormick rows: row start + (q m + i) 4 + kind, entries gamma (1), alpha_i, a_q (box-dependent)
        q_, i_, kind_ = np.meshgrid(np.arange(6), np.arange(m), np.arange(4), indexing='ij')
        self.mccormick_rows = start + ((q_ * m + i_) * 4 + kind_).ravel()
        rows += [self.mccormick_rows] * 3
        cols += [(self.i_gamma + q_ * m + i_).ravel(), (self.i_alpha + i_).ravel(), (self.i_camera + q_).ravel()]
        vals += [np.ones(self.mccormick_rows.size), np.full(self.mccormick_rows.size, np.nan),
                 np.full(self.mccormick_rows.size, np.nan)]
        self._alpha_cols = (self.i_alpha + i_).ravel()
        self._camera_cols = (self.i_camera + q_).ravel()
        start += 24 * m
        # RLT: sum_i gamma_qi - a_q = 0
        self.rlt_rows = start + np.arange(6)
        q_, i_ = np.meshgrid(np.arange(6), np.arange(m), indexing='ij')
        rows += [(start + q_).ravel(), self.rlt_rows]
        cols += [(self.i_gamma + q_ * m + i_).ravel(), self.i_camera + np.arange(6)]
        vals += [np.ones(6 * m), -np.ones(6)]
        start += 6
        self.simplex_row = start
        rows.append(np.full(m, start)); cols.append(self.i_alpha + np.arange(m)); vals.append(np.ones(m))
        start += 1
        if self.orthographic:
            start = self._orthographic_rows(start, rows, cols, vals)
        self.cutoff_row = None
        if self.norm == 'l1':
            self.cutoff_row = start
            rows.append(np.full(2 * entries_count, start))
            cols.append(self.i_residual + np.arange(2 * entries_count))
            vals.append(np.concatenate([omega, omega]))
            start += 1
        self.num_rows = start
        rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
        matrix = sp.csc_matrix((np.arange(1, len(vals) + 1, dtype=float), (rows, cols)),
                               shape=(self.num_rows, self.num_vars))
        matrix.sort_indices()
        # where each COO entry landed in the CSC data (entries are unique)
        self._slot = np.empty(len(vals), dtype=np.int64)
        self._slot[matrix.data.astype(np.int64) - 1] = np.arange(len(vals))
        matrix.data = vals[matrix.data.astype(np.int64) - 1]
        self.matrix = matrix
        self._coo_rows = rows
        self._coo_cols = cols
        self._dynamic = {}   # name -> positions in matrix.data
        self._locate_dynamic()
        gamma_cols = slice(self.i_gamma, self.i_gamma + 6 * m)
        self._abs_design = abs(matrix[:entries_count, gamma_cols]).tocsr()     # |X| rows of the residuals
        # ---- bounds and cost
        self.row_lo = np.zeros(self.num_rows)
        self.row_hi = np.zeros(self.num_rows)
        self.row_lo[:entries_count] = self.row_hi[:entries_count] = residual_rhs
        self.row_lo[self.simplex_row] = self.row_hi[self.simplex_row] = 1.0
        self.col_lo = np.full(self.num_vars, -INF)
        self.col_hi = np.full(self.num_vars, INF)
        self.cost = np.zeros(self.num_vars)
        self.quadratic = np.zeros(self.num_vars)      # diagonal of P (objective 0.5 x'Px + c'x)
        if self.norm == 'l1':
            self.cost[self.i_residual:] = np.concatenate([omega, omega])
        else:
            self.quadratic[self.i_residual:] = 2.0 * omega
        self._highs = None
        self._basis = None
        self._lp_arrays = None
        self.solves = 0
        self.iterations = 0       # simplex iterations (L1)
        self.lp_seconds = 0.0     # thread CPU seconds in HiGHS (L1)

    # ------------------------------------------------------------------ construction helpers
    def _orthographic_rows(self, start, rows, cols, vals):
        """Envelopes of p_k = a_1k a_2k (4 rows each) and s_q = a_q^2 (3 tangents and a secant
        each), then sum_k p_k = 0 and sum_k s_k - s_(3+k) = 0."""
        self.dot_rows = start + np.arange(12)
        for k in range(3):
            for kind in range(4):
                r = start + 4 * k + kind
                rows += [np.array([r] * 3)]
                cols += [np.array([self.i_dot + k, self.i_camera + k, self.i_camera + 3 + k])]
                vals += [np.array([1.0, np.nan, np.nan])]
        start += 12
        self.square_rows = start + np.arange(24)
        for q in range(6):
            for kind in range(4):
                r = start + 4 * q + kind
                rows += [np.array([r, r])]
                cols += [np.array([self.i_dot + 3 + q, self.i_camera + q])]
                vals += [np.array([1.0, np.nan])]
        start += 24
        rows += [np.full(3, start), np.full(6, start + 1)]
        cols += [self.i_dot + np.arange(3), self.i_dot + 3 + np.arange(6)]
        vals += [np.ones(3), np.r_[np.ones(3), -np.ones(3)]]
        return start + 2

    def _positions(self, rows, cols):
        """Positions in matrix.data of the entries (rows[t], cols[t])."""
        lookup = {(int(r), int(c)): slot for slot, (r, c) in enumerate(zip(self._coo_rows, self._coo_cols))}
        return np.array([self._slot[lookup[(int(r), int(c))]] for r, c in zip(rows, cols)], dtype=np.int64)

    def _locate_dynamic(self):
        self._dynamic['mc_alpha'] = self._positions(self.mccormick_rows, self._alpha_cols)
        self._dynamic['mc_camera'] = self._positions(self.mccormick_rows, self._camera_cols)
        if self.orthographic:
            dot_rows = np.repeat(self.dot_rows, 1)
            k = np.repeat(np.arange(3), 4)
            self._dynamic['dot_x'] = self._positions(dot_rows, self.i_camera + k)
            self._dynamic['dot_y'] = self._positions(dot_rows, self.i_camera + 3 + k)
            q = np.repeat(np.arange(6), 4)
            self._dynamic['square_a'] = self._positions(self.square_rows, self.i_camera + q)

    # ------------------------------------------------------------------ per box
    def set_box(self, box: Box, cutoff: float):
        """Write the envelopes of ``box`` and the residual caps implied by objective <= cutoff."""
        m, n = self.m, self.n
        lo, hi = box.camera_lo[:, None], box.camera_hi[:, None]            # (6, 1)
        alo, ahi = box.alpha_lo[None, :], box.alpha_hi[None, :]             # (1, m)
        ones = np.ones((6, m))
        # kinds (a)-(d): gamma - ca alpha - cm a  >= / <=  -const  (eqs. (5)-(6))
        alpha_coef = np.stack([lo * ones, hi * ones, hi * ones, lo * ones], axis=-1)
        camera_coef = np.stack([alo * ones, ahi * ones, alo * ones, ahi * ones], axis=-1)
        const = np.stack([lo * alo, hi * ahi, hi * alo, lo * ahi], axis=-1)
        data = self.matrix.data
        data[self._dynamic['mc_alpha']] = -alpha_coef.ravel()
        data[self._dynamic['mc_camera']] = -camera_coef.ravel()
        lower_kind = np.array([True, True, False, False])
        self.row_lo[self.mccormick_rows] = np.where(lower_kind, -const, -INF).ravel()
        self.row_hi[self.mccormick_rows] = np.where(lower_kind, INF, -const).ravel()
        cam = slice(self.i_camera, self.i_camera + 6)
        self.col_lo[cam], self.col_hi[cam] = box.camera_lo, box.camera_hi
        alp = slice(self.i_alpha, self.i_alpha + m)
        self.col_lo[alp], self.col_hi[alp] = box.alpha_lo, box.alpha_hi
        corners = np.stack([lo * alo, lo * ahi, hi * alo, hi * ahi])
        gam = slice(self.i_gamma, self.i_gamma + 6 * m)
        gamma_lo, gamma_hi = corners.min(axis=0).ravel(), corners.max(axis=0).ravel()
        self.col_lo[gam], self.col_hi[gam] = gamma_lo, gamma_hi
        if self.orthographic:
            self._set_orthographic(box)
        omega = self.omega
        entries = self.num_residual_rows
        if self.norm == 'l1':
            cap = cutoff / omega
            res = slice(self.i_residual, self.i_residual + 2 * entries)
            self.col_lo[res], self.col_hi[res] = 0.0, np.concatenate([cap, cap])
            fitted = self._abs_design @ np.maximum(np.abs(gamma_lo), np.abs(gamma_hi))
            reach = np.abs(self.row_hi[:entries]) + fitted + cap
            for r in range(2):
                bound = float(reach[self.entry_rows == r].min())
                self.col_lo[self.i_offset + r], self.col_hi[self.i_offset + r] = -bound, bound
            self.row_lo[self.cutoff_row], self.row_hi[self.cutoff_row] = -INF, cutoff - self.objective_offset
        else:
            cap = np.sqrt(max(cutoff - self.objective_offset, 0.0) / omega)
            res = slice(self.i_residual, self.i_residual + entries)
            self.col_lo[res], self.col_hi[res] = -cap, cap

    def _set_orthographic(self, box: Box):
        lo, hi = box.camera_lo, box.camera_hi
        data = self.matrix.data
        x_lo, x_hi, y_lo, y_hi = lo[:3], hi[:3], lo[3:], hi[3:]
        # p - cx x - cy y >= / <= const for the four McCormick inequalities of x y
        cx = np.stack([y_lo, y_hi, y_lo, y_hi], axis=1)          # (3, 4)
        cy = np.stack([x_lo, x_hi, x_hi, x_lo], axis=1)
        const = np.stack([-x_lo * y_lo, -x_hi * y_hi, -x_hi * y_lo, -x_lo * y_hi], axis=1)
        data[self._dynamic['dot_x']] = -cx.ravel()
        data[self._dynamic['dot_y']] = -cy.ravel()
        lower_kind = np.array([True, True, False, False])
        self.row_lo[self.dot_rows] = np.where(lower_kind, const, -INF).ravel()
        self.row_hi[self.dot_rows] = np.where(lower_kind, INF, const).ravel()
        # s - 2 c a >= -c^2 at c = lo, hi, mid; s - (lo + hi) a <= -lo hi
        mid = 0.5 * (lo + hi)
        coef = np.stack([2 * lo, 2 * hi, 2 * mid, lo + hi], axis=1)
        data[self._dynamic['square_a']] = -coef.ravel()
        bound = np.stack([-lo ** 2, -hi ** 2, -mid ** 2, -lo * hi], axis=1)
        lower_kind = np.array([True, True, True, False])
        self.row_lo[self.square_rows] = np.where(lower_kind, bound, -INF).ravel()
        self.row_hi[self.square_rows] = np.where(lower_kind, INF, bound).ravel()
        products = np.stack([x_lo * y_lo, x_lo * y_hi, x_hi * y_lo, x_hi * y_hi])
        dot = slice(self.i_dot, self.i_dot + 3)
        self.col_lo[dot], self.col_hi[dot] = products.min(axis=0), products.max(axis=0)
        square_lo = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(lo ** 2, hi ** 2))
        sq = slice(self.i_dot + 3, self.i_dot + 9)
        self.col_lo[sq], self.col_hi[sq] = square_lo, np.maximum(lo ** 2, hi ** 2)

    # ------------------------------------------------------------------ safe bounds
    def safe_bound(self, cost, row_dual, ball: float | None = None) -> float:
        """Weak duality: for x in the column box with row_lo <= A x <= row_hi,
        0.5 x'Px + c'x >= sum_k min(pi_k lo_k, pi_k hi_k) + sum_v min_{x_v in box} (0.5 P_v x_v^2 + d_v x_v),
        d = c - A' pi. With ``ball`` (L2 tightening) the residual block is bounded instead by
        sum omega r^2 <= ball: min d_r . r = -sqrt(ball) |d_r / sqrt(omega)|."""
        pi = np.array(row_dual, dtype=float)
        pi[(pi > 0) & ~np.isfinite(self.row_lo)] = 0.0
        pi[(pi < 0) & ~np.isfinite(self.row_hi)] = 0.0
        row_term = float(np.sum(np.where(pi > 0, pi * np.where(np.isfinite(self.row_lo), self.row_lo, 0.0),
                                         pi * np.where(np.isfinite(self.row_hi), self.row_hi, 0.0))))
        reduced = cost - self.matrix.T @ pi
        lo, hi, p = self.col_lo, self.col_hi, self.quadratic
        if ball is not None:
            res = slice(self.i_residual, self.num_vars)
            ball_term = -np.sqrt(ball) * float(np.linalg.norm(reduced[res] / np.sqrt(self.omega)))
            reduced = reduced.copy()
            keep = np.ones(self.num_vars, dtype=bool)
            keep[res] = False
        else:
            ball_term = 0.0
            keep = np.ones(self.num_vars, dtype=bool)
        lo, hi, p, d = lo[keep], hi[keep], p[keep], reduced[keep]
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            return -INF
        # minimize 0.5 p x^2 + d x over [lo, hi]
        with np.errstate(divide='ignore', invalid='ignore'):
            stationary = np.where(p > 0, -d / p, 0.0)
        x = np.where(p > 0, np.clip(stationary, lo, hi), np.where(d > 0, lo, hi))
        column_term = float(np.sum(0.5 * p * x ** 2 + d * x))
        return row_term + column_term + ball_term

    # ------------------------------------------------------------------ solvers
    def lower_bound(self, box: Box, cutoff: float, basis=None) -> RelaxationResult:
        """The relaxation's safe lower bound over ``box`` (for points with objective <= cutoff).
        L1: ``basis`` (a HiGHS basis of a related box, e.g. the parent's) warm-starts the simplex;
        the result's ``basis`` warm-starts the children."""
        self.set_box(box, cutoff)
        if self.norm == 'l1':
            return self._solve_lp(self.cost, basis)
        return self._solve_qp()

    def _pass_model(self, highs, cost):
        import highspy
        """Load the LP (current box) into ``highs`` from the arrays directly (building a
        highspy.HighsLp object first costs several times more per rebuild)."""
        if self._lp_arrays is None:
            self._lp_arrays = (self.matrix.indptr.astype(np.int32), self.matrix.indices.astype(np.int32),
                               np.zeros(self.num_vars, dtype=np.int32))      # all continuous
        start, index, integrality = self._lp_arrays
        status = highs.passModel(self.num_vars, self.num_rows, int(self.matrix.nnz), 1, 1, 0.0,
                                 np.asarray(cost, dtype=float), self.col_lo, self.col_hi, self.row_lo, self.row_hi,
                                 start, index, self.matrix.data, integrality)
        if status != highspy.HighsStatus.kOk:
            raise RuntimeError(f'HiGHS rejected the relaxation LP: {status}')

    def _highs_instance(self):
        if self._highs is None:
            self._highs = _new_highs()
        return self._highs

    def _run_highs(self, deadline: float = INF):
        """Run HiGHS (at most ``MAX_LP_SECONDS`` and until ``deadline``); on a non-optimal,
        non-infeasible exit (e.g. a warm start that stalls) retry once from scratch.
        Returns 'optimal', 'infeasible' or HiGHS's status text."""
        import highspy
        highs = self._highs_instance()
        status = None
        for attempt in range(2):
            budget = min(MAX_LP_SECONDS, deadline - time.perf_counter())
            if budget <= 0:
                return 'time_limit'
            # HiGHS compares time_limit with the instance's accumulated run time
            highs.setOptionValue('time_limit', float(highs.getRunTime() + budget))
            started = time.thread_time()
            highs.run()
            self.lp_seconds += time.thread_time() - started
            self.solves += 1
            self.iterations += int(highs.getInfo().simplex_iteration_count)
            status = highs.getModelStatus()
            if status == highspy.HighsModelStatus.kOptimal:
                return 'optimal'
            if status == highspy.HighsModelStatus.kInfeasible:
                return 'infeasible'
            highs.clearSolver()
        return highs.modelStatusToString(status)

    def _solve_lp(self, cost, basis=None) -> RelaxationResult:
        highs = self._highs_instance()
        self._pass_model(highs, cost)
        if basis is not None:
            highs.setBasis(basis)
        status = self._run_highs()
        if status == 'infeasible':
            return RelaxationResult(INF, None, None, status)
        if status != 'optimal':
            return RelaxationResult(-INF, None, None, status)
        solution = highs.getSolution()
        x = np.asarray(solution.col_value)
        bound = self.safe_bound(cost, np.asarray(solution.row_dual)) + self.objective_offset
        return RelaxationResult(bound, x[:6].copy(), x[self.i_alpha:self.i_alpha + self.m].copy(), status,
                                highs.getBasis())

    def _clarabel_data(self, cost, ball: float | None):
        """Rows as Clarabel cones: equalities (zero cone), then <= rows, >= rows (negated) and the
        finite column bounds (nonnegative cone), then the cutoff ball (second-order cone)."""
        import clarabel
        A = self.matrix.tocsr()
        equal = self.row_lo == self.row_hi
        upper = ~equal & np.isfinite(self.row_hi)
        lower = ~equal & np.isfinite(self.row_lo)
        finite_hi = np.isfinite(self.col_hi)
        finite_lo = np.isfinite(self.col_lo)
        identity = sp.identity(self.num_vars, format='csr')
        blocks = [A[equal], A[upper], -A[lower], identity[finite_hi], -identity[finite_lo]]
        rhs = [self.row_hi[equal], self.row_hi[upper], -self.row_lo[lower],
               self.col_hi[finite_hi], -self.col_lo[finite_lo]]
        cones = [clarabel.ZeroConeT(int(equal.sum())),
                 clarabel.NonnegativeConeT(int(upper.sum() + lower.sum() + finite_hi.sum() + finite_lo.sum()))]
        if ball is not None:
            res = np.arange(self.i_residual, self.num_vars)
            soc = sp.csr_matrix((-np.sqrt(self.omega), (np.arange(1, len(res) + 1), res)),
                                shape=(len(res) + 1, self.num_vars))
            blocks.append(soc)
            rhs.append(np.r_[np.sqrt(ball), np.zeros(len(res))])
            cones.append(clarabel.SecondOrderConeT(len(res) + 1))
        self._row_groups = (equal, upper, lower)
        return sp.vstack(blocks).tocsc(), np.concatenate(rhs), cones

    def _generic_duals(self, z) -> np.ndarray:
        """Clarabel's z (A x + s = b, KKT P x + q + A'z = 0) as row duals pi of row_lo <= A x <= row_hi."""
        equal, upper, lower = self._row_groups
        pi = np.zeros(self.num_rows)
        ne, nu, nl = int(equal.sum()), int(upper.sum()), int(lower.sum())
        pi[equal] = -z[:ne]
        pi[upper] = -z[ne:ne + nu]
        pi[lower] = z[ne + nu:ne + nu + nl]
        return pi

    def _solve_clarabel(self, cost, quadratic: bool, ball: float | None):
        import clarabel
        A, b, cones = self._clarabel_data(cost, ball)
        P = sp.diags(self.quadratic if quadratic else np.zeros(self.num_vars)).tocsc()
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        # the bound is recomputed from the duals (safe_bound), so the tolerance only sets how
        # close to the relaxation's optimum it is; 1e-8 costs fewer iterations than 1e-10 and
        # loses nothing measurable at epsilon = 1e-3
        settings.tol_gap_abs = settings.tol_gap_rel = 1e-8
        settings.tol_feas = 1e-8
        settings.max_iter = 200
        solution = clarabel.DefaultSolver(sp.triu(P).tocsc(), cost, A, b, cones, settings).solve()
        self.solves += 1
        return solution

    def _solve_qp(self) -> RelaxationResult:
        solution = self._solve_clarabel(self.cost, True, None)
        status = str(solution.status)
        if 'Infeasible' in status and 'Almost' not in status:
            return RelaxationResult(INF, None, None, 'infeasible')
        x, z = np.asarray(solution.x), np.asarray(solution.z)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(z))):
            return RelaxationResult(-INF, None, None, status)
        bound = self.safe_bound(self.cost, self._generic_duals(z)) + self.objective_offset
        return RelaxationResult(bound, x[:6].copy(), np.clip(x[self.i_alpha:self.i_alpha + self.m], 0, None),
                                'optimal' if status == 'Solved' else status)

    # ------------------------------------------------------------------ box tightening
    def tighten(self, box: Box, cutoff: float, variables, basis=None, deadline: float = INF,
                bases: dict | None = None, sequential: bool = False,
                shared: 'TighteningRound | None' = None, duals: dict | None = None) -> Box | None:
        """Optimality-based bound tightening of the boxes Q_a and Q_alpha of eq. (3): for each
        camera entry q < 6 and coefficient 6 + i in ``variables``, minimize and maximize it over
        the relaxation of ``box`` restricted to objective <= cutoff. Each new bound is the safe
        bound of its LP (L1) or SOCP (L2), so no point of the box with objective <= cutoff is
        lost. With ``sequential`` (Gauss-Seidel) the envelopes are rebuilt from the tightened
        box before an LP whenever some bound has moved by more than 1 % of its variable's width
        since they were last built; that is still a relaxation of the same points (they all lie
        in the tightened box), so later LPs in the same round see tighter envelopes: at m = 20,
        N = 100 this needs about 40 % fewer LPs than taking every extreme over the starting
        relaxation (Jacobi). Stops early (keeping what it has, which is still valid) at
        ``deadline`` (time.perf_counter()). ``bases`` maps (variable, sign) to the optimal HiGHS
        basis of the same LP for a related box (the parent's, or the previous round's): each LP
        starts from it, which cuts the simplex iterations several-fold, and the dict is updated
        with this box's bases. ``shared`` (a :class:`TighteningRound` over ``box``, whose tasks
        and box several threads share) hands out the LPs and collects the bounds; without it
        the round is private. ``duals`` (a dict) receives each LP's row duals under (variable,
        sign), for :meth:`dual_tighten`. Returns the tightened box, or None when the relaxation
        proves that no such point exists."""
        work = shared if shared is not None else TighteningRound(box, variables)
        model = work.snapshot()
        if model is None:
            return None
        self.set_box(model, cutoff)
        if self.norm == 'l1':
            highs = self._highs_instance()
            self._pass_model(highs, np.zeros(self.num_vars))
            if basis is not None:
                highs.setBasis(basis)
        all_columns = np.arange(self.num_vars, dtype=np.int32)
        count = 6 + self.m
        columns = np.r_[self.i_camera + np.arange(6), self.i_alpha + np.arange(self.m)]
        threshold = 1e-2 * np.maximum(work.start_hi - work.start_lo, 1e-300)
        slack = 1e-9 * np.maximum(work.start_hi - work.start_lo, 1e-300)
        # filtering (Gleixner et al. 2017): every solution met is feasible for all the LPs over
        # the current envelopes; once one has x_v at a bound, that bound cannot be tightened
        # and its LP is skipped
        seen_lo, seen_hi = np.full(count, INF), np.full(count, -INF)
        rebuild = False
        while time.perf_counter() <= deadline:
            task = work.next_task()
            if task is None:
                break
            variable, sign = task
            if sequential or rebuild:
                current = work.snapshot()
                if current is None:
                    return None
                low, high = _bounds(current)
                model_low, model_high = _bounds(model)
                if rebuild or np.any(low - model_low > threshold) or np.any(model_high - high > threshold):
                    # Gauss-Seidel: the next LPs see the tighter envelopes (still a valid
                    # relaxation of the points of ``box`` with objective <= cutoff)
                    model = current
                    self.set_box(model, cutoff)
                    if self.norm == 'l1':
                        current_basis = highs.getBasis()
                        self._pass_model(highs, np.zeros(self.num_vars))
                        highs.setBasis(current_basis)
                    seen_lo, seen_hi = np.full(count, INF), np.full(count, -INF)
                    rebuild = False
            model_low, model_high = _bounds(model)
            if (sign > 0 and seen_lo[variable] <= model_low[variable] + slack[variable]) or \
                    (sign < 0 and seen_hi[variable] >= model_high[variable] - slack[variable]):
                continue
            column = columns[variable]
            cost = np.zeros(self.num_vars)
            cost[column] = sign
            if self.norm == 'l1':
                highs.changeColsCost(self.num_vars, all_columns, cost)
                if bases is not None and (variable, sign) in bases:
                    highs.setBasis(bases[(variable, sign)])
                status = self._run_highs(deadline)
                if status == 'infeasible':
                    work.prove_empty()
                    return None
                if status != 'optimal':
                    continue
                solution = highs.getSolution()
                row_dual = np.asarray(solution.row_dual)
                value = self.safe_bound(cost, row_dual)
                point = np.asarray(solution.col_value)[columns]
                if bases is not None:
                    bases[(variable, sign)] = highs.getBasis()
            else:
                value, point, row_dual = self._socp_extreme(cost, cutoff, columns)
                if value == INF:
                    work.prove_empty()
                    return None
            if duals is not None and row_dual is not None and np.isfinite(value):
                duals[(variable, sign)] = row_dual
            if point is not None:
                seen_lo, seen_hi = np.minimum(seen_lo, point), np.maximum(seen_hi, point)
            if not np.isfinite(value):
                continue
            # value is a safe lower bound of sign * x over the relaxation
            if not work.publish(variable, sign, value):
                return None
            if work.check_due():
                # the round's owner bounds the current box (this relaxation's model is
                # overwritten, so it is rebuilt before the next LP)
                work.run_check(self)
                rebuild = True
        return work.snapshot()

    def dual_tighten(self, box: Box, cutoff: float, duals: dict, passes: int = 2) -> Box | None:
        """Bound tightening without solving anything: each stored dual vector of a tightening
        LP (:meth:`tighten`'s ``duals``, from the same box or a larger one) is re-evaluated as
        the safe bound of its variable over the relaxation of the *current* box. Weak duality
        holds for any multipliers, so these bounds are valid for the points of ``box`` with
        objective <= cutoff, whatever box the multipliers came from; and because the box has
        shrunk since they were optimal (other variables' bounds, tighter envelopes), they are
        tighter than the LP values were. Gauss-Seidel over the variables, ``passes`` times. On
        the Sec. 6.1 data (m = 20, N = 100) after the second root round one pass shrinks the
        ranges by about a quarter and a second by 4 % more, at the cost of about one LP
        for all 52 bounds. Returns None when the box is proven empty."""
        tightened = box.copy()
        keys = sorted(duals)
        ball = cutoff - self.objective_offset if self.norm == 'l2' else None
        if ball is not None and ball <= 0:
            return None
        for _ in range(passes):
            for variable, sign in keys:
                self.set_box(tightened, cutoff)
                column = self.i_camera + variable if variable < 6 else self.i_alpha + variable - 6
                cost = np.zeros(self.num_vars)
                cost[column] = sign
                value = self.safe_bound(cost, duals[(variable, sign)], ball=ball)
                if not np.isfinite(value):
                    continue
                tightened.intersect(variable, sign, value)
                if tightened.is_empty():
                    return None
        return tightened

    def _socp_extreme(self, cost, cutoff, columns):
        """Safe lower bound of cost . x over the L2 relaxation with sum omega r^2 <= cutoff, and
        the solution's values in ``columns`` (None if unusable)."""
        ball = cutoff - self.objective_offset
        if ball <= 0:
            return INF, None, None
        solution = self._solve_clarabel(cost, False, ball)
        status = str(solution.status)
        if 'Infeasible' in status and 'Almost' not in status:
            return INF, None, None
        z, x = np.asarray(solution.z), np.asarray(solution.x)
        if not np.all(np.isfinite(z)):
            return -INF, None, None
        point = x[columns] if status == 'Solved' and np.all(np.isfinite(x)) else None
        row_dual = self._generic_duals(z)
        return self.safe_bound(cost, row_dual, ball=ball), point, row_dual
