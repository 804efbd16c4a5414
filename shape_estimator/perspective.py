"""Full-perspective pose and shape of an exemplar model: the geometry a real camera has.

Shape* and Shape# solve the weak-perspective problem eq. (11). Through a pinhole camera
with known intrinsics the image of a car 8 to 25 m away differs from weak perspective by a
few pixels, and with ~20 visible keypoints that model error decides the inlier set and the
flip (Necker) ambiguity of nearly planar subsets. This module holds the pieces that work on
the perspective image itself:

- :func:`perspective_residuals` and :func:`refine`: Levenberg-Marquardt over the rotation
  (R <- exp([omega]_x) R), the position p (metres, camera optical frame) and the shape
  coefficients c of the metric shape S(c) = sum_k c_k B_k with c >= 0 and sum_k c_k = 1 (the
  exemplar convention of shape_estimator.camera: the perspective image fixes the size of the
  object only together with its distance, and sum c = 1 removes that freedom), with an
  optional quadratic prior lambda |c - c_mean|^2 toward the category mean (quadratic in c, the
  same kind of term as the lasso of eq. (11));
- :func:`truncated_cost`: the truncated least squares cost eq. (27) of the perspective
  residuals, which scores hypotheses on all visible keypoints;
- :func:`reflection_twins`: the rotations that weak perspective cannot tell apart from a
  given one for a (nearly) planar point set;
- :func:`consensus_pose`: minimal-sample hypotheses (P3P on the mean shape, OpenCV's
  solvePnPRansac with SOLVEPNP_AP3P);
- :func:`weak_perspective_keypoints`: keypoints corrected to the weak-perspective image of the
  estimate (POSIT's correction), on which eq. (11) holds up to the pixel noise, so that Shape*
  certifies the shape and rotation on them.

Conventions: rotations map model to camera coordinates (REP-103 optical frame: x right, y
down, z forward); keypoints in pixels; positions in the model's units (metres for the
shipped models).
"""
from __future__ import annotations

import collections
import functools
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

from .camera import Intrinsics, weak_perspective_position
from .certificate import Certificate, relative_gap
from .estimate import Estimate
from .problem import ProblemError, ShapeProblem, validate_basis
from .rotations import exp_so3, rotation_angle_deg

# Depths below this fraction of the object's mean depth make a step invalid (behind or at
# the camera plane).
MIN_DEPTH_FRACTION = 1e-3


@dataclass(frozen=True)
class PerspectiveFit:
    """A perspective estimate: rotation (3 x 3, model -> camera), position (3,), coefficients
    (K,) summing to 1, residuals (N, 2) pixels of every keypoint (visible or not), and the value
    of the objective refine minimized (weighted squared residuals of the points used plus the
    prior)."""

    rotation: np.ndarray
    position: np.ndarray
    coefficients: np.ndarray
    residuals: np.ndarray
    objective: float

    def residual_norms_sq(self) -> np.ndarray:
        return np.einsum('ij,ij->i', self.residuals, self.residuals)


@dataclass(frozen=True)
class ImageModel:
    """How camera-frame points X_i = R S_i + p become pixels: the pinhole of ``intrinsics``
    (u = f_x X / Z_i + c_x), or, with ``weak``, weak perspective (eq. (10)): every point at the
    depth p_z of the model origin, u = f_x X / p_z + c_x, so that s = f_x / p_z."""

    intrinsics: Intrinsics
    weak: bool = False

    @classmethod
    def weak_perspective(cls) -> 'ImageModel':
        """Weak perspective in pixels: f = 1, no offset (p = (t_u / s, t_v / s, 1 / s))."""
        return cls(Intrinsics(1.0, 1.0, 0.0, 0.0), weak=True)

    def depths(self, camera_points: np.ndarray, position) -> np.ndarray:
        return np.full(len(camera_points), float(position[2])) if self.weak else camera_points[:, 2]


def metric_shape(basis: np.ndarray, coefficients) -> np.ndarray:
    """S(c) = sum_k c_k B_k, (N, 3)."""
    basis = np.asarray(basis)
    return (np.asarray(coefficients, dtype=float) @ basis.reshape(basis.shape[0], -1)).reshape(basis.shape[1:])


def perspective_residuals(rotation, position, shape, keypoints, image: ImageModel) -> np.ndarray:
    """(N, 2) pixel residuals of the image of R S_i + p against the keypoints; rows of points
    at or behind the camera plane are inf."""
    camera = shape @ np.asarray(rotation).T + np.asarray(position)
    depth = image.depths(camera, position)
    intrinsics = image.intrinsics
    mean_depth = float(np.abs(depth).sum()) / max(len(depth), 1)     # (np.mean costs 4 times more)
    behind = depth <= MIN_DEPTH_FRACTION * max(mean_depth, 1e-12)
    inverse_depth = 1.0 / np.where(behind, 1.0, depth)    # (no division by a depth <= 0)
    residuals = np.empty((len(camera), 2))
    residuals[:, 0] = intrinsics.fx * camera[:, 0] * inverse_depth + intrinsics.cx - keypoints[:, 0]
    residuals[:, 1] = intrinsics.fy * camera[:, 1] * inverse_depth + intrinsics.cy - keypoints[:, 1]
    residuals[behind] = np.inf
    return residuals


def truncated_cost(residuals_sq: np.ndarray, mask: np.ndarray, bound_sq: float) -> float:
    """eq. (27) without the lasso term: sum over the masked keypoints of min(r_i^2, cbar^2)."""
    return float(np.sum(np.minimum(residuals_sq[mask], bound_sq)))


@functools.lru_cache(maxsize=64)
def _simplex_directions(count: int) -> np.ndarray:
    """An orthonormal basis (count x count-1) of {x : sum x = 0}: steps that keep sum c fixed."""
    if count <= 1:
        return np.zeros((count, 0))
    basis, _ = np.linalg.qr(np.eye(count)[:, :-1] - 1.0 / count)
    return basis


def refine(rotation, position, coefficients, keypoints, weights, basis, image: ImageModel,
           prior_weight: float = 0.0, fit_shape: bool = True, iterations: int = 15) -> PerspectiveFit:
    """Levenberg-Marquardt on sum_i w_i |pi(R S_i(c) + p) - z_i|^2 + prior_weight |c - 1/K|^2
    over (R, p) and, with fit_shape, c on the simplex {c >= 0, sum c = 1}.

    The coefficient step is taken in the directions that keep the sum (an orthonormal basis of
    sum = 0 over the free coefficients); a step that would make a coefficient negative is
    shortened to stop at 0, and a coefficient at 0 is freed again only when the gradient moves
    mass onto it. Never increases the objective. weights: (N,) >= 0 (0 = not used)."""
    basis = np.asarray(basis, dtype=float)
    K, N = basis.shape[:2]
    R = np.asarray(rotation, dtype=float)
    p = np.asarray(position, dtype=float).copy()
    c = np.clip(np.asarray(coefficients, dtype=float), 0.0, None)
    c = c / c.sum() if c.sum() > 0 else np.full(K, 1.0 / K)
    mean = np.full(K, 1.0 / K)
    used = np.flatnonzero(weights > 0)
    sqrt_w = np.sqrt(weights[used])
    z = keypoints[used]
    B = basis[:, used, :]                                      # (K, n, 3)
    prior_weight = float(prior_weight) if fit_shape else 0.0

    def evaluate(R, p, c):
        r = perspective_residuals(R, p, metric_shape(B, c), z, image) * sqrt_w[:, None]
        value = float(np.sum(r * r)) + prior_weight * float(np.sum((c - mean) ** 2))
        return r, (value if np.isfinite(value) else np.inf)

    r, value = evaluate(R, p, c)
    row_weights = np.repeat(sqrt_w, 2)[:, None]                 # the Jacobian's rows: (u, v) per point
    shape_diagonal = np.arange(6, 6 + K)
    damping = 1e-3
    for _ in range(iterations):
        jac = image_jacobian(R, p, c, B, image, fit_shape) * row_weights
        residual = r.ravel()
        gram = jac.T @ jac
        gradient = jac.T @ residual
        if fit_shape:
            gram[shape_diagonal, shape_diagonal] += prior_weight
            gradient[6:] += prior_weight * (c - mean)
            coefficient_gradient = gradient[6:]
            positive = c > 0
            free = positive | (coefficient_gradient < coefficient_gradient[positive].sum() / np.count_nonzero(positive))
            directions = _simplex_directions(int(np.count_nonzero(free)))
            reduction = np.zeros((6 + K, 6 + directions.shape[1]))
            reduction[:6, :6] = np.eye(6)
            reduction[6 + np.flatnonzero(free), 6:] = directions
            gram_r = reduction.T @ gram @ reduction
            gradient_r = reduction.T @ gradient
        else:
            reduction = None
            gram_r, gradient_r = gram, gradient
        scaling = gram_r.diagonal() + 1e-12
        accepted = False
        for _ in range(10):
            damped = gram_r.copy()
            damped.flat[::len(damped) + 1] += damping * scaling
            try:
                step_r = np.linalg.solve(damped, -gradient_r)
            except np.linalg.LinAlgError:
                damping *= 10.0
                continue
            predicted = -(gradient_r @ step_r + 0.5 * step_r @ gram_r @ step_r)
            if predicted <= 1e-12 * max(value, 1e-300):
                return _fit(R, p, c, basis, keypoints, image, value)
            step = reduction @ step_r if fit_shape else step_r
            R_new = exp_so3(step[:3]) @ R
            p_new = p + step[3:6]
            c_new = c
            if fit_shape:
                delta = step[6:]
                shrinking = delta < 0
                fraction = 1.0
                if np.any(shrinking):
                    fraction = min(1.0, float(np.min(c[shrinking] / -delta[shrinking])))
                c_new = np.clip(c + fraction * delta, 0.0, None)
                c_new = c_new / c_new.sum()
            r_new, value_new = evaluate(R_new, p_new, c_new)
            if value_new <= value:
                R, p, c, r, value = R_new, p_new, c_new, r_new, value_new
                damping = max(damping / 10.0, 1e-9)
                accepted = True
                break
            damping *= 10.0
        if not accepted:
            break
    return _fit(R, p, c, basis, keypoints, image, value)


def coefficient_variance(num_shapes: int) -> float:
    """sigma_c^2 = (K - 1) / (K^2 (K + 1)), the variance of one coefficient drawn uniformly on
    the simplex: the spread of the shape prior (CameraShapeSharp, the track fusion)."""
    K = num_shapes
    return (K - 1) / (K ** 2 * (K + 1.0)) if K > 1 else 1.0


def image_jacobian(rotation, position, coefficients, basis, image: ImageModel, with_shape: bool = True) -> np.ndarray:
    """(2 n, 6 [+ K]) Jacobian of the pixels pi(R S_i(c) + p) of the n points of ``basis``
    (K, n, 3) in (omega, p[, c]), R <- exp([omega]_x) R: d X / d omega = -[R S_i]_x,
    d X / d p = I, d X / d c_k = R B_ki, through d pi / d X (and, under weak perspective, the
    shared depth p_z); see :func:`projection_jacobian`."""
    rotation = np.asarray(rotation, dtype=float)
    basis = np.asarray(basis, dtype=float)
    K, n = basis.shape[:2]
    RS = (np.asarray(coefficients, dtype=float) @ basis.reshape(K, 3 * n)).reshape(n, 3) @ rotation.T
    X = RS + position
    inv_z = 1.0 / (np.full(n, float(position[2])) if image.weak else X[:, 2])
    RB = (basis.reshape(K * n, 3) @ rotation.T).reshape(K, n, 3).transpose(1, 0, 2) if with_shape else None
    return projection_jacobian(RS, X, inv_z, RB, image).reshape(2 * n, -1)


def projection_jacobian(RS, X, inv_z, RB, image: ImageModel) -> np.ndarray:
    """(..., n, 2, 6 [+ K]) the rows of :func:`image_jacobian` for points batched over any
    leading dimensions (one frame in refine, F frames in the track fusion): RS (..., n, 3) the
    rotated shape points R S_i, X (..., n, 3) the camera points, inv_z (..., n) 1 / depth (the
    point's, or under weak perspective the shared p_z), RB (..., n, K, 3) the rotated basis
    points R B_ki (None: no shape columns).

    Written out per row (the inner loop of :func:`refine`, where numpy's per-call overhead on
    arrays of about 20 points is most of the cost): the rows of d pi / d X are
    a_u = (fx / Z, 0, -fx X / Z^2) and a_v = (0, fy / Z, -fy Y / Z^2), and a^T (-[v]_x) = (v x a)^T."""
    fx, fy = image.intrinsics.fx, image.intrinsics.fy
    alpha, gamma = fx * inv_z, fy * inv_z                  # d u / d X_x, d v / d X_y
    beta, delta = -alpha * X[..., 0] * inv_z, -gamma * X[..., 1] * inv_z   # d / d Z (pinhole: X_z; weak: p_z)
    # The depth enters the rotation and shape columns only through a pinhole's X_z.
    if image.weak:
        beta_x = delta_x = np.zeros(inv_z.shape)
    else:
        beta_x, delta_x = beta, delta
    jac = np.empty(inv_z.shape + (2, 6 + (0 if RB is None else RB.shape[-2])))
    v0, v1, v2 = RS[..., 0], RS[..., 1], RS[..., 2]
    jac[..., 0, 0], jac[..., 0, 1], jac[..., 0, 2] = v1 * beta_x, v2 * alpha - v0 * beta_x, -v1 * alpha
    jac[..., 1, 0], jac[..., 1, 1], jac[..., 1, 2] = v1 * delta_x - v2 * gamma, -v0 * delta_x, v0 * gamma
    jac[..., 0, 3], jac[..., 0, 4], jac[..., 0, 5] = alpha, 0.0, beta
    jac[..., 1, 3], jac[..., 1, 4], jac[..., 1, 5] = 0.0, gamma, delta
    if RB is not None:
        jac[..., 0, 6:] = RB[..., 0] * alpha[..., None] + RB[..., 2] * beta_x[..., None]
        jac[..., 1, 6:] = RB[..., 1] * gamma[..., None] + RB[..., 2] * delta_x[..., None]
    return jac


def shape_information(fit: PerspectiveFit, weights, basis, image: ImageModel) -> tuple[np.ndarray, np.ndarray]:
    """What the data of one fit say about the coefficients, the pose marginalized: (H, g), the
    Gauss-Newton model D(c_f + d) ~ D(c_f) + 2 g^T d + d^T H d of the data term
    D = sum_i w_i |r_i|^2 with the pose re-optimized, H = H_cc - H_cp H_pp^-1 H_pc (Schur
    complement of J^T W J) and g = g_c - H_cp H_pp^-1 g_p (g = J^T W r). Frames of one object
    add their models; see shape_estimator.tracking."""
    weights = np.asarray(weights, dtype=float)
    used = np.flatnonzero(weights > 0)
    if used.size == 0:
        num_shapes = basis.shape[0]
        return np.zeros((num_shapes, num_shapes)), np.zeros(num_shapes)
    sqrt_w = np.repeat(np.sqrt(weights[used]), 2)
    jac = image_jacobian(fit.rotation, fit.position, fit.coefficients, basis[:, used, :], image) * sqrt_w[:, None]
    residual = fit.residuals[used].ravel() * sqrt_w
    gram, gradient = jac.T @ jac, jac.T @ residual
    coupling = np.linalg.lstsq(gram[:6, :6], gram[:6, 6:], rcond=None)[0]           # H_pp^-1 H_pc
    return gram[6:, 6:] - gram[6:, :6] @ coupling, gradient[6:] - coupling.T @ gradient[:6]


def _fit(R, p, c, basis, keypoints, image, value) -> PerspectiveFit:
    residuals = perspective_residuals(R, p, metric_shape(basis, c), keypoints, image)
    return PerspectiveFit(R, p, c, residuals, value)


def reflection_twins(rotation, model_points) -> list:
    """Rotations whose weak-perspective image of the given model points equals (nearly) that of
    ``rotation``: with D = diag(1, 1, -1) (depth reversed) and M = I - 2 n n^T the mirror about a
    plane through the points' centroid with normal n, D R M is a rotation and D R M S_i = D R S_i
    for points in that plane, whose weak-perspective image is that of R S_i. n is the normal of
    the points' best-fitting plane (exact twin for a planar set, the Necker reversal of a nearly
    planar one)."""
    points = np.asarray(model_points, dtype=float)
    centred = points - points.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    mirror = np.eye(3) - 2.0 * np.outer(normal, normal)
    return [np.diag([1.0, 1.0, -1.0]) @ np.asarray(rotation) @ mirror]


def planarity(model_points) -> float:
    """sigma_3 / sigma_1 of the centred points: 0 for a planar set."""
    centred = np.asarray(model_points, dtype=float) - np.mean(model_points, axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    return float(singular[-1] / singular[0]) if singular[0] > 0 else 0.0


def consensus_pose(model_points, keypoints, intrinsics: Intrinsics, bound_px: float,
                   iterations: int = 500, seed: int = 0):
    """Minimal-sample hypotheses: solvePnPRansac (SOLVEPNP_AP3P) of the model points against the
    keypoints; returns (rotation, position) or None. OpenCV's RANSAC draws its samples from its
    own generator; cv2.setRNGSeed makes the draw repeatable."""
    if len(model_points) < 4:
        return None
    cv2.setRNGSeed(int(seed))
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            np.ascontiguousarray(model_points, dtype=np.float64).reshape(-1, 1, 3),
            np.ascontiguousarray(keypoints, dtype=np.float64).reshape(-1, 1, 2),
            intrinsics.matrix, None, iterationsCount=int(iterations), reprojectionError=float(bound_px),
            confidence=0.999, flags=cv2.SOLVEPNP_AP3P)
    except cv2.error:
        return None
    if not ok or inliers is None or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    rotation, _ = cv2.Rodrigues(rvec)
    return rotation, tvec.ravel()


def weak_perspective_keypoints(rotation, position, shape, keypoints, image: ImageModel,
                               mask: np.ndarray):
    """POSIT's correction: each keypoint moved so that the estimate's weak-perspective image
    (all points at the depth Z_ref of the masked points' centroid) fits it as the perspective
    image did: z'_i - c = (z_i - c) Z_i / Z_ref, with Z_i the estimate's depth of point i.
    Returns (corrected keypoints (N, 2), Z_ref). With these, eq. (10) holds for the estimate with
    s = f_x / Z_ref and t = f p_xy / Z_ref + c, up to the residual of the perspective fit scaled
    by Z_i / Z_ref. Under weak perspective the keypoints are returned as they are, Z_ref = p_z."""
    if image.weak:
        return np.array(keypoints, dtype=float), float(position[2])
    camera = shape @ np.asarray(rotation).T + np.asarray(position)
    depth = camera[:, 2]
    reference = float(np.mean(camera[mask, 2]))
    principal = np.array([image.intrinsics.cx, image.intrinsics.cy])
    corrected = principal + (keypoints - principal) * (depth / reference)[:, None]
    return corrected, reference


def _nearest_scaled_rows(affine: np.ndarray):
    """For each (2, 3) A = U Sigma V^T: the orthonormal rows U V^T = (A A^T)^(-1/2) A (its polar
    factor) and the mean singular value, in closed form for the 2 x 2 matrix A A^T
    (sqrt(M) = (M + sqrt(det M) I) / sqrt(tr M + 2 sqrt(det M))): a batched SVD is 10 times
    slower here."""
    gram = affine @ np.transpose(affine, (0, 2, 1))                              # (m, 2, 2)
    root_det = np.sqrt(np.maximum(np.linalg.det(gram), 0.0))
    trace_root = np.sqrt(np.maximum(gram[:, 0, 0] + gram[:, 1, 1] + 2.0 * root_det, 1e-300))
    root = (gram + root_det[:, None, None] * np.eye(2)) / trace_root[:, None, None]   # sqrt(A A^T)
    det_root = root[:, 0, 0] * root[:, 1, 1] - root[:, 0, 1] * root[:, 1, 0]
    inverse = np.stack([np.stack([root[:, 1, 1], -root[:, 0, 1]], axis=1),
                        np.stack([-root[:, 1, 0], root[:, 0, 0]], axis=1)], axis=1) / det_root[:, None, None]
    return inverse @ affine, 0.5 * trace_root           # sigma_1 + sigma_2 = trace of sqrt(A A^T)


def consensus_weak_perspective(model_points, keypoints, bound_px: float, samples: int = 500, seed: int = 0,
                               confidence: float = 0.999, batches: int = 6, count: int = 1,
                               distinct_deg: float = 30.0) -> list:
    """Minimal-sample hypotheses under weak perspective (eq. (10)): the affine camera [A | t] of
    4 model points in general position from their 4 keypoints, projected to the nearest scaled
    rotation s [r_1; r_2] (r_1, r_2 orthonormal: the two rows of U V^T of A = U Sigma V^T, s the
    mean singular value). Draws batches of ``samples`` until the usual RANSAC stopping rule
    (an all-inlier sample drawn with ``confidence``, given the best support so far) or
    ``batches`` batches. Returns up to ``count`` hypotheses (rotation, scale, translation (2,)),
    best first: most keypoints within bound_px, ties broken by the truncated cost, each
    rotated more than ``distinct_deg`` from the ones before it."""
    points = np.asarray(model_points, dtype=float)
    pixels = np.asarray(keypoints, dtype=float)
    n = len(points)
    if n < 4:
        return []
    rng = np.random.default_rng(seed)
    bound_sq = bound_px ** 2
    size = np.max(np.abs(points - points.mean(axis=0)))
    pool, drawn = [], 0                 # (-support, cost, rotation rows, scale, translation)
    for _ in range(batches):
        picks = np.argsort(rng.random((samples, n)), axis=1)[:, :4]               # 4 distinct points each
        drawn += samples
        design = np.concatenate([points[picks], np.ones((samples, 4, 1))], axis=2)  # (samples, 4, 4)
        conditioned = np.abs(np.linalg.det(design)) > 1e-6 * size ** 3
        if np.any(conditioned):
            solution = np.linalg.solve(design[conditioned], pixels[picks[conditioned]])  # (m, 4, 2)
            affine = np.transpose(solution[:, :3, :], (0, 2, 1))                          # (m, 2, 3)
            translation = solution[:, 3, :]
            rows, scale = _nearest_scaled_rows(affine)
            image = scale[:, None, None] * (rows @ points.T) + translation[:, :, None]       # (m, 2, n)
            residuals_sq = np.sum((image - pixels.T) ** 2, axis=1)
            support = np.count_nonzero(residuals_sq < bound_sq, axis=1)
            cost = np.sum(np.minimum(residuals_sq, bound_sq), axis=1)
            for index in np.lexsort((cost, -support))[:8 * count]:
                pool.append((-int(support[index]), float(cost[index]), rows[index], float(scale[index]),
                             translation[index]))
        if pool:
            all_inliers = (-min(pool, key=lambda entry: entry[:2])[0] / n) ** 4
            if all_inliers >= 1.0 or (all_inliers > 0.0 and
                                      drawn >= np.log(1.0 - confidence) / np.log(1.0 - all_inliers)):
                break
    if not pool:
        return []
    pool.sort(key=lambda entry: entry[:2])
    rows = np.array([entry[2] for entry in pool])
    rotations = np.concatenate([rows, np.cross(rows[:, 0], rows[:, 1])[:, None, :]], axis=1)
    # cos of the angle between every two hypotheses: (trace(R_a R_b^T) - 1) / 2
    cosines = (np.einsum('aij,bij->ab', rotations, rotations) - 1.0) / 2.0
    chosen = []
    for index in range(len(pool)):
        if all(cosines[index, other] < np.cos(np.radians(distinct_deg)) for other in chosen):
            chosen.append(index)
            if len(chosen) == count:
                break
    return [(rotations[i], pool[i][3], pool[i][4]) for i in chosen]


# ---------------------------------------------------------------------------- the solver
# Rounds of "fit on the inliers, re-score every visible keypoint" before giving up on a fixed point.
READMISSION_ROUNDS = 6
# Fewest keypoints a robust fit is run on (the prior keeps the shape determined).
MIN_FIT_POINTS = 4
# Inliers of the best hypothesis below which more minimal-sample hypotheses are drawn (and
# rivals for the ambiguity check). Measured on the car at 70 % outliers inside the bounding
# box (50 views): with 6, half the wrong consensus poses kept 6-7 inliers and went unflagged.
DECISIVE_SUPPORT = 8
# Inliers that determine the 6 pose unknowns twice over: fewer, and the consensus is not
# decisive (GNC adds its hypothesis) and the estimate is published as suspect. Measured on the
# car (perspective, 30 views per rate): 6 flags every failure up to 70 % outliers and 3-27 % of
# the good estimates at 70 %; the model's K + 5 rule (9 for the car) flags all at 60 %.
TRUSTED_SUPPORT = 6
# 4-point weak-perspective samples are drawn in vectorized batches of AFFINE_BATCH, at most
# AFFINE_DRAWS_PER_P3P per P3P draw allowed (an all-inlier 4-point sample is rarer than a
# 3-point one: at 30 % inliers by a factor 1 / 0.3).
AFFINE_BATCH = 500
AFFINE_DRAWS_PER_P3P = 3
# Inlier sets flatter than this (sigma_3 / sigma_1 of their model points) also try their
# reflection twin. The car's keypoints: 0.2 for all of them, 0.02 for the planar subsets that
# weak-perspective GNC kept when it flipped.
TWIN_PLANARITY = 0.1
# A certified optimum of eq. (11) on the corrected inliers vouches for the estimate when its
# rotation is this close (degrees). Measured on noisy car views (1-2 px, 30 % outliers): the
# certified optimum and the perspective estimate differ by 0.2 deg (median), 1.2 deg at most.
CERTIFIED_ROTATION_DEG = 2.0
# CameraShapeSharp.dual_states keeps the dual states of this many most recent keys (tracks).
DUAL_STATE_KEYS = 64
# Re-estimates of the noise level that weighs the shape prior in the final fit.
PRIOR_ROUNDS = 2
# Hypotheses whose rotations differ by more than this are different answers (degrees).
DISTINCT_ROTATION_DEG = 30.0
# A hypothesis whose pose fit lands on the inliers of one explored before, within this
# rotation (degrees) and this fraction of its depth, is that one again: its twins and its shape
# fit are not repeated. On tracked car frames at 40 % outliers (7 of 12 keypoints inliers: the
# consensus runs after the track's hint) the P3P and affine starts mostly converged to the
# hint's pose, and their fits were half of the frame's solve.
SAME_POSE_DEG = 0.5
SAME_POSE_DEPTH_FRACTION = 0.005


@dataclass(frozen=True)
class Hypothesis:
    """A start: where it came from, rotation, position, coefficients (sum 1)."""

    source: str
    rotation: np.ndarray
    position: np.ndarray
    coefficients: np.ndarray


@dataclass(frozen=True)
class RobustFit:
    """A hypothesis after robust refinement: the fit, its inliers (visible keypoints within the
    noise bound) and its truncated cost eq. (27) over all visible keypoints (prior included)."""

    source: str
    fit: PerspectiveFit
    inliers: np.ndarray
    cost: float



def _weak_position(translation, scale: float) -> np.ndarray:
    """The position of ImageModel.weak_perspective whose image is s R S + t."""
    return np.array([translation[0] / scale, translation[1] / scale, 1.0 / scale])


@dataclass(frozen=True)
class CameraEstimate:
    """What CameraShapeSharp returns for one detection.

    rotation (model -> camera), position (the model origin in the camera frame, model units;
    with no intrinsics (t_u / s, t_v / s, 1 / s), see ImageModel.weak_perspective), coefficients (K, sum 1: the metric
    shape S(c)), scale (pixels per model unit at the inliers' mean depth, s of eq. (10)),
    translation (pixels: the image of the model origin at that depth, t of eq. (10));
    weak: the estimate as an Estimate of eq. (11) (rotation, translation in pixels,
    coefficients s c) on the keypoints corrected to weak perspective, with inliers and the
    certificate of that problem; when certified, it is that problem's certified global optimum,
    within CERTIFIED_ROTATION_DEG of ``rotation`` (see CameraShapeSharp._certified); source: the hypothesis that won; suspect: why the estimate
    should not be trusted ('' when nothing is suspicious); reprojection_rms_px over the
    inliers; weak_position: where weak perspective alone (footnote 2) would put the model
    origin for this rotation and shape (the position itself without intrinsics); cost: the
    truncated cost eq. (27) of the final fit over all visible keypoints plus its prior;
    shape_information, shape_gradient: the data term's model in c at the estimate
    (:func:`shape_information`), for fusing frames of one object; prior_weight: the prior's
    weight in the final fit (pixels^2 per unit coefficient^2); shape_weights: the keypoints'
    weights in that data term (the inliers' weights in the solve, 0 elsewhere), with which a
    fusion re-linearizes the frame.
    """

    rotation: np.ndarray
    position: np.ndarray
    coefficients: np.ndarray
    scale: float
    translation: np.ndarray
    weak: Estimate
    source: str
    suspect: str
    reprojection_rms_px: float
    weak_position: np.ndarray
    metric: bool
    cost: float = float('nan')
    shape_information: np.ndarray | None = None
    shape_gradient: np.ndarray | None = None
    prior_weight: float = 0.0
    shape_weights: np.ndarray | None = None


class DualStates:
    """The last dual certificate state (shape_star.DualState) of each of the ``capacity`` most
    recently used keys (e.g. track ids): consecutive certificates of one object warm-start from
    it (CameraShapeSharp.certify_estimate). Bounded: using a key makes it the newest, adding a
    key beyond capacity drops the least recently used one."""

    def __init__(self, capacity: int = DUAL_STATE_KEYS):
        if int(capacity) < 1:
            raise ProblemError('capacity', f'must be >= 1, got {capacity}')
        self.capacity = int(capacity)
        self._states = collections.OrderedDict()

    def get(self, key: str):
        """The key's state (None when unknown); the key becomes the most recent."""
        state = self._states.get(key)
        if state is not None:
            self._states.move_to_end(key)
        return state

    def put(self, key: str, state) -> None:
        """Keep ``state`` for ``key`` (None keeps the key's previous state, if any)."""
        if state is None:
            return
        self._states[key] = state
        self._states.move_to_end(key)
        while len(self._states) > self.capacity:
            self._states.popitem(last=False)

    def __len__(self) -> int:
        return len(self._states)

    def __contains__(self, key) -> bool:
        return key in self._states

    def clear(self) -> None:
        self._states.clear()


def _same_pose(fit: RobustFit, other: RobustFit) -> bool:
    """Two pose fits that converged to one answer: the same inliers, rotations within
    SAME_POSE_DEG, positions within SAME_POSE_DEPTH_FRACTION of the depth."""
    a, b = fit.fit, other.fit
    return (np.array_equal(fit.inliers, other.inliers)
            and np.linalg.norm(a.position - b.position) <= SAME_POSE_DEPTH_FRACTION * abs(a.position[2])
            and rotation_angle_deg(a.rotation, b.rotation) <= SAME_POSE_DEG)


class CameraShapeSharp:
    """Shape# through a camera: outlier-robust pose and shape of an exemplar model (a metric
    shape S(c) with c >= 0, sum c = 1) from one detection, without an initial guess. With
    intrinsics it works on the pinhole image; without, on weak perspective (eq. (10)).

    1. Hypotheses: minimal samples on the category's mean shape (P3P, solvePnPRansac with
       SOLVEPNP_AP3P; 4-point affine cameras, the only ones without intrinsics) and Shape#'s
       GNC (Algorithm 1 on eq. (11), :meth:`ShapeSharp.graduated`). Cheapest first: the
       4-point hypotheses only while the best keeps fewer than ``decisive_support`` inliers,
       GNC only while it keeps fewer than ``trusted_support``. ``consensus_samples`` bounds
       the P3P draws (solvePnPRansac stops earlier once confident; measured on the car at
       70 % outliers in the bounding box, 50 views: 500, 1000 and 2000 draws fail on 16, 10
       and 8 % of the views; without GNC 2-8 % more of the views fail at 70 %).
    2. Each hypothesis and its reflection twin (:func:`reflection_twins`: the flip that weak
       perspective cannot see in a nearly planar inlier set) is refined robustly: the pose on
       the keypoints within the noise bound, then pose and shape (:func:`refine`, prior
       toward the mean), re-scoring every visible keypoint after each fit until
       the inlier set is a fixed point (re-admission). The lowest truncated cost eq. (27) of the
       perspective residuals over all visible keypoints, plus the prior, wins. The prior is
       a Gaussian c ~ N(1/K, sigma_c^2 I) with the spread of a coefficient drawn uniformly on
       the simplex (the exemplars' convex combinations), sigma_c^2 = (K - 1) / (K^2 (K + 1)),
       against pixel noise of variance sigma^2: weight shape_prior sigma^2 / sigma_c^2, sigma = noise_bound / 3 while hypotheses
       are compared and then the winner's own residual level (re-estimated PRIOR_ROUNDS
       times), so that an exact fit keeps its exact shape (and its certificate).
    3. Certificate: eq. (11) on the winner's inliers with the keypoints corrected to weak
       perspective by the winner's depths (:func:`weak_perspective_keypoints`), solved by
       Shape* from the winner; ``certified`` only when Shape*'s valid lower bound is within
       gap_tolerance of the value the published estimate has in that problem. Skipped (not
       certified, reason given) when Shape* would not search: a nearly collinear basis with
       certify_evaluations 0 and no SDP fallback.
    4. Suspicion (``suspect``): fewer inliers than ``trusted_support``, or a distinct answer
       (rotation more than DISTINCT_ROTATION_DEG away) whose cost is within
       ``ambiguity_margin`` noise bounds squared of the winner's.

    :meth:`certify_estimate` is step 3 alone for an estimate published earlier (a background
    certifier), optionally warm-started from the dual of an earlier certificate of the same
    object; ``dual_states`` (:class:`DualStates`) keeps those per key for a caller.
    """

    name = 'shape_sharp'

    def __init__(self, basis, noise_bound: float, intrinsics: Intrinsics | None = None, alpha: float = 0.0,
                 shape_prior: float = 1.0, consensus_samples: int = 2000, consensus_hypotheses: int = 3,
                 decisive_support: int = 0,
                 trusted_support: int = 0, ambiguity_margin: float = 1.0, seed: int = 0, **shape_sharp_options):
        from .gnc import ShapeSharp   # gnc does not import this module: no circle
        self.basis = validate_basis(basis)
        if not (np.isfinite(noise_bound) and noise_bound > 0):
            raise ProblemError('noise_bound', f'must be a positive number of pixels, got {noise_bound}')
        if not (np.isfinite(shape_prior) and shape_prior >= 0):
            raise ProblemError('shape_prior', f'must be >= 0 (1: the uniform-simplex prior, 0: none), got {shape_prior}')
        if int(consensus_samples) < 1:
            raise ProblemError('consensus_samples', f'must be >= 1, got {consensus_samples}')
        if int(consensus_hypotheses) < 1:
            raise ProblemError('consensus_hypotheses', f'must be >= 1, got {consensus_hypotheses}')
        if not (np.isfinite(ambiguity_margin) and ambiguity_margin >= 0):
            raise ProblemError('ambiguity_margin', f'must be >= 0, got {ambiguity_margin}')
        self.noise_bound = float(noise_bound)
        self.intrinsics = intrinsics
        self.image = ImageModel(intrinsics) if intrinsics is not None else ImageModel.weak_perspective()
        self.shape_prior = float(shape_prior)
        self.consensus_samples = int(consensus_samples)
        self.consensus_hypotheses = int(consensus_hypotheses)
        self.seed = int(seed)
        self.ambiguity_margin = float(ambiguity_margin)
        num_shapes = self.basis.shape[0]
        self.mean_coefficients = np.full(num_shapes, 1.0 / num_shapes)
        self.mean_shape = metric_shape(self.basis, self.mean_coefficients)
        self.coefficient_variance = coefficient_variance(num_shapes)
        self.decisive_support = int(decisive_support) or DECISIVE_SUPPORT
        self.trusted_support = int(trusted_support) or TRUSTED_SUPPORT
        sy = intrinsics.fy / intrinsics.fx if intrinsics is not None else 1.0
        self.gnc = ShapeSharp(self.basis, noise_bound, alpha=alpha, sx=1.0, sy=sy, **shape_sharp_options)
        self.certifier = self.gnc.certifier
        self.alpha, self.sx, self.sy = self.gnc.alpha, 1.0, sy
        self.dual_states = DualStates()

    # ------------------------------------------------------------------ pieces
    def prior_weight(self, noise_px: float) -> float:
        """shape_prior sigma^2 / sigma_c^2 (pixels^2 per unit coefficient^2; 0 without a prior)."""
        return self.shape_prior * noise_px ** 2 / self.coefficient_variance

    def _robust_fit(self, source: str, rotation, position, coefficients, keypoints, visible,
                    camera: ImageModel, fit_shape: bool, noise_px: float | None = None) -> RobustFit:
        """Refine on the keypoints within the noise bound, re-score all visible keypoints, repeat
        to a fixed point of the inlier set (at most READMISSION_ROUNDS fits). The prior assumes
        pixel noise ``noise_px`` (default noise_bound / 3)."""
        prior_weight = self.prior_weight(self.noise_bound / 3.0 if noise_px is None else noise_px)
        bound_sq = self.noise_bound ** 2
        residuals = perspective_residuals(rotation, position, metric_shape(self.basis, coefficients),
                                          keypoints, camera)
        fit = PerspectiveFit(np.asarray(rotation, float), np.asarray(position, float),
                             np.asarray(coefficients, float), residuals, float('inf'))
        inliers = visible & (fit.residual_norms_sq() < bound_sq)
        for _ in range(READMISSION_ROUNDS):
            if np.count_nonzero(inliers) < MIN_FIT_POINTS:
                break
            fit = refine(fit.rotation, fit.position, fit.coefficients, keypoints, inliers.astype(float),
                         self.basis, camera, prior_weight=prior_weight, fit_shape=fit_shape)
            rescored = visible & (fit.residual_norms_sq() < bound_sq)
            if np.array_equal(rescored, inliers):
                break
            inliers = rescored
        residuals_sq = fit.residual_norms_sq()
        inliers = visible & (residuals_sq < bound_sq)
        prior = prior_weight * float(np.sum((fit.coefficients - self.mean_coefficients) ** 2)) if fit_shape else 0.0
        return RobustFit(source, fit, inliers, truncated_cost(residuals_sq, visible, bound_sq) + prior)

    def _with_twins(self, fit: RobustFit, keypoints, visible, camera: ImageModel) -> list:
        """The pose-refined hypothesis and its reflection twins about the inliers' plane (the
        twin keeps the camera position of the inliers' centroid; under weak perspective its
        image position and the scale)."""
        fits = [fit]
        if np.count_nonzero(fit.inliers) >= 3:
            model_points = metric_shape(self.basis, fit.fit.coefficients)[fit.inliers]
            if planarity(model_points) > TWIN_PLANARITY:
                return fits
            centroid = model_points.mean(axis=0)
            for twin in reflection_twins(fit.fit.rotation, model_points):
                position = fit.fit.position + (fit.fit.rotation - twin) @ centroid
                if camera.weak:
                    position[2] = fit.fit.position[2]
                fits.append(self._robust_fit(fit.source + ' (reflected)', twin, position, fit.fit.coefficients,
                                             keypoints, visible, camera, fit_shape=False))
        return fits

    def _perspective_consensus(self, keypoints, visible, camera: ImageModel) -> list:
        """The best P3P consensus on the mean shape (pinhole cameras only)."""
        if camera.weak:
            return []
        index = np.flatnonzero(visible)
        found = consensus_pose(self.mean_shape[index], keypoints[index], camera.intrinsics, self.noise_bound,
                               self.consensus_samples, self.seed)
        return [] if found is None else [Hypothesis('P3P consensus', found[0], found[1], self.mean_coefficients)]

    def _affine_consensus(self, keypoints, visible, camera: ImageModel) -> list:
        """The ``consensus_hypotheses`` best distinct 4-point weak-perspective hypotheses on the
        mean shape (for a pinhole camera near enough to its image of an object far compared with
        its size to start the perspective fit)."""
        index = np.flatnonzero(visible)
        hypotheses = []
        intrinsics = camera.intrinsics
        for rotation, scale, translation in consensus_weak_perspective(
                self.mean_shape[index], keypoints[index], self.noise_bound, AFFINE_BATCH, self.seed,
                batches=max(1, -(-self.consensus_samples * AFFINE_DRAWS_PER_P3P // AFFINE_BATCH)),
                count=self.consensus_hypotheses, distinct_deg=DISTINCT_ROTATION_DEG):
            depth = intrinsics.fx / scale if not camera.weak else 1.0 / scale
            position = (_weak_position(translation, scale) if camera.weak else
                        np.array([(translation[0] - intrinsics.cx) * depth / intrinsics.fx,
                                  (translation[1] - intrinsics.cy) * depth / intrinsics.fy, depth]))
            hypotheses.append(Hypothesis('affine consensus', rotation, position, self.mean_coefficients))
        return hypotheses

    def _graduated(self, problem: ShapeProblem, camera: ImageModel) -> Hypothesis | None:
        """Shape#'s GNC as a hypothesis: its rotation and shape, placed by weak perspective."""
        weights, state, _ = self.gnc.graduated(problem)
        if state is None:
            return None
        rotation, coefficients = state
        scale = float(np.sum(coefficients))
        if not scale > 0:
            return None
        kept = (weights > self.gnc.inlier_threshold) & (problem.weights > 0)
        if np.count_nonzero(kept) < 3:
            kept = problem.weights > 0
        if camera.weak:   # eq. (15) over the kept keypoints
            image = problem.shape(coefficients) @ (problem.projection @ rotation).T
            position = _weak_position(np.mean(problem.keypoints[kept] - image[kept], axis=0), scale)
        else:
            shape = metric_shape(self.basis, coefficients / scale)
            position = weak_perspective_position(rotation, shape[kept], problem.keypoints[kept], scale,
                                                 camera.intrinsics)
        return Hypothesis('GNC', rotation, position, coefficients / scale)

    # ------------------------------------------------------------------ solve
    def solve(self, keypoints, weights=None, hypotheses=()) -> CameraEstimate:
        problem = ShapeProblem.create(keypoints, self.basis, weights, self.alpha, self.sx, self.sy)
        return self.solve_problem(problem, hypotheses)

    def solve_problem(self, problem: ShapeProblem, hypotheses=()) -> CameraEstimate:
        """``hypotheses``: extra starts (Hypothesis, e.g. a track's prediction), explored first
        and compared with the others on the same cost."""
        start = time.perf_counter()
        keypoints, visible = problem.keypoints, problem.weights > 0
        camera = self.image
        candidates = []
        explored = []                         # the pose fits explored so far

        def explore(hypothesis: Hypothesis):
            posed = self._robust_fit(hypothesis.source, hypothesis.rotation, hypothesis.position,
                                     hypothesis.coefficients, keypoints, visible, camera, fit_shape=False)
            if any(_same_pose(posed, earlier) for earlier in explored):
                return
            explored.append(posed)
            for fit in self._with_twins(posed, keypoints, visible, camera):
                candidates.append(self._robust_fit(fit.source, fit.fit.rotation, fit.fit.position,
                                                   fit.fit.coefficients, keypoints, visible, camera, fit_shape=True))

        def supported(count: int) -> bool:
            return bool(candidates) and np.count_nonzero(min(candidates, key=lambda c: c.cost).inliers) >= count

        for hypothesis in hypotheses:
            explore(hypothesis)
        # Cheapest first: more minimal-sample hypotheses while the best is not decisive, GNC
        # (slow) only while none can be trusted.
        for source in (self._perspective_consensus, self._affine_consensus):
            if not supported(self.decisive_support):
                for hypothesis in source(keypoints, visible, camera):
                    explore(hypothesis)
        if not supported(self.trusted_support):
            graduated = self._graduated(problem, camera)
            if graduated is not None:
                explore(graduated)
        if not candidates:
            raise ProblemError('keypoints', 'no pose hypothesis fits the keypoints (no consensus, GNC failed)')
        best = min(candidates, key=lambda c: c.cost)
        if np.count_nonzero(best.inliers) < MIN_FIT_POINTS:
            raise ProblemError('keypoints', f'no pose hypothesis keeps {MIN_FIT_POINTS} keypoints within the noise '
                               f'bound of {self.noise_bound:g} px (the best keeps {np.count_nonzero(best.inliers)})')
        suspect = self._suspicion(best, candidates)
        prior_weight = self.prior_weight(self.noise_bound / 3.0)
        noise_used = self.noise_bound / 3.0
        for _ in range(PRIOR_ROUNDS if self.shape_prior > 0 else 0):
            noise_px = self._noise_level(best, prior_weight, camera, problem.weights)
            if abs(noise_px - noise_used) <= 0.1 * noise_used:
                break                          # the prior's weight would change by < 20 %
            noise_used, prior_weight = noise_px, self.prior_weight(noise_px)
            best = self._robust_fit(best.source, best.fit.rotation, best.fit.position, best.fit.coefficients,
                                    keypoints, visible, camera, fit_shape=True, noise_px=noise_px)
        return self._estimate(problem, best, camera, suspect, start, prior_weight)

    def _noise_level(self, fit: RobustFit, prior_weight: float, camera: ImageModel, weights) -> float:
        """The pixel noise sigma the fit's inlier residuals imply: their squares over 2 n
        equations less the 6 pose unknowns and the shape's effective number of them under the
        prior, trace(H (H + lambda I)^-1) with H the data's information about c (a ridge
        regression's degrees of freedom; counting all K - 1 overstated the noise 2-3 times on
        car streams); with no redundancy left, the prior's sigma noise_bound / 3."""
        information, _ = shape_information(fit.fit, np.where(fit.inliers, weights, 0.0), self.basis, camera)
        eigenvalues = np.clip(np.linalg.eigvalsh(information), 0.0, None)
        shape_unknowns = float(np.sum(eigenvalues / (eigenvalues + prior_weight))) if prior_weight > 0 else \
            float(self.basis.shape[0] - 1)
        redundancy = 2 * int(np.count_nonzero(fit.inliers)) - 6 - min(shape_unknowns, self.basis.shape[0] - 1)
        if redundancy <= 1.0:
            return self.noise_bound / 3.0
        return float(np.sqrt(np.sum(fit.fit.residual_norms_sq()[fit.inliers]) / redundancy))

    def _suspicion(self, best: RobustFit, candidates) -> str:
        support = int(np.count_nonzero(best.inliers))
        if support < self.trusted_support:
            return f'{support} inliers, {self.trusted_support} needed to trust the estimate'
        rivals = [c.cost for c in candidates
                  if rotation_angle_deg(c.fit.rotation, best.fit.rotation) > DISTINCT_ROTATION_DEG]
        if rivals and min(rivals) - best.cost < self.ambiguity_margin * self.noise_bound ** 2:
            return (f'ambiguous: a pose {DISTINCT_ROTATION_DEG:g} deg or more away fits nearly as well '
                    f'(cost {min(rivals):.4g} against {best.cost:.4g} px^2)')
        return ''

    def _weak_form(self, problem: ShapeProblem, rotation, position, coefficients, inliers, source: str,
                   prior_weight: float = 0.0):
        """The estimate's weak-perspective problem and form (step 3): eq. (11) on the inliers'
        keypoints corrected to weak perspective by the estimate's depths, with the shape prior the
        estimate was fitted with (``prior_weight`` ||c - 1/K||^2, pixels^2; in the weak
        coefficients w = s c it is prior_weight / s^2 ||w - s / K||^2), and the estimate in it
        (rotation, translation in pixels, coefficients s c), not yet certified. Returns
        (weak problem, weak Estimate, scale s, translation).

        The prior is what makes the car certifiable: without it eq. (11) is nearly flat along
        the exemplars' differences (about 20 keypoints for 12 nearly collinear shapes), and the
        dual certificate search certified almost no perspective car frame within 150 spectra;
        with it, 95-100 % of them in about 20 (docs/certificate.md)."""
        camera = self.image
        shape = metric_shape(self.basis, coefficients)
        corrected, reference_depth = weak_perspective_keypoints(rotation, position, shape, problem.keypoints,
                                                                camera, inliers)
        intrinsics = camera.intrinsics
        scale = intrinsics.fx / reference_depth
        translation = np.array([intrinsics.fx * position[0] / reference_depth + intrinsics.cx,
                                intrinsics.fy * position[1] / reference_depth + intrinsics.cy])
        weak_coefficients = scale * np.asarray(coefficients, float)
        num_shapes = self.basis.shape[0]
        weak_problem = ShapeProblem(corrected, self.basis, np.where(inliers, problem.weights, 0.0),
                                    problem.alpha, self.sx, self.sy, prior_weight=float(prior_weight) / scale ** 2,
                                    prior_mean=np.full(num_shapes, scale / num_shapes))
        objective = weak_problem.objective(rotation, translation, weak_coefficients)
        weak = Estimate(rotation=np.asarray(rotation, float), translation=translation, coefficients=weak_coefficients,
                        objective=objective, certificate=Certificate.none(''), solver=self.name,
                        inliers=inliers, weights=inliers.astype(float), inner_solver=source)
        return weak_problem, weak, scale, translation

    def _estimate(self, problem: ShapeProblem, best: RobustFit, camera: ImageModel, suspect: str,
                  start: float, prior_weight: float) -> CameraEstimate:
        fit, inliers = best.fit, best.inliers
        shape = metric_shape(self.basis, fit.coefficients)
        weak_problem, weak, scale, translation = self._weak_form(problem, fit.rotation, fit.position,
                                                                 fit.coefficients, inliers, best.source, prior_weight)
        intrinsics = camera.intrinsics
        rms = float(np.sqrt(np.mean(fit.residual_norms_sq()[inliers]))) if np.any(inliers) else float('inf')
        certified, _ = self._certified(weak_problem, weak)
        weak = replace(certified, solve_time_s=time.perf_counter() - start)
        data_weights = np.where(inliers, problem.weights, 0.0)
        information, gradient = shape_information(fit, data_weights, self.basis, camera)
        weak_position = fit.position
        if not camera.weak and np.count_nonzero(inliers) >= 3:
            weak_position = weak_perspective_position(fit.rotation, shape[inliers], problem.keypoints[inliers],
                                                      scale, intrinsics)
        return CameraEstimate(fit.rotation, fit.position, fit.coefficients, float(scale), translation, weak,
                              best.source,
                              suspect, rms, weak_position, self.intrinsics is not None, best.cost,
                              information, gradient, prior_weight, data_weights)

    def certify_estimate(self, keypoints, weights, estimate: CameraEstimate, dual_state=None):
        """Certify an estimate published earlier (e.g. by :meth:`solve` on these keypoints, in
        another process): step 3 of the class docstring alone, on the estimate's own inliers
        (``estimate.weak.inliers``) with the keypoints corrected by its own depths; no hypothesis
        search, no refit. The same code as the certificate of :meth:`solve`, so for the
        keypoints it was solved on the result is what solve would have certified.

        ``dual_state``: a shape_star.DualState of an earlier certificate of the same object
        (what this method returned for its previous frame), from which Shape*'s dual certificate
        search may start (ShapeStar's dual_start_rule chooses; it changes the speed, never what
        is certified). Returns (the estimate with ``weak`` replaced by the new weak form and its
        certificate, solve_time_s the time of this call; the DualState where this search ended,
        None when none ran)."""
        start = time.perf_counter()
        problem = ShapeProblem.create(keypoints, self.basis, weights, self.alpha, self.sx, self.sy)
        inliers = np.asarray(estimate.weak.inliers, dtype=bool) & (problem.weights > 0)
        weak_problem, weak, _, _ = self._weak_form(problem, estimate.rotation, estimate.position,
                                                   estimate.coefficients, inliers, estimate.weak.inner_solver,
                                                   estimate.prior_weight)
        certified, state = self._certified(weak_problem, weak, dual_state)
        return replace(estimate, weak=replace(certified, solve_time_s=time.perf_counter() - start)), state

    def _certified(self, weak_problem: ShapeProblem, weak: Estimate, dual_state=None):
        """The weak-perspective form of the estimate with what Shape* proves on eq. (11) for the
        corrected inliers: when it certifies the global optimum and that optimum's rotation is
        within CERTIFIED_ROTATION_DEG of the estimate's, the weak form becomes that certified
        optimum (its objective, bound and gap agree); otherwise the estimate's own weak form,
        not certified, with the problem's valid lower bound and the gap to it. ``dual_state``:
        where Shape*'s certificate search may start (ShapeStar.solve_problem's dual_start).
        Returns (that Estimate, the DualState where the search ended or None); the Estimate
        itself carries no dual state (it travels with every published estimate)."""
        certifier = self.certifier
        if certifier.collinear_basis and certifier.certify_evaluations == 0 and not certifier.sdp_fallback:
            return replace(weak, certificate=Certificate.none(
                'not searched: certify_evaluations is 0 for this nearly collinear basis and there is no SDP fallback')), None
        try:
            solved = certifier.solve_problem(weak_problem, initial_guess=(weak.rotation, weak.coefficients),
                                             dual_start=dual_state)
        except ProblemError as error:
            return replace(weak, certificate=Certificate.none(f'not certified: {error}')), None
        state, solved = solved.dual_state, replace(solved, dual_state=None)
        bound = solved.certificate
        inliers = int(np.count_nonzero(weak_problem.weights > 0))
        apart = rotation_angle_deg(solved.rotation, weak.rotation)
        problem_name = 'eq. (11) with the shape prior' if weak_problem.prior_weight > 0 else 'eq. (11)'
        if bound.certified and apart <= CERTIFIED_ROTATION_DEG:
            reason = (f'certified: the global optimum of {problem_name} on the {inliers} inliers corrected to weak '
                      f'perspective (relative gap {bound.relative_gap:.2g}) is {apart:.2f} deg from this rotation')
            return replace(solved, certificate=replace(bound, reason=reason), solver=self.name,
                           inliers=weak.inliers, weights=weak.weights, inner_solver=weak.inner_solver), state
        zero = np.zeros_like(weak.coefficients)
        reference = weak_problem.objective(weak.rotation, weak_problem.optimal_translation(weak.rotation, zero), zero)
        gap = relative_gap(weak.objective, bound.lower_bound, reference)
        why = (f'the certified optimum of {problem_name} on the corrected inliers is {apart:.1f} deg away'
               if bound.certified else f'{problem_name} on the corrected inliers: {bound.reason}')
        return replace(weak, certificate=replace(bound, certified=False, relative_gap=gap,
                                                 reason=f'not certified: {why}')), state
