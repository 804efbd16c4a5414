"""bench/bench_fusion_motion_bound.py: the joint assembly of the motion-model bound."""
import numpy as np
import pytest

from bench.bench_fusion_bound import (DEFAULT_SEED, bound_for_car, car_windows, draw, expected_errors,
                                      frame_jacobian, schur_information)
from bench.bench_fusion_motion_bound import (constrained_information_dense, joint_fisher, motion_information,
                                             motion_map, window_groups)
from shape_estimator.tracking import coefficient_variance, sum_zero_basis


@pytest.fixture(scope='module')
def car():
    from shape_estimator.models import load_model
    from shape_estimator.resources import resolve_share_path
    model = load_model(resolve_share_path('config/models/car.yaml'))
    stream = draw(model, 'turn', 10.0, 0, DEFAULT_SEED)
    _, window = car_windows(stream, 5.0)[0]
    U = sum_zero_basis(model.num_shapes)
    jacobians = [frame_jacobian(d.truth.rotation, d.truth.position, d.truth.metric_coefficients, stream.basis,
                                d.truth.inliers, stream.config.intrinsics) for _, d, _ in window]
    times = np.array([f.time_s for f, _, _ in window])
    ages = np.array([a for _, _, a in window])
    return stream, window, U, jacobians, times, ages


def _scale(info):
    return max(np.abs(info).max(), 1e-300)


def test_one_frame_per_window_is_free(car):
    stream, _, U, jacobians, times, ages = car
    n = 11                                                   # 1 s at 10 Hz
    noise = stream.config.noise_px
    free = sum(schur_information(j, U, noise) for j in jacobians[:n])
    groups = window_groups(ages[:n], ages[n - 1], 0.05)      # W below the period: one frame per window
    assert len(set(groups.tolist())) == n
    blockwise = motion_information(jacobians[:n], times[:n], groups, U, noise)
    dense = constrained_information_dense(joint_fisher(jacobians[:n], U, noise), motion_map(times[:n], groups))
    assert np.abs(blockwise - free).max() < 1e-9 * _scale(free)
    assert np.abs(dense - free).max() < 1e-7 * _scale(free)


@pytest.mark.parametrize('window_s', [0.2, 0.5, 1.0])
def test_motion_model_only_adds_information(car, window_s):
    stream, _, U, jacobians, times, ages = car
    n = 11
    noise = stream.config.noise_px
    free = motion_information(jacobians[:n], times[:n], np.arange(n), U, noise)
    groups = window_groups(ages[:n], ages[n - 1], window_s)
    tied = motion_information(jacobians[:n], times[:n], groups, U, noise)
    assert np.linalg.eigvalsh(tied - free).min() > -1e-9 * _scale(free)
    assert np.trace(tied) > np.trace(free)
    dense = constrained_information_dense(joint_fisher(jacobians[:n], U, noise), motion_map(times[:n], groups))
    assert np.abs(dense - tied).max() < 1e-7 * _scale(tied)


def test_free_matches_bench_fusion_bound(car):
    stream, window, U, jacobians, times, ages = car
    K = U.shape[0]
    normals = np.random.default_rng(DEFAULT_SEED).standard_normal((200, K - 1))
    reference = bound_for_car(stream, window, U, normals, DEFAULT_SEED, 0, variants=('free',))
    prior = np.eye(K - 1) / coefficient_variance(K)
    truth = window[0][1].truth.metric_coefficients
    for age, entry in reference['ages'].items():
        n = entry['index'] + 1
        info = motion_information(jacobians[:n], times[:n], window_groups(ages[:n], ages[n - 1], None), U,
                                  stream.config.noise_px)
        fused = expected_errors(info + prior, truth, stream.basis, U, normals)[0]
        assert fused == pytest.approx(entry['fused_free'][0], rel=1e-9)
