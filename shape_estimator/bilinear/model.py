"""The bilinear model of Chandraker & Kriegman (2008), Sec. 4, on the project's problem type.

Each image row r of keypoint j is ``u_jr = a_r . sum_i alpha_i X_ij + t_r`` (eq. (2) with the
homogeneous coordinate written as the offset t_r), with camera rows a_r in R^3, exemplars
X_i (the basis shapes) and coefficients alpha >= 0 with sum(alpha) = 1 fixing the scale (the
linear constraint G(a, alpha) >= 0 of eq. (3)). The objectives are

    L1 (eq. (3)):              sum_j w_j (|res_j1| + |res_j2|)       (pixels)
    L2 (eq. (9), squared):     sum_j w_j (res_j1^2 + res_j2^2)       (pixels^2)

with res = keypoint - (s_r a_r . S_j(alpha) + t_r) and the weak-perspective scales s = (sx, sy)
of eq. (10) of Yang & Carlone: the camera rows are expressed in row-scaled image units
v = z / s, so that an orthographic camera has orthogonal rows of equal norm. The L2 objective
is the square of the norm of eq. (9) (the SOCP minimizes the norm; squaring is monotone), so
that, for an orthographic camera, it equals eq. (11) of Yang & Carlone with alpha = 0.

Internally the solver works in normalized units (:class:`BilinearProblem`): missing
keypoints (weight 0) are dropped, the image is centred on its weighted centroid and scaled to
unit RMS, each exemplar is centred on its own weighted centroid (the offset t absorbs the
shift) and all exemplars are divided by one common RMS scale (which keeps sum(alpha) = 1).
Residual entries are indexed l = 2 j + r, camera entries q = 3 r + k.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..problem import ProblemError, ShapeProblem

NORMS = ('l1', 'l2')


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """A minimizer of sum_j weights_j |values_j - m| (weights > 0)."""
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    index = int(np.searchsorted(cumulative, 0.5 * cumulative[-1]))
    return float(values[order][min(index, len(values) - 1)])


def balance_dual(y: np.ndarray, bound: np.ndarray | None) -> np.ndarray:
    """Make ``y`` (entries of one image row) sum to zero, staying inside |y| <= bound.

    The sum-zero condition is the dual feasibility condition of the free offset t_r; moving
    entries towards zero (never past it) keeps the box.
    """
    y = np.asarray(y, dtype=float).copy()
    if bound is not None:
        y = np.clip(y, -bound, bound)
        total = y.sum()
        if total > 0:
            positive = np.maximum(y, 0.0)
            y -= total * positive / positive.sum()
        elif total < 0:
            negative = np.minimum(y, 0.0)
            y -= total * negative / negative.sum()
        return np.clip(y, -bound, bound)
    return y - y.mean()


@dataclass(frozen=True)
class BilinearProblem:
    """A problem of eq. (3) (L1) or eq. (9) (L2) in normalized units. Build with :meth:`create`."""

    problem: ShapeProblem            # the caller's validated problem
    norm: str                        # 'l1' or 'l2'
    visible: np.ndarray              # (N,) bool: keypoints with nonzero weight
    exemplars: np.ndarray            # X (m, n, 3): centred, scaled
    image: np.ndarray                # u (n, 2): centred, scaled, row-scaled by 1 / (sx, sy)
    weights: np.ndarray              # omega (n, 2): residual weights, max 1
    image_centre: np.ndarray         # (2,) row-scaled units
    image_scale: float               # sigma_v
    exemplar_centres: np.ndarray     # (m, 3) caller units
    exemplar_scale: float            # sigma_X
    weight_scale: float              # caller objective = weight_scale * image_scale^p * f_n

    @classmethod
    def create(cls, problem: ShapeProblem, norm: str) -> 'BilinearProblem':
        if norm not in NORMS:
            raise ProblemError('norm', f"must be 'l1' or 'l2', got {norm!r}")
        power = 1.0 if norm == 'l1' else 2.0
        visible = problem.weights > 0
        w = problem.weights[visible]
        scales = np.array([problem.sx, problem.sy])
        v = problem.keypoints[visible] / scales
        basis = problem.basis[:, visible, :]
        share = w / w.sum()
        image_centre = share @ v
        centred = v - image_centre
        image_scale = float(np.sqrt(share @ np.sum(centred ** 2, axis=1)))
        exemplar_centres = np.einsum('n,knd->kd', share, basis)
        centred_basis = basis - exemplar_centres[:, None, :]
        exemplar_scale = float(np.sqrt(np.mean(np.einsum('n,knd->k', share, centred_basis ** 2))))
        omega = w[:, None] * scales[None, :] ** power
        weight_scale = float(omega.max())
        return cls(problem=problem, norm=norm, visible=visible,
                   exemplars=centred_basis / exemplar_scale, image=centred / image_scale,
                   weights=omega / weight_scale, image_centre=image_centre, image_scale=image_scale,
                   exemplar_centres=exemplar_centres, exemplar_scale=exemplar_scale,
                   weight_scale=weight_scale)

    # ------------------------------------------------------------------ sizes and maps
    @property
    def num_exemplars(self) -> int:
        return self.exemplars.shape[0]

    @property
    def num_points(self) -> int:
        return self.exemplars.shape[1]

    @property
    def power(self) -> float:
        return 1.0 if self.norm == 'l1' else 2.0

    @property
    def objective_scale(self) -> float:
        """Caller objective = objective_scale * normalized objective."""
        return self.weight_scale * self.image_scale ** self.power

    def shape(self, alpha) -> np.ndarray:
        """S(alpha) = sum_i alpha_i X_i, (n, 3), normalized units."""
        return np.tensordot(np.asarray(alpha, dtype=float), self.exemplars, axes=1)

    def predict(self, camera, alpha) -> np.ndarray:
        """Image of S(alpha) under the 2 x 3 camera, without offset, (n, 2)."""
        return self.shape(alpha) @ np.asarray(camera, dtype=float).reshape(2, 3).T

    def exemplar_images(self, camera) -> np.ndarray:
        """p_i = X_i a_r^T for every exemplar, (m, n, 2)."""
        return np.einsum('ijk,rk->ijr', self.exemplars, np.asarray(camera, dtype=float).reshape(2, 3))

    def camera_gradient(self, y) -> np.ndarray:
        """c_i(y)_q = sum_j y_jr X_ijk for q = 3 r + k: d(y . p_i(a)) / da, (m, 6)."""
        return np.einsum('jr,ijk->irk', np.asarray(y).reshape(-1, 2), self.exemplars).reshape(
            self.num_exemplars, 6)

    # ------------------------------------------------------------------ objective
    def fit_offset(self, prediction) -> tuple[float, np.ndarray, np.ndarray]:
        """For a prediction (n, 2) without offset: the objective with the best offset t, t (2,),
        and a dual vector y (n, 2) with y . (u - prediction - t) = objective that certifies it:
        sum_j y_jr = 0 for each row, and |y| <= omega (L1) or y = 2 omega res (L2)."""
        residual = self.image - prediction
        offset = np.empty(2)
        dual = np.empty_like(residual)
        value = 0.0
        for row in range(2):
            e, omega = residual[:, row], self.weights[:, row]
            if self.norm == 'l2':
                offset[row] = float(omega @ e / omega.sum())
                r = e - offset[row]
                value += float(omega @ r ** 2)
                dual[:, row] = 2.0 * omega * r
            else:
                offset[row] = weighted_median(e, omega)
                r = e - offset[row]
                value += float(omega @ np.abs(r))
                y = omega * np.sign(r)
                at_median = r == 0
                if np.any(at_median):
                    y[at_median] = np.clip(-y[~at_median].sum() / at_median.sum(),
                                           -omega[at_median], omega[at_median])
                dual[:, row] = balance_dual(y, omega)
        return value, offset, dual

    def objective(self, camera, alpha) -> float:
        """Normalized objective of eq. (3) / (9)^2 with the best offset."""
        return self.fit_offset(self.predict(camera, alpha))[0]

    def reference_objective(self) -> float:
        """The objective of the zero camera (only the offset fits): the data's spread."""
        return self.fit_offset(np.zeros_like(self.image))[0]

    # ------------------------------------------------------------------ caller units
    def caller_camera(self, camera) -> np.ndarray:
        """The camera in row-scaled image units per caller model unit (2 x 3): the pixel camera
        is diag(sx, sy) times it."""
        return np.asarray(camera, dtype=float).reshape(2, 3) * self.image_scale / self.exemplar_scale

    def normalized_camera(self, caller_camera) -> np.ndarray:
        return np.asarray(caller_camera, dtype=float).reshape(2, 3) * self.exemplar_scale / self.image_scale

    def caller_residuals(self, caller_camera, alpha, offset_px) -> np.ndarray:
        """Pixel residuals z - diag(s) a S(alpha) - t of every keypoint (N, 2), caller units."""
        problem = self.problem
        scales = np.array([problem.sx, problem.sy])
        shape = np.tensordot(np.asarray(alpha, dtype=float), problem.basis, axes=1)
        return problem.keypoints - (shape @ np.asarray(caller_camera).T) * scales - offset_px

    def caller_offset(self, caller_camera, alpha) -> np.ndarray:
        """The best pixel offset t for a caller camera and coefficients (median for L1, mean for L2)."""
        residual = self.caller_residuals(caller_camera, alpha, np.zeros(2))[self.visible]
        w = self.problem.weights[self.visible]
        if self.norm == 'l2':
            return w @ residual / w.sum()
        return np.array([weighted_median(residual[:, row], w) for row in range(2)])

    def caller_objective(self, caller_camera, alpha, offset_px) -> float:
        """eq. (3) (L1) or eq. (9) squared (L2) in pixels, weighted."""
        residual = self.caller_residuals(caller_camera, alpha, offset_px)
        w = self.problem.weights
        if self.norm == 'l2':
            return float(w @ np.sum(residual ** 2, axis=1))
        return float(w @ np.sum(np.abs(residual), axis=1))
