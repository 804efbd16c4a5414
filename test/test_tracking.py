"""Tracks over car streams (shape_estimator.tracking) against the streams' ground truth:
association of crossing, appearing and disappearing cars with and without persistent ids and
with dropped frames (identity switches counted against the truth), the hysteresis of the
track states, the constant-velocity prediction and its keypoints against an exact motion and
the pinhole written here, the solver's extra start repairing a frame it gets wrong alone, an
injected flip flagged and kept out of the track, the shape fused over a 10 Hz stream against
the single frames, and the simplex QP against its KKT conditions and SLSQP."""
from __future__ import annotations

import functools
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import minimize

from shape_estimator.camera import Intrinsics
from shape_estimator.detections import Detection
from shape_estimator.evaluation import shape_error
from shape_estimator.models import load_model
from shape_estimator.perspective import CameraShapeSharp, Hypothesis, reflection_twins
from shape_estimator.problem import ProblemError
from shape_estimator.resources import resolve_share_path
from shape_estimator.rotations import exp_so3, rotation_angle_deg
from shape_estimator.synth import StreamConfig, generate_stream, road_rotation
from shape_estimator.tracking import (CONFIRMED, TENTATIVE, FusionTerm, Tracker, TrackerConfig, Trackers,
                                      fuse_shape, identity_switches, simplex_qp)

CAR = load_model(resolve_share_path('config/models/car.yaml'))
INTRINSICS = Intrinsics(1000.0, 1000.0, 640.0, 360.0)
K = CAR.num_shapes


def stamp_ns(frame) -> int:
    return int(round(frame.time_s * 1e9))


def detections_of(frame):
    return [Detection.create('car', d.keypoints, d.weights, d.detection_id) for d in frame.detections]


def noisy_estimate(detection, rng, weak=False, rotation_deg=2.0, position_fraction=0.02):
    """What a good solve returns, without solving: the truth with some pose error."""
    truth = detection.truth
    rotation = exp_so3(rng.normal(scale=np.radians(rotation_deg) / np.sqrt(3), size=3)) @ truth.rotation
    if weak:      # the image position within a pixel, the scale within position_fraction
        scale = truth.scale * (1 + rng.normal(scale=position_fraction))
        translation = truth.translation + rng.normal(scale=1.0, size=2)
        position = np.array([translation[0] / scale, translation[1] / scale, 1 / scale])
    else:
        position = truth.position * (1 + rng.normal(scale=position_fraction, size=3))
    return SimpleNamespace(rotation=rotation, position=position, coefficients=truth.metric_coefficients,
                           suspect='', shape_information=None, shape_gradient=None, prior_weight=0.0)


def run_tracker(stream, tracker, seed=0, drop=(), weak=False):
    """Associate every frame (but the dropped ones) and update with noisy truth; returns the
    (frame, truth id, track id) triples and the frames' pairs."""
    rng = np.random.default_rng(seed)
    assignments = []
    for frame in stream.frames:
        if frame.index in drop:
            continue
        pairs = tracker.associate(stamp_ns(frame), detections_of(frame))
        assert len(pairs) == len(frame.detections)
        for (detection, track), item in zip(pairs, frame.detections):
            assert track is not None
            tracker.update(track, stamp_ns(frame), noisy_estimate(item, rng, weak))
            assignments.append((frame.index, item.track_id, track.track_id))
    return assignments


def image_boxes(frame):
    boxes = {}
    for d in frame.detections:
        truth = d.truth
        image = INTRINSICS.project(truth.shape @ truth.rotation.T + truth.position)[d.visible]
        boxes[d.track_id] = (image.min(axis=0), image.max(axis=0))
    return boxes


def overlapping_frames(stream) -> int:
    count = 0
    for frame in stream.frames:
        boxes = list(image_boxes(frame).values())
        count += any(np.all(a[0] < b[1]) and np.all(b[0] < a[1]) for i, a in enumerate(boxes) for b in boxes[i + 1:])
    return count


# ---------------------------------------------------------------------------- association
@pytest.mark.parametrize('persistent', [False, True])
def test_crossing_cars_keep_their_identities(persistent):
    # Two cars on a roundabout pass in front of each other in the image twice a lap.
    config = StreamConfig(trajectory='circle', cars=2, duration_s=20.0, rate_hz=10.0, outlier_rate=0.2,
                          persistent_ids=persistent)
    stream = generate_stream(CAR, config, seed=1)
    assert overlapping_frames(stream) > 30
    tracker = Tracker('car', CAR, INTRINSICS, TrackerConfig(persistent_ids=persistent))
    result = identity_switches(run_tracker(stream, tracker))
    assert result['switches'] == 0 and result['merges'] == 0
    assert {truth: len(ids) for truth, ids in result['tracks_per_object'].items()} == {0: 1, 1: 1}
    assert sorted(t.state for t in tracker.tracks) == [CONFIRMED, CONFIRMED]


def test_crossing_lanes_three_cars_and_weak_perspective():
    config = StreamConfig(trajectory='pass', cars=3, duration_s=30.0, rate_hz=10.0, outlier_rate=0.2)
    stream = generate_stream(CAR, config, seed=5)
    assert overlapping_frames(stream) > 10
    result = identity_switches(run_tracker(stream, Tracker('car', CAR, INTRINSICS)))
    assert result['switches'] == 0 and result['merges'] == 0
    assert all(len(ids) == 1 for ids in result['tracks_per_object'].values())
    weak = generate_stream(CAR, StreamConfig(trajectory='circle', cars=2, duration_s=10.0, camera='weak',
                                             outlier_rate=0.2), seed=2)
    result = identity_switches(run_tracker(weak, Tracker('car', CAR, None), weak=True))
    assert result['switches'] == 0 and result['merges'] == 0


def test_appearing_and_disappearing_cars_get_one_track_each():
    config = StreamConfig(trajectory='mixed', cars=2, duration_s=60.0, rate_hz=10.0, outlier_rate=0.1)
    stream = generate_stream(CAR, config, seed=3)
    tracker = Tracker('car', CAR, INTRINSICS)
    assignments = run_tracker(stream, tracker)
    result = identity_switches(assignments)
    truths = {truth for _, truth, _ in assignments}
    assert len(truths) >= 6                               # cars came and went
    assert result['switches'] == 0 and result['merges'] == 0
    assert all(len(ids) == 1 for ids in result['tracks_per_object'].values())
    # every car's track was deleted within max_misses frames after its last detection
    last_frame = {}
    for frame_index, truth, track_id in assignments:
        last_frame[track_id] = frame_index
    alive = {t.track_id for t in tracker.tracks}
    final = stream.frames[-1].index
    for track_id, last in last_frame.items():
        if final - last >= tracker.config.max_misses:
            assert track_id not in alive
        elif final == last:
            assert track_id in alive


def test_a_new_car_keeps_its_track_while_its_first_estimates_are_still_being_solved():
    """The node associates a frame when it hands it to a solver and updates the track when the
    answer is back: with 6 frames in the solvers, a new car's next frames are matched against
    its first detection's keypoints alone. At 40 % outliers both carry outliers at independent
    keypoints, and these frames must still find the car's track."""
    lag = 6
    switches = tracks = cars = 0
    for seed in range(4):
        config = StreamConfig(trajectory='pass', cars=1, duration_s=6.0, rate_hz=30.0, outlier_rate=0.4)
        stream = generate_stream(CAR, config, seed=seed)
        tracker = Tracker('car', CAR, INTRINSICS)
        rng = np.random.default_rng(seed)
        pending, assignments = [], []
        for frame in stream.frames:
            pairs = tracker.associate(stamp_ns(frame), detections_of(frame))
            pending.append((frame, pairs))
            assignments += [(frame.index, item.track_id, track.track_id)
                            for (_, track), item in zip(pairs, frame.detections) if track is not None]
            while len(pending) > lag:
                done, done_pairs = pending.pop(0)
                for (_, track), item in zip(done_pairs, done.detections):
                    if track is not None:
                        tracker.update(track, stamp_ns(done), noisy_estimate(item, rng))
        result = identity_switches(assignments)
        switches += result['switches'] + result['merges']
        tracks += sum(len(ids) for ids in result['tracks_per_object'].values())
        cars += len(result['tracks_per_object'])
    assert cars >= 4
    assert switches == 0 and tracks == cars


def test_dropped_frames_and_a_long_gap():
    config = StreamConfig(trajectory='circle', cars=2, duration_s=12.0, rate_hz=10.0, outlier_rate=0.1)
    stream = generate_stream(CAR, config, seed=4)
    # frames dropped before association (the node's queue): single ones and a burst of 0.5 s
    drop = set(range(3, 120, 4)) | set(range(60, 65))
    tracker = Tracker('car', CAR, INTRINSICS)
    result = identity_switches(run_tracker(stream, tracker, drop=drop))
    assert result['switches'] == 0 and result['merges'] == 0
    # a gap longer than max_coast_s ends the tracks: the cars come back as new tracks
    gap = set(range(40, 55))
    tracker = Tracker('car', CAR, INTRINSICS, TrackerConfig(max_coast_s=1.0))
    assignments = run_tracker(stream, tracker, drop=gap)
    before = {track for frame, _, track in assignments if frame < 40}
    after = {track for frame, _, track in assignments if frame >= 55}
    assert len(before) == len(after) == 2 and not before & after


def test_persistent_ids_decide_even_against_the_image():
    config = StreamConfig(trajectory='circle', cars=2, duration_s=3.0, rate_hz=10.0, persistent_ids=True)
    stream = generate_stream(CAR, config, seed=6)
    tracker = Tracker('car', CAR, INTRINSICS, TrackerConfig(persistent_ids=True))
    run_tracker(stream, tracker)
    by_key = {t.key: t for t in tracker.tracks}
    assert set(by_key) == {0, 1}
    # the same id far from its track's prediction is still that track; a new id is a new track
    frame = stream.frames[-1]
    stamp = stamp_ns(frame) + 100_000_000
    moved = Detection.create('car', frame.detections[0].keypoints + 300.0, frame.detections[0].weights, 0)
    fresh = Detection.create('car', frame.detections[1].keypoints, frame.detections[1].weights, 7)
    (_, first), (_, second) = tracker.associate(stamp, [moved, fresh])
    assert first is by_key[0] and second.key == 7 and second.state == TENTATIVE
    assert by_key[1].misses == 1


def test_hysteresis_confirms_after_m_of_n_and_deletes_after_k_misses():
    config = StreamConfig(trajectory='circle', cars=1, duration_s=3.0, rate_hz=10.0, noise_px=0.5)
    stream = generate_stream(CAR, config, seed=7)
    settings = TrackerConfig(confirm_hits=3, confirm_window=5, max_misses=4, max_coast_s=10.0)
    tracker = Tracker('car', CAR, INTRINSICS, settings)
    frames = stream.frames
    states = []
    for frame in frames[:2]:
        (_, track), = tracker.associate(stamp_ns(frame), detections_of(frame))
        states.append(track.state)
    assert states == [TENTATIVE, TENTATIVE]
    tracker.associate(stamp_ns(frames[2]), [])                              # a miss: 2 hits of 3 rounds
    (_, track), = tracker.associate(stamp_ns(frames[3]), detections_of(frames[3]))
    assert track.state == CONFIRMED and sum(track.hits) == 3
    for i, frame in enumerate(frames[4:8]):                                 # 4 misses in a row
        tracker.associate(stamp_ns(frame), [])
        assert (track.state == CONFIRMED) == (i < 3)
    assert tracker.tracks == []
    # a detection seen twice in 5 rounds never gets confirmed and is dropped
    tracker = Tracker('car', CAR, INTRINSICS, settings)
    (_, spurious), = tracker.associate(stamp_ns(frames[10]), detections_of(frames[10]))
    tracker.associate(stamp_ns(frames[11]), detections_of(frames[11]))
    for frame in frames[12:15]:
        tracker.associate(stamp_ns(frame), [])
    assert spurious.state == 'deleted' and tracker.tracks == []
    # detections that cannot be tracked get no track
    rejected = Detection.rejected('car', 3, 'bad category')
    few = Detection.create('car', np.zeros((26, 2)), np.r_[np.ones(2), np.zeros(24)], 4)
    other = Detection.create('human', np.zeros((26, 2)), np.ones(26), 5)
    assert [track for _, track in tracker.associate(0, [rejected, few, other])] == [None, None, None]


def test_trackers_split_categories_with_unique_ids():
    human = load_model(resolve_share_path('config/models/human.yaml'))
    trackers = Trackers({'car': CAR, 'human': human}, INTRINSICS)
    frame = generate_stream(CAR, StreamConfig(trajectory='circle', cars=2, duration_s=0.1), seed=1).frames[0]
    people = [Detection.create('human', np.full((human.num_keypoints, 2), 100.0) + 10 * i,
                               np.ones(human.num_keypoints), 9) for i in range(2)]
    pairs = trackers.associate(0, detections_of(frame)[:1] + people + detections_of(frame)[1:])
    ids = [track.track_id for _, track in pairs]
    assert len(set(ids)) == 4
    assert [track.category for _, track in pairs] == ['car', 'human', 'human', 'car']


# ---------------------------------------------------------------------------- prediction
def arc_pose(config, t, speed=6.0, radius=8.0, centre=(20.0, 3.0)):
    """A car driving counterclockwise on a circle (constant speed and turn rate), posed by the
    stream generator's road conventions."""
    from shape_estimator.synth import car_pose
    angle = speed / radius * t
    road = (centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle))
    return car_pose(config, road, angle + np.pi / 2)


def test_constant_velocity_prediction_is_exact_on_constant_motion():
    tracker = Tracker('car', CAR, INTRINSICS)
    frame = generate_stream(CAR, StreamConfig(trajectory='circle', cars=1, duration_s=0.1), seed=1).frames[0]
    (_, track), = tracker.associate(0, detections_of(frame))
    config = StreamConfig()
    coefficients = np.random.default_rng(0).dirichlet(np.ones(K))
    for step in range(5):
        t = step * 0.1
        rotation_t, position_t = arc_pose(config, t)
        estimate = SimpleNamespace(rotation=rotation_t, position=position_t,
                                   coefficients=coefficients, suspect='', shape_information=None,
                                   shape_gradient=None, prior_weight=0.0)
        assert tracker.update(track, int(round(t * 1e9)), estimate).status == ''
    ahead = 0.65
    rotation, position = track.predicted_pose(int(round(ahead * 1e9)))
    true_rotation, true_position = arc_pose(config, ahead)
    assert rotation_angle_deg(rotation, true_rotation) < 1e-6
    np.testing.assert_allclose(position, true_position, atol=1e-9)
    hypothesis = track.prediction(int(round(ahead * 1e9)))
    assert isinstance(hypothesis, Hypothesis) and 'track' in hypothesis.source
    np.testing.assert_allclose(hypothesis.coefficients, coefficients)
    # the predicted keypoints are the pinhole image of the track's shape at that pose
    shape = np.tensordot(coefficients, CAR.shapes, axes=1)
    camera = shape @ rotation.T + position
    expected = np.column_stack([1000 * camera[:, 0] / camera[:, 2] + 640, 1000 * camera[:, 1] / camera[:, 2] + 360])
    np.testing.assert_allclose(track.predicted_keypoints(int(round(ahead * 1e9))), expected, atol=1e-6)
    # an estimate far from the prediction is reported, with the angle
    flipped = SimpleNamespace(rotation=exp_so3([0.0, np.pi / 3, 0.0]) @ rotation, position=position)
    assert 'rotation 60 deg' in track.consistency(int(round(ahead * 1e9)), flipped)
    jumped = SimpleNamespace(rotation=rotation, position=position * 1.5)
    assert 'position' in track.consistency(int(round(ahead * 1e9)), jumped)


# ---------------------------------------------------------------------------- with the solver
def shipped_solver(intrinsics=INTRINSICS):
    """CameraShapeSharp as config/params.yaml builds it for the car (certificate search off)."""
    return CameraShapeSharp(CAR.shapes, 10.0, intrinsics=intrinsics, certify_evaluations=0, sdp_fallback=False)


def solve(solver, detection, hypotheses=()):
    weights = detection.weights
    return solver.solve(np.where(weights[:, None] > 0, detection.keypoints, 0.0), weights, hypotheses=hypotheses)


def tracked(stream, solver, frames, tracker=None):
    """Solve the frames in order with the track's prediction; returns the tracker and the
    (frame, stream detection, track, estimate, update) of every detection."""
    tracker = tracker or Tracker('car', CAR, INTRINSICS)
    out = []
    for frame in frames:
        for (detection, track), item in zip(tracker.associate(stamp_ns(frame), detections_of(frame)),
                                            frame.detections):
            hint = track.prediction(stamp_ns(frame))
            estimate = solve(solver, item, [hint] if hint is not None else [])
            out.append((frame, item, track, estimate, tracker.update(track, stamp_ns(frame), estimate)))
    return tracker, out


def test_the_prediction_repairs_a_frame_the_solver_gets_wrong_alone():
    # 40 % outliers on 12 observed keypoints, 30 m away: frame 48 of this stream is one where
    # the solver alone finds no pose with 4 inliers (before 2a5332c: it ended 156 deg off, its P3P
    # and affine consensus locked onto outliers).
    stream = generate_stream(CAR, StreamConfig(trajectory='turn', cars=1, duration_s=8.0, rate_hz=10.0,
                                               outlier_rate=0.4), seed=0)
    solver = shipped_solver()
    tracker, history = tracked(stream, solver, stream.frames[40:48])
    assert all(rotation_angle_deg(e.rotation, item.truth.rotation) < 10 for _, item, _, e, _ in history)
    frame = stream.frames[48]
    (detection, track), = tracker.associate(stamp_ns(frame), detections_of(frame))
    item = frame.detections[0]
    try:
        alone = solve(solver, item)
    except ProblemError:
        alone = None                                                        # no answer without the track
    if alone is not None:
        assert rotation_angle_deg(alone.rotation, item.truth.rotation) > 90, 'the solver alone got this frame right'
        assert 'rotation' in track.consistency(stamp_ns(frame), alone)       # the check catches it
    hinted = solve(solver, item, [track.prediction(stamp_ns(frame))])
    assert rotation_angle_deg(hinted.rotation, item.truth.rotation) < 5
    assert np.count_nonzero(hinted.weak.inliers & ~item.truth.inliers) == 0
    if alone is not None:
        assert hinted.cost < alone.cost                                     # on the frame's own robust cost
    assert tracker.update(track, stamp_ns(frame), hinted).status == ''


def flipped_frame(item, rng, noise_px=1.0):
    """The keypoints of the reflection twin of the true pose (about the visible keypoints'
    plane, the centroid kept in place), with fresh noise: a frame whose data say 'flipped'."""
    truth = item.truth
    visible = item.observed
    twin = reflection_twins(truth.rotation, truth.shape[visible])[0]
    centroid = truth.shape[visible].mean(axis=0)
    position = truth.position + (truth.rotation - twin) @ centroid
    image = INTRINSICS.project(truth.shape @ twin.T + position) + rng.normal(scale=noise_px, size=(len(truth.shape), 2))
    keypoints = np.where(visible[:, None], image, 0.0)
    return SimpleNamespace(keypoints=keypoints, weights=item.weights, truth=truth, observed=visible,
                           detection_id=item.detection_id, track_id=item.track_id), twin


def test_an_injected_flip_is_flagged_and_kept_out_of_the_track():
    stream = generate_stream(CAR, StreamConfig(trajectory='pass', cars=1, duration_s=4.0, rate_hz=10.0,
                                               noise_px=1.0), seed=1)
    solver = shipped_solver()
    frames = stream.frames[5:30]
    tracker, history = tracked(stream, solver, frames[:12])
    track = history[-1][2]
    assert track.confirmed and all(rotation_angle_deg(e.rotation, i.truth.rotation) < 10 for _, i, _, e, _ in history)
    rng = np.random.default_rng(3)
    flagged = 0
    for k in (12, 17):                                   # two single-frame flips, 0.5 s apart
        frame = frames[k]
        item, twin = flipped_frame(frame.detections[0], rng)
        assert rotation_angle_deg(twin, item.truth.rotation) > tracker.config.max_rotation_deg
        fused_before = track.fused_coefficients
        poses_before = len(track.poses)
        (_, same), = tracker.associate(stamp_ns(frame), [Detection.create('car', item.keypoints, item.weights, 0)])
        assert same is track
        estimate = solve(solver, item, [track.prediction(stamp_ns(frame))])
        update = tracker.update(track, stamp_ns(frame), estimate)
        error = rotation_angle_deg(estimate.rotation, item.truth.rotation)
        # Either the prediction won on this frame's own cost, or the flip is reported and
        # neither moves the track nor enters its shape.
        assert error < 10 or (update.status and not update.adopted and not update.fused)
        if update.status:
            flagged += 1
            assert len(track.poses) == poses_before
            np.testing.assert_array_equal(track.fused_coefficients, fused_before)
        _, after = tracked(stream, solver, frames[k + 1:k + 5], tracker)
        for _, clean, _, e, u in after:                  # the next frames are right and consistent
            assert rotation_angle_deg(e.rotation, clean.truth.rotation) < 10 and u.status == ''
    assert flagged == 2                                  # the flip did win its frames' cost: both caught


def test_two_consistent_surprises_are_adopted():
    tracker = Tracker('car', CAR, INTRINSICS, TrackerConfig(adopt_after=2))
    frame = generate_stream(CAR, StreamConfig(trajectory='circle', cars=1, duration_s=0.1), seed=1).frames[0]
    (_, track), = tracker.associate(0, detections_of(frame))
    rotation, position = road_rotation(0.2, 0.1, 0.0), np.array([0.0, 1.0, 15.0])

    def at(rotation_):      # with a shape term (information, gradient), so that consistent frames are fused
        return SimpleNamespace(rotation=rotation_, position=position, coefficients=np.full(K, 1 / K), suspect='',
                               shape_information=np.eye(K), shape_gradient=np.zeros(K), prior_weight=0.0)
    for step in range(3):
        assert tracker.update(track, step * 100_000_000, at(rotation)).fused
    assert len(track.terms) == 3 and track.fused_coefficients is not None
    turned = exp_so3([0.0, np.pi / 2, 0.0]) @ rotation
    first = tracker.update(track, 300_000_000, at(turned))
    assert first.status and not first.adopted and len(track.terms) == 3
    second = tracker.update(track, 400_000_000, at(turned))
    assert second.status and second.adopted
    assert rotation_angle_deg(track.predicted_pose(500_000_000)[0], turned) < 1e-6
    # The frames fused before disagree with the adopted poses: the fused shape starts anew.
    assert len(track.terms) == 0 and track.fused_coefficients is None
    assert tracker.update(track, 500_000_000, at(turned)).fused and len(track.terms) == 1


def test_a_coasting_track_does_not_take_a_new_car_its_own_new_track_fits():
    """A car leaves the image while another enters 500 px away: the leaving car's confirmed
    track, coasting with its gate grown, must not take the entering car's detection from the
    entering car's own (tentative) track, which fits it within 10 px."""
    tracker = Tracker('car', CAR, INTRINSICS)
    grid = np.stack(np.meshgrid(np.linspace(0.0, 800.0, 5), np.linspace(0.0, 300.0, 4)), -1).reshape(-1, 2)
    leaving = np.full((CAR.num_keypoints, 2), np.nan)
    leaving[:len(grid)] = grid + [900.0, 300.0]
    weights = np.isfinite(leaving[:, 0]).astype(float)

    def detection(keypoints, index):
        return Detection.create('car', np.nan_to_num(keypoints), weights, index)
    step = 100_000_000
    tracks = [tracker.associate(i * step, [detection(leaving + [5.0 * i, 0.0], 0)])[0][1] for i in range(4)]
    assert len({t.track_id for t in tracks}) == 1 and tracks[0].confirmed
    entering = leaving - [500.0, 0.0]
    pairs = tracker.associate(4 * step, [detection(leaving + [20.0, 0.0], 0), detection(entering, 1)])
    new_track = pairs[1][1]
    assert new_track is not tracks[0] and not new_track.confirmed
    # The leaving car is gone; the entering one moved 10 px. Within the coasting track's gate:
    gate = tracker.gate(tracks[0], tracks[0].predicted_keypoints(5 * step), 5 * step)
    moved = entering + [10.0, 0.0]
    assert tracker.association_cost(detection(moved, 1), tracks[0].predicted_keypoints(5 * step), 0.25) < gate
    (_, track), = tracker.associate(5 * step, [detection(moved, 1)])
    assert track is new_track


@functools.lru_cache(maxsize=None)
def tracked_car(trajectory: str, seed: int):
    """5 s of one car at 10 Hz (20 % outliers, 1 px), solved in order with the track's
    prediction: (its 51 frames, tracked()'s records)."""
    stream = generate_stream(CAR, StreamConfig(trajectory=trajectory, cars=1, duration_s=6.0, rate_hz=10.0,
                                               outlier_rate=0.2, noise_px=1.0), seed=seed)
    car = stream.cars[0]
    frames = [f for f in stream.frames if any(d.track_id == car.track_id for d in f.detections)][:51]
    assert len(frames) == 51                              # 5 s of the car
    _, out = tracked(stream, shipped_solver(), frames)
    assert len({track.track_id for _, _, track, _, _ in out}) == 1
    return frames, out


@functools.lru_cache(maxsize=None)
def fused_over_a_stream(trajectory: str, seed: int):
    """tracked_car's stream: {age: (fused shape error after the frames up to that age, median
    single-frame shape error of those frames, median single-frame error of all 51 frames)} at 1
    and 5 s."""
    frames, out = tracked_car(trajectory, seed)
    single = [shape_error(e.coefficients, item.truth.metric_coefficients, CAR.shapes) for _, item, _, e, _ in out]
    result = {}
    for index, (frame, item, _, _, update) in enumerate(out):
        age = round(frame.time_s - frames[0].time_s, 3)
        if age in (1.0, 5.0):
            result[age] = (shape_error(update.fused_coefficients, item.truth.metric_coefficients, CAR.shapes),
                           float(np.median(single[:index + 1])), float(np.median(single)))
    return result


def short_of_half(measured: str):
    return pytest.mark.xfail(strict=True, reason=(
        f'measured: {measured}; the frames see the car from nearly one direction, which leaves part of its shape '
        'traded against the poses: the fused shape is the posterior mean of the frames\' joint estimate '
        '(test_the_fused_shape_is_the_joint_estimate_of_the_frames), and the frames\' data cost at the true shape '
        'is within the noise (4-8 px^2 for 11 unknowns) of its minimum; with the true poses the same frames '
        'give 0.002-0.015 m: the target is not reached on this stream. The information bound '
        '(bench/bench_fusion_bound.py, docs/benchmarks.md) puts the ideal estimator at 0.52-0.54 of the single '
        'frames after 1 s (median over 30 cars) and the tracker within 5 % of it: after 1 s the data do not hold '
        'half the single-frame error'))


# (trajectory, seed, age): the targets met, or marked with what was measured (single frames:
# the median single-frame error of the frames up to that age / of all 51).
FUSED_TARGETS = [
    pytest.param('pass', 3, 1.0, marks=short_of_half(
        'fused 0.028 m after 1 s against single frames 0.025 m (up to 1 s) / 0.032 m (all); the mean shape is '
        '0.100 m off')),
    pytest.param('pass', 3, 5.0, marks=short_of_half(
        'fused 0.019 m after 5 s against single frames 0.032 / 0.032 m (the car passes seen from one side)')),
    pytest.param('turn', 3, 1.0, marks=short_of_half(
        'fused 0.019 m after 1 s against single frames 0.034 / 0.032 m (the car drives away, seen from behind, '
        'for its first seconds)')),
    ('turn', 3, 5.0),            # 0.003 m against 0.032 / 0.032 m
    pytest.param('stop_and_go', 3, 1.0, marks=short_of_half(
        'fused 0.041 m after 1 s against single frames 0.036 / 0.035 m (the car waits at 15 m, seen from behind, '
        '10 inliers a frame; the mean shape is 0.038 m off)')),
    pytest.param('stop_and_go', 3, 5.0, marks=short_of_half(
        'fused 0.029 m after 5 s against single frames 0.035 / 0.035 m (as after 1 s, then driving off still '
        'seen from behind)')),
    ('pass', 1, 1.0),            # 0.007 m against 0.015 / 0.028 m (0.48 of it)
    ('pass', 1, 5.0),            # 0.008 m against 0.028 / 0.028 m
]


@pytest.mark.parametrize('trajectory, seed, age', FUSED_TARGETS)
def test_fused_shape_error_after_1_and_5_s_is_at_most_half_the_single_frame_median(trajectory, seed, age):
    fused, single, single_all = fused_over_a_stream(trajectory, seed)[age]
    assert fused <= 0.5 * single, (f'fused {fused:.3f} m after {age:g} s against single frames {single:.3f} m '
                                   f'(median up to {age:g} s), {single_all:.3f} m (all)')


@pytest.mark.parametrize('trajectory, seed', [('pass', 3), ('turn', 3), ('stop_and_go', 3), ('turn', 0),
                                              ('stop_and_go', 0), ('pass', 1)])
def test_the_fused_shape_is_never_far_worse_than_the_single_frames(trajectory, seed):
    # Where the target is not met, the fused shape is still about as good as a single frame
    # (measured: at most 1.19 times the better of the two medians, stop_and_go seed 3 after 1 s;
    # before the frames were re-linearized at the fused shape, 1.77 times, pass seed 3).
    for age, (fused, single, single_all) in fused_over_a_stream(trajectory, seed).items():
        assert fused <= 1.5 * min(single, single_all), (age, fused, single, single_all)


def test_the_pose_at_the_fused_shape_is_nearer_the_truth_than_the_frames_own():
    # The shape fixes the size and with it the depth: held at the track's fused shape, the
    # frame's pose refits closer to the truth once the track is 1 s old. Measured on these six
    # 5 s streams, pooled: median position error 0.76 of the frames' own (per stream 0.43-1.19:
    # where the fused shape is no better than one frame's, stop_and_go seed 0, the position is
    # 0.08 % of the distance worse), rotation 0.79 (per stream 0.64-0.95).
    own, fused, own_rotation, fused_rotation = [], [], [], []
    for trajectory, seed in (('pass', 1), ('pass', 3), ('turn', 3), ('stop_and_go', 3), ('turn', 0),
                             ('stop_and_go', 0)):
        frames, out = tracked_car(trajectory, seed)
        stream_own, stream_fused = [], []
        for frame, item, _, estimate, update in out:
            if frame.time_s - frames[0].time_s < 1.0:
                continue
            assert update.fused_pose is not None
            rotation, position = update.fused_pose
            truth = item.truth
            distance = np.linalg.norm(truth.position)
            stream_own.append(np.linalg.norm(estimate.position - truth.position) / distance)
            stream_fused.append(np.linalg.norm(position - truth.position) / distance)
            own_rotation.append(rotation_angle_deg(estimate.rotation, truth.rotation))
            fused_rotation.append(rotation_angle_deg(rotation, truth.rotation))
        assert len(stream_fused) == 41
        assert np.median(stream_fused) <= 1.3 * np.median(stream_own), (trajectory, seed)
        own += stream_own
        fused += stream_fused
    assert np.median(fused) <= 0.85 * np.median(own), (np.median(fused), np.median(own))
    assert np.median(fused_rotation) <= 0.9 * np.median(own_rotation), (np.median(fused_rotation),
                                                                        np.median(own_rotation))


def test_no_pose_at_the_fused_shape_without_intrinsics_or_a_fused_shape():
    stream = generate_stream(CAR, StreamConfig(trajectory='pass', cars=1, duration_s=1.0, rate_hz=10.0,
                                               camera='weak'), seed=2)
    tracker = Tracker('car', CAR)                          # weak perspective: no metric pose to refit
    frame = next(f for f in stream.frames if f.detections)
    (detection, track), = tracker.associate(stamp_ns(frame), detections_of(frame))
    estimate = noisy_estimate(frame.detections[0], np.random.default_rng(0), weak=True)
    assert tracker.update(track, stamp_ns(frame), estimate).fused_pose is None
    assert Tracker('car', CAR, INTRINSICS).pose_at(estimate, frame.detections[0].keypoints, None) is None


def test_the_fused_shape_is_re_estimated_at_most_every_fusion_period():
    """fusion_period_s 0.2 at 30 Hz: the published fused shape changes on one update in six
    (not more often), stays the last fused one in between, and is as accurate against the truth
    as fusing every frame (fusion_period_s 0) on the same estimates."""
    stream = generate_stream(CAR, StreamConfig(trajectory='turn', cars=1, duration_s=3.0, rate_hz=30.0,
                                               outlier_rate=0.2, noise_px=1.0), seed=5)
    car = stream.cars[0]
    frames = [f for f in stream.frames if any(d.track_id == car.track_id for d in f.detections)][:60]
    periodic = Tracker('car', CAR, INTRINSICS, TrackerConfig(fusion_period_s=0.2))
    every = Tracker('car', CAR, INTRINSICS, TrackerConfig(fusion_period_s=0.0))
    _, out = tracked(stream, shipped_solver(), frames, periodic)
    changes, previous, every_fused = [], None, []
    for index, (frame, item, _, estimate, update) in enumerate(out):
        fused = update.fused_coefficients
        if fused is not None and (previous is None or not np.array_equal(fused, previous)):
            changes.append(index)
        previous = fused
        (_, twin), = every.associate(stamp_ns(frame), [Detection.create('car', item.keypoints, item.weights, 0)])
        every_fused.append(every.update(twin, stamp_ns(frame), estimate).fused_coefficients)
    assert len(changes) >= 8 and np.all(np.diff(changes) >= 6), changes     # 0.2 s at 30 Hz: 6 frames
    assert sum(not np.array_equal(a, b) for a, b in zip(every_fused[1:], every_fused[:-1])) >= 40
    truth = car.metric_coefficients
    late = [index for index in changes if index >= 30]
    periodic_error = np.median([shape_error(out[i][4].fused_coefficients, truth, CAR.shapes) for i in late])
    every_error = np.median([shape_error(every_fused[i], truth, CAR.shapes) for i in late])
    # measured: changes at updates 0, 6, ..., 54; 0.032 m against 0.031 m fusing every frame
    assert periodic_error <= 1.3 * every_error + 0.005, (periodic_error, every_error)


def test_the_fused_shape_is_the_joint_estimate_of_the_frames():
    """The track's joint minimum against an independent joint solve: the sum over the frames of
    the data term with each frame's pose re-optimized (perspective.refine with the shape fixed)
    plus the prior once, minimized over the simplex by SLSQP; the published shape is the mean of
    the posterior of that minimum's model, against a long independent sampler run."""
    from shape_estimator.perspective import ImageModel, refine
    from shape_estimator.tracking import fused_prior_weight, simplex_posterior_mean
    stream = generate_stream(CAR, StreamConfig(trajectory='pass', cars=1, duration_s=6.0, rate_hz=10.0,
                                               outlier_rate=0.2, noise_px=1.0), seed=3)
    car = stream.cars[0]
    frames = [f for f in stream.frames if any(d.track_id == car.track_id for d in f.detections)][:11]
    _, out = tracked(stream, shipped_solver(), frames)
    track = out[-1][2]
    assert len(track.terms) == len(frames) and all(term.has_data for term in track.terms)
    prior = fused_prior_weight(track.terms, K, 1.0)
    image = ImageModel(INTRINSICS)

    def joint(c):
        total = prior * float(np.sum((c - 1.0 / K) ** 2))
        for _, item, _, estimate, _ in out:
            weights = estimate.weak.inliers.astype(float)
            keypoints = np.where(weights[:, None] > 0, item.keypoints, 0.0)
            total += refine(estimate.rotation, estimate.position, c, keypoints, weights, CAR.shapes, image,
                            fit_shape=False, iterations=20).objective
        return total
    track.fused_coefficients
    mode = track.fusion.mode
    best = minimize(joint, np.full(K, 1.0 / K), method='SLSQP', bounds=[(0, 1)] * K,
                    constraints=[{'type': 'eq', 'fun': lambda x: x.sum() - 1}],
                    options={'ftol': 1e-10, 'eps': 1e-6, 'maxiter': 100}).x
    best = np.clip(best, 0, None) / np.clip(best, 0, None).sum()
    mean = np.full(K, 1.0 / K)
    # the track's mode is the joint minimum (to the Gauss-Newton tolerance) ...
    assert joint(mode) <= joint(best) + 0.01 * (joint(mean) - joint(best))
    assert shape_error(mode, best, CAR.shapes) < 0.002
    # ... and better than every frame's own shape on the frames together
    assert all(joint(mode) < joint(estimate.coefficients) for _, _, _, estimate, _ in out)
    # the published shape: the posterior mean of the mode's model (a long run with other random numbers)
    result = track.fusion
    long_run = simplex_posterior_mean(result.quadratic, result.linear, result.noise_sq, result.mode, chains=256,
                                      sweeps=200, burn_in=20, seed=11)
    assert shape_error(track.fused_coefficients, long_run, CAR.shapes) < 0.003
    # Measured: mode 0.040 m from the truth, SLSQP 0.040 m, posterior mean 0.028 m, the frames'
    # median 0.025 m, the mean shape 0.100 m (the frames see one side of the car: the mode
    # puts the shape on a face of the simplex that the data cannot tell from the truth).
    errors = [shape_error(c, car.metric_coefficients, CAR.shapes) for c in (mode, track.fused_coefficients, mean)]
    assert errors[1] < errors[0] and errors[1] < 0.5 * errors[2], errors


def test_the_track_re_derives_each_frames_model_from_its_keypoints():
    """What the fusion re-linearizes: each fused frame's keypoints and inlier weights, as the
    solver weighed them (1, or the scores), reproduce the frame's own model; under weak
    perspective as through the pinhole."""
    from shape_estimator.tracking import relinearize
    for camera, intrinsics in (('perspective', INTRINSICS), ('weak', None)):
        stream = generate_stream(CAR, StreamConfig(trajectory='turn', cars=1, duration_s=1.0, rate_hz=10.0,
                                                   outlier_rate=0.2, noise_px=1.0, camera=camera), seed=2)
        solver = shipped_solver(intrinsics)
        tracker = Tracker('car', CAR, intrinsics)
        for frame in stream.frames[:6]:
            item = frame.detections[0]
            scores = np.where(item.weights > 0, 0.5 + 0.5 * (np.arange(len(item.weights)) % 2), 0.0)
            weights = scores if frame.index % 2 else item.weights            # the solver weighed by score
            (_, track), = tracker.associate(stamp_ns(frame), [Detection.create('car', item.keypoints, scores, 0)])
            estimate = solver.solve(np.where(weights[:, None] > 0, item.keypoints, 0.0), weights,
                                    hypotheses=[h for h in [track.prediction(stamp_ns(frame))] if h is not None])
            tracker.update(track, stamp_ns(frame), estimate)
            term = track.terms[-1]
            assert term.has_data, camera
            np.testing.assert_array_equal(term.weights, np.where(estimate.weak.inliers, weights, 0.0))
            # at the estimate's pose and shape (the pose takes one more Gauss-Newton step, a few tenths
            # of a degree): its own model (the term itself is re-linearized at the fused shape by now)
            from dataclasses import replace
            own = replace(term, rotation=estimate.rotation, position=estimate.position)
            again, = relinearize([own], estimate.coefficients, CAR.shapes, tracker.image)
            scale = np.max(np.abs(estimate.shape_information))
            assert np.max(np.abs(again.information - estimate.shape_information)) < 1e-3 * scale
        assert len(track.terms) == 6


# ---------------------------------------------------------------------------- fusion
def kkt_violation(Q, b, c) -> float:
    """How far c is from the KKT conditions of min c^T Q c + 2 b^T c on the simplex."""
    gradient = 2 * (Q @ c + b)
    support = c > 1e-9
    level = np.min(gradient[support])
    spread = np.max(gradient[support]) - level                           # equal on the support
    below = max(0.0, level - np.min(gradient[~support])) if np.any(~support) else 0.0   # not lower off it
    return (spread + below) / max(1.0, np.max(np.abs(gradient)))


def test_simplex_qp_meets_kkt_and_is_never_worse_than_slsqp():
    rng = np.random.default_rng(0)
    for trial in range(60):
        rank = int(rng.integers(1, K + 1))
        A = rng.normal(size=(rank, K)) * rng.uniform(0.1, 1000)
        Q = A.T @ A + (trial % 2) * rng.uniform(0, 10) * np.eye(K)
        b = rng.normal(size=K) * rng.uniform(0.1, 1000)
        c = simplex_qp(Q, b)
        assert np.all(c >= 0) and c.sum() == pytest.approx(1.0, abs=1e-12)
        assert kkt_violation(Q, b, c) < 1e-6
        objective = float(c @ Q @ c + 2 * b @ c)
        reference = minimize(lambda x: x @ Q @ x + 2 * b @ x, np.full(K, 1 / K), jac=lambda x: 2 * (Q @ x + b),
                             method='SLSQP', bounds=[(0, None)] * K,
                             constraints=[{'type': 'eq', 'fun': lambda x: x.sum() - 1}],
                             options={'ftol': 1e-14, 'maxiter': 500})
        x = np.clip(reference.x, 0, None)
        x /= x.sum()
        assert objective <= float(x @ Q @ x + 2 * b @ x) + 1e-7 * max(1.0, abs(objective))


def simplex_mean_by_quadrature(Q, b, noise_sq, points=801):
    """The mean of exp(-(c^T Q c + 2 b^T c) / (2 noise_sq)) on the triangle {c >= 0, sum c = 1}
    by the midpoint rule on a grid of (c_0, c_1)."""
    grid = (np.arange(points) + 0.5) / points
    c0, c1 = np.meshgrid(grid, grid, indexing='ij')
    inside = c0 + c1 < 1
    c = np.stack([c0[inside], c1[inside], 1 - c0[inside] - c1[inside]], axis=1)
    exponent = -(np.einsum('ni,ij,nj->n', c, Q, c) + 2 * c @ b) / (2 * noise_sq)
    density = np.exp(exponent - exponent.max())
    return density @ c / density.sum()


def test_the_posterior_mean_on_the_simplex_against_quadrature():
    from scipy.stats import truncnorm
    from shape_estimator.tracking import simplex_posterior_mean
    rng = np.random.default_rng(4)
    for trial in range(6):
        A = rng.normal(size=(2, 3)) * rng.uniform(1, 30)
        Q = A.T @ A + rng.uniform(0.1, 3) * np.eye(3)
        centre = rng.dirichlet(np.ones(3)) + rng.normal(scale=0.4, size=3) * (trial % 3)   # inside, near, outside
        b = -Q @ centre
        noise_sq = rng.uniform(0.5, 4)
        mode = simplex_qp(Q, b)
        expected = simplex_mean_by_quadrature(Q, b, noise_sq)
        long_run = simplex_posterior_mean(Q, b, noise_sq, mode, chains=256, sweeps=300, burn_in=20, seed=trial)
        assert np.max(np.abs(long_run - expected)) < 0.004, (trial, long_run, expected)
        shipped = simplex_posterior_mean(Q, b, noise_sq, mode, seed=trial)        # the tracker's settings
        assert np.max(np.abs(shipped - expected)) < 0.03, (trial, shipped, expected)
    # two shapes: a truncated normal on [0, 1] along c_0
    Q = np.array([[40.0, 0.0], [0.0, 0.0]])
    b = np.array([-40.0 * 0.9, 0.0])                        # c_0 ~ N(0.9, noise_sq / 40) on [0, 1]
    sd = np.sqrt(2.0 / 40.0)
    expected = truncnorm((0 - 0.9) / sd, (1 - 0.9) / sd, loc=0.9, scale=sd).mean()
    found = simplex_posterior_mean(Q, b, 2.0, np.array([0.9, 0.1]), chains=256, sweeps=200, burn_in=10)
    assert found[0] == pytest.approx(expected, abs=0.003) and found.sum() == pytest.approx(1.0)


def test_fusion_of_exact_quadratic_models_is_the_joint_minimum_with_the_prior_once():
    rng = np.random.default_rng(1)
    truth = rng.dirichlet(np.ones(K))
    prior = 50.0
    terms, designs = [], []
    for f in range(6):
        A = rng.normal(size=(8, K)) * 20.0                 # a frame's data term |A c - y|^2, exactly quadratic
        y = A @ truth + rng.normal(scale=0.5, size=8)
        linearized_at = rng.dirichlet(np.ones(K))         # the frame's own estimate, anywhere
        gradient = A.T @ (A @ linearized_at - y)
        terms.append(FusionTerm(0.1 * f, linearized_at, A.T @ A, gradient, prior * (1 + 0.1 * f)))
        designs.append((A, y))
    fused = fuse_shape(terms, K)
    median_prior = float(np.median([t.prior_weight for t in terms]))

    def joint(c):
        return sum(np.sum((A @ c - y) ** 2) for A, y in designs) + median_prior * np.sum((c - 1 / K) ** 2)
    reference = minimize(joint, np.full(K, 1 / K), method='SLSQP', bounds=[(0, None)] * K,
                         constraints=[{'type': 'eq', 'fun': lambda x: x.sum() - 1}], options={'ftol': 1e-14})
    assert joint(fused) <= joint(np.clip(reference.x, 0, None) / np.clip(reference.x, 0, None).sum()) + 1e-6
    np.testing.assert_allclose(fused, reference.x, atol=1e-4)
    # the prior counted once: six copies of one frame are not six priors
    copies = fuse_shape([terms[0]] * 6, K)
    A, y = designs[0]

    def six(c):
        return 6 * np.sum((A @ c - y) ** 2) + terms[0].prior_weight * np.sum((c - 1 / K) ** 2)
    assert six(copies) <= six(simplex_qp(6 * A.T @ A + terms[0].prior_weight * np.eye(K),
                                         -6 * A.T @ y - terms[0].prior_weight / K)) + 1e-6


def test_a_bad_frame_fades_and_leaves_the_window():
    rng = np.random.default_rng(2)
    truth, wrong = rng.dirichlet(np.ones(K)), np.eye(K)[0]
    information = 1e3 * np.eye(K)

    def term(t, at):
        return FusionTerm(t, at, information, np.zeros(K), 1.0)
    bad = term(0.0, wrong)
    good = [term(0.1 * (f + 1), truth) for f in range(20)]
    # Equal information and no gradient: the fused shape is the weighted mean of the frames'
    # coefficients and the prior's mean (interior here), with the forgetting weights.
    for half_life in (np.inf, 0.5):
        weights = np.array([0.5 ** ((2.0 - t.stamp_s) / half_life) for t in [bad] + good])
        coefficients = np.array([t.coefficients for t in [bad] + good])
        expected = (1e3 * weights @ coefficients + 1.0 / K) / (1e3 * weights.sum() + 1)
        np.testing.assert_allclose(fuse_shape([bad] + good, K, half_life_s=half_life), expected, atol=1e-9)
    with_bad = fuse_shape([bad] + good, K)
    faded = fuse_shape([bad] + good, K, half_life_s=0.5)
    assert np.linalg.norm(faded - truth) < 0.25 * np.linalg.norm(with_bad - truth)
    tracker = Tracker("car", CAR, INTRINSICS, TrackerConfig(fusion_window=10, fusion_half_life_s=np.inf,
                                                            fused_estimate='mode'))
    frame = generate_stream(CAR, StreamConfig(trajectory='circle', cars=1, duration_s=0.1), seed=1).frames[0]
    (_, track), = tracker.associate(0, detections_of(frame))
    pose = dict(rotation=road_rotation(0.0, 0.1, 0.0), position=np.array([0.0, 1.0, 15.0]), prior_weight=1.0)
    tracker.update(track, 0, SimpleNamespace(coefficients=wrong, suspect='', shape_information=information,
                                             shape_gradient=np.zeros(K), **pose))
    for f in range(10):
        tracker.update(track, (f + 1) * 100_000_000, SimpleNamespace(coefficients=truth, suspect='',
                                                                     shape_information=information,
                                                                     shape_gradient=np.zeros(K), **pose))
    np.testing.assert_allclose(track.fused_coefficients, simplex_qp(10 * information + np.eye(K),
                                                                     -10 * information @ truth - 1 / K), atol=1e-9)
    suspect = tracker.update(track, 1_200_000_000, SimpleNamespace(coefficients=wrong, suspect='ambiguous',
                                                                    shape_information=information,
                                                                    shape_gradient=np.zeros(K), **pose))
    assert not suspect.fused and suspect.status == ''


def fused_table(trajectories=('pass', 'turn', 'stop_and_go'), seeds=range(10)):
    """Print fused_over_a_stream for the streams with 5 s of the car (docs/tracking.md's figures)."""
    ratios = {1.0: [], 5.0: []}
    for trajectory in trajectories:
        for seed in seeds:
            try:
                result = fused_over_a_stream(trajectory, seed)
            except AssertionError:                        # the car is seen for less than 5 s
                continue
            print(f'{trajectory:12s} {seed}  ' + '  '.join(
                f'{age:g} s: fused {fused:.3f} m, single {single:.3f} / {single_all:.3f} m ({fused / single:.2f})'
                for age, (fused, single, single_all) in result.items()), flush=True)
            for age, (fused, single, _) in result.items():
                ratios[age].append(fused / single)
    for age, values in ratios.items():
        print(f'after {age:g} s: fused / single (up to then) median {np.median(values):.2f}, largest '
              f'{np.max(values):.2f}, at most half on {sum(v <= 0.5 for v in values)} of {len(values)} streams')


if __name__ == '__main__':                                  # PYTHONPATH=. python test/test_tracking.py
    fused_table()


def test_deferred_fusion_is_the_inline_fusion_one_update_later():
    """The node's route: updates without fusing (fuse=False carry the last fused shape), then
    Trackers.fuse_next while idle. After fuse_next the shape is exactly the one the inline
    update computed, and fuse_next takes the track farthest behind first."""
    stream = generate_stream(CAR, StreamConfig(trajectory='pass', cars=2, duration_s=3.0, rate_hz=10.0,
                                               outlier_rate=0.2, noise_px=1.0), seed=4)
    solver = shipped_solver()
    inline = Trackers({'car': CAR}, INTRINSICS)
    deferred = Trackers({'car': CAR}, INTRINSICS)
    compared = carried = 0
    for frame in stream.frames[:25]:
        detections = detections_of(frame)
        pairs = inline.associate(stamp_ns(frame), detections)
        twins = deferred.associate(stamp_ns(frame), detections)
        for (_, track), (_, twin), item in zip(pairs, twins, frame.detections):
            assert track.track_id == twin.track_id
            hint = track.prediction(stamp_ns(frame))
            estimate = solve(solver, item, [hint] if hint is not None else [])
            before = twin.last_fused
            update = inline.update(track, stamp_ns(frame), estimate)
            late = deferred.update(twin, stamp_ns(frame), estimate, fuse=False)
            # fuse=False: the last fused shape, as it was before this update
            assert (late.fused_coefficients is None) == (before is None)
            if before is not None:
                np.testing.assert_array_equal(late.fused_coefficients, before)
                carried += 1
        lags = [t.fusion_lag_s for t in deferred.fusion_due()]
        assert lags == sorted(lags, reverse=True)
        while deferred.fuse_next():
            pass
        assert not deferred.fusion_due()
        for track, twin in zip(inline.tracks, deferred.tracks):
            if track.last_fused is not None:
                np.testing.assert_allclose(twin.last_fused, track.last_fused, rtol=0, atol=1e-12)
                compared += 1
    assert compared >= 20 and carried >= 20, (compared, carried)
