"""Issue 8: certified estimates at camera rate. Each fast path against the slow reference,
measured in the same run, as medians and speed-up ratios.

- Shape* certified, Sec. 7.1 protocol (N = 100), K = 5, 10, 20: the default solver (an Altern
  candidate certified by the dual certificate search of dual_certificate.py, SCS only when that
  fails), the SCS path alone (Stiefel relaxation, SCS workspace re-used, staged accuracy;
  certify_candidates=False), against the textbook cvxpy formulation of Prop. 9 with SCS (and
  with Clarabel at K = 5 in the full run), the reference of the speed-up ratios.
  Targets: 20 ms, 60 ms, 500 ms.
- Shape# at 70 % outliers with its certified final estimate, K = 5, N = 100, and on the shipped
  car model: the default (local first solve, one LM step per GNC iteration, the final estimate
  certified by the dual certificate search) against the paper's path (Shape* with SCS at every
  GNC iteration, the reference). Targets: 50 ms and 100 ms. For the car also the search
  alone (sdp_fallback=False) and the node's configuration (no search: certify_evaluations=0).
- Shape* on car views without outliers (1 px), no target: the search from the trivial
  certificate that nearly collinear bases get, without it, and the SCS path (1 s limit).

    PYTHONPATH=. .venv/bin/python bench/bench_camera_rate.py [--quick]

Writes bench/results/camera_rate.json. Wall and CPU (process) times are both reported: on a
loaded 2-core machine CPU time is the better guide.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_shape_sharp import outlier_problem  # noqa: E402
from bench.common import RESULTS_DIR, format_table, machine_info, median, sec71_problem, write_json  # noqa: E402
from bench.textbook_shape_star import TextbookShapeStar  # noqa: E402
from shape_estimator import NormalizedProblem, ShapeProblem, ShapeSharp, ShapeStar  # noqa: E402
from shape_estimator.local import altern, refine  # noqa: E402
from shape_estimator.models import load_model  # noqa: E402
from shape_estimator.resources import resolve_share_path  # noqa: E402
from shape_estimator.synth import SceneConfig, generate_scene  # noqa: E402

SHAPE_STAR_TARGETS_S = {5: 0.020, 10: 0.060, 20: 0.500}
SHAPE_SHARP_TARGETS_S = {'K=5, N=100, 70 % outliers': 0.050, 'car model': 0.100}
CAR_SDP_TIME_LIMIT_S = 1.0   # the node's certify_time_limit_s


def clocked(function, *args, **kwargs):
    wall, cpu = time.perf_counter(), time.process_time()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - wall, time.process_time() - cpu


def local_guess(problem: ShapeProblem):
    normalized = NormalizedProblem.from_problem(problem)
    coarse = altern(normalized)
    local = refine(normalized, coarse.coefficients, coarse.rotation)
    return local.rotation, normalized.to_caller_coefficients(local.coefficients)


def bench_shape_star(num_shapes: int, trials: int, clarabel: bool) -> dict:
    rng = np.random.default_rng(800 + num_shapes)
    basis = rng.normal(size=(num_shapes, 100, 3))
    problems = [ShapeProblem.create(sec71_problem(num_shapes, rng, basis=basis).keypoints, basis)
                for _ in range(trials + 1)]
    rows = {}
    for label, options in (('default (certified local candidate, SCS fallback)', {}),
                           ('SCS path (certify_candidates=False)', dict(certify_candidates=False))):
        solver = ShapeStar(basis, **options)
        solver.solve_problem(problems[0])                             # builds the solver's data
        records = [clocked(solver.solve_problem, p) for p in problems[1:]]
        rows[label] = _summarize(records)
    references = [('textbook cvxpy + SCS', 'SCS', dict(eps_abs=1e-8, eps_rel=1e-8, max_iters=100000))]
    if clarabel:
        references.append(('textbook cvxpy + Clarabel', 'CLARABEL', {}))
    for label, solver_name, options in references:
        textbook = TextbookShapeStar(num_shapes, solver=solver_name, **options)
        count = trials if solver_name == 'SCS' else 1
        times = []
        for problem in problems[1:1 + count]:
            _, wall, cpu = clocked(textbook.solve, NormalizedProblem.from_problem(problem))
            times.append((wall, cpu))
        rows[label] = {'wall_s': median([t[0] for t in times]), 'cpu_s': median([t[1] for t in times]),
                       'certified_rate': None, 'trials': count}
    return rows


def _summarize(records) -> dict:
    return {'wall_s': median([r[1] for r in records]), 'cpu_s': median([r[2] for r in records]),
            'cpu_p90_s': float(np.percentile([r[2] for r in records], 90)),
            'certified_rate': float(np.mean([r[0].certificate.certified for r in records])),
            'dual_certificate_rate': float(np.mean([r[0].certificate.solver_status.startswith('dual certificate')
                                                    for r in records])),
            'trials': len(records)}


def car_problems(trials: int):
    model = load_model(resolve_share_path('config/models/car.yaml'))
    rng = np.random.default_rng(808)
    config = SceneConfig(camera='weak', rotation='road', noise_px=1.0, outlier_rate=0.3,
                         outlier_region='bbox')
    scenes = [generate_scene(model, config, rng) for _ in range(trials + 1)]
    return model.shapes, [ShapeProblem.create(s.keypoints, model.shapes, s.weights) for s in scenes]


def bench_shape_sharp(trials: int, reference_trials: int) -> dict:
    results = {}
    rng = np.random.default_rng(809)
    synthetic = [outlier_problem(5, 0.7, rng) for _ in range(trials + 1)]
    cases = {
        'K=5, N=100, 70 % outliers': (synthetic[0][0].basis, 0.05,
                                      [ShapeProblem.create(z, p.basis) for p, z, _ in synthetic[1:]]),
    }
    car_basis, car = car_problems(trials)
    cases['car model'] = (car_basis, 5.0, car[1:])
    for label, (basis, noise_bound, problems) in cases.items():
        # The exemplar car basis makes SCS slow: bound every SDP solve as the node does.
        limits = dict(time_limit_s=CAR_SDP_TIME_LIMIT_S) if label == 'car model' else {}
        fast = ShapeSharp(basis, noise_bound=noise_bound, **limits)
        fast.solve_problem(problems[0])
        rows = {'default (local GNC, certified at the end)':
                _summarize([clocked(fast.solve_problem, p) for p in problems])}
        if label == 'car model':
            # the certificate search alone (no SDP after it), and the node's shipped configuration
            for name, options in (('sdp_fallback=False (certificate search only)', dict(sdp_fallback=False)),
                                  ('sdp_fallback=False, certify_evaluations=0 (the node)',
                                   dict(sdp_fallback=False, certify_evaluations=0))):
                variant = ShapeSharp(basis, noise_bound=noise_bound, **options, **limits)
                variant.solve_problem(problems[0])
                rows[name] = _summarize([clocked(variant.solve_problem, p) for p in problems])
        paper = ShapeSharp(basis, noise_bound=noise_bound, inner_solver='shape_star', certify_candidates=False,
                           **limits)
        rows['paper (Shape* with SCS at every iteration)'] = _summarize(
            [clocked(paper.solve_problem, p) for p in problems[:reference_trials]])
        results[label] = rows
    return results


def bench_car_shape_star(trials: int) -> dict:
    """Shape* on car views without outliers (1 px noise): no target in the issue, but the case
    that shows what the certificate search does on a nearly collinear exemplar basis."""
    model = load_model(resolve_share_path('config/models/car.yaml'))
    rng = np.random.default_rng(807)
    config = SceneConfig(camera='weak', rotation='road', noise_px=1.0)
    problems = [ShapeProblem.create(s.keypoints, model.shapes, s.weights)
                for s in (generate_scene(model, config, rng) for _ in range(trials + 1))]
    rows = {}
    for label, options in (('default (search from the trivial certificate)', dict(sdp_fallback=False)),
                           ('certify_evaluations=0 (no search)', dict(sdp_fallback=False, certify_evaluations=0)),
                           ('SCS path (certify_candidates=False, 1 s limit)',
                            dict(certify_candidates=False, time_limit_s=CAR_SDP_TIME_LIMIT_S))):
        solver = ShapeStar(model.shapes, **options)
        solver.solve_problem(problems[0])
        rows[label] = _summarize([clocked(solver.solve_problem, p) for p in problems[1:]])
    return rows


def judge(row: dict, target: float | None) -> str:
    """A target is met when the median CPU time is within it and every estimate is certified
    (the issue's targets all say "certified"); sets row['target_s'] and row['pass']."""
    row['target_s'] = target
    if target is None:
        row['pass'] = None
        return ''
    fast, certified = row['cpu_s'] <= target, row['certified_rate'] == 1.0
    row['pass'] = bool(fast and certified)
    if row['pass']:
        return 'PASS'
    reasons = ([] if fast else [f'target {target * 1000:.0f} ms']) + ([] if certified else ['not all certified'])
    return f"FAIL ({', '.join(reasons)})"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='fewer trials, no Clarabel, no K = 20 reference')
    args = parser.parse_args(argv)
    trials = 5 if args.quick else 15
    report = {'machine': machine_info(), 'quick': args.quick, 'shape_star': {}, 'shape_sharp': {}}
    table = []
    for num_shapes, target in SHAPE_STAR_TARGETS_S.items():
        rows = bench_shape_star(num_shapes, trials if num_shapes < 20 else max(3, trials // 3),
                                clarabel=num_shapes == 5 and not args.quick)
        reference = rows['textbook cvxpy + SCS']
        for label, row in rows.items():
            row['speedup_vs_textbook_scs_cpu'] = reference['cpu_s'] / row['cpu_s'] if row['cpu_s'] else None
            verdict = judge(row, target if label.startswith('default') else None)
            table.append([f'Shape* K={num_shapes}', label, f"{row['wall_s']:.3f}", f"{row['cpu_s']:.3f}",
                          '-' if row['certified_rate'] is None else f"{row['certified_rate']:.0%}",
                          f"{row['speedup_vs_textbook_scs_cpu']:.1f}x", verdict])
        report['shape_star'][num_shapes] = rows
    car = bench_car_shape_star(trials)
    reference = car['SCS path (certify_candidates=False, 1 s limit)']
    for label, row in car.items():
        row['speedup_vs_scs_path_cpu'] = reference['cpu_s'] / row['cpu_s'] if row['cpu_s'] else None
        table.append(['Shape* car, 1 px', label, f"{row['wall_s']:.3f}", f"{row['cpu_s']:.3f}",
                      f"{row['certified_rate']:.0%}", f"{row['speedup_vs_scs_path_cpu']:.1f}x", '(no target)'])
    report['shape_star']['car model, 1 px, no outliers'] = car
    sharp = bench_shape_sharp(trials, reference_trials=1 if args.quick else 2)
    for label, rows in sharp.items():
        target = SHAPE_SHARP_TARGETS_S[label]
        reference = rows['paper (Shape* with SCS at every iteration)']
        for name, row in rows.items():
            row['speedup_vs_paper_cpu'] = reference['cpu_s'] / row['cpu_s']
            verdict = judge(row, target if name.startswith('default') else None)
            table.append([f'Shape# {label}', name, f"{row['wall_s']:.3f}", f"{row['cpu_s']:.3f}",
                          f"{row['certified_rate']:.0%}", f"{row['speedup_vs_paper_cpu']:.1f}x", verdict])
    report['shape_sharp'] = sharp
    print(format_table(['problem', 'path', 'wall s', 'CPU s', 'certified', 'speed-up', 'target (CPU)'], table))
    path = write_json(RESULTS_DIR / ('camera_rate_quick.json' if args.quick else 'camera_rate.json'), report)
    print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
