"""BilinearBnB: globally optimal bilinear fitting by branch and bound (Chandraker & Kriegman 2008),
L1 by linear programs, L2 by (second-order cone) quadratic programs, on the project's problem
type and Estimate.

Pipeline per problem: drop missing keypoints and normalize (:mod:`.model`); an initial
incumbent from linear regression + SVD (eq. (11), :mod:`.baseline`) refined locally; a camera
box that provably holds every camera at least as good as that incumbent (:mod:`.bounds`); the
branch and bound over the camera entries (:mod:`.search`); the result in caller units.

The Estimate: ``objective`` is the branch and bound's objective in pixels (L1: the weighted sum
of absolute coordinate residuals, eq. (3); L2: the weighted sum of squared residuals, the
square of eq. (9), which for an orthographic camera equals eq. (11) of Yang & Carlone with
alpha = 0); ``translation`` the camera's affine offset in pixels; ``coefficients`` the
exemplar weights alpha (sum 1) times the camera scale s, and ``rotation`` R = [r1; r2; r1 x r2]
where the camera rows are s (r1, r2) (after dividing the pixel rows by sx, sy), so that
coefficients . basis projected by R's first two rows reproduces the image as in Shape*'s
weak-perspective model. In orthographic mode that is exact; in the general affine mode
(``orthographic=False``) (r1, r2) is the closest pair of orthonormal rows to the camera (the
polar factor of its SVD) and s the mean of its two singular values, so rotation and
coefficients only summarize the affine camera.

The certificate: ``certified`` is True only when the initial camera box was proven from the
data and (upper - lower) / max(upper, floor) <= epsilon at exit: epsilon is *relative* to the
objective (the floor, 1e-6 times the zero-camera objective, as in Shape*'s certificate, only
matters for noise-free data). ``lower_bound`` is the branch and bound's global lower bound on
the objective, ``relative_gap`` the final gap, ``solver_status`` 'optimal', 'node_limit' or
'time_limit' (or 'no_box' when no camera box could be proven), eig_ratio = nan, rank = 0.
"""
from __future__ import annotations

import time

import numpy as np

from ..certificate import Certificate
from ..estimate import Estimate
from ..problem import ProblemError, ShapeProblem, validate_basis
from ..rotations import rotation_from_two_rows
from .baseline import BilinearFit, svd_normalized
from .bounds import camera_box
from .local import LocalPoint, fit_alpha, improve, orthographic_camera
from .model import NORMS, BilinearProblem
from .relaxation import Box
from .search import BranchAndBound, SearchSettings


class BilinearBnB:
    """Certifiable bilinear fitting of keypoints (N x 2) to a convex combination of exemplars.

    Parameters: ``norm`` 'l1' (robust, LP relaxations) or 'l2' (SOCP/QP relaxations);
    ``epsilon`` the relative gap that certifies; ``max_nodes`` and ``time_limit_s`` (0 = no
    limit) end the search with an honest 'not certified'; ``orthographic`` restricts the
    camera to s R_12 (the weak-perspective problem of Shape*; default) instead of any affine
    camera; ``sx``/``sy`` the weak-perspective scales of eq. (10); ``local_refine`` the local
    refinement of upper bounds (Sec. 4.3); ``tighten`` the bound tightening of every box
    (see :mod:`.search`). ``alpha`` (the lasso weight of other solvers) must be 0: the
    bilinear model fixes the scale with sum(alpha) = 1 instead. ``noise_bound`` is accepted
    and ignored (the L1 norm needs no inlier threshold).
    """

    def __init__(self, basis, norm: str = 'l1', epsilon: float = 1e-3, max_nodes: int = 20000,
                 time_limit_s: float = 10.0, orthographic: bool = True, alpha: float = 0.0,
                 sx: float = 1.0, sy: float = 1.0, noise_bound: float | None = None,
                 local_refine: bool = True, tighten: bool = True, tighten_every: int = 1,
                 tighten_camera: bool = True, workers: int = 2):
        self.basis = validate_basis(basis)
        if norm not in NORMS:
            raise ProblemError('norm', f"must be 'l1' or 'l2', got {norm!r}")
        if not (np.isfinite(epsilon) and 0 < epsilon < 1):
            raise ProblemError('epsilon', f'must be in (0, 1), got {epsilon}')
        if int(max_nodes) < 1:
            raise ProblemError('max_nodes', f'must be >= 1, got {max_nodes}')
        if not (np.isfinite(time_limit_s) and time_limit_s >= 0):
            raise ProblemError('time_limit_s', f'must be >= 0 (0 = no limit), got {time_limit_s}')
        if alpha != 0:
            raise ProblemError('alpha', 'the bilinear branch and bound has no lasso term (its scale is '
                                        f'fixed by sum(alpha) = 1); use alpha = 0, got {alpha}')
        for name, value in (('sx', sx), ('sy', sy)):
            if not (np.isfinite(value) and value > 0):
                raise ProblemError(name, f'weak-perspective scales must be > 0, got {value}')
        self.norm = norm
        self.name = f'bnb_{norm}'
        self.epsilon = float(epsilon)
        self.sx, self.sy = float(sx), float(sy)
        self.settings = SearchSettings(epsilon=float(epsilon), max_nodes=int(max_nodes),
                                       time_limit_s=float(time_limit_s), orthographic=bool(orthographic),
                                       local_refine=bool(local_refine), tighten=bool(tighten),
                                       tighten_every=int(tighten_every), tighten_camera=bool(tighten_camera),
                                       workers=int(workers))
        self.last_search = None      # SearchResult of the last solve (nodes, timings, history)
        self.last_fit = None         # BilinearFit of the last solve: the affine camera, offset, alpha

    @property
    def orthographic(self) -> bool:
        return self.settings.orthographic

    def solve(self, keypoints, weights=None) -> Estimate:
        """Fit N x 2 keypoints (pixels) with optional weights (0 = missing)."""
        problem = ShapeProblem.create(keypoints, self.basis, weights, 0.0, self.sx, self.sy)
        return self.solve_problem(problem)

    def solve_problem(self, problem: ShapeProblem) -> Estimate:
        start_time = time.perf_counter()
        bilinear = BilinearProblem.create(problem, self.norm)
        start = self._initial_point(bilinear)
        data_box = camera_box(bilinear, start.objective)
        if data_box.proven:
            box_reason = 'the initial camera box is proven from the data'
            lower, upper = data_box.lower, data_box.upper
        else:
            # an assumption, stated and reported: four times the incumbent's largest entry
            reach = 4.0 * max(float(np.max(np.abs(start.camera))), 1e-6)
            lower, upper = -np.full(6, reach), np.full(6, reach)
            box_reason = f'assumed camera box |a| <= {reach:.3g} (normalized): {data_box.reason}'
        m = bilinear.num_exemplars
        box = Box(lower.copy(), upper.copy(), np.zeros(m), np.ones(m))
        settings = self.settings
        remaining = settings.time_limit_s - (time.perf_counter() - start_time) if settings.time_limit_s > 0 else 0.0
        if settings.time_limit_s > 0:
            settings = SearchSettings(**{**settings.__dict__, 'time_limit_s': max(remaining, 1e-3)})
        search = BranchAndBound(bilinear, settings).run(start, box)
        self.last_search = search
        caller_camera = bilinear.caller_camera(search.best.camera)
        self.last_fit = BilinearFit(caller_camera, bilinear.caller_offset(caller_camera, search.best.alpha),
                                    search.best.alpha.copy())
        on_boundary = self._on_boundary(search.best.camera, lower, upper)
        return self._estimate(bilinear, search, data_box.proven, box_reason, on_boundary,
                              time.perf_counter() - start_time)

    # ------------------------------------------------------------------ internals
    def _initial_point(self, bilinear: BilinearProblem) -> LocalPoint:
        """SVD baseline (eq. (11)), projected to s R_12 in orthographic mode, refined locally."""
        camera, alpha = svd_normalized(bilinear)
        if self.orthographic:
            camera = orthographic_camera(camera)
        alpha, value = fit_alpha(bilinear, camera)
        point = LocalPoint(camera, alpha, value)
        if self.settings.local_refine:
            refined = improve(bilinear, camera, alpha, self.orthographic)
            if refined.objective < point.objective:
                point = refined
        return point

    @staticmethod
    def _on_boundary(camera, lower, upper) -> bool:
        width = np.maximum(upper - lower, 1e-300)
        return bool(np.any(np.minimum(camera - lower, upper - camera) <= 1e-6 * width))

    def _estimate(self, bilinear: BilinearProblem, search, proven: bool, box_reason: str,
                  on_boundary: bool, elapsed: float) -> Estimate:
        best = search.best
        caller_camera = bilinear.caller_camera(best.camera)
        offset = bilinear.caller_offset(caller_camera, best.alpha)
        objective = bilinear.caller_objective(caller_camera, best.alpha, offset)
        singular = np.linalg.svd(caller_camera, compute_uv=False)
        scale = 0.5 * float(singular.sum())
        rows = rotation_from_two_rows(caller_camera)[:2]
        rotation = np.vstack([rows, np.cross(rows[0], rows[1])])
        lower_bound = min(search.lower_bound * bilinear.objective_scale, objective)
        within = search.relative_gap <= self.epsilon
        certified = bool(within and proven)
        kind = 'orthographic' if self.orthographic else 'affine'
        if certified:
            reason = (f'global optimum of the {kind} {self.norm.upper()} bilinear fit within relative gap '
                      f'{search.relative_gap:.2e} <= epsilon {self.epsilon:.1e} (relative to the objective); '
                      f'{box_reason}')
        elif within:
            reason = f'gap {search.relative_gap:.2e} <= epsilon, but not certified: {box_reason}'
            if on_boundary:
                reason += '; the estimate lies on the assumed box boundary'
        else:
            reason = (f'relative gap {search.relative_gap:.2e} > epsilon {self.epsilon:.1e} at the '
                      f'{search.status.replace("_", " ")} ({search.nodes} boxes, {search.elapsed_s:.1f} s)')
        status = search.status if proven else 'no_box'
        certificate = Certificate(
            certified=certified, lower_bound=float(lower_bound), relative_gap=float(search.relative_gap),
            eig_ratio=float('nan'), rank=0, gap_tolerance=self.epsilon, solver_status=status, reason=reason)
        return Estimate(rotation=rotation, translation=offset, coefficients=scale * best.alpha,
                        objective=objective, certificate=certificate, solver=self.name,
                        solve_time_s=elapsed, iterations=int(search.nodes), inner_solver=(
                            'highs' if self.norm == 'l1' else 'clarabel'))
