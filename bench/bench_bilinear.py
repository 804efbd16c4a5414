"""Figs. 1-3 of Chandraker & Kriegman (2008) on this machine: the bilinear branch and bound
(bnb_l1, bnb_l2, affine camera) against linear regression + SVD on the Sec. 6.1 protocol.

- errors_noise (Fig. 1): reprojection, camera, coefficient and 3D errors against the noise
  level (percent of the image size), m = 20 exemplars, N = 100 points;
- errors_outliers (Fig. 2): the same against the fraction of outliers (points moved by 10 %
  of the image size), 0.5 % noise;
- time_noise / time_exemplars / time_points (Fig. 3): the time to certify epsilon = 1e-3
  (relative gap) against the noise (m = 10, N = 100), the number of exemplars (N = 100) and
  the number of points (m = 10) (the paper used N = 200 and m = 25 for the last two; those
  sizes take minutes per problem here);
- target: m = 20, N = 100, 0.5 % noise, L1 and L2: median time to a certificate (issue 7
  asks for <= 10 s).

Error runs use a per-problem time limit (the estimate is the incumbent when it is reached;
the JSON records whether each was certified). Every number is an average over ``trials``
random problems (50 in the paper). Wall-clock and process CPU times are both recorded.
Everything goes to bench/results/bilinear.json and the PNGs bench/results/bilinear_*.png.

    PYTHONPATH=. .venv/bin/python bench/bench_bilinear.py [--quick | --target-only] [--output PATH]

``--target-only`` runs only the target (about 2 minutes) and replaces that section of an
existing JSON, keeping the sweeps (the JSON then says which sections were run when).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import RESULTS_DIR, format_table, machine_info, median, write_json
from shape_estimator.bilinear.baseline import linear_regression_svd
from shape_estimator.bilinear.solver import BilinearBnB
from shape_estimator.bilinear.synthetic import sec61_errors, sec61_scene

TARGET_S = 10.0
ERRORS = ('reprojection', 'camera', 'coefficients', 'shape_3d')
METHODS = ('svd', 'l2', 'l1')


def _plan(quick: bool) -> dict:
    if quick:
        return dict(
            errors_noise=dict(m=8, n=40, values=[0.25, 1.0], trials=2, time_limit=20.0),
            errors_outliers=dict(m=8, n=40, values=[0.0, 0.2], trials=2, time_limit=20.0),
            time_noise=dict(m=5, n=40, values=[0.25, 1.0], trials=2, time_limit=60.0),
            time_exemplars=dict(n=40, values=[3, 6], trials=2, time_limit=60.0),
            time_points=dict(m=5, values=[30, 60], trials=2, time_limit=60.0),
            target=dict(m=20, n=100, noise=0.5, trials=1, time_limit=120.0),
        )
    # full run: fewer trials and values than the paper's 50 (the whole run must finish in about
    # 20 minutes on a shared 2-core machine); the JSON records the plan
    return dict(
        errors_noise=dict(m=20, n=100, values=[0.1, 0.25, 0.5, 0.75, 1.0], trials=2, time_limit=15.0),
        errors_outliers=dict(m=20, n=100, values=[0.0, 0.1, 0.2, 0.3], trials=2, time_limit=15.0),
        time_noise=dict(m=10, n=100, values=[0.1, 0.5, 1.0], trials=2, time_limit=60.0),
        time_exemplars=dict(n=100, values=[5, 10, 20], trials=2, time_limit=90.0),
        time_points=dict(m=10, values=[30, 100, 200], trials=2, time_limit=90.0),
        target=dict(m=20, n=100, noise=0.5, trials=5, time_limit=120.0),
    )


def _solve(scene, norm: str, time_limit: float) -> dict:
    solver = BilinearBnB(scene.exemplars, norm=norm, orthographic=False, epsilon=1e-3, time_limit_s=time_limit)
    wall, cpu = time.perf_counter(), time.process_time()
    estimate = solver.solve(scene.keypoints)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    fit = solver.last_fit
    search = solver.last_search
    return dict(errors=sec61_errors(scene, fit.camera, fit.offset, fit.alpha), wall_s=wall, cpu_s=cpu,
                certified=estimate.certificate.certified, relative_gap=estimate.certificate.relative_gap,
                status=estimate.certificate.solver_status, nodes=search.nodes, relaxations=search.relaxations)


def _svd(scene) -> dict:
    wall = time.perf_counter()
    fit = linear_regression_svd(scene.keypoints, scene.exemplars)
    return dict(errors=sec61_errors(scene, fit.camera, fit.offset, fit.alpha), wall_s=time.perf_counter() - wall)


def errors_sweep(name: str, spec: dict, rng: np.random.Generator, log) -> dict:
    rows = []
    for value in spec['values']:
        noise, outliers = (value, 0.0) if name == 'errors_noise' else (0.5, value)
        trials = []
        for trial in range(spec['trials']):
            scene = sec61_scene(spec['m'], spec['n'], noise, rng, outlier_fraction=outliers)
            record = {'svd': _svd(scene)}
            for norm in ('l2', 'l1'):
                record[norm] = _solve(scene, norm, spec['time_limit'])
            trials.append(record)
            log(f'  {name} {value}: trial {trial + 1}/{spec["trials"]} '
                f'l2 {record["l2"]["wall_s"]:.1f} s ({"certified" if record["l2"]["certified"] else "not certified"}), '
                f'l1 {record["l1"]["wall_s"]:.1f} s ({"certified" if record["l1"]["certified"] else "not certified"})')
        mean = {method: {error: float(np.mean([t[method]['errors'][error] for t in trials])) for error in ERRORS}
                for method in METHODS}
        certified = {norm: float(np.mean([t[norm]['certified'] for t in trials])) for norm in ('l2', 'l1')}
        rows.append(dict(value=value, mean=mean, certified_rate=certified, trials=trials))
    return dict(spec=spec, rows=rows)


def time_sweep(name: str, spec: dict, rng: np.random.Generator, log) -> dict:
    rows = []
    for value in spec['values']:
        m = value if name == 'time_exemplars' else spec['m']
        n = value if name == 'time_points' else spec['n']
        noise = value if name == 'time_noise' else 0.5
        trials = []
        for trial in range(spec['trials']):
            scene = sec61_scene(m, n, noise, rng)
            record = {norm: _solve(scene, norm, spec['time_limit']) for norm in ('l2', 'l1')}
            trials.append(record)
            log(f'  {name} {value}: trial {trial + 1}/{spec["trials"]} '
                f'l2 {record["l2"]["wall_s"]:.1f} s, l1 {record["l1"]["wall_s"]:.1f} s')
        summary = {norm: dict(median_wall_s=median([t[norm]['wall_s'] for t in trials]),
                              mean_wall_s=float(np.mean([t[norm]['wall_s'] for t in trials])),
                              median_cpu_s=median([t[norm]['cpu_s'] for t in trials]),
                              certified_rate=float(np.mean([t[norm]['certified'] for t in trials])),
                              median_nodes=median([t[norm]['nodes'] for t in trials]))
                   for norm in ('l2', 'l1')}
        rows.append(dict(value=value, m=m, n=n, noise=noise, summary=summary, trials=trials))
    return dict(spec=spec, rows=rows)


def target_run(spec: dict, rng: np.random.Generator, log) -> dict:
    load_before = os.getloadavg()
    trials = []
    for trial in range(spec['trials']):
        scene = sec61_scene(spec['m'], spec['n'], spec['noise'], rng)
        record = {norm: _solve(scene, norm, spec['time_limit']) for norm in ('l1', 'l2')}
        trials.append(record)
        log(f'  target trial {trial + 1}/{spec["trials"]}: l1 {record["l1"]["wall_s"]:.1f} s '
            f'(gap {record["l1"]["relative_gap"]:.1e}), l2 {record["l2"]["wall_s"]:.1f} s '
            f'(gap {record["l2"]["relative_gap"]:.1e})')
    result = dict(spec=spec, target_s=TARGET_S, trials=trials,
                  load_average=dict(before=list(load_before), after=list(os.getloadavg())),
                  run_at=time.strftime('%Y-%m-%d %H:%M:%S'))
    for norm in ('l1', 'l2'):
        times = [t[norm]['wall_s'] for t in trials]
        certified = [t[norm]['certified'] for t in trials]
        result[norm] = dict(median_wall_s=median(times), median_cpu_s=median([t[norm]['cpu_s'] for t in trials]),
                            certified_rate=float(np.mean(certified)),
                            passed=bool(all(certified) and median(times) <= TARGET_S))
    return result


def _plot(results: dict, directory: Path) -> list:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    styles = {'svd': ('k', ':', 'linear regression + SVD'), 'l2': ('r', '--', 'optimal L2'),
              'l1': ('b', '-', 'optimal L1')}
    written = []
    for name, label in (('errors_noise', 'noise (% of image size)'), ('errors_outliers', 'outlier fraction')):
        rows = results[name]['rows']
        figure, axes = plt.subplots(1, 4, figsize=(16, 3.6))
        x = [row['value'] for row in rows]
        for axis, error in zip(axes, ERRORS):
            for method in METHODS:
                color, line, text = styles[method]
                axis.plot(x, [row['mean'][method][error] for row in rows], color=color, linestyle=line,
                          marker='o', label=text)
            axis.set_xlabel(label)
            axis.set_title(error.replace('_', ' ') + ' error')
        axes[0].legend(fontsize=8)
        figure.tight_layout()
        path = directory / f'bilinear_{name}.png'
        figure.savefig(path, dpi=100)
        plt.close(figure)
        written.append(path)
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for axis, (name, label) in zip(axes, (('time_noise', 'noise (% of image size)'),
                                          ('time_exemplars', 'number of exemplars m'),
                                          ('time_points', 'number of points N'))):
        rows = results[name]['rows']
        x = [row['value'] for row in rows]
        for norm in ('l2', 'l1'):
            color, line, text = styles[norm]
            axis.plot(x, [row['summary'][norm]['mean_wall_s'] for row in rows], color=color, linestyle=line,
                      marker='o', label=text)
        axis.set_xlabel(label)
        axis.set_ylabel('seconds to relative gap 1e-3')
        spec = results[name]['spec']
        axis.set_title(', '.join(f'{k} = {v}' for k, v in spec.items() if k in ('m', 'n')) or name)
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    path = directory / 'bilinear_times.png'
    figure.savefig(path, dpi=100)
    plt.close(figure)
    written.append(path)
    return written


def _print_target(target: dict):
    spec = target['spec']
    for norm in ('l1', 'l2'):
        entry = target[norm]
        print(f'target m = {spec["m"]}, N = {spec["n"]}, {spec["noise"]} % noise, {norm.upper()}: median '
              f'{entry["median_wall_s"]:.1f} s wall ({entry["median_cpu_s"]:.1f} s CPU), certified '
              f'{entry["certified_rate"]:.0%} -> {"PASS" if entry["passed"] else "FAIL"} (<= {TARGET_S:g} s)')
    print(f'(2-core machine shared with other work: wall-clock times are noisy; load average '
          f'{target["load_average"]["before"][0]:.2f} before, {target["load_average"]["after"][0]:.2f} after)')


def _target_only(plan: dict, rng: np.random.Generator, log, output: Path, arguments) -> int:
    """The target alone (its problems are the first draws of the seed, as in the full run),
    written into the existing JSON in place of its target section."""
    started = time.perf_counter()
    log('target')
    target = target_run(plan['target'], rng, log)
    if output.exists():
        data = json.loads(output.read_text())
        if data.get('seed') != arguments.seed or data.get('quick') != arguments.quick:
            raise SystemExit(f'{output} was written with another seed or plan; run the full benchmark')
    else:
        data = dict(machine=machine_info(), quick=arguments.quick, seed=arguments.seed, epsilon=1e-3,
                    epsilon_kind='relative gap (upper - lower) / upper', results={}, plots=[])
    data['results']['target'] = target
    data['target_machine'] = machine_info()
    data['target_total_s'] = time.perf_counter() - started
    data['sections_note'] = (f'target re-run alone on {target["run_at"]} (--target-only); the other '
                             'sections are from the last full run (total_s)')
    write_json(output, data)
    print()
    _print_target(target)
    print(f'wrote {output} (target section)')
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='small sizes and few trials')
    parser.add_argument('--target-only', action='store_true',
                        help='run only the target (m = 20, N = 100, 0.5 %%) and replace it in the existing JSON')
    parser.add_argument('--output', default=str(RESULTS_DIR / 'bilinear.json'))
    parser.add_argument('--seed', type=int, default=2008)
    arguments = parser.parse_args(argv)
    plan = _plan(arguments.quick)
    rng = np.random.default_rng(arguments.seed)
    started = time.perf_counter()

    def log(text):
        print(f'[{time.perf_counter() - started:7.1f} s] {text}', flush=True)

    if arguments.target_only:
        return _target_only(plan, rng, log, Path(arguments.output), arguments)

    results = {}
    for name in ('target', 'errors_noise', 'errors_outliers', 'time_noise', 'time_exemplars', 'time_points'):
        log(name)
        if name == 'target':
            results[name] = target_run(plan[name], rng, log)
        elif name.startswith('errors'):
            results[name] = errors_sweep(name, plan[name], rng, log)
        else:
            results[name] = time_sweep(name, plan[name], rng, log)
    output = Path(arguments.output)

    def save(plots):
        write_json(output, dict(machine=machine_info(), quick=arguments.quick, seed=arguments.seed,
                                note=('2 trials per point in the sweeps (50 in the paper) and 5 at the target, '
                                      'to finish in about 20 minutes; the machine has 2 cores shared with other '
                                      'work, so wall-clock times are noisy (CPU times are recorded too)'),
                                epsilon=1e-3, epsilon_kind='relative gap (upper - lower) / upper',
                                results=results, plots=[str(p) for p in plots],
                                total_s=time.perf_counter() - started))

    save([])                      # the numbers survive a plotting failure
    plots = _plot(results, output.parent)
    save(plots)

    print()
    for name in ('errors_noise', 'errors_outliers'):
        header = [name.split('_')[1]] + [f'{method} {error[:5]}' for error in ERRORS[1:] for method in METHODS]
        rows = [[f'{row["value"]:g}'] + [f'{row["mean"][method][error]:.4f}' for error in ERRORS[1:] for method in METHODS]
                for row in results[name]['rows']]
        print(format_table(header, rows))
        print()
    for name in ('time_noise', 'time_exemplars', 'time_points'):
        header = [name.split('_')[1], 'L2 median s', 'L2 certified', 'L1 median s', 'L1 certified']
        rows = [[f'{row["value"]:g}', f'{row["summary"]["l2"]["median_wall_s"]:.2f}',
                 f'{row["summary"]["l2"]["certified_rate"]:.0%}', f'{row["summary"]["l1"]["median_wall_s"]:.2f}',
                 f'{row["summary"]["l1"]["certified_rate"]:.0%}'] for row in results[name]['rows']]
        print(format_table(header, rows))
        print()
    _print_target(results['target'])
    print(f'wrote {output} and {", ".join(str(p) for p in plots)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
