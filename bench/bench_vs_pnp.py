"""The pipeline as shipped against the ten lines a ROS user writes today,
``cv2.solvePnPRansac`` on one rigid mean model, on perspective views of the shipped car.

Settings (views drawn here, each from its own seed; shape_estimator.synth.generate_scene on
config/models/car.yaml), per outlier rate (default 0, 0.1, ..., 0.7):
- image: SceneConfig(camera='perspective', rotation='road', fx = fy = 1000, 1280 x 720,
  depth uniform in [8, 25] m and noise_px uniform in [1, 2] per view, missing_rate 0.2,
  outliers uniform in the image);
- bbox: the same with the outliers uniform in the bounding box of the true keypoints;
- demo: the scene configuration of ``make demo`` (shape_estimator.cli.demo_pipeline: its
  argument defaults for depth and noise, perspective camera, road poses, the other SceneConfig
  fields at their defaults: no missing keypoints, outliers in the image);
- weak: weak-perspective views (camera='weak', no model error), the rotations, missing
  keypoints and outliers of 'image', scale fx / depth with depth uniform in [8, 25] m.

Methods, on the same views:
- pipeline: shape_estimator.pipeline.EstimationPipeline configured from config/params.yaml the
  way the node builds it (node.PARAMETERS defaults, the file's values, node.PIPELINE_PARAMETERS
  onto PipelineConfig), with intrinsics Intrinsics(1000, 1000, 640, 360) for the perspective
  settings and none for 'weak' (the node's image-plane mode); one Detection per view (missing
  keypoints have score 0), timed around process_detection;
- pnp_mean: cv2.solvePnPRansac(mean of the 12 exemplars, visible keypoints, K, None,
  SOLVEPNP_AP3P, 1000 iterations, 10 px), then cv2.solvePnPRefineLM on its inliers, timed
  around both; OpenCV's RNG is seeded per view, so the result does not depend on what ran before;
- pnp_oracle: the same with the true metric shape.
For 'weak' the PnP peers get a pinhole camera far away (focal WEAK_PNP_FOCAL_PX, the principal
point at the image centre: the object then sits at f / s = 2.4-7.5 km, where the pinhole image
of the true pose differs from the weak one by at most about 0.3 px, reported as
weak_pnp_emulation_max_px. A farther camera is closer to weak perspective but makes OpenCV's
final EPnP re-fit on the RANSAC inliers ill-conditioned: at 1e6 px (8-25 km) the LM refinement
then ended in wrong minima on about 1 % of the noisy views even with the true shape, at 3e5 px
on none of 800 tried); positions there are errors of the image of the model origin in pixels
(the pipeline's image-plane position against the truth's translation).

Metrics (shape_estimator.evaluation.evaluate_detection, the metric code of the demo's report):
rotation error (geodesic, degrees) median and p90, position error (metres; weak: pixels)
median and p90, shape error median (mean distance of the metric keypoints, metres; pnp_mean's
shape is the mean shape, the oracle's the truth), catastrophic rate (rotation error > 30 deg,
or no estimate), certified rate, median time per detection, and the mean shape's own shape
error. A failed or rejected estimate counts as infinitely wrong in every percentile (a
median is inf, null in the JSON, when half the views have none). For the pipeline also the
status the node publishes (msg_adapters.estimates.level_of: OK, WARN, ERROR) and the split
of the targets: WARN or ERROR on >= 90 % of the catastrophic failures, on <= 10 % of the
good estimates.

    PYTHONPATH=. .venv/bin/python bench/bench_vs_pnp.py [--views 50] [--settings image,bbox,demo,weak]
        [--rates 0,0.1,...] [--seed 14] [--quick] [--json PATH]

Writes bench/results/vs_pnp.json (--quick: 10 views per rate, vs_pnp_quick.json). Exit code 0
when the benchmark ran, whether the targets pass or not.
"""
from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # as the Makefile's RUN_ENV (before numpy)

import argparse  # noqa: E402
import functools  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
import textwrap  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from bench.common import RESULTS_DIR, run_record, write_json  # noqa: E402
from msg_adapters.estimates import OK, WARN, level_of  # noqa: E402
from shape_estimator.camera import Intrinsics  # noqa: E402
from shape_estimator.detections import Detection  # noqa: E402
from shape_estimator.evaluation import (CATASTROPHIC_DEG, DetectionRecord, EstimatedDetection,  # noqa: E402
                                        TruthDetection, estimated_frame, evaluate_detection, shape_error)
from shape_estimator.models import load_model  # noqa: E402
from shape_estimator.pipeline import EstimationPipeline, FrameResult, PipelineConfig, load_models  # noqa: E402
from shape_estimator.synth import SceneConfig, generate_scene  # noqa: E402

PARAMS_FILE = REPO_ROOT / 'config' / 'params.yaml'
CAR_MODEL = 'config/models/car.yaml'
SETTINGS = ('image', 'bbox', 'demo', 'weak')
SETTING_CODES = {'image': 1, 'bbox': 2, 'demo': 3, 'weak': 4}      # part of each view's seed
DEFAULT_RATES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
DEFAULT_SEED = 14
DEFAULT_VIEWS, QUICK_VIEWS = 50, 10
DEPTH_RANGE_M = (8.0, 25.0)
NOISE_RANGE_PX = (1.0, 2.0)
MISSING_RATE = 0.2
INTRINSICS = Intrinsics(1000.0, 1000.0, 640.0, 360.0)
IMAGE_SIZE = (1280, 720)
PNP_OPTIONS = dict(flags=cv2.SOLVEPNP_AP3P, iterationsCount=1000, reprojectionError=10.0)
WEAK_PNP_FOCAL_PX = 3.0e5             # weak views for PnP: this focal length, the object at f / s
METHODS = ('pipeline', 'pnp_mean', 'pnp_oracle')
PEER = 'pnp_mean'
TARGETS = {
    'catastrophic_max_rate_up_to': 0.5,        # 0 catastrophic failures at rates <= this
    'catastrophic_peer_margin': 0.05,          # above it: no more than the peer's + 5 points
    'shape_reduction_up_to': 0.5,              # shape error median <= 0.8 x the mean shape's ...
    'shape_reduction': 0.20,
    'time_ms': 30.0,                           # median per detection
    'warn_share_of_catastrophic_min': 0.90,    # published WARN (or ERROR) on catastrophic failures
    'warn_share_of_good_max': 0.10,            # ... and on good estimates
}
LEVEL_NAMES = ('ok', 'warn', 'error')


# ---------------------------------------------------------------------------- the pipeline as shipped
def shipped_node_parameters(params_file=PARAMS_FILE) -> tuple[dict, list]:
    """The node's parameter values with ``params_file`` applied: shape_estimator.node.PARAMETERS
    defaults, overridden by the file's ``/**`` (then ``shape_estimator``) ros__parameters; and
    the file's parameters the node does not declare (ignored, as the node ignores them)."""
    from shape_estimator.node import NODE_NAME, PARAMETERS
    data = yaml.safe_load(Path(params_file).read_text()) or {}
    values = {name: default for name, (default, _) in PARAMETERS.items()}
    ignored = []
    for key in ('/**', NODE_NAME, f'/{NODE_NAME}'):
        section = (data.get(key) or {}).get('ros__parameters') or {}
        ignored += sorted(set(section) - set(PARAMETERS))
        values.update({name: value for name, value in section.items() if name in PARAMETERS})
    return values, ignored


def shipped_pipeline_config(values: dict, intrinsics: Intrinsics | None) -> PipelineConfig:
    """PipelineConfig as ShapeEstimatorNode._build_pipeline builds it from parameter values."""
    from shape_estimator.node import PIPELINE_PARAMETERS
    return PipelineConfig(intrinsics=intrinsics, **{name: values[name] for name in PIPELINE_PARAMETERS})


def shipped_models(values: dict) -> dict:
    """The node's models; relative files from this source tree (not an installed copy)."""
    files = [str(REPO_ROOT / f) if (REPO_ROOT / f).is_file() else f for f in values['model_files']]
    return load_models(values['categories'], files)


# ---------------------------------------------------------------------------- views
@functools.lru_cache(maxsize=None)
def _demo_defaults() -> tuple:
    from shape_estimator.cli import demo_pipeline
    defaults = demo_pipeline.parse_args([])
    return float(defaults.depth), float(defaults.noise_px)


def demo_scene_options() -> dict:
    """The SceneConfig fields ``make demo`` synthesizes with: its argument defaults for depth and
    noise; camera and rotation as demo_pipeline.main_unchecked passes them to synthesize()."""
    depth, noise_px = _demo_defaults()
    return dict(camera='perspective', rotation='road', depth=depth, noise_px=noise_px)


def view_seeds(seed: int, setting: str, rate: float, view: int) -> tuple[np.random.Generator, int]:
    """A view's own generator (scene) and OpenCV RNG seed, from (seed, setting, rate, view) only."""
    sequence = np.random.SeedSequence([seed, SETTING_CODES[setting], int(round(rate * 1000)), view])
    return np.random.default_rng(sequence), int(sequence.generate_state(1)[0] & 0x7FFFFFFF)


def scene_config(setting: str, rate: float, rng: np.random.Generator) -> SceneConfig:
    if setting == 'demo':
        return SceneConfig(outlier_rate=rate, **demo_scene_options())
    depth = float(rng.uniform(*DEPTH_RANGE_M))
    noise = float(rng.uniform(*NOISE_RANGE_PX))
    config = SceneConfig(camera='perspective', rotation='road', fx=INTRINSICS.fx, fy=INTRINSICS.fy,
                         image_width=IMAGE_SIZE[0], image_height=IMAGE_SIZE[1], depth=depth, noise_px=noise,
                         missing_rate=MISSING_RATE, outlier_rate=rate,
                         outlier_region='bbox' if setting == 'bbox' else 'image')
    return replace(config, camera='weak') if setting == 'weak' else config


def draw_view(model, setting: str, rate: float, seed: int, view: int):
    """(scene, OpenCV seed) of one view."""
    rng, cv_seed = view_seeds(seed, setting, rate, view)
    config = scene_config(setting, rate, rng)
    return generate_scene(model, config, rng), cv_seed


def truth_detection(scene) -> TruthDetection:
    """The truth as shape-bag synth writes it for the evaluation."""
    truth = scene.truth
    return TruthDetection(index=0, category='car', rotation=truth.rotation, coefficients=truth.metric_coefficients,
                          position=truth.position, translation_px=truth.translation, inliers=truth.inliers,
                          observed=scene.weights > 0)


# ---------------------------------------------------------------------------- the methods
def run_pipeline(pipeline: EstimationPipeline, category: str, scene):
    """(EstimatedDetection, DetectionResult, ms) of the pipeline on one view."""
    detection = Detection.create(category, scene.keypoints, scene.weights, 0)
    start = time.perf_counter()
    result = pipeline.process_detection(detection)
    elapsed_ms = (time.perf_counter() - start) * 1e3
    estimated = estimated_frame(FrameResult(0, '', [result], elapsed_ms)).detections[0]
    return estimated, result, elapsed_ms


def pnp_camera(scene) -> tuple[np.ndarray, bool]:
    """(K, metric): the scene's camera, or for a weak-perspective view the far pinhole."""
    if scene.config.camera == 'perspective':
        return scene.config.intrinsics.matrix, True
    principal = scene.config.intrinsics
    return Intrinsics(WEAK_PNP_FOCAL_PX, WEAK_PNP_FOCAL_PX, principal.cx, principal.cy).matrix, False


def weak_emulation_error_px(scene) -> float:
    """Largest distance between the weak-perspective image of the true shape (before noise) and
    its image through the far pinhole of pnp_camera at the pose that matches it."""
    truth, camera = scene.truth, pnp_camera(scene)[0]
    focal, principal = camera[0, 0], camera[:2, 2]
    depth = focal / truth.scale
    position = np.array([*(depth * (truth.translation - principal) / focal), depth])
    points = truth.shape @ truth.rotation.T + position
    pinhole = focal * points[:, :2] / points[:, 2:] + principal
    weak = truth.scale * truth.shape @ truth.rotation[:2].T + truth.translation
    return float(np.max(np.linalg.norm(pinhole - weak, axis=1)))


def pnp_pose(object_points, image_points, camera: np.ndarray, cv_seed: int):
    """solvePnPRansac (PNP_OPTIONS) + solvePnPRefineLM on its inliers: (rotation, position or
    None when no pose was found, ms, RANSAC inliers, why not found)."""
    object_points = np.ascontiguousarray(object_points, dtype=np.float64)
    image_points = np.ascontiguousarray(image_points, dtype=np.float64)
    cv2.setRNGSeed(cv_seed)
    start = time.perf_counter()
    try:
        found, rvec, tvec, inliers = cv2.solvePnPRansac(object_points, image_points, camera, None, **PNP_OPTIONS)
        if found and inliers is not None and len(inliers) >= 3:
            index = inliers.ravel()
            rvec, tvec = cv2.solvePnPRefineLM(object_points[index], image_points[index], camera, None, rvec, tvec)
    except cv2.error as error:
        found, inliers, message = False, None, f'OpenCV: {error}'
    else:
        message = '' if found and inliers is not None else 'solvePnPRansac found no pose'
    elapsed_ms = (time.perf_counter() - start) * 1e3
    count = 0 if inliers is None else len(inliers)
    if not found or inliers is None:
        return None, None, elapsed_ms, count, message
    return cv2.Rodrigues(rvec)[0], np.asarray(tvec, dtype=float).ravel(), elapsed_ms, count, ''


def run_pnp(shape: np.ndarray, coefficients: np.ndarray, scene, cv_seed: int):
    """(EstimatedDetection, ms, RANSAC inliers) of :func:`pnp_pose` on ``shape``'s visible points."""
    camera, metric = pnp_camera(scene)
    visible = scene.weights > 0
    rotation, position, elapsed_ms, count, message = pnp_pose(shape[visible], scene.keypoints[visible], camera,
                                                              cv_seed)
    if rotation is None:
        return EstimatedDetection(index=0, failed=True, message=message, solve_ms=elapsed_ms), elapsed_ms, count
    if not metric:   # the image of the model origin, (u, v, 0) px, as the pipeline's image-plane pose
        position = np.array([*(camera[0, 0] * position[:2] / position[2] + camera[:2, 2]), 0.0])
    return (EstimatedDetection(index=0, failed=False, certified=False, rotation=rotation, position=position,
                               metric=metric, coefficients=coefficients, solve_ms=elapsed_ms),
            elapsed_ms, count)


def errors_of(truth: TruthDetection, estimated: EstimatedDetection, shapes) -> dict:
    """Rotation (deg), position (m, or px for image-plane poses), shape error (m) of one estimate
    by the evaluation's own code; NaN where there is no estimate."""
    record = evaluate_detection(truth, estimated, shapes, DetectionRecord(0, 0, 0.0, 0, truth.category, 'missing'))
    failed = record.status in ('failed', 'missing')
    position = record.translation_error_m if truth.position is not None else record.translation_error_px
    return {'failed': failed, 'rotation_deg': record.rotation_error_deg, 'position': position,
            'shape': record.shape_error, 'certified': record.status == 'certified',
            'catastrophic': failed or not record.rotation_error_deg <= CATASTROPHIC_DEG}


# ---------------------------------------------------------------------------- statistics
def worst_case_percentile(values, q: float) -> float:
    """The q-th percentile (linear interpolation) with missing values (None, NaN: no estimate)
    counted as +inf, i.e. worse than any estimate. NaN for an empty list."""
    data = np.sort([math.inf if v is None or not np.isfinite(v) else float(v) for v in values])
    if data.size == 0:
        return math.nan
    position = q / 100.0 * (data.size - 1)
    low, high = int(math.floor(position)), int(math.ceil(position))
    fraction = position - low
    if fraction == 0.0 or data[low] == data[high]:
        return float(data[low])
    if math.isinf(data[high]):
        return math.inf
    return float(data[low] + fraction * (data[high] - data[low]))


def rate_of(flags) -> float:
    flags = list(flags)
    return float(np.mean(flags)) if flags else math.nan


def summarize_method(views: list, method: str) -> dict:
    """Per-rate statistics of one method from the per-view records."""
    rows = [v[method] for v in views]
    summary = {
        'views': len(rows),
        'failed': sum(r['failed'] for r in rows),
        'catastrophic_rate': rate_of(r['catastrophic'] for r in rows),
        'rotation_deg': {'median': worst_case_percentile([r['rotation_deg'] for r in rows], 50),
                         'p90': worst_case_percentile([r['rotation_deg'] for r in rows], 90)},
        'position': {'median': worst_case_percentile([r['position'] for r in rows], 50),
                     'p90': worst_case_percentile([r['position'] for r in rows], 90)},
        'shape_error_median': worst_case_percentile([r['shape'] for r in rows], 50),
        'certified_rate': rate_of(r['certified'] for r in rows),
        'time_ms': {'median': worst_case_percentile([r['ms'] for r in rows], 50),
                    'p90': worst_case_percentile([r['ms'] for r in rows], 90)},
    }
    if method == 'pipeline':
        summary['levels'] = {name: sum(r['level'] == name for r in rows) for name in LEVEL_NAMES}
        summary['inliers_median'] = worst_case_percentile([r['inliers'] for r in rows], 50)
    else:
        summary['ransac_inliers_median'] = worst_case_percentile([r['inliers'] for r in rows], 50)
    return summary


def status_split(views: list) -> dict:
    """How the published level separates the pipeline's catastrophic failures from its good
    estimates: the share flagged (WARN, or ERROR for a rejected detection) among each."""
    rows = [v['pipeline'] for v in views]
    bad = [r for r in rows if r['catastrophic']]
    good = [r for r in rows if not r['catastrophic']]
    return {
        'catastrophic': len(bad), 'good': len(good),
        'catastrophic_warn': sum(r['level'] == 'warn' for r in bad),
        'catastrophic_error': sum(r['level'] == 'error' for r in bad),
        'good_warn': sum(r['level'] == 'warn' for r in good),
        'flagged_share_of_catastrophic': rate_of(r['level'] != 'ok' for r in bad),
        'flagged_share_of_good': rate_of(r['level'] != 'ok' for r in good),
    }


def split_verdict(split: dict) -> dict:
    bad_share, good_share = split['flagged_share_of_catastrophic'], split['flagged_share_of_good']
    bad_ok = split['catastrophic'] == 0 or bad_share >= TARGETS['warn_share_of_catastrophic_min']
    good_ok = split['good'] == 0 or good_share <= TARGETS['warn_share_of_good_max']
    detail = (f"WARN on {_percent(bad_share) if split['catastrophic'] else '-'} of {split['catastrophic']} "
              f"catastrophic (>= {TARGETS['warn_share_of_catastrophic_min']:.0%}), "
              f"{_percent(good_share) if split['good'] else '-'} of {split['good']} good "
              f"(<= {TARGETS['warn_share_of_good_max']:.0%})")
    return {'pass': bool(bad_ok and good_ok), 'detail': detail}


def check_targets(by_rate: dict, split: dict, time_median_ms: float) -> dict:
    """The targets for one setting, from its per-rate summaries ({rate: {...}}) and the
    median time over all its views (the time target is per setting; the table shows each rate's)."""
    def verdict(rates, ok, describe):
        rates = list(rates)
        if not rates:
            return {'pass': None, 'detail': 'no such rate measured'}
        failing = [r for r in rates if not ok(by_rate[r])]
        return {'pass': not failing,
                'detail': 'at every rate' if not failing else '; '.join(describe(r, by_rate[r]) for r in failing)}

    rates = sorted(by_rate)
    low = [r for r in rates if r <= TARGETS['catastrophic_max_rate_up_to'] + 1e-9]
    high = [r for r in rates if r > TARGETS['catastrophic_max_rate_up_to'] + 1e-9]
    shape_rates = [r for r in rates if r <= TARGETS['shape_reduction_up_to'] + 1e-9]
    margin = TARGETS['catastrophic_peer_margin']
    factor = 1.0 - TARGETS['shape_reduction']

    def pipe(row):
        return row['methods']['pipeline']

    def peer(row):
        return row['methods'][PEER]

    return {
        'no_catastrophic_up_to_50': verdict(
            low, lambda row: pipe(row)['catastrophic_rate'] == 0,
            lambda r, row: f"{r:.0%}: {_percent(pipe(row)['catastrophic_rate'])}"),
        'catastrophic_60_70_within_peer_plus_5': verdict(
            high, lambda row: pipe(row)['catastrophic_rate'] <= peer(row)['catastrophic_rate'] + margin + 1e-12,
            lambda r, row: f"{r:.0%}: {_percent(pipe(row)['catastrophic_rate'])} vs "
                           f"{_percent(peer(row)['catastrophic_rate'])}"),
        'rotation_median_vs_peer': verdict(
            rates, lambda row: pipe(row)['rotation_deg']['median'] <= peer(row)['rotation_deg']['median'],
            lambda r, row: f"{r:.0%}: {_digits(pipe(row)['rotation_deg']['median'])} vs "
                           f"{_digits(peer(row)['rotation_deg']['median'])} deg"),
        'position_median_vs_peer': verdict(
            rates, lambda row: pipe(row)['position']['median'] <= peer(row)['position']['median'],
            lambda r, row: f"{r:.0%}: {_digits(pipe(row)['position']['median'])} vs "
                           f"{_digits(peer(row)['position']['median'])}"),
        'shape_20pct_below_mean_up_to_50': verdict(
            shape_rates, lambda row: pipe(row)['shape_error_median'] <= factor * row['mean_shape_error_median'],
            lambda r, row: f"{r:.0%}: {_digits(pipe(row)['shape_error_median'])} vs {factor:g} x "
                           f"{_digits(row['mean_shape_error_median'])} m"),
        'time_median_30ms': {'pass': bool(time_median_ms <= TARGETS['time_ms']),
                             'detail': f'{_digits(time_median_ms)} ms over all rates'},
        'status_split': split_verdict(split),
    }


TARGET_LABELS = {
    'no_catastrophic_up_to_50': '0 catastrophic <= 50 %',
    'catastrophic_60_70_within_peer_plus_5': 'catastrophic 60-70 % <= peer + 5 pts',
    'rotation_median_vs_peer': 'rotation median <= pnp_mean',
    'position_median_vs_peer': 'position median <= pnp_mean',
    'shape_20pct_below_mean_up_to_50': 'shape median <= 0.8 x mean shape <= 50 %',
    'time_median_30ms': 'median time <= 30 ms (all rates)',
    'status_split': 'OK/WARN split',
}


# ---------------------------------------------------------------------------- the run
def run_setting(setting: str, rates, views: int, seed: int, model, pipeline, category: str) -> dict:
    shapes = model.shapes
    mean_shape = shapes.mean(axis=0)
    mean_coefficients = np.full(shapes.shape[0], 1.0 / shapes.shape[0])
    by_rate, per_view, emulation = {}, {}, []
    for rate in rates:
        records = []
        for view in range(views):
            scene, cv_seed = draw_view(model, setting, rate, seed, view)
            if scene.config.camera == 'perspective' and scene.config.intrinsics != pipeline.config.intrinsics:
                raise SystemExit(f'{setting}: the scene camera {scene.config.intrinsics} is not the pipeline\'s')
            truth = truth_detection(scene)
            record = {'view': view, 'depth_m': scene.config.depth, 'noise_px': scene.config.noise_px,
                      'visible': int(np.count_nonzero(scene.weights)),
                      'outliers': int(np.count_nonzero(scene.truth.outliers))}
            estimated, result, ms = run_pipeline(pipeline, category, scene)
            level = level_of(result)
            record['pipeline'] = {**errors_of(truth, estimated, shapes), 'ms': ms,
                                  'level': 'ok' if level == OK else 'warn' if level == WARN else 'error',
                                  'inliers': result.inliers if result.ok else math.nan,
                                  'error': result.error}
            for method, shape, coefficients in (('pnp_mean', mean_shape, mean_coefficients),
                                                ('pnp_oracle', scene.truth.shape, scene.truth.metric_coefficients)):
                estimated, ms, count = run_pnp(shape, coefficients, scene, cv_seed)
                record[method] = {**errors_of(truth, estimated, shapes), 'ms': ms, 'inliers': count}
            record['mean_shape_error'] = shape_error(mean_coefficients, scene.truth.metric_coefficients, shapes)
            if scene.config.camera == 'weak':
                emulation.append(weak_emulation_error_px(scene))
            records.append(record)
        by_rate[rate] = {'methods': {m: summarize_method(records, m) for m in METHODS},
                         'mean_shape_error_median': worst_case_percentile([r['mean_shape_error'] for r in records], 50)}
        per_view[rate] = records
    every_view = [r for records in per_view.values() for r in records]
    split = status_split(every_view)
    time_median_ms = worst_case_percentile([r['pipeline']['ms'] for r in every_view], 50)
    result = {'by_rate': by_rate, 'status_split': split, 'time_median_ms': time_median_ms,
              'targets': check_targets(by_rate, split, time_median_ms),
              'position_units': 'm' if setting != 'weak' else 'px (image of the model origin)',
              'per_view': per_view}
    if emulation:
        result['weak_pnp_emulation_max_px'] = max(emulation)
    return result


def _compact_views(records: list) -> dict:
    """Per-view values as parallel lists (the JSON's 'per_view'), rounded."""
    def rounded(value, digits=4):
        if isinstance(value, (bool, np.bool_, str, int, np.integer)) or value is None:
            return value
        value = float(value)
        return round(value, digits) if math.isfinite(value) else None
    out = {key: [rounded(r[key]) for r in records]
           for key in ('view', 'depth_m', 'noise_px', 'visible', 'outliers', 'mean_shape_error')}
    for method in METHODS:
        fields = ('rotation_deg', 'position', 'shape', 'ms', 'catastrophic', 'certified', 'inliers')
        if method == 'pipeline':
            fields += ('level', 'error')
        out[method] = {f: [rounded(r[method][f]) for r in records] for f in fields}
    return out


# ---------------------------------------------------------------------------- output
def _number(value) -> str:
    """Compact: 2 significant digits below 1, 3 above (the JSON has every digit)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return '-'
    if math.isinf(value):
        return 'inf'
    magnitude = abs(value)
    if magnitude >= 1000:
        return f'{value:.0f}'
    if magnitude >= 1:
        return f'{value:.3g}'
    return '0' if magnitude == 0 else f'{value:.2g}'


def _digits(value) -> str:
    """3 significant digits (target details, where 2 would hide the difference)."""
    return _number(value) if value is None or not math.isfinite(value) else f'{value:.3g}'


def _metres3(value) -> str:
    return _number(value) if value is None or not math.isfinite(value) else f'{value:.3f}'


def _percent(value) -> str:
    return '-' if value is None or math.isnan(value) else f'{100 * value:.0f}%'


def _pair(first, second) -> str:
    return f'{_number(first)}/{_number(second)}'


def _errors(key):
    return lambda summary: _pair(summary[key]['median'], summary[key]['p90'])


# The table: (group title, method or None, [(header, width, cell(method summary))]).
TABLE = [
    ('', None, [('setting', 7, None), ('out', 4, None)]),
    ('pipeline (config/params.yaml)', 'pipeline', [
        ('rot50/90', 9, _errors('rotation_deg')), ('pos50/90', 10, _errors('position')),
        ('shape', 5, lambda p: _metres3(p['shape_error_median'])),
        ('cat', 4, lambda p: _percent(p['catastrophic_rate'])),
        ('cert', 4, lambda p: _percent(p['certified_rate'])), ('ms', 5, lambda p: _number(p['time_ms']['median']))]),
    ('pnp_mean (the peer)', 'pnp_mean', [
        ('rot50/90', 9, _errors('rotation_deg')), ('pos50/90', 10, _errors('position')),
        ('cat', 4, lambda p: _percent(p['catastrophic_rate'])), ('ms', 5, lambda p: _number(p['time_ms']['median']))]),
    ('pnp_oracle', 'pnp_oracle', [
        ('rot50', 5, lambda p: _number(p['rotation_deg']['median'])),
        ('pos50', 5, lambda p: _number(p['position']['median'])),
        ('cat', 4, lambda p: _percent(p['catastrophic_rate']))]),
    ('mean', None, [('shape', 5, None)]),
]


def format_results(results: dict) -> str:
    """One row per setting and outlier rate, the methods side by side (about 118 columns)."""
    def line(groups):
        return ' | '.join(' '.join(cells) for cells in groups)

    titles = [[title.center(sum(w for _, w, _ in columns) + len(columns) - 1)] for title, _, columns in TABLE]
    headers = [[h.ljust(w) if h == 'setting' else h.rjust(w) for h, w, _ in columns] for _, _, columns in TABLE]
    lines = [line(titles), line(headers)]
    lines.append('-' * len(lines[-1]))
    for setting, data in results.items():
        for rate, row in data['by_rate'].items():
            groups = [[setting.ljust(7), f'{100 * rate:.0f}%'.rjust(4)]]
            for _, method, columns in TABLE[1:-1]:
                groups.append([cell(row['methods'][method]).rjust(width) for _, width, cell in columns])
            groups.append([_metres3(row['mean_shape_error_median']).rjust(5)])
            lines.append(line(groups))
    return '\n'.join(lines)


def format_targets(results: dict, overall_split: dict) -> str:
    lines = []
    for setting, data in results.items():
        lines.append(f'{setting}:')
        for key, verdict in data['targets'].items():
            label = TARGET_LABELS[key]
            if key == 'no_catastrophic_up_to_50' and setting == 'weak':
                label += ' (weak: 0 failures <= 50 %)'
            status = 'n/a ' if verdict['pass'] is None else 'PASS' if verdict['pass'] else 'FAIL'
            lines.append(textwrap.fill(f'  {status}  {label}: {verdict["detail"]}', width=118,
                                       subsequent_indent=' ' * 8))
    overall = split_verdict(overall_split)
    lines.append(textwrap.fill(f'all settings: {"PASS" if overall["pass"] else "FAIL"}  OK/WARN split: '
                               f'{overall["detail"]}', width=118, subsequent_indent=' ' * 8))
    return '\n'.join(lines)


def write_results(path, report) -> Path:
    """common.write_json (NaN/Inf -> null, indented), then every list of plain values on one
    line: the per-view lists would otherwise take one line per number."""
    written = write_json(path, report)
    text = re.sub(r'\[[^\[\]{}]*\]', lambda match: re.sub(r'\s*\n\s*', ' ', match.group(0))
                  .replace('[ ', '[').replace(' ]', ']'), written.read_text())
    written.write_text(text)
    return written


def parse_list(text: str, kind, name: str):
    try:
        values = [kind(v.strip()) for v in text.split(',') if v.strip()]
    except ValueError:
        raise SystemExit(f'--{name}: expected a comma-separated list, got {text!r}') from None
    if not values:
        raise SystemExit(f'--{name}: empty')
    return values


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--views', type=int, default=None,
                        help=f'views per setting and rate (default {DEFAULT_VIEWS})')
    parser.add_argument('--settings', default=','.join(SETTINGS),
                        help=f'comma-separated subset of {",".join(SETTINGS)}')
    parser.add_argument('--rates', default=','.join(f'{r:g}' for r in DEFAULT_RATES), help='outlier rates')
    parser.add_argument('--seed', type=int, default=DEFAULT_SEED)
    parser.add_argument('--quick', action='store_true', help=f'{QUICK_VIEWS} views per rate, writes vs_pnp_quick.json')
    parser.add_argument('--json', default=None, help='output path (default bench/results/vs_pnp[_quick].json)')
    args = parser.parse_args(argv)
    views = args.views if args.views is not None else QUICK_VIEWS if args.quick else DEFAULT_VIEWS
    settings = parse_list(args.settings, str, 'settings')
    unknown = [s for s in settings if s not in SETTINGS]
    if unknown:
        raise SystemExit(f'--settings: unknown {", ".join(unknown)}; choose from {", ".join(SETTINGS)}')
    rates = parse_list(args.rates, float, 'rates')
    if any(not 0 <= r < 1 for r in rates) or views < 1:
        raise SystemExit('--rates must be in [0, 1) and --views >= 1')
    path = Path(args.json) if args.json else RESULTS_DIR / ('vs_pnp_quick.json' if args.quick else 'vs_pnp.json')

    load_before = os.getloadavg()
    started = time.perf_counter()
    values, ignored = shipped_node_parameters()
    if ignored:
        print(f'config/params.yaml: parameters the node does not declare (ignored): {", ".join(ignored)}')
    models = shipped_models(values)
    category = values['default_category']
    model = load_model(REPO_ROOT / CAR_MODEL)
    if category not in models or models[category] != model:
        raise SystemExit(f'config/params.yaml: default_category {category!r} is not the shipped car model')
    pipelines = {'perspective': EstimationPipeline(models, shipped_pipeline_config(values, INTRINSICS)),
                 'weak': EstimationPipeline(models, shipped_pipeline_config(values, None))}
    for name, pipeline in pipelines.items():   # warm-up (a view no setting draws), not measured
        warm_scene, cv_seed = draw_view(model, 'image' if name == 'perspective' else 'weak', 0.3, args.seed, 2**31 - 1)
        run_pipeline(pipeline, category, warm_scene)
        run_pnp(model.shapes.mean(axis=0), np.ones(model.num_shapes), warm_scene, cv_seed)
    config = pipelines['perspective'].config
    print(f'pipeline: {config.solver}, noise bound {config.noise_bound:g} px, certify_evaluations '
          f'{config.certify_evaluations}, sdp_fallback {config.sdp_fallback} (config/params.yaml);\n'
          f'{views} views per setting and rate, seed {args.seed}', flush=True)

    results = {}
    for setting in settings:
        setting_start = time.perf_counter()
        pipeline = pipelines['weak' if setting == 'weak' else 'perspective']
        results[setting] = run_setting(setting, rates, views, args.seed, model, pipeline, category)
        print(f'  {setting}: {time.perf_counter() - setting_start:.0f} s', flush=True)
    overall_split = status_split([r for data in results.values() for records in data['per_view'].values()
                                  for r in records])
    load_after = os.getloadavg()

    print()
    print(format_results(results))
    print('rot50/90: rotation error, deg, median/p90; pos50/90: position error, m (weak: px of the image of the\n'
          'model origin); shape: median shape error, m; cat: catastrophic (rotation error > 30 deg, or no estimate);\n'
          'cert: certified; ms: median per detection; mean shape: the mean shape\'s own shape error, m; inf: no\n'
          'estimate on that share of the views.')
    if 'weak' in results:
        print(f'weak: the PnP peers see the weak image through a pinhole camera with f = {WEAK_PNP_FOCAL_PX:g} px, '
              f'the car at f / s =\n{WEAK_PNP_FOCAL_PX * DEPTH_RANGE_M[0] / INTRINSICS.fx:.0f}-'
              f'{WEAK_PNP_FOCAL_PX * DEPTH_RANGE_M[1] / INTRINSICS.fx:.0f} m (the pinhole image of the true pose '
              f'differs from the weak one by at most {results["weak"]["weak_pnp_emulation_max_px"]:.2f} px).')
    print()
    print('Status the node would publish (pipeline), flagged = WARN or ERROR:')
    for setting, data in results.items():
        split = data['status_split']
        print(f'  {setting:6s} catastrophic {split["catastrophic"]:4d}, '
              f'flagged {_percent(split["flagged_share_of_catastrophic"]):>4s} '
              f'(WARN {split["catastrophic_warn"]}, ERROR {split["catastrophic_error"]});'
              f' good {split["good"]:4d}, flagged {_percent(split["flagged_share_of_good"]):>4s}')
    print()
    print('Targets:')
    print(format_targets(results, overall_split))

    report = {
        **run_record(started, load_before, load_after, opencv=cv2.__version__, opencv_threads=cv2.getNumThreads()),
        'quick': args.quick, 'views_per_rate': views, 'seed': args.seed, 'rates': rates,
        'seeds': 'view v of setting S at rate r: numpy SeedSequence([seed, code(S), round(1000 r), v]) '
                 '-> default_rng for the scene (depth and noise first, then generate_scene), '
                 'generate_state(1) & 0x7fffffff -> cv2.setRNGSeed before each solvePnPRansac',
        'setting_codes': SETTING_CODES,
        'settings': {
            'image': scene_config('image', 0.0, np.random.default_rng(0)).to_dict()
            | {'depth': list(DEPTH_RANGE_M), 'noise_px': list(NOISE_RANGE_PX)},
            'bbox': {'as image, but': {'outlier_region': 'bbox'}},
            'demo': SceneConfig(**demo_scene_options()).to_dict()
            | {'note': 'the scene of make demo (its own frames come from one generator seeded 0; these from the '
                       'seeds above); its node runs with --certify-time-limit 0.3 and camera_info, this pipeline '
                       'with config/params.yaml for every setting'},
            'weak': {'as image, but': {'camera': 'weak'}, 'scale': 'fx / depth'},
        },
        'pipeline': {'params_file': str(PARAMS_FILE.relative_to(REPO_ROOT)), 'ignored_parameters': ignored,
                     'config': {k: v for k, v in vars(config).items() if k != 'intrinsics'},
                     'intrinsics': vars(INTRINSICS), 'weak_intrinsics': None,
                     'timing': 'perf_counter around EstimationPipeline.process_detection'},
        'peers': {'pnp_mean': 'cv2.solvePnPRansac(mean of the exemplar shapes) + cv2.solvePnPRefineLM on its inliers',
                  'pnp_oracle': 'the same with the true metric shape',
                  'options': {'flags': 'SOLVEPNP_AP3P', 'iterationsCount': PNP_OPTIONS['iterationsCount'],
                              'reprojectionError': PNP_OPTIONS['reprojectionError']},
                  'weak_camera': {'focal_px': WEAK_PNP_FOCAL_PX, 'principal': 'image centre',
                                  'note': 'weak perspective emulated by a far pinhole; position errors in px of '
                                          'the image of the model origin'},
                  'timing': 'perf_counter around solvePnPRansac + solvePnPRefineLM'},
        'metrics': {'catastrophic_deg': CATASTROPHIC_DEG,
                    'percentiles': 'linear; a failed/rejected estimate counts as +inf (null in JSON)',
                    'errors': 'shape_estimator.evaluation.evaluate_detection (the demo report\'s metrics)',
                    'flagged': 'published level WARN or ERROR (msg_adapters.estimates.level_of)'},
        'targets': TARGETS,
        'results': {s: {**{k: v for k, v in d.items() if k != 'per_view'},
                        'per_view': {f'{r:g}': _compact_views(records) for r, records in d['per_view'].items()}}
                    for s, d in results.items()},
        'status_split_all_settings': {**overall_split, 'verdict': split_verdict(overall_split)},
    }
    for data in report['results'].values():
        data['by_rate'] = {f'{r:g}': row for r, row in data['by_rate'].items()}
    written = write_results(path, report)
    print(f'\nwrote {written} ({time.perf_counter() - started:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
