"""How much fusing a track's frames can gain at all: the information bound on the fused shape
against the single frames, on the car streams of bench_streams.

The product's target (bench_streams, test_tracking): the shape fused over a track is, 1 s and
5 s after the car first appears, at most half the median single-frame shape error of the
frames up to then (shape_estimator.evaluation.shape_error: mean keypoint distance, metres).
This bench asks whether ANY estimator can reach it on average, given the data and the prior.

Streams: shape_estimator.synth.generate_stream on config/models/car.yaml, the perspective
camera of bench_streams (1280 x 720, fx = fy = 1000, cx = 640, cy = 360, camera 1.5 m above the
road, pitched 5 deg), 1 px noise, 20 % outliers (uniform in the image), one car slot;
trajectories pass, turn, stop_and_go at 10 and 30 Hz, ``--seeds`` streams each, stream j drawn
from SeedSequence([seed, trajectory index, rate, round(1000 outliers), j]). Per stream the
first car detected for at least 5 s; its frames up to 5 s (and one period) after its first
detection. ``--cars N`` (N > 1): N car slots (bench_streams' 3cars_10hz for N = 3: trajectory
'mixed' unless ``--trajectories`` says otherwise), stream j from SeedSequence([..., j, N]), and
EVERY car of the stream detected for at least 5 s (:func:`car_windows`), each with its own
frames; the tracker then runs from the stream's first frame, and the JSON says per car how its
detections were associated (the tracks, identity switches, detections given to a track that
mostly holds another car) and what the published fused shape came from (the frames of the
track's last fusion, how many of them the car's own, their lag).

The bound, at the TRUE poses and shape. Frame f's true inliers (visible, not replaced by an
outlier) give the perspective reprojection Jacobian J_f = [J_pose | J_c]
(shape_estimator.perspective.image_jacobian) at the truth; with pixel noise sigma (the
stream's noise_px) its Fisher information is J_f^T J_f / sigma^2. The pose of each frame is a
nuisance parameter of its own, so the frame's information about the shape is the Schur
complement H_f = (J_c^T J_c - J_c^T J_pose (J_pose^T J_pose)^-1 J_pose^T J_c) / sigma^2 (the
pose marginalized; what perspective.shape_information computes), and the joint information of
frames sharing one shape is exactly sum_f H_f (the stacked joint Jacobian is block-diagonal in
the poses: test/test_fusion_bound.py checks it). The coefficients live on sum c = 1; everything
is written in an orthonormal basis U (K x K-1) of the directions sum d = 0. The prior is the
product's (CameraShapeSharp.prior_weight, tracking.fused_prior_weight): c ~ N(1/K, sigma_c^2 I),
sigma_c^2 = (K - 1) / (K^2 (K + 1)), restricted to sum c = 1: precision I / sigma_c^2 on U.

The posterior covariance P = (U^T (sum_f H_f) U + I / sigma_c^2)^-1 is the error covariance of
the ideal estimator in the Gaussian (linearized, unconstrained) approximation: its error c - c*
is N(0, P) on average over the data and the prior (the Bayesian Cramer-Rao / van Trees bound,
attained by the posterior mean of the linear-Gaussian model). The expected shape error is
E[shape_error(c* + U d, c*)], d ~ N(0, P), estimated with ``--draws`` draws (the same standard
normal draws for every fused estimate; each single frame its own draws), both as it is
('unconstrained') and with each draw projected onto the simplex ('simplex', in the JSON: no good
stand-in for the constraint, it moves correct draws too). 'truncated' ("simplex known") is the
estimator that knows c >= 0: the posterior mean of the same model with the prior truncated to
the simplex (what the tracker publishes, tracking.simplex_posterior_mean, here vectorized over
``--truncated-draws`` draws of the linearized data per frame; single frames on 8 frames of each
car spread over the age). One frame alone (its own H_f plus the prior) gives the ideal
single-frame error; its median over the frames up to an age is taken as the product measures it
(one realization per frame, the median over the frames, averaged over the draws). Per car and
age A (1 s, 5 s):

- ideal fused / ideal single: the fused error with all frames up to A over the median of the
  single-frame ideal errors of those frames (as the product measures: fused error at A over
  the median single-frame error up to A), what no estimator beats on average;
- ideal fused / actual single: over the median single-frame error of the shipped per-frame
  solver (EstimationPipeline with config/params.yaml, the track's prediction as a hint, as
  bench_streams' InProcess) on the same frames;
- measured: the product's own fused shape (Trackers with TrackerConfig()) over the actual
  single frames: the ratio bench_streams reports ('per car');
- ground plane: the same bound when the road plane is known in the camera frame (the cars
  drive on it, synth.car_pose): 'height' fixes the car origin's height above the road (the
  position's component along the road normal n: pose nuisance 5 dof), 'plane' also the car's
  up axis (rotation about n only: yaw, x, y; 3 dof). The nuisance Jacobian is J_pose A with A
  spanning the remaining pose directions.

Tables: medians over the cars of each trajectory x rate. ``--no-solver`` skips the shipped
solver and the tracker (the bound alone, seconds).

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/bench_fusion_bound.py [--quick]
        [--seeds 5] [--draws 2000] [--truncated-draws 32] [--trajectories pass,turn,stop_and_go,mixed]
        [--rates 10,30] [--cars 1] [--no-solver] [--json PATH]

Writes bench/results/fusion_bound.json (--quick: 2 seeds, 500 draws, 8 truncated draws,
fusion_bound_quick.json; --cars N > 1: fusion_bound_Ncars.json). A full run takes about 3
minutes on one core, as does ``--cars 3 --rates 10 --seeds 10`` (31 cars).
"""
from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # as the Makefile's RUN_ENV (before numpy)

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from bench.common import RESULTS_DIR, format_table, run_record, write_json  # noqa: E402
from shape_estimator.camera import Intrinsics  # noqa: E402
from shape_estimator.perspective import ImageModel, coefficient_variance, image_jacobian  # noqa: E402
from shape_estimator.tracking import gibbs_simplex_sweeps, sum_zero_basis  # noqa: E402

TRAJECTORIES = ('pass', 'turn', 'stop_and_go', 'mixed')
DEFAULT_TRAJECTORIES = ('pass', 'turn', 'stop_and_go')
RATES_HZ = (10.0, 30.0)
AGES_S = (1.0, 5.0)
OUTLIER_RATE = 0.2
DEFAULT_SEED = 16
DEFAULT_SEEDS, QUICK_SEEDS = 5, 2
DEFAULT_DRAWS, QUICK_DRAWS = 2000, 500
DEFAULT_TRUNCATED_DRAWS, QUICK_TRUNCATED_DRAWS = 32, 8
DURATION_S = 16.0          # long enough that a car of each stream is seen for 5 s
STREAM_OPTIONS = dict(camera='perspective', noise_px=1.0, missing_rate=0.0, outlier_region='image', cars=1)
VARIANTS = ('free', 'height', 'plane')   # pose nuisance: 6 dof; height above the road known; + up axis known
TARGET = 0.5


# ---------------------------------------------------------------------------- the bound
def nuisance_directions(variant: str, up=None) -> np.ndarray:
    """A (6 x m): the pose perturbations (omega, p) left free. 'free': all 6; 'height': the
    position moves only perpendicular to the road normal ``up`` (camera frame); 'plane': also
    the rotation only about ``up``."""
    if variant == 'free':
        return np.eye(6)
    up = np.asarray(up, dtype=float) / np.linalg.norm(up)
    complement = np.linalg.svd(np.eye(3) - np.outer(up, up))[0][:, :2]     # the road plane's directions
    rotation = np.eye(3) if variant == 'height' else up[:, None]
    if variant not in ('height', 'plane'):
        raise ValueError(variant)
    A = np.zeros((6, rotation.shape[1] + 2))
    A[:3, :rotation.shape[1]] = rotation
    A[3:, rotation.shape[1]:] = complement
    return A


def frame_jacobian(rotation, position, coefficients, basis, inliers, intrinsics: Intrinsics) -> np.ndarray:
    """(2 n, 6 + K) reprojection Jacobian of the n true inliers in (omega, p, c) at the given pose."""
    inliers = np.asarray(inliers, dtype=bool)
    return image_jacobian(np.asarray(rotation), np.asarray(position), np.asarray(coefficients),
                          basis[:, inliers, :], ImageModel(intrinsics))


def schur_information(jacobian: np.ndarray, U: np.ndarray, noise_px: float, A=None) -> np.ndarray:
    """(K-1 x K-1) a frame's information about the shape (in U), its pose marginalized:
    J_c^T (I - Pi_pose) J_c / sigma^2, J_c = J[:, 6:] U, Pi_pose the projector onto the columns
    of J[:, :6] A (A: the free pose directions, default all)."""
    pose = jacobian[:, :6] if A is None else jacobian[:, :6] @ A
    shape = jacobian[:, 6:] @ U
    q, r = np.linalg.qr(pose)
    keep = np.abs(np.diag(r)) > 1e-12 * max(np.abs(np.diag(r)).max(), 1e-300)
    q = q[:, keep]
    residual = shape - q @ (q.T @ shape)
    return residual.T @ residual / noise_px ** 2


def project_simplex(points: np.ndarray) -> np.ndarray:
    """Euclidean projection of each row onto {c >= 0, sum c = 1} (sort-based)."""
    points = np.atleast_2d(points)
    ordered = -np.sort(-points, axis=1)
    cumulative = np.cumsum(ordered, axis=1) - 1.0
    index = np.arange(1, points.shape[1] + 1)
    positive = ordered - cumulative / index > 0
    rho = points.shape[1] - 1 - np.argmax(positive[:, ::-1], axis=1)
    theta = cumulative[np.arange(len(points)), rho] / (rho + 1.0)
    return np.maximum(points - theta[:, None], 0.0)


def shape_errors(coefficients: np.ndarray, truth: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """shape_error (mean keypoint distance) of each row of ``coefficients`` (sum 1) against ``truth``."""
    delta = np.tensordot(coefficients - truth, basis, axes=1)            # (draws, N, 3)
    return np.linalg.norm(delta, axis=2).mean(axis=1)


def sample_errors(information: np.ndarray, truth: np.ndarray, basis: np.ndarray, U: np.ndarray,
                  normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unconstrained, simplex-projected) shape_error(c* + U d, c*) of the draws d ~ N(0,
    information^-1) made from the standard normal rows of ``normals`` (draws x K-1)."""
    covariance = np.linalg.inv(information)
    covariance = 0.5 * (covariance + covariance.T)
    draws = truth + (normals @ np.linalg.cholesky(covariance).T) @ U.T
    return shape_errors(draws, truth, basis), shape_errors(project_simplex(draws), truth, basis)


def expected_errors(information: np.ndarray, truth: np.ndarray, basis: np.ndarray, U: np.ndarray,
                    normals: np.ndarray) -> tuple[float, float]:
    """(unconstrained, simplex-projected) E[shape_error(c* + U d, c*)], d ~ N(0, information^-1)."""
    unconstrained, simplex = sample_errors(information, truth, basis, U, normals)
    return float(np.mean(unconstrained)), float(np.mean(simplex))


def truncated_errors(data_information: np.ndarray, truth: np.ndarray, basis: np.ndarray, U: np.ndarray,
                     rng: np.random.Generator, count: int, chains: int = 32, sweeps: int = 12,
                     burn_in: int = 4) -> np.ndarray:
    """(count,) shape errors of the ideal estimator that knows the simplex: the posterior mean
    of the product's model (the prior N(1/K, sigma_c^2 I) truncated to the simplex, as
    tracking.simplex_posterior_mean) for the linearized data at the truth. In x = U^T (c - 1/K)
    the data say g = J (x* + e), e ~ N(0, J^-1) (J = ``data_information``): the log-likelihood
    -x^T J x / 2 + g^T x; ``count`` draws of g, the posterior mean of each by a Gibbs sampler
    (``chains`` chains per draw from the projected Gaussian mean, whitened coordinates,
    Rao-Blackwellized: the conditionals' means averaged after ``burn_in`` of ``sweeps``)."""
    K = len(truth)
    centre = np.full(K, 1.0 / K)
    J = 0.5 * (data_information + data_information.T)
    values, vectors = np.linalg.eigh(J)
    root = vectors * np.sqrt(np.clip(values, 0.0, None))                   # root root^T = J
    g = (J @ (U.T @ (truth - centre)))[None] + rng.standard_normal((count, K - 1)) @ root.T
    return shape_errors(truncated_posterior_means(J, g, U, rng, chains, sweeps, burn_in), truth, basis)


def truncated_posterior_means(data_information: np.ndarray, g: np.ndarray, U: np.ndarray, rng: np.random.Generator,
                              chains: int = 32, sweeps: int = 12, burn_in: int = 4) -> np.ndarray:
    """(count, K) the means on the simplex of exp(-x^T (J + I / sigma_c^2) x / 2 + g^T x),
    x = U^T (c - 1/K), one per row of ``g`` (count, K-1), by the Gibbs sampler of
    tracking.simplex_posterior_mean vectorized over the rows."""
    K = U.shape[0]
    variance = coefficient_variance(K)
    centre = np.full(K, 1.0 / K)
    g = np.atleast_2d(g)
    count = len(g)
    precision = data_information + np.eye(K - 1) / variance
    L = np.linalg.cholesky(0.5 * (precision + precision.T))                # precision = L L^T
    mapping = U @ np.linalg.inv(L).T                                        # c = centre + mapping x, x ~ N(mu, I)
    mu = np.linalg.solve(L, g.T).T                                          # (count, K-1): L^-1 g
    start = project_simplex(centre + mu @ mapping.T)                        # the Gaussian means, on the simplex
    chain_means, _ = gibbs_simplex_sweeps(np.repeat(start, chains, axis=0), np.repeat(mu, chains, axis=0), U, L,
                                          rng, sweeps, burn_in)
    means = np.clip(chain_means.reshape(count, chains, K).mean(axis=1), 0.0, None)
    return means / means.sum(axis=1, keepdims=True)


def spread(count: int, total: int) -> np.ndarray:
    """Up to ``count`` indices spread evenly over range(total), the last included."""
    return np.unique(np.round(np.linspace(0, total - 1, min(count, total))).astype(int))


# ---------------------------------------------------------------------------- streams
def stream_options(cars: int = 1) -> dict:
    """The StreamConfig fields besides trajectory, rate, outliers and duration: STREAM_OPTIONS
    with ``cars`` car slots (bench_streams' STREAM_OPTIONS and, for cars > 1, its 3cars_10hz
    setting's cars)."""
    return dict(STREAM_OPTIONS, cars=int(cars))


def draw(model, trajectory: str, rate_hz: float, index: int, seed: int, duration_s: float = DURATION_S,
         cars: int = 1):
    from shape_estimator.synth import StreamConfig, generate_stream
    config = StreamConfig(trajectory=trajectory, rate_hz=rate_hz, outlier_rate=OUTLIER_RATE, duration_s=duration_s,
                          **stream_options(cars))
    entropy = [seed, TRAJECTORIES.index(trajectory), int(rate_hz), int(round(1000 * OUTLIER_RATE)), index]
    sequence = np.random.SeedSequence(entropy + ([int(cars)] if cars > 1 else []))     # one slot: as before
    return generate_stream(model, config, int(sequence.generate_state(1)[0] & 0x7FFFFFFF))


def car_windows(stream, last_age_s: float) -> list:
    """[(car id, [(frame, detection, age)])] of every car detected for at least ``last_age_s``
    (its last detection that long after its first), in the order of their first detections;
    each window the car's own detections (by the truth's track id) up to ``last_age_s`` plus
    one period after its first. Empty when no car is seen that long."""
    period = 1.0 / stream.config.rate_hz
    seen = {}
    for frame in stream.frames:
        for detection in frame.detections:
            seen.setdefault(detection.track_id, []).append((frame, detection))
    windows = []
    for car in sorted(seen, key=lambda c: seen[c][0][0].index):
        items = seen[car]
        first = items[0][0].time_s
        if items[-1][0].time_s - first >= last_age_s - 1e-9:
            windows.append((car, [(f, d, f.time_s - first) for f, d in items
                                  if f.time_s - first < last_age_s + period - 1e-9]))
    return windows


def at_age(window, age_s: float, period_s: float):
    """Index in the window of the first detection at age in [age_s, age_s + period), or None."""
    for index, (_, _, age) in enumerate(window):
        if age_s - 1e-9 <= age < age_s + period_s - 1e-9:
            return index
    return None


def bound_for_car(stream, window, U, normals, seed: int = 0, truncated_draws: int = 0,
                  truncated_frames: int = 8, variants=VARIANTS) -> dict:
    """The bound for one car's window (see the module docstring). Per frame: inliers and the
    ideal single-frame error per variant (unconstrained, simplex-projected). Per age: the ideal
    fused error per variant (draws from ``normals``), the single frames' median as the product
    measures it (the median over the frames of one realization each, averaged over the draws:
    each frame draws its own errors, independently) and the median of the frames' expected
    errors, the directions the data determine better than the prior; with ``truncated_draws``
    the same for the estimator that knows the simplex (:func:`truncated_errors`; fused, and the
    singles on ``truncated_frames`` frames spread over the age's frames), variants free and plane."""
    basis = stream.basis
    config = stream.config
    intrinsics = config.intrinsics
    noise = config.noise_px
    K = basis.shape[0]
    prior = np.eye(K - 1) / coefficient_variance(K)
    up = config.camera_rotation @ np.array([0.0, 0.0, 1.0])          # the road normal in the camera frame
    A = {variant: nuisance_directions(variant, up) for variant in variants}
    truth = window[0][1].truth.metric_coefficients
    informations = {variant: [] for variant in variants}
    samples = {variant: [] for variant in variants}                   # per frame (unconstrained, simplex) draws
    frames = []
    for frame, detection, age in window:
        t = detection.truth
        jacobian = frame_jacobian(t.rotation, t.position, t.metric_coefficients, basis, t.inliers, intrinsics)
        record = {'frame': frame.index, 'time_s': frame.time_s, 'age_s': age,
                  'inliers': int(np.count_nonzero(t.inliers)), 'depth_m': float(t.position[2])}
        own = np.random.default_rng([seed, 1, frame.index]).standard_normal(normals.shape)
        for variant in variants:
            information = schur_information(jacobian, U, noise, A[variant])
            informations[variant].append(information)
            drawn = sample_errors(information + prior, truth, basis, U, own)
            samples[variant].append(drawn)
            record[f'single_{variant}'] = (float(np.mean(drawn[0])), float(np.mean(drawn[1])))
        frames.append(record)
    period = 1.0 / config.rate_hz
    rng = np.random.default_rng([seed, 2, window[0][0].index])
    ages = {}
    for age_s in AGES_S:
        index = at_age(window, age_s, period)
        if index is None:
            continue
        entry = {'index': index, 'frames': index + 1}
        for variant in variants:
            data = np.sum(informations[variant][:index + 1], axis=0)
            entry[f'fused_{variant}'] = expected_errors(data + prior, truth, basis, U, normals)
            # directions the data determine better than the prior: eigenvalues of sigma_c^2 J_data above 1
            whitened = np.linalg.eigvalsh(data * coefficient_variance(K))
            entry[f'determined_{variant}'] = int(np.count_nonzero(whitened > 1.0))
            for which, slot in (('unconstrained', 0), ('simplex', 1)):
                stacked = np.array([drawn[slot] for drawn in samples[variant][:index + 1]])   # (frames, draws)
                entry[f'single_median_{variant}_{which}'] = float(np.mean(np.median(stacked, axis=0)))
                entry[f'single_median_of_means_{variant}_{which}'] = float(np.median(stacked.mean(axis=1)))
            if truncated_draws and variant in ('free', 'plane'):
                entry[f'fused_{variant}_truncated'] = float(np.mean(
                    truncated_errors(data, truth, basis, U, rng, truncated_draws)))
                chosen = spread(truncated_frames, index + 1)
                stacked = np.array([truncated_errors(informations[variant][i], truth, basis, U, rng, truncated_draws)
                                    for i in chosen])
                entry[f'single_median_{variant}_truncated'] = float(np.mean(np.median(stacked, axis=0)))
                entry[f'truncated_single_frames_{variant}'] = [int(i) for i in chosen]
        ages[f'{age_s:g}'] = entry
    prior_only = expected_errors(prior, truth, basis, U, normals)
    return {'frames': frames, 'ages': ages, 'prior_only': prior_only}


# ---------------------------------------------------------------------------- the shipped solver
def shipped_pipeline(intrinsics):
    from bench.bench_vs_pnp import shipped_models, shipped_node_parameters, shipped_pipeline_config
    from shape_estimator.pipeline import EstimationPipeline
    values, _ = shipped_node_parameters()
    models = shipped_models(values)
    category = values['default_category']
    return EstimationPipeline(models, shipped_pipeline_config(values, intrinsics)), models, category


def solved_windows(stream, windows, pipeline, models, category) -> dict:
    """The stream's frames through association, the pipeline (prediction as a hint) and the
    track's update, as bench_streams' InProcess: with one car slot from the first window's
    first detection, with several from the stream's first frame (the other cars' tracks exist,
    as in bench_streams), to the last window's end. Per car of ``windows`` ({car: window}
    pairs as :func:`car_windows`), per window detection: the single-frame error and the fused
    error of the track this detection was associated to (the shape that track publishes with
    it; NaN when untracked or before a fusion), and what explains it: the track, whether the
    frame entered the track's fusion (its status, the solver's suspicion), the frames the
    track's last fusion held (``fused_frames``) and how many of them are this car's
    (``fused_own``), and the lag of the newest of them (``fused_lag_s``). Per car also the
    association over its window: the tracks it had, identity switches, untracked detections,
    and ``wrong_track``: detections associated to a track whose detections (over the whole
    run) are mostly another car's."""
    from shape_estimator.detections import Detection, Frame
    from shape_estimator.evaluation import shape_error
    from shape_estimator.tracking import TrackerConfig, Trackers
    trackers = Trackers(models, pipeline.config.intrinsics, TrackerConfig())
    basis = stream.basis
    first = 0 if stream.config.cars > 1 else min(window[0][0].index for _, window in windows)
    last = max(window[-1][0].index for _, window in windows)
    wanted = dict(windows)
    records = {car: {} for car in wanted}
    holders = {}                                      # track id -> {truth car: detections}
    fused_by = {}                                     # (track id, stamp_s) -> the car whose frame entered its fusion
    for frame in stream.frames[first:last + 1]:
        stamp_ns = int(round(frame.time_s * 1e9))
        message = Frame(stamp_ns, 'camera_optical_frame',
                        [Detection.create(category, d.keypoints, d.weights, d.detection_id) for d in frame.detections])
        cars = {d.detection_id: d for d in frame.detections}
        for detection, track in trackers.associate(stamp_ns, message.detections):
            item = cars[detection.index]
            hypothesis = track.prediction(stamp_ns) if track is not None else None
            if hypothesis is not None:
                detection = replace(detection, hints=(hypothesis,))
            result = pipeline.process_detection(detection)
            estimate = result.camera if result.ok else None
            fused, update = None, None
            if track is not None:
                counts = holders.setdefault(track.track_id, {})
                counts[item.track_id] = counts.get(item.track_id, 0) + 1
                update = trackers.update(track, stamp_ns, estimate)
                fused = update.fused_coefficients
                if update.fused:
                    fused_by[(track.track_id, float(stamp_ns) * 1e-9)] = item.track_id    # the term's stamp_s
            if item.track_id not in wanted:
                continue
            truth = item.truth.metric_coefficients
            single = shape_error(estimate.coefficients, truth, basis) if estimate is not None else float('nan')
            terms = [] if track is None or track.fusion is None else [t.stamp_s for t in track.fusion.terms]
            records[item.track_id][frame.index] = {
                'actual_single': single,
                'actual_fused': shape_error(fused, truth, basis) if fused is not None else float('nan'),
                'actual_track': None if track is None else track.track_id,
                'actual_entered_fusion': bool(update is not None and update.fused),
                'actual_status': '' if update is None else update.status,
                'actual_suspect': '' if estimate is None else estimate.suspect,
                'fused_frames': len(terms),
                'fused_own': sum(1 for s in terms if fused_by.get((track.track_id, s)) == item.track_id),
                'fused_lag_s': frame.time_s - max(terms) if terms else float('nan')}
    majority = {track: max(counts, key=counts.get) for track, counts in holders.items()}
    missing = {'actual_single': float('nan'), 'actual_fused': float('nan'), 'actual_track': None,
               'actual_entered_fusion': False, 'actual_status': '', 'actual_suspect': '', 'fused_frames': 0,
               'fused_own': 0, 'fused_lag_s': float('nan')}
    out = {}
    for car, window in windows:
        frames = [records[car].get(frame.index, missing) for frame, _, _ in window]
        tracks = [f['actual_track'] for f in frames]
        used = [t for t in tracks if t is not None]
        out[car] = {'frames': frames, 'association': {
            'detections': len(frames), 'untracked': sum(t is None for t in tracks),
            'tracks': list(dict.fromkeys(used)),
            'switches': sum(1 for a, b in zip(used, used[1:]) if a != b),
            'wrong_track': sum(1 for t in used if majority[t] != car),
            'entered_fusion': sum(f['actual_entered_fusion'] for f in frames),
            'inconsistent': sum(1 for f in frames if f['actual_status']),
            'suspect': sum(1 for f in frames if f['actual_suspect']),
            'failed': sum(1 for f in frames if not np.isfinite(f['actual_single']))}}
    return out


# ---------------------------------------------------------------------------- report
def columns(frames: list) -> dict:
    """The per-frame records as one list per field (floats to 5 significant digits)."""
    def compact(value):
        if isinstance(value, (tuple, list)):
            return [compact(v) for v in value]
        return float(f'{value:.5g}') if isinstance(value, float) and np.isfinite(value) else value
    return {key: [compact(frame.get(key)) for frame in frames] for key in frames[0]} if frames else {}


def write_results(path, report) -> Path:
    """common.write_json, then every list of plain values on one line (as bench_vs_pnp)."""
    import re
    written = write_json(path, report)
    text = re.sub(r'\[[^\[\]{}]*\]', lambda match: re.sub(r'\s*\n\s*', ' ', match.group(0))
                  .replace('[ ', '[').replace(' ]', ']'), written.read_text())
    written.write_text(text)
    return written


def _median(values):
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(values)) if values else float('nan')


def _f(value, digits=2):
    return '-' if value is None or not np.isfinite(value) else f'{value:.{digits}f}'


def car_ratios(car: dict) -> dict:
    """The ratios of one car per age (see the module docstring)."""
    ratios = {}
    for age, entry in car['ages'].items():
        r = {}
        for variant in VARIANTS:
            for which, slot in (('unconstrained', 0), ('simplex', 1)):
                fused = entry[f'fused_{variant}'][slot]
                r[f'ideal_{variant}_{which}'] = fused / entry[f'single_median_{variant}_{which}']
                if 'actual_single_median' in entry:
                    r[f'ideal_{variant}_{which}_over_actual'] = fused / entry['actual_single_median']
        for variant in ('free', 'plane'):
            if f'fused_{variant}_truncated' in entry:
                fused = entry[f'fused_{variant}_truncated']
                r[f'ideal_{variant}_truncated'] = fused / entry[f'single_median_{variant}_truncated']
                if 'actual_single_median' in entry:
                    r[f'ideal_{variant}_truncated_over_actual'] = fused / entry['actual_single_median']
        if 'actual_fused' in entry:
            r['measured'] = entry['actual_fused'] / entry['actual_single_median']
        ratios[age] = r
    return ratios


def attach_solved(result: dict, solved: dict, diagnostics: bool = False) -> None:
    """Join a car's :func:`solved_windows` entry to its bound (:func:`bound_for_car`): per frame
    the actual single and fused errors, per age the single frames' median and the fused error
    there; with ``diagnostics`` also the association and fusion records (per frame, per age:
    the frames the fusion held and this car's share of them, the frames that entered it, the
    fusion's lag; per car: the association counts)."""
    for frame, record in zip(result['frames'], solved['frames']):
        frame['actual_single'], frame['actual_fused'] = record['actual_single'], record['actual_fused']
        if diagnostics:
            frame.update({k: v for k, v in record.items() if k not in frame})
    for entry in result['ages'].values():
        upto = result['frames'][:entry['index'] + 1]
        entry['actual_single_median'] = _median([f['actual_single'] for f in upto])
        entry['actual_fused'] = upto[-1]['actual_fused']
        if diagnostics:
            own = solved['frames'][:entry['index'] + 1]
            entry.update({'actual_fused_frames': own[-1]['fused_frames'], 'actual_fused_own': own[-1]['fused_own'],
                          'actual_fused_lag_s': own[-1]['fused_lag_s'],
                          'actual_entered_fusion': sum(f['actual_entered_fusion'] for f in own)})
    if diagnostics:
        result['association'] = solved['association']


def tracker_summary(chosen: list) -> dict:
    """Over the cars of a group (with the solver's diagnostics): the association counts, and
    per age the medians of the fusion's frames against the car's detections, the tracker's
    fused error over the bound's (ideal fused, Gaussian and simplex known)."""
    counts = {key: int(sum(c['association'][key] for c in chosen))
              for key in ('detections', 'untracked', 'switches', 'wrong_track', 'entered_fusion', 'inconsistent',
                          'suspect', 'failed')}
    counts['cars_with_wrong_track'] = sum(1 for c in chosen if c['association']['wrong_track'])
    counts['cars_with_switches'] = sum(1 for c in chosen if c['association']['switches'])
    out = {'association': counts}
    for age in (f'{a:g}' for a in AGES_S):
        entries = [c['ages'][age] for c in chosen if age in c['ages']]
        out[age] = {
            'detections': _median([e['frames'] for e in entries]),
            'fused_frames': _median([e['actual_fused_frames'] for e in entries]),
            'fused_own': _median([e['actual_fused_own'] for e in entries]),
            'entered_fusion': _median([e['actual_entered_fusion'] for e in entries]),
            'fused_lag_s': _median([e['actual_fused_lag_s'] for e in entries]),
            'fused_over_ideal_fused': _median([e['actual_fused'] / e['fused_free'][0] for e in entries]),
            'fused_over_ideal_fused_truncated': _median([e['actual_fused'] / e.get('fused_free_truncated', np.nan)
                                                         for e in entries]),
            'measured_over_ideal_ratio': _median([c['ratios'][age]['measured']
                                                  / c['ratios'][age]['ideal_free_unconstrained']
                                                  for c in chosen if age in c['ratios']])}
    return out


def car_groups(cars, trajectories, rates):
    """(name, cars) of each trajectory x rate that has cars, then ('all', every car)."""
    for trajectory, rate in [(t, r) for t in trajectories for r in rates] + [('all', None)]:
        chosen = [c for c in cars if (trajectory == 'all' or c['trajectory'] == trajectory)
                  and (rate is None or c['rate_hz'] == rate)]
        if chosen:
            yield (trajectory if rate is None else f'{trajectory} {rate:g} Hz'), chosen


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seeds', type=int, default=None, help=f'streams per trajectory and rate (default {DEFAULT_SEEDS})')
    parser.add_argument('--draws', type=int, default=None, help=f'posterior draws (default {DEFAULT_DRAWS})')
    parser.add_argument('--trajectories', default=None,
                        help=f'comma-separated subset of {",".join(TRAJECTORIES)} (default '
                             f'{",".join(DEFAULT_TRAJECTORIES)}; with --cars > 1: mixed)')
    parser.add_argument('--cars', type=int, default=1,
                        help='car slots per stream (default 1: the first car seen for 5 s of each stream; more: '
                             'every car seen for 5 s, the association and fusion per car in the JSON)')
    parser.add_argument('--rates', default=','.join(f'{r:g}' for r in RATES_HZ), help='frame rates, Hz')
    parser.add_argument('--truncated-draws', type=int, default=None,
                        help=f'data draws per frame of the estimator that knows the simplex (default '
                             f'{DEFAULT_TRUNCATED_DRAWS}; 0: skip)')
    parser.add_argument('--seed', type=int, default=DEFAULT_SEED)
    parser.add_argument('--no-solver', action='store_true', help='the bound only (no shipped solver, no tracker)')
    parser.add_argument('--quick', action='store_true', help=f'{QUICK_SEEDS} seeds, {QUICK_DRAWS} draws')
    parser.add_argument('--json', default=None)
    args = parser.parse_args(argv)
    seeds = args.seeds if args.seeds is not None else QUICK_SEEDS if args.quick else DEFAULT_SEEDS
    draws = args.draws if args.draws is not None else QUICK_DRAWS if args.quick else DEFAULT_DRAWS
    truncated_draws = (args.truncated_draws if args.truncated_draws is not None
                       else QUICK_TRUNCATED_DRAWS if args.quick else DEFAULT_TRUNCATED_DRAWS)
    if args.cars < 1:
        raise SystemExit(f'--cars: expected a positive integer, got {args.cars}')
    several = args.cars > 1
    names = (args.trajectories if args.trajectories is not None
             else 'mixed' if several else ','.join(DEFAULT_TRAJECTORIES))
    trajectories = [t.strip() for t in names.split(',') if t.strip()]
    if not trajectories or any(t not in TRAJECTORIES for t in trajectories):
        raise SystemExit(f'--trajectories: choose from {", ".join(TRAJECTORIES)}')
    try:
        rates = [float(r) for r in args.rates.split(',') if r.strip()]
    except ValueError:
        raise SystemExit(f'--rates: expected numbers, got {args.rates!r}') from None
    stem = 'fusion_bound' + (f'_{args.cars}cars' if several else '')
    path = Path(args.json) if args.json else RESULTS_DIR / (f'{stem}_quick.json' if args.quick else f'{stem}.json')
    from shape_estimator.models import load_model
    from shape_estimator.resources import resolve_share_path
    from shape_estimator.synth import StreamConfig
    started = time.perf_counter()
    load_before = os.getloadavg()
    model = load_model(resolve_share_path('config/models/car.yaml'))
    K = model.num_shapes
    U = sum_zero_basis(K)
    normals = np.random.default_rng(args.seed).standard_normal((draws, K - 1))
    intrinsics = StreamConfig(**stream_options(args.cars)).intrinsics
    solver = None if args.no_solver else shipped_pipeline(intrinsics)
    cars, skipped, compact = [], [], []
    for trajectory in trajectories:
        for rate in rates:
            for index in range(seeds):
                stream = draw(model, trajectory, rate, index, args.seed, cars=args.cars)
                windows = car_windows(stream, max(AGES_S))
                if not several:
                    windows = windows[:1]                 # one slot: the first car seen that long
                info = {'trajectory': trajectory, 'rate_hz': rate, 'index': index, 'seed': stream.seed}
                if not windows:
                    skipped.append(info)
                    continue
                solved = solved_windows(stream, windows, *solver) if solver is not None else {}
                for car, window in windows:
                    result = bound_for_car(stream, window, U, normals, args.seed, truncated_draws)
                    result.update(info, car=car, pattern=stream.cars[car].pattern,
                                  mean_shape_error_m=float(np.mean(shape_errors(np.full((1, K), 1.0 / K),
                                                                                stream.cars[car].metric_coefficients,
                                                                                stream.basis))))
                    if solver is not None:
                        attach_solved(result, solved[car], several)
                    result['ratios'] = car_ratios(result)
                    cars.append(result)
                    compact.append(dict(result, frames=columns(result['frames'])))
                    r1, r5 = result['ratios'].get('1', {}), result['ratios'].get('5', {})
                    print(f'  {trajectory:11s} {rate:4g} Hz #{index}' + (f' car {car}' if several else '') +
                          f': ideal fused/single 1 s {_f(r1.get("ideal_free_unconstrained"))}, 5 s '
                          f'{_f(r5.get("ideal_free_unconstrained"))}'
                          + (f'; measured {_f(r1.get("measured"))} / {_f(r5.get("measured"))}' if solver else '')
                          + (f'; wrong track {result["association"]["wrong_track"]}, switches '
                             f'{result["association"]["switches"]}' if several and solver else '')
                          + f' ({time.perf_counter() - started:.0f} s)', flush=True)
    table = {}
    rows = []
    for name, chosen in car_groups(cars, trajectories, rates):
        summary = {'cars': len(chosen)}
        for age in (f'{a:g}' for a in AGES_S):
            keys = sorted({k for c in chosen for k in c['ratios'].get(age, {})})
            summary[age] = {k: _median([c['ratios'][age].get(k, float('nan')) for c in chosen if age in c['ratios']])
                            for k in keys}
            summary[age].update({
                'ideal_fused_m': _median([c['ages'][age]['fused_free'][0] for c in chosen if age in c['ages']]),
                'ideal_single_m': _median([c['ages'][age]['single_median_free_unconstrained']
                                           for c in chosen if age in c['ages']]),
                'actual_single_m': _median([c['ages'][age].get('actual_single_median', float('nan'))
                                            for c in chosen if age in c['ages']]),
                'determined_free': _median([c['ages'][age]['determined_free'] for c in chosen if age in c['ages']]),
                'ideal_fused_truncated_m': _median([c['ages'][age].get('fused_free_truncated', float('nan'))
                                                    for c in chosen if age in c['ages']]),
                'ideal_single_truncated_m': _median([c['ages'][age].get('single_median_free_truncated', float('nan'))
                                                     for c in chosen if age in c['ages']]),
                'actual_fused_m': _median([c['ages'][age].get('actual_fused', float('nan'))
                                           for c in chosen if age in c['ages']]),
                'determined_plane': _median([c['ages'][age]['determined_plane'] for c in chosen if age in c['ages']]),
                'share_at_most_target': {k: float(np.mean([c['ratios'][age].get(k, np.inf) <= TARGET
                                                           for c in chosen if age in c['ratios']])) for k in keys}})
        if several and solver is not None:
            summary['tracker'] = tracker_summary(chosen)
        table[name] = summary
        s1, s5 = summary['1'], summary['5']

        def pair(key):
            return f'{_f(s1.get(key))} / {_f(s5.get(key))}'
        rows.append([name, str(len(chosen)), f'{_f(s1["ideal_single_m"], 3)} / {_f(s1["actual_single_m"], 3)}',
                     pair('ideal_free_unconstrained'), pair('ideal_free_truncated'),
                     pair('ideal_free_unconstrained_over_actual'), pair('ideal_height_unconstrained'),
                     pair('ideal_plane_unconstrained'), pair('ideal_plane_truncated'),
                     pair('ideal_plane_unconstrained_over_actual'), pair('measured')])
    print()
    print(format_table(['all cars', 'ideal÷ideal', 'simplex known', 'ideal÷actual', 'simplex known÷actual',
                        'plane known', 'plane÷actual', 'measured'],
                       [[f'share <= {TARGET} after {age} s'] + [f'{100 * table["all"][age]["share_at_most_target"].get(k, 0):.0f} %'
                         for k in ('ideal_free_unconstrained', 'ideal_free_truncated',
                                   'ideal_free_unconstrained_over_actual', 'ideal_free_truncated_over_actual',
                                   'ideal_plane_unconstrained', 'ideal_plane_unconstrained_over_actual', 'measured')]
                        for age in ('1', '5')] if 'all' in table else []))
    print()
    print(format_table(['trajectory rate', 'cars', 'single m ideal / actual', 'ideal÷ideal', 'simplex known',
                        'ideal÷actual', 'height known', 'plane known', 'plane, simplex known', 'plane÷actual',
                        'measured'], rows))
    print('Ratios after 1 s / 5 s, medians over the cars. ideal÷ideal: the ideal fused error over the ideal\n'
          'single frames\' median up to then (Gaussian, unconstrained); simplex known: the same for the posterior\n'
          'mean of the prior truncated to the simplex; ideal÷actual: the ideal fused error over the shipped\n'
          'solver\'s single-frame median; height / plane known: ideal÷ideal with the car\'s height above the road /\n'
          'the road plane (height and up axis) known; measured: the tracker\'s fused shape over the actual single\n'
          f'frames. single m: median single-frame error after 1 s, ideal / shipped solver. Target: at most {TARGET}.')
    if several and solver is not None:
        tracker_rows = []
        for name, summary in table.items():
            t = summary['tracker']
            a = t['association']
            tracker_rows.append([name, str(summary['cars']), str(a['detections']),
                                 f'{a["wrong_track"]} ({a["cars_with_wrong_track"]} cars)',
                                 f'{a["switches"]} ({a["cars_with_switches"]} cars)', str(a['untracked']),
                                 f'{_f(t["1"]["fused_own"], 0)} of {_f(t["1"]["detections"], 0)} / '
                                 f'{_f(t["5"]["fused_own"], 0)} of {_f(t["5"]["detections"], 0)}',
                                 f'{_f(t["1"]["fused_lag_s"])} / {_f(t["5"]["fused_lag_s"])}',
                                 f'{_f(t["1"]["fused_over_ideal_fused_truncated"])} / '
                                 f'{_f(t["5"]["fused_over_ideal_fused_truncated"])}',
                                 f'{_f(t["1"]["measured_over_ideal_ratio"])} / '
                                 f'{_f(t["5"]["measured_over_ideal_ratio"])}'])
        print()
        print(format_table(['trajectory rate', 'cars', 'detections', 'wrong track', 'switches', 'untracked',
                            'own frames fused 1 s / 5 s', 'fusion lag s', 'fused ÷ bound', 'measured ÷ ideal÷ideal'],
                           tracker_rows))
        print('Per car over its window (up to 5 s): detections associated to a track whose detections are mostly\n'
              'another car\'s, identity switches, untracked detections; medians over the cars: of the detections up\n'
              'to 1 s / 5 s, the ones in the fusion the published shape came from, its newest frame\'s lag; the\n'
              'tracker\'s fused error over the ideal fused error (simplex known); the measured ratio over\n'
              'ideal÷ideal.')
    report = {
        **run_record(started, load_before), 'quick': args.quick,
        'parameters': {'seed': args.seed, 'seeds': seeds, 'draws': draws, 'trajectories': trajectories,
                       'truncated_draws': truncated_draws, 'rates_hz': rates, 'ages_s': list(AGES_S), 'outlier_rate': OUTLIER_RATE,
                       'duration_s': DURATION_S, 'stream_options': stream_options(args.cars),
                       'variants': list(VARIANTS),
                       'num_shapes': K, 'coefficient_variance': coefficient_variance(K),
                       'solver': None if solver is None else 'EstimationPipeline(config/params.yaml) + Trackers',
                       'target': TARGET},
        'summary': table, 'skipped_streams': skipped,
        'cars': compact,
    }
    written = write_results(path, report)
    print(f'\nwrote {written} ({time.perf_counter() - started:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
