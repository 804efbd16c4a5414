"""sensor_msgs/CameraInfo -> shape_estimator.camera.Intrinsics, read once at the boundary
(as image_geometry's PinholeCameraModel.fromCameraInfo does).

Which matrix: keypoints are assumed to come from the rectified (undistorted) image, so the
projection matrix P (fx = P[0], fy = P[5], cx = P[2], cy = P[6]) is used, as image_geometry
does for rectified pixels; a CameraInfo whose P is all zero falls back to K, which is right
only when the distortion D is zero (a nonzero D is then refused: the estimator does not
undistort keypoints).
"""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import CameraInfo

from shape_estimator.camera import Intrinsics
from shape_estimator.problem import ProblemError


def intrinsics_from_camera_info(message: CameraInfo) -> Intrinsics:
    """Raises ProblemError('camera_info', ...) for an uncalibrated or invalid CameraInfo."""
    projection = np.asarray(message.p, dtype=float)
    camera_matrix = np.asarray(message.k, dtype=float)
    if projection.shape == (12,) and np.any(projection != 0):
        fx, fy, cx, cy = projection[0], projection[5], projection[2], projection[6]
    elif camera_matrix.shape == (9,) and np.any(camera_matrix != 0):
        if np.any(np.asarray(message.d, dtype=float) != 0):
            raise ProblemError('camera_info', 'P is zero and D is nonzero: keypoints would need undistorting, '
                               'which the estimator does not do; publish a rectified P')
        fx, fy, cx, cy = camera_matrix[0], camera_matrix[4], camera_matrix[2], camera_matrix[5]
    else:
        raise ProblemError('camera_info', 'uncalibrated camera: K and P are all zero')
    try:
        return Intrinsics(fx, fy, cx, cy)
    except ProblemError as error:
        raise ProblemError('camera_info', str(error)) from None


def camera_info_from_intrinsics(intrinsics: Intrinsics, width: int = 0, height: int = 0,
                                frame_id: str = '') -> CameraInfo:
    """A distortion-free CameraInfo (K, P, identity R), for tools and tests."""
    message = CameraInfo(width=int(width), height=int(height), distortion_model='plumb_bob')
    message.header.frame_id = frame_id
    message.d = [0.0] * 5
    message.k = intrinsics.matrix.ravel().tolist()
    message.r = np.eye(3).ravel().tolist()
    message.p = np.hstack([intrinsics.matrix, np.zeros((3, 1))]).ravel().tolist()
    return message
