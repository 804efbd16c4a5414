"""Smooth car streams through the pipeline and the tracker, first version: in this
process, one core, frames processed in order, no node.

Streams (shape_estimator.synth.generate_stream on config/models/car.yaml, perspective camera
1280 x 720, fx = fy = 1000, camera 1.5 m above the road, 1 px noise, no missing keypoints,
visibility from the pose), per setting and outlier rate (default 0, 0.1, ..., 0.4, outliers
uniform in the image), ``--streams`` streams each (default 3) of ``--duration`` seconds
(default 12), stream j of a setting drawn from the seed SeedSequence([seed, code(setting),
round(1000 rate), j]):
- 1car_10hz, 1car_30hz: one car slot at 10 and 30 Hz; stream j drives
  ('pass', 'turn', 'stop_and_go')[j % 3];
- 3cars_10hz: three car slots at 10 Hz, 'mixed' (each car one of the three patterns);
cars enter and leave (each slot's next car follows 1-4 s after the last left), the
detections of a frame are in random order, and the input carries no persistent ids (the
tracker associates by image distance).

Per frame (:func:`run_stream`, the seam for the node-level version: it takes any callable
Frame -> [DetectionOutcome]): :class:`InProcess` associates the frame's detections
(shape_estimator.tracking.Trackers), runs EstimationPipeline.process_detection on each
(config/params.yaml as the node builds it, see bench_vs_pnp.shipped_pipeline_config) with its
track's prediction as a hint (Detection.hints), and updates the track with the result's
CameraEstimate (DetectionResult.camera). The baseline 'no hint'
(setting 1car_10hz only) is the same without the prediction (tracks and fusion still run).
The peer 'solvePnPRansac' (every setting; ``--no-peer``: none) is what a ROS user would run
per frame today, :class:`PnPPerFrame`: each detection on its own through solvePnPRansac +
solvePnPRefineLM on the mean car (bench_vs_pnp.pnp_pose: AP3P, 1000 iterations, 10 px), no
tracks, the mean shape.

Measured: solve time per detection (perf_counter around the solve) and per frame (the
frame's association, solves and updates) against the frame period (does one core keep up
with the real rate?); detections without an estimate (by reason); published estimates with a
rotation error > 30 deg (and how many of them the published status flags: the solver's
suspicion or the track's consistency check); the median rotation error and the median position
error |p - p*| / |p*| (a detection without an estimate counts as the worst); identity switches
(shape_estimator.tracking.identity_switches against the truth's track ids), over all cars
and over the cars that never overlap another car in the image (bounding boxes of their
visible keypoints' true images); the shape error (shape_estimator.evaluation.shape_error:
mean keypoint distance, metres) of the single frames (median over all detections) against
the fused shape of the car's track 1 s and 5 s after the car's first detection (median over
the cars seen that long), and their ratio (target: at most 0.5).

With ``--node`` the same streams go through the running node instead (bench/streams_node.py:
the node process with config/params.yaml, PointCloud2 input without persistent ids, intrinsics
as parameters, background certification with ``--background-budget`` spectra), published at
their real rate; one node per setting and outlier rate. Measured there besides: frames answered
(~/estimates arrived) and dropped by the node's queue, estimate latency (arrival - send)
p50/p99, and per car the share of its detections certified (its ~/estimates entry or a
background certificate of that frame on ~/certified) and the longest time in its life without a
certificate. Targets: every frame answered, p99 <= 100 ms, no car more than 1 s uncertified,
>= 50 % of frames certified at 10 Hz.

    PYTHONPATH=. .venv/bin/python bench/bench_streams.py [--streams 3] [--duration 12]
        [--settings 1car_10hz,1car_30hz,3cars_10hz] [--rates 0,0.1,0.2,0.3,0.4] [--seed 16] [--quick]
        [--node [--background-budget 150] [--set NAME=VALUE ...]]

Writes bench/results/streams.json, with --node streams_node.json (--quick: 1 stream of 8 s per
setting and rate, *_quick.json).
"""
from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # as the Makefile's RUN_ENV (before numpy)

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from bench.bench_vs_pnp import (parse_list, pnp_pose, shipped_models, shipped_node_parameters,  # noqa: E402
                                shipped_pipeline_config, write_results)
from bench.common import RESULTS_DIR, format_table, run_record  # noqa: E402
from shape_estimator.detections import Detection, Frame  # noqa: E402
from shape_estimator.evaluation import CATASTROPHIC_DEG, shape_error  # noqa: E402
from shape_estimator.pipeline import EstimationPipeline  # noqa: E402
from shape_estimator.rotations import rotation_angle_deg  # noqa: E402
from shape_estimator.synth import StreamConfig, generate_stream  # noqa: E402
from shape_estimator.tracking import TrackerConfig, Trackers, identity_switches  # noqa: E402

SETTINGS = {
    '1car_10hz': dict(cars=1, rate_hz=10.0),
    '1car_30hz': dict(cars=1, rate_hz=30.0),
    '3cars_10hz': dict(cars=3, rate_hz=10.0),
}
SETTING_CODES = {'1car_10hz': 1, '1car_30hz': 2, '3cars_10hz': 3}
ONE_CAR_PATTERNS = ('pass', 'turn', 'stop_and_go')
DEFAULT_RATES = (0.0, 0.1, 0.2, 0.3, 0.4)
DEFAULT_SEED = 16
DEFAULT_STREAMS, DEFAULT_DURATION_S = 3, 12.0
QUICK_STREAMS, QUICK_DURATION_S = 1, 8.0
BASELINE_SETTING = '1car_10hz'
NO_HINT_SUFFIX, PNP_SUFFIX = ' (no hint)', ' (solvePnPRansac)'   # the baselines' rows
STREAM_OPTIONS = dict(camera='perspective', noise_px=1.0, missing_rate=0.0, outlier_region='image')
FUSION_AGES_S = (1.0, 5.0)
TARGETS = {'fused_over_single_max': 0.5, 'catastrophic_max_up_to_rate': 0.3, 'identity_switches_non_overlapping': 0}
NODE_TARGETS = {'answered_fraction': 1.0, 'latency_p99_ms': 100.0, 'certified_gap_max_s': 1.0,
                'certified_share_10hz': 0.5}
DEFAULT_BACKGROUND_BUDGET = 150          # background_certify_evaluations of the node runs


@dataclass(frozen=True)
class DetectionOutcome:
    """What the estimator said about one detection of a frame (the seam's output)."""

    index: int                    # the detection's index in the Frame
    track_id: int | None = None
    track_state: str = ''
    error: str = ''
    rotation: np.ndarray | None = None
    position: np.ndarray | None = None
    coefficients: np.ndarray | None = None       # the frame's own (sum 1)
    fused_coefficients: np.ndarray | None = None
    fused_position: np.ndarray | None = None     # the frame's pose at the track's fused shape (Tracker.pose_at)
    suspect: str = ''             # the solver's
    status: str = ''              # the track's consistency check
    solve_ms: float = float('nan')
    hinted: bool = False
    source: str = ''
    certified: bool = False       # this frame's estimate, or a background certificate of it
    certificate_gap: float = float('inf')


class InProcess:
    """Frame -> [DetectionOutcome]: association, EstimationPipeline.process_detection of each
    detection with its track's prediction as a hint (``hint``; Detection.hints), the track's
    update with the result's CameraEstimate; all in this process."""

    def __init__(self, pipeline: EstimationPipeline, trackers: Trackers, hint: bool = True):
        self.pipeline, self.trackers, self.hint = pipeline, trackers, hint

    def __call__(self, frame: Frame) -> list:
        outcomes = []
        for detection, track in self.trackers.associate(frame.stamp_ns, frame.detections):
            hypothesis = track.prediction(frame.stamp_ns) if (track is not None and self.hint) else None
            if hypothesis is not None:
                detection = replace(detection, hints=(hypothesis,))
            result = self.pipeline.process_detection(detection)
            solve_ms = result.solve_ms if result.solve_ms > 0 or result.ok else float('nan')
            if track is None:
                outcomes.append(DetectionOutcome(detection.index, error=result.error or 'not tracked',
                                                 solve_ms=solve_ms))
                continue
            estimate = result.camera if result.ok else None
            update = self.trackers.update(track, frame.stamp_ns, estimate)
            if estimate is None:
                outcomes.append(DetectionOutcome(detection.index, track.track_id, track.state,
                                                 error=result.error or 'no camera estimate', solve_ms=solve_ms,
                                                 fused_coefficients=update.fused_coefficients))
                continue
            outcomes.append(DetectionOutcome(
                detection.index, track.track_id, track.state, rotation=estimate.rotation, position=estimate.position,
                coefficients=estimate.coefficients, fused_coefficients=update.fused_coefficients,
                fused_position=None if update.fused_pose is None else update.fused_pose[1],
                suspect=estimate.suspect, status=update.status, solve_ms=solve_ms, hinted=hypothesis is not None,
                source=estimate.source))
        return outcomes


class PnPPerFrame:
    """Frame -> [DetectionOutcome]: the per-frame peer a ROS user writes today, each detection
    on its own through solvePnPRansac + solvePnPRefineLM on the mean car (bench_vs_pnp.pnp_pose,
    its settings; OpenCV's RNG seeded per detection), no tracks and no shape (the mean's)."""

    def __init__(self, model, intrinsics):
        self.mean_shape = model.shapes.mean(axis=0)
        self.coefficients = np.full(model.num_shapes, 1.0 / model.num_shapes)
        self.camera = intrinsics.matrix

    def __call__(self, frame: Frame) -> list:
        outcomes = []
        for detection in frame.detections:
            visible = detection.visible
            seed = (frame.stamp_ns // 1_000_000 + 7919 * detection.index) & 0x7FFFFFFF
            rotation, position, ms, _, message = pnp_pose(self.mean_shape[visible], detection.keypoints[visible],
                                                          self.camera, int(seed))
            if rotation is None:
                outcomes.append(DetectionOutcome(detection.index, error=message, solve_ms=ms))
            else:
                outcomes.append(DetectionOutcome(detection.index, rotation=rotation, position=position,
                                                 coefficients=self.coefficients, solve_ms=ms))
        return outcomes


def stream_frame(frame, category: str, stamp_ns: int) -> Frame:
    """The Frame the node would build from the stream's message (detection index = its id)."""
    return Frame(stamp_ns, 'camera_optical_frame',
                 [Detection.create(category, d.keypoints, d.weights, d.detection_id) for d in frame.detections])


def run_stream(stream, process, category: str = 'car') -> tuple[list, list]:
    """Every frame of ``stream`` through ``process`` (Frame -> [DetectionOutcome]) in order, in
    this process; returns (per-detection records joined with the truth, per-frame records)."""
    outcomes, frames = {}, []
    for frame in stream.frames:
        start = time.perf_counter()
        outcomes[frame.index] = process(stream_frame(frame, category, int(round(frame.time_s * 1e9))))
        frame_ms = (time.perf_counter() - start) * 1e3
        solves_ms = sum(o.solve_ms for o in outcomes[frame.index] if np.isfinite(o.solve_ms))
        frames.append({'frame': frame.index, 'time_s': frame.time_s, 'detections': len(frame.detections),
                       'process_ms': frame_ms, 'other_ms': frame_ms - solves_ms})
    return join_truth(stream, outcomes), frames


def join_truth(stream, outcomes: dict) -> list:
    """Per-detection records: each truth detection of the stream joined with its outcome
    (``outcomes``: frame index -> [DetectionOutcome], matched by detection index)."""
    shapes = stream.basis
    first_seen = {}
    records = []
    for frame in stream.frames:
        by_index = {outcome.index: outcome for outcome in outcomes.get(frame.index, ())}
        for item in frame.detections:
            outcome = by_index.get(item.detection_id)
            truth = item.truth
            first_seen.setdefault(item.track_id, frame.time_s)
            record = {'frame': frame.index, 'time_s': frame.time_s, 'truth_id': item.track_id,
                      'age_s': frame.time_s - first_seen[item.track_id], 'depth_m': float(truth.position[2]),
                      'mean_shape_error_m': shape_error(np.ones(len(shapes)), truth.metric_coefficients, shapes),
                      'observed': int(np.count_nonzero(item.observed)),
                      'true_inliers': int(np.count_nonzero(truth.inliers)),
                      'track_id': None, 'error': 'no outcome', 'rotation_error_deg': float('inf'),
                      'shape_error_m': float('nan'), 'fused_shape_error_m': float('nan'), 'solve_ms': float('nan'),
                      'position_error_fraction': float('inf'), 'fused_position_error_fraction': float('nan'),
                      'suspect': '', 'status': '', 'hinted': False, 'source': '', 'certified': False}
            if outcome is not None:
                record.update(track_id=outcome.track_id, error=outcome.error, solve_ms=outcome.solve_ms,
                              suspect=outcome.suspect, status=outcome.status, hinted=outcome.hinted,
                              source=outcome.source, certified=outcome.certified)
                if outcome.rotation is not None:
                    record['rotation_error_deg'] = rotation_angle_deg(outcome.rotation, truth.rotation)
                    record['position_error_fraction'] = float(np.linalg.norm(outcome.position - truth.position)
                                                              / np.linalg.norm(truth.position))
                if outcome.fused_position is not None:
                    record['fused_position_error_fraction'] = float(
                        np.linalg.norm(outcome.fused_position - truth.position) / np.linalg.norm(truth.position))
                    record['shape_error_m'] = shape_error(outcome.coefficients, truth.metric_coefficients, shapes)
                if outcome.fused_coefficients is not None:
                    record['fused_shape_error_m'] = shape_error(outcome.fused_coefficients, truth.metric_coefficients,
                                                                shapes)
            records.append(record)
    return records


def overlapping_cars(stream) -> set:
    """Track ids of the cars whose visible keypoints' true image boxes intersect another car's
    in some frame."""
    intrinsics = stream.intrinsics
    overlapping = set()
    for frame in stream.frames:
        boxes = []
        for d in frame.detections:
            truth = d.truth
            image = intrinsics.project(truth.shape @ truth.rotation.T + truth.position)[d.visible]
            boxes.append((d.track_id, image.min(axis=0), image.max(axis=0)))
        for i, (a, low_a, high_a) in enumerate(boxes):
            for b, low_b, high_b in boxes[i + 1:]:
                if np.all(low_a < high_b) and np.all(low_b < high_a):
                    overlapping |= {a, b}
    return overlapping


def median_of_all(values) -> float:
    """The median counting a missing estimate (inf) as the worst (percentile drops non-finite values)."""
    values = [v for v in values if v is not None and not np.isnan(v)]
    return float(np.median(values)) if values else float('nan')


def percentile(values, q):
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.percentile(values, q)) if values else float('nan')


def percentiles(values, points: dict) -> dict:
    """{name: percentile(values, q)} for the {name: q} of ``points``."""
    values = list(values)
    return {name: percentile(values, q) for name, q in points.items()}


def fused_at(records, age_s: float, period_s: float) -> list:
    """Per car seen at least ``age_s``: (the fused shape error of its first detection at that
    age, the median single-frame shape error of its detections up to then)."""
    chosen = {}
    for record in records:
        if age_s - 1e-9 <= record['age_s'] < age_s + period_s - 1e-9 and record['truth_id'] not in chosen:
            chosen[record['truth_id']] = record['fused_shape_error_m']
    result = []
    for car, fused in chosen.items():
        single = percentile([r['shape_error_m'] for r in records
                             if r['truth_id'] == car and r['age_s'] < age_s + period_s - 1e-9], 50)
        result.append((fused, single))
    return result


def certification_per_car(records) -> list:
    """Per car of one stream: its detections, how many of them are certified, and the longest
    time in its life (first to last detection) without a certificate: the largest of the gaps
    between consecutive certified frames, from the first detection to the first certificate,
    and from the last certificate to the last detection."""
    cars = {}
    for record in records:
        cars.setdefault(record['truth_id'], []).append(record)
    result = []
    for car, own in cars.items():
        times = sorted(r['time_s'] for r in own)
        certified = sorted(r['time_s'] for r in own if r['certified'])
        marks = [times[0], *certified, times[-1]]
        result.append({'car': car, 'detections': len(own), 'certified': len(certified),
                       'share': len(certified) / len(own), 'life_s': times[-1] - times[0],
                       'max_gap_s': float(np.max(np.diff(marks))) if len(marks) > 1 else 0.0,
                       'first_certificate_s': (certified[0] - times[0]) if certified else float('inf'),
                       'certified_at_s': [round(t - times[0], 3) for t in certified]})
    return result


def summarize(streams: list) -> dict:
    """Aggregate of several streams' records (each: records, frames, overlapping, rate_hz, duration_s)."""
    records = [r for s in streams for r in s['records']]
    frames = [f for s in streams for f in s['frames']]
    solved = [r for r in records if np.isfinite(r['rotation_error_deg'])]
    with_fused_pose = [r for r in records if np.isfinite(r['fused_position_error_fraction'])]
    catastrophic = [r for r in solved if r['rotation_error_deg'] > CATASTROPHIC_DEG]
    flagged = [r for r in catastrophic if r['suspect'] or r['status']]
    messages = {}
    for r in records:
        if not np.isfinite(r['rotation_error_deg']):
            messages[r['error'][:100]] = messages.get(r['error'][:100], 0) + 1
    switches = {'all': 0, 'non_overlapping': 0, 'merges': 0, 'cars': 0, 'cars_non_overlapping': 0,
                'tracked': any(r['track_id'] is not None for r in records)}
    fused = {age: [] for age in FUSION_AGES_S}
    per_car = []
    for s in streams:
        per_car += certification_per_car(s['records'])
        triples = [(r['frame'], r['truth_id'], r['track_id']) for r in s['records']]
        result = identity_switches(triples)
        quiet = [(f, t, k) for f, t, k in triples if t not in s['overlapping']]
        switches['all'] += result['switches']
        switches['merges'] += result['merges']
        switches['non_overlapping'] += identity_switches(quiet)['switches']
        switches['cars'] += len({t for _, t, _ in triples})
        switches['cars_non_overlapping'] += len({t for _, t, _ in quiet})
        for age in FUSION_AGES_S:
            fused[age] += fused_at(s['records'], age, 1.0 / s['rate_hz'])
    single = percentile([r['shape_error_m'] for r in records], 50)
    periods = {s['rate_hz'] for s in streams}
    period_ms = 1e3 / min(periods)
    busy_s = sum(f['process_ms'] for f in frames) / 1e3
    duration_s = sum(s['duration_s'] for s in streams)
    shape = {'single_median_m': single}
    shape['mean_shape_median_m'] = percentile([r['mean_shape_error_m'] for r in records], 50)
    for age in FUSION_AGES_S:
        pairs = [(f, g) for f, g in fused[age] if np.isfinite(f) and np.isfinite(g) and g > 0]
        median = float(np.median([f for f, _ in pairs])) if pairs else float('nan')
        shape[f'fused_{age:g}s_median_m'] = median
        shape[f'fused_{age:g}s_over_single'] = median / single if single > 0 else float('nan')
        shape[f'fused_{age:g}s_over_own_single_per_car'] = (float(np.median([f / g for f, g in pairs]))
                                                           if pairs else float('nan'))
        shape[f'cars_{age:g}s'] = len(pairs)
    return {
        'frames': len(frames), 'detections': len(records), 'solved': len(solved),
        'errors': len(records) - len(solved), 'error_messages': messages,
        'solve_ms': percentiles((r['solve_ms'] for r in records), {'median': 50, 'p90': 90, 'p99': 99, 'max': 100}),
        'frame_ms': percentiles((f['process_ms'] for f in frames), {'median': 50, 'p99': 99, 'max': 100}),
        'other_ms': {'median': percentile([f['other_ms'] for f in frames if f['detections']], 50),
                     'p99': percentile([f['other_ms'] for f in frames if f['detections']], 99)},
        'period_ms': period_ms,
        'frames_within_period': (float(np.mean([f['process_ms'] <= period_ms for f in frames])) if frames
                                 else float('nan')),
        'core_load': busy_s / duration_s if duration_s > 0 else float('nan'),
        'catastrophic': len(catastrophic), 'catastrophic_flagged': len(flagged),
        'catastrophic_rate': len(catastrophic) / len(records) if records else float('nan'),
        'rotation_median_deg': percentile([r['rotation_error_deg'] for r in records], 50),
        'position_median_fraction': median_of_all([r['position_error_fraction'] for r in records]),
        # The pose at the track's fused shape, over the frames that have one, and their own poses.
        'fused_pose': {'frames': len(with_fused_pose),
                       'position_median_fraction': median_of_all(r['fused_position_error_fraction']
                                                                 for r in with_fused_pose),
                       'own_position_median_fraction': median_of_all(r['position_error_fraction']
                                                                     for r in with_fused_pose)},
        'inconsistent_flags': sum(1 for r in records if r['status']),
        'hinted_share': float(np.mean([r['hinted'] for r in records])) if records else float('nan'),
        'identity': switches,
        'shape': shape,
        'certification': {
            'certified_share': (float(np.mean([r['certified'] for r in records])) if records else float('nan')),
            'cars': len(per_car),
            'cars_certified': sum(1 for c in per_car if c['certified']),
            'median_car_share': percentile([c['share'] for c in per_car], 50),
            'min_car_share': percentile([c['share'] for c in per_car], 0),
            'max_gap_s': percentile([c['max_gap_s'] for c in per_car], 100),
            'median_max_gap_s': percentile([c['max_gap_s'] for c in per_car], 50),
            'cars_with_gap_over_1s': sum(1 for c in per_car if c['max_gap_s'] > 1.0 + 1e-9),
            'per_car': per_car},
    }


def draw_stream(model, setting: str, rate: float, index: int, seed: int, duration_s: float):
    options = SETTINGS[setting]
    trajectory = ONE_CAR_PATTERNS[index % len(ONE_CAR_PATTERNS)] if options['cars'] == 1 else 'mixed'
    config = StreamConfig(trajectory=trajectory, duration_s=duration_s, outlier_rate=rate, **options, **STREAM_OPTIONS)
    sequence = np.random.SeedSequence([seed, SETTING_CODES[setting], int(round(rate * 1000)), index])
    return generate_stream(model, config, int(sequence.generate_state(1)[0] & 0x7FFFFFFF))


def run_setting(setting, rates, streams: int, duration_s: float, seed: int, model, pipeline, category,
                hint: bool = True, pnp: bool = False) -> dict:
    by_rate = {}
    for rate in rates:
        runs = []
        for index in range(streams):
            stream = draw_stream(model, setting, rate, index, seed, duration_s)
            trackers = Trackers({category: model}, pipeline.config.intrinsics, TrackerConfig())
            process = PnPPerFrame(model, stream.intrinsics) if pnp else InProcess(pipeline, trackers, hint=hint)
            records, frames = run_stream(stream, process, category)
            runs.append({'records': records, 'frames': frames, 'overlapping': overlapping_cars(stream),
                         'rate_hz': stream.config.rate_hz, 'duration_s': len(stream.frames) / stream.config.rate_hz,
                         'trajectory': stream.config.trajectory, 'seed': stream.seed, 'cars': len(stream.cars)})
        summary = summarize(runs)
        summary['streams'] = [{'trajectory': r['trajectory'], 'seed': r['seed'], 'cars': r['cars'],
                               **{k: v for k, v in summarize([r]).items()
                                  if k in ('catastrophic', 'identity', 'shape')}}
                              for r in runs]
        by_rate[rate] = summary
        label = PNP_SUFFIX if pnp else '' if hint else NO_HINT_SUFFIX
        print(f'    {setting}{label} at {rate:g}: {summary["detections"]} detections, '
              f'solve {summary["solve_ms"]["median"]:.1f} ms median', flush=True)
    return by_rate


def run_setting_node(setting, rates, streams: int, duration_s: float, seed: int, model, peer, env, overrides,
                     categories, category) -> dict:
    """As run_setting, through the node process (one per outlier rate) at the streams' real rate."""
    from bench.streams_node import NodeSession, outcomes_of
    by_rate = {}
    for rate in rates:
        runs = []
        with NodeSession(peer, env, overrides, categories) as session:
            warm = draw_stream(model, setting, 0.2, 10_000, seed, 3.0)                   # warm-up, not measured
            session.play(replace(warm, frames=[f for f in warm.frames if f.detections][:10]), category)
            before = peer.latest_health()
            for index in range(streams):
                stream = draw_stream(model, setting, rate, index, seed, duration_s)
                played = session.play(stream, category)
                outcomes, frames = {}, []
                for frame_index, answer in played['frames'].items():
                    frame = stream.frames[frame_index]
                    answered = answer['message'] is not None
                    latency_ms = (answer['arrival'] - answer['sent']) * 1e3 if answered else float('nan')
                    outcomes[frame_index] = (outcomes_of(answer['message'], played['certified'], answer['stamp_ns'],
                                                         DetectionOutcome) if answered else [])
                    frames.append({'frame': frame_index, 'time_s': frame.time_s, 'detections': len(frame.detections),
                                   'answered': answered, 'latency_ms': latency_ms, 'process_ms': latency_ms,
                                   'other_ms': float('nan')})
                runs.append({'records': join_truth(stream, outcomes), 'frames': frames,
                             'overlapping': overlapping_cars(stream), 'rate_hz': stream.config.rate_hz,
                             'duration_s': len(stream.frames) / stream.config.rate_hz,
                             'trajectory': stream.config.trajectory, 'seed': stream.seed, 'cars': len(stream.cars),
                             'sent_late': played['sent_late'],
                             'certificates_received': len(played['certified']),
                             'certificate_ms': [float(entry.solve_time) * 1e3
                                                for _, entry in played['certified'].values()]})
            after = peer.latest_health()
        summary = summarize(runs)
        frames = [f for r in runs for f in r['frames']]
        counted = {key: (after or {}).get(key, float('nan')) - (before or {}).get(key, float('nan'))
                   for key in ('frames_received', 'frames_processed', 'frames_dropped', 'background_certified')}
        summary['node'] = {
            'frames_sent': len(frames), 'frames_answered': sum(f['answered'] for f in frames),
            'answered_fraction': float(np.mean([f['answered'] for f in frames])) if frames else float('nan'),
            'frames_sent_late': sum(r['sent_late'] for r in runs),
            'latency_ms': percentiles((f['latency_ms'] for f in frames),
                                      {'p50': 50, 'p90': 90, 'p99': 99, 'max': 100}),
            'certificates_received': sum(r['certificates_received'] for r in runs),
            'certificate_solve_ms': percentiles((t for r in runs for t in r['certificate_ms']),
                                                {'p50': 50, 'p90': 90, 'max': 100}),
            'health_delta': counted, 'health_final': after,
            'exit_code': session.exit_code, 'tracebacks': session.tracebacks, 'log_tail': session.log_tail}
        summary['streams'] = [{'trajectory': r['trajectory'], 'seed': r['seed'], 'cars': r['cars'],
                               **{k: v for k, v in summarize([r]).items()
                                  if k in ('catastrophic', 'identity', 'shape', 'certification')}}
                              for r in runs]
        by_rate[rate] = summary
        node = summary['node']
        print(f'    {setting} at {rate:g}: answered {node["frames_answered"]}/{node["frames_sent"]}, latency p99 '
              f'{_f(node["latency_ms"]["p99"], 0)} ms, certified {100 * summary["certification"]["certified_share"]:.0f} %'
              f', largest gap {_f(summary["certification"]["max_gap_s"], 2)} s', flush=True)
    return by_rate


def format_node_results(results: dict) -> str:
    header = ['setting', 'out', 'frames', 'answered', 'q-drop', 'lat ms 50/99', 'certified', 'car min/med',
              'gap s med/max', 'gap>1s', 'rot>30 (flag)', 'pos %', 'fused pose %', 'IDSW quiet/all', 'single m',
              'fused 1s/5s', 'per car 1s/5s']
    rows = []
    for name, by_rate in results.items():
        for rate, s in by_rate.items():
            node, cert, shape = s['node'], s['certification'], s['shape']
            rows.append([name, f'{rate:g}', str(node['frames_sent']), f'{100 * node["answered_fraction"]:.1f} %',
                         _f(node['health_delta']['frames_dropped'], 0),
                         f'{_f(node["latency_ms"]["p50"], 0)}/{_f(node["latency_ms"]["p99"], 0)}',
                         f'{100 * cert["certified_share"]:.0f} %',
                         f'{_f(100 * cert["min_car_share"], 0)}/{_f(100 * cert["median_car_share"], 0)} %',
                         f'{_f(cert["median_max_gap_s"], 2)}/{_f(cert["max_gap_s"], 2)}',
                         f'{cert["cars_with_gap_over_1s"]}/{cert["cars"]}',
                         f'{s["catastrophic"]} ({s["catastrophic_flagged"]})',
                         _f(100 * s['position_median_fraction'], 1),
                         (f'{_f(100 * s["fused_pose"]["position_median_fraction"], 1)} ('
                          f'{_f(100 * s["fused_pose"]["own_position_median_fraction"], 1)})'),
                         f'{s["identity"]["non_overlapping"]}/{s["identity"]["all"]}',
                         _f(shape['single_median_m']),
                         f'{_f(shape["fused_1s_over_single"], 2)}/{_f(shape["fused_5s_over_single"], 2)}',
                         f'{_f(shape["fused_1s_over_own_single_per_car"], 2)}/'
                         f'{_f(shape["fused_5s_over_own_single_per_car"], 2)}'])
    return format_table(header, rows)


def check_node_targets(results: dict) -> list:
    lines = []
    for name, by_rate in results.items():
        for rate, s in by_rate.items():
            node, cert = s['node'], s['certification']
            problems = []
            if node['answered_fraction'] < 1.0:
                problems.append(f'{node["frames_sent"] - node["frames_answered"]} frames not answered')
            if not node['latency_ms']['p99'] <= NODE_TARGETS['latency_p99_ms']:
                problems.append(f'latency p99 {_f(node["latency_ms"]["p99"], 0)} ms > '
                                f'{NODE_TARGETS["latency_p99_ms"]:g}')
            if cert['cars_with_gap_over_1s']:
                problems.append(f'{cert["cars_with_gap_over_1s"]} of {cert["cars"]} cars with more than 1 s '
                                f'uncertified (largest {_f(cert["max_gap_s"], 2)} s)')
            if SETTINGS[name]['rate_hz'] <= 10.0 and not cert['certified_share'] >= NODE_TARGETS['certified_share_10hz']:
                problems.append(f'{100 * cert["certified_share"]:.0f} % of frames certified < '
                                f'{100 * NODE_TARGETS["certified_share_10hz"]:.0f} %')
            if rate <= TARGETS['catastrophic_max_up_to_rate'] + 1e-9 and s['catastrophic']:
                problems.append(f'{s["catastrophic"]} rotation errors > {CATASTROPHIC_DEG:g} deg')
            if s['identity']['non_overlapping'] > TARGETS['identity_switches_non_overlapping']:
                problems.append(f'{s["identity"]["non_overlapping"]} identity switches of non-overlapping cars')
            for age in FUSION_AGES_S:
                ratio = s['shape'][f'fused_{age:g}s_over_own_single_per_car']
                if s['shape'][f'cars_{age:g}s'] and not ratio <= TARGETS['fused_over_single_max']:
                    problems.append(f'fused/single after {age:g} s {_f(ratio, 2)}')
            lines.append(f'  {name} at {rate:g}: ' + ('OK' if not problems else 'WARN ' + '; '.join(problems)))
    return lines


def _f(value, digits=3):
    return '-' if value is None or not np.isfinite(value) else f'{value:.{digits}f}'


def format_results(results: dict) -> str:
    header = ['setting', 'out', 'dets', 'err', 'solve ms 50/99', 'track ms 50/99', 'frame ms 99', 'in period', 'load',
              'rot>30 (flag)', 'rot med', 'pos %', 'fused pose %',
              'IDSW quiet/all', 'mean m', 'single m', 'fused 1s', 'fused 5s', 'ratio 1s/5s', 'per car 1s/5s']
    rows = []
    for name, by_rate in results.items():
        for rate, s in by_rate.items():
            shape = s['shape']
            rows.append([name, f'{rate:g}', str(s['detections']), str(s['errors']),
                         f'{_f(s["solve_ms"]["median"], 1)}/{_f(s["solve_ms"]["p99"], 1)}',
                         f'{_f(s["other_ms"]["median"], 1)}/{_f(s["other_ms"]["p99"], 1)}',
                         _f(s['frame_ms']['p99'], 1), f'{100 * s["frames_within_period"]:.0f} %',
                         _f(s['core_load'], 2), f'{s["catastrophic"]} ({s["catastrophic_flagged"]})',
                         _f(s['rotation_median_deg'], 2), _f(100 * s['position_median_fraction'], 1),
                         (f'{_f(100 * s["fused_pose"]["position_median_fraction"], 1)} ('
                          f'{_f(100 * s["fused_pose"]["own_position_median_fraction"], 1)})'),
                         (f'{s["identity"]["non_overlapping"]}/{s["identity"]["all"]}' if s['identity']['tracked']
                          else '-'),
                         _f(shape['mean_shape_median_m']), _f(shape['single_median_m']),
                         _f(shape['fused_1s_median_m']), _f(shape['fused_5s_median_m']),
                         f'{_f(shape["fused_1s_over_single"], 2)}/{_f(shape["fused_5s_over_single"], 2)}',
                         f'{_f(shape["fused_1s_over_own_single_per_car"], 2)}/'
                         f'{_f(shape["fused_5s_over_own_single_per_car"], 2)}'])
    return format_table(header, rows)


def check_targets(results: dict) -> list:
    lines = []
    for name, by_rate in results.items():
        if name.endswith((NO_HINT_SUFFIX, PNP_SUFFIX)):
            continue
        for rate, s in by_rate.items():
            problems = []
            for age in FUSION_AGES_S:
                ratio = s['shape'][f'fused_{age:g}s_over_single']
                if not s['shape'][f'cars_{age:g}s']:
                    continue                      # no car was seen that long
                if not ratio <= TARGETS['fused_over_single_max']:
                    problems.append(f'fused/single after {age:g} s {_f(ratio, 2)} > {TARGETS["fused_over_single_max"]}')
            if rate <= TARGETS['catastrophic_max_up_to_rate'] + 1e-9 and s['catastrophic']:
                problems.append(f'{s["catastrophic"]} rotation errors > {CATASTROPHIC_DEG:g} deg')
            if s['identity']['non_overlapping'] > TARGETS['identity_switches_non_overlapping']:
                problems.append(f'{s["identity"]["non_overlapping"]} identity switches of non-overlapping cars')
            if s['frames_within_period'] < 1.0:
                problems.append(f'{100 * (1 - s["frames_within_period"]):.1f} % of frames took longer than the period')
            lines.append(f'  {name} at {rate:g}: ' + ('OK' if not problems else 'WARN ' + '; '.join(problems)))
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--streams', type=int, default=None,
                        help=f'streams per setting and rate (default {DEFAULT_STREAMS})')
    parser.add_argument('--duration', type=float, default=None,
                        help=f'seconds per stream (default {DEFAULT_DURATION_S:g})')
    parser.add_argument('--settings', default=','.join(SETTINGS),
                        help=f'comma-separated subset of {",".join(SETTINGS)}')
    parser.add_argument('--rates', default=','.join(f'{r:g}' for r in DEFAULT_RATES), help='outlier rates')
    parser.add_argument('--seed', type=int, default=DEFAULT_SEED)
    parser.add_argument('--no-baseline', action='store_true', help=f'skip the {BASELINE_SETTING} run without hints')
    parser.add_argument('--no-peer', action='store_true', help='skip the solvePnPRansac rows')
    parser.add_argument('--quick', action='store_true',
                        help=f'{QUICK_STREAMS} stream of {QUICK_DURATION_S:g} s per setting and rate, '
                             'streams_quick.json')
    parser.add_argument('--json', default=None,
                        help='output path (default bench/results/streams[_node][_quick].json)')
    parser.add_argument('--node', action='store_true',
                        help='through the node process at the real rate, background certification on')
    parser.add_argument('--background-budget', type=int, default=DEFAULT_BACKGROUND_BUDGET,
                        help=f'--node: background_certify_evaluations (default {DEFAULT_BACKGROUND_BUDGET})')
    parser.add_argument('--set', dest='overrides', action='append', default=[], metavar='NAME=VALUE',
                        help='--node: override a node parameter (YAML value)')
    args = parser.parse_args(argv)
    streams = args.streams if args.streams is not None else QUICK_STREAMS if args.quick else DEFAULT_STREAMS
    duration = args.duration if args.duration is not None else QUICK_DURATION_S if args.quick else DEFAULT_DURATION_S
    settings = parse_list(args.settings, str, 'settings')
    unknown = [s for s in settings if s not in SETTINGS]
    if unknown:
        raise SystemExit(f'--settings: unknown {", ".join(unknown)}; choose from {", ".join(SETTINGS)}')
    rates = parse_list(args.rates, float, 'rates')
    if any(not 0 <= r < 1 for r in rates) or streams < 1 or not duration > 0:
        raise SystemExit('--rates must be in [0, 1), --streams >= 1, --duration > 0')
    stem = 'streams_node' if args.node else 'streams'
    path = Path(args.json) if args.json else RESULTS_DIR / f'{stem}{"_quick" if args.quick else ""}.json'
    if args.node:
        return main_node(args, settings, rates, streams, duration, path)

    load_before = os.getloadavg()
    started = time.perf_counter()
    values, ignored = shipped_node_parameters()
    models = shipped_models(values)
    category = values['default_category']
    model = models[category]
    intrinsics = StreamConfig(**STREAM_OPTIONS).intrinsics
    pipeline = EstimationPipeline(models, shipped_pipeline_config(values, intrinsics))
    warm = draw_stream(model, '1car_10hz', 0.2, 10_000, args.seed, 1.0)      # not measured
    run_stream(warm, InProcess(pipeline, Trackers({category: model}, intrinsics)), category)
    config = pipeline.config
    print(f'pipeline: {config.solver}, noise bound {config.noise_bound:g} px, certify_evaluations '
          f'{config.certify_evaluations} (config/params.yaml); {streams} streams of {duration:g} s per setting and '
          f'rate, seed {args.seed}', flush=True)
    results = {}
    for setting in settings:
        results[setting] = run_setting(setting, rates, streams, duration, args.seed, model, pipeline, category)
        if setting == BASELINE_SETTING and not args.no_baseline:
            results[f'{setting}{NO_HINT_SUFFIX}'] = run_setting(setting, rates, streams, duration, args.seed, model,
                                                                pipeline, category, hint=False)
        if not args.no_peer:
            results[f'{setting}{PNP_SUFFIX}'] = run_setting(setting, rates, streams, duration, args.seed, model,
                                                            pipeline, category, pnp=True)
    load_after = os.getloadavg()
    print()
    print(format_results(results))
    print('out: outlier rate; err: detections without an estimate (rejected or a solver failure); solve ms: per\n'
          'detection, median/p99; track ms: a frame\'s association and track updates (the frame without its\n'
          'solves), median/p99 of frames with detections; frame ms 99: association + solves + updates of a frame,\n'
          'p99; in period: frames done within 1/rate; load: busy time / stream time on this core; rot>30:\n'
          'published estimates with a rotation error > 30 deg (flagged by the solver\'s suspicion or the track\n'
          'check); IDSW: identity switches\n'
          'of the cars that never overlap another in the image / of all; mean: median shape error of the mean\n'
          'shape (the prior\'s centre), m; single: median single-frame shape error, m; fused 1s/5s: median over cars\n'
          'of the track\'s fused shape error 1 s / 5 s after the car\'s first detection, m; ratio: fused / single;\n'
          'per car: median over cars of fused / that car\'s own single-frame median up to then.')
    print('\nTargets (this in-process version; the node-level ones come with the node):')
    print('\n'.join(check_targets(results)))
    errors = {}
    for by_rate in results.values():
        for summary in by_rate.values():
            for message, count in summary['error_messages'].items():
                errors[message] = errors.get(message, 0) + count
    if errors:
        print('\nDetections without an estimate, by reason:')
        for message, count in sorted(errors.items(), key=lambda item: -item[1]):
            print(f'  {count:5d}  {message}')
    report = {
        **run_record(started, load_before, load_after), 'quick': args.quick, 'streams_per_rate': streams,
        'duration_s': duration, 'seed': args.seed, 'rates': rates,
        'seeds': 'stream j of setting S at rate r: generate_stream(seed = SeedSequence([seed, code(S), round(1000 r), '
                 'j]).generate_state(1)[0] & 0x7fffffff)',
        'setting_codes': SETTING_CODES, 'settings': SETTINGS, 'stream_options': STREAM_OPTIONS,
        'one_car_patterns': ONE_CAR_PATTERNS,
        'tracker': {k: v for k, v in vars(TrackerConfig()).items()},
        'pipeline': {'config': {k: v for k, v in vars(config).items() if k != 'intrinsics'},
                     'intrinsics': vars(config.intrinsics), 'ignored_parameters': ignored,
                     'timing': 'DetectionResult.solve_ms (the pipeline\'s perf_counter around the solve) and '
                               'perf_counter around the whole frame (association, process_detection, updates: '
                               'process_ms)'},
        'metrics': {'catastrophic_deg': CATASTROPHIC_DEG, 'fusion_ages_s': FUSION_AGES_S,
                    'shape_error': 'shape_estimator.evaluation.shape_error (mean keypoint distance, m)',
                    'identity_switches': 'shape_estimator.tracking.identity_switches on (frame, truth track id, '
                                         'track id); non-overlapping: cars whose visible keypoints\' true image '
                                         'boxes never intersect another car\'s'},
        'targets': TARGETS,
        'results': {name: {f'{rate:g}': summary for rate, summary in by_rate.items()}
                    for name, by_rate in results.items()},
    }
    written = write_results(path, report)
    print(f'\nwrote {written} ({time.perf_counter() - started:.0f} s)')
    return 0


def main_node(args, settings, rates, streams: int, duration: float, path: Path) -> int:
    import yaml

    from bench.bench_node_rate import ros_environment
    from bench.streams_node import StreamPeer
    env = ros_environment()                      # loopback-only DDS, before rclpy.init()
    load_before = os.getloadavg()
    started = time.perf_counter()
    values, ignored = shipped_node_parameters()
    models = shipped_models(values)
    category = values['default_category']
    model = models[category]
    intrinsics = StreamConfig(**STREAM_OPTIONS).intrinsics
    overrides = dict(model_files=[str(REPO_ROOT / f) for f in values['model_files']], input_type='point_cloud2',
                     fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy,
                     background_certify_evaluations=args.background_budget)
    for setting in args.overrides:
        name, separator, value = setting.partition('=')
        if not separator or not name:
            raise SystemExit(f'--set wants NAME=VALUE, got {setting!r}')
        overrides[name] = yaml.safe_load(value)
    print(f'node: config/params.yaml + {overrides}; {streams} streams of {duration:g} s per setting and rate, '
          f'seed {args.seed}; ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]}', flush=True)
    peer = StreamPeer()
    results = {}
    try:
        for setting in settings:
            results[setting] = run_setting_node(setting, rates, streams, duration, args.seed, model, peer, env,
                                                overrides, values['categories'], category)
    finally:
        peer.close()
    load_after = os.getloadavg()
    print()
    print(format_node_results(results))
    print('out: outlier rate; frames: sent at the stream\'s rate; answered: frames whose ~/estimates arrived;\n'
          'q-drop: frames the node\'s queue dropped (health report); lat: ~/estimates arrival - send, ms;\n'
          'certified: detections whose estimate or background certificate (~/certified) is certified; car: per\n'
          'car, share of its detections certified (min/median); gap: per car, the longest time without a\n'
          'certificate in its life (median/max over cars), s; gap>1s: cars with more than 1 s uncertified;\n'
          'rot>30, IDSW, single, fused: as in the in-process table; per car: fused / that car\'s own\n'
          'single-frame median up to then.')
    print('\nTargets:')
    print('\n'.join(check_node_targets(results)))
    report = {
        **run_record(started, load_before, load_after), 'quick': args.quick, 'streams_per_rate': streams,
        'duration_s': duration, 'seed': args.seed, 'rates': rates, 'mode': 'node',
        'node': {'command': 'python -m shape_estimator.node --params-file config/params.yaml + overrides',
                 'overrides': overrides, 'ignored_parameters': ignored},
        'setting_codes': SETTING_CODES, 'settings': SETTINGS, 'stream_options': STREAM_OPTIONS,
        'one_car_patterns': ONE_CAR_PATTERNS,
        'targets': {**TARGETS, **NODE_TARGETS},
        'results': {name: {f'{rate:g}': summary for rate, summary in by_rate.items()}
                    for name, by_rate in results.items()},
    }
    written = write_results(path, report)
    print(f'\nwrote {written} ({time.perf_counter() - started:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
