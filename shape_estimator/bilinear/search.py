"""Branch and bound over the camera entries only (Chandraker & Kriegman 2008, Sec. 5).

Best-first: the open box with the lowest lower bound is taken and its longest camera edge is
bisected (the coefficients alpha are never branched on; Proposition 1). For every box the
lower bound is the safe value of the LP (L1) / QP (L2) relaxation of Sec. 4
(:class:`~shape_estimator.bilinear.relaxation.McCormickRelaxation`); before it, the box's
camera and coefficient ranges (Q_a and Q_alpha of eq. (3)) are shrunk by optimality-based bound
tightening against the incumbent (valid: only points worse than the incumbent are removed).
Without that tightening the McCormick bound closes the gap only linearly in the box width, too
slowly for six camera entries; with it the coefficient range shrinks with the camera box and
the envelopes become tight to second order. The upper bound is the relaxation's camera
(projected to s R_12 in orthographic mode) with its best coefficients, refined locally when
it comes close to the incumbent (Sec. 4.3).

The root box (the data box of :mod:`.bounds`) is tightened for up to ``root_tighten_rounds``
rounds (Gauss-Seidel, see ``McCormickRelaxation.tighten``) and bounded after each; the rounds
stop when that bound closes the gap or a round shrinks the box by less than 10 %. The worker
threads share each root round (``TighteningRound``): they take its LPs in turn and rebuild
their envelopes from the common box, so each sees the other's bounds at once (with a static
split of the variables each half saw only its own, and the problems took 1-3 rounds more).
After a round the multipliers of its LPs are re-evaluated over the box they shrank
(``McCormickRelaxation.dual_tighten``: valid by weak duality, no LP solved), which shrinks the
ranges by about a quarter more; once the root's gap is within ``root_check_gap`` epsilons the
next round is bounded ``root_checks`` times in its course and ends as soon as the gap closes.
On the Sec. 6.1 data with m = 20, N = 100 most problems are certified at the root, with no
branching: a round contracts every range by a factor of 2-4, about as much as a bisection of
the box and a tightening pass of each child do together.

Validity of the global lower bound L = min(U, min over open boxes of their bounds): every box
the search dropped had a bound >= the incumbent at that time (>= U now), or was proven to hold
no point with objective <= that incumbent, or could not hold an orthographic camera; every
bound is a safe dual bound of a relaxation of the box's points with objective <= the cutoff,
and a child's bound is raised to its parent's (the child is a subset). So a global minimizer
better than U lies in an open box whose bound is below its objective, and L <= f*.

The search stops when the relative gap (U - L) / max(U, floor) <= epsilon, with the floor of
shape_estimator.certificate.relative_gap, or at the node or time limit.
"""
from __future__ import annotations

import heapq
import itertools
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ..certificate import relative_gap
from .local import LocalPoint, fit_alpha, improve, orthographic_camera
from .model import BilinearProblem
from .relaxation import Box, McCormickRelaxation, TighteningRound, orthographic_possible


@dataclass
class SearchSettings:
    epsilon: float = 1e-3
    max_nodes: int = 20000
    time_limit_s: float = 10.0
    orthographic: bool = True
    local_refine: bool = True
    tighten: bool = True            # bound tightening of the boxes
    tighten_every: int = 1          # ... at nodes whose depth is a multiple of this
    tighten_camera: bool = True     # ... of the camera entries too (else only alpha) below the root
    root_tighten_rounds: int = 8    # at most; stopped once the root's bound closes the gap
    root_shrink: float = 0.9        # ... stopped once a round keeps more than this fraction of the widths
    root_check_gap: float = 10.0    # once the root's gap is below this many epsilons, a round is
    root_checks: int = 4            # ... bounded this many times in its course (ended once the gap closes)
    dual_passes: int = 2            # after each root round: passes of re-evaluating its LPs' multipliers
    sequential: bool = True         # Gauss-Seidel tightening: each new bound enters the next LPs
    workers: int = 2                # threads: the two children of a box are bounded in parallel


@dataclass
class SearchResult:
    best: LocalPoint
    lower_bound: float              # normalized units
    relative_gap: float
    status: str                     # 'optimal', 'node_limit', 'time_limit'
    nodes: int
    relaxations: int                # LP / QP / SOCP solves
    elapsed_s: float
    history: list = field(default_factory=list)   # (seconds, lower, upper)
    timings: dict = field(default_factory=dict)   # seconds spent tightening, bounding, in upper bounds


@dataclass(order=True)
class _Node:
    bound: float
    order: int
    box: Box = field(compare=False)
    basis: object = field(compare=False, default=None)
    depth: int = field(compare=False, default=0)
    bases: dict | None = field(compare=False, default=None)   # tightening LPs' bases (L1)


class BranchAndBound:
    def __init__(self, problem: BilinearProblem, settings: SearchSettings):
        self.problem = problem
        self.settings = settings
        workers = max(1, int(settings.workers))
        # one relaxation (solver instance and data) per thread; HiGHS and Clarabel release the GIL
        self.relaxations = [McCormickRelaxation(problem, settings.orthographic) for _ in range(workers)]
        self._lock = threading.Lock()
        self.reference = problem.reference_objective()
        self.variables = list(range(6 + problem.num_exemplars))
        self.alpha_variables = list(range(6, 6 + problem.num_exemplars))
        self.timings = {'tighten': 0.0, 'bound': 0.0, 'upper': 0.0}

    # ------------------------------------------------------------------ upper bounds
    def _candidate(self, camera, alpha) -> LocalPoint | None:
        """The relaxation's point as an upper bound: its camera (projected to s R_12 in
        orthographic mode) with its coefficients; when that comes within 1 % of the incumbent,
        with the best coefficients for the camera (a convex fit). None when not worth more."""
        camera = np.asarray(camera, dtype=float)
        if self.settings.orthographic:
            camera = orthographic_camera(camera)
        alpha = np.maximum(np.asarray(alpha, dtype=float), 0.0)
        alpha = alpha / alpha.sum() if alpha.sum() > 0 else np.full(len(alpha), 1.0 / len(alpha))
        point = LocalPoint(camera, alpha, self.problem.objective(camera, alpha))
        if point.objective > self.best.objective * 1.01:
            return point
        best_alpha, value = fit_alpha(self.problem, camera)
        return LocalPoint(camera, best_alpha, value) if value < point.objective else point

    def _offer(self, point: LocalPoint, refine: bool):
        if refine and self.settings.local_refine:
            refined = improve(self.problem, point.camera, point.alpha, self.settings.orthographic)
            if refined.objective < point.objective:
                point = refined
        with self._lock:
            if point.objective < self.best.objective:
                self.best = point
                return True
        return False

    # ------------------------------------------------------------------ search
    def run(self, start: LocalPoint, box: Box) -> SearchResult:
        settings = self.settings
        clock = time.perf_counter()
        deadline = clock + settings.time_limit_s if settings.time_limit_s > 0 else np.inf
        self.best = start
        counter = itertools.count()
        history = []
        nodes = 0
        status = 'optimal'

        def gap(lower):
            return relative_gap(self.best.objective, lower, self.reference)

        timings = self.timings

        def process(box: Box, parent_bound: float, basis, depth: int, worker: int = 0, tighten: bool = True,
                    bases: dict | None = None):
            """Tighten, bound and offer the relaxation's point; None when the box is pruned."""
            relaxation = self.relaxations[worker]
            bases = dict(bases) if bases is not None else {}
            if settings.orthographic and not orthographic_possible(box):
                return None
            tic = time.perf_counter()
            if tighten and settings.tighten and depth % max(settings.tighten_every, 1) == 0:
                variables = self.variables if depth == 0 or settings.tighten_camera else self.alpha_variables
                box = relaxation.tighten(box, self.best.objective, variables, basis, deadline, bases,
                                         settings.sequential)
                if box is None or (settings.orthographic and not orthographic_possible(box)):
                    timings['tighten'] += time.perf_counter() - tic
                    return None
            toc = time.perf_counter()
            timings['tighten'] += toc - tic
            result = relaxation.lower_bound(box, self.best.objective, basis)
            tic = time.perf_counter()
            timings['bound'] += tic - toc
            bound = max(result.bound, parent_bound)
            if result.camera is not None:
                candidate = self._candidate(result.camera, result.alpha)
                # refine (Sec. 4.3) only points that already improve on the incumbent
                self._offer(candidate, refine=candidate.objective < self.best.objective)
            timings['upper'] += time.perf_counter() - tic
            if bound >= self.best.objective:
                return None
            return _Node(bound, next(counter), box, result.basis, depth, bases)

        pool = ThreadPoolExecutor(len(self.relaxations)) if len(self.relaxations) > 1 else None

        root_check = {'basis': None, 'bound': -np.inf}

        def check(relaxation: McCormickRelaxation, box: Box) -> bool:
            """Bound the root box in the middle of a round (its point is offered as an upper
            bound); True (end the round) once that closes the gap."""
            result = relaxation.lower_bound(box, self.best.objective, root_check['basis'])
            if result.basis is not None:
                root_check['basis'] = result.basis
            if result.camera is not None:
                candidate = self._candidate(result.camera, result.alpha)
                self._offer(candidate, refine=candidate.objective < self.best.objective)
            # the round's box only shrinks after this, so the bound holds for the final box too
            root_check['bound'] = max(root_check['bound'], result.bound)
            return gap(result.bound) <= settings.epsilon

        def tighten_root(box: Box, variables, check_every: int):
            """One round over all variables. The workers share the round (TighteningRound): they
            take the LPs in turn and each sees the others' bounds (Gauss-Seidel across threads);
            every ``check_every`` LPs the box is bounded and the round ends if that closes the gap."""
            work = TighteningRound(box, variables, check_every, check)
            cutoff = self.best.objective

            def run(k):
                return self.relaxations[k].tighten(box, cutoff, variables, deadline=deadline, bases=root_bases,
                                                   sequential=settings.sequential, shared=work, duals=root_duals)
            if pool is None:
                run(0)
            else:
                list(pool.map(run, range(len(self.relaxations))))
            tightened = work.snapshot()
            if tightened is not None and settings.dual_passes > 0 and not work.stopped:
                # the round's multipliers re-evaluated over the box they shrank (free bounds)
                tightened = self.relaxations[0].dual_tighten(tightened, cutoff, root_duals, settings.dual_passes)
            return tightened, work.stopped

        # root: rounds of tightening shrink the data box before any branching; after each round
        # the box is bounded (one relaxation), and the rounds stop once that closes the gap
        root_box = box
        root_bases = {}
        root_duals = {}
        root = None
        tic = time.perf_counter()
        if settings.tighten:
            check_every = 0
            for _ in range(max(settings.root_tighten_rounds, 1)):
                before = root_box.camera_width.sum() + (root_box.alpha_hi - root_box.alpha_lo).sum()
                tightened, _ = tighten_root(root_box, self.variables, check_every)
                if tightened is None:
                    root_box = None
                    break
                root_box = tightened
                after = root_box.camera_width.sum() + (root_box.alpha_hi - root_box.alpha_lo).sum()
                timings['tighten'] += time.perf_counter() - tic
                # the bounds of the earlier, larger root boxes (and of the checks) hold here too
                root = process(root_box, root_check['bound'], root_check['basis'], 0, tighten=False,
                               bases=root_bases)
                tic = time.perf_counter()
                if root is None or gap(root.bound) <= settings.epsilon:
                    break
                root_check['bound'] = root.bound
                if after > settings.root_shrink * before or time.perf_counter() > deadline:
                    break
                root_check['basis'] = root.basis
                # bound in the middle of the next round once the gap is within a few rounds' reach
                if gap(root.bound) <= settings.root_check_gap * settings.epsilon:
                    check_every = max(1, (2 * len(self.variables)) // max(settings.root_checks, 1))
        timings['tighten'] += time.perf_counter() - tic
        if root_box is not None and root is None and not settings.tighten:
            root = process(root_box, -np.inf, None, 0, tighten=False, bases=root_bases)
        nodes = 1
        heap = [root] if root is not None else []
        lower = heap[0].bound if heap else self.best.objective
        history.append((time.perf_counter() - clock, lower, self.best.objective))
        while heap:
            lower = heap[0].bound
            if gap(lower) <= settings.epsilon:
                break
            if nodes >= settings.max_nodes:
                status = 'node_limit'
                break
            if time.perf_counter() > deadline:
                status = 'time_limit'
                break
            node = heapq.heappop(heap)
            if node.bound >= self.best.objective:
                continue
            index = int(np.argmax(node.box.camera_width))
            halves = node.box.split(index)
            if pool is None:
                children = [process(half, node.bound, node.basis, node.depth + 1, bases=node.bases)
                            for half in halves]
            else:
                children = list(pool.map(lambda k: process(halves[k], node.bound, node.basis, node.depth + 1, k,
                                                           bases=node.bases), range(2)))
            nodes += 2
            for child in children:
                if child is not None:
                    heapq.heappush(heap, child)
            # drop boxes the improved incumbent has pruned
            heap = [n for n in heap if n.bound < self.best.objective]
            heapq.heapify(heap)
            history.append((time.perf_counter() - clock, heap[0].bound if heap else self.best.objective,
                            self.best.objective))
        if pool is not None:
            pool.shutdown()
        lower = min(heap[0].bound if heap else self.best.objective, self.best.objective)
        return SearchResult(self.best, lower, gap(lower), status, nodes,
                            sum(relaxation.solves for relaxation in self.relaxations),
                            time.perf_counter() - clock, history, dict(timings))
