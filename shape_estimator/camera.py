"""Pinhole intrinsics and the step from a weak-perspective estimate to a metric pose.

The solvers estimate eq. (11) of Yang & Carlone (2020) under weak perspective (eq. (10)):
u_i = s_x (R S_i)_x + t_u, v_i = s_y (R S_i)_y + t_v, with the scale absorbed into the
coefficients. For an exemplar model (the metric shape is a convex combination of the basis
shapes, coefficients summing to 1), the estimated coefficients sum to the weak-perspective
scale s = sum_k c_k in pixels per metre, the metric shape is S(c) / s, and with intrinsics
the depth of the object is about f_x / s. Footnote 2 of the paper: the weak-perspective
solution is a good initialization for a full-perspective refinement, which is done here with
OpenCV's solvePnP (SOLVEPNP_ITERATIVE, Levenberg-Marquardt, useExtrinsicGuess).

Conventions: the camera frame is the optical frame of REP-103 (x right, y down, z forward,
matching pixel u right, v down); rotations map model coordinates to camera coordinates.

Without intrinsics there is no metric position: :func:`image_plane_pose` returns
(t_u, t_v, 0), the pixel position of the weak-perspective image of the model origin (eq. (15)),
and the camera-frame keypoints R S(c) + (t_u, t_v, 0) are in pixel units.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .problem import ProblemError

# solvePnP's iterative (Levenberg-Marquardt) refinement needs at least this many points.
MIN_POINTS_FOR_PERSPECTIVE = 4


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (no distortion: keypoints must be on the undistorted image)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        for name in ('fx', 'fy', 'cx', 'cy'):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or not np.isfinite(value):
                raise ProblemError(name, f'must be a finite number, got {value!r}')
            object.__setattr__(self, name, float(value))
        for name in ('fx', 'fy'):
            if getattr(self, name) <= 0:
                raise ProblemError(name, f'focal length must be > 0, got {getattr(self, name)}')

    @property
    def matrix(self) -> np.ndarray:
        """The 3 x 3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def weak_perspective_scales(self) -> tuple[float, float]:
        """(s_x, s_y) of eq. (10) for these pixels: s_y / s_x = f_y / f_x, so that one scale
        s = sum(c) (in units of f_x) describes both image axes."""
        return 1.0, self.fy / self.fx

    def project(self, points_camera) -> np.ndarray:
        """Full-perspective projection of (N, 3) camera-frame points to (N, 2) pixels."""
        points = np.asarray(points_camera, dtype=float)
        with np.errstate(divide='ignore', invalid='ignore'):
            return np.column_stack([self.fx * points[:, 0] / points[:, 2] + self.cx,
                                    self.fy * points[:, 1] / points[:, 2] + self.cy])


@dataclass(frozen=True)
class MetricPose:
    """A pose in the camera optical frame, metres.

    rotation: model -> camera; position: the model origin in the camera frame;
    weak_position: the weak-perspective initialization (before solvePnP);
    refined: whether the full-perspective refinement was accepted; reprojection_rms_px: the
    full-perspective reprojection RMS error of the final pose over the points used;
    note: why the refinement was skipped or rejected (empty when accepted).
    """

    rotation: np.ndarray
    position: np.ndarray
    weak_position: np.ndarray
    refined: bool
    reprojection_rms_px: float
    note: str = ''

    @property
    def depth(self) -> float:
        return float(self.position[2])


def image_plane_pose(rotation, translation_px) -> tuple[np.ndarray, np.ndarray]:
    """Pose without intrinsics: (R, (t_u, t_v, 0)) with t of eq. (15) in pixels."""
    translation = np.asarray(translation_px, dtype=float)
    return np.asarray(rotation, dtype=float), np.array([translation[0], translation[1], 0.0])


def weak_perspective_position(rotation, metric_shape, image_points, scale: float,
                              intrinsics: Intrinsics) -> np.ndarray:
    """Metric position of the model origin from a weak-perspective fit (footnote 2).

    Weak perspective treats the object as a plane at the depth of a reference point; the
    reference used is the centroid S_bar of the given (visible) metric keypoints, whose image
    is the centroid z_bar of their pixels (eq. (13)-(15)): depth Z = f_x / s, then
    P_ref = ((u_bar - c_x) Z / f_x, (v_bar - c_y) Z / f_y, Z) and the origin is P_ref - R S_bar.
    """
    if not (np.isfinite(scale) and scale > 0):
        raise ProblemError('scale', f'the weak-perspective scale must be > 0, got {scale}')
    rotation = np.asarray(rotation, dtype=float)
    centroid_model = np.asarray(metric_shape, dtype=float).mean(axis=0)
    centroid_image = np.asarray(image_points, dtype=float).mean(axis=0)
    depth = intrinsics.fx / scale
    reference = np.array([(centroid_image[0] - intrinsics.cx) * depth / intrinsics.fx,
                          (centroid_image[1] - intrinsics.cy) * depth / intrinsics.fy,
                          depth])
    return reference - rotation @ centroid_model


def reprojection_rms(rotation, position, metric_shape, image_points, intrinsics: Intrinsics) -> float:
    """RMS pixel error of a full-perspective projection; inf when a point is behind the camera."""
    camera_points = np.asarray(metric_shape) @ np.asarray(rotation).T + np.asarray(position)
    if np.any(camera_points[:, 2] <= 0):
        return float('inf')
    errors = intrinsics.project(camera_points) - np.asarray(image_points)
    return float(np.sqrt(np.mean(np.sum(errors ** 2, axis=1))))


def refine_perspective(rotation, position, metric_shape, image_points,
                       intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray, bool]:
    """Full-perspective pose refinement with solvePnP (SOLVEPNP_ITERATIVE, useExtrinsicGuess)
    from the given pose. Returns (rotation, position, ok); the shape stays fixed."""
    object_points = np.ascontiguousarray(metric_shape, dtype=np.float64).reshape(-1, 1, 3)
    pixels = np.ascontiguousarray(image_points, dtype=np.float64).reshape(-1, 1, 2)
    rvec, _ = cv2.Rodrigues(np.asarray(rotation, dtype=np.float64))
    tvec = np.asarray(position, dtype=np.float64).reshape(3, 1).copy()
    try:
        ok, rvec, tvec = cv2.solvePnP(object_points, pixels, intrinsics.matrix, None, rvec, tvec,
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    except cv2.error:
        return np.asarray(rotation), np.asarray(position), False
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return np.asarray(rotation), np.asarray(position), False
    refined_rotation, _ = cv2.Rodrigues(rvec)
    return refined_rotation, tvec.ravel(), True


def metric_pose(rotation, metric_shape, image_points, scale: float, intrinsics: Intrinsics) -> MetricPose:
    """Weak-perspective depth, then full-perspective refinement (footnote 2 of the paper).

    metric_shape: (n, 3) metric keypoints in the model frame (S(c) / s) of the points used
    (visible inliers); image_points: their (n, 2) pixels; scale: s = sum(c), pixels per metre
    in units of f_x. The refinement is kept only when it succeeds and does not increase the
    full-perspective reprojection error (solvePnP is a local method and can diverge).
    """
    metric_shape = np.asarray(metric_shape, dtype=float)
    image_points = np.asarray(image_points, dtype=float)
    weak = weak_perspective_position(rotation, metric_shape, image_points, scale, intrinsics)
    rotation = np.asarray(rotation, dtype=float)
    weak_rms = reprojection_rms(rotation, weak, metric_shape, image_points, intrinsics)
    if len(metric_shape) < MIN_POINTS_FOR_PERSPECTIVE:
        return MetricPose(rotation, weak, weak, False, weak_rms,
                          f'{len(metric_shape)} points: solvePnP needs {MIN_POINTS_FOR_PERSPECTIVE}')
    refined_rotation, refined_position, ok = refine_perspective(rotation, weak, metric_shape,
                                                                image_points, intrinsics)
    if not ok:
        return MetricPose(rotation, weak, weak, False, weak_rms, 'solvePnP failed')
    refined_rms = reprojection_rms(refined_rotation, refined_position, metric_shape, image_points, intrinsics)
    if not refined_rms <= weak_rms:
        return MetricPose(rotation, weak, weak, False, weak_rms,
                          f'solvePnP raised the reprojection error ({refined_rms:.3g} > {weak_rms:.3g} px)')
    return MetricPose(refined_rotation, refined_position, weak, True, refined_rms)
