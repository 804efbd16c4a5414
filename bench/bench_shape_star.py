"""Table 1 of Yang & Carlone (2020) on this machine: Shape* on the Sec. 7.1 protocol.

For K = 5, 10, 15, 20 (N = 100, basis entries N(0, 1), c ~ U[0, 1], random R, t = 0,
sigma = 0.01, alpha = 0) it solves the same problems with
  - Shape* as shipped (default relaxation: the basis reduction over the two rows of R that
    weak perspective sees, 'stiefel'), one solver instance per K re-used across problems;
  - Shape* with Prop. 9 verbatim ('reduced') and Prop. 6 ('full', K = 5 and 10 only);
  - the textbook path: Prop. 9 written in cvxpy with PSD matrix variables
    (bench/textbook_shape_star.py), solved by SCS, and by Clarabel at K = 5 only.
and prints median first-solve and re-solve times, certified rate, relative gap (eq. (24),
with Shape*'s valid lower bound), eigenvalue ratio, coefficient error (l2 as in the paper,
and max abs) and rotation error, then PASS/FAIL for the issue-2 targets and the speed-up
over the textbook path. Everything goes to bench/results/shape_star.json.

A fixed basis per K is used (a category model re-used across frames), with a new shape,
pose and noise per problem. Wall-clock and CPU times are both recorded: on a shared
machine the CPU time is the better estimate of the idle-machine wall time.

    PYTHONPATH=. .venv/bin/python bench/bench_shape_star.py [--quick] [--output PATH]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from bench.common import RESULTS_DIR, format_table, machine_info, median, sec71_problem, write_json
from bench.textbook_shape_star import TextbookShapeStar
from shape_estimator import NormalizedProblem, ShapeProblem, ShapeStar
from shape_estimator.rotations import rotation_angle_deg
from shape_estimator.shape_star import moment_relaxation

# Issue 2: re-solve after the first, certified, default (reduced-basis) relaxation.
TARGETS_S = {5: 0.3, 10: 1.5, 20: 10.0}
PAPER_MOSEK_S = {5: 0.550, 10: 5.28, 20: 107.0}   # Table 1, with basis reduction

CONFIGS = {
    'stiefel': 'Shape* default (basis reduction on 2 rows of R)',
    'reduced': 'Shape* Prop. 9 (basis reduction, vec R)',
    'full': 'Shape* Prop. 6 (full basis)',
    'textbook_scs': 'textbook cvxpy + SCS (Prop. 9)',
    'textbook_clarabel': 'textbook cvxpy + Clarabel (Prop. 9)',
}


def _plan(quick: bool) -> dict:
    """(config, K) -> number of problems (the first one is the 'first solve')."""
    if quick:
        plan = {('stiefel', K): 4 for K in (5, 10)}
        plan.update({('reduced', K): 4 for K in (5, 10)})
        plan.update({('full', 5): 2, ('textbook_scs', 5): 2})
        return plan
    trials = {5: 11, 10: 11, 15: 6, 20: 4}
    plan = {}
    for K, count in trials.items():
        plan['stiefel', K] = count
        plan['reduced', K] = count
        plan['textbook_scs', K] = min(count, 6)
    plan['full', 5] = 6
    plan['full', 10] = 3
    plan['textbook_clarabel', 5] = 3
    return plan


def _errors(coefficients, rotation, problem):
    difference = np.asarray(coefficients) - problem.coefficients
    return (float(np.linalg.norm(difference)), float(np.max(np.abs(difference))),
            rotation_angle_deg(rotation, problem.rotation))


def _run_shape_star(relaxation: str, problems) -> tuple[dict, list]:
    moment_relaxation.cache_clear()             # the set-up time includes building the structure
    start = time.perf_counter()
    solver = ShapeStar(problems[0].basis, relaxation=relaxation)
    setup = time.perf_counter() - start
    records = []
    for synthetic in problems:
        wall, cpu = time.perf_counter(), time.process_time()
        estimate = solver.solve(synthetic.keypoints)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        cert = estimate.certificate
        c_l2, c_max, r_err = _errors(estimate.coefficients, estimate.rotation, synthetic)
        problem = ShapeProblem.create(synthetic.keypoints, synthetic.basis)
        box_factor = float(cert.coefficient_bound[0] / NormalizedProblem.from_problem(problem).coefficient_scale[0])
        records.append(dict(wall_s=wall, cpu_s=cpu, certified=cert.certified, gap=cert.relative_gap,
                            eig_ratio=cert.eig_ratio, rank=cert.rank, c_err_l2=c_l2, c_err_max=c_max,
                            R_err_deg=r_err, objective=estimate.objective, lower_bound=cert.lower_bound,
                            bound_active=cert.coefficient_bound_active, box_factor=box_factor,
                            status=cert.solver_status))
    return dict(setup_s=setup), records


def _run_textbook(solver_name: str, problems, box_factors) -> tuple[dict, list]:
    K = problems[0].basis.shape[0]
    options = (dict(eps_abs=1e-8, eps_rel=1e-8, max_iters=20000) if solver_name == 'SCS' else {})
    start = time.perf_counter()
    model = TextbookShapeStar(K, solver_name, **options)
    setup = time.perf_counter() - start
    records = []
    for synthetic, factor in zip(problems, box_factors):
        problem = ShapeProblem.create(synthetic.keypoints, synthetic.basis)
        normalized = NormalizedProblem.from_problem(problem, factor)   # the box Shape* ended with
        wall, cpu = time.perf_counter(), time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            result = model.solve(normalized)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        coefficients = normalized.to_caller_coefficients(result['coefficients'])
        c_l2, c_max, r_err = _errors(coefficients, result['rotation'], synthetic)
        scale = normalized.objective_scale
        rounded, reported = result['rounded_value'] * scale, result['sdp_value'] * scale
        records.append(dict(wall_s=wall, cpu_s=cpu, certified=None,
                            reported_gap=(rounded - reported) / rounded, eig_ratio=result['eig_ratio'],
                            c_err_l2=c_l2, c_err_max=c_max, R_err_deg=r_err, objective=rounded,
                            sdp_value=reported, status=result['status']))
    return dict(setup_s=setup), records


def _summary(records: list) -> dict:
    first, rest = records[0], records[1:] or records[:1]
    summary = dict(
        trials=len(records),
        first_solve_wall_s=first['wall_s'], first_solve_cpu_s=first['cpu_s'],
        resolve_median_wall_s=median(r['wall_s'] for r in rest),
        resolve_median_cpu_s=median(r['cpu_s'] for r in rest),
        resolve_max_wall_s=max(r['wall_s'] for r in rest),
        eig_ratio_median=median(r['eig_ratio'] for r in records),
        c_err_l2_mean=float(np.mean([r['c_err_l2'] for r in records])),
        c_err_max=float(max(r['c_err_max'] for r in records)),
        R_err_deg_mean=float(np.mean([r['R_err_deg'] for r in records])),
        R_err_deg_max=float(max(r['R_err_deg'] for r in records)),
    )
    if records[0]['certified'] is not None:
        summary.update(certified_rate=float(np.mean([r['certified'] for r in records])),
                       gap_median=median(r['gap'] for r in records), gap_max=float(max(r['gap'] for r in records)),
                       bound_expanded=int(sum(r['box_factor'] > 1.0 for r in records)))
    else:
        summary.update(reported_gap_median=median(r['reported_gap'] for r in records))
    return summary


def _fmt(value, kind='g'):
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return '-'
    if kind == 's':
        return f'{value:.3f}' if value < 10 else f'{value:.1f}'
    if kind == 'n':
        return str(value)
    if kind == '%':
        return f'{100 * value:.0f}%'
    return f'{value:.1e}'


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='K = 5, 10 only, 4 problems, no Clarabel')
    parser.add_argument('--output', type=Path, default=None,
                        help='JSON path (default bench/results/shape_star.json, or shape_star_quick.json)')
    parser.add_argument('--seed', type=int, default=2020)
    args = parser.parse_args(argv)
    output = args.output or RESULTS_DIR / ('shape_star_quick.json' if args.quick else 'shape_star.json')
    plan = _plan(args.quick)
    sizes = sorted({K for _, K in plan})
    load_before = os.getloadavg()
    started = time.perf_counter()

    problems = {}
    for K in sizes:
        rng = np.random.default_rng([args.seed, K])
        basis = rng.normal(size=(K, 100, 3))
        count = max(n for (_, k), n in plan.items() if k == K)
        problems[K] = [sec71_problem(K, rng, basis=basis) for _ in range(count)]

    results = {}
    for (config, K), count in sorted(plan.items(), key=lambda item: (item[0][1], list(CONFIGS).index(item[0][0]))):
        subset = problems[K][:count]
        print(f'  {CONFIGS[config]}, K = {K}: {count} problems ...', flush=True)
        if config.startswith('textbook'):
            reference = results.get(('reduced', K)) or results.get(('stiefel', K))
            factors = [r['box_factor'] for r in reference['records']][:count]
            meta, records = _run_textbook('SCS' if config == 'textbook_scs' else 'CLARABEL', subset, factors)
            lower_bounds = [r['lower_bound'] for r in reference['records']][:count]
            # Independent check: Shape*'s valid bound against the textbook's reported SDP value.
            meta['bound_minus_textbook_relative'] = [
                (lb - r['sdp_value']) / r['objective'] for lb, r in zip(lower_bounds, records)]
        else:
            meta, records = _run_shape_star(config, subset)
        results[config, K] = dict(meta, records=records, summary=_summary(records))

    # ------------------------------------------------------------------ Table 1
    header = ['Table 1 (Sec. 7.1, N = 100)'] + [f'K = {K}' for K in sizes]
    rows = []

    def metric(title, key, kind='g', configs=tuple(CONFIGS)):
        rows.append([title] + [''] * len(sizes))
        for config in configs:
            cells = [_fmt(results[config, K]['summary'].get(key), kind) if (config, K) in results else ''
                     for K in sizes]
            if any(cells):
                rows.append([f'  {CONFIGS[config]}'] + cells)

    metric('Problems solved (first + re-solves)', 'trials', 'n')
    metric('SDP time, re-solve median, wall [s]', 'resolve_median_wall_s', 's')
    metric('SDP time, re-solve median, CPU [s]', 'resolve_median_cpu_s', 's')
    metric('SDP time, first solve, wall [s]', 'first_solve_wall_s', 's')
    metric('Certified', 'certified_rate', '%', ('stiefel', 'reduced', 'full'))
    metric('Duality gap eta_2, median (valid bound)', 'gap_median', 'g', ('stiefel', 'reduced', 'full'))
    metric('Duality gap eta_2, max (valid bound)', 'gap_max', 'g', ('stiefel', 'reduced', 'full'))
    metric('Gap from the reported SDP value (not a bound)', 'reported_gap_median', 'g',
           ('textbook_scs', 'textbook_clarabel'))
    metric('Eigenvalue ratio lambda1/lambda2, median', 'eig_ratio_median')
    metric('c error (l2), mean', 'c_err_l2_mean')
    metric('c error (max abs), worst', 'c_err_max')
    metric('R error [deg], mean', 'R_err_deg_mean', 's')
    metric('R error [deg], worst', 'R_err_deg_max', 's')
    rows.append(['Paper (MOSEK, basis reduction) [s]'] + [_fmt(PAPER_MOSEK_S.get(K), 's') for K in sizes])
    print()
    print(format_table(header, rows))

    # ------------------------------------------------------------------ targets and speed-ups
    print('\nTargets (issue 2): default Shape*, re-solve after the first, certified')
    targets = []
    for K, limit in TARGETS_S.items():
        if ('stiefel', K) not in results:
            continue
        summary = results['stiefel', K]['summary']
        certified = summary['certified_rate'] == 1.0
        wall_ok = summary['resolve_median_wall_s'] <= limit
        cpu_ok = summary['resolve_median_cpu_s'] <= limit
        verdict = 'PASS' if (wall_ok and certified) else 'FAIL'
        targets.append(dict(K=K, target_s=limit, median_wall_s=summary['resolve_median_wall_s'],
                            median_cpu_s=summary['resolve_median_cpu_s'], certified_rate=summary['certified_rate'],
                            passed_wall=bool(wall_ok and certified), passed_cpu=bool(cpu_ok and certified)))
        note = '' if verdict == 'PASS' or not (cpu_ok and certified) else ' (CPU time passes: machine loaded)'
        print(f'  K = {K:2d}: median {summary["resolve_median_wall_s"]:.3f} s wall, '
              f'{summary["resolve_median_cpu_s"]:.3f} s CPU <= {limit} s, certified '
              f'{100 * summary["certified_rate"]:.0f}%: {verdict}{note}')
        reduced = results.get(('reduced', K))
        if reduced:
            s = reduced['summary']
            ok = s['certified_rate'] == 1 and s['resolve_median_wall_s'] <= limit
            cpu_note = '' if ok or s['resolve_median_cpu_s'] > limit else ' (CPU time passes: machine loaded)'
            print(f'          Prop. 9 verbatim: {s["resolve_median_wall_s"]:.3f} s wall, '
                  f'{s["resolve_median_cpu_s"]:.3f} s CPU, certified {100 * s["certified_rate"]:.0f}%: '
                  f'{"PASS" if ok else "FAIL"}{cpu_note}')

    print('\nSpeed-up over the textbook path (re-solve median CPU time, same problems)')
    speedups = {}
    for K in sizes:
        for textbook in ('textbook_scs', 'textbook_clarabel'):
            if (textbook, K) not in results:
                continue
            base = results[textbook, K]['summary']['resolve_median_cpu_s']
            for config in ('stiefel', 'reduced'):
                if (config, K) in results:
                    ratio = base / results[config, K]['summary']['resolve_median_cpu_s']
                    speedups[f'{config}_vs_{textbook}_K{K}'] = ratio
                    print(f'  K = {K:2d}: {CONFIGS[config]} vs {CONFIGS[textbook]}: {ratio:.1f}x')
            differences = results[textbook, K]['bound_minus_textbook_relative']
            print(f'          valid bound - textbook SDP value, relative to the objective: '
                  f'min {min(differences):+.1e}, max {max(differences):+.1e}')

    load_after = os.getloadavg()
    print(f'\nload average before/after: {load_before[0]:.1f} / {load_after[0]:.1f} on {os.cpu_count()} CPUs; '
          f'total {time.perf_counter() - started:.0f} s')
    document = dict(
        description='Table 1 of Yang & Carlone (2020), Sec. 7.1 protocol, on this machine',
        protocol=dict(N=100, basis='N(0,1)', coefficients='U[0,1]', rotation='uniform', translation=[0, 0],
                      noise_sigma=0.01, alpha=0.0, seed=args.seed, fixed_basis_per_K=True),
        quick=args.quick, machine=machine_info(), load_average_before=load_before, load_average_after=load_after,
        configs=CONFIGS, targets=targets, speedups=speedups, paper_mosek_s=PAPER_MOSEK_S,
        results={f'{config}_K{K}': value for (config, K), value in results.items()},
    )
    print(f'wrote {write_json(output, document)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
