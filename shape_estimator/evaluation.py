"""Evaluation of estimates against ground truth: matching, metrics, report (no ROS).

Inputs are value types built by the tools: :class:`TruthFrame` (from the ground-truth topic of
a bag synthesized by ``shape-bag synth``) and :class:`EstimatedFrame` (from the node's output
messages, or from :class:`shape_estimator.pipeline.FrameResult` via :func:`estimated_frame`
when the estimator runs in-process).

Matching: an estimate belongs to the truth frame with the same stamp (``tolerance_ns`` 0:
exact, as for header-stamped inputs whose stamp the node carries through; a positive
tolerance takes the nearest unused estimate within it, for header-less inputs timed by
their bag timestamps). Within a frame, detections match by position (input order: the node
reports entry i of every output for input detection i). A truth frame without an estimate
counts as *missing*; its detections are reported with status 'missing' and no errors, so that
a bag with gaps is evaluated rather than refused.

Metrics, per detection (Sec. 7 of Yang & Carlone 2020):
- rotation error: the geodesic angle between estimated and true rotation, degrees;
- translation error: |p - p*| in metres when both positions are metric (camera optical
  frame), else the image-plane error |(t_u, t_v) - t*| in pixels (eq. (15)) when the truth has
  a weak-perspective translation;
- shape error: "mean l2 distance between the reconstructed shape and the ground-truth shape"
  (Sec. 7.1, Fig. 1 and 2), in model units, for the metric shapes S(c / sum c) of eq. (9):
  scale-free, as the weak-perspective coefficients absorb the scale (the pipeline's
  'normalized' convention);
- coefficient error: |c / sum c - c* / sum c*|_2;
- inlier precision and recall of the estimated inlier set against the keypoints that were
  measured at their true position, both among the observed keypoints (when the estimate
  carries per-keypoint inliers);
- certified: the certificate of Theorem 8 (level OK); latency and solve time in ms.

Streams (truth detections with the object's persistent ``track_id``, frames listing the
objects on the road that gave no detection): an entry of the node's ~/certified (the
``certificate_frames``) belongs to the truth detection with its index in the frame whose estimate
has its stamp, when it names the track that estimate gave the detection; :func:`track_report`
gives per true object and in total the frames on the road, detected, estimated and certified
(:func:`is_certified`), the first certificate after the first detection and the largest gap
between two certified frames, rotation errors, the estimator's track ids and identity switches
(shape_estimator.tracking.identity_switches), and the fused shape error after 1 s and 5 s
(:func:`fused_after`) against the single frames'.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from .rotations import rotation_angle_deg

STATUSES = ('certified', 'uncertified', 'failed', 'missing')
PERCENTILES = (50, 90, 99)
ERROR_METRICS = ('rotation_error_deg', 'translation_error_m', 'translation_error_px', 'shape_error',
                 'coefficient_error')


class EvaluationError(ValueError):
    """Unusable evaluation input; the message names the frame and field."""


def _array(value, shape=None, dtype=float, what='value'):
    if value is None:
        return None
    array = np.asarray(value, dtype=dtype)
    if shape is not None and array.shape != shape:
        raise EvaluationError(f'{what}: expected shape {shape}, got {array.shape}')
    return array


# ---------------------------------------------------------------------------- value types
@dataclass(frozen=True)
class TruthDetection:
    """The truth about one detection. rotation: model -> camera; position (3,): metric, camera
    optical frame (None without a metric camera); translation_px (2,): weak-perspective image
    translation of eq. (15) (the weak-perspective approximation under full perspective);
    inliers (N,): the keypoint was measured at its true image position; observed (N,): it was
    measured at all (False for missing keypoints, which count neither way); track_id: the
    object's persistent id across frames (streams; None for independent views)."""

    index: int
    category: str
    rotation: np.ndarray
    coefficients: np.ndarray
    position: np.ndarray | None = None
    translation_px: np.ndarray | None = None
    inliers: np.ndarray | None = None
    observed: np.ndarray | None = None
    track_id: int | None = None

    def to_dict(self) -> dict:
        extra = {} if self.track_id is None else {'track_id': int(self.track_id)}
        return {'index': self.index, 'category': self.category,
                'rotation': np.asarray(self.rotation).tolist(),
                'coefficients': np.asarray(self.coefficients).tolist(),
                'position': None if self.position is None else np.asarray(self.position).tolist(),
                'translation_px': None if self.translation_px is None else np.asarray(self.translation_px).tolist(),
                'inliers': None if self.inliers is None else [bool(v) for v in self.inliers],
                'observed': None if self.observed is None else [bool(v) for v in self.observed], **extra}

    @classmethod
    def from_dict(cls, data: Mapping, where: str = 'detection') -> 'TruthDetection':
        try:
            return cls(index=int(data['index']), category=str(data['category']),
                       rotation=_array(data['rotation'], (3, 3), what=f'{where}.rotation'),
                       coefficients=_array(data['coefficients'], what=f'{where}.coefficients'),
                       position=_array(data.get('position'), (3,), what=f'{where}.position'),
                       translation_px=_array(data.get('translation_px'), (2,), what=f'{where}.translation_px'),
                       inliers=_array(data.get('inliers'), dtype=bool, what=f'{where}.inliers'),
                       observed=_array(data.get('observed'), dtype=bool, what=f'{where}.observed'),
                       track_id=None if data.get('track_id') is None else int(data['track_id']))
        except KeyError as error:
            raise EvaluationError(f'{where}: missing field {error.args[0]!r}') from None
        except (TypeError, ValueError) as error:
            if isinstance(error, EvaluationError):
                raise
            raise EvaluationError(f'{where}: {error}') from None


@dataclass(frozen=True)
class TruthFrame:
    """One synthesized frame: its stamp (the input's header stamp, or the bag timestamp of a
    header-less input), its number in the sequence, the scene's outlier rate, the detections;
    in a stream, ``undetected``: the track ids of the objects in the scene that gave no
    detection in this frame (None for independent views)."""

    stamp_ns: int
    frame: int
    outlier_rate: float
    detections: tuple = ()
    models: Mapping = field(default_factory=dict)   # category -> model file, as synthesized
    undetected: tuple | None = None

    def to_dict(self) -> dict:
        data = {'stamp_ns': int(self.stamp_ns), 'frame': int(self.frame), 'outlier_rate': float(self.outlier_rate),
                'models': dict(self.models), 'detections': [d.to_dict() for d in self.detections]}
        if self.undetected is not None:
            data['undetected'] = [int(t) for t in self.undetected]
        return data

    @classmethod
    def from_dict(cls, data: Mapping) -> 'TruthFrame':
        where = f'truth frame {data.get("frame", "?")}' if isinstance(data, Mapping) else 'truth frame'
        if not isinstance(data, Mapping):
            raise EvaluationError(f'{where}: expected a JSON object')
        try:
            detections = tuple(TruthDetection.from_dict(d, f'{where}, detection {i}')
                               for i, d in enumerate(data['detections']))
            return cls(stamp_ns=int(data['stamp_ns']), frame=int(data['frame']),
                       outlier_rate=float(data['outlier_rate']), detections=detections,
                       models=dict(data.get('models') or {}),
                       undetected=(None if data.get('undetected') is None
                                   else tuple(int(t) for t in data['undetected'])))
        except KeyError as error:
            raise EvaluationError(f'{where}: missing field {error.args[0]!r}') from None


@dataclass(frozen=True)
class EstimatedDetection:
    """What the estimator said about one detection. ``failed``: rejected or solver failure
    (ERROR status; no pose). position: metric when ``metric``, else (t_u, t_v, 0) pixels.
    coefficients: any positive scaling (compared after normalization). inliers: (N,) bool
    when the estimator reports which keypoints it kept; inlier_count otherwise. track_id: the
    estimator's track of the detection ('' untracked); fused_coefficients: that track's fused
    shape (any positive scaling); fused_rotation, fused_position: the frame's pose at that
    shape (None without one)."""

    index: int
    failed: bool
    certified: bool = False
    message: str = ''
    rotation: np.ndarray | None = None
    position: np.ndarray | None = None
    metric: bool = False
    coefficients: np.ndarray | None = None
    relative_gap: float = float('nan')
    solve_ms: float = float('nan')
    inliers: np.ndarray | None = None
    inlier_count: int | None = None
    track_id: str = ''
    fused_coefficients: np.ndarray | None = None
    fused_rotation: np.ndarray | None = None     # the pose at the track's fused shape (metric only)
    fused_position: np.ndarray | None = None


@dataclass(frozen=True)
class EstimatedFrame:
    """All outputs for one input frame. latency_ms: input to output (NaN when unknown)."""

    stamp_ns: int
    detections: tuple = ()
    latency_ms: float = float('nan')


def estimated_frame(result, stamp_ns: int | None = None) -> EstimatedFrame:
    """From a pipeline FrameResult (offline evaluation); latency = the frame's processing time."""
    detections = []
    for item in result.results:
        if not item.ok:
            detections.append(EstimatedDetection(index=item.index, failed=True, message=item.error,
                                                 solve_ms=item.solve_ms, track_id=item.track_id))
            continue
        estimate = item.estimate
        inliers = None if estimate.inliers is None else np.asarray(estimate.inliers, dtype=bool)
        detections.append(EstimatedDetection(
            index=item.index, failed=False, certified=item.certified,
            message=estimate.certificate.reason, rotation=item.rotation, position=np.asarray(item.position),
            metric=item.metric, coefficients=np.asarray(item.coefficients),
            relative_gap=float(estimate.certificate.relative_gap), solve_ms=item.solve_ms,
            inliers=inliers, inlier_count=item.inliers, track_id=item.track_id,
            fused_coefficients=None if item.fused_coefficients is None else np.asarray(item.fused_coefficients),
            fused_rotation=(None if item.fused_quaternion is None
                            else Rotation.from_quat(item.fused_quaternion).as_matrix()),
            fused_position=None if item.fused_position is None else np.asarray(item.fused_position)))
    stamp = result.stamp_ns if stamp_ns is None else stamp_ns
    return EstimatedFrame(int(stamp), tuple(detections), float(result.process_ms))


# ---------------------------------------------------------------------------- metrics
def normalized_coefficients(coefficients) -> np.ndarray:
    """c / sum(c): the convex weights of an exemplar model (the scale removed)."""
    coefficients = np.asarray(coefficients, dtype=float)
    total = coefficients.sum()
    if not (np.isfinite(total) and total > 0):
        return np.full_like(coefficients, np.nan)
    return coefficients / total


def shape_error(estimated_coefficients, true_coefficients, shapes) -> float:
    """Mean over keypoints of |S_i(c / sum c) - S_i(c* / sum c*)| in model units (eq. (9))."""
    shapes = np.asarray(shapes, dtype=float)
    estimated = np.tensordot(normalized_coefficients(estimated_coefficients), shapes, axes=1)
    true = np.tensordot(normalized_coefficients(true_coefficients), shapes, axes=1)
    return float(np.mean(np.linalg.norm(estimated - true, axis=1)))


def coefficient_error(estimated_coefficients, true_coefficients) -> float:
    return float(np.linalg.norm(normalized_coefficients(estimated_coefficients)
                                - normalized_coefficients(true_coefficients)))


def inlier_precision_recall(estimated_inliers, true_inliers) -> tuple[float, float]:
    """Precision |E & T| / |E| and recall |E & T| / |T| (NaN for an empty denominator)."""
    estimated = np.asarray(estimated_inliers, dtype=bool)
    true = np.asarray(true_inliers, dtype=bool)
    both = np.count_nonzero(estimated & true)
    precision = both / np.count_nonzero(estimated) if estimated.any() else float('nan')
    recall = both / np.count_nonzero(true) if true.any() else float('nan')
    return float(precision), float(recall)


@dataclass
class DetectionRecord:
    """One row of the report (one truth detection). Streams: ``truth_track_id`` (the object's
    persistent id), ``track_id`` (the estimator's track), ``background_certificate`` ('certified'
    or 'uncertified' when a certificate of this frame and track came on ~/certified, else ''),
    ``fused_shape_error`` (the shape error of the track's fused shape), ``fused_rotation_error_deg``
    and ``fused_translation_error_m`` (the errors of the frame's pose at that shape, fused_pose)."""

    frame: int
    stamp_ns: int
    outlier_rate: float
    detection: int
    category: str
    status: str                       # one of STATUSES
    message: str = ''
    rotation_error_deg: float = float('nan')
    translation_error_m: float = float('nan')
    translation_error_px: float = float('nan')
    shape_error: float = float('nan')
    coefficient_error: float = float('nan')
    inlier_precision: float = float('nan')
    inlier_recall: float = float('nan')
    inliers_estimated: float = float('nan')
    inliers_true: float = float('nan')
    relative_gap: float = float('nan')
    solve_ms: float = float('nan')
    latency_ms: float = float('nan')
    truth_track_id: int | None = None
    track_id: str = ''
    background_certificate: str = ''
    fused_shape_error: float = float('nan')
    fused_rotation_error_deg: float = float('nan')
    fused_translation_error_m: float = float('nan')


def _truncated(coefficients, truth: TruthDetection) -> np.ndarray:
    """The first K coefficients (the node pads rows of models with fewer shapes with 0)."""
    return np.asarray(coefficients, dtype=float)[:len(truth.coefficients)]


def evaluate_detection(truth: TruthDetection, estimate: EstimatedDetection | None, shapes,
                       record: DetectionRecord) -> DetectionRecord:
    """Fill ``record`` with the metrics of one estimate against its truth."""
    record.truth_track_id = truth.track_id
    if truth.inliers is not None:
        record.inliers_true = float(np.count_nonzero(truth.inliers))
    if estimate is None:
        record.status = 'missing'
        return record
    record.solve_ms = estimate.solve_ms
    record.message = estimate.message
    record.track_id = estimate.track_id
    if estimate.fused_coefficients is not None and len(estimate.fused_coefficients) and shapes is not None:
        record.fused_shape_error = shape_error(_truncated(estimate.fused_coefficients, truth), truth.coefficients,
                                               shapes)
    if estimate.failed or estimate.rotation is None or not np.all(np.isfinite(estimate.rotation)):
        record.status = 'failed'
        return record
    record.status = 'certified' if estimate.certified else 'uncertified'
    record.relative_gap = estimate.relative_gap
    if estimate.fused_rotation is not None and estimate.fused_position is not None and truth.position is not None:
        record.fused_rotation_error_deg = rotation_angle_deg(estimate.fused_rotation, truth.rotation)
        record.fused_translation_error_m = float(np.linalg.norm(estimate.fused_position - truth.position))
    record.rotation_error_deg = rotation_angle_deg(estimate.rotation, truth.rotation)
    if estimate.position is not None:
        if estimate.metric and truth.position is not None:
            record.translation_error_m = float(np.linalg.norm(estimate.position - truth.position))
        elif not estimate.metric and truth.translation_px is not None:
            record.translation_error_px = float(np.linalg.norm(estimate.position[:2] - truth.translation_px))
    if estimate.coefficients is not None:
        coefficients = _truncated(estimate.coefficients, truth)
        record.coefficient_error = coefficient_error(coefficients, truth.coefficients)
        if shapes is not None:
            record.shape_error = shape_error(coefficients, truth.coefficients, shapes)
    if estimate.inliers is not None:
        estimated = np.asarray(estimate.inliers, dtype=bool)
        if truth.observed is not None and len(truth.observed) == len(estimated):
            estimated = estimated & truth.observed   # a missing keypoint is no one's inlier
        record.inliers_estimated = float(np.count_nonzero(estimated))
        if truth.inliers is not None and len(estimated) == len(truth.inliers):
            record.inlier_precision, record.inlier_recall = inlier_precision_recall(estimated, truth.inliers)
    elif estimate.inlier_count is not None:
        record.inliers_estimated = float(estimate.inlier_count)
    return record


# ---------------------------------------------------------------------------- matching
def match_frames(truth_frames: Sequence[TruthFrame], estimated_frames: Sequence[EstimatedFrame],
                 tolerance_ns: int = 0) -> tuple[list, list]:
    """Pairs (truth, estimate or None) in truth order, and the estimates that matched no truth.

    Exact stamps first; with a tolerance, each remaining truth frame takes the nearest unused
    estimate within ``tolerance_ns``. Two estimates with one stamp: the first is used, the
    second is left unmatched (and reported as such).
    """
    by_stamp = {}
    unmatched = []
    for estimate in estimated_frames:
        if estimate.stamp_ns in by_stamp:
            unmatched.append(estimate)
        else:
            by_stamp[estimate.stamp_ns] = estimate
    pairs = []
    used = set()
    pending = []
    for truth in truth_frames:
        estimate = by_stamp.get(truth.stamp_ns)
        if estimate is not None and truth.stamp_ns not in used:
            used.add(truth.stamp_ns)
            pairs.append([truth, estimate])
        else:
            pairs.append([truth, None])
            pending.append(len(pairs) - 1)
    if tolerance_ns > 0 and pending:
        free = np.array(sorted(s for s in by_stamp if s not in used), dtype=np.int64)
        taken = np.zeros(len(free), dtype=bool)
        for position in pending:
            if not len(free):
                break
            stamp = pairs[position][0].stamp_ns
            distance = np.where(taken, np.iinfo(np.int64).max, np.abs(free - stamp))
            best = int(np.argmin(distance))
            if distance[best] <= tolerance_ns:
                taken[best] = True
                used.add(int(free[best]))
                pairs[position][1] = by_stamp[int(free[best])]
    unmatched.extend(e for s, e in by_stamp.items() if s not in used)
    return [tuple(p) for p in pairs], unmatched


# ---------------------------------------------------------------------------- evaluation
def _finite(values) -> np.ndarray:
    array = np.asarray([v for v in values if v is not None], dtype=float)
    return array[np.isfinite(array)]


def statistics(values) -> dict:
    """count, mean, median, p90, max of the finite values (None where there are none)."""
    array = _finite(values)
    if not array.size:
        return {'count': 0, 'mean': None, 'median': None, 'p90': None, 'max': None}
    return {'count': int(array.size), 'mean': float(array.mean()), 'median': float(np.median(array)),
            'p90': float(np.percentile(array, 90)), 'max': float(array.max())}


def percentiles(values) -> dict:
    array = _finite(values)
    result = {f'p{p}': (float(np.percentile(array, p)) if array.size else None) for p in PERCENTILES}
    result['max'] = float(array.max()) if array.size else None
    result['count'] = int(array.size)
    return result


def _rate(numerator: int, denominator: int):
    return numerator / denominator if denominator else None


@dataclass
class Evaluation:
    """Per-detection records and what the evaluation knows about the run."""

    records: list
    frames_expected: int
    frames_estimated: int
    missing_frames: list            # frame numbers with no estimate
    unmatched_estimates: int = 0    # outputs whose stamp matched no truth frame
    dropped_frames: int | None = None   # as reported by the node (None: not known)
    inputs_seen: int | None = None  # input messages in the evaluated bag (None: not known)
    info: dict = field(default_factory=dict)   # where the data came from, the settings
    frame_latency_ms: list = field(default_factory=list)
    undetected: dict = field(default_factory=dict)   # streams: truth track id -> frames on the road undetected
    certificates: dict | None = None   # ~/certified: {'received', 'matched'} (None: not recorded)

    def summary_of(self, records: Sequence[DetectionRecord]) -> dict:
        counts = {status: sum(r.status == status for r in records) for status in STATUSES}
        estimated = counts['certified'] + counts['uncertified']
        summary = {'detections': len(records), **{f'{s}_detections': n for s, n in counts.items()},
                   'estimated_detections': estimated,
                   'certified_rate': _rate(counts['certified'], estimated),
                   'certified_rate_of_all': _rate(counts['certified'], len(records))}
        if self.certificates is not None:
            summary['background_certified_detections'] = sum(r.background_certificate == 'certified'
                                                             for r in records)
            # Certified when published or later on ~/certified: what a consumer of both topics has.
            either = sum(r.status == 'certified' or r.background_certificate == 'certified' for r in records)
            summary['certified_in_the_end_detections'] = either
            summary['certified_in_the_end_rate'] = _rate(either, estimated)
        for metric in ERROR_METRICS + ('inlier_precision', 'inlier_recall', 'relative_gap'):
            summary[metric] = statistics(getattr(r, metric) for r in records)
        summary['solve_ms'] = percentiles(r.solve_ms for r in records)
        summary['latency_ms'] = percentiles(r.latency_ms for r in records)
        return summary

    @property
    def outlier_rates(self) -> list:
        return sorted({r.outlier_rate for r in self.records})

    def summary(self) -> dict:
        overall = self.summary_of(self.records)
        overall['latency_ms'] = percentiles(self.frame_latency_ms)
        summary = {
            'frames': {'expected': self.frames_expected, 'estimated': self.frames_estimated,
                       'missing': len(self.missing_frames), 'missing_frame_numbers': list(self.missing_frames),
                       'dropped_by_node': self.dropped_frames, 'inputs_seen': self.inputs_seen,
                       'unmatched_estimates': self.unmatched_estimates},
            'overall': overall,
            'by_outlier_rate': {f'{rate:g}': self.summary_of([r for r in self.records if r.outlier_rate == rate])
                                for rate in self.outlier_rates},
            'info': self.info,
        }
        tracks = track_report(self)
        if tracks is not None:
            summary['tracks'] = tracks
        return summary


def _entry_for(truth: TruthDetection, position: int | None, detections: Sequence[EstimatedDetection],
               by_index: Mapping) -> EstimatedDetection | None:
    """The entry of one frame's output for a truth detection: the entry with its index; else,
    when ``position`` is given and no entry has that index (outputs without indices), the entry
    at the truth detection's position (the node keeps the input order)."""
    found = by_index.get(truth.index)
    if found is None and position is not None and position < len(detections) and truth.index not in by_index:
        found = detections[position]
    return found


def evaluate(truth_frames: Sequence[TruthFrame], estimated_frames: Sequence[EstimatedFrame],
             shapes_by_category: Mapping, tolerance_ns: int = 0, dropped_frames: int | None = None,
             inputs_seen: int | None = None, info: Mapping | None = None,
             certificate_frames: Sequence[EstimatedFrame] | None = None) -> Evaluation:
    """Match (see the module docstring), compute every metric, keep every truth detection.

    ``shapes_by_category``: {category: (K, N, 3)} for the shape error (a category without
    shapes gets no shape error). ``certificate_frames``: what came on ~/certified (None: not
    recorded); an entry belongs to the truth detection whose frame's estimate has its stamp
    (the truth's stamp when the frame has no estimate) and whose index it has, if its track id
    is the one the estimate of that detection carries.
    """
    pairs, unmatched = match_frames(truth_frames, estimated_frames, tolerance_ns)
    proofs = {}
    for frame in certificate_frames or ():
        proofs.setdefault(frame.stamp_ns, []).extend(frame.detections)
    records, missing, latencies, undetected = [], [], [], {}
    matched_proofs = 0
    for truth, estimate in pairs:
        if estimate is None:
            missing.append(truth.frame)
        else:
            latencies.append(estimate.latency_ms)
        for car in truth.undetected or ():
            undetected[car] = undetected.get(car, 0) + 1
        ordered = [] if estimate is None else list(estimate.detections)
        by_index = {e.index: e for e in ordered}
        frame_proofs = proofs.get(truth.stamp_ns if estimate is None else estimate.stamp_ns, [])
        proofs_by_index = {}
        for proof in frame_proofs:       # one certified entry of a detection is enough
            if proof.index not in proofs_by_index or proof.certified:
                proofs_by_index[proof.index] = proof
        for position, detection in enumerate(truth.detections):
            found = _entry_for(detection, position, ordered, by_index)
            record = DetectionRecord(frame=truth.frame, stamp_ns=truth.stamp_ns, outlier_rate=truth.outlier_rate,
                                     detection=detection.index, category=detection.category, status='missing',
                                     latency_ms=estimate.latency_ms if estimate is not None else float('nan'))
            shapes = shapes_by_category.get(detection.category)
            records.append(evaluate_detection(detection, found, shapes, record))
            proof = _entry_for(detection, None, frame_proofs, proofs_by_index)
            if proof is not None and (found is None or proof.track_id == found.track_id):
                record.background_certificate = 'certified' if proof.certified else 'uncertified'
                matched_proofs += sum(p.index == detection.index for p in frame_proofs)
    certificates = (None if certificate_frames is None else
                    {'received': sum(len(f.detections) for f in certificate_frames), 'matched': matched_proofs})
    return Evaluation(records=records, frames_expected=len(truth_frames),
                      frames_estimated=len(truth_frames) - len(missing), missing_frames=missing,
                      unmatched_estimates=len(unmatched), dropped_frames=dropped_frames,
                      inputs_seen=inputs_seen, info=dict(info or {}), frame_latency_ms=latencies,
                      undetected=undetected, certificates=certificates)


# ---------------------------------------------------------------------------- per track (streams)
CATASTROPHIC_DEG = 30.0          # a rotation error above this is a gross failure
FUSED_AFTER_S = (1.0, 5.0)       # the fused shape is judged this long after a car's first detection


def is_certified(record: DetectionRecord) -> bool:
    """The frame is certified: its estimate on ~/estimates, or a certificate on ~/certified."""
    return record.status == 'certified' or record.background_certificate == 'certified'


def _largest(values):
    values = [v for v in values if v is not None]
    return max(values) if values else None


def _median(values):
    array = _finite(values)
    return float(np.median(array)) if array.size else None


def fused_after(records: Sequence[DetectionRecord], after_s: float) -> dict:
    """One car's fused shape ``after_s`` seconds after its first detection (``records``: its
    detections in stamp order): the fused shape error of its first detection that old with a
    fused shape, against the median single-frame shape error of its detections up to then."""
    if not records:
        return {'at_s': None, 'fused_shape_error': None, 'single_shape_error': None, 'ratio': None}
    first = records[0].stamp_ns
    chosen = next((r for r in records if r.stamp_ns - first >= after_s * 1e9 - 1e3
                   and math.isfinite(r.fused_shape_error)), None)
    if chosen is None:
        return {'at_s': None, 'fused_shape_error': None, 'single_shape_error': None, 'ratio': None}
    single = _median(r.shape_error for r in records if r.stamp_ns <= chosen.stamp_ns)
    return {'at_s': (chosen.stamp_ns - first) / 1e9, 'fused_shape_error': chosen.fused_shape_error,
            'single_shape_error': single,
            'ratio': chosen.fused_shape_error / single if single else None}


def car_report(car: int, records: Sequence[DetectionRecord], undetected: int = 0, origin_ns: int = 0) -> dict:
    """The per-track figures of one true car from its detections' records (any order)."""
    from .tracking import identity_switches
    records = sorted(records, key=lambda r: r.stamp_ns)
    estimated = [r for r in records if r.status in ('certified', 'uncertified')]
    certified = [r.stamp_ns for r in records if is_certified(r)]
    identity = identity_switches([(r.stamp_ns, car, r.track_id or None) for r in records])
    rotation = [r.rotation_error_deg for r in estimated]
    first = records[0].stamp_ns if records else None
    return {
        'car': car, 'category': records[0].category if records else None,
        'first_detection_s': None if first is None else (first - origin_ns) / 1e9,
        'last_detection_s': None if first is None else (records[-1].stamp_ns - origin_ns) / 1e9,
        'frames_on_road': len(records) + undetected, 'frames_detected': len(records),
        'frames_estimated': len(estimated), 'frames_certified': len(certified),
        'frames_certified_by_estimate': sum(r.status == 'certified' for r in records),
        'frames_certified_in_background': sum(r.background_certificate == 'certified' for r in records),
        'certified_share': _rate(len(certified), len(records)),
        'first_certificate_after_s': (certified[0] - first) / 1e9 if certified else None,
        'largest_certified_gap_s': float(np.max(np.diff(certified))) / 1e9 if len(certified) > 1 else None,
        'since_last_certificate_s': (records[-1].stamp_ns - certified[-1]) / 1e9 if certified else None,
        'rotation_error_deg': statistics(rotation),
        'rotation_errors_over_30_deg': int(np.count_nonzero(_finite(rotation) > CATASTROPHIC_DEG)),
        'track_ids': identity['tracks_per_object'].get(car, []), 'identity_switches': identity['switches'],
        'shape_error': statistics(r.shape_error for r in estimated),
        'fused': {f'{after:g}s': fused_after(records, after) for after in FUSED_AFTER_S},
    }


def track_report(evaluation: Evaluation) -> dict | None:
    """Per true car (truth detections with a track id: a stream) and in total, or None when the
    truth has no track ids. See :func:`car_report`; identity switches and merges (output track
    ids given to more than one car) from shape_estimator.tracking.identity_switches."""
    from .tracking import identity_switches
    tracked = [r for r in evaluation.records if r.truth_track_id is not None]
    if not tracked and not evaluation.undetected:
        return None
    origin = min((r.stamp_ns for r in evaluation.records), default=0)
    by_car = {}
    for record in tracked:
        by_car.setdefault(record.truth_track_id, []).append(record)
    cars = [car_report(car, by_car.get(car, []), evaluation.undetected.get(car, 0), origin)
            for car in sorted(set(by_car) | set(evaluation.undetected))]
    identity = identity_switches([(r.stamp_ns, r.truth_track_id, r.track_id or None) for r in tracked])
    detected = sum(c['frames_detected'] for c in cars)
    certified = sum(c['frames_certified'] for c in cars)
    rotation = [r.rotation_error_deg for r in tracked if r.status in ('certified', 'uncertified')]
    with_fused_pose = [r for r in tracked if np.isfinite(r.fused_translation_error_m)]
    fused = {}
    for key in (f'{after:g}s' for after in FUSED_AFTER_S):
        judged = [c['fused'][key] for c in cars if c['fused'][key]['fused_shape_error'] is not None]
        fused_median = _median(f['fused_shape_error'] for f in judged)
        single_median = _median(f['single_shape_error'] for f in judged)
        fused[key] = {'cars': len(judged), 'fused_shape_error_median': fused_median,
                      'single_shape_error_median': single_median,
                      'ratio': fused_median / single_median if fused_median is not None and single_median else None,
                      'ratio_per_car_median': _median(f['ratio'] for f in judged)}
    totals = {
        'cars': len(cars), 'cars_detected': sum(c['frames_detected'] > 0 for c in cars),
        'cars_certified': sum(c['frames_certified'] > 0 for c in cars),
        **{name: sum(c[name] for c in cars) for name in
           ('frames_on_road', 'frames_detected', 'frames_estimated', 'frames_certified',
            'frames_certified_by_estimate', 'frames_certified_in_background', 'rotation_errors_over_30_deg',
            'identity_switches')},
        'certified_share': _rate(certified, detected),
        'largest_certified_gap_s': _largest(c['largest_certified_gap_s'] for c in cars),
        'first_certificate_after_s_max': _largest(c['first_certificate_after_s'] for c in cars),
        'rotation_error_deg': statistics(rotation),
        # The frames with a pose at their track's fused shape: its errors and the frames' own.
        'fused_pose': {'frames': len(with_fused_pose),
                       'position_error_m': statistics(r.fused_translation_error_m for r in with_fused_pose),
                       'own_position_error_m': statistics(r.translation_error_m for r in with_fused_pose),
                       'rotation_error_deg': statistics(r.fused_rotation_error_deg for r in with_fused_pose),
                       'own_rotation_error_deg': statistics(r.rotation_error_deg for r in with_fused_pose)},
        'merges': identity['merges'],
        'fused': fused,
        'certificates': evaluation.certificates,
    }
    return {'cars': cars, 'totals': totals}


# ---------------------------------------------------------------------------- report
def _format(value, digits: int = 3, unit: str = '') -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return 'n/a'
    return f'{value:.{digits}g}{unit}'


def _percent(value) -> str:
    return 'n/a' if value is None else f'{100 * value:.0f} %'


def markdown_summary(evaluation: Evaluation, report_dir: str | Path | None = None, plots: bool = True) -> str:
    """The summary a user reads first: how accurate, how often certified, how fast."""
    summary = evaluation.summary()
    overall, frames = summary['overall'], summary['frames']
    info = summary['info']
    lines = ['# Shape estimation report', '']
    if info:
        lines.append(', '.join(f'{key}: {value}' for key, value in info.items() if not isinstance(value, (dict, list))))
        lines.append('')
    rotation, shape = overall['rotation_error_deg'], overall['shape_error']
    translation_m, translation_px = overall['translation_error_m'], overall['translation_error_px']
    latency, solve = overall['latency_ms'], overall['solve_ms']
    lines.append(f'- **Accuracy**: rotation error median {_format(rotation["median"])}°, '
                 f'90th percentile {_format(rotation["p90"])}°; shape error median {_format(shape["median"])} '
                 '(model units)' + (f'; position error median {_format(translation_m["median"])} m'
                                    if translation_m['count'] else '')
                 + (f'; image translation error median {_format(translation_px["median"])} px'
                    if translation_px['count'] else '') + '.')
    if evaluation.certificates is None:
        certified = (f'{overall["certified_detections"]} of {overall["estimated_detections"]} estimates '
                     f'({_percent(overall["certified_rate"])})')
    else:
        certified = (f'{overall["certified_in_the_end_detections"]} of {overall["estimated_detections"]} estimates '
                     f'({_percent(overall["certified_in_the_end_rate"])}): {overall["certified_detections"]} when '
                     f'published, {overall["background_certified_detections"]} by the background certifier on '
                     f'~/certified ({evaluation.certificates["received"]} certificates received)')
    lines.append(f'- **Certified**: {certified}; {overall["failed_detections"]} failed, '
                 f'{overall["missing_detections"]} missing.')
    lines.append(f'- **Speed**: latency per frame p50 {_format(latency["p50"])} ms, p90 {_format(latency["p90"])} ms, '
                 f'p99 {_format(latency["p99"])} ms; solver time p50 {_format(solve["p50"])} ms.')
    dropped = frames['dropped_by_node']
    lines.append(f'- **Frames**: {frames["estimated"]} of {frames["expected"]} estimated, {frames["missing"]} missing'
                 + (f', {dropped} dropped by the node' if dropped is not None else '')
                 + (f', {frames["unmatched_estimates"]} outputs matched no truth frame'
                    if frames['unmatched_estimates'] else '') + '.')
    metric = translation_m['count'] > 0
    position_key, position_unit = ('translation_error_m', 'm') if metric else ('translation_error_px', 'px')
    lines += ['', '| outlier rate | detections | estimated | certified | failed | missing | rot. err. median (°) | '
                  f'rot. err. p90 (°) | shape err. median | coef. err. median | position err. median ({position_unit}) | '
                  'inlier precision | inlier recall | latency p50 (ms) |',
              '|' + '---:|' * 14]
    for rate, part in summary['by_outlier_rate'].items():
        lines.append(f'| {100 * float(rate):.0f} % | {part["detections"]} | {part["estimated_detections"]} | '
                     f'{_percent(part.get("certified_in_the_end_rate", part["certified_rate"]))} | '
                     f'{part["failed_detections"]} | {part["missing_detections"]} | '
                     f'{_format(part["rotation_error_deg"]["median"])} | {_format(part["rotation_error_deg"]["p90"])} | '
                     f'{_format(part["shape_error"]["median"])} | {_format(part["coefficient_error"]["median"])} | '
                     f'{_format(part[position_key]["median"])} | '
                     f'{_format(part["inlier_precision"]["mean"])} | {_format(part["inlier_recall"]["mean"])} | '
                     f'{_format(part["latency_ms"]["p50"])} |')
    if 'tracks' in summary:
        lines += [''] + track_lines(summary['tracks'])
    if report_dir is not None:
        lines += ['', f'Report: {Path(report_dir) / "report.md"} (JSON: report.json, per detection: detections.csv'
                      + (', per car: tracks.csv' if 'tracks' in summary else '')
                      + ('; plots: errors_by_outlier_rate.png, latency_histogram.png, certified_rate.png'
                         + (', tracks_timeline.png' if 'tracks' in summary else '') + ')' if plots else ')')]
    return '\n'.join(lines) + '\n'


def _seconds(value, none: str = 'never') -> str:
    return none if value is None else f'{value:.1f}'


def _fused_cell(fused: Mapping) -> str:
    if fused['fused_shape_error'] is None:
        return 'n/a'
    return f'{_format(fused["fused_shape_error"])} ({_format(fused["single_shape_error"])})'


def _fused_pose_line(fused_pose: Mapping) -> list:
    if not fused_pose['frames']:
        return []
    return [f'- **Pose at the fused shape** (fused_pose, {fused_pose["frames"]} frames): position error median '
            f'{_format(fused_pose["position_error_m"]["median"])} m against '
            f'{_format(fused_pose["own_position_error_m"]["median"])} m for the same frames\' own pose; rotation error '
            f'median {_format(fused_pose["rotation_error_deg"]["median"])}° against '
            f'{_format(fused_pose["own_rotation_error_deg"]["median"])}°.']


def track_lines(tracks: Mapping) -> list:
    """The per-track part of the Markdown summary: a paragraph of totals and a row per car."""
    totals, cars = tracks['totals'], tracks['cars']
    fused = '; '.join(f'after {key[:-1]} s {_format(f["fused_shape_error_median"])} against '
                      f'{_format(f["single_shape_error_median"])} single-frame (ratio {_format(f["ratio"], 2)}; '
                      f'per car, median {_format(f["ratio_per_car_median"], 2)}; {f["cars"]} cars)'
                      for key, f in totals['fused'].items() if f['cars'])
    certificates = totals['certificates']
    lines = ['## Per track', '',
             f'- **Cars**: {totals["cars"]} on the road in {totals["frames_on_road"]} car-frames, detected in '
             f'{totals["frames_detected"]}, estimated in {totals["frames_estimated"]}; output track ids per car '
             f'and identity switches in the table ({totals["identity_switches"]} switches, '
             f'{totals["merges"]} track ids given to more than one car).',
             f'- **Certified frames**: {totals["frames_certified"]} of {totals["frames_detected"]} detected '
             f'({_percent(totals["certified_share"])}; {totals["frames_certified_by_estimate"]} by the estimate, '
             f'{totals["frames_certified_in_background"]} on ~/certified'
             + ('' if certificates is None else f', which received {certificates["received"]} certificates, '
                f'{certificates["matched"]} of a detected car and its track')
             + f'); {totals["cars_certified"]} of {totals["cars"]} cars certified at least once'
             + ('' if not totals['cars_certified'] else
                f'; largest gap between two certified frames of a car '
                + ('n/a (no car certified twice)' if totals['largest_certified_gap_s'] is None
                   else f'{totals["largest_certified_gap_s"]:.1f} s') + '; first certificate '
                f'at most {_seconds(totals["first_certificate_after_s_max"])} s after a certified car\'s first '
                'detection') + '.',
             f'- **Rotation**: error median {_format(totals["rotation_error_deg"]["median"])}°, max '
             f'{_format(totals["rotation_error_deg"]["max"])}°; {totals["rotation_errors_over_30_deg"]} estimates '
             f'off by more than {CATASTROPHIC_DEG:g}°.',
             *_fused_pose_line(totals['fused_pose']),
             f'- **Fused shape** (shape error, model units; medians over the cars seen that long, and of each '
             'car\'s fused / single ratio): '
             + (fused or 'no car was seen for 1 s with a fused shape') + '.',
             '',
             '| car | track ids | switches | on road | detected | estimated | certified | share | '
             'first cert. (s) | largest gap (s) | rot. err. median / max (°) | > 30° | shape err. median | '
             + ' | '.join(f'fused {key[:-1]} s (single)' for key in totals['fused']) + ' |',
             '|' + '---:|' * (13 + len(totals['fused']))]
    for car in cars:
        rotation = car['rotation_error_deg']
        lines.append(f'| {car["car"]} | {", ".join(car["track_ids"]) or "none"} | {car["identity_switches"]} | '
                     f'{car["frames_on_road"]} | {car["frames_detected"]} | {car["frames_estimated"]} | '
                     f'{car["frames_certified"]} | {_percent(car["certified_share"])} | '
                     f'{_seconds(car["first_certificate_after_s"])} | '
                     f'{_seconds(car["largest_certified_gap_s"], "n/a")} | '
                     f'{_format(rotation["median"])} / {_format(rotation["max"])} | '
                     f'{car["rotation_errors_over_30_deg"]} | {_format(car["shape_error"]["median"])} | '
                     + ' | '.join(_fused_cell(f) for f in car['fused'].values()) + ' |')
    return lines


TRACK_COLUMNS = ('car', 'category', 'track_ids', 'identity_switches', 'first_detection_s', 'last_detection_s',
                 'frames_on_road', 'frames_detected', 'frames_estimated', 'frames_certified',
                 'frames_certified_by_estimate', 'frames_certified_in_background', 'certified_share',
                 'first_certificate_after_s', 'largest_certified_gap_s', 'since_last_certificate_s',
                 'rotation_error_median_deg', 'rotation_error_max_deg', 'rotation_errors_over_30_deg',
                 'shape_error_median')


def track_row(car: Mapping) -> dict:
    """One row of tracks.csv (lists joined by ';')."""
    row = {name: car[name] for name in TRACK_COLUMNS if name in car}
    row['track_ids'] = ';'.join(car['track_ids'])
    row['rotation_error_median_deg'] = car['rotation_error_deg']['median']
    row['rotation_error_max_deg'] = car['rotation_error_deg']['max']
    row['shape_error_median'] = car['shape_error']['median']
    for key, fused in car['fused'].items():
        row[f'fused_shape_error_{key}'] = fused['fused_shape_error']
        row[f'single_shape_error_{key}'] = fused['single_shape_error']
    return row


def _json_ready(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        return _json_ready(value.item())
    return value


def write_report(evaluation: Evaluation, directory, plots: bool = True) -> dict:
    """report.md, report.json, detections.csv and (``plots``) the PNG figures in ``directory``.
    Returns {name: path} of what was written."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = {'markdown': directory / 'report.md', 'json': directory / 'report.json',
               'csv': directory / 'detections.csv'}
    written['markdown'].write_text(markdown_summary(evaluation))
    summary = evaluation.summary()
    written['json'].write_text(json.dumps(_json_ready(summary), indent=2) + '\n')
    _write_csv(written['csv'], [asdict(record) for record in evaluation.records],
               list(DetectionRecord.__dataclass_fields__))
    if 'tracks' in summary:
        written['tracks_csv'] = directory / 'tracks.csv'
        rows = [track_row(car) for car in summary['tracks']['cars']]
        _write_csv(written['tracks_csv'], rows, list(rows[0]) if rows else list(TRACK_COLUMNS))
    if plots:
        written.update(write_plots(evaluation, directory))
    return written


def _write_csv(path: Path, rows: Sequence[Mapping], names: Sequence[str]) -> None:
    """Rows as CSV, non-finite numbers and None as empty cells."""
    with open(path, 'w', newline='') as stream:
        writer = csv.DictWriter(stream, fieldnames=names)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ('' if v is None or (isinstance(v, float) and not math.isfinite(v)) else v)
                             for k, v in row.items()})


def write_plots(evaluation: Evaluation, directory) -> dict:
    """Fig. 2 of the paper (shape error on top, rotation error below, box plots per outlier
    rate), a latency histogram, the certified rate per outlier rate and, for a stream, a
    timeline per true car of its detections (not estimated, estimated, certified)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    directory = Path(directory)
    rates = evaluation.outlier_rates
    labels = [f'{100 * rate:.0f}' for rate in rates]
    written = {}

    figure, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for axis, metric, title in ((axes[0], 'shape_error', 'shape error (model units)'),
                                (axes[1], 'rotation_error_deg', 'rotation error (deg)')):
        data = [_finite(getattr(r, metric) for r in evaluation.records if r.outlier_rate == rate) for rate in rates]
        positions = [i for i, d in enumerate(data) if d.size]
        if positions:
            axis.boxplot([data[i] for i in positions], positions=positions, widths=0.5)
        axis.set_ylabel(title)
        axis.grid(True, axis='y', alpha=0.3)
    axes[1].set_xticks(range(len(rates)))
    axes[1].set_xticklabels(labels)
    axes[1].set_xlabel('outlier rate (%)')
    axes[1].set_xlim(-0.5, len(rates) - 0.5)
    figure.suptitle('Errors under increasing outlier rates (cf. Fig. 2 of Yang & Carlone 2020)')
    figure.tight_layout()
    written['errors_plot'] = directory / 'errors_by_outlier_rate.png'
    figure.savefig(written['errors_plot'], dpi=100)
    plt.close(figure)

    figure, axis = plt.subplots(figsize=(7, 3.5))
    latency = _finite(evaluation.frame_latency_ms)
    solve = _finite(r.solve_ms for r in evaluation.records)
    if latency.size or solve.size:
        upper = max(latency.max() if latency.size else 0, solve.max() if solve.size else 0)
        bins = np.linspace(0, upper * 1.05 + 1e-9, 40)
        if latency.size:
            axis.hist(latency, bins=bins, alpha=0.7, label='latency per frame')
        if solve.size:
            axis.hist(solve, bins=bins, alpha=0.5, label='solver time per detection')
        axis.legend()
    axis.set_xlabel('ms')
    axis.set_ylabel('count')
    axis.set_title('Latency')
    figure.tight_layout()
    written['latency_plot'] = directory / 'latency_histogram.png'
    figure.savefig(written['latency_plot'], dpi=100)
    plt.close(figure)

    figure, axis = plt.subplots(figsize=(7, 3.5))
    certified, estimated = [], []
    for rate in rates:
        part = [r for r in evaluation.records if r.outlier_rate == rate]
        total = len(part)
        certified.append(100 * sum(r.status == 'certified' for r in part) / total if total else 0)
        estimated.append(100 * sum(r.status in ('certified', 'uncertified') for r in part) / total if total else 0)
    x = np.arange(len(rates))
    axis.bar(x - 0.2, estimated, width=0.4, label='estimated', color='tab:gray')
    axis.bar(x + 0.2, certified, width=0.4, label='certified', color='tab:green')
    axis.set_xticks(x)
    axis.set_xticklabels(labels)
    axis.set_xlabel('outlier rate (%)')
    axis.set_ylabel('% of detections')
    axis.set_ylim(0, 120)
    axis.legend(loc='upper center', ncol=2)
    axis.set_title('Certified rate')
    figure.tight_layout()
    written['certified_plot'] = directory / 'certified_rate.png'
    figure.savefig(written['certified_plot'], dpi=100)
    plt.close(figure)

    tracked = [r for r in evaluation.records if r.truth_track_id is not None]
    if tracked:
        # Per true car, a row of its detections over time: not estimated, estimated, certified.
        cars = sorted({r.truth_track_id for r in tracked})
        origin = min(r.stamp_ns for r in evaluation.records)
        figure, axis = plt.subplots(figsize=(10, 1.6 + 0.4 * len(cars)))
        for label, color, size, chosen in (
                ('detected, no estimate', 'tab:red', 40, lambda r: r.status in ('missing', 'failed')),
                ('estimated', 'tab:gray', 40,
                 lambda r: r.status in ('certified', 'uncertified') and not is_certified(r)),
                ('certified', 'tab:green', 90, is_certified)):
            points = [((r.stamp_ns - origin) / 1e9, cars.index(r.truth_track_id)) for r in tracked if chosen(r)]
            if points:
                x, y = zip(*points)
                axis.scatter(x, y, marker='|', s=size, color=color, label=label)
        axis.set_yticks(range(len(cars)))
        axis.set_yticklabels([f'car {car}' for car in cars])
        axis.set_ylim(-0.7, len(cars) - 0.3)
        axis.set_xlabel('time (s)')
        axis.set_title('Per track: each true car\'s detections')
        axis.legend(loc='upper left', bbox_to_anchor=(1.01, 1.0), fontsize=8)
        figure.tight_layout()
        written['tracks_plot'] = directory / 'tracks_timeline.png'
        figure.savefig(written['tracks_plot'], dpi=100)
        plt.close(figure)
    return written


def load_truth_frames(items: Iterable[Mapping]) -> list:
    """TruthFrames from their dicts (e.g. the JSON of the ground-truth topic)."""
    return [TruthFrame.from_dict(item) for item in items]
