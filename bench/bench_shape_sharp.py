"""Benchmark of Shape# (issue 4) in the form of Fig. 2 of Yang & Carlone (2020): rotation
error, shape error and run time against the outlier rate, Shape# against the local
baselines Altern and RobustAltern.

Problems follow Sec. 7.1 (basis entries N(0, 1), c ~ U[0, 1], a uniformly random rotation,
t = 0, s_x = s_y = 1, noise sigma = 0.01, N = 100), and a fraction of the keypoints is
replaced by outliers drawn uniformly in the bounding box of the keypoints (the protocol of
issue 4; the paper moves FG3DCar landmarks to arbitrary image positions, Sec. 7.3).

    PYTHONPATH=. .venv/bin/python bench/bench_shape_sharp.py [--quick] [--trials T] [--seed S]
        [--shapes K ...] [--output bench/results/shape_sharp.json]

Writes bench/results/shape_sharp.json and bench/results/shape_sharp.png (next to --output),
prints a table of medians and PASS/FAIL for the targets of issue 4: Shape# with its final certificate at
K = 5, N = 100, 70 % outliers in <= 1 s median, at K = 10 in <= 3 s.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from bench.common import (RESULTS_DIR, format_table, machine_info, median, sec71_problem, timed,
                          write_json)
from shape_estimator.gnc import RobustAltern, ShapeSharp
from shape_estimator.rotations import rotation_angle_deg
from shape_estimator.solvers import Altern

NOISE_SIGMA = 0.01
# cbar of eq. (27): an inlier residual is the norm of 2D N(0, sigma^2 I) noise (Rayleigh), so
# P(r > 5 sigma) = exp(-12.5) ~ 4e-6: no inlier is truncated, while a uniform outlier in the
# bounding box (about 6 x 6 units) lands within 0.05 of its true position with probability
# ~ 2e-4 (it then is an inlier in all but name; precision and recall barely move).
NOISE_BOUND = 5.0 * NOISE_SIGMA
SOLVERS = ('shape_sharp', 'robust_altern', 'altern')
LABELS = {'shape_sharp': 'Shape#', 'robust_altern': 'RobustAltern', 'altern': 'Altern'}
TARGETS_S = {5: 1.0, 10: 3.0}     # median Shape# time at 70 % outliers, N = 100 (issue 4)
TARGET_RATE = 0.7


def with_box_outliers(keypoints: np.ndarray, outlier_rate: float, rng: np.random.Generator):
    """Replace round(rate * N) randomly chosen keypoints by points drawn uniformly in the
    bounding box of all keypoints. Returns (keypoints, true inlier mask)."""
    keypoints = np.array(keypoints, dtype=float)
    count = int(round(outlier_rate * len(keypoints)))
    outliers = rng.choice(len(keypoints), size=count, replace=False)
    keypoints[outliers] = rng.uniform(keypoints.min(axis=0), keypoints.max(axis=0), size=(count, 2))
    inliers = np.ones(len(keypoints), dtype=bool)
    inliers[outliers] = False
    return keypoints, inliers


def shape_error(coefficients, true_coefficients, basis) -> float:
    """Mean distance between estimated and true 3D keypoints divided by the true shape's mean
    distance to its centroid (issue 4)."""
    estimated = np.tensordot(np.asarray(coefficients, float), basis, axes=1)
    truth = np.tensordot(np.asarray(true_coefficients, float), basis, axes=1)
    spread = np.mean(np.linalg.norm(truth - truth.mean(axis=0), axis=1))
    return float(np.mean(np.linalg.norm(estimated - truth, axis=1)) / spread)


def recall_precision(estimated_inliers, true_inliers) -> tuple[float, float]:
    """(inlier recall, inlier precision); precision is 1 when nothing is reported (and recall 0)."""
    estimated_inliers = np.asarray(estimated_inliers, bool)
    true_inliers = np.asarray(true_inliers, bool)
    hits = np.count_nonzero(estimated_inliers & true_inliers)
    recall = hits / max(np.count_nonzero(true_inliers), 1)
    precision = hits / np.count_nonzero(estimated_inliers) if np.any(estimated_inliers) else 1.0
    return float(recall), float(precision)


def outlier_problem(num_shapes: int, outlier_rate: float, rng: np.random.Generator,
                    num_keypoints: int = 100, noise_sigma: float = NOISE_SIGMA):
    """A Sec. 7.1 problem with box outliers: (SyntheticProblem, keypoints with outliers, inliers)."""
    problem = sec71_problem(num_shapes, rng, num_keypoints=num_keypoints, noise_sigma=noise_sigma)
    keypoints, inliers = with_box_outliers(problem.keypoints, outlier_rate, rng)
    return problem, keypoints, inliers


def trial_seed(seed: int, num_shapes: int, outlier_rate: float, trial: int) -> list[int]:
    """The seed of one benchmark trial (``np.random.default_rng(trial_seed(...))``)."""
    return [seed, num_shapes, int(round(100 * outlier_rate)), trial]


def make_solvers(basis, noise_bound: float = NOISE_BOUND) -> dict:
    return {'shape_sharp': ShapeSharp(basis, noise_bound=noise_bound),
            'robust_altern': RobustAltern(basis, noise_bound=noise_bound),
            'altern': Altern(basis)}


def run_trial(num_shapes: int, outlier_rate: float, rng: np.random.Generator) -> dict:
    """Every solver on one problem: errors, wall-clock time, certificate and inlier statistics."""
    problem, keypoints, true_inliers = outlier_problem(num_shapes, outlier_rate, rng)
    record = {}
    for name, solver in make_solvers(problem.basis).items():
        cpu_start = time.process_time()
        estimate, seconds = timed(solver.solve, keypoints)
        cpu_seconds = time.process_time() - cpu_start
        entry = {'rotation_error_deg': rotation_angle_deg(estimate.rotation, problem.rotation),
                 'shape_error': shape_error(estimate.coefficients, problem.coefficients, problem.basis),
                 'time_s': seconds,
                 'cpu_s': cpu_seconds,
                 'certified': bool(estimate.certificate.certified),
                 'relative_gap': estimate.certificate.relative_gap}
        if estimate.inliers is not None:
            entry['inlier_recall'], entry['inlier_precision'] = recall_precision(estimate.inliers, true_inliers)
            entry['iterations'] = int(estimate.iterations)
        record[name] = entry
    return record


def summarize(trials: list[dict]) -> dict:
    """Medians per solver over the trials of one cell (and the certified rate of Shape#)."""
    summary = {}
    for name in SOLVERS:
        entries = [trial[name] for trial in trials]
        summary[name] = {key: median([e[key] for e in entries])
                         for key in ('rotation_error_deg', 'shape_error', 'time_s', 'cpu_s')}
        if name == 'shape_sharp':
            summary[name]['certified_rate'] = float(np.mean([e['certified'] for e in entries]))
            summary[name]['success_rate'] = float(np.mean(
                [e['rotation_error_deg'] <= 1.0 and e['shape_error'] <= 0.05 for e in entries]))
            # the certificate is that of Shape* on the final weights, not of the TLS problem (27):
            # a wrong inlier set can be certified (a certified fit of the wrong keypoints)
            summary[name]['certified_but_wrong'] = int(sum(
                e['certified'] and not (e['rotation_error_deg'] <= 1.0 and e['shape_error'] <= 0.05)
                for e in entries))
            summary[name]['inlier_recall'] = median([e['inlier_recall'] for e in entries])
            summary[name]['inlier_precision'] = median([e['inlier_precision'] for e in entries])
    return summary


def plot(results: dict, path) -> None:
    """Fig. 2 layout: one row per metric (shape error, rotation error, time), one column per K,
    a group of boxes (one per solver) at each outlier rate."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    metrics = (('shape_error', 'shape error'), ('rotation_error_deg', 'rotation error [deg]'),
               ('time_s', 'time [s]'))
    shapes = sorted(results['cells'])
    colours = {'shape_sharp': 'tab:green', 'robust_altern': 'tab:blue', 'altern': 'tab:orange'}
    figure, axes = plt.subplots(len(metrics), len(shapes), figsize=(6 * len(shapes), 9), squeeze=False)
    width = 0.8 / len(SOLVERS)
    for column, num_shapes in enumerate(shapes):
        cells = results['cells'][num_shapes]
        rates = sorted(cells, key=float)
        for row, (metric, label) in enumerate(metrics):
            axis = axes[row][column]
            for index, name in enumerate(SOLVERS):
                data = [[max(trial[name][metric], 1e-6) for trial in cells[rate]['trials']] for rate in rates]
                positions = np.arange(len(rates)) + (index - (len(SOLVERS) - 1) / 2) * width
                boxes = axis.boxplot(data, positions=positions, widths=width * 0.9, patch_artist=True,
                                     showfliers=True, flierprops={'markersize': 3})
                for box in boxes['boxes']:
                    box.set_facecolor(colours[name])
                axis.plot([], [], color=colours[name], linewidth=8, label=LABELS[name])
            axis.set_yscale('log')
            axis.set_xticks(np.arange(len(rates)))
            axis.set_xticklabels([f'{float(rate):.0%}' for rate in rates])
            axis.set_ylabel(label)
            axis.grid(True, axis='y', alpha=0.3)
            if row == 0:
                axis.set_title(f'K = {num_shapes}, N = 100, sigma = {NOISE_SIGMA}')
            if row == len(metrics) - 1:
                axis.set_xlabel('outlier rate')
            if row == 0 and column == 0:
                axis.legend(loc='upper left')
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='outlier rates 0/30/50/70 %% and 5 trials per cell')
    parser.add_argument('--trials', type=int, default=None, help='trials per cell (default 20, 5 with --quick)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--shapes', type=int, nargs='+', default=[5, 10], help='values of K')
    parser.add_argument('--output', default=str(RESULTS_DIR / 'shape_sharp.json'),
                        help='result JSON (the box plot goes next to it, with the suffix .png)')
    args = parser.parse_args(argv)
    trials = args.trials or (5 if args.quick else 20)
    rates = (0.0, 0.3, 0.5, 0.7) if args.quick else tuple(step / 10 for step in range(8))

    results = {'config': {'num_keypoints': 100, 'noise_sigma': NOISE_SIGMA, 'noise_bound': NOISE_BOUND,
                          'outlier_rates': list(rates), 'trials': trials, 'seed': args.seed,
                          'quick': args.quick, 'shapes': args.shapes,
                          'outliers': 'uniform in the bounding box of the keypoints',
                          'trial_seed': '[seed, K, round(100 * outlier rate), trial]',
                          'shape_sharp': 'defaults (inner_solver=local, mu_growth=1.4), final Shape* certificate',
                          'time': 'time_s: wall-clock of solve(), including the final Shape* certificate; '
                                  'cpu_s: CPU time of the process during solve() (less sensitive to load)'},
               'machine': machine_info(), 'cells': {}, 'targets': {}}
    rows = []
    for num_shapes in args.shapes:
        results['cells'][num_shapes] = {}
        for rate in rates:
            # one generator per trial, so that any single trial can be reproduced on its own
            cell = [run_trial(num_shapes, rate, np.random.default_rng(trial_seed(args.seed, num_shapes, rate, trial)))
                    for trial in range(trials)]
            summary = summarize(cell)
            results['cells'][num_shapes][f'{rate:.1f}'] = {'summary': summary, 'trials': cell}
            sharp = summary['shape_sharp']
            rows.append([f'K={num_shapes} {rate:.0%}']
                        + [f'{summary[name]["rotation_error_deg"]:.3f}' for name in SOLVERS]
                        + [f'{summary[name]["shape_error"]:.4f}' for name in SOLVERS]
                        + [f'{summary[name]["time_s"]:.3f}' for name in SOLVERS]
                        + [f'{sharp["certified_rate"]:.0%}', f'{sharp["success_rate"]:.0%}',
                           f'{sharp["inlier_recall"]:.2f}/{sharp["inlier_precision"]:.2f}'])
            print(f'K = {num_shapes}, {rate:.0%} outliers: Shape# median rotation error '
                  f'{sharp["rotation_error_deg"]:.3f} deg, time {sharp["time_s"]:.3f} s',
                  flush=True, file=sys.stderr)
    short = {'shape_sharp': 'S#', 'robust_altern': 'RA', 'altern': 'Alt'}
    header = (['cell'] + [f'rot {short[n]}' for n in SOLVERS] + [f'shape {short[n]}' for n in SOLVERS]
              + [f't[s] {short[n]}' for n in SOLVERS] + ['S# cert', 'S# ok', 'S# rec/prec'])
    print('Medians over', trials, 'trials per cell (rotation error in degrees; shape error relative; '
          '"S# ok": rot <= 1 deg and shape <= 0.05)')
    print(format_table(header, rows))

    all_passed = True
    for num_shapes in args.shapes:
        if num_shapes not in TARGETS_S or TARGET_RATE not in rates:
            continue
        summary = results['cells'][num_shapes][f'{TARGET_RATE:.1f}']['summary']['shape_sharp']
        passed = summary['time_s'] <= TARGETS_S[num_shapes]
        all_passed &= passed
        results['targets'][f'K={num_shapes}'] = {
            'median_time_s': summary['time_s'], 'median_cpu_s': summary['cpu_s'],
            'target_s': TARGETS_S[num_shapes], 'passed': passed,
            'certified_rate': summary['certified_rate'], 'success_rate': summary['success_rate'],
            'certified_but_wrong': summary['certified_but_wrong']}
        cpu_note = (' (the CPU time passes: machine loaded)'
                    if not passed and summary['cpu_s'] <= TARGETS_S[num_shapes] else '')
        print(f'{"PASS" if passed else "FAIL"}: Shape# K = {num_shapes}, N = 100, {TARGET_RATE:.0%} outliers: '
              f'median {summary["time_s"]:.3f} s (target <= {TARGETS_S[num_shapes]:.0f} s), '
              f'certified {summary["certified_rate"]:.0%} ({summary["certified_but_wrong"]} certified but wrong), rot <= 1 deg and shape <= 0.05 in '
              f'{summary["success_rate"]:.0%} of the trials (median CPU time {summary["cpu_s"]:.3f} s){cpu_note}')
    certified = [trial['shape_sharp']['certified'] for cells in results['cells'].values()
                 for cell in cells.values() for trial in cell['trials']]
    results['certified_rate'] = float(np.mean(certified))
    print(f'Shape# certified rate over all cells: {results["certified_rate"]:.1%} ({len(certified)} solves)')
    results['all_targets_passed'] = bool(all_passed)
    json_path = write_json(args.output, results)
    png_path = json_path.with_suffix('.png')
    plot(results, png_path)
    print(f'wrote {json_path} and {png_path}')
    return 0   # PASS/FAIL is reported above and in the JSON; a non-zero status means "did not run"


if __name__ == '__main__':
    sys.exit(main())
