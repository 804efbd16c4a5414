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


__all__ = ['SceneConfig', 'SceneTruth', 'Scene', 'generate_scene', 'road_rotation', 'LEVEL_VIEW']
