"""Smooth car streams (shape_estimator.synth.generate_stream, shape-bag synth --trajectory),
checked against independent computations: the poses against the road (upright, on the
plane, heading along the finite-difference velocity, smooth), the visibility against the
pose (image bounds, the far side hidden, recomputed here), the pixels against the truth
within the noise, cars leaving the image, persistent shapes and ids, the shuffled detection
order, the seed, and the bag's topics."""
from __future__ import annotations

import json

import numpy as np
import pytest

from shape_estimator.models import load_model
from shape_estimator.problem import ProblemError
from shape_estimator.resources import resolve_share_path
from shape_estimator.rotations import rotation_angle_deg
from shape_estimator.synth import (LEVEL_VIEW, RoadPath, SpeedProfile, StreamConfig, TRAJECTORIES, generate_stream)

CAR = load_model(resolve_share_path('config/models/car.yaml'))
NAMES = CAR.keypoint_names


def pinhole(points, fx=1000.0, fy=1000.0, cx=640.0, cy=360.0):
    """The pinhole image, from its definition."""
    return np.column_stack([fx * points[:, 0] / points[:, 2] + cx, fy * points[:, 1] / points[:, 2] + cy])


def world_from_camera(config: StreamConfig):
    """World (road: x along the road, y left, z up) -> camera rotation written from the
    conventions: pitch down about the camera x axis after the level view."""
    pitch = np.radians(config.camera_pitch_deg)
    c, s = np.cos(pitch), np.sin(pitch)
    down = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return down @ LEVEL_VIEW


def by_track(stream):
    tracks = {}
    for frame in stream.frames:
        for detection in frame.detections:
            tracks.setdefault(detection.track_id, []).append((frame, detection))
    return tracks


@pytest.fixture(scope='module')
def mixed():
    return generate_stream(CAR, StreamConfig(trajectory='mixed', cars=3, duration_s=30.0, rate_hz=10.0,
                                             outlier_rate=0.2, missing_rate=0.1, noise_px=1.0), seed=4)


def test_paths_and_speed_profiles_are_what_they_say():
    path = RoadPath((0.0, 0.0), 0.0).line(10.0).arc(5.0, np.pi / 2).line(3.0)
    assert path.length == pytest.approx(10.0 + 5.0 * np.pi / 2 + 3.0)
    end, heading = path.at(path.length)
    np.testing.assert_allclose(end, [15.0, 8.0], atol=1e-12)              # left turn: centre at (10, 5)
    assert heading == pytest.approx(np.pi / 2)
    middle, _ = path.at(10.0 + 5.0 * np.pi / 4)
    assert np.linalg.norm(middle - [10.0, 5.0]) == pytest.approx(5.0)
    right = RoadPath((0.0, 0.0), 0.0).line(1.0).arc(4.0, -np.pi / 2)
    np.testing.assert_allclose(right.at(right.length)[0], [5.0, -4.0], atol=1e-12)
    profile = SpeedProfile([(3.0, 6.0, 6.0), (2.0, 6.0, 0.0), (1.5, 0.0, 0.0), (2.5, 0.0, 4.0)])
    times = np.linspace(0.0, 12.0, 120001)
    speeds = np.array([profile.speed(t) for t in times])
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (speeds[1:] + speeds[:-1]) * np.diff(times))])
    for t in (1.0, 4.0, 5.5, 7.5, 12.0):
        assert profile.distance(t) == pytest.approx(integral[int(round(t * 10000))], abs=1e-6)
    assert profile.speed(5.0) == pytest.approx(0.0) and profile.speed(11.0) == pytest.approx(4.0)
    assert profile.distance(profile.time_to(30.0)) == pytest.approx(30.0, abs=1e-6)


@pytest.mark.parametrize('trajectory', [t for t in TRAJECTORIES if t != 'mixed'])
def test_poses_are_upright_on_the_road_smooth_and_heading_along_the_velocity(trajectory):
    config = StreamConfig(trajectory=trajectory, cars=2, duration_s=20.0, rate_hz=10.0, noise_px=0.0)
    stream = generate_stream(CAR, config, seed=1)
    camera = world_from_camera(config)
    eye = np.array([0.0, 0.0, config.camera_height_m])
    checked_heading = 0
    tracks = by_track(stream)
    assert len(tracks) >= 2
    for track_id, items in tracks.items():
        for (frame_a, a), (frame_b, b) in zip(items, items[1:]):
            world_a = camera.T @ a.truth.position + eye
            world_b = camera.T @ b.truth.position + eye
            assert abs(world_a[2]) < 1e-9                                  # the footprint's centre on the road
            in_world = camera.T @ a.truth.rotation
            np.testing.assert_allclose(in_world[:, 2], [0.0, 0.0, 1.0], atol=1e-9)   # upright
            if frame_b.index != frame_a.index + 1:
                continue
            dt = frame_b.time_s - frame_a.time_s
            step = world_b - world_a
            assert np.linalg.norm(step) <= 1.3 * config.speed_mps * dt + 1e-9
            # yaw rate at most speed / smallest radius (5 m) -> under 10 deg per frame at 10 Hz
            assert rotation_angle_deg(a.truth.rotation, b.truth.rotation) < 10.0
            if np.linalg.norm(step) > 0.2 * dt:                            # moving: heading = velocity direction
                heading = np.arctan2(in_world[1, 0], in_world[0, 0])
                midpoint_heading = np.arctan2(*(camera.T @ (a.truth.rotation + b.truth.rotation)[:, 0])[[1, 0]])
                direction = np.arctan2(step[1], step[0])
                assert abs(np.angle(np.exp(1j * (direction - midpoint_heading)))) < np.radians(1.0)
                assert abs(np.angle(np.exp(1j * (direction - heading)))) < np.radians(6.0)
                checked_heading += 1
    assert checked_heading > 100


def test_visibility_follows_the_pose_and_the_image(mixed):
    config = mixed.config
    camera = world_from_camera(config)
    eye = np.array([0.0, 0.0, config.camera_height_m])
    hidden_front = hidden_back = 0
    for frame in mixed.frames:
        for detection in frame.detections:
            truth = detection.truth
            points = truth.shape @ truth.rotation.T + truth.position
            image = pinhole(points)
            inside = ((image[:, 0] >= 0) & (image[:, 0] < 1280) & (image[:, 1] >= 0) & (image[:, 1] < 720)
                      & (points[:, 2] > 0.1))
            # Facing, recomputed in the world frame: outward direction of each keypoint from the
            # centroid against the direction from the centroid to the camera.
            world_points = (camera.T @ points.T).T + eye
            centre = world_points.mean(axis=0)
            outward = world_points - centre
            outward /= np.linalg.norm(outward, axis=1)[:, None]
            to_camera = (eye - centre) / np.linalg.norm(eye - centre)
            facing = outward @ to_camera > config.visibility_threshold
            np.testing.assert_array_equal(detection.visible, inside & facing)
            assert not np.any(detection.observed & ~detection.visible)      # missing is drawn among the visible
            assert np.count_nonzero(detection.observed) >= 9
            # Semantics: the far side of the car is hidden.
            heading = np.arctan2(*(camera.T @ truth.rotation[:, 0])[[1, 0]])
            bearing = np.arctan2(centre[1], centre[0])
            relative = np.degrees(np.angle(np.exp(1j * (heading - bearing))))
            if abs(relative) < 20:                                        # driving away: we see its back
                assert not any(detection.visible[NAMES.index(n)]
                               for n in ('left_headlight_outer', 'right_headlight_outer'))
                hidden_front += 1
            if abs(abs(relative) - 180) < 20:                              # coming toward us: its front
                assert not any(detection.visible[NAMES.index(n)]
                               for n in ('left_taillight_outer', 'right_taillight_outer'))
                hidden_back += 1
    assert hidden_front > 20 and hidden_back > 20


def test_pixels_match_the_truth_within_the_noise(mixed):
    residuals, outliers_in_image = [], 0
    for frame in mixed.frames:
        for detection in frame.detections:
            truth = detection.truth
            image = pinhole(truth.shape @ truth.rotation.T + truth.position)
            inliers = truth.inliers
            np.testing.assert_array_equal(inliers | truth.outliers, detection.observed)
            assert not np.any(inliers & truth.outliers)
            assert int(truth.outliers.sum()) == int(round(0.2 * detection.observed.sum()))
            residuals.append(detection.keypoints[inliers] - image[inliers])
            points = detection.keypoints[truth.outliers]
            outliers_in_image += int(np.all((points >= 0) & (points <= [1280, 720])))
            assert np.all(detection.keypoints[~detection.observed] == 0.0)
            # the truth's weak-perspective scale and translation at the centroid's depth
            depth = float(np.mean((truth.shape @ truth.rotation.T + truth.position)[:, 2]))
            assert truth.scale == pytest.approx(1000.0 / depth)
            np.testing.assert_allclose(truth.translation, 1000.0 * truth.position[:2] / depth + [640.0, 360.0])
    residuals = np.concatenate(residuals)
    assert len(residuals) > 2000
    assert np.max(np.abs(residuals)) < 5.0 and 0.95 < np.std(residuals) < 1.05
    assert abs(np.mean(residuals)) < 0.05


def test_shapes_persist_per_car_ids_and_order(mixed):
    tracks = by_track(mixed)
    assert len(tracks) >= 5
    coefficients = {}
    for track_id, items in tracks.items():
        first = items[0][1].truth.metric_coefficients
        assert first.sum() == pytest.approx(1.0) and np.all(first >= 0)
        for _, detection in items:
            np.testing.assert_array_equal(detection.truth.metric_coefficients, first)
        coefficients[track_id] = first
    values = list(coefficients.values())
    assert min(np.linalg.norm(a - b) for i, a in enumerate(values) for b in values[i + 1:]) > 0.05
    unsorted = 0
    for frame in mixed.frames:
        assert [d.detection_id for d in frame.detections] == list(range(len(frame.detections)))
        ids = [d.track_id for d in frame.detections]
        assert len(set(ids)) == len(ids)
        unsorted += ids != sorted(ids)
    assert unsorted > 20                                  # the order in the message is shuffled
    persistent = generate_stream(CAR, StreamConfig(trajectory='mixed', cars=3, duration_s=30.0, outlier_rate=0.2,
                                                   missing_rate=0.1, persistent_ids=True), seed=4)
    for frame, other in zip(persistent.frames, mixed.frames):
        assert [d.detection_id for d in frame.detections] == [d.track_id for d in frame.detections]
        np.testing.assert_array_equal([d.track_id for d in frame.detections], [d.track_id for d in other.detections])


def test_cars_enter_and_leave_the_image():
    config = StreamConfig(trajectory='pass', cars=1, duration_s=40.0, rate_hz=10.0, speed_mps=6.0)
    stream = generate_stream(CAR, config, seed=2)
    assert len(stream.cars) >= 3
    tracks = by_track(stream)
    for car in stream.cars:
        frames = [frame.index for frame, _ in tracks.get(car.track_id, [])]
        if not frames or not (0 < car.start_s and car.end_s < 39.0):
            continue
        # Detected on one stretch, then never again (a new car is a new track).
        assert frames == list(range(frames[0], frames[-1] + 1))
        after = [f for f in stream.frames[frames[-1] + 1:] if f.time_s <= car.end_s]
        before = [f for f in stream.frames[:frames[0]] if f.time_s >= car.start_s]
        assert after or before                            # on the road, out of view at one end
        for frame in after + before:
            assert car.track_id in frame.undetected
            assert all(d.track_id != car.track_id for d in frame.detections)
    # While leaving, only keypoints inside the image are observed.
    for items in tracks.values():
        for _, detection in items:
            truth = detection.truth
            image = pinhole(truth.shape @ truth.rotation.T + truth.position)[detection.observed]
            assert np.all((image >= 0) & (image <= [1280, 720]))
    partial = [d for items in tracks.values() for _, d in items
               if np.any(~detection_in_image(d) & facing_only(d, config))]
    assert partial                                        # some cars were cut by the image border


def detection_in_image(detection):
    truth = detection.truth
    points = truth.shape @ truth.rotation.T + truth.position
    image = pinhole(points)
    return (image[:, 0] >= 0) & (image[:, 0] < 1280) & (image[:, 1] >= 0) & (image[:, 1] < 720) & (points[:, 2] > 0.1)


def facing_only(detection, config):
    from shape_estimator.synth import facing_camera
    truth = detection.truth
    return facing_camera(truth.shape, truth.rotation, truth.position, config.visibility_threshold)


def test_seed_fixes_everything_and_observations_do_not_move_the_cars():
    config = StreamConfig(trajectory='mixed', cars=2, duration_s=8.0, outlier_rate=0.3)
    first, again = generate_stream(CAR, config, seed=9), generate_stream(CAR, config, seed=9)
    for a, b in zip(first.frames, again.frames):
        assert [d.track_id for d in a.detections] == [d.track_id for d in b.detections]
        for x, y in zip(a.detections, b.detections):
            np.testing.assert_array_equal(x.keypoints, y.keypoints)
    quiet = generate_stream(CAR, StreamConfig(trajectory='mixed', cars=2, duration_s=8.0, noise_px=3.0), seed=9)
    assert [(c.track_id, c.pattern, c.start_s) for c in quiet.cars] == [(c.track_id, c.pattern, c.start_s)
                                                                        for c in first.cars]
    poses_first = {(f.index, d.track_id): d.truth.rotation for f in first.frames for d in f.detections}
    poses_quiet = {(f.index, d.track_id): d.truth.rotation for f in quiet.frames for d in f.detections}
    common = set(poses_first) & set(poses_quiet)
    assert len(common) > 50
    for key in common:
        np.testing.assert_array_equal(poses_first[key], poses_quiet[key])
    other = generate_stream(CAR, config, seed=10)
    assert [c.start_s for c in other.cars] != [c.start_s for c in first.cars]


def test_weak_streams_are_eq_10():
    stream = generate_stream(CAR, StreamConfig(trajectory='circle', cars=2, duration_s=3.0, camera='weak',
                                               noise_px=0.0), seed=3)
    count = 0
    for frame in stream.frames:
        for detection in frame.detections:
            truth = detection.truth
            assert truth.position is None
            image = truth.scale * truth.shape @ truth.rotation[:2].T + truth.translation
            np.testing.assert_allclose(detection.keypoints[detection.observed], image[detection.observed], atol=1e-9)
            count += 1
    assert count == 2 * len(stream.frames)


def test_bad_stream_settings_name_the_field():
    for field, value in (('trajectory', 'zigzag'), ('duration_s', 0.0), ('cars', 0), ('outlier_rate', 1.0),
                         ('visibility_threshold', 2.0), ('rate_hz', -1.0)):
        with pytest.raises(ProblemError) as error:
            StreamConfig(**{field: value})
        assert error.value.field == field


def test_shape_bag_synth_trajectory_writes_tracks(tmp_path, capsys):
    from msg_adapters.keypoints import frame_from_message
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    from shape_estimator.bag import SCENE_METADATA_KEY, bag_info, deserialize, read_messages
    from shape_estimator.cli import bag as bag_cli
    from shape_estimator.evaluation import load_truth_frames

    for persistent in (False, True):
        path = tmp_path / f'bag{persistent}'
        arguments = ['synth', '-o', str(path), '--trajectory', 'mixed', '--cars', '3', '--duration', '3',
                     '--outlier-rate', '0.2', '--seed', '4']
        assert bag_cli.main(arguments + (['--persistent-ids'] if persistent else [])) == 0
        assert '30 frames' in capsys.readouterr().out
        info = bag_info(path)
        metadata = info.custom_json(SCENE_METADATA_KEY)
        assert metadata['stream']['persistent_ids'] is persistent and metadata['input_type'] == 'point_cloud2'
        stream = generate_stream(CAR, StreamConfig(trajectory='mixed', cars=3, duration_s=3.0, outlier_rate=0.2,
                                                   persistent_ids=persistent), seed=4)
        truths = [json.loads(deserialize(m).data) for m in read_messages(path, ['/ground_truth/scenes'])]
        clouds = [deserialize_message(m.data, PointCloud2) for m in read_messages(path, ['/keypoints'])]
        assert len(truths) == len(clouds) == len(stream.frames) == 30
        load_truth_frames(truths)                       # the evaluation reads the truth as before
        for truth, cloud, frame in zip(truths, clouds, stream.frames):
            decoded = frame_from_message('point_cloud2', cloud, ['car'], 'car')
            by_index = {d.index: d for d in decoded.detections}
            assert [d['track_id'] for d in truth['detections']] == [d.track_id for d in frame.detections]
            for entry, detection in zip(truth['detections'], frame.detections):
                expected_index = detection.track_id if persistent else detection.detection_id
                assert entry['index'] == expected_index
                np.testing.assert_allclose(by_index[entry['index']].keypoints, detection.keypoints, atol=1e-3)
                np.testing.assert_allclose(entry['rotation'], detection.truth.rotation)
            assert truth['undetected'] == list(frame.undetected)
    assert bag_cli.main(['synth', '-o', str(tmp_path / 'x'), '--trajectory', 'pass', '--depth', '10']) == 2
    assert '--depth: for independent views only' in capsys.readouterr().err
    assert bag_cli.main(['synth', '-o', str(tmp_path / 'x'), '--trajectory', 'pass', '--duration', '0']) == 2
    assert capsys.readouterr().err.startswith('error: --duration: ')
