"""The information bound of bench/bench_fusion_bound.py against independent computations: the
sampled expected shape error of a Gaussian posterior against a Monte Carlo of the Bayes
estimator of a linear-Gaussian problem and against the closed form of the mean squared error;
the sum of the frames' Schur complements against the inverse of the stacked joint information
(three frames' poses and the shared shape) and against perspective.shape_information; the
vectorized truncated posterior mean against tracking.simplex_posterior_mean; the simplex
projection against its optimality conditions."""
from __future__ import annotations

import numpy as np
import pytest

from bench.bench_fusion_bound import (VARIANTS, car_windows, draw, expected_errors, frame_jacobian,
                                      nuisance_directions, project_simplex, sample_errors, schur_information,
                                      stream_options, truncated_posterior_means)
from bench.bench_streams import SETTINGS
from bench.bench_streams import STREAM_OPTIONS as STREAMS_OPTIONS
from shape_estimator.evaluation import shape_error
from shape_estimator.models import load_model
from shape_estimator.perspective import ImageModel, PerspectiveFit, shape_information
from shape_estimator.resources import resolve_share_path
from shape_estimator.synth import StreamConfig, generate_stream
from shape_estimator.tracking import coefficient_variance, simplex_posterior_mean, sum_zero_basis

CAR = load_model(resolve_share_path('config/models/car.yaml'))


def test_sampled_posterior_error_matches_the_bayes_estimator_of_a_linear_gaussian_problem():
    # K = 4 exemplars of 5 keypoints; the data y = M x + noise about x = U^T (c - 1/K), the
    # prior x ~ N(0, sigma_c^2 I). The Bayes estimator (posterior mean) has the error
    # covariance P = (M^T M / s^2 + I / sigma_c^2)^-1: its Monte Carlo mean shape error (the
    # product's shape_error) is what expected_errors predicts from P alone.
    rng = np.random.default_rng(0)
    K, N = 4, 5
    basis = rng.normal(size=(K, N, 3))
    U = sum_zero_basis(K)
    centre = np.full(K, 1.0 / K)
    noise, variance = 0.3, coefficient_variance(K)
    M = rng.normal(size=(6, K - 1)) * np.array([3.0, 1.0, 0.1])           # one direction barely observed
    information = M.T @ M / noise ** 2 + np.eye(K - 1) / variance
    P = np.linalg.inv(information)
    trials = 4000
    errors, squared = [], []
    for _ in range(trials):
        x = rng.normal(scale=np.sqrt(variance), size=K - 1)
        y = M @ x + rng.normal(scale=noise, size=len(M))
        estimate = P @ M.T @ y / noise ** 2
        c_true, c_hat = centre + U @ x, centre + U @ estimate
        errors.append(shape_error(c_hat, c_true, basis))
        delta = np.tensordot(c_hat - c_true, basis, axes=1)
        squared.append(np.mean(np.sum(delta ** 2, axis=1)))
    normals = rng.standard_normal((20000, K - 1))
    truth = centre + U @ rng.normal(scale=np.sqrt(variance), size=K - 1)
    predicted, _ = expected_errors(information, truth, basis, U, normals)
    assert np.mean(errors) == pytest.approx(predicted, rel=0.04)
    # the mean squared keypoint error in closed form: mean_i tr(B_i U P U^T B_i^T)
    closed = np.mean([np.trace(basis[:, i, :].T @ U @ P @ U.T @ basis[:, i, :]) for i in range(N)])
    assert np.mean(squared) == pytest.approx(closed, rel=0.06)
    unconstrained, _ = sample_errors(information, truth, basis, U, normals)
    draws = truth + (normals @ np.linalg.cholesky(P).T) @ U.T
    sampled_squared = np.mean(np.sum(np.tensordot(draws - truth, basis, axes=1) ** 2, axis=2))
    assert sampled_squared == pytest.approx(closed, rel=0.03)
    assert unconstrained.shape == (20000,)


def three_frames():
    stream = generate_stream(CAR, StreamConfig(trajectory='turn', cars=1, duration_s=3.0, rate_hz=10.0,
                                               outlier_rate=0.2, noise_px=1.0), seed=4)
    detections = [f.detections[0] for f in stream.frames if f.detections]
    assert len(detections) >= 20
    return stream, [detections[0], detections[9], detections[19]]


@pytest.mark.parametrize('variant', VARIANTS)
def test_the_sum_of_schur_complements_is_the_joint_information_of_three_frames(variant):
    stream, detections = three_frames()
    intrinsics = stream.config.intrinsics
    K = CAR.num_shapes
    U = sum_zero_basis(K)
    noise = 1.0
    up = stream.config.camera_rotation @ np.array([0.0, 0.0, 1.0])
    A = nuisance_directions(variant, up)
    jacobians = [frame_jacobian(d.truth.rotation, d.truth.position, d.truth.metric_coefficients, CAR.shapes,
                                d.truth.inliers, intrinsics) for d in detections]
    prior = np.eye(K - 1) / coefficient_variance(K)
    schur = sum(schur_information(J, U, noise, A) for J in jacobians) + prior
    # the stacked joint Jacobian: frame f's rows have its own pose columns and the shared shape's
    m = A.shape[1]
    rows = []
    for f, J in enumerate(jacobians):
        block = np.zeros((len(J), 3 * m + K - 1))
        block[:, f * m:(f + 1) * m] = J[:, :6] @ A
        block[:, 3 * m:] = J[:, 6:] @ U
        rows.append(block)
    stacked = np.vstack(rows)
    joint = stacked.T @ stacked / noise ** 2
    joint[3 * m:, 3 * m:] += prior
    covariance = np.linalg.inv(joint)[3 * m:, 3 * m:]
    np.testing.assert_allclose(np.linalg.inv(schur), covariance, rtol=1e-6, atol=1e-12 * np.abs(covariance).max())
    # each frame's Schur complement with all 6 pose dofs free is perspective.shape_information's H
    if variant == 'free':
        for d, J in zip(detections, jacobians):
            t = d.truth
            fit = PerspectiveFit(t.rotation, t.position, t.metric_coefficients, np.zeros((len(t.shape), 2)), 0.0)
            H, _ = shape_information(fit, t.inliers.astype(float), CAR.shapes, ImageModel(intrinsics))
            np.testing.assert_allclose(schur_information(J, U, noise), U.T @ H @ U, rtol=1e-6,
                                       atol=1e-9 * np.abs(H).max())
    # fixing pose dofs adds information: the ground plane's bound is no larger
    free = sum(schur_information(J, U, noise) for J in jacobians) + prior
    assert np.all(np.linalg.eigvalsh(schur - free) > -1e-6 * np.abs(free).max())


def test_the_ground_plane_directions_keep_the_car_on_the_road():
    up = np.array([0.0, -0.996, 0.087])
    up /= np.linalg.norm(up)
    for variant, dof in (('free', 6), ('height', 5), ('plane', 3)):
        A = nuisance_directions(variant, up)
        assert A.shape == (6, dof)
        np.testing.assert_allclose(A.T @ A, np.eye(dof), atol=1e-12)
        if variant != 'free':
            np.testing.assert_allclose(up @ A[3:], 0.0, atol=1e-12)          # the height does not change
    rotation = nuisance_directions('plane', up)[:3]
    np.testing.assert_allclose(np.cross(rotation[:, 0], up), 0.0, atol=1e-12)  # yaw about the road normal only


def test_the_vectorized_truncated_posterior_mean_is_tracking_s():
    rng = np.random.default_rng(2)
    K = CAR.num_shapes
    U = sum_zero_basis(K)
    variance = coefficient_variance(K)
    centre = np.full(K, 1.0 / K)
    truth = rng.dirichlet(np.ones(K))
    M = rng.normal(size=(30, K - 1))
    J = M.T @ np.diag(np.logspace(0, 4, 30)) @ M
    g = J @ (U.T @ (truth - centre)) + 3.0 * rng.normal(size=K - 1)
    quadratic = U @ J @ U.T + np.eye(K) / variance
    linear = -(centre / variance + U @ g)
    start = project_simplex(centre + U @ np.linalg.solve(J + np.eye(K - 1) / variance, g))[0]
    reference = simplex_posterior_mean(quadratic, linear, 1.0, start, chains=2000, sweeps=30, burn_in=10)
    mine = truncated_posterior_means(J, g[None], U, rng, chains=2000, sweeps=30, burn_in=10)[0]
    np.testing.assert_allclose(mine, reference, atol=3e-4)
    assert mine.min() >= 0 and mine.sum() == pytest.approx(1.0)


def test_the_simplex_projection_is_the_nearest_point():
    rng = np.random.default_rng(3)
    points = rng.normal(scale=0.5, size=(200, 6)) + 1.0 / 6
    projected = project_simplex(points)
    assert np.all(projected >= 0) and np.allclose(projected.sum(axis=1), 1.0)
    # optimality: p = max(v - theta, 0) for one theta per row
    for v, p in zip(points, projected):
        theta = (v - p)[p > 0]
        np.testing.assert_allclose(theta, theta[0], atol=1e-12)
        assert np.all(v[p == 0] - theta[0] <= 1e-12)
    inside = rng.dirichlet(np.ones(6), size=20)
    np.testing.assert_allclose(project_simplex(inside), inside, atol=1e-12)


def test_every_car_seen_for_five_seconds_gets_a_window_of_its_own_detections():
    # a stream of bench_streams' 3cars_10hz kind (three slots, 'mixed'), as the bench draws it
    stream = draw(CAR, 'mixed', 10.0, 0, 16, cars=3)
    assert stream.config.cars == 3 and stream.config.trajectory == 'mixed'
    assert stream_options(3) == dict(STREAMS_OPTIONS, cars=SETTINGS['3cars_10hz']['cars'])
    period = 1.0 / stream.config.rate_hz
    # the truth: per car, the frames it is detected in
    detected = {}
    for frame in stream.frames:
        for d in frame.detections:
            detected.setdefault(d.track_id, []).append(frame)
    long_seen = {car for car, frames in detected.items() if frames[-1].time_s - frames[0].time_s >= 5.0 - 1e-9}
    windows = car_windows(stream, 5.0)
    cars = [car for car, _ in windows]
    assert len(cars) >= 2 and len(set(cars)) == len(cars)
    assert set(cars) == long_seen                                   # every such car, and only those
    firsts = [detected[car][0].index for car in cars]
    assert firsts == sorted(firsts)                                 # in the order of their first detections
    for car, window in windows:
        frames = detected[car]
        first_s = frames[0].time_s
        assert frames[-1].time_s - first_s >= 5.0 - 1e-9
        # only this car's detections, one per frame, each the frame's detection of this car
        assert all(d.track_id == car for _, d, _ in window)
        assert all(any(other is d for other in f.detections) for f, d, _ in window)
        assert len({f.index for f, _, _ in window}) == len(window)
        # all of them from its first detection up to 5 s (and one period)
        expected = [f.index for f in frames if f.time_s - first_s < 5.0 + period - 1e-9]
        assert [f.index for f, _, _ in window] == expected
        np.testing.assert_allclose([age for _, _, age in window], [f.time_s - first_s for f, _, _ in window])
        assert window[0][2] == 0.0 and window[-1][2] < 5.0 + period
        assert len({d.truth.metric_coefficients.tobytes() for _, d, _ in window}) == 1   # one car's shape
    # the other cars of the stream are not seen that long
    for car in set(detected) - set(cars):
        assert detected[car][-1].time_s - detected[car][0].time_s < 5.0 - 1e-9
    # one slot: the same streams as before the option (the seed sequence without the slot count)
    one = draw(CAR, 'pass', 10.0, 2, 16)
    sequence = np.random.SeedSequence([16, 0, 10, 200, 2])
    assert one.seed == int(sequence.generate_state(1)[0] & 0x7FFFFFFF) and one.config.cars == 1
