"""The dual-certificate fast path of Shape* (dual_certificate.py, ShapeStar(certify_candidates=True)).

The rule: a certificate never lies. Every bound is checked against an independent number: the
SCS path of Shape* (certify_candidates=False), the ground truth of the generator, or the best of
many local-solver starts (shape_estimator.local.multistart).
"""
import numpy as np
import pytest
import scipy.sparse as sp

from bench.common import SyntheticProblem, sec71_problem
from shape_estimator import NormalizedProblem, ShapeProblem, ShapeStar
from shape_estimator.dual_certificate import ACTIVE_COEFFICIENT, _block_diagonal_inverse
from shape_estimator.local import altern, multistart, refine
from shape_estimator.relaxation import MomentRelaxation
from shape_estimator.rotations import exp_so3, random_rotation, rotation_angle_deg
from shape_estimator.shape_star import BOUND_CONTACT, candidate_certifier, moment_relaxation

FAST = 'dual certificate'
EXACT_FIT = 'exact fit of a local candidate'   # the fast path's trivial-bound shortcut
MIRROR = np.diag([1.0, 1.0, -1.0])   # F R F: the weak-perspective mirror pose of a (near-)planar shape


def _problem(synthetic, keypoints=None):
    return ShapeProblem.create(synthetic.keypoints if keypoints is None else keypoints, synthetic.basis)


def _normalized_objective(normalized, estimate):
    return normalized.objective(estimate.rotation, normalized.to_normalized_coefficients(estimate.coefficients))


def _caller_objective(problem, rotation, coefficients_caller):
    return problem.objective(rotation, problem.optimal_translation(rotation, coefficients_caller), coefficients_caller)


def _assert_paths_agree(fast, slow, label):
    assert fast.certificate.certified and slow.certificate.certified, (label, fast.certificate.reason,
                                                                       slow.certificate.reason)
    assert fast.certificate.solver_status.startswith(FAST), (label, fast.certificate.solver_status)
    assert not slow.certificate.solver_status.startswith(FAST), (label, slow.certificate.solver_status)
    assert fast.objective == pytest.approx(slow.objective, rel=1e-7), label
    assert rotation_angle_deg(fast.rotation, slow.rotation) < 0.01, label
    # Each path's bound is valid, so it lies below the other path's (feasible) objective.
    assert fast.certificate.lower_bound <= slow.objective * (1 + 1e-9), (label, fast.certificate.lower_bound,
                                                                          slow.objective)
    assert slow.certificate.lower_bound <= fast.objective * (1 + 1e-9), (label, slow.certificate.lower_bound,
                                                                          fast.objective)


# ---------------------------------------------------------------------------- agreement with SCS
@pytest.mark.parametrize('num_shapes, trials', [(5, 2), (10, 1)])
def test_fast_path_certifies_sec71_and_agrees_with_scs(num_shapes, trials):
    rng = np.random.default_rng(9100 + num_shapes)
    for trial in range(trials):
        synthetic = sec71_problem(num_shapes, rng)
        problem = _problem(synthetic)
        fast = ShapeStar(synthetic.basis).solve_problem(problem)
        slow = ShapeStar(synthetic.basis, certify_candidates=False).solve_problem(problem)
        label = f'K={num_shapes} trial {trial}'
        _assert_paths_agree(fast, slow, label)
        truth = problem.objective(synthetic.rotation, synthetic.translation, synthetic.coefficients)
        assert fast.objective <= truth * (1 + 1e-9) and fast.certificate.lower_bound <= truth, label
        assert rotation_angle_deg(fast.rotation, synthetic.rotation) < 0.5, label


def test_fast_path_with_a_single_shape():
    """K = 1 (the smallest relaxation) takes the fast path too, and agrees with SCS."""
    rng = np.random.default_rng(9150)
    synthetic = sec71_problem(1, rng, noise_sigma=0.02)
    problem = _problem(synthetic)
    fast = ShapeStar(synthetic.basis).solve_problem(problem)
    slow = ShapeStar(synthetic.basis, certify_candidates=False).solve_problem(problem)
    _assert_paths_agree(fast, slow, 'K=1')
    assert abs(fast.coefficients[0] - synthetic.coefficients[0]) < 5e-3


def test_active_coefficients_are_certified_by_the_fast_path():
    """True shape with zero coefficients: the estimate has c_k = 0 (free localizing multipliers)."""
    rng = np.random.default_rng(9200)
    base = sec71_problem(5, rng)
    coefficients = np.array([1.0, 0.0, 0.5, 0.0, 0.3])
    keypoints = (np.tensordot(coefficients, base.basis, axes=1) @ base.rotation[:2].T
                 + 0.01 * rng.normal(size=(base.basis.shape[1], 2)))
    synthetic = SyntheticProblem(keypoints, base.basis, coefficients, base.rotation, np.zeros(2))
    problem = _problem(synthetic)
    fast = ShapeStar(synthetic.basis).solve_problem(problem)
    slow = ShapeStar(synthetic.basis, certify_candidates=False).solve_problem(problem)
    _assert_paths_agree(fast, slow, 'active coefficients')
    normalized = NormalizedProblem.from_problem(problem)
    active = normalized.to_normalized_coefficients(fast.coefficients) <= ACTIVE_COEFFICIENT
    assert np.count_nonzero(active) >= 1, fast.coefficients   # the case does what it says
    assert np.all(active <= (coefficients == 0.0)), fast.coefficients
    np.testing.assert_allclose(fast.coefficients, slow.coefficients, atol=1e-5)
    assert np.max(np.abs(fast.coefficients - coefficients)) < 5e-3


@pytest.mark.parametrize('certify_candidates', [True, False])
def test_exact_fit_is_certified(certify_candidates):
    rng = np.random.default_rng(9300)
    synthetic = sec71_problem(5, rng, noise_sigma=0.0)
    problem = _problem(synthetic)
    estimate = ShapeStar(synthetic.basis, certify_candidates=certify_candidates).solve_problem(problem)
    cert = estimate.certificate
    assert cert.certified and cert.relative_gap <= 1e-3, cert.reason
    assert 0.0 <= cert.lower_bound <= estimate.objective * (1 + 1e-9) + 1e-15
    assert rotation_angle_deg(estimate.rotation, synthetic.rotation) < 1e-5
    assert np.max(np.abs(estimate.coefficients - synthetic.coefficients)) < 1e-7
    scale = np.sum((synthetic.keypoints - synthetic.keypoints.mean(axis=0)) ** 2)
    assert estimate.objective <= 1e-12 * scale
    if certify_candidates:   # no SCS: the local candidate is certified (by the trivial bound 0)
        assert cert.solver_status.startswith((FAST, EXACT_FIT)), cert.solver_status
    else:
        assert not cert.solver_status.startswith((FAST, EXACT_FIT)), cert.solver_status


def test_exact_fit_with_the_box_active_is_certified_by_the_trivial_bound():
    """Noise-free view whose coefficients leave the (non-expanded) box only if the box is small:
    with a box the estimate touches, only the trivial bound 0 is vouched for, and it certifies."""
    rng = np.random.default_rng(9350)
    synthetic = sec71_problem(5, rng, noise_sigma=0.0)
    problem = _problem(synthetic)
    normalized = NormalizedProblem.from_problem(problem)
    # A box whose largest true coefficient sits exactly on its edge.
    bound = float(np.max(normalized.to_normalized_coefficients(synthetic.coefficients)))
    estimate = ShapeStar(synthetic.basis, coefficient_bound=bound, max_bound_expansions=0).solve_problem(problem)
    cert = estimate.certificate
    assert cert.coefficient_bound_active, cert.reason
    assert cert.lower_bound == 0.0
    assert cert.certified, cert.reason
    assert rotation_angle_deg(estimate.rotation, synthetic.rotation) < 1e-5
    assert np.max(np.abs(estimate.coefficients - synthetic.coefficients)) < 1e-7


def test_initial_guess_at_the_optimum_is_certified_by_the_fast_path():
    """initial_guess is in caller units: the SCS optimum passed back is certified without SCS."""
    rng = np.random.default_rng(9250)
    synthetic = sec71_problem(5, rng)
    problem = _problem(synthetic)
    slow = ShapeStar(synthetic.basis, certify_candidates=False).solve_problem(problem)
    guided = ShapeStar(synthetic.basis).solve_problem(problem, initial_guess=(slow.rotation, slow.coefficients))
    _assert_paths_agree(guided, slow, 'initial guess at the optimum')


# ---------------------------------------------------------------------------- never certify a wrong point
def _mirror_local_minimum():
    """A near-planar basis (z scaled by 0.3) whose mirror pose F R F refines to a local minimum
    inside the box. Returns (synthetic, problem, normalized, global estimate, local solution)."""
    for seed in range(12):
        rng = np.random.default_rng([8100, seed])
        basis = rng.normal(size=(5, 100, 3))
        basis[:, :, 2] *= 0.3
        synthetic = sec71_problem(5, rng, basis=basis)
        problem = _problem(synthetic)
        normalized = NormalizedProblem.from_problem(problem)
        if np.max(normalized.to_normalized_coefficients(synthetic.coefficients)) > 0.85:
            continue   # keep the global optimum well inside the box of the first normalization
        near = refine(normalized, normalized.to_normalized_coefficients(synthetic.coefficients), synthetic.rotation,
                      upper=1.0)
        local = refine(normalized, near.coefficients, MIRROR @ near.rotation @ MIRROR, upper=1.0)
        if local.objective > 1.01 * near.objective and np.max(local.coefficients) < 1.0 - BOUND_CONTACT:
            return synthetic, problem, normalized, local
    return None


def _zero_shape_local_minimum():
    """Sec. 7.1: some Altern + LM starts end at c = 0 (any rotation is then stationary)."""
    rng = np.random.default_rng(1)
    synthetic = sec71_problem(5, rng)
    problem = _problem(synthetic)
    normalized = NormalizedProblem.from_problem(problem)
    starts = np.random.default_rng(101)
    for _ in range(20):
        coarse = altern(normalized, rotation=random_rotation(starts), upper=1.0, max_iterations=50)
        local = refine(normalized, coarse.coefficients, coarse.rotation, upper=1.0)
        if np.all(local.coefficients == 0.0):
            return synthetic, problem, normalized, local
    return None


@pytest.mark.parametrize('find', [_mirror_local_minimum, _zero_shape_local_minimum], ids=['mirror', 'zero shape'])
def test_a_local_minimum_is_never_certified(find):
    found = find()
    assert found is not None, 'no non-global local minimum found: the test would test nothing'
    synthetic, problem, normalized, local = found
    solver = ShapeStar(synthetic.basis)
    estimate = solver.solve_problem(problem)
    assert estimate.certificate.certified and not estimate.certificate.coefficient_bound_active
    assert np.max(normalized.to_normalized_coefficients(estimate.coefficients)) < 1.0 - BOUND_CONTACT
    global_objective = _normalized_objective(normalized, estimate)
    # It is a local minimum: refining again does not move it, and it is worse than the optimum.
    again = refine(normalized, local.coefficients, local.rotation, upper=1.0)
    assert again.objective >= local.objective * (1 - 1e-9)
    assert local.objective > 1.01 * global_objective, (local.objective, global_objective)

    q = moment_relaxation(5).objective_vector(normalized)
    result = candidate_certifier(5).certify(q, local.coefficients, local.rotation)
    assert result.objective == pytest.approx(local.objective, rel=1e-9)
    assert result.lower_bound <= global_objective * (1 + 1e-9), (result.lower_bound, global_objective)
    assert not result.found

    # Shape* given that local minimum as its initial guess falls back to SCS and still finds and
    # certifies the global optimum.
    guess = (local.rotation, normalized.to_caller_coefficients(local.coefficients))
    assert _caller_objective(problem, *guess) > 1.01 * estimate.objective
    guided = ShapeStar(synthetic.basis).solve_problem(problem, initial_guess=guess)
    cert = guided.certificate
    assert cert.certified, cert.reason
    assert not cert.solver_status.startswith(FAST), cert.solver_status
    assert guided.objective == pytest.approx(estimate.objective, rel=1e-7)
    assert rotation_angle_deg(guided.rotation, estimate.rotation) < 0.01
    assert cert.lower_bound <= estimate.objective * (1 + 1e-9)


def _global_candidate(seed, num_shapes=5):
    rng = np.random.default_rng(seed)
    synthetic = sec71_problem(num_shapes, rng)
    problem = _problem(synthetic)
    estimate = ShapeStar(synthetic.basis, certify_candidates=False).solve_problem(problem)
    assert estimate.certificate.certified and not estimate.certificate.coefficient_bound_active
    # The normalization of the box Shape* ended with (K = 1 usually needs one doubling).
    factor = estimate.certificate.coefficient_bound[0] / NormalizedProblem.from_problem(problem).coefficient_scale[0]
    normalized = NormalizedProblem.from_problem(problem, factor)
    coefficients = normalized.to_normalized_coefficients(estimate.coefficients)
    assert np.max(coefficients) < 1.0 - BOUND_CONTACT
    q = moment_relaxation(num_shapes).objective_vector(normalized)
    return rng, normalized, q, estimate.rotation, coefficients, normalized.objective(estimate.rotation, coefficients)


def _perturbations(rng, rotation, coefficients):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    yield 'rotated 1 deg, c jittered', exp_so3(np.deg2rad(1.0) * axis) @ rotation, \
        np.clip(coefficients + 0.02 * rng.normal(size=len(coefficients)), 0.0, 0.99)
    yield 'rotated 0.01 deg', exp_so3(np.deg2rad(0.01) * axis) @ rotation, coefficients
    yield 'c jittered 1e-4', rotation, np.clip(coefficients + 1e-4 * rng.normal(size=len(coefficients)), 0.0, 0.99)
    on_box = coefficients.copy()
    on_box[np.argmax(on_box)] = 1.0
    yield 'one c exactly on the box', rotation, on_box
    yield 'arbitrary point, c = 0.5', rotation, np.full(len(coefficients), 0.5)


@pytest.mark.parametrize('start', ['least norm', 'trivial certificate'])
def test_a_perturbed_candidate_gets_a_valid_bound(start):
    rng, normalized, q, rotation, coefficients, optimum = _global_candidate(9400)
    certifier = candidate_certifier(5)
    options = {} if start == 'least norm' else dict(
        start=moment_relaxation(5).objective_gram_dual(normalized), stall_check=False, max_evaluations=60)
    exact = certifier.certify(q, coefficients, rotation, **options)
    assert exact.found and exact.lower_bound == pytest.approx(optimum, rel=1e-4)
    assert exact.lower_bound <= optimum * (1 + 1e-9)
    for label, R, c in _perturbations(rng, rotation, coefficients):
        result = certifier.certify(q, c, R, **options)
        assert result.objective == pytest.approx(normalized.objective(R, c), rel=1e-9), label
        assert result.objective > optimum, label
        assert result.lower_bound <= optimum * (1 + 1e-9), (label, result.lower_bound, optimum)


@pytest.mark.parametrize('target_gap', [None, 5e-4])
def test_found_means_certified(target_gap):
    rng, normalized, q, rotation, coefficients, optimum = _global_candidate(9400)
    certifier = candidate_certifier(5)
    limit = 1e-4 if target_gap is None else target_gap
    for label, R, c in _perturbations(rng, rotation, coefficients):
        result = certifier.certify(q, c, R, target_gap=target_gap)
        if result.found:   # the valid bound is within the gap asked for
            assert result.lower_bound >= result.objective * (1 - limit), (label, result.lower_bound, result.objective)
            assert result.lower_bound <= optimum * (1 + 1e-9), label


def test_target_gap_stops_the_search_early_with_the_bound_it_promised():
    """On the shipped car exemplars (ill-conditioned) the search from the trivial certificate
    reaches a bound within 1e-3 well before its spectra become PSD."""
    from shape_estimator.models import load_model
    from shape_estimator.resources import resolve_share_path
    from shape_estimator.synth import SceneConfig, generate_scene
    car = load_model(resolve_share_path('config/models/car.yaml'))
    scene = generate_scene(car, SceneConfig(camera='weak', noise_px=1.0), 0)
    problem = ShapeProblem.create(scene.keypoints, car.shapes, scene.weights)
    normalized = NormalizedProblem.from_problem(problem)
    K = car.num_shapes
    q = moment_relaxation(K).objective_vector(normalized)
    local = altern(normalized, upper=1.0, max_iterations=5)
    local = refine(normalized, local.coefficients, local.rotation, upper=1.0)
    options = dict(start=moment_relaxation(K).objective_gram_dual(normalized), stall_check=False,
                   max_evaluations=400)
    certifier = candidate_certifier(K)
    early = certifier.certify(q, local.coefficients, local.rotation, target_gap=1e-3, **options)
    exact = certifier.certify(q, local.coefficients, local.rotation, **options)
    assert early.found and exact.found
    assert early.evaluations < exact.evaluations
    assert local.objective * (1 - 1e-3) <= early.lower_bound <= exact.lower_bound <= local.objective * (1 + 1e-9)
    # the default start does not get there in the same budget (why Shape* retries from this one)
    plain = certifier.certify(q, local.coefficients, local.rotation, target_gap=1e-3, stall_check=False,
                              max_evaluations=early.evaluations)
    assert not plain.found and plain.lower_bound < early.lower_bound


def test_deadline_ends_the_search_without_a_certificate():
    _, normalized, q, rotation, coefficients, optimum = _global_candidate(9400)
    result = candidate_certifier(5).certify(q, coefficients, rotation, deadline=0.0)
    assert result.evaluations == 1 and not result.found
    assert result.lower_bound <= optimum * (1 + 1e-9)


# ---------------------------------------------------------------------------- linear algebra
@pytest.mark.parametrize('num_shapes', [1, 3, 5])
def test_block_diagonal_inverse_inverts_the_gram_matrix(num_shapes):
    A = MomentRelaxation(num_shapes, stiefel=True).A.tocsc()
    gram = (A.T @ A).tocsr()
    inverse = _block_diagonal_inverse(gram)
    assert sp.issparse(inverse)
    dense = gram.toarray()
    expected = np.linalg.inv(dense)
    np.testing.assert_allclose(inverse.toarray(), expected, rtol=0, atol=1e-10 * np.max(np.abs(expected)))
    np.testing.assert_allclose((inverse @ gram).toarray(), np.eye(gram.shape[0]), rtol=0, atol=1e-10)
    assert inverse.nnz < 0.5 * gram.shape[0] ** 2   # really block diagonal, not a dense inverse


def test_face_is_the_affine_set_of_the_candidates_certificates():
    """CandidateCertifier.face: its point satisfies A^T d = -q and complementary slackness (the
    moment block annihilates m2(x*), each constrained localizing block [1, r*]); project is the
    orthogonal projector onto the directions that keep both; the point from a start is the
    nearest point of the set to it."""
    rng, normalized, q, rotation, coefficients, _ = _global_candidate(9400)
    relaxation = moment_relaxation(5)
    certifier = candidate_certifier(5)
    start = relaxation.objective_gram_dual(normalized)
    moments = relaxation.moment_vector(coefficients, rotation)
    u = moments[[relaxation.index[m] for m in relaxation.moment_basis]]
    u_local = moments[[relaxation.index[m] for m in relaxation.localizing_basis]]
    least_norm = certifier.face(q, coefficients, rotation)
    face = certifier.face(q, coefficients, rotation, start)
    assert face.objective == pytest.approx(normalized.objective(rotation, coefficients), rel=1e-12)
    assert face.constrained.all()   # every c_k > 0 at this candidate, and 1 - c_k^2 > 0
    for point in (least_norm.point, face.point):
        assert np.linalg.norm(relaxation.A.T @ point + q) <= 1e-9 * np.linalg.norm(q)
        _, matrices = relaxation.split_dual(point)
        assert np.linalg.norm(matrices[0] @ u) <= 1e-9 * np.linalg.norm(matrices[0]) * np.linalg.norm(u)
        for Y in matrices[1:]:
            assert np.linalg.norm(Y @ u_local) <= 1e-9 * max(np.linalg.norm(Y), 1.0) * np.linalg.norm(u_local)
    v, w = rng.normal(size=len(start)), rng.normal(size=len(start))
    pv, pw = face.project(v), face.project(w)
    np.testing.assert_allclose(face.project(pv), pv, atol=1e-9 * np.linalg.norm(pv))   # idempotent
    assert pv @ w == pytest.approx(v @ pw, rel=1e-9)                                    # symmetric
    assert np.linalg.norm(relaxation.A.T @ pv) <= 1e-9 * np.linalg.norm(v)
    # the point from the start is the start's orthogonal projection onto the set
    residual = start - face.point
    assert np.linalg.norm(face.project(residual)) <= 1e-8 * np.linalg.norm(residual)
    assert np.linalg.norm(start - face.point) <= np.linalg.norm(start - least_norm.point)


@pytest.mark.parametrize('num_shapes', [1, 5])
def test_certified_dual_satisfies_the_equality_and_complementary_slackness(num_shapes):
    _, normalized, q, rotation, coefficients, optimum = _global_candidate(9500 + num_shapes, num_shapes)
    relaxation = moment_relaxation(num_shapes)
    result = candidate_certifier(num_shapes).certify(q, coefficients, rotation)
    d = result.dual
    assert result.found
    assert np.linalg.norm(relaxation.A.T @ d + q) <= 1e-8 * np.linalg.norm(q)
    # -b . d is the candidate's objective (complementary slackness) up to round-off at the
    # scale of q, and the bound recomputed from the dual alone matches the reported one.
    assert -relaxation.b @ d == pytest.approx(optimum, rel=0, abs=1e-8 * np.linalg.norm(q))
    assert relaxation.valid_lower_bound(q, d) == result.lower_bound
    assert optimum * (1 - 1e-4) <= result.lower_bound <= optimum * (1 + 1e-9)
    _, matrices = relaxation.split_dual(d)
    assert all(np.linalg.eigvalsh(Y)[0] >= -1e-7 * np.linalg.norm(Y) for Y in matrices)
    moments = relaxation.moment_vector(coefficients, rotation)
    u = moments[[relaxation.index[m] for m in relaxation.moment_basis]]
    assert np.linalg.norm(matrices[0] @ u) <= 1e-8 * np.linalg.norm(matrices[0]) * np.linalg.norm(u)


# ---------------------------------------------------------------------------- independent reference
def _best_local_objective(problem, starts=30, seed=0):
    """Objective (caller units) of the best of ``starts`` Altern + refine runs, c >= 0 unbounded."""
    normalized = NormalizedProblem.from_problem(problem)
    best = multistart(normalized, starts, np.random.default_rng(seed), upper=np.inf)
    return _caller_objective(problem, best.rotation, normalized.to_caller_coefficients(best.coefficients))


@pytest.mark.parametrize('name, seed, outliers', [('sec71 K=3', 9600, 0.0), ('sec71 K=5', 9601, 0.0),
                                                   ('40% outliers K=5', 9602, 0.4)])
def test_lower_bound_is_below_the_best_local_solution(name, seed, outliers):
    rng = np.random.default_rng(seed)
    num_shapes = 3 if 'K=3' in name else 5
    synthetic = sec71_problem(num_shapes, rng)
    keypoints = synthetic.keypoints.copy()
    if outliers:
        replaced = rng.random(len(keypoints)) < outliers
        keypoints[replaced] = rng.uniform(-5.0, 5.0, size=(np.count_nonzero(replaced), 2))
    problem = _problem(synthetic, keypoints)
    estimate = ShapeStar(synthetic.basis).solve_problem(problem)
    cert = estimate.certificate
    best = min(_best_local_objective(problem), estimate.objective)
    if not outliers:
        best = min(best, problem.objective(synthetic.rotation, synthetic.translation, synthetic.coefficients))
        assert cert.certified and cert.solver_status.startswith(FAST), (name, cert.solver_status)
    assert cert.lower_bound <= best * (1 + 1e-9), (name, cert.lower_bound, best, cert.solver_status)
    if cert.certified:
        assert estimate.objective - best <= cert.gap_tolerance * estimate.objective, (name, estimate.objective, best)


def _wrong_guess_without_fallback():
    """The SCS optimum rotated by 1 deg as the initial guess, no polish, no SDP fallback."""
    rng = np.random.default_rng(9450)
    synthetic = sec71_problem(5, rng)
    problem = _problem(synthetic)
    optimum = ShapeStar(synthetic.basis, certify_candidates=False).solve_problem(problem)
    rotation = exp_so3(np.deg2rad(1.0) * np.array([0.6, 0.8, 0.0])) @ optimum.rotation
    estimate = ShapeStar(synthetic.basis, polish=False, sdp_fallback=False).solve_problem(
        problem, initial_guess=(rotation, optimum.coefficients))
    return optimum, estimate


def test_without_sdp_fallback_a_wrong_candidate_is_not_certified():
    optimum, estimate = _wrong_guess_without_fallback()
    assert optimum.certificate.certified
    assert estimate.objective > 1.01 * optimum.objective   # the guess really is wrong
    assert not estimate.certificate.certified, estimate.certificate.reason
    assert estimate.certificate.lower_bound <= optimum.objective * (1 + 1e-9)


def test_without_sdp_fallback_the_metadata_does_not_claim_a_certificate():
    _, estimate = _wrong_guess_without_fallback()
    cert = estimate.certificate
    assert not cert.certified
    assert not cert.solver_status.startswith(FAST) and cert.rank != 1, (cert.solver_status, cert.rank, cert.eig_ratio)


# ---------------------------------------------------------------------------- nearly collinear bases
def test_basis_condition_separates_exemplar_models_from_random_bases():
    from shape_estimator.models import load_model
    from shape_estimator.resources import resolve_share_path
    from shape_estimator.shape_star import COLLINEAR_BASIS, basis_condition
    for name in ('car', 'human'):
        model = load_model(resolve_share_path(f'config/models/{name}.yaml'))
        assert basis_condition(model.shapes) < COLLINEAR_BASIS, name
        assert ShapeStar(model.shapes).collinear_basis
    rng = np.random.default_rng(3)
    for num_shapes in (1, 5, 20):
        basis = rng.normal(size=(num_shapes, 30, 3))
        assert basis_condition(basis) > 10 * COLLINEAR_BASIS
        assert not ShapeStar(basis).collinear_basis
    # a basis with two identical shapes is singular
    twin = rng.normal(size=(2, 30, 3))
    twin[1] = twin[0]
    assert basis_condition(twin) < 1e-12


def test_collinear_basis_without_a_search_budget_is_reported_uncertified_at_once():
    from shape_estimator.models import load_model
    from shape_estimator.resources import resolve_share_path
    from shape_estimator.synth import SceneConfig, generate_scene
    car = load_model(resolve_share_path('config/models/car.yaml'))
    scene = generate_scene(car, SceneConfig(camera='weak', noise_px=1.0), 0)
    estimate = ShapeStar(car.shapes, sdp_fallback=False, certify_evaluations=0).solve(scene.keypoints, scene.weights)
    certificate = estimate.certificate
    assert not certificate.certified
    assert certificate.solver_status.startswith('no dual certificate search'), certificate.solver_status
    assert certificate.lower_bound == 0.0 and certificate.relative_gap == 1.0
    # the same view with the budget is certified (test_synth checks it against the truth)
    budget = ShapeStar(car.shapes, sdp_fallback=False).solve(scene.keypoints, scene.weights)
    assert budget.certificate.certified
    assert budget.objective == pytest.approx(estimate.objective, rel=1e-9)
