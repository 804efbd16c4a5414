"""Shape*: certifiably optimal shape reconstruction (Yang & Carlone 2020, Sec. 5).

Pipeline per problem: translation elimination and normalization (Theorem 4, Sec. 5.1),
the order-2 moment relaxation (Prop. 9, or Prop. 6 with ``full_relaxation=True``) solved by
SCS on conic data built once per K, rounding (Prop. 7), a local polish of the rounded
point, a lower bound that is valid whatever SCS returned, the relative gap (eq. (24)) and
the translation (eq. (15)).
"""
from __future__ import annotations

import functools
import threading
import time
from dataclasses import dataclass

import numpy as np
import scs

from .certificate import (Certificate, eigenvalue_ratio, moment_spectrum, numerical_rank,
                          relative_gap, round_moment_matrix)
from .dual_certificate import ACTIVE_COEFFICIENT, CandidateCertifier
from .estimate import Estimate
from .local import altern, refine
from .problem import NormalizedProblem, ProblemError, ShapeProblem, validate_basis, validate_parameters
from .relaxation import MomentRelaxation

# Coefficients within this fraction of the box edge count as touching the bound.
BOUND_CONTACT = 1e-4
# The local look beyond the box runs when some coefficient exceeds this fraction of the box.
OUTSIDE_CHECK_FROM = 0.9
# Altern iterations of the local candidate (the LM polish of _candidate converges it). Measured
# (Sec. 7.1, 40 problems per K, interleaved): 1 iteration certifies the same candidates as 5
# (every one by the fast path at K = 5, 10, 20; the same objectives and certificates on noisy
# car and human views), K = 5 in 20.1 ms instead of 22.9 ms.
CANDIDATE_ALTERN_ITERATIONS = 1
# The dual certificate search stops once the bound its spectra imply is within this fraction
# of gap_tolerance (the valid bound, recomputed after, differs from it by round-off).
SEARCH_GAP_FRACTION = 0.5
# A basis whose centred shapes have sigma_min / sigma_max below this is nearly collinear
# (exemplar models: car 7.5e-4, human 6.4e-4; Gaussian Sec. 7.1 bases 0.4-0.9): the search from
# the least-norm start never certifies those (measured on the car: 0 of 6 in 300 spectra), so
# it starts from the trivial certificate at once.
COLLINEAR_BASIS = 1e-2
# Dual warm starts (DualState, solve_problem's dual_start): how the search's start is chosen.
# 'certified' (the default): from the carried dual when it certified its own problem, else from
# the trivial certificate (a carried dual that failed tends to keep failing); 'warm': from the
# carried dual whenever there is one; 'shipped': always from the trivial certificate; 'select':
# from the carried dual when its starting penalty is below WARM_START_RATIO times the trivial
# certificate's (both penalties cost one spectrum each, counted in the budget), else from the
# trivial certificate; 'split': the start 'select' would take with half the budget, then, when
# that did not certify, the other with the rest. Measured on perspective car streams
# (bench/bench_stream_certificates.py, docs/certificate.md#certifying-streams): 94 % of the
# frames certified by every start; median 15 spectra from the carried dual ('warm',
# 'certified'), 19 from the trivial certificate, 19 with 'select' (its two penalties included;
# the lower penalty does not predict the shorter search), 21 with the probe's ratio 0.2.
DUAL_START_RULES = ('certified', 'warm', 'shipped', 'select', 'split')
WARM_START_RATIO = 1.0


def basis_condition(basis: np.ndarray) -> float:
    """sigma_min / sigma_max of the K centred basis shapes stacked as rows (1 for K = 1)."""
    centred = basis - basis.mean(axis=1, keepdims=True)
    values = np.linalg.svd(centred.reshape(len(basis), -1), compute_uv=False)
    return float(values[-1] / values[0]) if values[0] > 0 else 0.0


RELAXATIONS = ('stiefel', 'reduced', 'full')


@functools.lru_cache(maxsize=16)
def moment_relaxation(num_shapes: int, relaxation: str = 'stiefel') -> MomentRelaxation:
    """The data-independent conic structure, built once per (K, relaxation) and shared.

    'reduced': Prop. 9 verbatim (basis [1, c, r, c (x) r] over vec(R), size 10K + 10);
    'stiefel': the same basis reduction over the two rows of R that weak perspective sees
    (size 7K + 7, see relaxation.stiefel_constraints): the same problem, about 5x faster here;
    'full': Prop. 6 (basis [x]_2), for validation.
    """
    if relaxation not in RELAXATIONS:
        raise ProblemError('relaxation', f'unknown relaxation {relaxation!r}; choose one of {RELAXATIONS}')
    return MomentRelaxation(num_shapes, full=relaxation == 'full', stiefel=relaxation == 'stiefel')


@dataclass(frozen=True)
class DualState:
    """Where a dual certificate search ended, to start the search of a nearby problem (the next
    frame of one object) from it: ShapeStar.solve_problem(..., dual_start=state).

    dual: the search's final dual vector (SCS form, in the normalized units of the problem it
    searched); gram: relaxation.objective_gram_dual of that problem, the data term's share of a
    dual (the rest, dual - gram, are the constraint multipliers, which carry over to another
    problem); coefficient_scale: that problem's NormalizedProblem.coefficient_scale (caller
    coefficients per normalized one), to carry the dual to a problem normalized otherwise
    (:func:`carried_dual`); relaxation: (K, relaxation name) it belongs to; certified: whether
    its valid bound certified that problem; evaluations: the spectra it took; start: the start
    it took first ('shipped': the trivial certificate, or 'warm': a carried dual);
    start_penalty: the search's penalty there (CandidateCertifier.start_penalty). A DualState only
    changes where a search starts, never what is certified (only the valid lower bound of the
    final dual decides).
    """

    dual: np.ndarray
    gram: np.ndarray
    coefficient_scale: np.ndarray
    relaxation: tuple
    certified: bool
    evaluations: int
    start: str = 'shipped'
    start_penalty: float = float('nan')


def _dual_row_exponents(relaxation: MomentRelaxation) -> tuple[np.ndarray, np.ndarray]:
    """Per row of the conic data A (per dual entry): the exponents of c of its monomials (rows x K)
    and whether the row is homogeneous in c (every monomial of the row has the same exponents:
    all but the rows of the localizing matrices of 1 - c_k^2)."""
    cached = getattr(relaxation, '_dual_row_exponents', None)
    if cached is not None:
        return cached
    K = relaxation.num_shapes
    exponents = np.zeros((relaxation.num_moments, K))
    for index, monomial in enumerate(relaxation.monomials):
        for variable in monomial:
            if variable < K:
                exponents[index, variable] += 1.0
    A = relaxation.A.tocsr()
    rows = np.zeros((A.shape[0], K))
    homogeneous = np.ones(A.shape[0], dtype=bool)
    for row in range(A.shape[0]):
        columns = A.indices[A.indptr[row]:A.indptr[row + 1]]
        if len(columns) == 0:
            continue
        rows[row] = exponents[columns[0]]
        homogeneous[row] = bool(np.all(exponents[columns] == exponents[columns[0]]))
    relaxation._dual_row_exponents = (rows, homogeneous)
    return rows, homogeneous


def carried_dual(relaxation: MomentRelaxation, state: DualState, normalized: NormalizedProblem,
                 gram: np.ndarray | None = None) -> np.ndarray:
    """The warm start a DualState gives the search of ``normalized``: the previous final dual plus
    the change of the data term (gram of the new problem minus the old one's), so that the
    constraint multipliers carry over and A^T d = -q holds for the new objective. When the
    normalizations differ (c_n' = t c_n with t = old coefficient_scale / new), the constraint
    part is carried to the new variables first: a dual entry whose row is homogeneous of
    exponents a in c is divided by t^a (exact for the equalities, the moment matrix (a
    congruence) and the localizing matrices of c_k >= 0; those of 1 - c_k^2 are kept as they
    are). The search projects the start onto the candidate's face either way."""
    if gram is None:
        gram = relaxation.objective_gram_dual(normalized)
    carried = np.asarray(state.dual, float) - np.asarray(state.gram, float)
    ratio = np.asarray(state.coefficient_scale, float) / normalized.coefficient_scale
    if not np.allclose(ratio, 1.0, rtol=1e-12, atol=0.0):
        exponents, homogeneous = _dual_row_exponents(relaxation)
        carried = carried * np.where(homogeneous, np.exp(-(exponents @ np.log(ratio))), 1.0)
    return carried + gram


@functools.lru_cache(maxsize=16)
def candidate_certifier(num_shapes: int, relaxation: str = 'stiefel') -> CandidateCertifier:
    """The dual-certificate search of dual_certificate.py for one relaxation, built once."""
    return CandidateCertifier(moment_relaxation(num_shapes, relaxation))


class ShapeStar:
    """Certifiable solver for eq. (11) with a fixed basis.

    Parameters: ``alpha`` (lasso), ``sx``/``sy`` (eq. (10)), ``gap_tolerance`` (largest relative
    gap that counts as certified), ``eps`` and ``max_iters``/``time_limit_s`` (SCS accuracy
    and limits), ``refine_eps`` (a tighter SCS accuracy tried, warm-started, when the first
    solve does not certify; 0 disables), ``coefficient_bound`` (the box c_n <= bound of
    eq. (18), in units of the Sec. 5.1 normalization), ``max_bound_expansions`` (how often the
    box is doubled when the estimate touches it), ``polish`` (local refinement of the rounded
    point; it never raises the objective and keeps the certificate valid), ``relaxation``
    ('stiefel' by default, 'reduced' for Prop. 9 verbatim, 'full' for Prop. 6; see
    moment_relaxation), ``certify_candidates`` (first try to certify a local candidate, the
    caller's initial guess or an Altern + LM solution, by a dual certificate search, see
    dual_certificate.py; SCS runs only when that does not certify. The bound is valid either
    way; the search only decides how fast it is found), ``sdp_fallback`` (False: when the
    search does not certify, return the candidate with the search's valid bound, not
    certified, instead of solving the SDP: bounded latency for live streams),
    ``certify_evaluations`` (spectra allowed to the search started from the trivial
    certificate, the one used for nearly collinear bases such as the shipped exemplar models,
    see COLLINEAR_BASIS; 0: such bases are not searched; ``time_limit_s`` bounds it too),
    ``dual_start_rule`` and ``warm_start_ratio`` (how that search uses a ``dual_start`` of
    solve_problem: DUAL_START_RULES, WARM_START_RATIO).
    """

    name = 'shape_star'

    def __init__(self, basis, alpha: float = 0.0, sx: float = 1.0, sy: float = 1.0,
                 gap_tolerance: float = 1e-3, eps: float = 1e-8, refine_eps: float = 1e-10,
                 max_iters: int = 20000, time_limit_s: float = 0.0, coefficient_bound: float = 1.0,
                 max_bound_expansions: int = 3, polish: bool = True, relaxation: str = 'stiefel',
                 certify_candidates: bool = True, sdp_fallback: bool = True, certify_evaluations: int = 150,
                 dual_start_rule: str = 'certified', warm_start_ratio: float = WARM_START_RATIO):
        self.basis = validate_basis(basis)
        self.alpha, self.sx, self.sy = validate_parameters(alpha, sx, sy)
        if not 0 < gap_tolerance < 1:
            raise ProblemError('gap_tolerance', f'must be in (0, 1), got {gap_tolerance}')
        if not 0 < eps < 1:
            raise ProblemError('eps', f'must be in (0, 1), got {eps}')
        if not 0 <= refine_eps < 1:
            raise ProblemError('refine_eps', f'must be in [0, 1), got {refine_eps}')
        if max_iters < 1:
            raise ProblemError('max_iters', 'must be >= 1')
        if not coefficient_bound > 0:
            raise ProblemError('coefficient_bound', 'must be > 0')
        if max_bound_expansions < 0:
            raise ProblemError('max_bound_expansions', 'must be >= 0')
        if certify_evaluations < 0:
            raise ProblemError('certify_evaluations', f'must be >= 0, got {certify_evaluations}')
        if dual_start_rule not in DUAL_START_RULES:
            raise ProblemError('dual_start_rule', f'unknown rule {dual_start_rule!r}; choose one of {DUAL_START_RULES}')
        if not (np.isfinite(warm_start_ratio) and warm_start_ratio > 0):
            raise ProblemError('warm_start_ratio', f'must be > 0, got {warm_start_ratio}')
        self.certify_evaluations = int(certify_evaluations)
        self.dual_start_rule = dual_start_rule
        self.warm_start_ratio = float(warm_start_ratio)
        self.relaxation_name = relaxation
        self.collinear_basis = basis_condition(self.basis) < COLLINEAR_BASIS
        self.time_limit_s = float(time_limit_s)
        self.gap_tolerance = float(gap_tolerance)
        self.coefficient_bound = float(coefficient_bound)
        self.max_bound_expansions = int(max_bound_expansions)
        self.polish = polish
        self.relaxation = moment_relaxation(self.basis.shape[0], relaxation)
        self.certifier = candidate_certifier(self.basis.shape[0], relaxation) if certify_candidates else None
        self.sdp_fallback = bool(sdp_fallback) or not certify_candidates
        common = dict(eps_infeas=1e-12, max_iters=int(max_iters), verbose=False)
        if time_limit_s > 0:
            common['time_limit_secs'] = float(time_limit_s)
        accuracies = [eps] + ([refine_eps] if 0 < refine_eps < eps else [])
        self._stage_settings = [dict(common, eps_abs=a, eps_rel=a) for a in accuracies]
        self._stages = [None] * len(accuracies)     # SCS workspaces, built on first use
        self._last_dual = None
        self._lock = threading.Lock()

    def solve(self, keypoints, weights=None) -> Estimate:
        """Solve eq. (11) for N x 2 keypoints (pixels) and optional weights (0 = missing)."""
        problem = ShapeProblem.create(keypoints, self.basis, weights, self.alpha, self.sx, self.sy)
        return self.solve_problem(problem)

    def solve_problem(self, problem: ShapeProblem, initial_guess=None, dual_start: DualState | None = None) -> Estimate:
        """Solve a validated problem. ``initial_guess`` = (rotation, coefficients in caller units),
        e.g. from a local solver or the previous frame, warm-starts SCS at its rank-one moment
        vector; ``dual_start`` (the ``dual_state`` of an earlier estimate, e.g. of the previous
        frame of the same object) may start the dual certificate search of a nearly collinear
        basis (see carried_dual and DUAL_START_RULES). Both change the speed, never what is
        certified. The estimate's ``dual_state`` is where that search ended (None when it did
        not run)."""
        start = time.perf_counter()
        factor = self.coefficient_bound
        for expansion in range(self.max_bound_expansions + 1):
            normalized = NormalizedProblem.from_problem(problem, factor)
            result = self._solve_normalized(normalized, initial_guess, dual_start)
            if not result['bound_active'] or expansion == self.max_bound_expansions:
                break
            factor *= 2.0
        return self._estimate(normalized, result, time.perf_counter() - start)

    # ------------------------------------------------------------------ internals
    def _run_scs(self, stage: int, q: np.ndarray, warm=None) -> dict:
        """Solve stage ``stage`` (an SCS workspace, whose factorization is re-used) with a new
        objective. ``warm`` = (x, y, s) overrides the warm start (default: that workspace's
        previous solution)."""
        with self._lock:
            if self._stages[stage] is None:
                data = dict(A=self.relaxation.A, b=self.relaxation.b, c=q)
                self._stages[stage] = scs.SCS(data, self.relaxation.cone, **self._stage_settings[stage])
            else:
                self._stages[stage].update(c=q)
            if warm is None:
                return self._stages[stage].solve(warm_start=True)
            return self._stages[stage].solve(warm_start=True, x=warm[0], y=warm[1], s=warm[2])

    def _solve_normalized(self, normalized: NormalizedProblem, initial_guess=None, dual_start=None) -> dict:
        relaxation = self.relaxation
        q = relaxation.objective_vector(normalized)
        reference = float(q[0])
        warm = None
        best = None
        dual_state = None
        if initial_guess is not None:
            guess_c = np.clip(normalized.to_normalized_coefficients(initial_guess[1]), 0.0, 1.0)
            guess_r = initial_guess[0]
        elif self.certifier is not None:
            local = altern(normalized, upper=1.0, max_iterations=CANDIDATE_ALTERN_ITERATIONS)
            guess_c, guess_r = local.coefficients, local.rotation
        if initial_guess is not None or self.certifier is not None:
            # The guess is a feasible point too: when SCS stops early its rounding can be worse.
            best = dict(self._candidate(normalized, q, guess_c, guess_r),
                        lower=float('-inf'), status='initial guess', ratio=float('nan'), rank=0)
            if self.certifier is not None and best['bound_active'] and not self.sdp_fallback:
                best.update(q=q, status='candidate touches the coefficient box; SDP fallback off')
                return best      # solve_problem expands the box and tries again
            if self.certifier is not None and not best['bound_active']:
                best = self._certify_candidate(normalized, q, best, dual_start)
                dual_state = best.get('dual_state')
                if relative_gap(best['value'], best['lower'], reference) <= self.gap_tolerance:
                    best['q'] = q
                    return best
                if not self.sdp_fallback:
                    best.update(q=q, status=best['status'] + '; not certified, SDP fallback off')
                    return best
            if self._last_dual is not None:
                x = relaxation.moment_vector(best['coefficients'], best['rotation'])
                warm = (x, self._last_dual, relaxation.b - relaxation.A @ x)
        for stage in range(len(self._stages)):
            solution = self._run_scs(stage, q, warm)
            if np.all(np.isfinite(solution['y'])):
                self._last_dual = solution['y']
            candidate = self._round_and_bound(normalized, q, solution)
            best = candidate if best is None else _combine(best, candidate)
            gap = relative_gap(best['value'], best['lower'], reference)
            out_of_budget = 'reached' in candidate['status']   # SCS hit max_iters or its time limit
            if gap <= self.gap_tolerance or best['bound_active'] or out_of_budget:
                break
            warm = (solution['x'], solution['y'], solution['s'])
        best['q'] = q
        best['dual_state'] = dual_state
        return best

    def _certify_candidate(self, normalized: NormalizedProblem, q: np.ndarray, candidate: dict,
                           dual_start: DualState | None = None) -> dict:
        """The candidate with the lower bound of a dual certificate search (dual_certificate.py):
        within the gap tolerance it certifies the candidate; otherwise it is still a valid bound,
        which the SDP's may improve. With a nearly collinear basis the result carries the
        search's DualState (``dual_state``)."""
        coefficients = np.where(candidate['coefficients'] <= ACTIVE_COEFFICIENT, 0.0, candidate['coefficients'])
        value = normalized.objective(candidate['rotation'], coefficients)
        candidate = dict(candidate, coefficients=coefficients, value=value)
        if relative_gap(value, 0.0, float(q[0])) <= self.gap_tolerance:
            # An exact fit: the trivial bound 0 (see _estimate) certifies it, no search needed.
            return dict(candidate, lower=0.0, status='exact fit of a local candidate', ratio=float('inf'), rank=1)
        reference = float(q[0])
        target = SEARCH_GAP_FRACTION * self.gap_tolerance
        deadline = time.perf_counter() + self.time_limit_s if self.time_limit_s > 0 else np.inf
        if not self.collinear_basis:
            # From the least-norm point of the face's affine set: 7-20 spectra for
            # well-conditioned bases; gives up early (the stall rule) on non-optimal candidates,
            # which no start certifies (measured on 13 Sec. 7.1 problems: the other start,
            # below, takes 10-20 spectra where this one takes 7-12, and certified none it missed).
            found = self.certifier.certify(q, coefficients, candidate['rotation'], target_gap=target,
                                           deadline=deadline)
            lower, evaluations, state = found.lower_bound, found.evaluations, None
        elif self.certify_evaluations > 0:
            # From the trivial certificate f >= 0 (relaxation.objective_gram_dual): close to the
            # certificate of a small-residual fit, what nearly collinear exemplar bases need; or
            # from a carried dual (dual_start, the rule of dual_start_rule).
            lower, evaluations, state = self._search_collinear(normalized, q, coefficients, candidate['rotation'],
                                                               value, target, deadline, dual_start)
        else:
            return dict(candidate, lower=float('-inf'), ratio=float('nan'), rank=0,
                        status='no dual certificate search (nearly collinear basis and certify_evaluations = 0)')
        # Only the valid bound decides (a dual residual or a negative eigenvalue is charged to it).
        if relative_gap(value, lower, reference) > self.gap_tolerance:
            return dict(candidate, lower=lower, ratio=float('nan'), rank=0, dual_state=state,
                        status=f'no dual certificate found for the local candidate ({evaluations} spectra)')
        # The relaxation's optimum is within the gap of a rank-one point: the candidate's.
        return dict(candidate, lower=lower, ratio=float('inf'), rank=1, dual_state=state,
                    status=f'dual certificate of a local candidate ({evaluations} spectra)')

    def _search_collinear(self, normalized, q, coefficients, rotation, value, target, deadline,
                          dual_start: DualState | None):
        """The search of a nearly collinear basis within certify_evaluations spectra, from the
        trivial certificate or a carried dual (dual_start_rule): (valid lower bound, spectra
        used (the starts' penalties included), DualState of the final dual)."""
        certifier, relaxation = self.certifier, self.relaxation
        reference = float(q[0])
        gram = relaxation.objective_gram_dual(normalized)
        budget = self.certify_evaluations
        usable = (dual_start is not None and self.dual_start_rule != 'shipped'
                  and tuple(dual_start.relaxation) == (normalized.num_shapes, self.relaxation_name)
                  and len(dual_start.dual) == len(gram))
        face = certifier.face(q, coefficients, rotation)
        starts = [('shipped', gram)]
        used = 0
        if usable:
            warm = carried_dual(relaxation, dual_start, normalized, gram)
            if self.dual_start_rule == 'warm':
                starts = [('warm', warm)]
            elif self.dual_start_rule == 'certified':
                starts = [('warm', warm)] if dual_start.certified else starts
            else:
                shipped_penalty = certifier.start_penalty(face, gram)
                warm_penalty = certifier.start_penalty(face, warm)
                used = 2
                if self.dual_start_rule == 'select':
                    if warm_penalty < self.warm_start_ratio * shipped_penalty:
                        starts = [('warm', warm)]
                else:   # 'split': the lower penalty first
                    starts = [('shipped', gram), ('warm', warm)]
                    if warm_penalty < self.warm_start_ratio * shipped_penalty:
                        starts.reverse()
        found, name, first = None, 'shipped', None
        for position, (name, start) in enumerate(starts):
            left = budget - used
            if left <= 0:
                break
            allowed = left if position == len(starts) - 1 else max(1, (budget - used) // 2)
            found = certifier.certify(q, coefficients, rotation, max_evaluations=allowed, stall_check=False,
                                      start=start, target_gap=target, deadline=deadline, face=face)
            used += found.evaluations
            first = first or (name, found.start_penalty)
            if relative_gap(value, found.lower_bound, reference) <= self.gap_tolerance:
                break
        if found is None:
            return float('-inf'), used, None
        certified = relative_gap(value, found.lower_bound, reference) <= self.gap_tolerance
        state = DualState(dual=found.dual, gram=gram, coefficient_scale=normalized.coefficient_scale.copy(),
                          relaxation=(normalized.num_shapes, self.relaxation_name), certified=bool(certified),
                          evaluations=int(used), start=first[0], start_penalty=float(first[1]))
        return found.lower_bound, used, state

    def _round_and_bound(self, normalized: NormalizedProblem, q: np.ndarray, solution: dict) -> dict:
        """Valid lower bound, rounding (Prop. 7), polish, and the coefficient-bound check."""
        relaxation = self.relaxation
        K = normalized.num_shapes
        status = str(solution['info'].get('status', 'unknown'))
        dual, primal = solution['y'], solution['x']
        lower = relaxation.valid_lower_bound(q, dual) if np.all(np.isfinite(dual)) else float('-inf')
        if np.all(np.isfinite(primal)):
            values, vectors = moment_spectrum(relaxation.moment_matrix(primal))
            coefficients, rotation = round_moment_matrix(values, vectors, relaxation)
            ratio, rank = eigenvalue_ratio(values), numerical_rank(values)
        else:
            coefficients, rotation = np.zeros(K), np.eye(3)
            ratio, rank = float('nan'), 0
        candidate = self._candidate(normalized, q, coefficients, rotation)
        return dict(candidate, lower=lower, status=status, ratio=ratio, rank=rank)

    def _candidate(self, normalized: NormalizedProblem, q: np.ndarray, coefficients, rotation) -> dict:
        """A feasible point of the box problem, polished, with the coefficient-bound check."""
        value = normalized.objective(rotation, coefficients)
        if self.polish:
            polished = refine(normalized, coefficients, rotation, upper=1.0)
            if polished.objective <= value:
                coefficients, rotation, value = polished.coefficients, polished.rotation, polished.objective
        bound_active = bool(np.any(coefficients >= 1.0 - BOUND_CONTACT))
        if not bound_active and np.max(coefficients, initial=0.0) > OUTSIDE_CHECK_FROM:
            # Does a better point lie just outside the box? (A local check, not a proof; far
            # inside the box the polished point is a stationary point the check cannot leave.)
            outside = refine(normalized, coefficients, rotation, upper=np.inf, max_iterations=20)
            bound_active = bool(np.any(outside.coefficients > 1.0)
                                and outside.objective < value - 1e-9 * max(value, q[0]))
        return dict(coefficients=coefficients, rotation=rotation, value=value, bound_active=bound_active)

    def _estimate(self, normalized: NormalizedProblem, result: dict, elapsed: float) -> Estimate:
        problem = normalized.problem
        box_lower = result['lower'] * normalized.objective_scale
        # The relaxation's bound holds for the box problem; for eq. (11) itself, and always, the
        # trivial bound 0 holds too (every term of eq. (11) is >= 0). With the box active it is
        # the only one we can vouch for; it certifies exact fits (noise-free views).
        lower = 0.0 if result['bound_active'] else max(result['lower'], 0.0)
        gap = relative_gap(result['value'], lower, reference=float(result['q'][0]))
        certified = gap <= self.gap_tolerance
        if certified and (result['bound_active'] or lower == 0.0):
            reason = f'exact fit: the objective is within relative gap {gap:.2e} of the trivial bound 0'
        elif certified:
            reason = f'global optimum over 0 <= c <= coefficient_bound, relative gap {gap:.2e}'
        elif result['bound_active']:
            reason = ('coefficient bound active: the optimum over the box 0 <= c <= coefficient_bound '
                      f'(lower bound {box_lower:.6g} over the box) may not be the optimum of eq. (11)')
        else:
            reason = f'relative gap {gap:.2e} exceeds {self.gap_tolerance:.1e} (solver status {result["status"]})'
        certificate = Certificate(
            certified=bool(certified),
            lower_bound=lower * normalized.objective_scale,
            relative_gap=float(gap),
            eig_ratio=float(result['ratio']),
            rank=int(result['rank']),
            gap_tolerance=self.gap_tolerance,
            coefficient_bound=normalized.coefficient_scale.copy(),
            coefficient_bound_active=result['bound_active'],
            solver_status=result['status'],
            reason=reason,
        )
        coefficients = normalized.to_caller_coefficients(result['coefficients'])
        rotation = result['rotation']
        translation = problem.optimal_translation(rotation, coefficients)
        return Estimate(
            rotation=rotation,
            translation=translation,
            coefficients=coefficients,
            objective=problem.objective(rotation, translation, coefficients),
            certificate=certificate,
            solver=self.name,
            solve_time_s=elapsed,
            dual_state=result.get('dual_state'),
        )


def _combine(first: dict, second: dict) -> dict:
    """Two solves of the same relaxation: keep the larger valid bound and the better point."""
    better = second if second['value'] < first['value'] else first
    tighter = second if second['lower'] > first['lower'] else first
    return dict(better, lower=tighter['lower'], status=tighter['status'],
                ratio=second['ratio'], rank=second['rank'])
