"""Synthetic scenes: 2D keypoints of a model instance with their ground truth.

The generative model is eq. (9) of Yang & Carlone (2020): a shape S = sum_k c_k B_k, a
rotation R (model -> camera), and either
  - weak perspective (eq. (10)):  z_i = s Pi R S_i + t,  Pi = [[1, 0, 0], [0, 1, 0]], s in
    pixels per model unit, t in pixels (the image of the model origin); or
  - full perspective: X_i = R S_i + p (camera optical frame of REP-103: x right, y down,
    z forward), z_i = (f_x X_i / Z_i + c_x, f_y Y_i / Z_i + c_y),
plus Gaussian pixel noise, outliers and missing keypoints (weight 0). Everything random is
drawn from the numpy Generator given, in a fixed order, so a seed fixes the scene.

Ground-truth conventions (see :class:`SceneTruth`): ``coefficients`` are those of eq. (11)
for the problem as written by :meth:`Scene.to_json` (s_x = s_y = 1), i.e. the metric
coefficients times the scale s (pixels per metre): the keypoints satisfy eq. (9) with them
exactly (weak perspective, before noise). ``metric_coefficients`` give the shape in the
model's units; for the default Dirichlet draw they sum to 1 (a convex combination of the
exemplars), so sum(coefficients) = s, as shape_estimator.camera assumes.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .camera import Intrinsics
from .models import BasisModel
from .problem import ProblemError, minimum_visible_keypoints, validate_basis
from .rotations import exp_so3, random_rotation

CAMERAS = ('weak', 'perspective')
ROTATIONS = ('uniform', 'road')
COEFFICIENT_DRAWS = ('dirichlet', 'uniform')
OUTLIER_REGIONS = ('image', 'bbox')

# Model -> camera rotation of a level camera looking along the model's +x axis (it sees the
# back of a car): camera x (right) = -model y, camera y (down) = -model z, camera z = model x.
LEVEL_VIEW = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class SceneConfig:
    """How to draw a scene. Lengths in metres (the model's units), pixels for the image.

    camera: 'weak' or 'perspective'. image_width/height, fx, fy, cx, cy (None: image centre)
    describe the camera; ``depth`` is the distance of the model origin along the optical
    axis (perspective) and sets the weak-perspective scale s = fx / depth unless
    ``weak_scale`` is given. The origin's image is the principal point offset by a uniform
    fraction ``lateral_jitter`` of the half image size, or exactly ``translation_px`` (weak).
    rotation: 'uniform' on SO(3), or 'road': a car on the road seen by a camera (yaw uniform,
    camera elevation uniform in ``road_elevation_deg`` looking down, roll uniform in
    +-``road_roll_deg``; the model's z-up appears as image-up, camera -y).
    coefficients: 'dirichlet' (a convex combination, sum 1, concentration
    ``dirichlet_concentration``) or 'uniform' (each in U[0, 1], the protocol of Sec. 7.1);
    ``active_shapes`` p > 0 keeps p randomly chosen coefficients nonzero (Sec. 7.2).
    noise_px: Gaussian sigma per pixel coordinate of the inliers. outlier_rate: fraction of the
    visible keypoints replaced by points uniform in the image ('image') or in the bounding box
    of the true keypoints ('bbox'). missing_rate: fraction of keypoints with weight 0.
    Counts are round(rate * n). alpha: the lasso weight written into the problem JSON.
    """

    camera: str = 'weak'
    image_width: int = 1280
    image_height: int = 720
    fx: float = 1000.0
    fy: float = 1000.0
    cx: float | None = None
    cy: float | None = None
    depth: float = 15.0
    weak_scale: float | None = None
    translation_px: tuple[float, float] | None = None
    lateral_jitter: float = 0.25
    rotation: str = 'uniform'
    road_elevation_deg: tuple[float, float] = (0.0, 25.0)
    road_roll_deg: float = 3.0
    coefficients: str = 'dirichlet'
    dirichlet_concentration: float = 1.0
    active_shapes: int = 0
    noise_px: float = 0.0
    outlier_rate: float = 0.0
    outlier_region: str = 'image'
    missing_rate: float = 0.0
    alpha: float = 0.0

    def __post_init__(self):
        for name, allowed in (('camera', CAMERAS), ('rotation', ROTATIONS),
                              ('coefficients', COEFFICIENT_DRAWS), ('outlier_region', OUTLIER_REGIONS)):
            if getattr(self, name) not in allowed:
                raise ProblemError(name, f'expected one of {", ".join(allowed)}, got {getattr(self, name)!r}')
        for name in ('image_width', 'image_height'):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ProblemError(name, f'must be a positive integer, got {getattr(self, name)!r}')
        positive = ['fx', 'fy', 'depth', 'dirichlet_concentration'] + (['weak_scale'] if self.weak_scale is not None else [])
        for name in positive:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ProblemError(name, f'must be a finite number > 0, got {value!r}')
        nonnegative = ['lateral_jitter', 'road_roll_deg', 'noise_px', 'alpha']
        for name in nonnegative:
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ProblemError(name, f'must be a finite number >= 0, got {value!r}')
        for name in ('outlier_rate', 'missing_rate'):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0 <= value < 1):
                raise ProblemError(name, f'must be in [0, 1), got {value!r}')
        low, high = self.road_elevation_deg
        if not (-90 < low <= high < 90):
            raise ProblemError('road_elevation_deg', f'expected -90 < low <= high < 90, got {self.road_elevation_deg}')
        if self.active_shapes < 0:
            raise ProblemError('active_shapes', f'must be >= 0, got {self.active_shapes}')
        if self.translation_px is not None and (len(self.translation_px) != 2
                                                or not np.all(np.isfinite(self.translation_px))):
            raise ProblemError('translation_px', f'expected two finite numbers, got {self.translation_px!r}')

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy,
                          self.image_width / 2.0 if self.cx is None else self.cx,
                          self.image_height / 2.0 if self.cy is None else self.cy)

    def to_dict(self) -> dict:
        return {key: (list(value) if isinstance(value, tuple) else value) for key, value in asdict(self).items()}


@dataclass(frozen=True)
class SceneTruth:
    """The ground truth of a scene.

    rotation: model -> camera (3 x 3); coefficients: eq. (11) coefficients for s_x = s_y = 1
    (= scale * metric_coefficients); metric_coefficients: the shape in model units;
    scale: s in pixels per model unit (perspective: f_x / depth of the shape's centroid, the
    weak-perspective approximation of footnote 2); translation: t in pixels (the image of the
    model origin; perspective: its weak-perspective approximation at the centroid's depth);
    inliers: observed and not an outlier (N booleans); outliers: replaced keypoints;
    position: the model origin in the camera optical frame, metres (perspective only);
    intrinsics: fx, fy, cx, cy, width, height (perspective only).
    """

    rotation: np.ndarray
    translation: np.ndarray
    coefficients: np.ndarray
    metric_coefficients: np.ndarray
    scale: float
    inliers: np.ndarray
    outliers: np.ndarray
    shape: np.ndarray                       # (N, 3) metric shape in the model frame
    position: np.ndarray | None = None
    intrinsics: dict | None = None

    def to_dict(self) -> dict:
        result = {
            'rotation': self.rotation.tolist(),
            'translation': self.translation.tolist(),
            'coefficients': self.coefficients.tolist(),
            'metric_coefficients': self.metric_coefficients.tolist(),
            'scale': float(self.scale),
            'inliers': [bool(v) for v in self.inliers],
            'outliers': [bool(v) for v in self.outliers],
            'shape': self.shape.tolist(),
        }
        if self.position is not None:
            result['position'] = self.position.tolist()
            result['intrinsics'] = dict(self.intrinsics)
        return result


@dataclass(frozen=True)
class Scene:
    """Observations (keypoints in pixels, weights 0 for missing) of a model instance."""

    keypoints: np.ndarray          # (N, 2) pixels; missing keypoints are (0, 0)
    weights: np.ndarray            # (N,) 1 observed, 0 missing
    basis: np.ndarray              # (K, N, 3)
    truth: SceneTruth
    config: SceneConfig
    keypoint_names: tuple[str, ...] = ()
    model_name: str = ''
    units: str = ''

    def to_json(self, include_truth: bool = True) -> dict:
        """The problem JSON of `shape-estimate --input` (keypoints, basis, weights, alpha), a
        "scene" object describing how it was made, and the "truth" (unless excluded)."""
        result = {
            'keypoints': self.keypoints.tolist(),
            'basis': self.basis.tolist(),
            'weights': self.weights.tolist(),
            'alpha': float(self.config.alpha),
            'scene': {
                'model': self.model_name,
                'units': self.units,
                'keypoint_names': list(self.keypoint_names),
                'image_size': [int(self.config.image_width), int(self.config.image_height)],
                'config': self.config.to_dict(),
            },
        }
        if include_truth:
            result['truth'] = self.truth.to_dict()
        return result


def road_rotation(yaw: float, elevation: float, roll: float) -> np.ndarray:
    """Model -> camera rotation of a camera seeing a car on the road (angles in radians).

    R = Rz_cam(roll) Rx_cam(elevation) LEVEL_VIEW Rz_model(yaw): the car turned by ``yaw``
    about its up axis (yaw 0: the camera sees its back), the camera pitched down by
    ``elevation`` (so the optical axis in the model frame has z = -sin(elevation)) and rolled
    by ``roll``. With elevation = roll = 0 the model's up is the camera's -y (image up)."""
    return (exp_so3([0.0, 0.0, roll]) @ exp_so3([elevation, 0.0, 0.0]) @ LEVEL_VIEW
            @ exp_so3([0.0, 0.0, yaw]))


def _draw_rotation(config: SceneConfig, rng: np.random.Generator) -> np.ndarray:
    if config.rotation == 'uniform':
        return random_rotation(rng)
    yaw = rng.uniform(0.0, 2 * np.pi)
    elevation = np.radians(rng.uniform(*config.road_elevation_deg))
    roll = np.radians(rng.uniform(-config.road_roll_deg, config.road_roll_deg))
    return road_rotation(yaw, elevation, roll)


def _draw_coefficients(config: SceneConfig, num_shapes: int, rng: np.random.Generator) -> np.ndarray:
    active = np.arange(num_shapes)
    if 0 < config.active_shapes < num_shapes:
        active = np.sort(rng.choice(num_shapes, size=config.active_shapes, replace=False))
    coefficients = np.zeros(num_shapes)
    if config.coefficients == 'dirichlet':
        coefficients[active] = rng.dirichlet(np.full(len(active), config.dirichlet_concentration))
    else:
        coefficients[active] = rng.uniform(0.0, 1.0, size=len(active))
    return coefficients


def _as_basis(model_or_basis):
    if isinstance(model_or_basis, BasisModel):
        return model_or_basis.shapes, model_or_basis.keypoint_names, model_or_basis.name, model_or_basis.units
    basis = validate_basis(model_or_basis)
    return basis, tuple(f'kp{i}' for i in range(basis.shape[1])), '', ''


def generate_scene(model_or_basis, config: SceneConfig | None = None, rng=None) -> Scene:
    """Draw one scene (eq. (9)) from a BasisModel or a (K, N, 3) basis.

    ``rng`` is a numpy Generator (or an int seed). Draw order: rotation, coefficients, image
    position of the origin, missing keypoints, outliers, noise (so e.g. changing the noise
    level keeps the same pose and shape for the same seed).
    """
    config = config or SceneConfig()
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    basis, names, model_name, units = _as_basis(model_or_basis)
    num_shapes, num_points, _ = basis.shape

    rotation = _draw_rotation(config, rng)
    metric_coefficients = _draw_coefficients(config, num_shapes, rng)
    shape = np.tensordot(metric_coefficients, basis, axes=1)
    intrinsics = config.intrinsics
    half_size = np.array([config.image_width, config.image_height]) / 2.0
    offset = rng.uniform(-1.0, 1.0, size=2) * config.lateral_jitter * half_size
    principal = np.array([intrinsics.cx, intrinsics.cy])

    position = None
    if config.camera == 'weak':
        scale = config.weak_scale if config.weak_scale is not None else config.fx / config.depth
        translation = (np.asarray(config.translation_px, dtype=float) if config.translation_px is not None
                       else principal + offset)
        projected = scale * shape @ rotation[:2].T + translation
    else:
        origin_pixel = principal + offset
        position = config.depth * np.array([(origin_pixel[0] - intrinsics.cx) / intrinsics.fx,
                                            (origin_pixel[1] - intrinsics.cy) / intrinsics.fy, 1.0])
        camera_points = shape @ rotation.T + position
        nearest = float(np.min(camera_points[:, 2]))
        if nearest <= 0.1 * config.depth:
            raise ProblemError('depth', f'{config.depth} m puts keypoints at {nearest:.3g} m from the camera '
                               'plane: move the object further away')
        projected = intrinsics.project(camera_points)
        centroid_depth = float(np.mean(camera_points[:, 2]))
        scale = intrinsics.fx / centroid_depth
        translation = np.array([intrinsics.fx * position[0] / centroid_depth + intrinsics.cx,
                                intrinsics.fy * position[1] / centroid_depth + intrinsics.cy])

    num_missing = int(round(config.missing_rate * num_points))
    visible_needed = minimum_visible_keypoints(num_shapes)
    if num_points - num_missing < visible_needed:
        raise ProblemError('missing_rate', f'{num_missing} of {num_points} keypoints missing leaves fewer than '
                           f'the {visible_needed} that eq. (11) needs at K = {num_shapes}')
    missing = np.zeros(num_points, dtype=bool)
    missing[rng.choice(num_points, size=num_missing, replace=False)] = True
    visible = np.flatnonzero(~missing)
    outliers = np.zeros(num_points, dtype=bool)
    outliers[rng.choice(visible, size=int(round(config.outlier_rate * len(visible))), replace=False)] = True
    if config.outlier_region == 'image':
        low, high = np.zeros(2), np.array([config.image_width, config.image_height], dtype=float)
    else:
        low, high = projected.min(axis=0), projected.max(axis=0)
    outlier_points = rng.uniform(low, high, size=(num_points, 2))
    noise = rng.normal(0.0, config.noise_px, size=(num_points, 2))

    keypoints = projected + noise
    keypoints[outliers] = outlier_points[outliers]
    keypoints[missing] = 0.0
    weights = (~missing).astype(float)
    inliers = ~missing & ~outliers
    truth = SceneTruth(
        rotation=rotation,
        translation=np.asarray(translation, dtype=float),
        coefficients=scale * metric_coefficients,
        metric_coefficients=metric_coefficients,
        scale=float(scale),
        inliers=inliers,
        outliers=outliers,
        shape=shape,
        position=position,
        intrinsics=None if position is None else dict(
            fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy,
            width=int(config.image_width), height=int(config.image_height)),
    )
    return Scene(keypoints=keypoints, weights=weights, basis=np.asarray(basis, dtype=float), truth=truth,
                 config=config, keypoint_names=tuple(names), model_name=model_name, units=units)



# ---------------------------------------------------------------------------- streams
# Smooth trajectories of cars on a road seen by a fixed camera: what a camera stream looks like.
# Everything below is additional; generate_scene and its draw order are unchanged.
#
# The world frame is the road's (REP-103 axes): x along the road, in the camera's horizontal
# viewing direction, y left, z up, the road the plane z = 0. The camera stands at (0, 0,
# camera_height_m), pitched down by camera_pitch_deg and rolled by camera_roll_deg; its
# world -> camera rotation is road_rotation(0, pitch, roll) (a car of heading 0 drives away
# from it: the camera sees its back), so a car at (x, y, 0) with heading psi (the direction of
# its velocity, yaw about the world z axis) has the model -> camera rotation
# road_rotation(psi, pitch, roll) and the position R_cw ((x, y, 0) - camera position). The
# model's origin is the centre of the car's footprint on the ground (config/models/car.yaml).
TRAJECTORIES = ('pass', 'turn', 'stop_and_go', 'circle', 'mixed')
# The lanes of the slots (lateral offset y in metres, direction +1 away from the camera, -1
# toward it), used in turn by car slot 0, 1, 2, ...
LANES = ((2.0, 1), (-2.0, -1), (5.5, -1), (-5.5, 1))
# Where straight paths begin and end along the road (metres): behind the camera plane (out of
# view) to far down the road.
ROAD_NEAR_M, ROAD_FAR_M = -4.0, 50.0
# The roundabout of 'circle': centre on the road axis, radius (metres).
CIRCLE_CENTRE_M, CIRCLE_RADIUS_M = (22.0, 0.0), 7.0
# Keypoints nearer the camera plane than this (metres) are not visible.
MIN_VISIBLE_DEPTH_M = 0.1


@dataclass(frozen=True)
class StreamConfig:
    """How to draw a stream of frames of cars moving on the road (see the comment above for
    the frames and conventions). Lengths in metres, times in seconds, pixels for the image.

    trajectory: 'pass' (straight along a lane at constant speed, from behind the camera plane
    to ROAD_FAR_M or back, so that cars enter and leave the image), 'turn' (along a lane to an
    intersection 18-28 m down the road, a 90 degree arc of radius 5-8 m to the left or right,
    then 25 m along the cross street, out of the side of the image), 'stop_and_go' (as 'pass',
    but braking smoothly to a stop 12-25 m from the camera, waiting 2-5 s, accelerating
    again), 'circle' (a roundabout of radius CIRCLE_RADIUS_M around CIRCLE_CENTRE_M,
    counterclockwise at one speed, the cars evenly spaced (so they never meet on the road, but
    pass in front of each other in the image) and never leaving) or 'mixed' (each car one of
    pass, turn, stop_and_go at random). cars: car slots (concurrent cars): slot i drives in
    LANES[i % 4]; in every pattern but 'circle', when a car's path ends the slot's next car
    (a new car: new shape, new track id) enters 1-4 s later; the first car of each slot is
    already 0-60 % along its path at t = 0. speed_mps: the cruise speed (each car's drawn in
    0.7-1.3 times it). duration_s, rate_hz: frames at i / rate_hz for i < round(duration_s *
    rate_hz).

    camera: 'perspective' (the pinhole of fx, fy, cx, cy; cx, cy None: the image centre) or
    'weak' (each car's weak-perspective image at the depth of its keypoints' centroid, the
    convention of generate_scene: s = fx / depth, t the image of the origin at that depth).

    Observations per car and frame: a keypoint is visible when (1) it faces the camera: the
    direction from the car's centre (the centroid of its keypoints) to the keypoint, in the
    model frame, has a cosine above ``visibility_threshold`` with the direction from the centre
    to the camera (for 'weak', the reversed optical axis) -- the approximation of the car by a
    convex body around its centre: points on the far side are hidden, points on the silhouette
    (cosine near 0) count as visible above a negative threshold; (2) it is in front of the
    camera (depth >= MIN_VISIBLE_DEPTH_M); (3) its true image is inside the image. Then
    round(missing_rate * visible) visible keypoints are dropped (detector misses); a car with
    fewer than ``min_visible`` observed keypoints (0: minimum_visible_keypoints(K)) gives no
    detection. round(outlier_rate * observed) observed keypoints are replaced by points uniform
    in the image ('image') or in the bounding box of the observed keypoints' true images
    ('bbox'); the others get Gaussian noise of sigma noise_px per coordinate.

    persistent_ids: whether the input carries each car's track id as its detection id (else a
    detection's id is its position in the frame's message). The detections of a frame are in
    random order either way. dirichlet_concentration: each car's shape is a Dirichlet draw of
    convex weights, drawn once per car.
    """

    trajectory: str = 'mixed'
    duration_s: float = 20.0
    rate_hz: float = 10.0
    cars: int = 2
    speed_mps: float = 5.0
    camera: str = 'perspective'
    image_width: int = 1280
    image_height: int = 720
    fx: float = 1000.0
    fy: float = 1000.0
    cx: float | None = None
    cy: float | None = None
    camera_height_m: float = 1.5
    camera_pitch_deg: float = 5.0
    camera_roll_deg: float = 0.0
    noise_px: float = 1.0
    outlier_rate: float = 0.0
    outlier_region: str = 'image'
    missing_rate: float = 0.0
    visibility_threshold: float = -0.2
    min_visible: int = 0
    persistent_ids: bool = False
    dirichlet_concentration: float = 1.0

    def __post_init__(self):
        for name, allowed in (('trajectory', TRAJECTORIES), ('camera', CAMERAS), ('outlier_region', OUTLIER_REGIONS)):
            if getattr(self, name) not in allowed:
                raise ProblemError(name, f'expected one of {", ".join(allowed)}, got {getattr(self, name)!r}')
        for name in ('image_width', 'image_height', 'cars'):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ProblemError(name, f'must be a positive integer, got {getattr(self, name)!r}')
        for name in ('duration_s', 'rate_hz', 'speed_mps', 'fx', 'fy', 'camera_height_m', 'dirichlet_concentration'):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ProblemError(name, f'must be a finite number > 0, got {value!r}')
        if not (np.isfinite(self.noise_px) and self.noise_px >= 0):
            raise ProblemError('noise_px', f'must be a finite number >= 0, got {self.noise_px!r}')
        for name in ('outlier_rate', 'missing_rate'):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0 <= value < 1):
                raise ProblemError(name, f'must be in [0, 1), got {value!r}')
        if not -1 <= self.visibility_threshold < 1:
            raise ProblemError('visibility_threshold',
                               f'must be a cosine in [-1, 1), got {self.visibility_threshold!r}')
        if not -80 < self.camera_pitch_deg < 80 or not -45 <= self.camera_roll_deg <= 45:
            raise ProblemError('camera_pitch_deg', 'pitch must be in (-80, 80) degrees and roll in [-45, 45]')
        if int(self.min_visible) != self.min_visible or self.min_visible < 0:
            raise ProblemError('min_visible', f'must be an integer >= 0, got {self.min_visible!r}')
        if int(round(self.duration_s * self.rate_hz)) < 1:
            raise ProblemError('duration_s', f'{self.duration_s} s at {self.rate_hz} Hz is not a single frame')

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy,
                          self.image_width / 2.0 if self.cx is None else self.cx,
                          self.image_height / 2.0 if self.cy is None else self.cy)

    @property
    def num_frames(self) -> int:
        return int(round(self.duration_s * self.rate_hz))

    @property
    def camera_rotation(self) -> np.ndarray:
        """World (road) -> camera rotation."""
        return road_rotation(0.0, np.radians(self.camera_pitch_deg), np.radians(self.camera_roll_deg))

    @property
    def camera_position(self) -> np.ndarray:
        """The camera's position in the world frame."""
        return np.array([0.0, 0.0, self.camera_height_m])

    def to_dict(self) -> dict:
        return asdict(self)


class RoadPath:
    """A path on the road plane: straight lines and circular arcs joined end to start with
    continuous heading, parameterized by arc length s (metres). ``closed``: s wraps around."""

    def __init__(self, start, heading: float, closed: bool = False):
        self.segments = []          # (kind, start (2,), heading, length, curvature)
        self._end = (np.asarray(start, dtype=float), float(heading))
        self.length = 0.0
        self.closed = closed

    def line(self, length: float) -> 'RoadPath':
        return self._add('line', float(length), 0.0)

    def arc(self, radius: float, angle: float) -> 'RoadPath':
        """Turn by ``angle`` radians (positive: to the left, counterclockwise) on ``radius``."""
        return self._add('arc', abs(angle) * radius, np.sign(angle) / radius)

    def _add(self, kind, length, curvature):
        start, heading = self._end
        self.segments.append((self.length, start, heading, length, curvature))
        self.length += length
        self._end = self._point(start, heading, length, curvature)
        return self

    @staticmethod
    def _point(start, heading, s, curvature):
        s = np.asarray(s, dtype=float)
        if curvature == 0.0:
            x = start[0] + s * np.cos(heading)
            y = start[1] + s * np.sin(heading)
            return (np.stack([x, y], axis=-1), np.full_like(s, heading)) if s.ndim else (np.array([x, y]), heading)
        angle = heading + curvature * s
        x = start[0] + (np.sin(angle) - np.sin(heading)) / curvature
        y = start[1] - (np.cos(angle) - np.cos(heading)) / curvature
        return (np.stack([x, y], axis=-1), angle) if s.ndim else (np.array([x, y]), float(angle))

    def at(self, s: float) -> tuple[np.ndarray, float]:
        """(x, y) and heading (radians) at arc length s (clamped to the path unless closed)."""
        s = float(s) % self.length if self.closed else min(max(float(s), 0.0), self.length)
        for offset, start, heading, length, curvature in reversed(self.segments):
            if s >= offset:
                return self._point(start, heading, min(s - offset, length), curvature)
        raise AssertionError('unreachable')


class SpeedProfile:
    """Arc length s(t) of a smooth speed profile: pieces (duration, v_start, v_end) with the
    speed v_start + (v_end - v_start) (1 - cos(pi tau / T)) / 2 (continuous acceleration at the
    joints of a ramp and a cruise), after the last piece its end speed forever."""

    def __init__(self, pieces):
        self.pieces = [(float(T), float(a), float(b)) for T, a, b in pieces]

    def distance(self, t: float) -> float:
        s = 0.0
        for duration, v0, v1 in self.pieces:
            tau = min(t, duration)
            s += v0 * tau + (v1 - v0) * 0.5 * (tau - duration / np.pi * np.sin(np.pi * tau / duration))
            t -= duration
            if t <= 0:
                return s
        return s + t * (self.pieces[-1][2] if self.pieces else 0.0)

    def speed(self, t: float) -> float:
        for duration, v0, v1 in self.pieces:
            if t < duration:
                return v0 + (v1 - v0) * 0.5 * (1.0 - np.cos(np.pi * t / duration))
            t -= duration
        return self.pieces[-1][2] if self.pieces else 0.0

    def time_to(self, distance: float) -> float:
        """The first t with s(t) >= distance (bisection; the profile never stops for good)."""
        low, high = 0.0, 1.0
        while self.distance(high) < distance:
            high *= 2.0
            if high > 1e7:
                return float('inf')
        for _ in range(60):
            middle = 0.5 * (low + high)
            low, high = (middle, high) if self.distance(middle) < distance else (low, middle)
        return high


@dataclass(frozen=True)
class StreamCar:
    """One car of a stream: its persistent track id, shape (metric coefficients, sum 1), path,
    speed profile, the time its path starts (s = 0) and ends (inf: never), the pattern."""

    track_id: int
    pattern: str
    metric_coefficients: np.ndarray
    path: RoadPath
    profile: SpeedProfile
    start_s: float
    end_s: float

    def state(self, time_s: float):
        """((x, y), heading, speed) on the road at ``time_s``, or None when the car is not on its path."""
        tau = time_s - self.start_s
        if tau < 0 or time_s > self.end_s:
            return None
        position, heading = self.path.at(self.profile.distance(tau))
        return position, heading, self.profile.speed(tau)


@dataclass(frozen=True)
class StreamDetection:
    """One detection of a stream frame: the car's persistent ``track_id``, its ``detection_id``
    in the message (the track id with persistent ids, else its position in the frame),
    keypoints (N, 2; missing ones 0) and weights (N; 0 missing), the truth (SceneTruth: pose,
    shape, inliers, outliers), ``visible``: the geometric visibility (facing the camera, in
    front of it, in the image) before the missing draw, and the car's road state (x, y,
    heading, speed)."""

    track_id: int
    detection_id: int
    keypoints: np.ndarray
    weights: np.ndarray
    truth: SceneTruth
    visible: np.ndarray
    road: tuple

    @property
    def observed(self) -> np.ndarray:
        return self.weights > 0

    def true_image(self, intrinsics: Intrinsics, weak: bool = False) -> np.ndarray:
        """(N, 2) the true (noise-free) image of every keypoint."""
        truth = self.truth
        if weak:
            return truth.scale * truth.shape @ truth.rotation[:2].T + truth.translation
        return intrinsics.project(truth.shape @ truth.rotation.T + truth.position)


@dataclass(frozen=True)
class StreamFrame:
    """Frame ``index`` at ``time_s``: its detections in message order, and the track ids of the
    cars on the road but not detected (out of view, or too few keypoints observed)."""

    index: int
    time_s: float
    detections: tuple
    undetected: tuple = ()


@dataclass(frozen=True)
class Stream:
    config: StreamConfig
    basis: np.ndarray
    cars: tuple
    frames: tuple
    keypoint_names: tuple = ()
    model_name: str = ''
    units: str = ''
    seed: int = 0

    @property
    def intrinsics(self) -> Intrinsics:
        return self.config.intrinsics


def _slot_path(pattern: str, lane, rng: np.random.Generator) -> RoadPath:
    y, direction = lane
    if pattern in ('pass', 'stop_and_go'):
        start = (ROAD_NEAR_M, y) if direction > 0 else (ROAD_FAR_M, y)
        return RoadPath(start, 0.0 if direction > 0 else np.pi).line(ROAD_FAR_M - ROAD_NEAR_M)
    if pattern == 'turn':
        turn_x = rng.uniform(18.0, 28.0)
        radius = rng.uniform(5.0, 8.0)
        side = 1.0 if rng.random() < 0.5 else -1.0
        if direction > 0:
            return RoadPath((ROAD_NEAR_M, y), 0.0).line(turn_x - ROAD_NEAR_M).arc(radius, side * np.pi / 2).line(25.0)
        return RoadPath((ROAD_FAR_M, y), np.pi).line(ROAD_FAR_M - turn_x).arc(radius, side * np.pi / 2).line(25.0)
    raise AssertionError(pattern)


def _profile(pattern: str, path: RoadPath, speed: float, lane, rng: np.random.Generator) -> SpeedProfile:
    if pattern != 'stop_and_go':
        return SpeedProfile([(1.0, speed, speed)])
    _, direction = lane
    stop_x = rng.uniform(12.0, 25.0)
    stop_s = (stop_x - ROAD_NEAR_M) if direction > 0 else (ROAD_FAR_M - stop_x)
    brake, wait, accelerate = rng.uniform(2.0, 3.0), rng.uniform(2.0, 5.0), rng.uniform(2.0, 4.0)
    cruise = max(stop_s - speed * brake / 2.0, 0.0) / speed
    return SpeedProfile([(max(cruise, 1e-3), speed, speed), (brake, speed, 0.0), (wait, 0.0, 0.0),
                         (accelerate, 0.0, speed)])


def draw_cars(config: StreamConfig, num_shapes: int, rng: np.random.Generator) -> tuple:
    """The cars of a stream (see StreamConfig), track ids in order of their start time."""
    drafts = []          # (start time, pattern, coefficients, path, profile, end time)
    end_of_stream = config.num_frames / config.rate_hz
    circle_speed = config.speed_mps * rng.uniform(0.7, 1.3) if config.trajectory == 'circle' else None
    for slot in range(config.cars):
        lane = LANES[slot % len(LANES)]
        if config.trajectory == 'circle':
            phase = 2 * np.pi * slot / config.cars + rng.uniform(-0.2, 0.2)
            centre = np.asarray(CIRCLE_CENTRE_M)
            start = centre + CIRCLE_RADIUS_M * np.array([np.cos(phase), np.sin(phase)])
            path = RoadPath(start, phase + np.pi / 2, closed=True).arc(CIRCLE_RADIUS_M, 2 * np.pi)
            coefficients = rng.dirichlet(np.full(num_shapes, config.dirichlet_concentration))
            drafts.append((0.0, 'circle', coefficients, path, SpeedProfile([(1.0, circle_speed, circle_speed)]),
                           float('inf')))
            continue
        start_time = None
        while True:
            pattern = (config.trajectory if config.trajectory != 'mixed'
                       else ('pass', 'turn', 'stop_and_go')[int(rng.integers(3))])
            path = _slot_path(pattern, lane, rng)
            speed = config.speed_mps * rng.uniform(0.7, 1.3)
            profile = _profile(pattern, path, speed, lane, rng)
            coefficients = rng.dirichlet(np.full(num_shapes, config.dirichlet_concentration))
            travel = profile.time_to(path.length)
            if start_time is None:          # the slot's first car is already on its way
                start_time = -rng.uniform(0.0, 0.6) * travel
            drafts.append((start_time, pattern, coefficients, path, profile, start_time + travel))
            start_time = start_time + travel + rng.uniform(1.0, 4.0)
            if start_time > end_of_stream:
                break
    drafts.sort(key=lambda draft: draft[0])
    return tuple(StreamCar(track_id, pattern, coefficients, path, profile, float(start), float(end))
                 for track_id, (start, pattern, coefficients, path, profile, end) in enumerate(drafts))


def car_pose(config: StreamConfig, road_position, heading: float) -> tuple[np.ndarray, np.ndarray]:
    """Model -> camera rotation and the model origin in the camera frame of a car at
    ``road_position`` (x, y) with ``heading`` (yaw of its velocity, radians)."""
    camera = config.camera_rotation
    rotation = road_rotation(heading, np.radians(config.camera_pitch_deg), np.radians(config.camera_roll_deg))
    world = np.array([road_position[0], road_position[1], 0.0])
    return rotation, camera @ (world - config.camera_position)


def facing_camera(shape: np.ndarray, rotation, position, threshold: float, weak: bool = False) -> np.ndarray:
    """(N,) bool: the direction from the shape's centroid to each keypoint (model frame) has a
    cosine above ``threshold`` with the direction from the centroid to the camera (weak: to
    the camera along the reversed optical axis), the convex-body approximation of self-occlusion."""
    centre = shape.mean(axis=0)
    outward = shape - centre
    norms = np.linalg.norm(outward, axis=1)
    outward = outward / np.where(norms > 0, norms, 1.0)[:, None]
    rotation = np.asarray(rotation)
    to_camera = rotation.T @ np.array([0.0, 0.0, -1.0]) if weak else -centre - rotation.T @ np.asarray(position)
    to_camera = to_camera / np.linalg.norm(to_camera)
    return (outward @ to_camera > threshold) & (norms > 0)


def _observe(config: StreamConfig, car: StreamCar, shape: np.ndarray, rotation, position, needed: int,
             rng: np.random.Generator):
    """(keypoints, weights, SceneTruth, geometric visibility) of one car in one frame, or None
    when it gives no detection. Draw order: missing, outliers, outlier points, noise."""
    intrinsics = config.intrinsics
    camera_points = shape @ rotation.T + position
    depth = camera_points[:, 2]
    in_front = depth >= MIN_VISIBLE_DEPTH_M
    if np.count_nonzero(in_front) < needed:
        return None
    centroid_depth = float(np.mean(depth))
    if not centroid_depth > MIN_VISIBLE_DEPTH_M:
        return None
    scale = intrinsics.fx / centroid_depth
    translation = np.array([intrinsics.fx * position[0] / centroid_depth + intrinsics.cx,
                            intrinsics.fy * position[1] / centroid_depth + intrinsics.cy])
    weak = config.camera == 'weak'
    if weak:
        projected = scale * shape @ rotation[:2].T + translation
    else:
        projected = np.full((len(shape), 2), np.nan)
        projected[in_front] = intrinsics.project(camera_points[in_front])
    with np.errstate(invalid='ignore'):
        in_image = ((projected[:, 0] >= 0) & (projected[:, 0] < config.image_width)
                    & (projected[:, 1] >= 0) & (projected[:, 1] < config.image_height))
    visible = (facing_camera(shape, rotation, position, config.visibility_threshold, weak)
               & in_front & in_image)
    index = np.flatnonzero(visible)
    observed = visible.copy()
    observed[rng.choice(index, size=int(round(config.missing_rate * len(index))), replace=False)] = False
    index = np.flatnonzero(observed)
    if len(index) < needed:
        return None
    outliers = np.zeros(len(shape), dtype=bool)
    outliers[rng.choice(index, size=int(round(config.outlier_rate * len(index))), replace=False)] = True
    if config.outlier_region == 'image':
        low, high = np.zeros(2), np.array([config.image_width, config.image_height], dtype=float)
    else:
        low, high = projected[index].min(axis=0), projected[index].max(axis=0)
    outlier_points = rng.uniform(low, high, size=(len(shape), 2))
    noise = rng.normal(0.0, config.noise_px, size=(len(shape), 2))
    keypoints = np.where(observed[:, None], np.nan_to_num(projected) + noise, 0.0)
    keypoints[outliers] = outlier_points[outliers]
    truth = SceneTruth(
        rotation=rotation, translation=translation, coefficients=scale * car.metric_coefficients,
        metric_coefficients=car.metric_coefficients, scale=float(scale), inliers=observed & ~outliers,
        outliers=outliers, shape=shape, position=None if weak else position,
        intrinsics=None if weak else dict(fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy,
                                          width=int(config.image_width), height=int(config.image_height)))
    return keypoints, observed.astype(float), truth, visible


def stream_seeds(seed: int, frame: int | None = None) -> np.random.Generator:
    """The generator of a stream's cars (frame None) or of one frame's observations: from
    (seed, frame) only, so that the observation settings (noise, outliers, missing rate) do not
    change the cars and their motion, and each frame's draw does not depend on the others."""
    entropy = [int(seed), 0] if frame is None else [int(seed), 1, int(frame)]
    return np.random.default_rng(np.random.SeedSequence(entropy))


def generate_stream(model_or_basis, config: StreamConfig | None = None, seed: int = 0) -> Stream:
    """Draw a stream (see StreamConfig). A seed fixes everything: the cars (patterns, lanes'
    paths, speeds, shapes, start times) from stream_seeds(seed), each frame's observations
    (then the order of its detections) from stream_seeds(seed, frame)."""
    config = config or StreamConfig()
    basis, names, model_name, units = _as_basis(model_or_basis)
    basis = np.asarray(basis, dtype=float)
    num_shapes = basis.shape[0]
    needed = config.min_visible or minimum_visible_keypoints(num_shapes)
    cars = draw_cars(config, num_shapes, stream_seeds(seed))
    shapes = {car.track_id: np.tensordot(car.metric_coefficients, basis, axes=1) for car in cars}
    frames = []
    for index in range(config.num_frames):
        time_s = index / config.rate_hz
        rng = stream_seeds(seed, index)
        seen, hidden = [], []
        for car in cars:
            state = car.state(time_s)
            if state is None:
                continue
            road_position, heading, speed = state
            rotation, position = car_pose(config, road_position, heading)
            observation = _observe(config, car, shapes[car.track_id], rotation, position, needed, rng)
            if observation is None:
                hidden.append(car.track_id)
                continue
            road = (float(road_position[0]), float(road_position[1]), float(heading), float(speed))
            seen.append((car.track_id, observation, road))
        order = rng.permutation(len(seen))
        detections = []
        for position_in_message, which in enumerate(order):
            track_id, (keypoints, weights, truth, visible), road = seen[which]
            detections.append(StreamDetection(track_id, track_id if config.persistent_ids else position_in_message,
                                              keypoints, weights, truth, visible, road))
        frames.append(StreamFrame(index, time_s, tuple(detections), tuple(hidden)))
    return Stream(config, basis, cars, tuple(frames), tuple(names), model_name, units, int(seed))


__all__ = ['SceneConfig', 'SceneTruth', 'Scene', 'generate_scene', 'road_rotation', 'LEVEL_VIEW',
           'StreamConfig', 'Stream', 'StreamFrame', 'StreamDetection', 'StreamCar', 'generate_stream',
           'TRAJECTORIES', 'RoadPath', 'SpeedProfile', 'car_pose', 'facing_camera']
