"""From detections to pose and shape estimates: everything the node and the offline
evaluation share, free of ROS.

Per detection: find the category's model, check the keypoints against it, map detector
scores to the weights w_i of eq. (11), require enough visible keypoints, run the solver
built once per category (``shape_estimator.solvers.make_solver``; Shape* keeps its SCS
workspace between frames), then turn the weak-perspective estimate into a pose
(``shape_estimator.camera``: metric with intrinsics, image-plane without).

Coefficients are reported in one of two conventions (``coefficient_output``):
- 'normalized' (default, for exemplar models whose metric shape is a convex combination of
  the basis shapes): c / s with s = sum_k c_k, which sum to 1; the weak-perspective scale s
  (pixels per model unit, in units of f_x) is reported separately, and with intrinsics the
  depth is about f_x / s;
- 'weak_perspective': the solver's c of eq. (11) as estimated (scale included).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from .camera import Intrinsics, MetricPose, image_plane_pose, metric_pose
from .detections import Detection, Frame
from .estimate import Estimate
from .perspective import CameraEstimate, CameraShapeSharp
from .problem import ProblemError, minimum_visible_keypoints
from .solvers import BNB_SOLVERS, ROBUST_SOLVERS, SDP_CERTIFIED_SOLVERS, SOLVERS, make_solver

# Detector score -> weight of eq. (11), applied to the keypoints whose score exceeds the threshold.
SCORE_TO_WEIGHT = {
    'binary': lambda scores: np.ones_like(scores),
    'linear': lambda scores: scores,
    'squared': lambda scores: scores ** 2,
}
COEFFICIENT_OUTPUTS = ('normalized', 'weak_perspective')
# Metric poses are published in metres (REP-103); models in other units are converted.
METRES_PER_UNIT = {'m': 1.0, 'cm': 0.01, 'mm': 0.001}

def load_models(categories, model_files) -> dict:
    """{category: BasisModel} from parallel lists; relative paths are resolved against the package
    share directory. Raises ProblemError naming the category and file."""
    from .models import load_model
    from .resources import resolve_share_path
    categories, model_files = list(categories), list(model_files)
    if not categories:
        raise ProblemError('categories', 'is empty: at least one category with a model file is needed')
    if len(categories) != len(model_files):
        raise ProblemError('model_files', f'{len(model_files)} files for {len(categories)} categories; '
                           'the lists must have the same length')
    duplicates = sorted({c for c in categories if categories.count(c) > 1})
    if duplicates:
        raise ProblemError('categories', f'listed more than once: {", ".join(duplicates)}')
    models = {}
    for category, path in zip(categories, model_files):
        if not str(category).strip():
            raise ProblemError('categories', 'contains an empty name')
        try:
            models[category] = load_model(resolve_share_path(path))
        except (OSError, ValueError) as error:   # ResourceError, ModelError, unreadable files
            raise ProblemError('model_files', f'model of {category!r} ({path}): {error}') from None
    return models


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of :class:`EstimationPipeline`. Call :meth:`validate` (the pipeline does)."""

    solver: str = 'shape_sharp'
    noise_bound: float = 10.0            # pixels: cbar of eq. (27), robust solvers only
    alpha: float = 0.0                   # lasso weight of eq. (11)
    gap_tolerance: float = 1e-3          # relative gap eq. (24) that counts as certified
    certify_time_limit_s: float = 0.0    # SCS time budget per SDP solve (certifiable solvers); 0 = none
    sdp_fallback: bool = True            # solve the SDP when the dual certificate search does not certify
    certify_evaluations: int = 150       # spectra of the second certificate search (ill-conditioned bases); 0 = off
    score_threshold: float = 0.0         # keypoints with score <= threshold get weight 0
    score_to_weight: str = 'binary'      # a key of SCORE_TO_WEIGHT
    min_visible_keypoints: int = 0       # 0: the least that determines the unknowns
    max_pixel_coordinate: float = 1e5    # |u|, |v| above this are rejected as nonsense
    coefficient_output: str = 'normalized'
    shape_prior: float = 1.0             # shape_sharp: weight of the prior toward the mean shape (0 = none)
    intrinsics: Intrinsics | None = None
    solver_options: tuple = ()           # extra (name, value) pairs passed to the solver as is

    def validate(self) -> 'PipelineConfig':
        if self.solver not in SOLVERS:
            raise ProblemError('solver', f'unknown solver {self.solver!r}; choose one of {", ".join(sorted(SOLVERS))}')
        if not (np.isfinite(self.noise_bound) and self.noise_bound > 0):
            raise ProblemError('noise_bound', f'must be a positive number of pixels, got {self.noise_bound}')
        if not (np.isfinite(self.alpha) and self.alpha >= 0):
            raise ProblemError('alpha', f'must be >= 0, got {self.alpha}')
        if self.solver in BNB_SOLVERS and self.alpha != 0:
            raise ProblemError('alpha', f'{self.solver} has no lasso term (its scale is fixed by sum(alpha) = 1); '
                               f'use alpha = 0, got {self.alpha}')
        if not 0 < self.gap_tolerance < 1:
            raise ProblemError('gap_tolerance', f'must be in (0, 1), got {self.gap_tolerance}')
        if not (np.isfinite(self.certify_time_limit_s) and self.certify_time_limit_s >= 0):
            raise ProblemError('certify_time_limit_s', f'must be >= 0, got {self.certify_time_limit_s}')
        if not (isinstance(self.certify_evaluations, (int, np.integer)) and self.certify_evaluations >= 0):
            raise ProblemError('certify_evaluations', f'must be an integer >= 0, got {self.certify_evaluations!r}')
        if not (np.isfinite(self.score_threshold) and self.score_threshold >= 0):
            raise ProblemError('score_threshold', f'must be >= 0, got {self.score_threshold}')
        if self.score_to_weight not in SCORE_TO_WEIGHT:
            raise ProblemError('score_to_weight', f'unknown mapping {self.score_to_weight!r}; '
                               f'choose one of {", ".join(SCORE_TO_WEIGHT)}')
        if self.min_visible_keypoints < 0:
            raise ProblemError('min_visible_keypoints', f'must be >= 0, got {self.min_visible_keypoints}')
        if not self.max_pixel_coordinate > 0:
            raise ProblemError('max_pixel_coordinate', f'must be > 0, got {self.max_pixel_coordinate}')
        if not (np.isfinite(self.shape_prior) and self.shape_prior >= 0):
            raise ProblemError('shape_prior', f'must be >= 0, got {self.shape_prior}')
        if self.coefficient_output not in COEFFICIENT_OUTPUTS:
            raise ProblemError('coefficient_output', f'unknown convention {self.coefficient_output!r}; '
                               f'choose one of {", ".join(COEFFICIENT_OUTPUTS)}')
        return self

    def solver_arguments(self) -> dict:
        """Keyword arguments for make_solver(self.solver, basis, ...)."""
        sx, sy = self.intrinsics.weak_perspective_scales if self.intrinsics else (1.0, 1.0)
        arguments = dict(alpha=self.alpha, sx=sx, sy=sy)
        if self.solver in ROBUST_SOLVERS:
            arguments['noise_bound'] = self.noise_bound
        if self.solver in SDP_CERTIFIED_SOLVERS:
            arguments.update(gap_tolerance=self.gap_tolerance, sdp_fallback=bool(self.sdp_fallback),
                             certify_evaluations=int(self.certify_evaluations))
        if self.solver == CameraShapeSharp.name:
            # Shape# through the camera (shape_estimator.perspective): the intrinsics set the scales.
            del arguments['sx'], arguments['sy']
            arguments.update(intrinsics=self.intrinsics, shape_prior=self.shape_prior)
        if self.solver in BNB_SOLVERS:
            arguments['epsilon'] = self.gap_tolerance      # the branch and bound's relative gap
        if self.solver in SDP_CERTIFIED_SOLVERS | BNB_SOLVERS and self.certify_time_limit_s > 0:
            arguments['time_limit_s'] = self.certify_time_limit_s
        arguments.update(dict(self.solver_options))
        return arguments


@dataclass(frozen=True)
class CertifyRequest:
    """Certify a published estimate instead of solving (Detection.certify).

    estimate: the CameraEstimate published for the detection's keypoints (shape_sharp);
    key: what the certificates of one object share, e.g. its track id: consecutive requests of
    one key warm-start the dual certificate search from that key's last final dual (the
    solver keeps them for the DUAL_STATE_KEYS most recent keys, see
    CameraShapeSharp.dual_states). Picklable (it crosses to the solver processes).
    """

    estimate: CameraEstimate
    key: str = ''


@dataclass(frozen=True)
class DetectionResult:
    """The outcome for one detection: an estimate, or an error message saying why not.

    position (3,) and quaternion (x, y, z, w): model -> camera optical frame. With intrinsics
    (``metric``) the position is in metres (model units for a 'unitless' model; ``units`` says
    which); without, position = (t_u, t_v, 0) in pixels, see shape_estimator.camera.
    keypoints_camera (N, 3): the reconstructed model keypoints in that frame and those units.
    coefficients: in ``coefficient_output``'s convention; scale: s = sum of the
    weak-perspective coefficients (pixels per model unit); depth: position z (NaN if not metric).
    """

    index: int
    category: str
    solver: str
    error: str = ''
    estimate: Estimate | None = None
    position: np.ndarray | None = None
    quaternion: np.ndarray | None = None
    keypoints_camera: np.ndarray | None = None
    coefficients: np.ndarray | None = None
    scale: float = float('nan')
    metric: bool = False
    units: str = ''
    perspective: MetricPose | None = None
    visible: int = 0
    inliers: int = 0
    solve_ms: float = 0.0
    suspect: str | None = None
    camera: CameraEstimate | None = None      # shape_sharp's full estimate (e.g. for a track's fusion)
    track_id: str = ''                         # set by the caller that tracks objects
    fused_coefficients: np.ndarray | None = None   # the track's shape, in coefficient_output's convention
    # The frame's pose re-fitted at the track's fused shape (tracking.Tracker.pose_at; metric
    # only), as position and quaternion; None without one.
    fused_position: np.ndarray | None = None
    fused_quaternion: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return not self.error

    @property
    def certified(self) -> bool:
        return self.ok and bool(self.estimate.certificate.certified)

    @property
    def trusted(self) -> bool:
        """Whether the published status is OK (trust the estimate) rather than WARN: for
        shape_sharp, an estimate whose consensus is decisive and unambiguous (``suspect`` says
        why not; shape_estimator.perspective.CameraShapeSharp); for the other solvers, which
        assess nothing (``suspect`` None), a certified one."""
        if not self.ok:
            return False
        return self.certified if self.suspect is None else not self.suspect

    @property
    def depth(self) -> float:
        return float(self.position[2]) if self.metric else float('nan')

    @property
    def rotation(self) -> np.ndarray | None:
        return None if self.quaternion is None else Rotation.from_quat(self.quaternion).as_matrix()


def published_units(model) -> tuple[float, str]:
    """(factor, units) of a metric output of ``model``: metres for a model in m, cm or mm, the
    model's own units otherwise (a 'unitless' model)."""
    return METRES_PER_UNIT.get(model.units, 1.0), 'm' if model.units in METRES_PER_UNIT else model.units


def fused_pose_fields(result: DetectionResult, pose, model) -> dict:
    """The DetectionResult fields of a track's pose at its fused shape (``pose``: (rotation,
    position) in ``model``'s units, tracking.TrackUpdate.fused_pose) for a metric result, in the
    result's units: {'fused_position', 'fused_quaternion'}; {} for None, an image-plane result
    or a pose that is not finite."""
    if pose is None or not result.metric:
        return {}
    rotation, position = (np.asarray(value, dtype=float) for value in pose)
    if not (np.all(np.isfinite(rotation)) and np.all(np.isfinite(position))):
        return {}
    return {'fused_position': position * published_units(model)[0],
            'fused_quaternion': Rotation.from_matrix(rotation).as_quat()}


@dataclass(frozen=True)
class FrameResult:
    stamp_ns: int | None
    frame_id: str
    results: list = field(default_factory=list)
    process_ms: float = 0.0


class EstimationPipeline:
    """Models per category, one solver per category (re-used across frames), the settings.

    ``models``: {category: BasisModel} (shapes (K, N, 3), edges, keypoint_names, units).
    ``previous``: a pipeline whose solvers are re-used where the model object and the solver
    arguments are unchanged (so that a parameter change does not rebuild Shape*'s workspace).
    Construction validates everything and raises ProblemError(field, ...) on bad settings.
    """

    def __init__(self, models: Mapping, config: PipelineConfig, previous: 'EstimationPipeline | None' = None):
        if not models:
            raise ProblemError('categories', 'at least one category with a model is needed')
        self.config = config.validate()
        self.models = dict(models)
        arguments = config.solver_arguments()
        key = (config.solver, tuple(sorted((name, repr(value)) for name, value in arguments.items())))
        self._solvers = {}
        for category, model in self.models.items():
            reused = previous._reusable_solver(category, model, key) if previous else None
            if reused is not None:
                self._solvers[category] = reused
                continue
            try:
                if config.solver == CameraShapeSharp.name:
                    solver = CameraShapeSharp(model.shapes, **arguments)
                else:
                    solver = make_solver(config.solver, model.shapes, **arguments)
            except TypeError as error:
                raise ProblemError('solver', f'{config.solver} does not take these options: {error}') from None
            except ProblemError as error:
                raise ProblemError(error.field, f'{error} (category {category!r})') from None
            self._solvers[category] = (model, key, solver)

    def _reusable_solver(self, category, model, key):
        entry = self._solvers.get(category)
        return entry if entry is not None and entry[0] is model and entry[1] == key else None

    def reconfigured(self, models: Mapping | None = None, **changes) -> 'EstimationPipeline':
        """A new pipeline with some settings changed, re-using what it can."""
        return EstimationPipeline(self.models if models is None else models, replace(self.config, **changes), self)

    def solver_for(self, category: str):
        return self._solvers[category][2]

    def required_visible(self, category: str) -> int:
        shapes = self.models[category].shapes
        return max(self.config.min_visible_keypoints, minimum_visible_keypoints(shapes.shape[0]))

    # ------------------------------------------------------------------ processing
    def process(self, frame: Frame) -> FrameResult:
        start = time.perf_counter()
        results = [self.process_detection(detection) for detection in frame.detections]
        return FrameResult(frame.stamp_ns, frame.frame_id, results, (time.perf_counter() - start) * 1e3)

    def process_detection(self, detection: Detection) -> DetectionResult:
        """Estimate one detection; every failure becomes a result with ``error`` set.

        With ``detection.certify`` (a CertifyRequest) the published estimate it holds is
        certified instead (CameraShapeSharp.certify_estimate on the detection's keypoints and
        weights, the estimate's own inliers, no hypothesis search), warm-started from the dual
        of the request key's previous certificate, which the solver keeps; the result is built
        as for an estimate (its ``estimate`` the new weak form with the certificate, ``camera``
        the request's estimate with that weak form, ``solve_ms`` the certificate's time).
        Solvers other than shape_sharp give an error result."""
        try:
            keypoints, weights = self.weights_for(detection)
        except ProblemError as error:
            return self._error(detection, str(error))
        solver = self.solver_for(detection.category)
        start = time.perf_counter()
        try:
            if detection.certify is not None:
                estimate = self._certify(solver, detection.certify, keypoints, weights)
            elif isinstance(solver, CameraShapeSharp):
                estimate = solver.solve(keypoints, weights, hypotheses=detection.hints)
            else:
                estimate = solver.solve(keypoints, weights)
        except ProblemError as error:
            return self._error(detection, f'rejected by {self.config.solver}: {error}')
        except Exception as error:   # a solver bug must not take the node down; report it
            return self._error(detection, f'{self.config.solver} failed: {type(error).__name__}: {error}')
        solve_ms = (time.perf_counter() - start) * 1e3
        try:
            if isinstance(estimate, CameraEstimate):
                return self._camera_result(detection, weights, estimate, solve_ms)
            return self._result(detection, keypoints, weights, estimate, solve_ms)
        except ProblemError as error:
            return self._error(detection, str(error), solve_ms)

    def _certify(self, solver, request, keypoints, weights) -> CameraEstimate:
        """The dispatch of a CertifyRequest (see process_detection)."""
        if not isinstance(solver, CameraShapeSharp):
            raise ProblemError('certify', f'certifying a published estimate needs the {CameraShapeSharp.name} '
                               f'solver, not {self.config.solver}')
        if not isinstance(request, CertifyRequest) or not isinstance(request.estimate, CameraEstimate):
            raise ProblemError('certify', f'expected a CertifyRequest holding a CameraEstimate, '
                               f'got {type(request).__name__}')
        if request.estimate.weak.inliers is None or len(request.estimate.weak.inliers) != len(weights):
            raise ProblemError('certify', 'the estimate\'s inliers do not match the detection\'s keypoints')
        key = str(request.key)
        found, state = solver.certify_estimate(keypoints, weights, request.estimate, solver.dual_states.get(key))
        solver.dual_states.put(key, state)
        return found

    def weights_for(self, detection: Detection) -> tuple[np.ndarray, np.ndarray]:
        """Validate a detection against its model and return (keypoints, weights) for eq. (11):
        missing keypoints (score <= 0 or NaN coordinate) and scores <= score_threshold get
        weight 0 and coordinates 0 (ignored)."""
        if detection.rejection:
            raise ProblemError('detection', detection.rejection)
        if detection.category not in self.models:
            raise ProblemError('category', f'unknown category {detection.category!r}; '
                               f'known: {", ".join(sorted(self.models))}')
        model = self.models[detection.category]
        expected = model.shapes.shape[1]
        if detection.num_keypoints != expected:
            raise ProblemError('keypoints', f'{detection.num_keypoints} keypoints, but the model of '
                               f'{detection.category!r} has {expected}')
        scores = detection.scores
        bad_score = np.flatnonzero(~np.isfinite(scores))
        if bad_score.size:
            raise ProblemError('scores', f'score of keypoint {int(bad_score[0])} is {scores[bad_score[0]]}')
        visible = detection.visible
        coordinates = detection.keypoints
        infinite = np.flatnonzero(visible & ~np.all(np.isfinite(coordinates), axis=1))
        if infinite.size:
            raise ProblemError('keypoints', f'keypoint {int(infinite[0])} has an infinite coordinate')
        with np.errstate(invalid='ignore'):
            too_far = np.flatnonzero(visible & np.any(np.abs(coordinates) > self.config.max_pixel_coordinate, axis=1))
        if too_far.size:
            i = int(too_far[0])
            raise ProblemError('keypoints', f'keypoint {i} at ({coordinates[i, 0]:.6g}, {coordinates[i, 1]:.6g}) px '
                               f'is beyond max_pixel_coordinate {self.config.max_pixel_coordinate:g}')
        used = visible & (scores > self.config.score_threshold)
        weights = np.where(used, SCORE_TO_WEIGHT[self.config.score_to_weight](np.where(used, scores, 0.0)), 0.0)
        needed = self.required_visible(detection.category)
        count = int(np.count_nonzero(weights > 0))
        if count < needed:
            raise ProblemError('keypoints', f'{count} visible keypoints with score > {self.config.score_threshold:g}, '
                               f'{needed} needed for {detection.category!r}')
        return np.where(used[:, None], coordinates, 0.0), weights

    def _result(self, detection, keypoints, weights, estimate: Estimate, solve_ms: float) -> DetectionResult:
        model = self.models[detection.category]
        coefficients = np.asarray(estimate.coefficients, dtype=float)
        scale = float(np.sum(coefficients))
        if not (np.all(np.isfinite(coefficients)) and np.all(np.isfinite(estimate.rotation))
                and np.all(np.isfinite(estimate.translation))):
            raise ProblemError('estimate', f'{estimate.solver} returned a non-finite estimate')
        if not scale > 0:
            raise ProblemError('estimate', 'all estimated shape coefficients are 0: no shape to place')
        used = weights > 0
        if estimate.inliers is not None:
            used = used & np.asarray(estimate.inliers, dtype=bool)
        intrinsics = self.config.intrinsics
        perspective = None
        if intrinsics is not None:
            units_factor, units = published_units(model)
            metric_shape = np.tensordot(coefficients / scale, model.shapes, axes=1) * units_factor
            points = used if np.count_nonzero(used) >= 3 else weights > 0
            perspective = metric_pose(estimate.rotation, metric_shape[points], keypoints[points],
                                      scale / units_factor, intrinsics)
            rotation, position = perspective.rotation, perspective.position
            keypoints_camera = metric_shape @ rotation.T + position
        else:
            rotation, position = image_plane_pose(estimate.rotation, estimate.translation)
            units = 'px'
            keypoints_camera = estimate.shape(model.shapes) @ rotation.T + position
        published = coefficients / scale if self.config.coefficient_output == 'normalized' else coefficients
        return DetectionResult(
            index=detection.index, category=detection.category, solver=estimate.solver,
            estimate=estimate, position=position, quaternion=Rotation.from_matrix(rotation).as_quat(),
            keypoints_camera=keypoints_camera, coefficients=published, scale=scale,
            metric=intrinsics is not None, units=units, perspective=perspective,
            visible=int(np.count_nonzero(weights > 0)), inliers=int(np.count_nonzero(used)), solve_ms=solve_ms)

    def _camera_result(self, detection, weights, found: CameraEstimate, solve_ms: float) -> DetectionResult:
        """A CameraShapeSharp estimate: metric in the camera optical frame with intrinsics, else
        the image-plane pose of its weak-perspective form."""
        model = self.models[detection.category]
        estimate = found.weak
        if not (np.all(np.isfinite(found.coefficients)) and np.all(np.isfinite(found.rotation))
                and np.all(np.isfinite(found.position)) and np.isfinite(found.scale) and found.scale > 0):
            raise ProblemError('estimate', f'{estimate.solver} returned a non-finite estimate')
        if found.metric:
            units_factor, units = published_units(model)
            rotation, position = found.rotation, found.position * units_factor
            keypoints_camera = (np.tensordot(found.coefficients, model.shapes, axes=1) @ rotation.T
                                + found.position) * units_factor
            perspective = MetricPose(rotation, position, found.weak_position * units_factor, True,
                                     found.reprojection_rms_px, f'perspective fit from the {found.source} hypothesis')
        else:
            rotation, position = image_plane_pose(found.rotation, found.translation)
            keypoints_camera = found.scale * np.tensordot(found.coefficients, model.shapes, axes=1) @ rotation.T \
                + position
            units, perspective = 'px', None
        scale = found.scale
        published = found.coefficients if self.config.coefficient_output == 'normalized' else found.scale * found.coefficients
        return DetectionResult(
            index=detection.index, category=detection.category, solver=estimate.solver,
            estimate=estimate, position=position, quaternion=Rotation.from_matrix(rotation).as_quat(),
            keypoints_camera=keypoints_camera, coefficients=published, scale=scale,
            metric=found.metric, units=units, perspective=perspective,
            visible=int(np.count_nonzero(weights > 0)), inliers=int(np.count_nonzero(estimate.inliers)),
            solve_ms=solve_ms, suspect=found.suspect, camera=found)

    def _error(self, detection: Detection, message: str, solve_ms: float = 0.0) -> DetectionResult:
        return DetectionResult(index=detection.index, category=detection.category, solver=self.config.solver,
                               error=message, solve_ms=solve_ms)
