"""Write the measured tables of the documentation from bench/results/*.json.

Every Markdown file under docs/ (and README.md) may hold blocks

    <!-- table: NAME -->
    ...
    <!-- end table -->

whose content this script replaces with the table NAME rendered from the benchmark results
(RENDERERS below). ``--check`` changes nothing and exits 1 when a committed table differs
from what the results give (the test suite runs it), so a table is never copied by hand.

    PYTHONPATH=. .venv/bin/python bench/docs_tables.py [--check]
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import re
import sys
from pathlib import Path

from bench.bench_vs_pnp import TARGET_LABELS

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / 'bench' / 'results'
BLOCK = re.compile(r'(<!-- table: (?P<name>[a-z_]+) -->\n)(?P<body>.*?)(<!-- end table -->)', re.DOTALL)
SETTING_NAMES = {'image': 'outliers in the image', 'bbox': 'outliers in the car\'s box',
                 'demo': "the demo's scene", 'weak': 'weak perspective'}


def _load(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def _results(name: str) -> dict | None:
    """The JSON of a benchmark, or None when it has not been run (its table then says so)."""
    path = RESULTS / name
    return json.loads(path.read_text()) if path.exists() else None


def _number(value, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '-'
    return f'{value:.{digits}f}'


def _percent(value) -> str:
    return '-' if value is None else f'{100 * value:.0f} %'


def _measured(benchmark: str):
    """A renderer of ``bench/results/BENCHMARK.json``: called with that JSON, it returns the lines of
    its table; when the benchmark has not been run, the table says so."""
    def decorate(render):
        @functools.wraps(render)
        def table() -> str:
            data = _results(f'{benchmark}.json')
            if data is None:
                return f'Not measured yet: `bench/bench_{benchmark}.py` writes `bench/results/{benchmark}.json`.\n'
            return '\n'.join(render(data)) + '\n'
        return table
    return decorate


def _provenance(data: dict) -> str:
    """Where and when a run was made, from what its JSON records."""
    machine = data.get('machine') or {}
    parts = [f"{machine.get('cpus', '?')} cores, {machine.get('machine', '?')}, Python {machine.get('python', '?')}, "
             f"numpy {machine.get('numpy', '?')}"]
    if data.get('date_utc'):
        parts.append(data['date_utc'][:10])
    source = data.get('source') or {}
    if source.get('commit'):
        parts.append(f"commit {source['commit'][:7]}" + (' with uncommitted changes' if source.get('uncommitted') else ''))
    return 'Run on ' + ', '.join(parts) + '.'


def _seconds(value) -> str:
    """Seconds with three significant digits (ms below 0.1 s stay readable as 0.0xx)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '-'
    return f'{value:.3g}'


def _gap(value) -> str:
    return '-' if value is None else f'{value:.1e}'


def _verdict(passed) -> str:
    return '-' if passed is None else ('pass' if passed else 'FAIL')


def _span(values, fmt, unit: str = '') -> str:
    """'a-b' (and the unit) over finite values (one value: 'a'); '-' when there is none."""
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return '-'
    low, high = fmt(min(values)), fmt(max(values))
    return (low if low == high else f'{low}-{high}') + unit


def _position_percent(value) -> str:
    return '-' if value is None or not math.isfinite(value) else f'{100 * value:.1f} %'


def _fused_pose_cell(fused_pose) -> str:
    """The pose at the fused shape's position error (that of the same frames' own poses)."""
    if not fused_pose or not fused_pose.get('frames'):
        return '-'
    return (f"{_position_percent(fused_pose['position_median_fraction'])} "
            f"({_position_percent(fused_pose['own_position_median_fraction'])})")


def _percent_span(values) -> str:
    return _span(values, lambda v: f'{100 * v:.0f}', ' %')


def _times(ratio: float) -> str:
    return f'{ratio:.0f}x' if ratio >= 10 else f'{ratio:.2g}x'


def _table(header: list, rows: list) -> list:
    return ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)] + \
        ['| ' + ' | '.join(str(cell) for cell in row) + ' |' for row in rows]


# ---------------------------------------------------------------------------- camera rate
SPEEDUP_REFERENCES = {'speedup_vs_textbook_scs_cpu': 'textbook cvxpy + SCS',
                      'speedup_vs_scs_path_cpu': 'SCS path', 'speedup_vs_paper_cpu': "the paper's Shape#"}


def _camera_rate_problem(family: str, key: str) -> str:
    if family == 'shape_star' and key.isdigit():
        return f'Shape\\* K = {key}, Sec. 7.1, N = 100'
    return ('Shape\\* ' if family == 'shape_star' else 'Shape# ') + key


@_measured('camera_rate')
def camera_rate_table(data: dict) -> list:
    """Each fast path against its slow reference, measured in the same run (camera_rate.json)."""
    rows = []
    for family in ('shape_star', 'shape_sharp'):
        for key, configurations in data.get(family, {}).items():
            for name, row in configurations.items():
                speedup = next(((row[k], label) for k, label in SPEEDUP_REFERENCES.items() if k in row), None)
                speedup = ('reference' if speedup and abs(speedup[0] - 1.0) < 1e-12 else
                           f'{_times(speedup[0])} vs {speedup[1]}' if speedup else '-')
                target = row.get('target_s')
                rows.append([_camera_rate_problem(family, key), name, _seconds(row.get('cpu_s')),
                             _seconds(row.get('cpu_p90_s')), _seconds(row.get('wall_s')),
                             _percent(row.get('certified_rate')), row.get('trials', '-'), speedup,
                             '-' if target is None else f'{target:g} s', _verdict(row.get('pass'))])
    lines = [_provenance(data) + ' Medians per problem, in seconds, certificate included; "certified": share of '
             'the trials whose estimate is certified.', '']
    lines += _table(['problem', 'configuration', 'CPU median', 'CPU p90', 'wall median', 'certified', 'trials',
                     'speed-up (CPU)', 'target', ''], rows)
    return lines


# ---------------------------------------------------------------------------- Table 1
@_measured('shape_star')
def shape_star_table(data: dict) -> list:
    """Table 1 of Yang & Carlone on this machine (shape_star.json)."""
    results, configs = data['results'], data['configs']
    sizes = sorted({int(key.rsplit('_K', 1)[1]) for key in results})

    def row(label, config, cell):
        values = []
        for size in sizes:
            entry = results.get(f'{config}_K{size}')
            values.append(cell(entry['summary']) if entry else '–')
        return [label] + values

    def timing(summary):
        return f"{_seconds(summary['resolve_median_wall_s'])} / {_seconds(summary['resolve_median_cpu_s'])}"

    rows = [row(f're-solve median, wall / CPU [s], {label}', config, timing) for config, label in configs.items()]
    mosek = data.get('paper_mosek_s', {})
    rows.append(["paper, MOSEK, basis reduction [s]"] + [_seconds(mosek.get(str(size))) if str(size) in mosek
                                                         else '–' for size in sizes])
    certifying = [config for config in configs if not config.startswith('textbook')]
    for config in certifying:
        rows.append(row(f'certified, {configs[config]}', config, lambda s: _percent(s['certified_rate'])))
    for config in certifying:
        rows.append(row(f'gap η₂, median / max, {configs[config]}', config,
                        lambda s: f"{_gap(s['gap_median'])} / {_gap(s['gap_max'])}"))
    for config in configs:
        rows.append(row(f'eigenvalue ratio λ₁/λ₂, median, {configs[config]}', config,
                        lambda s: _gap(s.get('eig_ratio_median')) if s.get('eig_ratio_median') else '∞ (rank 1)'
                        if not config.startswith('textbook') else '-'))
    default = certifying[0]
    rows.append(row('c error (ℓ2), mean', default, lambda s: _gap(s['c_err_l2_mean'])))
    rows.append(row('c error (max abs), worst', default, lambda s: _gap(s['c_err_max'])))
    rows.append(row('R error [deg], mean / worst', default,
                    lambda s: f"{s['R_err_deg_mean']:.3f} / {s['R_err_deg_max']:.3f}"))
    protocol = data.get('protocol', {})
    lines = [f"{_provenance(data)} Sec. 7.1 protocol: N = {protocol.get('N')}, basis {protocol.get('basis')}, "
             f"c ~ {protocol.get('coefficients')}, {protocol.get('rotation')} R, σ = {protocol.get('noise_sigma')}, "
             f"α = {protocol.get('alpha')}, seed {protocol.get('seed')}; one basis per K, a new shape, pose and noise "
             'per problem. Re-solve: every problem after the first with the same solver. The gaps use the valid '
             'lower bound; the paper reports MOSEK\'s values. A certified candidate has a rank-one moment matrix '
             '(infinite ratio).', '']
    lines += _table(['', *(f'K = {size}' for size in sizes)], rows)
    targets = data.get('targets', [])
    if targets:
        lines += ['', 'Targets (the default relaxation, re-solve median, certified): ' + '; '.join(
            f"K = {t['K']} <= {t['target_s']:g} s: {_verdict(t.get('passed_wall'))} ({_seconds(t['median_wall_s'])} s)"
            for t in targets) + '.']
    speedups = data.get('speedups', {})
    scs = [(key.rsplit('_K', 1)[1], value) for key, value in speedups.items()
           if key.startswith('stiefel_vs_textbook_scs')]
    if scs:
        text = ', '.join(f'{_times(value)} (K = {size})' for size, value in scs)
        clarabel = speedups.get('stiefel_vs_textbook_clarabel_K5')
        lines += ['', f'Speed-up of the default Shape\\* over the textbook path (re-solve CPU time, the same problems): '
                      f'{text} against cvxpy + SCS' + (f', {_times(clarabel)} against cvxpy + Clarabel at K = 5'
                                                      if clarabel else '') + '; Shape\\*\'s times include its '
                      'certificate and polish, which the textbook path does not do.']
    differences = [abs(v) for key, entry in results.items() if key.startswith('textbook')
                   for v in entry.get('bound_minus_textbook_relative', [])]
    if differences:
        lines += ['', f'The textbook\'s reported SDP values differ from Shape\\*\'s valid bounds by up to '
                      f'{max(differences):.1e} relative, in both directions: a reported value is not a bound.']
    return lines


# ---------------------------------------------------------------------------- Fig. 2
@_measured('shape_sharp')
def shape_sharp_table(data: dict) -> list:
    """Fig. 2 of Yang & Carlone in numbers: Shape# against the local baselines (shape_sharp.json)."""
    config = data['config']
    rows = []
    for size, cells in data['cells'].items():
        for rate, cell in cells.items():
            summary = cell['summary']
            sharp, robust, altern = summary['shape_sharp'], summary['robust_altern'], summary['altern']

            def three(key, fmt):
                return ' / '.join(fmt(s[key]) for s in (sharp, robust, altern))
            rows.append([size, _percent(float(rate)), three('rotation_error_deg', lambda v: f'{v:.2g}'),
                         three('shape_error', lambda v: f'{v:.2g}'), three('time_s', _seconds),
                         _percent(sharp['certified_rate']), _percent(sharp['success_rate'])])
    lines = [f"{_provenance(data)} Sec. 7.1 problems (N = {config['num_keypoints']}, σ = {config['noise_sigma']}), "
             f"outliers {config['outliers']}, noise bound {config['noise_bound']}, {config['trials']} trials per cell "
             f"(seed {config['seed']}). Medians; \"ok\": rotation error <= 1° and shape error <= 0.05. S#: Shape#, "
             'RA: RobustAltern.', '']
    lines += _table(['K', 'outliers', 'rotation error [°] S# / RA / Altern', 'shape error S# / RA / Altern',
                     'time [s] S# / RA / Altern', 'S# certified', 'S# ok'], rows)
    targets = data.get('targets', {})
    if targets:
        lines += ['', 'Targets, Shape# with its certificate at 70 % outliers: ' + '; '.join(
            f"{name}: median {_seconds(t['median_time_s'])} s (CPU {_seconds(t['median_cpu_s'])} s), target <= "
            f"{t['target_s']:g} s: {_verdict(t['passed'])}; certified {_percent(t['certified_rate'])}, certified but "
            f"wrong {t['certified_but_wrong']}" for name, t in targets.items()) + '.']
    if 'certified_rate' in data:
        lines += ['', f"Over all Shape# solves of the run {_percent(data['certified_rate'])} are certified."]
    return lines


# ---------------------------------------------------------------------------- bilinear
BILINEAR_TIME_SWEEPS = {'time_noise': ('noise [% of the image]', 'm = {m}, N = {n}'),
                        'time_exemplars': ('exemplars m', 'N = {n}'),
                        'time_points': ('points N', 'm = {m}')}
BILINEAR_ERROR_SWEEPS = {'errors_noise': 'noise [% of the image]', 'errors_outliers': 'outliers'}


@_measured('bilinear')
def bilinear_target_table(data: dict) -> list:
    """The branch and bound's target problem: m = 20, N = 100 (bilinear.json)."""
    target = data['results']['target']
    spec = target['spec']
    rows = []
    for norm in ('l1', 'l2'):
        summary = target[norm]
        times = [trial[norm]['wall_s'] for trial in target['trials']]
        rows.append([norm.upper(), _seconds(summary['median_wall_s']), _seconds(summary['median_cpu_s']),
                     f"{_seconds(min(times))}-{_seconds(max(times))}", _percent(summary['certified_rate']),
                     f"<= {target['target_s']:g} s: {_verdict(summary['passed'])}"])
    lines = [f"{_provenance(data)} Sec. 6.1 problems, affine camera, m = {spec['m']}, N = {spec['n']}, "
             f"{spec['noise']} % noise, ε = {data['epsilon']:g} (relative gap), {spec['trials']} problems, "
             f"run {target.get('run_at', '?')} (load average before "
             f"{target.get('load_average', {}).get('before', ['?'])[0]:.2g}). Seconds.", '']
    lines += _table(['', 'median wall', 'median CPU', 'wall, all problems', 'certified', 'target'], rows)
    return lines


@_measured('bilinear')
def bilinear_sweeps_table(data: dict) -> list:
    """Figs. 1-3 of Chandraker & Kriegman in numbers (bilinear.json)."""
    results = data['results']
    lines = [f"{_provenance(data)} {data.get('note', '')}".rstrip() + '.', '',
             'Time to certify (median wall seconds; certified share):', '']
    rows = []
    for sweep, (label, fixed) in BILINEAR_TIME_SWEEPS.items():
        if sweep not in results:
            continue
        spec = results[sweep]['spec']
        for entry in results[sweep]['rows']:
            summary = entry['summary']
            rows.append([f"{label}, {fixed.format(**spec)}", entry['value'],
                         f"{_seconds(summary['l1']['median_wall_s'])} ({_percent(summary['l1']['certified_rate'])})",
                         f"{_seconds(summary['l2']['median_wall_s'])} ({_percent(summary['l2']['certified_rate'])})"])
    lines += _table(['sweep', 'value', 'L1', 'L2'], rows)
    lines += ['', 'Errors (means over the trials; each solve stopped at its time limit, when it is reached the '
                  'estimate is the uncertified incumbent; certified share of L2 / L1):', '']
    rows = []
    for sweep, label in BILINEAR_ERROR_SWEEPS.items():
        if sweep not in results:
            continue
        spec = results[sweep]['spec']
        for entry in results[sweep]['rows']:
            mean = entry['mean']
            cells = [' / '.join(f"{mean[method][error]:.2g}" for method in ('svd', 'l2', 'l1'))
                     for error in ('reprojection', 'camera', 'coefficients', 'shape_3d')]
            certified = entry['certified_rate']
            rows.append([f"{label}, m = {spec['m']}, N = {spec['n']}, {spec['time_limit']:g} s limit", entry['value'],
                         *cells, f"{_percent(certified['l2'])} / {_percent(certified['l1'])}"])
    lines += _table(['sweep', 'value', 'reprojection SVD / L2 / L1', 'camera', 'coefficients', '3D',
                     'certified L2 / L1'], rows)
    return lines


# ---------------------------------------------------------------------------- node
@_measured('node_rate')
def node_rate_table(data: dict) -> list:
    """The running node fed at 20 and 30 Hz (node_rate.json)."""
    node, targets = data['node'], data['targets']
    rows = []
    for run in data['runs'].values():
        checks = run.get('checks', {})
        rows.append([f"{run['rate_hz']:g} Hz", f"{run['output_fps']:.1f}", _percent(run['answered_fraction']),
                     _seconds(run['latency_s']['p50']), _seconds(run['latency_s']['p99']),
                     f"{run['solve_ms']['p50']:.0f}", f"{run['node_cpu_s_per_answered_frame']:.3f}",
                     _percent(run['certified_fraction']),
                     ', '.join(f'{name} {_verdict(value)}' for name, value in checks.items())])
    overrides = ', '.join(f'{key}: {value}' for key, value in node.get('overrides', {}).items()
                          if key != 'model_files')
    lines = [f"{_provenance(data)} The node on config/params.yaml (solver {node['solver']}, certify_evaluations "
             f"{node['certify_evaluations']}, sdp_fallback {str(node['sdp_fallback']).lower()}, noise_bound "
             f"{node['noise_bound']:g}, queue_depth {node['queue_depth']}) with {overrides}; one car per frame "
             f"({data['scene']['noise_px']:g} px noise, {data['scene']['outlier_rate']:.0%} outliers in the "
             f"{data['scene']['outlier_region']}), {next(iter(data['runs'].values()))['duration_s']:g} s per rate. "
             f"Targets at {targets['judged_at_rate_hz']:g} Hz: >= {targets['fps']:g} frames/s, "
             f">= {targets['answered_fraction']:.0%} answered, p99 latency <= {targets['p99_latency_s']:g} s, "
             'a certificate status on every output.', '']
    lines += _table(['input', 'frames/s answered', 'answered', 'latency p50 [s]', 'p99 [s]', 'solve p50 [ms]',
                     'CPU-s per frame', 'certified', 'checks'], rows)
    return lines


# ---------------------------------------------------------------------------- certificate search
SEARCH_LABELS = {'lbfgs': 'L-BFGS (shipped)',
                 'lbfgs, own-projection start': "L-BFGS from the Gram matrix of the candidate's own projection",
                 'douglas_rachford': 'Douglas-Rachford (affine set / face cones)',
                 'gauss_newton_cg': 'semismooth Gauss-Newton, {cg} CG steps'}


@_measured('certificate_search')
def certificate_search_table(data: dict) -> list:
    """Other searches for the car's dual certificate against the shipped one (certificate_search.json)."""
    problems = list(data['results'])
    methods = list(data['results'][problems[0]])
    rows = []
    for method in methods:
        row = [SEARCH_LABELS.get(method, method).format(cg=data.get('cg_iterations', '?'))]
        for problem in problems:
            entry = data['results'][problem][method]
            row += [f"{entry['certified']}/{entry['problems']}",
                    f"{entry['median_spectra']:g}, {_seconds(entry['median_seconds'])} s"]
        rows.append(row)
    header = ['search']
    for problem in problems:
        header += [f'{problem}: certified', 'median spectra, time']
    lines = [f"{_provenance(data)} Same faces, same start, same stop rule, {data['budget_spectra']} spectra at most; "
             'each search judged by the valid lower bound of its last point (relative gap <= 1e-3).', '']
    lines += _table(header, rows)
    return lines


# ---------------------------------------------------------------------------- streams
@_measured('streams')
def streams_table(data: dict) -> list:
    """Car streams through the pipeline and the tracker (streams.json)."""
    rows = []
    for setting, by_rate in data.get('results', {}).items():
        for rate, row in by_rate.items():
            shape, identity = row.get('shape', {}), row.get('identity', {})
            rows.append([setting, _percent(float(rate)), f"{row.get('detections', '-')} ({row.get('errors', '-')})",
                         f"{row['solve_ms']['median']:.1f} / {row['solve_ms']['p99']:.1f}",
                         _percent(row.get('frames_within_period')),
                         f"{row.get('catastrophic', '-')} ({row.get('catastrophic_flagged', '-')} flagged)",
                         _number(row.get('rotation_median_deg')),
                         _position_percent(row.get('position_median_fraction')),
                         _fused_pose_cell(row.get('fused_pose')),
                         (f"{identity.get('non_overlapping', '-')} / {identity.get('all', '-')}"
                          if identity.get('tracked', True) else '-'),
                         _number(shape.get('single_median_m'), 3),
                         f"{_number(shape.get('fused_1s_over_single'))} / {_number(shape.get('fused_5s_over_single'))}"])
    lines = [f"{_provenance(data)} {data.get('streams_per_rate', '?')} streams of {data.get('duration_s', '?')} s per "
             f"setting and outlier rate (seed {data.get('seed', '?')}), in one process. Solve time per detection; "
             '"in period": frames processed within the frame period; failures: rotation error > 30°; identity '
             'switches over the cars that never overlap another / all cars; position error: |p - p*| / |p*|, median '
             '(no estimate: the worst); at the fused shape: the same for the pose re-fitted at the track\'s fused '
             'shape (fused_pose), over the frames that have one (in brackets: those frames\' own); shape error in metres, single frames (median), and the fused shape 1 s and '
             '5 s after a car first appears over it. "(no hint)": without the track\'s prediction as a start; '
             '"(solvePnPRansac)": each detection on its own through solvePnPRansac + solvePnPRefineLM on the mean '
             'car (the peer of bench_vs_pnp: no tracks, the mean shape).', '']
    lines += _table(['setting', 'outliers', 'detections (no estimate)', 'solve ms median / p99', 'in period', 'failures',
                     'rotation median [°]', 'position error', 'at the fused shape', 'identity switches',
                     'shape error single', 'fused 1 s / 5 s ÷ single'], rows)
    return lines


@_measured('streams_node')
def streams_node_table(data: dict) -> list:
    """Car streams played into the node at their real rate (streams_node.json)."""
    rows = []
    for setting, by_rate in data.get('results', {}).items():
        for rate, row in by_rate.items():
            node, cert, shape = row['node'], row['certification'], row.get('shape', {})
            rows.append([setting, _percent(float(rate)), str(node['frames_sent']),
                         _percent(node['answered_fraction']),
                         f"{_number(node['latency_ms']['p50'], 0)} / {_number(node['latency_ms']['p99'], 0)}",
                         _percent(cert['certified_share']),
                         f"{_percent(cert['min_car_share'])} / {_percent(cert['median_car_share'])}",
                         f"{_number(cert['median_max_gap_s'])} / {_number(cert['max_gap_s'])}",
                         f"{row.get('catastrophic', '-')}",
                         _position_percent(row.get('position_median_fraction')),
                         _fused_pose_cell(row.get('fused_pose')),
                         f"{row['identity'].get('non_overlapping', '-')} / {row['identity'].get('all', '-')}",
                         f"{_number(shape.get('fused_1s_over_own_single_per_car'))} / "
                         f"{_number(shape.get('fused_5s_over_own_single_per_car'))}"])
    overrides = data.get('node', {}).get('overrides', {})
    lines = [f"{_provenance(data)} {data.get('streams_per_rate', '?')} streams of {data.get('duration_s', '?')} s per "
             f"setting and outlier rate (seed {data.get('seed', '?')}), published into the node (config/params.yaml, "
             f"background_certify_evaluations {overrides.get('background_certify_evaluations', '?')}) at their real "
             'rate. Latency: the estimate\'s arrival after its frame was sent, ms; certified: detections whose '
             'estimate or background certificate is certified; per car: the share of its detections certified (the '
             'lowest / the median car) and the longest time without a certificate in its life, s (median / largest); '
             'failures: rotation error > 30°; position error: |p - p*| / |p*|, median, of the pose and of the pose at '
             'the track\'s fused shape (fused_pose; in brackets: the same frames\' own pose); identity switches of the '
             'cars that never overlap another / all; fused shape error ÷ the same car\'s single-frame median up to then, 1 s / 5 s after it appears (median over '
             'cars).', '']
    lines += _table(['setting', 'outliers', 'frames', 'answered', 'latency p50 / p99', 'certified', 'per car',
                     'uncertified for [s]', 'failures', 'position error', 'at the fused shape', 'identity switches',
                     'fused ÷ single 1 s / 5 s'], rows)
    return lines


# ---------------------------------------------------------------------------- against solvePnPRansac
@_measured('vs_pnp')
def vs_pnp_table(data: dict) -> list:
    """Per setting and outlier rate: the shipped pipeline against solvePnPRansac on the mean car."""
    lines = [f"{data['views_per_rate']} views per outlier rate, seed {data['seed']}, "
             f"{data['date_utc'][:10]}, commit {data['source']['commit'][:7]}. Rotation error in degrees, "
             'position error in metres (weak perspective: pixels of the image of the model origin), '
             'shape error in metres; "fail": rotation error above 30 degrees; "WARN": published as suspect.',
             '',
             '| setting | outliers | rotation median / p90 | peer | position median | peer | shape median | '
             'mean shape | fail | peer fail | WARN | ms median | peer ms |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for setting, result in data['results'].items():
        for rate, row in result['by_rate'].items():
            ours, peer = row['methods']['pipeline'], row['methods']['pnp_mean']
            warn = ours['levels']['warn'] + ours['levels']['error']
            lines.append(
                f"| {SETTING_NAMES.get(setting, setting)} | {float(rate):.0%} | "
                f"{_number(ours['rotation_deg']['median'])} / {_number(ours['rotation_deg']['p90'], 1)} | "
                f"{_number(peer['rotation_deg']['median'])} / {_number(peer['rotation_deg']['p90'], 1)} | "
                f"{_number(ours['position']['median'])} | {_number(peer['position']['median'])} | "
                f"{_number(ours['shape_error_median'], 3)} | {_number(row['mean_shape_error_median'], 3)} | "
                f"{_percent(ours['catastrophic_rate'])} | {_percent(peer['catastrophic_rate'])} | "
                f"{warn} of {ours['views']} | {_number(ours['time_ms']['median'], 1)} | "
                f"{_number(peer['time_ms']['median'], 1)} |")
    split = data['status_split_all_settings']
    lines += ['', f"Published status over all settings: WARN on {_percent(split['flagged_share_of_catastrophic'])} "
                  f"of the {split['catastrophic']} failures and on {_percent(split['flagged_share_of_good'])} of the "
                  f"{split['good']} good estimates."]
    return lines


@_measured('vs_pnp')
def vs_pnp_targets(data: dict) -> list:
    """The targets of the comparison, setting by setting, PASS or FAIL as measured."""
    lines = ['| target | ' + ' | '.join(SETTING_NAMES.get(s, s) for s in data['results']) + ' |',
             '|---|' + '---|' * len(data['results'])]
    names = list(next(iter(data['results'].values()))['targets'])
    for name in names:
        cells = []
        for result in data['results'].values():
            verdict = result['targets'][name]
            cells.append('-' if verdict['pass'] is None else ('pass' if verdict['pass'] else
                                                              f"FAIL ({verdict['detail']})"))
        lines.append(f"| {TARGET_LABELS.get(name, name)} | " + ' | '.join(cells) + ' |')
    return lines


# ---------------------------------------------------------------------------- README status
def status_table() -> str:
    """What is measured today, one line per claim, for the README (from every results file)."""
    rows = []
    rate = _results('camera_rate.json')
    if rate:
        star = rate.get('shape_star', {})
        sizes = [key for key in star if key.isdigit()]
        default = [next(iter(star[key].values())) for key in sizes]
        textbook = [star[key].get('textbook cvxpy + SCS', {}) for key in sizes]
        rows.append([f"Shape\\*, Sec. 7.1 problems, K = {' / '.join(sizes)}",
                     f"certified {' / '.join(_percent(d['certified_rate']) for d in default)}, "
                     f"{' / '.join(_seconds(d['cpu_s']) for d in default)} s CPU",
                     f"textbook cvxpy + SCS: {' / '.join(_seconds(t.get('cpu_s')) for t in textbook)} s "
                     f"({' / '.join(_times(d['speedup_vs_textbook_scs_cpu']) for d in default)} faster)",
                     '`bench_camera_rate.py`'])
    sharp = _results('shape_sharp.json')
    if sharp:
        size = next(iter(sharp['cells']))
        worst = list(sharp['cells'][size])[-1]
        summary = sharp['cells'][size][worst]['summary']
        rows.append([f"Shape#, K = {size}, N = {sharp['config']['num_keypoints']}, {_percent(float(worst))} outliers",
                     f"rotation error {summary['shape_sharp']['rotation_error_deg']:.2g}° (median), "
                     f"{_percent(summary['shape_sharp']['success_rate'])} within 1°, certified "
                     f"{_percent(summary['shape_sharp']['certified_rate'])}",
                     f"RobustAltern {summary['robust_altern']['rotation_error_deg']:.2g}°, Altern "
                     f"{summary['altern']['rotation_error_deg']:.2g}°", '`bench_shape_sharp.py`'])
    if rate:
        for key, configurations in rate.get('shape_sharp', {}).items():
            if key.startswith('K='):
                ours, paper = list(configurations.values())[0], list(configurations.values())[-1]
                rows.append([f'Shape# time, {key}', f"{_seconds(ours['cpu_s'])} s CPU, certified "
                                                    f"{_percent(ours['certified_rate'])}",
                             f"the paper's Shape# (SCS every iteration): {_seconds(paper['cpu_s'])} s "
                             f"({_times(ours['speedup_vs_paper_cpu'])} faster)", '`bench_camera_rate.py`'])
    pnp = _results('vs_pnp.json')
    if pnp:
        def methods(method, low, high):
            return [row['methods'][method] | {'mean': row['mean_shape_error_median']}
                    for result in pnp['results'].values() for r, row in result['by_rate'].items()
                    if low <= float(r) <= high]
        ours, peer = methods('pipeline', 0, 0.5), methods('pnp_mean', 0, 0.5)
        ours_hard, peer_hard = methods('pipeline', 0.6, 1), methods('pnp_mean', 0.6, 1)
        views = f"{len(pnp['results'])} settings, {pnp['views_per_rate']} views per outlier rate"
        focal = next(iter(pnp['settings'].values())).get('fx')
        camera = f'a {focal:g} px camera' if focal else 'a camera'
        rows.append([f'Car views through {camera} ({views}), 0-50 % outliers: rotation error, medians',
                     _span([m['rotation_deg']['median'] for m in ours], lambda v: f'{v:.1f}', '°'),
                     'solvePnPRansac on the mean car: '
                     + _span([m['rotation_deg']['median'] for m in peer], lambda v: f'{v:.1f}', '°'),
                     '`bench_vs_pnp.py`'])
        rows.append(['the same views: failures (rotation error > 30°) at 0-50 % / 60-70 % outliers',
                     f"{_percent_span([m['catastrophic_rate'] for m in ours])} / "
                     f"{_percent_span([m['catastrophic_rate'] for m in ours_hard])}",
                     f"solvePnPRansac: {_percent_span([m['catastrophic_rate'] for m in peer])} / "
                     f"{_percent_span([m['catastrophic_rate'] for m in peer_hard])}", '`bench_vs_pnp.py`'])
        rows.append(['the same views, 0-50 %: shape error, medians',
                     _span([m['shape_error_median'] for m in ours], lambda v: f'{v:.3f}', ' m'),
                     'the mean car: ' + _span([m['mean'] for m in ours], lambda v: f'{v:.3f}', ' m'),
                     '`bench_vs_pnp.py`'])
        rows.append(['the same views, 0-50 %: time per car, medians',
                     _span([m['time_ms']['median'] for m in ours], lambda v: f'{v:.0f}', ' ms'),
                     'solvePnPRansac: ' + _span([m['time_ms']['median'] for m in peer], lambda v: f'{v:.1f}', ' ms'),
                     '`bench_vs_pnp.py`'])
    node = _results('node_rate.json')
    node_run = (node['runs'].get('20_hz') or next(iter(node['runs'].values()))) if node else None
    if node_run:
        rows.append([f"The node (config/params.yaml), one car per frame at {node_run['rate_hz']:g} Hz",
                     f"{node_run['output_fps']:.1f} frames/s answered, latency p50 "
                     f"{_seconds(node_run['latency_s']['p50'])} s, p99 {_seconds(node_run['latency_s']['p99'])} s",
                     f"targets: {node['targets']['fps']:g} frames/s, p99 {_seconds(node['targets']['p99_latency_s'])} s",
                     '`bench_node_rate.py`'])
    streams = _results('streams_node.json')
    if streams:
        runs = [(setting, float(rate), row) for setting, by_rate in streams['results'].items()
                for rate, row in by_rate.items()]
        settings = ', '.join(streams['results'])
        rates = sorted({rate for _, rate, _ in runs})
        rows.append([f"Car streams into the node at their real rate ({settings}; "
                     f"{100 * rates[0]:.0f}-{100 * rates[-1]:.0f} % outliers): answered, latency p99, failures",
                     f"{_percent_span([row['node']['answered_fraction'] for _, _, row in runs])}, "
                     + _span([row['node']['latency_ms']['p99'] for _, _, row in runs], lambda v: f'{v:.0f}', ' ms')
                     + f", {sum(row['catastrophic'] for _, rate, row in runs if rate <= 0.3 + 1e-9)} rotation errors > "
                       "30° up to 30 %",
                     'targets: 100 %, 100 ms, 0', '`bench_streams.py --node`'])
        rows.append(['the same streams: frames certified (background certificates), longest time a car went '
                     'uncertified',
                     _percent_span([row['certification']['certified_share'] for _, _, row in runs]) + ', '
                     + _span([row['certification']['max_gap_s'] for _, _, row in runs], lambda v: f'{v:.1f}', ' s'),
                     'targets: 50 % at 10 Hz, 1 s', '`bench_streams.py --node`'])
        rows.append(['the same streams: fused shape error ÷ single-frame, 1 s / 5 s after a car appears',
                     _span([row['shape']['fused_1s_over_own_single_per_car'] for _, _, row in runs],
                           lambda v: f'{v:.2f}') + ' / '
                     + _span([row['shape']['fused_5s_over_own_single_per_car'] for _, _, row in runs],
                             lambda v: f'{v:.2f}'),
                     'target: 0.5' + _fusion_bound_note(), '`bench_streams.py --node`'])
    in_process = _results('streams.json')
    peer_suffix = ' (solvePnPRansac)'
    if in_process and any(name.endswith(peer_suffix) for name in in_process['results']):
        pairs = [(row, in_process['results'][setting + peer_suffix][rate])
                 for setting, by_rate in in_process['results'].items() if setting + peer_suffix in in_process['results']
                 for rate, row in by_rate.items()]
        rows.append(['the same streams in one process: rotation error / position error (of the distance), medians',
                     _span([ours['rotation_median_deg'] for ours, _ in pairs], lambda v: f'{v:.1f}', '°') + ' / '
                     + _span([ours['position_median_fraction'] for ours, _ in pairs], lambda v: f'{100 * v:.1f}', ' %')
                     + '; a track\'s pose at its fused shape: '
                     + _span([ours['fused_pose']['position_median_fraction'] for ours, _ in pairs
                              if ours.get('fused_pose', {}).get('frames')], lambda v: f'{100 * v:.1f}', ' %'),
                     'solvePnPRansac per frame on the mean car: '
                     + _span([peer['rotation_median_deg'] for _, peer in pairs], lambda v: f'{v:.1f}', '°') + ' / '
                     + _span([peer['position_median_fraction'] for _, peer in pairs], lambda v: f'{100 * v:.1f}', ' %'),
                     '`bench_streams.py`'])
    bilinear = _results('bilinear.json')
    if bilinear:
        target = bilinear['results']['target']
        rows.append([f"Bilinear branch and bound, Sec. 6.1, m = {target['spec']['m']}, N = {target['spec']['n']}, "
                     'affine camera',
                     f"L1 {_seconds(target['l1']['median_wall_s'])} s, L2 {_seconds(target['l2']['median_wall_s'])} s "
                     f"(medians), certified {_percent(min(target['l1']['certified_rate'], target['l2']['certified_rate']))}",
                     f"target {target['target_s']:g} s", '`bench_bilinear.py`'])
    lines = _table(['what', 'measured', 'against', 'benchmark'], rows)
    return '\n'.join(lines) + '\n'


def _fusion_bound_note() -> str:
    """'; any estimator: ...' from the information bound on the same ratio, on the one-car
    (fusion_bound.json) and the three-car streams (fusion_bound_3cars.json): the Gaussian and
    the simplex-known ideal estimators, after 1 s / 5 s."""
    parts = []
    for name, streams in (('fusion_bound.json', 'one car'), ('fusion_bound_3cars.json', 'three cars')):
        bound = _results(name)
        if not bound:
            continue
        overall = bound['summary']['all']
        spans = [_span([overall[age][f'ideal_free_{kind}'] for kind in ('unconstrained', 'truncated')],
                       lambda v: f'{v:.2f}') for age in ('1', '5')]
        parts.append(f'{streams} {spans[0]} / {spans[1]}')
    return f'; any estimator (information bound, `bench_fusion_bound.py`): {", ".join(parts)}' if parts else ''


RENDERERS = {
    'status': status_table,
    'camera_rate': camera_rate_table,
    'shape_star': shape_star_table,
    'shape_sharp': shape_sharp_table,
    'bilinear_target': bilinear_target_table,
    'bilinear_sweeps': bilinear_sweeps_table,
    'node_rate': node_rate_table,
    'certificate_search': certificate_search_table,
    'streams': streams_table,
    'streams_node': streams_node_table,
    'vs_pnp': vs_pnp_table,
    'vs_pnp_targets': vs_pnp_targets,
}


def documents() -> list:
    return sorted((ROOT / 'docs').glob('*.md')) + [ROOT / 'README.md']


def rewrite(text: str) -> str:
    def replace(match):
        name = match.group('name')
        if name not in RENDERERS:
            raise SystemExit(f'unknown table {name!r}; known: {", ".join(sorted(RENDERERS))}')
        return match.group(1) + RENDERERS[name]() + match.group(4)
    return BLOCK.sub(replace, text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--check', action='store_true', help='change nothing; exit 1 when a table is stale')
    args = parser.parse_args(argv)
    stale = []
    for path in documents():
        if not path.exists():
            continue
        text = path.read_text()
        new = rewrite(text)
        if new != text:
            stale.append(path.relative_to(ROOT))
            if not args.check:
                path.write_text(new)
    if stale:
        print(('stale tables in: ' if args.check else 'rewrote tables in: ') + ', '.join(map(str, stale)))
    return 1 if (stale and args.check) else 0


if __name__ == '__main__':
    sys.exit(main())
