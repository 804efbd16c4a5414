"""Certificates of published estimates on streams: the dual warm start of Shape*'s certificate
search (shape_star.DualState, carried_dual, dual_start_rule), CameraShapeSharp.certify_estimate
and the pipeline's CertifyRequest seam. Every bound is checked against something the search
did not compute: an SCS solve of the same problem (toy bases), the relaxation's valid bound
recomputed from the returned dual, and the objective at feasible points."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from global_minimum import brute_force_minimum

from shape_estimator.camera import Intrinsics
from shape_estimator.detections import Detection, Frame
from shape_estimator.models import BasisModel, load_model
from shape_estimator.parallel import ProcessPool
from shape_estimator.perspective import CameraShapeSharp, DualStates
from shape_estimator.pipeline import CertifyRequest, EstimationPipeline, PipelineConfig
from shape_estimator.problem import NormalizedProblem, ShapeProblem
from shape_estimator.resources import resolve_share_path
from shape_estimator.rotations import exp_so3, random_rotation
from shape_estimator.shape_star import (WARM_START_RATIO, DualState, ShapeStar, basis_condition, carried_dual,
                                        moment_relaxation)
from shape_estimator.synth import StreamConfig, generate_stream

CAR = load_model(resolve_share_path('config/models/car.yaml'))
INTRINSICS = Intrinsics(1000.0, 1000.0, 640.0, 360.0)


def collinear_basis(seed=3, num_shapes=4, num_points=14, spread=0.01):
    """A small nearly collinear basis (sigma ratio < COLLINEAR_BASIS, like the exemplar models),
    on which SCS still solves the relaxation in a second or two."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.0, 1.0, size=(num_points, 3))
    return base[None] + spread * rng.normal(size=(num_shapes, num_points, 3))


def turning_problems(basis, frames=5, seed=3, step=0.03, noise=1.0):
    """Weak-perspective views of one shape turning by ``step`` rad per frame, fresh noise each."""
    rng = np.random.default_rng(seed)
    coefficients = rng.uniform(0.2, 1.0, len(basis)) * 40.0
    start = exp_so3(np.array([0.3, 1.0, 0.2]))
    problems = []
    for frame in range(frames):
        rotation = exp_so3(np.array([0.0, step * frame, 0.0])) @ start
        image = np.tensordot(coefficients, basis, axes=1) @ rotation[:2].T + np.array([300.0, 200.0])
        keypoints = image + noise * rng.normal(size=image.shape)
        problems.append((ShapeProblem.create(keypoints, basis, None, 0.0, 1.0, 1.0), rotation, coefficients))
    return problems


def test_carried_dual_adds_the_change_of_the_data_term():
    """Same normalization: the carried dual is the old dual plus the Gram change exactly, so it
    satisfies A^T d = -q of the new problem as well as the old dual did of the old one."""
    basis = collinear_basis()
    relaxation = moment_relaxation(len(basis))
    (first, rotation, coefficients), (second, _, _) = turning_problems(basis, frames=2)[:2]
    star = ShapeStar(basis, certify_evaluations=150, sdp_fallback=False)
    state = star.solve_problem(first, initial_guess=(rotation, coefficients)).dual_state
    assert isinstance(state, DualState) and state.certified
    old, new = NormalizedProblem.from_problem(first), NormalizedProblem.from_problem(second)
    same_scale = replace(state, coefficient_scale=new.coefficient_scale)
    warm = carried_dual(relaxation, same_scale, new)
    gram = relaxation.objective_gram_dual(new)
    assert np.allclose(warm, state.dual - state.gram + gram)
    q_old, q_new = relaxation.objective_vector(old), relaxation.objective_vector(new)
    residual_old = np.linalg.norm(relaxation.A.T @ state.dual + q_old)
    assert np.linalg.norm(relaxation.A.T @ warm + q_new) <= residual_old + 1e-9 * np.linalg.norm(q_new)


def test_carried_dual_follows_a_change_of_variables():
    """The constraint part of a dual is carried to rescaled coefficients (c_n' = t c_n) exactly
    on the homogeneous rows: the dual value of each moment-matrix and c_k-localizing entry
    against the rescaled moments of a point equals the old value against the old moments."""
    basis = collinear_basis()
    relaxation = moment_relaxation(len(basis))
    problem, rotation, coefficients = turning_problems(basis, frames=1)[0]
    normalized = NormalizedProblem.from_problem(problem)
    rng = np.random.default_rng(0)
    dual = rng.normal(size=relaxation.A.shape[0])
    state = DualState(dual=dual, gram=np.zeros_like(dual), coefficient_scale=normalized.coefficient_scale * 1.7,
                      relaxation=(len(basis), 'stiefel'), certified=False, evaluations=0)
    carried = carried_dual(relaxation, state, normalized, gram=np.zeros_like(dual))
    c_new = rng.uniform(0.1, 0.9, len(basis))
    c_old = c_new * normalized.coefficient_scale / state.coefficient_scale   # the same shape in old units
    R = random_rotation(rng)
    s_old = relaxation.b - relaxation.A @ relaxation.moment_vector(c_old, R)
    s_new = relaxation.b - relaxation.A @ relaxation.moment_vector(c_new, R)
    start, stop = relaxation._svec_slices[0][0], relaxation._svec_slices[len(basis)][1]   # moment + c_k blocks
    assert carried[start:stop] @ s_new[start:stop] == pytest.approx(dual[start:stop] @ s_old[start:stop], rel=1e-9)


def test_warm_started_bounds_are_below_an_independent_scs_optimum():
    """A stream of views of a nearly collinear toy basis, certified with each rule and the carried
    dual: every lower bound is at most the optimum SCS finds on its own (Shape* without the
    candidate search), and equals the relaxation's valid bound recomputed from the dual."""
    basis = collinear_basis()
    assert basis_condition(basis) < 1e-2
    problems = turning_problems(basis, frames=3)
    relaxation = moment_relaxation(len(basis))
    independent = [ShapeStar(basis, certify_candidates=False).solve_problem(p) for p, _, _ in problems]
    assert all(e.certificate.certified for e in independent)
    for rule in ('certified', 'warm', 'select', 'split'):
        star = ShapeStar(basis, certify_evaluations=150, sdp_fallback=False, dual_start_rule=rule)
        state, certified = None, 0
        for (problem, rotation, coefficients), optimum in zip(problems, independent):
            found = star.solve_problem(problem, initial_guess=(rotation, coefficients), dual_start=state)
            bound = found.certificate.lower_bound
            assert bound <= optimum.objective * (1 + 1e-6) + 1e-9, (rule, bound, optimum.objective)
            assert found.objective >= optimum.objective * (1 - 1e-3)
            if found.dual_state is not None:
                normalized = NormalizedProblem.from_problem(problem)
                recomputed = relaxation.valid_lower_bound(relaxation.objective_vector(normalized), found.dual_state.dual)
                assert bound == pytest.approx(max(recomputed, 0.0) * normalized.objective_scale, rel=1e-9, abs=1e-12)
                state = found.dual_state
            certified += found.certificate.certified
        assert certified == len(problems), rule


def car_stream_estimates(frames, seed=11, rate_hz=30.0, trajectory='turn', outliers=0.0, start_s=0.0):
    """Published (uncertified) estimates of the first car of a perspective stream."""
    config = StreamConfig(trajectory=trajectory, rate_hz=rate_hz, outlier_rate=outliers, duration_s=start_s + 2.0,
                          camera='perspective', noise_px=1.0, missing_rate=0.0, outlier_region='image')
    stream = generate_stream(CAR, config, seed)
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=config.intrinsics, certify_evaluations=0,
                              sdp_fallback=False)
    out = []
    car = None
    for frame in stream.frames:
        if frame.time_s < start_s - 1e-9:
            continue
        for item in frame.detections:
            car = item.track_id if car is None else car
            if item.track_id == car:
                estimate = solver.solve(item.keypoints, item.weights)
                out.append((item, estimate))
        if len(out) >= frames:
            break
    return config, out


@pytest.fixture(scope='module')
def car_estimates():
    return car_stream_estimates(4)


def test_car_certificates_are_valid_bounds_whatever_the_start(car_estimates):
    """Car frames certified in sequence with the carried dual: each bound equals the valid bound
    of the returned dual recomputed, lies below the objective at the published estimate, at the
    true pose and shape (feasible points of the same problem) and below the minimum a search
    without relaxation finds (test/global_minimum.py), and the 'select' rule never starts the
    search from a higher penalty than the shipped start's."""
    config, estimates = car_estimates
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=config.intrinsics, certify_evaluations=60,
                              sdp_fallback=False)
    relaxation = solver.certifier.relaxation
    star = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=config.intrinsics, certify_evaluations=60,
                            sdp_fallback=False, dual_start_rule='select').certifier    # the penalty rule
    state = None
    for item, estimate in estimates:
        found, new_state = solver.certify_estimate(item.keypoints, item.weights, estimate, state)
        weak, bound = found.weak, found.weak.certificate
        problem = ShapeProblem.create(item.keypoints, CAR.shapes, item.weights, 0.0, 1.0, 1.0)
        weak_problem, published, _, _ = solver._weak_form(problem, estimate.rotation, estimate.position,
                                                          estimate.coefficients, weak.inliers, '',
                                                          estimate.prior_weight)
        assert bound.lower_bound <= published.objective * (1 + 1e-9)
        searched, _ = brute_force_minimum(weak_problem, np.random.default_rng(0), starts=200, polished=3,
                                          extra_rotations=[estimate.rotation])
        assert bound.lower_bound <= searched * (1 + 1e-6)      # below a search that uses no relaxation
        truth = item.truth
        shape_scale = published.coefficients.sum()
        true_c = truth.metric_coefficients * shape_scale
        true_t = weak_problem.optimal_translation(truth.rotation, true_c)
        assert bound.lower_bound <= weak_problem.objective(truth.rotation, true_t, true_c) * (1 + 1e-9)
        assert new_state is not None and new_state.dual is not None
        normalized = NormalizedProblem.from_problem(weak_problem)
        q = relaxation.objective_vector(normalized)
        recomputed = max(relaxation.valid_lower_bound(q, new_state.dual), 0.0) * normalized.objective_scale
        assert bound.lower_bound == pytest.approx(recomputed, rel=1e-9, abs=1e-12)
        if state is not None:
            # The rule's start against the shipped one, recomputed here on the candidate's face.
            solved = star.solve_problem(weak_problem, initial_guess=(published.rotation, published.coefficients),
                                        dual_start=state)
            c = normalized.to_normalized_coefficients(solved.coefficients)
            face = star.certifier.face(q, np.where(c <= 1e-9, 0.0, c), solved.rotation)
            shipped = star.certifier.start_penalty(face, relaxation.objective_gram_dual(normalized))
            assert solved.dual_state.start_penalty <= shipped * (1 + 1e-9)
            warm = star.certifier.start_penalty(face, carried_dual(relaxation, state, normalized))
            assert (solved.dual_state.start == 'warm') == (warm < WARM_START_RATIO * shipped)
        state = new_state


def test_certify_estimate_is_the_certificate_of_solve():
    """certify_estimate on the keypoints an estimate was solved on gives the certificate solve
    gave (one code path)."""
    config, estimates = car_stream_estimates(1, seed=12)
    item, _ = estimates[0]
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=config.intrinsics, certify_evaluations=40,
                              sdp_fallback=False)
    solved = solver.solve(item.keypoints, item.weights)
    found, state = solver.certify_estimate(item.keypoints, item.weights, solved)
    assert found.weak.certificate.lower_bound == solved.weak.certificate.lower_bound
    assert found.weak.certificate.certified == solved.weak.certificate.certified
    assert found.weak.objective == pytest.approx(solved.weak.objective, rel=1e-12)
    assert found.weak.dual_state is None and solved.weak.dual_state is None   # published estimates stay small
    assert state is not None and state.evaluations <= 40


def certify_detection(item, estimate, key):
    return replace(Detection.create('car', item.keypoints, item.weights, 0), certify=CertifyRequest(estimate, key))


def test_certify_request_through_the_pipeline_matches_certify_estimate(car_estimates):
    config, estimates = car_estimates
    pipeline = EstimationPipeline({'car': CAR}, PipelineConfig(intrinsics=config.intrinsics, certify_evaluations=60,
                                                              sdp_fallback=False))
    direct = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=config.intrinsics, certify_evaluations=60,
                              sdp_fallback=False)
    state = None
    for item, estimate in estimates[:3]:
        result = pipeline.process_detection(certify_detection(item, estimate, 'track 7'))
        found, state = direct.certify_estimate(item.keypoints, item.weights, estimate, state)
        assert result.ok, result.error
        for name in ('certified', 'lower_bound', 'relative_gap', 'reason', 'solver_status'):
            assert getattr(result.estimate.certificate, name) == getattr(found.weak.certificate, name), name
        assert result.certified == found.weak.certificate.certified
        assert np.allclose(result.camera.rotation, estimate.rotation) and result.suspect == estimate.suspect
        assert result.inliers == int(np.count_nonzero(estimate.weak.inliers))
    assert 'track 7' in pipeline.solver_for('car').dual_states
    # A frame with such a detection crosses to a worker process (the node's background certifier)
    # and is certified there as here.
    frame = Frame(1, 'camera', [certify_detection(item, estimate, 'track 8')])
    with ProcessPool(1) as workers:
        remote = workers.submit(pipeline, frame).result(timeout=120).results[0]
    local = pipeline.process_detection(certify_detection(item, estimate, 'track 9'))
    assert remote.ok and remote.certified == local.certified
    assert remote.estimate.certificate.lower_bound == local.estimate.certificate.lower_bound


def test_certify_request_needs_the_camera_solver(car_estimates):
    _, estimates = car_estimates
    item, estimate = estimates[0]
    pipeline = EstimationPipeline({'car': CAR}, PipelineConfig(solver='shape_star', certify_evaluations=0,
                                                              sdp_fallback=False))
    result = pipeline.process_detection(certify_detection(item, estimate, 'a'))
    assert not result.ok and 'shape_sharp' in result.error


def test_dual_states_are_bounded_and_keep_the_recent_keys(car_estimates):
    states = DualStates(capacity=3)
    for key in 'abcd':
        states.put(key, key.upper())
    assert len(states) == 3 and 'a' not in states
    assert states.get('b') == 'B'          # b becomes the most recent
    states.put('e', 'E')
    assert 'c' not in states and 'b' in states and len(states) == 3
    states.put('b', None)                  # no new state: the old one is kept
    assert states.get('b') == 'B'
    # The pipeline's solver keeps at most its capacity.
    config, estimates = car_estimates
    pipeline = EstimationPipeline({'car': CAR}, PipelineConfig(intrinsics=config.intrinsics, certify_evaluations=3,
                                                              sdp_fallback=False))
    solver = pipeline.solver_for('car')
    solver.dual_states = DualStates(capacity=2)
    item, estimate = estimates[0]
    for key in ('x', 'y', 'z'):
        assert pipeline.process_detection(certify_detection(item, estimate, key)).ok
    assert len(solver.dual_states) == 2 and 'x' not in solver.dual_states


def test_warm_starts_certify_a_turning_car_in_fewer_spectra_than_the_shipped_start():
    """The first 12 frames of a car turning at 10 Hz (1 px, no outliers; the stream of
    bench_stream_certificates' turn / 10 Hz / 0 %), certified in sequence within 150 spectra:
    every frame is certified from either start; measured, the trivial certificate took 220
    spectra in all (15-24 per frame), the default rule (the carried dual of a certified frame)
    142 (4-17), the penalty rule 'select' 220 (its two penalties per frame included). The bounds
    themselves are checked in the tests above."""
    seed = int(np.random.SeedSequence([16, 1, 10, 0]).generate_state(1)[0] & 0x7FFFFFFF)
    config = StreamConfig(trajectory='turn', rate_hz=10.0, outlier_rate=0.0, duration_s=1.3, cars=1,
                          camera='perspective', noise_px=1.0, missing_rate=0.0, outlier_region='image')
    stream = generate_stream(CAR, config, seed)
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=config.intrinsics, certify_evaluations=0,
                              sdp_fallback=False)
    car = stream.frames[0].detections[0].track_id
    frames = [(d, solver.solve(d.keypoints, d.weights)) for f in stream.frames for d in f.detections
              if d.track_id == car][:12]
    assert len(frames) == 12
    spectra, certified = {}, {}
    for rule in ('shipped', 'certified'):
        certifier = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=config.intrinsics,
                                     certify_evaluations=150, sdp_fallback=False, dual_start_rule=rule)
        state, used, marks = None, [], []
        for item, estimate in frames:
            found, new_state = certifier.certify_estimate(item.keypoints, item.weights, estimate, state)
            used.append(new_state.evaluations)
            marks.append(bool(found.weak.certificate.certified))
            state = new_state
        spectra[rule], certified[rule] = used, marks
    assert all(certified['shipped']) and all(certified['certified']), certified
    assert sum(spectra['certified']) <= 0.8 * sum(spectra['shipped']), spectra
    assert CameraShapeSharp(CAR.shapes, noise_bound=10.0).certifier.dual_start_rule == 'certified'   # the default
