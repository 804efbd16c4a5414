"""Intrinsics, weak-perspective depth and the solvePnP refinement against exact projections."""
import numpy as np
import pytest

from shape_estimator.camera import (Intrinsics, image_plane_pose, metric_pose, reprojection_rms,
                                    weak_perspective_position)
from shape_estimator.problem import ProblemError
from shape_estimator.rotations import exp_so3, random_rotation, rotation_angle_deg

INTRINSICS = Intrinsics(fx=610.0, fy=590.0, cx=322.0, cy=241.0)


def car_like_shape(rng, n=20):
    """A box-like cloud 4.5 x 1.8 x 1.5 m (a car's extent), origin on the ground."""
    return rng.uniform([-2.25, -0.9, 0.0], [2.25, 0.9, 1.5], size=(n, 3))


def test_intrinsics_validation_names_the_field():
    for kwargs, field in ((dict(fx=0.0, fy=1.0, cx=0.0, cy=0.0), 'fx'),
                          (dict(fx=1.0, fy=-5.0, cx=0.0, cy=0.0), 'fy'),
                          (dict(fx=1.0, fy=1.0, cx=float('nan'), cy=0.0), 'cx'),
                          (dict(fx=1.0, fy=1.0, cx=0.0, cy=float('inf')), 'cy'),
                          (dict(fx='600', fy=1.0, cx=0.0, cy=0.0), 'fx')):
        with pytest.raises(ProblemError) as info:
            Intrinsics(**kwargs)
        assert info.value.field == field


def test_projection_matches_the_camera_matrix():
    rng = np.random.default_rng(0)
    points = rng.uniform([-3, -2, 5], [3, 2, 30], size=(50, 3))
    homogeneous = points @ INTRINSICS.matrix.T
    np.testing.assert_allclose(INTRINSICS.project(points), homogeneous[:, :2] / homogeneous[:, 2:], rtol=1e-12)
    assert INTRINSICS.weak_perspective_scales == (1.0, pytest.approx(590.0 / 610.0))


def test_weak_perspective_is_exact_for_a_fronto_parallel_object():
    # All points at one depth: weak perspective equals full perspective, so the position of
    # the origin must come back exactly from the scale s = fx / Z and the pixel centroid.
    rng = np.random.default_rng(1)
    flat = np.column_stack([rng.uniform(-1, 1, 15), rng.uniform(-1, 1, 15), np.zeros(15)])
    rotation = exp_so3([0.0, 0.0, 0.7])          # about the optical axis: z stays constant
    position = np.array([0.8, -0.4, 12.0])
    pixels = INTRINSICS.project(flat @ rotation.T + position)
    estimate = weak_perspective_position(rotation, flat, pixels, INTRINSICS.fx / position[2], INTRINSICS)
    np.testing.assert_allclose(estimate, position, atol=1e-9)


def test_weak_perspective_position_needs_a_positive_scale():
    with pytest.raises(ProblemError, match='scale'):
        weak_perspective_position(np.eye(3), np.zeros((4, 3)), np.zeros((4, 2)), 0.0, INTRINSICS)


@pytest.mark.parametrize('seed', range(5))
def test_solvepnp_refinement_recovers_the_exact_pose(seed):
    rng = np.random.default_rng(seed)
    shape = car_like_shape(rng)
    rotation = random_rotation(rng)
    position = np.array([rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(8, 25)])
    pixels = INTRINSICS.project(shape @ rotation.T + position)
    # A weak-perspective-quality start: 3 degrees off and the scale 5 % off.
    start = exp_so3(np.radians(3.0) * rng.normal(size=3) / np.sqrt(3)) @ rotation
    scale = 1.05 * INTRINSICS.fx / position[2]
    pose = metric_pose(start, shape, pixels, scale, INTRINSICS)
    assert pose.refined, pose.note
    assert rotation_angle_deg(pose.rotation, rotation) < 1e-5
    np.testing.assert_allclose(pose.position, position, atol=1e-6 * position[2])
    assert pose.reprojection_rms_px < 1e-4      # LM stops near 1e-6 px
    # The weak-perspective start alone was measurably worse.
    assert reprojection_rms(start, pose.weak_position, shape, pixels, INTRINSICS) > 1.0


def test_too_few_points_keep_the_weak_perspective_pose():
    rng = np.random.default_rng(3)
    shape = car_like_shape(rng, 3)
    rotation, position = random_rotation(rng), np.array([0.0, 0.0, 10.0])
    pixels = INTRINSICS.project(shape @ rotation.T + position)
    pose = metric_pose(rotation, shape, pixels, INTRINSICS.fx / 10.0, INTRINSICS)
    assert not pose.refined and 'solvePnP needs 4' in pose.note
    np.testing.assert_array_equal(pose.position, pose.weak_position)


def test_reprojection_error_is_infinite_behind_the_camera():
    shape = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert reprojection_rms(np.eye(3), [0.0, 0.0, -5.0], shape, np.zeros((4, 2)), INTRINSICS) == float('inf')


def test_image_plane_pose_is_the_pixel_translation():
    rotation, position = image_plane_pose(np.eye(3), [310.5, 222.25])
    np.testing.assert_array_equal(position, [310.5, 222.25, 0.0])
    np.testing.assert_array_equal(rotation, np.eye(3))
