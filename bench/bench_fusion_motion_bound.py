"""The fusion bound of bench_fusion_bound when a motion model ties the poses of nearby frames.

bench_fusion_bound gives each frame's pose its own 6 dof nuisance (Schur-complemented out per
frame). A car's poses over a stream are not independent: it moves smoothly. Here the JOINT
Fisher information of (all frames' poses, shape) of a car's frames up to an age A is
constrained by a motion model and the model's parameters are marginalized instead.

Joint information. Frame f's true inliers give J_f = [J_pose,f | J_c,f] (bench_fusion_bound's
frame_jacobian: shape_estimator.perspective.image_jacobian at the true pose and shape; pose
perturbation (omega, dp) in the camera frame, R <- exp([omega]_x) R, p <- p + dp). Stacking the
frames, the joint Jacobian in (delta_1 .. delta_F, c) is block-diagonal in the poses with the
J_c,f in one shared column block; its Fisher information is J^T J / sigma^2 (sigma: the
stream's noise_px) and the shape is written on U (sum d = 0), the prior is the product's
(I / sigma_c^2 on U), as bench_fusion_bound.

Motion model ('piecewise constant velocity', window W seconds). The window [0, A] of the car's
ages is cut into ceil(A / W) windows of W seconds (a frame at age exactly A joins the last one).
In window w the poses follow T_f = T_w exp((t_f - t_w) xi_w), a body-frame twist xi_w. The
linearization of this at the truth is taken to first order in the motion within a window:
delta_f = a_w + (t_f - t_w) b_w (t_w: the window's mean frame time), (a_w, b_w) 12 dof per
window. (Exactly, delta_f = a_w + (t_f - t_w) Ad(f) J_r b_w with the frame-dependent rotation of
the twist's increment into the camera frame; the translation's coupling to a_w's rotation,
omega_a x (p_f - p_w), is itself linear in t_f - t_w to first order and is absorbed in b_w. The
approximation drops the change of Ad(f) J_r within the window, second order in the rotation
over W.) The constrained information is T^T F T with T = blockdiag(M, I), M (6 F x 12 G) the
map from the windows' (a_w, b_w) to the frames' deltas; its Schur complement on the shape is the
bound's information. The joint nuisance Jacobian J_pose M is block-diagonal over the windows
(each frame in exactly one), so the Schur complement is the sum over windows of
J_c,w^T (I - Pi_w) J_c,w / sigma^2, Pi_w the projector onto the columns of the window's stacked
[J_pose,f, (t_f - t_w) J_pose,f] (computed so; test/test_fusion_motion_bound.py checks it
against the dense T^T F T with a pseudo-inverse). 'free' (each frame its own window, 6 dof) is
the same code and reproduces bench_fusion_bound's fused_free: the check of the assembly.

'A': one window over the whole age (W = A; one constant twist since the first detection: the
model the data violate most). 'known': the poses known exactly (no nuisance, sum_f J_c,f^T J_c,f / sigma^2): the limit no
motion model can beat.

Ratios: ideal fused error (unconstrained Gaussian, bench_fusion_bound.expected_errors with the
same standard normal draws) over the median of the ideal single-frame errors up to A (free
pose per frame, as bench_fusion_bound.bound_for_car computes them), per car; medians over cars.

Model violation. The synthetic trajectories (shape_estimator.synth: pass, turn, stop_and_go) are
not piecewise constant-velocity, and a bound under a model the data violate is optimistic. Per
window (of the 5 s window) the best constant-twist fit T_w exp((t - t_w) xi_w) to the true poses
(least squares on the 3D keypoint positions in the camera frame, all N keypoints), and the
residual per frame: rotation log(R_true R_fit^T) (deg), position p_true - p_fit (cm), and its
image effect J_pose,f (omega_res, p_res) (pixels, RMS over the inlier coordinates, to compare
with the 1 px noise); per window the RMS over its frames. Reported: the median, 90th percentile
and max over the windows.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/bench_fusion_motion_bound.py
        [--seeds 5] [--draws 2000] [--windows 0.2,0.5,1.0] [--trajectories pass,turn,stop_and_go]
        [--rates 10,30] [--json PATH]

Writes bench/results/fusion_motion_bound.json.
"""
from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from bench.bench_fusion_bound import (AGES_S, DEFAULT_DRAWS, DEFAULT_SEED, DEFAULT_SEEDS,  # noqa: E402
                                      DEFAULT_TRAJECTORIES, RATES_HZ, STREAM_OPTIONS, TARGET, at_age,
                                      bound_for_car, car_groups, car_windows, draw, expected_errors,
                                      frame_jacobian, write_results)
from bench.common import RESULTS_DIR, format_table, run_record  # noqa: E402
from shape_estimator.perspective import coefficient_variance  # noqa: E402
from shape_estimator.tracking import sum_zero_basis  # noqa: E402

DEFAULT_WINDOWS_S = (0.2, 0.5, 1.0)


# ---------------------------------------------------------------------------- the bound
def window_groups(ages, age_s: float, window_s: float | None) -> np.ndarray:
    """Window index of each frame (ages in [0, age_s]): floor(age / W), the frames at age_s in
    the last of ceil(age_s / W) windows; ``window_s`` None: each frame its own ('free')."""
    ages = np.asarray(ages, dtype=float)
    if window_s is None:
        return np.arange(len(ages))
    count = max(int(math.ceil(age_s / window_s - 1e-9)), 1)
    return np.minimum(np.floor(ages / window_s + 1e-9).astype(int), count - 1)


def motion_map(times, groups) -> np.ndarray:
    """M (6 F x 12 G): frame f's delta = a_g + (t_f - t_g) b_g, t_g the mean time of group g."""
    times = np.asarray(times, dtype=float)
    groups = np.asarray(groups)
    labels = list(dict.fromkeys(groups.tolist()))
    M = np.zeros((6 * len(times), 12 * len(labels)))
    for j, g in enumerate(labels):
        members = np.flatnonzero(groups == g)
        centre = times[members].mean()
        for f in members:
            M[6 * f:6 * f + 6, 12 * j:12 * j + 6] = np.eye(6)
            M[6 * f:6 * f + 6, 12 * j + 6:12 * j + 12] = (times[f] - centre) * np.eye(6)
    return M


def joint_fisher(jacobians, U, noise_px: float) -> np.ndarray:
    """(6 F + K-1)^2 the joint Fisher information of (all frames' poses, shape on U)."""
    F = len(jacobians)
    rows = sum(len(j) for j in jacobians)
    J = np.zeros((rows, 6 * F + U.shape[1]))
    r = 0
    for f, jac in enumerate(jacobians):
        J[r:r + len(jac), 6 * f:6 * f + 6] = jac[:, :6]
        J[r:r + len(jac), 6 * F:] = jac[:, 6:] @ U
        r += len(jac)
    return J.T @ J / noise_px ** 2


def constrained_information_dense(fisher: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Schur complement on the shape of T^T F T, T = blockdiag(M, I) (pseudo-inverse of the
    nuisance block): the reference implementation for the tests."""
    n = M.shape[0]
    T = np.zeros((fisher.shape[0], M.shape[1] + fisher.shape[0] - n))
    T[:n, :M.shape[1]] = M
    T[n:, M.shape[1]:] = np.eye(fisher.shape[0] - n)
    G = T.T @ fisher @ T
    m = M.shape[1]
    nn, nc, cc = G[:m, :m], G[:m, m:], G[m:, m:]
    return cc - nc.T @ np.linalg.pinv(nn, rcond=1e-12, hermitian=True) @ nc


def _projected_out(nuisance: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """shape minus its projection onto the column span of ``nuisance`` (SVD, relative rank 1e-10)."""
    u, s, _ = np.linalg.svd(nuisance, full_matrices=False)
    q = u[:, s > 1e-10 * max(s.max(initial=0.0), 1e-300)]
    return shape - q @ (q.T @ shape)


def motion_information(jacobians, times, groups, U, noise_px: float) -> np.ndarray:
    """(K-1 x K-1) the shape information with the poses tied by the motion model within each
    group (see the module docstring), the windows' (a, b) marginalized: the sum over groups of
    J_c^T (I - Pi) J_c / sigma^2. Each frame its own group: the free-pose information."""
    times = np.asarray(times, dtype=float)
    groups = np.asarray(groups)
    total = np.zeros((U.shape[1], U.shape[1]))
    for g in dict.fromkeys(groups.tolist()):
        members = np.flatnonzero(groups == g)
        centre = times[members].mean()
        pose = np.vstack([jacobians[f][:, :6] for f in members])
        drift = np.vstack([(times[f] - centre) * jacobians[f][:, :6] for f in members])
        shape = np.vstack([jacobians[f][:, 6:] for f in members]) @ U
        residual = _projected_out(np.hstack([pose, drift]), shape)
        total += residual.T @ residual
    return total / noise_px ** 2


# ---------------------------------------------------------------------------- model violation
def _hat(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def so3_exp(w):
    theta = np.linalg.norm(w)
    K = _hat(w)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + math.sin(theta) / theta * K + (1 - math.cos(theta)) / theta ** 2 * K @ K


def so3_log(R):
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(R).as_rotvec()


def se3_exp(xi):
    """(R, p) = exp of the twist xi = (omega, v)."""
    w, v = np.asarray(xi[:3]), np.asarray(xi[3:])
    theta = np.linalg.norm(w)
    K = _hat(w)
    if theta < 1e-8:
        V = np.eye(3) + 0.5 * K + K @ K / 6.0
    else:
        V = np.eye(3) + (1 - math.cos(theta)) / theta ** 2 * K + (theta - math.sin(theta)) / theta ** 3 * K @ K
    return so3_exp(w), V @ v


def constant_twist_fit(rotations, positions, times, shape):
    """Best T_w exp((t - t_w) xi) (t_w: mean time) to the true poses, least squares on the
    camera-frame keypoints R S + p; returns the fitted (rotations, positions)."""
    from scipy.optimize import least_squares
    times = np.asarray(times, dtype=float)
    dts = times - times.mean()
    ref = int(np.argmin(np.abs(dts)))
    R0, p0 = rotations[ref], positions[ref]
    truth = np.array([shape @ R.T + p for R, p in zip(rotations, positions)])

    def poses(x):
        Rw = so3_exp(x[:3]) @ R0
        pw = p0 + x[3:6]
        out = []
        for dt in dts - dts[ref]:                    # twist about the reference frame
            dR, dp = se3_exp(dt * x[6:12])
            out.append((Rw @ dR, pw + Rw @ dp))
        return out

    def residual(x):
        return np.concatenate([(shape @ R.T + p - t).ravel() for (R, p), t in zip(poses(x), truth)])

    x0 = np.zeros(12)
    if len(times) > 1:                               # start: the twist between the ends
        first, last = int(np.argmin(dts)), int(np.argmax(dts))
        span = times[last] - times[first]
        w = so3_log(rotations[first].T @ rotations[last]) / span
        v = rotations[first].T @ (positions[last] - positions[first]) / span
        x0[6:9], x0[9:12] = w, v
        x0 = least_squares(residual, x0, method='lm', xtol=1e-12, ftol=1e-12).x
    return poses(x0)


def violation(window, jacobians, basis, groups) -> list:
    """Per group (window) of the car's frames: RMS over its frames of the residual rotation
    (deg), position (cm) and image displacement J_pose (omega, dp) (px, RMS over coordinates)."""
    truth = window[0][1].truth
    shape = np.tensordot(truth.metric_coefficients, basis, axes=1)          # (N, 3)
    times = np.array([frame.time_s for frame, _, _ in window])
    rotations = [d.truth.rotation for _, d, _ in window]
    positions = [np.asarray(d.truth.position, dtype=float) for _, d, _ in window]
    out = []
    for g in dict.fromkeys(np.asarray(groups).tolist()):
        members = np.flatnonzero(np.asarray(groups) == g)
        fitted = constant_twist_fit([rotations[f] for f in members], [positions[f] for f in members],
                                    times[members], shape)
        rot, pos, pix = [], [], []
        for f, (R, p) in zip(members, fitted):
            omega = so3_log(rotations[f] @ R.T)
            dp = positions[f] - p
            rot.append(np.degrees(np.linalg.norm(omega)))
            pos.append(100 * np.linalg.norm(dp))
            shift = jacobians[f][:, :6] @ np.concatenate([omega, dp])
            pix.append(float(np.sqrt(np.mean(shift ** 2))) if len(shift) else 0.0)
        rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
        out.append({'frames': int(len(members)), 'rotation_deg': rms(rot), 'position_cm': rms(pos),
                    'reprojection_px': rms(pix), 'reprojection_px_max': float(np.max(pix))})
    return out


# ---------------------------------------------------------------------------- per car
def motion_bound_for_car(stream, window, U, normals, windows_s, seed: int = DEFAULT_SEED) -> dict:
    """Per age: the free fused error by this file's assembly and bench_fusion_bound's, the
    single-frame median (bench_fusion_bound), the fused error per W; the model violation."""
    basis, config = stream.basis, stream.config
    K = basis.shape[0]
    prior = np.eye(K - 1) / coefficient_variance(K)
    truth = window[0][1].truth.metric_coefficients
    reference = bound_for_car(stream, window, U, normals, seed, 0, variants=('free',))
    jacobians = [frame_jacobian(d.truth.rotation, d.truth.position, d.truth.metric_coefficients, basis,
                                d.truth.inliers, config.intrinsics) for _, d, _ in window]
    times = np.array([frame.time_s for frame, _, _ in window])
    ages = np.array([age for _, _, age in window])
    period = 1.0 / config.rate_hz
    out = {'ages': {}, 'violation': {}}
    for age_s in AGES_S:
        index = at_age(window, age_s, period)
        if index is None:
            continue
        ref = reference['ages'][f'{age_s:g}']
        single = ref['single_median_free_unconstrained']
        sl = slice(0, index + 1)
        entry = {'frames': index + 1, 'single_median_free_unconstrained': single,
                 'fused_free_reference': ref['fused_free'][0]}
        for label, w in [('free', None)] + [(f'{w:g}', w) for w in windows_s] + [('A', 'A')]:
            groups = window_groups(ages[sl], ages[index], ages[index] + period if w == 'A' else w)
            info = motion_information(jacobians[sl], times[sl], groups, U, config.noise_px)
            fused = expected_errors(info + prior, truth, basis, U, normals)[0]
            entry[f'fused_{label}'] = fused
            entry[f'ratio_{label}'] = fused / single
        # the limit of any pose model: the poses known (no nuisance)
        known = sum((j[:, 6:] @ U).T @ (j[:, 6:] @ U) for j in jacobians[sl]) / config.noise_px ** 2
        entry['fused_known'] = expected_errors(known + prior, truth, basis, U, normals)[0]
        entry['ratio_known'] = entry['fused_known'] / single
        out['ages'][f'{age_s:g}'] = entry
    last = at_age(window, max(AGES_S), period)
    if last is not None:
        for w in windows_s:
            groups = window_groups(ages[:last + 1], ages[last], w)
            out['violation'][f'{w:g}'] = violation(window[:last + 1], jacobians[:last + 1], basis, groups)
    return out


def _median(values):
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(values)) if values else float('nan')


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seeds', type=int, default=DEFAULT_SEEDS)
    parser.add_argument('--draws', type=int, default=DEFAULT_DRAWS)
    parser.add_argument('--windows', default=','.join(f'{w:g}' for w in DEFAULT_WINDOWS_S), help='W, seconds')
    parser.add_argument('--trajectories', default=','.join(DEFAULT_TRAJECTORIES))
    parser.add_argument('--rates', default=','.join(f'{r:g}' for r in RATES_HZ))
    parser.add_argument('--seed', type=int, default=DEFAULT_SEED)
    parser.add_argument('--json', default=None)
    args = parser.parse_args(argv)
    windows_s = [float(w) for w in args.windows.split(',') if w.strip()]
    trajectories = [t.strip() for t in args.trajectories.split(',') if t.strip()]
    rates = [float(r) for r in args.rates.split(',') if r.strip()]
    path = Path(args.json) if args.json else RESULTS_DIR / 'fusion_motion_bound.json'
    from shape_estimator.models import load_model
    from shape_estimator.resources import resolve_share_path
    started = time.perf_counter()
    load_before = os.getloadavg()
    model = load_model(resolve_share_path('config/models/car.yaml'))
    K = model.num_shapes
    U = sum_zero_basis(K)
    normals = np.random.default_rng(args.seed).standard_normal((args.draws, K - 1))
    labels = ['free'] + [f'{w:g}' for w in windows_s] + ['A', 'known']
    cars, skipped = [], []
    for trajectory in trajectories:
        for rate in rates:
            for index in range(args.seeds):
                stream = draw(model, trajectory, rate, index, args.seed)
                windows = car_windows(stream, max(AGES_S))[:1]
                info = {'trajectory': trajectory, 'rate_hz': rate, 'index': index, 'seed': stream.seed}
                if not windows:
                    skipped.append(info)
                    continue
                car, window = windows[0]
                result = motion_bound_for_car(stream, window, U, normals, windows_s, args.seed)
                result.update(info, car=car)
                cars.append(result)
                a1, a5 = result['ages'].get('1', {}), result['ages'].get('5', {})
                print(f'  {trajectory:11s} {rate:4g} Hz #{index}: 1 s ' +
                      ' '.join(f'{k} {a1.get("ratio_" + k, float("nan")):.3f}' for k in labels) + ' | 5 s ' +
                      ' '.join(f'{k} {a5.get("ratio_" + k, float("nan")):.3f}' for k in labels) +
                      f' ({time.perf_counter() - started:.0f} s)', flush=True)
    summary, rows = {}, []
    for name, chosen in car_groups(cars, trajectories, rates):
        s = {'cars': len(chosen)}
        for age in (f'{a:g}' for a in AGES_S):
            entries = [c['ages'][age] for c in chosen if age in c['ages']]
            s[age] = {f'ratio_{k}': _median([e[f'ratio_{k}'] for e in entries]) for k in labels}
            s[age]['share_at_most_target'] = {k: float(np.mean([e[f'ratio_{k}'] <= TARGET for e in entries]))
                                              for k in labels}
            s[age]['free_check_max_rel_diff'] = float(max(abs(e['fused_free'] / e['fused_free_reference'] - 1)
                                                          for e in entries))
        s['violation'] = {}
        for w in (f'{w:g}' for w in windows_s):
            items = [v for c in chosen for v in c['violation'].get(w, [])]
            s['violation'][w] = {key: {'median': float(np.median([v[key] for v in items])),
                                       'p90': float(np.percentile([v[key] for v in items], 90)),
                                       'max': float(np.max([v[key] for v in items]))}
                                 for key in ('rotation_deg', 'position_cm', 'reprojection_px', 'reprojection_px_max')}
        summary[name] = s
        rows.append([name, str(len(chosen))] + [f'{s["1"]["ratio_" + k]:.3f} / {s["5"]["ratio_" + k]:.3f}'
                                                for k in labels])
    print()
    print(format_table(['trajectory rate', 'cars'] + [k if k in ('free', 'known') else 'W = A' if k == 'A' else f'W = {k} s' for k in labels], rows))
    print('ideal fused / ideal single (free-pose single frames), unconstrained Gaussian, after 1 s / 5 s, medians '
          f'over the cars; known: the poses known (the limit of any motion model). '
          f'Target: at most {TARGET}.')
    vrows = []
    for w in (f'{w:g}' for w in windows_s):
        v = summary['all']['violation'][w]
        vrows.append([f'W = {w} s'] + [f'{v[k]["median"]:.3g} / {v[k]["p90"]:.3g} / {v[k]["max"]:.3g}'
                                       for k in ('rotation_deg', 'position_cm', 'reprojection_px',
                                                 'reprojection_px_max')])
    print()
    print(format_table(['window', 'rotation deg', 'position cm', 'reprojection px RMS', 'reprojection px max'], vrows))
    print('Residual of the best constant-twist fit per window (RMS over its frames), median / p90 / max over the '
          'windows of all cars (up to 5 s); noise 1 px.')
    check = max(summary['all'][a]['free_check_max_rel_diff'] for a in ('1', '5'))
    print(f'\nfree check: max |fused_free / bench_fusion_bound fused_free - 1| = {check:.2e}')
    report = {
        **run_record(started, load_before),
        'parameters': {'seed': args.seed, 'seeds': args.seeds, 'draws': args.draws, 'windows_s': windows_s,
                       'trajectories': trajectories, 'rates_hz': rates, 'ages_s': list(AGES_S),
                       'stream_options': STREAM_OPTIONS, 'num_shapes': K, 'target': TARGET,
                       'motion_model': 'delta_f = a_w + (t_f - t_w) b_w per window (first order in the motion)',
                       'errors': 'unconstrained Gaussian'},
        'summary': summary, 'skipped_streams': skipped, 'cars': cars,
    }
    written = write_results(path, report)
    print(f'wrote {written} ({time.perf_counter() - started:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
