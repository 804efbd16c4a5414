"""Object tracks over a camera stream: association, a constant-velocity prediction, the
consistency check against it, and the shape fused over the track. Pure numpy and
scipy, no ROS: the node keeps one :class:`Trackers` (a :class:`Tracker` per category) in its
own process; the solves run elsewhere and come back in frame order.

The cycle per frame (stamps in nanoseconds, as :class:`shape_estimator.detections.Frame`):

1. ``pairs = trackers.associate(stamp_ns, frame.detections)``: a (detection, track) pair per
   detection, in input order (track None for a detection that cannot be tracked: rejected by
   the input adapter, an unknown category, a keypoint count that is not the model's, fewer
   than ``min_keypoints`` visible). Cheap: no solve. Unmatched detections start tentative
   tracks; tracks without a detection count a miss.
2. For each pair with a track: ``track.prediction(stamp_ns)`` is a
   :class:`shape_estimator.perspective.Hypothesis` (None before the track's first estimate)
   to pass to ``CameraShapeSharp.solve(keypoints, weights, hypotheses=[...])``: the solver
   refines it (and its reflection twin) with its own hypotheses and keeps the lowest robust
   cost on the frame's own data, so the prediction wins only where the frame agrees.
3. When the estimate is back: ``update = trackers.update(track, stamp_ns, estimate)``
   (``estimate`` None when the solve failed). ``update.status`` is '' or why the estimate
   disagrees with the track's prediction (for the WARN status); ``update.fused_coefficients``
   is the track's shape to publish with the estimate, and ``update.fused_pose`` the frame's
   pose re-fitted at that shape (:meth:`Tracker.pose_at`: the shape fixes the size, and with
   it the depth, better than one frame does).

Several frames may be in flight: association at frame k + 1 runs before the estimate of
frame k is back; the prediction then extrapolates the last accepted pose over the longer
interval.

Association (:meth:`Tracker.associate`): with ``persistent_ids`` the detection's ``index`` (the
PointCloud2 'detection' field) names its track; otherwise the Hungarian assignment
(scipy.optimize.linear_sum_assignment) of the category's detections to its tracks on the
median image distance between a detection's visible keypoints and the track's predicted
keypoints (the track's shape projected at the predicted pose through the camera: the pinhole
with intrinsics, weak perspective without; before the first estimate, the keypoints of the
track's last detection), one assignment over all tracks in which a tentative track's cost
counts TENTATIVE_COST_FACTOR times (a confirmed track keeps a detection a new track fits about
as well), each pair within the
gate max(gate_px, gate_fraction x the predicted image's bounding-box diagonal), grown by
(prediction horizon) / gate_growth_s of itself (twice that for a track without a pose yet).

Track states (hysteresis): a new track is 'tentative'; it becomes 'confirmed' once it was
matched in ``confirm_hits`` of its last ``confirm_window`` association rounds, and is deleted
if it is still tentative ``confirm_window`` rounds after its creation or misses
``max_misses`` rounds in a row; a confirmed track is deleted after ``max_misses`` consecutive
misses; any track is deleted when a frame comes more than ``max_coast_s`` seconds after its
last detection (frames dropped before association count no miss, but their time does).

Prediction: constant velocity in the object's own frame (constant speed and turn rate: a car
on a straight line or an arc) over the accepted poses of the last ``velocity_window_s`` (at
most ``velocity_poses``): a least-squares line through the logarithms (twists) of the poses
relative to the newest one, T_newest^-1 T_j, evaluated at the new stamp and composed with
the newest pose; with one pose, or poses spanning less than ``velocity_min_span_s``, the
newest pose (a velocity from two poses 33 ms apart, each a few per cent of the distance off,
is off by metres per second: extrapolated over the frames a node has in its solvers it put
the car out of its gate). Without intrinsics (weak perspective, where the
position (t_u / s, t_v / s, 1 / s) is no rigid frame) lines through the positions and the
rotations' logarithms instead.

Consistency (:meth:`Track.consistency`): an estimate whose rotation is more than
``max_rotation_deg`` from the prediction, or whose position is more than
``max_position_fraction`` of the predicted distance from it, is inconsistent. Its pose does
not enter the track's motion and its shape is not fused, unless ``adopt_after`` consecutive
inconsistent estimates agree with each other (then the track re-starts its motion from them:
the object really moved so, or the earlier poses were wrong).

Shape fusion (:attr:`Track.fused_coefficients`, :func:`joint_fusion`): the frames of one
object share one shape c and each has its own pose, so the track's shape comes from the joint
objective over the last ``fusion_window`` fused frames,

    sum_f w_f D_f(pose_f, c) + lambda |c - 1/K|^2,    c on the simplex (c >= 0, sum c = 1),

D_f the sum of frame f's inliers' squared residuals (the pinhole, or weak perspective), with
the forgetting weights w_f = 2^(-age_f / fusion_half_life_s) (a bad frame does not stick
forever). Frames whose estimate is suspect (CameraEstimate.suspect non-empty) or
inconsistent with the track are not fused. The fusion is re-run at most every
``fusion_period_s`` of stream time (the frames in between enter it at the next run; their
updates carry the last fused shape): a shape that never changes needs no re-estimate 30 times
a second, and each costs milliseconds. The node keeps it off its publishing path altogether:
its updates carry the last fused shape (``update(fuse=False)``) and it fuses the tracks that
are due while it is idle (:meth:`Trackers.fuse_next`). It is minimized by Gauss-Newton with the poses
eliminated: each frame enters with the Schur-complement model of its data term in c at its
pose, D_f(c_f + d) ~ D_f(c_f) + 2 g_f^T d + d^T H_f d (CameraEstimate.shape_gradient,
shape_information at the frame's own estimate at first), the sum of the models plus the
prior is minimized over the simplex (:func:`simplex_qp`, an exact active-set method), and
the frames whose model was taken more than RELINEARIZE_TOLERANCE from that minimum are
re-linearized there (:func:`relinearize`: the pose's Gauss-Newton step at that shape, the
model taken anew; at most RELINEARIZE_BUDGET frames per update, the farthest first), until
none is. The model of a frame is local (the pose moves with the shape), so the frames'
own models, summed where they were taken, missed the joint minimum: on 30 car streams
(pass, turn, stop_and_go, seeds 0-9, 20 % outliers) the error of that sum after 5 s was
0.029 m on average against 0.018 m for the joint minimum. To re-linearize a frame the track
keeps the detection's keypoints from the association and weighs the estimate's inliers as
the solver did (1, or their scores: whichever reproduces the estimate's own
shape_information); a frame where neither does keeps its own model.

The published shape is the mean of the posterior exp(-(joint objective) / (2 sigma^2)) on
the simplex (the joint minimum's quadratic model, truncated to the simplex;
:func:`simplex_posterior_mean`, a Gibbs sampler whose chains a track continues from update to
update; ``fused_estimate='mode'``: the minimum itself). The minimum sits on a face of the
simplex wherever the data leave the shape undetermined (one side of a car seen for a
second), where the posterior's mass is not; the mean is the estimate of least expected
squared error under the model (on the 30 streams: 0.025 against 0.029 m after 1 s, 0.017
against 0.018 m after 5 s). The prior is counted once, with the weight the solver's rule
gives (shape_prior sigma^2 / sigma_c^2, :func:`fused_prior_weight`) for the pixel noise
sigma pooled over the fused frames (:func:`pooled_noise_sq`): the frames share one shape, so
its K - 1 unknowns come out of the whole track's redundancy, not each frame's (a frame's own
estimate of sigma is inflated when its shape is weakly determined, and falls back to
noise_bound / 3 when the frame has no redundancy). Without ``shape_prior`` (None) the weight
is the median of the frames' lambda_f.
"""
from __future__ import annotations

import functools
import itertools
from collections import deque
from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.special import ndtr, ndtri
from scipy.spatial.transform import Rotation

from .camera import Intrinsics
from .perspective import (MIN_DEPTH_FRACTION, Hypothesis, ImageModel, coefficient_variance, metric_shape,
                          perspective_residuals, projection_jacobian, refine)
from .problem import ProblemError, validate_basis
from .rotations import exp_so3, rotation_angle_deg

TENTATIVE, CONFIRMED, DELETED = 'tentative', 'confirmed', 'deleted'
# Cost of an assignment that the gate forbids (never chosen over a feasible one).
_INFEASIBLE = 1e12
# The quantile of the keypoint distances that is a track's association cost: the median when
# the track predicts its keypoints from a pose (the prediction has no outliers, the detection's
# are a minority), this lower one before its first estimate, when the track only has its last
# detection's keypoints: both carry outliers, at independent keypoints, so a keypoint is an
# inlier of both with probability (1 - rate)^2, 0.36 at 40 % outliers, and the median was an
# outlier's distance. A new car's frames then started new tracks while its first estimate was
# being solved (the node keeps several frames in the solvers): identity switches at 40 %.
POSED_COST_QUANTILE = 0.5
UNPOSED_COST_QUANTILE = 0.25
# A tentative track's association cost counts this many times a confirmed track's. Before,
# confirmed tracks were assigned first: a car that had just left the image, its track still
# coasting with a gate grown to 620 px, took the detection of a car entering 505 px away on
# the other side, whose own new track was 61 px away (an identity switch, and 83 of the old
# car's frames in the new car's fused shape).
TENTATIVE_COST_FACTOR = 2.0
# simplex_qp's relative ridge.
RIDGE = 1e-10
# joint_fusion: Gauss-Newton rounds at most per fusion, how far (max |c_f - c|) a frame's model
# may be linearized from the fused shape before it is re-linearized, and how many a track
# re-linearizes per update at most (in all its rounds); the posterior mean's Gibbs sampler.
FUSION_ROUNDS = 4
RELINEARIZE_TOLERANCE = 1e-3
RELINEARIZE_BUDGET = 40
POSTERIOR_CHAINS = 128
POSTERIOR_SWEEPS = 8          # from the mode: 3 burn-in sweeps, 5 averaged
POSTERIOR_BURN_IN = 3
POSTERIOR_CONTINUED_SWEEPS = 3   # from the chains of the track's previous fusion: 1 burn-in sweep, 2 averaged
POSTERIOR_CONTINUED_BURN_IN = 1


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`Tracker` (see the module docstring for what each does)."""

    persistent_ids: bool = False      # the detection's index is a persistent object id
    confirm_hits: int = 3             # M: matched in M of the last N rounds -> confirmed
    confirm_window: int = 5           # N
    max_misses: int = 5               # K: consecutive misses that delete a track
    max_coast_s: float = 1.0          # seconds without a detection that delete a track
    min_keypoints: int = 3            # fewer visible keypoints: the detection is not tracked
    gate_px: float = 40.0             # smallest association gate (median keypoint distance, pixels)
    gate_fraction: float = 0.3        # the gate's share of the predicted image's size (bbox diagonal)
    gate_growth_s: float = 0.5        # the gate grows by itself per this much extrapolation
    velocity_window_s: float = 0.5    # poses that enter the constant-velocity fit
    velocity_poses: int = 8
    velocity_min_span_s: float = 0.1  # poses spanning less than this: no velocity (the newest pose)
    max_rotation_deg: float = 30.0    # consistency: rotation from the prediction
    max_position_fraction: float = 0.3  # consistency: position from the prediction / predicted distance
    adopt_after: int = 2              # consecutive, mutually consistent inconsistent estimates adopted
    fusion_window: int = 150          # fused frames kept per track
    fusion_half_life_s: float = 10.0  # forgetting: a frame's weight halves with this age (inf: none)
    shape_prior: float | None = 1.0   # the solver's shape_prior (None: the prior weight is the frames' median)
    fused_estimate: str = 'mean'      # the fused shape: 'mean' of the track's posterior, or its 'mode'
    fusion_period_s: float = 0.2      # the fused shape is re-estimated at most this often (stream time);
                                      # the frames between enter it at the next (0: every frame)

    def validate(self) -> 'TrackerConfig':
        for name in ('confirm_hits', 'confirm_window', 'max_misses', 'min_keypoints', 'velocity_poses',
                     'adopt_after', 'fusion_window'):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and value >= 1):
                raise ProblemError(name, f'must be an integer >= 1, got {value!r}')
        if self.confirm_hits > self.confirm_window:
            raise ProblemError('confirm_hits', f'{self.confirm_hits} hits cannot happen within a window of '
                               f'{self.confirm_window} rounds')
        for name in ('max_coast_s', 'gate_px', 'gate_growth_s', 'velocity_window_s', 'max_rotation_deg',
                     'max_position_fraction',
                     'fusion_half_life_s'):
            value = getattr(self, name)
            if not (value > 0):           # inf allowed
                raise ProblemError(name, f'must be > 0, got {value!r}')
        if self.shape_prior is not None and not (np.isfinite(self.shape_prior) and self.shape_prior >= 0):
            raise ProblemError('shape_prior', f'must be >= 0 or None, got {self.shape_prior!r}')
        if not (np.isfinite(self.gate_fraction) and self.gate_fraction >= 0):
            raise ProblemError('gate_fraction', f'must be >= 0, got {self.gate_fraction!r}')
        if not (np.isfinite(self.velocity_min_span_s) and self.velocity_min_span_s >= 0):
            raise ProblemError('velocity_min_span_s', f'must be >= 0, got {self.velocity_min_span_s!r}')
        if not (np.isfinite(self.fusion_period_s) and self.fusion_period_s >= 0):
            raise ProblemError('fusion_period_s', f'must be >= 0, got {self.fusion_period_s!r}')
        if self.fused_estimate not in ('mean', 'mode'):
            raise ProblemError('fused_estimate', f"must be 'mean' or 'mode', got {self.fused_estimate!r}")
        return self


@dataclass(frozen=True)
class FusionTerm:
    """One frame's data term in the coefficients (see the module docstring); residual_sq:
    the sum of its inliers' squared residuals (pixels^2) and inliers their count, for the
    noise level pooled over the track (NaN and 0 when unknown). With ``keypoints`` (N, 2),
    ``weights`` (N,) (the inliers' weights, 0 elsewhere), ``rotation`` and ``position`` (the
    frame's estimate) the frame's data term itself is known and the fusion re-linearizes it at
    the fused shape (:func:`joint_fusion`); without, its model (information, gradient at
    coefficients) is used as it is."""

    stamp_s: float
    coefficients: np.ndarray      # c_f (sum 1)
    information: np.ndarray       # H_f (K, K)
    gradient: np.ndarray          # g_f (K,)
    prior_weight: float           # lambda_f
    residual_sq: float = float('nan')
    inliers: int = 0
    keypoints: np.ndarray | None = None
    weights: np.ndarray | None = None
    rotation: np.ndarray | None = None
    position: np.ndarray | None = None

    @property
    def has_data(self) -> bool:
        return self.keypoints is not None and self.weights is not None and self.rotation is not None \
            and self.position is not None


@dataclass(frozen=True)
class TrackUpdate:
    """What :meth:`Tracker.update` did with one estimate: ``status`` '' or why the estimate
    disagrees with the track's prediction; ``fused``: its shape entered the fusion;
    ``adopted``: its pose entered the track's motion; ``fused_coefficients``: the track's
    fused shape after it (None before any frame was fused); ``fused_pose``: (rotation,
    position) of the frame re-fitted at that shape (:meth:`Tracker.pose_at`; None without
    intrinsics, a fused shape or the frame's data)."""

    track_id: int
    state: str
    status: str
    fused: bool
    adopted: bool
    fused_coefficients: np.ndarray | None
    fused_pose: tuple | None = None


def _skew(vector) -> np.ndarray:
    x, y, z = vector
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def se3_exp(twist) -> tuple[np.ndarray, np.ndarray]:
    """(R, p) = exp of the twist (phi, rho) (6,): R = exp([phi]_x), p = V(phi) rho."""
    phi, rho = np.asarray(twist[:3], dtype=float), np.asarray(twist[3:], dtype=float)
    theta = float(np.linalg.norm(phi))
    skew = _skew(phi)
    if theta < 1e-8:
        return exp_so3(phi), rho + 0.5 * skew @ rho
    V = (np.eye(3) + (1 - np.cos(theta)) / theta ** 2 * skew + (theta - np.sin(theta)) / theta ** 3 * skew @ skew)
    return exp_so3(phi), V @ rho


def se3_log(rotation, position) -> np.ndarray:
    """The twist (phi, rho) (6,) with se3_exp(twist) = (rotation, position)."""
    phi = Rotation.from_matrix(np.asarray(rotation)).as_rotvec()
    theta = float(np.linalg.norm(phi))
    skew = _skew(phi)
    if theta < 1e-8:
        inverse = np.eye(3) - 0.5 * skew + skew @ skew / 12.0
    else:
        inverse = (np.eye(3) - 0.5 * skew
                   + (1 - theta * np.sin(theta) / (2 * (1 - np.cos(theta)))) / theta ** 2 * skew @ skew)
    return np.concatenate([phi, inverse @ np.asarray(position, dtype=float)])


def se3_log_many(rotations, positions) -> np.ndarray:
    """se3_log of each (rotation, position) of (n, 3, 3) and (n, 3) arrays: (n, 6)."""
    phi = Rotation.from_matrix(np.asarray(rotations)).as_rotvec()
    theta = np.linalg.norm(phi, axis=1)
    skew = np.zeros((len(phi), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    skew = skew - np.transpose(skew, (0, 2, 1))
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    coefficient = np.where(small, 1.0 / 12.0,
                           (1 - safe * np.sin(safe) / (2 * (1 - np.cos(safe)))) / safe ** 2)
    squared = skew @ skew
    inverse = np.eye(3) - 0.5 * skew + coefficient[:, None, None] * squared
    return np.hstack([phi, np.einsum('nij,nj->ni', inverse, np.asarray(positions, dtype=float))])


def _seconds(stamp_ns) -> float:
    return float(stamp_ns) * 1e-9


def simplex_qp(quadratic, linear, start=None, max_iterations: int = 200) -> np.ndarray:
    """argmin of c^T Q c + 2 b^T c over the simplex {c >= 0, sum c = 1} (Q symmetric positive
    semidefinite; RIDGE times its mean diagonal is added, so that a direction of no curvature
    ends at the first bound it meets), by the primal active-set method: the
    equality-constrained minimum on the free coefficients (the KKT system), a step to the first
    coefficient that would turn negative (which is then fixed at 0), and the most negative
    multiplier of a fixed coefficient freed, until the KKT conditions hold. Exact up to
    round-off; ``start``: a feasible point to begin from (default the centre)."""
    Q = np.asarray(quadratic, dtype=float)
    b = np.asarray(linear, dtype=float)
    K = len(b)
    if K == 1:
        return np.ones(1)
    scale = max(float(np.trace(Q)) / K, float(np.max(np.abs(b))), 1e-300)
    Q = 0.5 * (Q + Q.T) / scale
    Q = Q + RIDGE * np.eye(K)          # positive definite: an unbounded face ends at its first bound
    b = b / scale
    if start is None:
        c = np.full(K, 1.0 / K)
    else:
        c = np.clip(np.asarray(start, dtype=float), 0.0, None)
        c = c / c.sum() if c.sum() > 0 else np.full(K, 1.0 / K)
    free = c > 0
    tolerance = 1e-12
    for _ in range(max_iterations):
        index = np.flatnonzero(free)
        n = len(index)
        system = np.zeros((n + 1, n + 1))
        system[:n, :n] = 2.0 * Q[np.ix_(index, index)]
        system[:n, n] = -1.0
        system[n, :n] = 1.0
        rhs = np.concatenate([-2.0 * b[index], [1.0]])
        try:
            solution = np.linalg.solve(system, rhs)
        except np.linalg.LinAlgError:
            solution = np.linalg.lstsq(system, rhs, rcond=None)[0]
        target, multiplier = solution[:n], solution[n]
        if np.all(target >= -tolerance):
            c = np.zeros(K)
            c[index] = np.clip(target, 0.0, None)
            c /= c.sum()
            if n == K:
                return c
            slack = 2.0 * (Q @ c + b) - multiplier            # >= 0 on the fixed coefficients at the optimum
            fixed = np.flatnonzero(~free)
            worst = fixed[np.argmin(slack[fixed])]
            if slack[worst] >= -1e-10 * max(1.0, abs(multiplier)):
                return c
            free[worst] = True
            continue
        current = c[index]
        shrinking = target < current
        blocked = shrinking & (target < 0)
        ratios = current[blocked] / (current[blocked] - target[blocked])
        step = float(np.min(ratios))
        c[index] = current + step * (target - current)
        c[index[np.argmin(np.where(blocked, np.abs(c[index]), np.inf))]] = 0.0
        c = np.clip(c, 0.0, None)
        free = c > tolerance
        c[~free] = 0.0
        c /= c.sum()
    return c


def pooled_noise_sq(terms, num_shapes: int) -> float:
    """The pixel noise variance sigma^2 pooled over the frames, sum_f residual_sq_f /
    (sum_f (2 n_f - 6) - (K - 1)) (each frame's pose and the one shape of the track); NaN when
    a frame does not say (no residuals) or there is no redundancy."""
    terms = list(terms)
    if not terms or any(not (np.isfinite(term.residual_sq) and term.inliers > 0) for term in terms):
        return float('nan')
    redundancy = sum(2 * term.inliers - 6 for term in terms) - (num_shapes - 1)
    if redundancy <= 0:
        return float('nan')
    return float(sum(term.residual_sq for term in terms) / redundancy)


def fused_prior_weight(terms, num_shapes: int, shape_prior: float | None = None) -> float:
    """The weight lambda of the prior, counted once over the frames: with ``shape_prior``
    (the solver's), shape_prior sigma^2 / sigma_c^2 for the pixel noise sigma pooled over the
    frames (:func:`pooled_noise_sq`); the median of the frames' lambda_f when the frames do not
    say (no residuals, no redundancy) or without shape_prior."""
    terms = list(terms)
    median = float(np.median([term.prior_weight for term in terms]))
    if shape_prior is None:
        return median
    noise_sq = pooled_noise_sq(terms, num_shapes)
    if not np.isfinite(noise_sq):
        return median
    return float(shape_prior) * noise_sq / coefficient_variance(num_shapes)


def _forgetting(terms, half_life_s: float) -> np.ndarray:
    stamps = np.array([term.stamp_s for term in terms])
    if not np.isfinite(half_life_s):
        return np.ones(len(terms))
    return 0.5 ** ((stamps.max() - stamps) / half_life_s)


def _frames_model(rotations, positions, coefficients, basis, keypoints, weights, image: ImageModel,
                  with_model: bool = True):
    """For F frames at once (rotations (F, 3, 3), positions (F, 3), one shape c, keypoints
    (F, M, 2), weights (F, M) and ``basis`` (F, M, K, 3): each frame's M points, see
    :func:`_gathered`): each frame's data term D_f = sum_i w_fi |r_fi|^2 (inf when a
    used point is at or behind the camera plane) and, with_model, its Gauss-Newton blocks
    J^T W J (F, 6 + K, 6 + K) and J^T W r (F, 6 + K) in (omega, p, c), the Jacobian
    perspective.projection_jacobian's (R <- exp([omega]_x) R)."""
    fx, fy = image.intrinsics.fx, image.intrinsics.fy
    shape = np.einsum('k,fmkj->fmj', coefficients, basis)                    # (F, M, 3)
    RS = shape @ np.transpose(rotations, (0, 2, 1))                           # (F, M, 3)
    X = RS + positions[:, None, :]
    depth = np.broadcast_to(positions[:, 2:3], X.shape[:2]) if image.weak else X[:, :, 2]
    used = weights > 0
    mean_depth = np.sum(np.abs(depth) * used, axis=1) / np.maximum(np.count_nonzero(used, axis=1), 1)
    invalid = np.any(used & (depth <= MIN_DEPTH_FRACTION * np.maximum(mean_depth, 1e-12)[:, None]), axis=1)
    safe = np.where(used, depth, 1.0)
    safe = np.where(np.abs(safe) < 1e-300, 1e-300, safe)
    inv_z = 1.0 / safe
    u = fx * X[:, :, 0] * inv_z + image.intrinsics.cx
    v = fy * X[:, :, 1] * inv_z + image.intrinsics.cy
    residuals = np.where(used[:, :, None], np.stack([u, v], axis=2) - keypoints, 0.0)   # (F, N, 2)
    objective = np.sum(weights * np.sum(residuals * residuals, axis=2), axis=1)
    objective[invalid] = np.inf
    if not with_model:
        return objective, None, None
    F, N = weights.shape
    RB = basis @ np.transpose(rotations, (0, 2, 1))[:, None]                  # (F, M, K, 3)
    jacobian = projection_jacobian(RS, X, inv_z, RB, image)                   # (F, M, 2, 6 + K)
    root = np.sqrt(weights)[:, :, None, None]
    weighted = (jacobian * root).reshape(F, 2 * N, -1)
    gram = np.transpose(weighted, (0, 2, 1)) @ weighted
    gradient = (np.transpose(weighted, (0, 2, 1)) @ (residuals * root[..., 0]).reshape(F, 2 * N, 1))[..., 0]
    return objective, gram, gradient


def _gathered(basis, keypoints, weights):
    """The used points of F frames (keypoints (F, N, 2), weights (F, N)), padded to the most
    any frame uses (weight 0): (keypoints (F, M, 2), weights (F, M), basis (F, M, K, 3))."""
    keypoints, weights = np.asarray(keypoints, dtype=float), np.asarray(weights, dtype=float)
    used = weights > 0
    M = max(int(np.max(np.count_nonzero(used, axis=1))), 1)
    order = np.argsort(~used, axis=1, kind='stable')[:, :M]                  # used points first
    rows = np.arange(len(weights))[:, None]
    gathered_weights = np.where(used[rows, order], weights[rows, order], 0.0)
    gathered_basis = np.transpose(basis, (1, 0, 2))[order]                    # (F, M, K, 3)
    return keypoints[rows, order], gathered_weights, gathered_basis


def _pose_solve(Hpp, rhs):
    """Hpp^-1 rhs per frame, on the diagonally scaled system (the pose's units differ: radians,
    and under weak perspective positions of very different sizes) with a relative ridge of
    1e-12."""
    d = np.sqrt(np.maximum(np.einsum('fii->fi', Hpp), 1e-300))              # (F, 6)
    scaled = Hpp / (d[:, :, None] * d[:, None, :]) + 1e-12 * np.eye(6)
    return np.linalg.solve(scaled, rhs / d[:, :, None]) / d[:, :, None]


def _schur(gram, gradient):
    """The blocks' model in c with the pose eliminated: H = H_cc - H_cp H_pp^-1 H_pc,
    g = g_c - H_cp H_pp^-1 g_p, and the pose step's parts (H_pp^-1 H_pc, H_pp^-1 g_p)."""
    Hpc = gram[:, :6, 6:]
    solved = _pose_solve(gram[:, :6, :6], np.concatenate([Hpc, gradient[:, :6, None]], axis=2))
    coupling, pose_gradient = solved[:, :, :-1], solved[:, :, -1]
    information = gram[:, 6:, 6:] - np.einsum('fpi,fpj->fij', Hpc, coupling)
    shape_gradient = gradient[:, 6:] - np.einsum('fpi,fp->fi', Hpc, pose_gradient)
    return 0.5 * (information + np.transpose(information, (0, 2, 1))), shape_gradient, coupling, pose_gradient


@dataclass(frozen=True)
class FusionResult:
    """What :func:`joint_fusion` found: ``coefficients`` the published fused shape (the
    posterior mean, or the mode with estimator 'mode'); ``mode`` the joint minimum;
    ``quadratic``, ``linear``: the model c^T Q c + 2 b^T c of the joint objective at the mode;
    ``noise_sq`` the pooled pixel noise variance (NaN: unknown); ``terms``: the terms with the
    models they were re-linearized to (same order); ``chains``: the posterior sampler's final
    states (chains, K), None when the mode is published; ``relinearized``: how many frame
    models were re-linearized."""

    coefficients: np.ndarray
    mode: np.ndarray
    quadratic: np.ndarray
    linear: np.ndarray
    noise_sq: float
    terms: list
    chains: np.ndarray | None = None
    relinearized: int = 0


def _term_models(terms) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The terms' models stacked: information H_f (F, K, K), the shapes c_f they were taken at
    (F, K), and their linear parts g_f - H_f c_f (F, K)."""
    information = np.array([term.information for term in terms])
    at = np.array([term.coefficients for term in terms])
    return information, at, np.array([term.gradient for term in terms]) - np.einsum('fij,fj->fi', information, at)


def _models_sum(information, linearized, forgetting, prior, mean):
    """The joint objective's model c^T Q c + 2 b^T c: the frames' models (stacked, see
    :func:`_term_models`) weighed by their forgetting, and the prior toward ``mean``."""
    quadratic = prior * np.eye(len(mean)) + np.tensordot(forgetting, information, axes=1)
    return quadratic, -prior * mean + forgetting @ linearized


def relinearize(terms, coefficients, basis, image: ImageModel) -> list:
    """The terms (with data) re-linearized at ``coefficients``: each frame's pose moved by the
    Gauss-Newton step of its data term at that shape (kept where the step does not lower the
    frame's cost), its Schur-complement model (information, gradient) taken there and its
    residual_sq the frame's data term there (so that the noise level pooled over the track,
    whose redundancy counts one shape, is that of the residuals of one shape)."""
    terms = list(terms)
    if not terms:
        return []
    c = np.asarray(coefficients, dtype=float)
    keypoints, weights, frame_basis = _gathered(basis, [t.keypoints for t in terms], [t.weights for t in terms])
    rotations = np.array([t.rotation for t in terms], dtype=float)
    positions = np.array([t.position for t in terms], dtype=float)
    objective, gram, gradient = _frames_model(rotations, positions, c, frame_basis, keypoints, weights, image)
    step = -_pose_solve(gram[:, :6, :6], gradient[:, :6, None])[..., 0]   # the pose at this shape
    moved_rotations = Rotation.from_rotvec(step[:, :3]).as_matrix() @ rotations
    moved_positions = positions + step[:, 3:]
    moved = _frames_model(moved_rotations, moved_positions, c, frame_basis, keypoints, weights, image)
    better = moved[0] <= objective
    objective = np.where(better, moved[0], objective)
    rotations = np.where(better[:, None, None], moved_rotations, rotations)
    positions = np.where(better[:, None], moved_positions, positions)
    gram = np.where(better[:, None, None], moved[1], gram)
    gradient = np.where(better[:, None], moved[2], gradient)
    information, shape_gradient = _schur(gram, gradient)[:2]
    out = []
    for i, term in enumerate(terms):
        if not (np.all(np.isfinite(information[i])) and np.all(np.isfinite(shape_gradient[i]))):
            out.append(term)
            continue
        out.append(replace(term, coefficients=c.copy(), information=information[i], gradient=shape_gradient[i],
                           rotation=rotations[i], position=positions[i],
                           residual_sq=float(objective[i]) if np.isfinite(objective[i]) else term.residual_sq))
    return out


def joint_fusion(terms, basis, image: ImageModel | None = None, half_life_s: float = np.inf, start=None,
                 shape_prior: float | None = None, estimator: str = 'mean', rounds: int = FUSION_ROUNDS,
                 budget: int | None = None, tolerance: float = RELINEARIZE_TOLERANCE, seed: int = 0,
                 chains=None) -> FusionResult | None:
    """The track's shape from its frames (see the module docstring), None without terms.

    The joint objective sum_f w_f D_f(pose_f, c) + lambda |c - 1/K|^2 over the frames' poses
    and the one shape c on the simplex, by Gauss-Newton with the poses eliminated: the simplex
    QP of the sum of the terms' models (each frame's Schur complement at its pose and the shape
    it was linearized at), then the terms with data whose shape is more than ``tolerance`` from
    the QP's (largest first, at most ``budget`` in all; None: no limit) re-linearized there
    (:func:`relinearize`), for up to ``rounds`` rounds or until none is. A term without data
    keeps its model. ``start``: where the QP starts. Then, with estimator 'mean', the mean of
    the posterior exp(-(model at the mode) / (2 sigma^2)) on the simplex
    (:func:`simplex_posterior_mean`, sigma^2 pooled over the frames), its chains continued from
    ``chains`` (a previous result's, e.g. before the newest frame: fewer sweeps) or started at
    the mode."""
    terms = list(terms)
    if not terms:
        return None
    if estimator not in ('mean', 'mode'):
        raise ProblemError('estimator', f"must be 'mean' or 'mode', got {estimator!r}")
    basis = np.asarray(basis, dtype=float)
    K = basis.shape[0]
    image = image or ImageModel.weak_perspective()
    mean = np.full(K, 1.0 / K)
    prior = fused_prior_weight(terms, K, shape_prior)
    forgetting = _forgetting(terms, half_life_s)
    information, at, linearized = _term_models(terms)
    has_data = np.array([term.has_data for term in terms])
    quadratic, linear = _models_sum(information, linearized, forgetting, prior, mean)
    c = simplex_qp(quadratic, linear, start=start)
    count = 0
    left = len(terms) if budget is None else int(budget)
    for _ in range(rounds):
        distance = np.where(has_data, np.max(np.abs(at - c), axis=1), 0.0)
        stale = np.flatnonzero(distance > tolerance)
        if stale.size == 0 or left <= 0:
            break
        stale = stale[np.argsort(-distance[stale], kind='stable')][:left]
        for i, term in zip(stale, relinearize([terms[i] for i in stale], c, basis, image)):
            terms[i] = term
            information[i], at[i] = term.information, term.coefficients
            linearized[i] = term.gradient - term.information @ term.coefficients
        count += len(stale)
        left -= len(stale)
        quadratic, linear = _models_sum(information, linearized, forgetting, prior, mean)
        c = simplex_qp(quadratic, linear, start=c)
    mode = c
    noise_sq = pooled_noise_sq(terms, K)
    if shape_prior is not None and shape_prior > 0 and prior > 0:
        noise_sq = prior * coefficient_variance(K) / float(shape_prior)
    coefficients, states = mode, None
    if estimator == 'mean' and np.isfinite(noise_sq) and noise_sq > 0:
        if chains is not None and np.shape(chains) == (POSTERIOR_CHAINS, K):
            coefficients, states = simplex_posterior_mean(
                quadratic, linear, noise_sq, chains, sweeps=POSTERIOR_CONTINUED_SWEEPS,
                burn_in=POSTERIOR_CONTINUED_BURN_IN, seed=seed, return_chains=True)
        else:
            coefficients, states = simplex_posterior_mean(quadratic, linear, noise_sq, mode, seed=seed,
                                                          return_chains=True)
    return FusionResult(coefficients, mode, quadratic, linear, float(noise_sq), terms, states, count)


def _truncated_normal(rng, low, high):
    """A draw of N(0, 1) truncated to [low, high] per entry (low <= high) and that truncated
    normal's mean (inverse CDF on the side of the interval nearer the mean, so that tails are
    exact; an interval without mass in double precision gives its end nearer the mean)."""
    flip = low > 0
    a = np.where(flip, -high, low)                   # a <= 0
    b = np.where(flip, -low, high)
    lower, upper = ndtr(a), ndtr(b)
    mass = upper - lower
    u = lower + rng.random(len(a)) * mass
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        draw = ndtri(np.maximum(u, 1e-300))
        mean = (np.exp(-0.5 * a * a) - np.exp(-0.5 * np.minimum(b * b, 1e4))) / (np.sqrt(2 * np.pi) * mass)
    ok = mass > 0
    draw = np.where(ok, np.minimum(np.maximum(draw, a), b), b)
    mean = np.where(ok & np.isfinite(mean), np.minimum(np.maximum(mean, a), b), b)
    return np.where(flip, -draw, draw), np.where(flip, -mean, mean)


def simplex_posterior_mean(quadratic, linear, noise_sq: float, start, chains: int = POSTERIOR_CHAINS,
                           sweeps: int = POSTERIOR_SWEEPS, burn_in: int = POSTERIOR_BURN_IN,
                           seed: int = 0, return_chains: bool = False):
    """The mean of the density exp(-(c^T Q c + 2 b^T c) / (2 noise_sq)) on the simplex
    {c >= 0, sum c = 1} (Q positive definite on sum c = 0; ``start`` a point of the simplex,
    e.g. the mode), by Gibbs sampling in the coordinates that whiten it on sum c = 0 (each
    conditional a truncated normal on the interval c >= 0 leaves): ``chains`` chains from
    ``start`` (a point, or (chains, K) points of the simplex: one per chain), averaged after
    ``burn_in`` sweeps (Rao-Blackwellized: the conditionals' means, not the draws, are
    averaged). Deterministic for a seed. ``start`` (the mode) if Q is not positive
    definite there. With return_chains, (mean, the chains' final states (chains, K))."""
    Q = 0.5 * (np.asarray(quadratic, dtype=float) + np.asarray(quadratic, dtype=float).T)
    b = np.asarray(linear, dtype=float)
    K = len(b)
    start = np.asarray(start, dtype=float)
    if K == 1 or sweeps <= burn_in:
        point = np.ones(1) if K == 1 else (start if start.ndim == 1 else start.mean(axis=0)).copy()
        return (point, None) if return_chains else point
    U = sum_zero_basis(K)
    centre = np.full(K, 1.0 / K)
    A = U.T @ Q @ U / noise_sq
    a = U.T @ (Q @ centre + b) / noise_sq
    try:
        L = np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        point = start if start.ndim == 1 else start.mean(axis=0)
        return (point.copy(), None) if return_chains else point.copy()
    mu = -L.T @ np.linalg.solve(A, a)                  # the whitened mean (gibbs_simplex_sweeps' x ~ N(mu, I))
    rng = np.random.default_rng(seed)
    points = np.broadcast_to(start, (chains, K)) if start.ndim == 1 else start
    chain_means, c = gibbs_simplex_sweeps(points, mu, U, L, rng, sweeps, burn_in)
    mean = np.clip(chain_means.mean(axis=0), 0.0, None)
    mean = mean / mean.sum()
    return (mean, np.clip(c, 0.0, None)) if return_chains else mean


def gibbs_simplex_sweeps(points, mu, U, L, rng, sweeps: int, burn_in: int) -> tuple[np.ndarray, np.ndarray]:
    """The Gibbs sampler of :func:`simplex_posterior_mean` for many chains at once, one row
    each: the density of x ~ N(mu, I) (``mu`` (K-1,), or (chains, K-1): a problem per chain)
    truncated to c = 1/K + U L^-T x >= 0 (``U`` sum_zero_basis(K), ``L`` the Cholesky factor
    of the precision in U's coordinates), each conditional a truncated normal on the interval
    c >= 0 leaves, from ``points`` (chains, K) on the simplex. Returns (each chain's mean of c
    over the sweeps after ``burn_in``, Rao-Blackwellized: the conditionals' means, not the
    draws, are averaged (chains, K); the chains' final states (chains, K))."""
    K = U.shape[0]
    centre = np.full(K, 1.0 / K)
    mapping = U @ np.linalg.inv(L).T                   # c = centre + mapping @ x
    chains = len(points)
    mu = np.broadcast_to(mu, (chains, K - 1))
    x = (points - centre) @ U @ L                       # the whitened coordinates: L^T U^T (c - centre)
    c = centre + x @ mapping.T                          # (chains, K)
    total = np.zeros((chains, K - 1))
    # per direction j: rest + mapping[:, j] t >= 0 bounds t below where mapping[k, j] > 0, above where < 0
    bounds = []
    for j in range(K - 1):
        column = mapping[:, j]
        up, down = np.flatnonzero(column > 1e-15), np.flatnonzero(column < -1e-15)
        bounds.append((column, up, -1.0 / column[up], down, -1.0 / column[down]))
    infinite = np.full(chains, np.inf)
    for sweep in range(sweeps):
        for j, (column, up, up_scale, down, down_scale) in enumerate(bounds):
            rest = c - x[:, j, None] * column              # c with x_j = 0
            low = (rest[:, up] * up_scale).max(axis=1) if up.size else -infinite
            high = (rest[:, down] * down_scale).min(axis=1) if down.size else infinite
            high = np.maximum(high, low)
            draw, conditional = _truncated_normal(rng, low - mu[:, j], high - mu[:, j])
            x[:, j] = np.minimum(np.maximum(mu[:, j] + draw, low), high)
            c = rest + x[:, j, None] * column
            if sweep >= burn_in:
                total[:, j] += mu[:, j] + conditional
    return centre + (total / max(sweeps - burn_in, 1)) @ mapping.T, c


@functools.lru_cache(maxsize=16)
def sum_zero_basis(count: int) -> np.ndarray:
    """An orthonormal basis (count x count - 1) of {x : sum x = 0}."""
    basis, _ = np.linalg.qr(np.eye(count)[:, :-1] - 1.0 / count)
    return basis


def fuse_shape(terms, num_shapes: int, half_life_s: float = np.inf, start=None,
               shape_prior: float | None = None, basis=None, image: ImageModel | None = None,
               estimator: str = 'mode') -> np.ndarray | None:
    """The fused coefficients of FusionTerms, None without terms. With ``basis``:
    :func:`joint_fusion`'s coefficients (the terms with data re-linearized). Without: the
    terms' models as they are plus the prior once (its weight from :func:`fused_prior_weight`),
    their minimum on the simplex (estimator 'mode', the QP) or their posterior mean there
    ('mean')."""
    terms = list(terms)
    if not terms:
        return None
    if basis is not None:
        return joint_fusion(terms, basis, image, half_life_s, start, shape_prior, estimator=estimator).coefficients
    prior = fused_prior_weight(terms, num_shapes, shape_prior)
    mean = np.full(num_shapes, 1.0 / num_shapes)
    information, _, linearized = _term_models(terms)
    quadratic, linear = _models_sum(information, linearized, _forgetting(terms, half_life_s), prior, mean)
    c = simplex_qp(quadratic, linear, start=start)
    if estimator == 'mean':
        noise_sq = pooled_noise_sq(terms, num_shapes)
        if shape_prior is not None and shape_prior > 0 and prior > 0:
            noise_sq = prior * coefficient_variance(num_shapes) / float(shape_prior)
        if np.isfinite(noise_sq) and noise_sq > 0:
            return simplex_posterior_mean(quadratic, linear, noise_sq, c)
    return c


class Track:
    """One tracked object (see the module docstring). Read its fields; the Tracker changes them."""

    def __init__(self, track_id: int, tracker: 'Tracker', stamp_ns, detection, key=None):
        config = tracker.config
        self.track_id = int(track_id)
        self.category = tracker.category
        self.key = key                                   # the persistent id, with persistent_ids
        self.state = TENTATIVE
        self.created_ns = stamp_ns
        self.rounds = 0                                  # association rounds since creation
        self.hits = deque([True], maxlen=config.confirm_window)
        self.misses = 0
        self.last_seen_ns = stamp_ns
        self.last_keypoints = np.asarray(detection.keypoints, dtype=float)
        self.last_visible = detection.visible.copy()
        self.poses = deque(maxlen=config.velocity_poses)  # (stamp_s, rotation, position), accepted
        self.pending = []                                # consecutive inconsistent (stamp_s, rotation, position)
        self.coefficients = None                         # the last accepted estimate's
        self.terms = deque(maxlen=config.fusion_window)
        self._frames = {stamp_ns: self.last_keypoints}   # stamp -> keypoints, until its estimate is back
        self.updates = 0
        self.estimates = 0
        self.restart_fusion()                            # no fused shape yet
        self._motion_cache = None
        self._tracker = tracker

    def __repr__(self) -> str:
        return (f'Track({self.track_id}, {self.category}, {self.state}, {len(self.poses)} poses, '
                f'{len(self.terms)} fused)')

    @property
    def confirmed(self) -> bool:
        return self.state == CONFIRMED

    def _remember(self, stamp_ns, detection, keep: int = 64) -> None:
        """The keypoints of the detection associated at ``stamp_ns``, for the fusion once its
        estimate is back (the ``keep`` newest frames in flight at most)."""
        self._frames[stamp_ns] = np.asarray(detection.keypoints, dtype=float)
        while len(self._frames) > keep:
            del self._frames[next(iter(self._frames))]

    @property
    def alive(self) -> bool:
        return self.state != DELETED

    @property
    def pose_stamp_s(self) -> float | None:
        return self.poses[-1][0] if self.poses else None

    @property
    def rotation(self) -> np.ndarray | None:
        return self.poses[-1][1] if self.poses else None

    @property
    def position(self) -> np.ndarray | None:
        return self.poses[-1][2] if self.poses else None

    def restart_fusion(self) -> None:
        """Forget the fused frames and the fused shape (the shape starts anew from the next frames)."""
        self.terms.clear()
        self._fused = self._fused_mode = self._fused_chains = None   # the last fusion's shape, mode, chains
        self.fusion = None                               # the last FusionResult (Track.fuse computes it)
        self._fused_valid = False
        self._fused_at_s = None                          # the newest fused frame's stamp at the last fusion

    @property
    def fusion_lag_s(self) -> float:
        """How far (stream time) the newest fused frame is ahead of the last fusion: 0 when the
        fused shape is up to date, inf when frames wait and none was fused yet."""
        if self._fused_valid or not self.terms:
            return 0.0
        if self._fused is None or self._fused_at_s is None:
            return np.inf
        return max(self.terms[-1].stamp_s - self._fused_at_s, 0.0)

    @property
    def fusion_due(self) -> bool:
        """Whether :attr:`fused_coefficients` would re-estimate the shape now: frames entered
        since the last fusion, and ``fusion_period_s`` of their stamps passed since it (or none
        was fused yet)."""
        return not self._fused_valid and self.fusion_lag_s >= self._tracker.config.fusion_period_s - 1e-6

    @property
    def last_fused(self) -> np.ndarray | None:
        """The shape of the last fusion as it is, without re-estimating it (None before one)."""
        return None if self._fused is None else self._fused.copy()

    def fuse(self) -> bool:
        """Re-estimate the fused shape if it is due (:attr:`fusion_due`; about 10-20 ms of CPU
        for a full window); True when it was."""
        if not self.fusion_due:
            return False
        config = self._tracker.config
        result = joint_fusion(self.terms, self._tracker.basis, self._tracker.image, config.fusion_half_life_s,
                              start=self._fused_mode, shape_prior=config.shape_prior,
                              estimator=config.fused_estimate, budget=RELINEARIZE_BUDGET,
                              chains=self._fused_chains)
        if result is not None:
            self._fused, self._fused_mode, self._fused_chains = result.coefficients, result.mode, result.chains
            self.terms = deque(result.terms, maxlen=self.terms.maxlen)
            self.fusion = result
            self._fused_at_s = self.terms[-1].stamp_s if self.terms else None
        self._fused_valid = True
        return True

    @property
    def fused_coefficients(self) -> np.ndarray | None:
        """The shape fused over the track's frames (None before one was fused), re-estimated
        first when due (:meth:`fuse`: at most every ``fusion_period_s`` of the frames' stamps);
        in between, the last fused shape. A caller with a deadline (the node) takes updates
        without it (``Tracker.update(fuse=False)``) and fuses when idle
        (:meth:`Trackers.fuse_next`)."""
        self.fuse()
        return self.last_fused

    @property
    def shape_coefficients(self) -> np.ndarray | None:
        """The best shape the track has: the last fused (not re-estimated here: predictions stay
        cheap), else the last accepted estimate's."""
        fused = self.last_fused
        return fused if fused is not None else self.coefficients

    # ------------------------------------------------------------------ prediction
    def predicted_pose(self, stamp_ns) -> tuple[np.ndarray, np.ndarray] | None:
        """(rotation, position) at ``stamp_ns`` by constant velocity, None before the first estimate."""
        if not self.poses:
            return None
        newest_s, newest_rotation, newest_position = self.poses[-1]
        fit = self._motion()
        if fit is None:
            return newest_rotation.copy(), newest_position.copy()
        twist = fit[0] + (_seconds(stamp_ns) - newest_s) * fit[1]
        if self._tracker.image.weak:
            return newest_rotation @ exp_so3(twist[:3]), twist[3:]
        rotation, offset = se3_exp(twist)
        return newest_rotation @ rotation, newest_position + newest_rotation @ offset

    def _motion(self):
        """The least-squares line (intercept, slope) (2, 6) through the window's poses relative
        to the newest (see the module docstring), None with fewer than two; cached until the
        poses change."""
        key = (len(self.poses), self.poses[-1][0], id(self.poses[-1][1]))
        if self._motion_cache is not None and self._motion_cache[0] == key:
            return self._motion_cache[1]
        newest_s, newest_rotation, newest_position = self.poses[-1]
        window = [pose for pose in self.poses if newest_s - pose[0] <= self._tracker.config.velocity_window_s]
        fit = None
        if len(window) >= 2 and newest_s - window[0][0] >= self._tracker.config.velocity_min_span_s - 1e-9:
            times = np.array([pose[0] - newest_s for pose in window])
            design = np.column_stack([np.ones(len(times)), times])
            relative = np.einsum('ji,njk->nik', newest_rotation, np.array([pose[1] for pose in window]))
            offsets = (np.array([pose[2] for pose in window]) - newest_position) @ newest_rotation
            if self._tracker.image.weak:
                # Weak perspective: (t_u / s, t_v / s, 1 / s) is no rigid frame; lines through the
                # positions and the rotations' logarithms (model frame).
                logs = np.hstack([Rotation.from_matrix(relative).as_rotvec(),
                                  np.array([pose[2] for pose in window])])
            else:
                # The pose relative to the newest, in the object's frame: constant body velocity
                # (speed and turn rate: a car on a line or an arc) makes its logarithm linear in t.
                logs = se3_log_many(relative, offsets)
            fit = np.linalg.lstsq(design, logs, rcond=None)[0]
        self._motion_cache = (key, fit)
        return fit

    def prediction(self, stamp_ns) -> Hypothesis | None:
        """The solver's extra start at ``stamp_ns``: the predicted pose with the track's shape."""
        pose = self.predicted_pose(stamp_ns)
        if pose is None:
            return None
        return Hypothesis(f'track {self.track_id} prediction', pose[0], pose[1], self.shape_coefficients)

    def predicted_keypoints(self, stamp_ns) -> np.ndarray:
        """(N, 2) pixels where the track expects its keypoints at ``stamp_ns`` (NaN behind the
        camera): its shape at the predicted pose through the camera; before the first
        estimate, the keypoints of its last detection (NaN where not visible)."""
        pose = self.predicted_pose(stamp_ns)
        if pose is None:
            return np.where(self.last_visible[:, None], self.last_keypoints, np.nan)
        shape = metric_shape(self._tracker.basis, self.shape_coefficients)
        pixels = perspective_residuals(pose[0], pose[1], shape, np.zeros((len(shape), 2)), self._tracker.image)
        pixels[~np.all(np.isfinite(pixels), axis=1)] = np.nan
        return pixels

    def consistency(self, stamp_ns, estimate) -> str:
        """'' when ``estimate`` (rotation, position) agrees with the prediction at ``stamp_ns``
        (or there is none), else why not."""
        pose = self.predicted_pose(stamp_ns)
        if pose is None:
            return ''
        config = self._tracker.config
        angle = rotation_angle_deg(estimate.rotation, pose[0])
        if angle > config.max_rotation_deg:
            return f'rotation {angle:.0f} deg from the prediction of track {self.track_id}'
        distance = float(np.linalg.norm(np.asarray(estimate.position) - pose[1]))
        reference = float(np.linalg.norm(pose[1]))
        if distance > config.max_position_fraction * reference:
            return (f'position {distance:.3g} from the prediction of track {self.track_id} '
                    f'({100 * distance / reference:.0f} % of its distance)')
        return ''


class Tracker:
    """The tracks of one category (see the module docstring).

    ``basis`` (K, N, 3) or a BasisModel: the category's model; ``intrinsics``: the camera
    (None: weak perspective, the convention of CameraShapeSharp without intrinsics: positions
    (t_u / s, t_v / s, 1 / s)); ``ids``: an iterator of track ids (shared between the
    categories' trackers so that ids are unique)."""

    def __init__(self, category: str, basis, intrinsics: Intrinsics | None = None,
                 config: TrackerConfig | None = None, ids=None):
        self.category = str(category)
        self.basis = validate_basis(getattr(basis, 'shapes', basis))
        self.num_shapes, self.num_keypoints = self.basis.shape[:2]
        self.config = (config or TrackerConfig()).validate()
        self.intrinsics = intrinsics
        self._ids = ids if ids is not None else itertools.count()
        self.tracks = []                      # alive tracks, in creation order
        self._by_key = {}

    @property
    def intrinsics(self) -> Intrinsics | None:
        return self._intrinsics

    @intrinsics.setter
    def intrinsics(self, intrinsics: Intrinsics | None) -> None:
        """Set when the camera becomes known (e.g. the first CameraInfo); tracks keep their poses."""
        self._intrinsics = intrinsics
        self.image = ImageModel(intrinsics) if intrinsics is not None else ImageModel.weak_perspective()

    @property
    def confirmed_tracks(self) -> list:
        return [track for track in self.tracks if track.confirmed]

    def track(self, track_id: int) -> Track | None:
        return next((track for track in self.tracks if track.track_id == track_id), None)

    # ------------------------------------------------------------------ association
    def trackable(self, detection) -> bool:
        return (not detection.rejection and detection.category == self.category
                and detection.num_keypoints == self.num_keypoints
                and int(np.count_nonzero(self._visible(detection))) >= self.config.min_keypoints)

    @staticmethod
    def _visible(detection) -> np.ndarray:
        return detection.visible & np.all(np.isfinite(detection.keypoints), axis=1)

    def associate(self, stamp_ns, detections) -> list:
        """[(detection, track or None)] in input order, for the detections of this category
        at ``stamp_ns`` (call it for every frame, also with none, so that tracks count their
        misses). Detections that cannot be tracked get None."""
        detections = list(detections)
        pairs = [None] * len(detections)
        stamp_s = _seconds(stamp_ns)
        for track in self.tracks:                  # too long without a detection (dropped frames)
            if stamp_s - _seconds(track.last_seen_ns) > self.config.max_coast_s:
                track.state = DELETED
        self._forget_deleted()
        usable = [i for i, detection in enumerate(detections) if self.trackable(detection)]
        matched = {}
        if self.config.persistent_ids:
            for i in usable:
                track = self._by_key.get(detections[i].index)
                if track is not None and track.alive:
                    matched[i] = track
        else:
            for i, track in self._hungarian(stamp_ns, [detections[i] for i in usable], self.tracks):
                matched[usable[i]] = track
        seen = set()
        for i, track in matched.items():
            detection = detections[i]
            track.hits.append(True)
            track.misses = 0
            track.last_seen_ns = stamp_ns
            track.last_keypoints = np.asarray(detection.keypoints, dtype=float)
            track.last_visible = self._visible(detection)
            track._remember(stamp_ns, detection)
            seen.add(track.track_id)
            pairs[i] = (detection, track)
        for track in self.tracks:
            track.rounds += 1
            if track.track_id not in seen:
                track.hits.append(False)
                track.misses += 1
            self._transition(track, stamp_ns)
        for i in usable:
            if i not in matched:
                key = detections[i].index if self.config.persistent_ids else None
                track = Track(next(self._ids), self, stamp_ns, detections[i], key)
                self.tracks.append(track)
                if key is not None:
                    self._by_key[key] = track
                pairs[i] = (detections[i], track)
        self._forget_deleted()
        return [pair if pair is not None else (detection, None) for pair, detection in zip(pairs, detections)]

    def _forget_deleted(self) -> None:
        for track in self.tracks:
            if not track.alive and track.key is not None and self._by_key.get(track.key) is track:
                del self._by_key[track.key]
        self.tracks = [track for track in self.tracks if track.alive]

    def _transition(self, track: Track, stamp_ns) -> None:
        config = self.config
        if track.state == TENTATIVE:
            if sum(track.hits) >= config.confirm_hits:
                track.state = CONFIRMED
            elif track.rounds >= config.confirm_window - 1 or track.misses >= config.max_misses:
                track.state = DELETED
        elif track.state == CONFIRMED and track.misses >= config.max_misses:
            track.state = DELETED

    def association_cost(self, detection, predicted: np.ndarray, quantile: float = POSED_COST_QUANTILE) -> float:
        """The ``quantile`` (default the median) of the distances (pixels) between the
        detection's visible keypoints and the predicted keypoints (inf with fewer than 3 in
        common)."""
        common = self._visible(detection) & np.all(np.isfinite(predicted), axis=1)
        if np.count_nonzero(common) < 3:
            return np.inf
        return float(np.quantile(np.linalg.norm(detection.keypoints[common] - predicted[common], axis=1), quantile))

    def gate(self, track: Track, predicted: np.ndarray, stamp_ns=None) -> float:
        """max(gate_px, gate_fraction x the predicted image's bounding-box diagonal), times
        1 + (prediction horizon) / gate_growth_s, twice that for a track without a pose."""
        finite = predicted[np.all(np.isfinite(predicted), axis=1)]
        size = float(np.linalg.norm(finite.max(axis=0) - finite.min(axis=0))) if len(finite) else 0.0
        gate = max(self.config.gate_px, self.config.gate_fraction * size)
        reference_s = track.pose_stamp_s if track.poses else _seconds(track.last_seen_ns)
        if stamp_ns is not None and reference_s is not None:
            gate *= 1.0 + max(_seconds(stamp_ns) - reference_s, 0.0) / self.config.gate_growth_s
        return gate if track.poses else 2.0 * gate

    def _hungarian(self, stamp_ns, detections, tracks) -> list:
        if not detections or not tracks:
            return []
        cost = np.full((len(detections), len(tracks)), _INFEASIBLE)
        for j, track in enumerate(tracks):
            predicted = track.predicted_keypoints(stamp_ns)
            gate = self.gate(track, predicted, stamp_ns)
            quantile = POSED_COST_QUANTILE if track.poses else UNPOSED_COST_QUANTILE
            factor = 1.0 if track.confirmed else TENTATIVE_COST_FACTOR
            for i, detection in enumerate(detections):
                value = self.association_cost(detection, predicted, quantile)
                if value <= gate:
                    cost[i, j] = factor * value
        rows, columns = linear_sum_assignment(cost)
        return [(int(i), tracks[j]) for i, j in zip(rows, columns) if cost[i, j] < _INFEASIBLE]

    # ------------------------------------------------------------------ estimates
    def update(self, track: Track, stamp_ns, estimate, fuse: bool = True) -> TrackUpdate:
        """Take the estimate of ``track``'s detection at ``stamp_ns`` (a CameraEstimate, or any
        object with rotation, position, coefficients, suspect, shape_information,
        shape_gradient, prior_weight; None when the solve failed). ``fuse``: re-estimate the
        fused shape now if it is due; else the update carries the last fused shape and the
        fusion waits for :attr:`Track.fused_coefficients` or :meth:`Trackers.fuse_next`."""
        track.updates += 1
        keypoints_seen = track._frames.pop(stamp_ns, None)

        def fused_shape():
            return track.fused_coefficients if fuse else track.last_fused
        if estimate is None:
            return TrackUpdate(track.track_id, track.state, '', False, False, fused_shape())
        track.estimates += 1
        stamp_s = _seconds(stamp_ns)
        rotation = np.asarray(estimate.rotation, dtype=float)
        position = np.asarray(estimate.position, dtype=float)
        status = track.consistency(stamp_ns, estimate)
        adopted = False
        if not status:
            track.pending = []
            adopted = True
        else:
            agrees = all(rotation_angle_deg(rotation, pending[1]) <= self.config.max_rotation_deg
                         for pending in track.pending[-1:])
            track.pending = (track.pending if agrees else []) + [(stamp_s, rotation, position)]
            if len(track.pending) >= self.config.adopt_after:
                track.poses.clear()
                for pending in track.pending[:-1]:
                    track.poses.append(pending)
                track.pending = []
                adopted = True
                # The frames fused so far disagree with the adopted poses: another object took
                # the track, or the earlier poses were wrong. Either way their shape is not this one's.
                track.restart_fusion()
        if adopted:
            if track.poses and stamp_s < track.poses[-1][0]:
                pass                                  # an older frame than the track's newest: no motion
            else:
                track.poses.append((stamp_s, rotation, position))
            track.coefficients = np.asarray(estimate.coefficients, dtype=float)
        fused = False
        information = getattr(estimate, 'shape_information', None)
        gradient = getattr(estimate, 'shape_gradient', None)
        if (not status and not getattr(estimate, 'suspect', '') and information is not None and gradient is not None
                and np.all(np.isfinite(information)) and np.all(np.isfinite(gradient))):
            residual_sq, inliers = _residuals_of(estimate)
            keypoints, weights = self._frame_data(estimate, keypoints_seen)
            track.terms.append(FusionTerm(stamp_s, np.asarray(estimate.coefficients, dtype=float),
                                          np.asarray(information, dtype=float), np.asarray(gradient, dtype=float),
                                          float(getattr(estimate, 'prior_weight', 0.0)), residual_sq, inliers,
                                          keypoints, weights,
                                          None if keypoints is None else np.asarray(estimate.rotation, dtype=float),
                                          None if keypoints is None else np.asarray(estimate.position, dtype=float)))
            track._fused_valid = False
            fused = True
        shape = fused_shape()
        return TrackUpdate(track.track_id, track.state, status, fused, adopted, shape,
                           self.pose_at(estimate, keypoints_seen, shape))

    def pose_at(self, estimate, keypoints, coefficients) -> tuple | None:
        """The frame's pose re-fitted with the shape held at ``coefficients`` (the track's fused
        shape): perspective.refine with the shape fixed, from the frame's own pose, on the
        keypoints and weights of the frame's shape model (:meth:`_frame_data`). The fused shape
        is known better than one frame's (the frames share it), and with the shape the size, so
        the depth: on the car streams the median position error is 0.2-0.8 times the frame's own
        (docs/tracking.md). (rotation, position); None without intrinsics (weak perspective
        has no metric pose to refit), coefficients or the frame's data, or when the fit is not
        finite."""
        if coefficients is None or self.image.weak:
            return None
        keypoints, weights = self._frame_data(estimate, keypoints)
        if keypoints is None:
            return None
        fit = refine(np.asarray(estimate.rotation, dtype=float), np.asarray(estimate.position, dtype=float),
                     np.asarray(coefficients, dtype=float), keypoints, weights, self.basis, self.image,
                     fit_shape=False)
        if not (np.isfinite(fit.objective) and np.all(np.isfinite(fit.rotation)) and np.all(np.isfinite(fit.position))):
            return None
        return fit.rotation, fit.position


    def _frame_data(self, estimate, keypoints) -> tuple:
        """(keypoints, weights) of the frame's data term for the fusion to re-linearize: the
        detection's keypoints (the ones associated at the estimate's stamp) with the weights the
        solver's shape model was taken with (CameraEstimate.shape_weights) -- else (None,
        None): the frame enters with its own model."""
        weights = getattr(estimate, 'shape_weights', None)
        if keypoints is None or weights is None:
            return None, None
        weights = np.asarray(weights, dtype=float)
        used = weights > 0
        if weights.shape != (self.num_keypoints,) or not np.any(used) or not np.all(np.isfinite(keypoints[used])):
            return None, None
        return np.where(used[:, None], keypoints, 0.0), weights


def _residuals_of(estimate) -> tuple[float, int]:
    """(sum of the inliers' squared residuals, inlier count) of a CameraEstimate
    (reprojection_rms_px over weak.inliers), (NaN, 0) when it does not say."""
    weak = getattr(estimate, 'weak', None)
    inliers = getattr(weak, 'inliers', None)
    rms = float(getattr(estimate, 'reprojection_rms_px', float('nan')))
    if inliers is None or not np.isfinite(rms):
        return float('nan'), 0
    count = int(np.count_nonzero(inliers))
    return count * rms ** 2, count


class Trackers:
    """One Tracker per category with unique track ids: what the node keeps.

    ``models``: {category: BasisModel or (K, N, 3) basis}."""

    def __init__(self, models: Mapping, intrinsics: Intrinsics | None = None, config: TrackerConfig | None = None):
        self.config = (config or TrackerConfig()).validate()
        self._ids = itertools.count()
        self.trackers = {category: Tracker(category, model, intrinsics, self.config, self._ids)
                         for category, model in models.items()}

    def set_intrinsics(self, intrinsics: Intrinsics | None) -> None:
        for tracker in self.trackers.values():
            tracker.intrinsics = intrinsics

    def associate(self, stamp_ns, detections) -> list:
        """[(detection, track or None)] in input order; every category's tracker runs (also
        the ones without detections in this frame: their tracks count a miss)."""
        detections = list(detections)
        pairs = [(detection, None) for detection in detections]
        for category, tracker in self.trackers.items():
            index = [i for i, detection in enumerate(detections) if detection.category == category]
            for i, pair in zip(index, tracker.associate(stamp_ns, [detections[i] for i in index])):
                pairs[i] = pair
        return pairs

    def update(self, track: Track, stamp_ns, estimate, fuse: bool = True) -> TrackUpdate:
        return self.trackers[track.category].update(track, stamp_ns, estimate, fuse)

    def fusion_due(self, min_lag_s: float = 0.0) -> list:
        """The tracks whose fusion is due and at least ``min_lag_s`` behind (stream time),
        the farthest behind first."""
        due = [track for track in self.tracks if track.alive and track.fusion_due and track.fusion_lag_s >= min_lag_s]
        return sorted(due, key=lambda track: -track.fusion_lag_s)

    def fuse_next(self, min_lag_s: float = 0.0) -> bool:
        """Re-estimate the fused shape of the track farthest behind (see :meth:`fusion_due`);
        False when none is due. The node calls it while it is idle, so that fusing costs no
        estimate its latency."""
        due = self.fusion_due(min_lag_s)
        return bool(due) and due[0].fuse()

    @property
    def tracks(self) -> list:
        return [track for tracker in self.trackers.values() for track in tracker.tracks]


def identity_switches(assignments) -> dict:
    """Identity switches of (frame, truth id, track id) triples (track id None: not tracked):
    ``switches``, the number of times a truth object's track id differs from its previous
    one; ``merges``, track ids given to more than one truth object; per truth object the track
    ids it had (in order of first use)."""
    previous, histories, owners = {}, {}, {}
    switches = 0
    for _, truth_id, track_id in sorted(assignments, key=lambda item: item[0]):
        if track_id is None:
            continue
        if truth_id in previous and previous[truth_id] != track_id:
            switches += 1
        previous[truth_id] = track_id
        history = histories.setdefault(truth_id, [])
        if track_id not in history:
            history.append(track_id)
        owners.setdefault(track_id, set()).add(truth_id)
    merges = sum(1 for truths in owners.values() if len(truths) > 1)
    return {'switches': switches, 'merges': merges, 'tracks_per_object': histories}


__all__ = ['se3_exp', 'se3_log', 'se3_log_many', 'TrackerConfig', 'Tracker', 'Trackers', 'Track', 'TrackUpdate',
           'FusionTerm', 'FusionResult', 'simplex_qp', 'joint_fusion', 'simplex_posterior_mean', 'pooled_noise_sq',
           'fuse_shape', 'fused_prior_weight', 'coefficient_variance', 'gibbs_simplex_sweeps', 'sum_zero_basis',
           'identity_switches', 'TENTATIVE', 'CONFIRMED', 'DELETED']
