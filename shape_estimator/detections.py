"""Keypoint detections as the estimator sees them, independent of any message type.

A :class:`Frame` is what one input message becomes: a time stamp, a frame id and the
detections in input order. A :class:`Detection` holds one object's 2D keypoints in pixels and
their detector scores. ``msg_adapters.keypoints`` builds frames from ROS messages; the command
line and the offline evaluation build them from files.

Missing keypoints: a score <= 0 or a NaN coordinate marks a keypoint as not seen (its
weight is 0 and its coordinates are ignored).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class DetectionError(ValueError):
    """Invalid input. ``field`` names the offending part (layout, data, fields, detection 2, ...)."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f'{field_name}: {message}')
        self.field = field_name


@dataclass(frozen=True)
class Detection:
    """One object's keypoints.

    keypoints: (N, 2) float pixels (u right, v down); scores: (N,) detector confidences;
    index: the detection's position in the input (its id for PointCloud2 input);
    rejection: non-empty when the input adapter could delimit the detection but found its
    content invalid (e.g. an unknown category index); the pipeline then reports it as an
    error without solving. hints: extra starts for the solver (shape_estimator.perspective
    Hypothesis, e.g. a track's prediction; solvers without hypotheses ignore them).
    certify: None (estimate the detection), or a shape_estimator.pipeline.CertifyRequest: certify
    that published estimate of these keypoints instead (EstimationPipeline.process_detection).
    """

    category: str
    keypoints: np.ndarray
    scores: np.ndarray
    index: int
    rejection: str = ''
    hints: tuple = ()
    certify: object | None = None

    @classmethod
    def create(cls, category: str, keypoints, scores, index: int) -> 'Detection':
        """Validate the array shapes (not the values: that needs the model; see the pipeline)."""
        keypoints = np.asarray(keypoints, dtype=float)
        scores = np.asarray(scores, dtype=float)
        if keypoints.ndim != 2 or keypoints.shape[1] != 2:
            raise DetectionError(f'detection {index}', f'keypoints must have shape (N, 2), got {keypoints.shape}')
        if scores.shape != (keypoints.shape[0],):
            raise DetectionError(f'detection {index}', f'{keypoints.shape[0]} keypoints but scores of '
                                 f'shape {scores.shape}')
        return cls(str(category), keypoints, scores, int(index))

    @classmethod
    def rejected(cls, category: str, index: int, reason: str) -> 'Detection':
        """A detection that is reported as an error without being solved."""
        return cls(str(category), np.zeros((0, 2)), np.zeros(0), int(index), reason)

    @property
    def num_keypoints(self) -> int:
        return self.keypoints.shape[0]

    @property
    def visible(self) -> np.ndarray:
        """(N,) bool: score > 0 and both coordinates are not NaN (Inf counts as seen, and invalid)."""
        with np.errstate(invalid='ignore'):
            return (self.scores > 0) & ~np.any(np.isnan(self.keypoints), axis=1)


@dataclass(frozen=True)
class Frame:
    """One input message. ``stamp_ns`` is None when the message has no header."""

    stamp_ns: int | None
    frame_id: str
    detections: list = field(default_factory=list)

    @property
    def num_detections(self) -> int:
        return len(self.detections)
