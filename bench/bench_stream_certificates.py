"""Certificates of published estimates on car streams: the dual warm start against the shipped
start of the certificate search (CameraShapeSharp.certify_estimate through a CertifyRequest of
EstimationPipeline, what the node's background certifier runs).

Streams (shape_estimator.synth.generate_stream on config/models/car.yaml, the perspective camera
of bench_streams (1280 x 720, fx = fy = 1000), 1 px noise, one car slot, outliers uniform in the
image): trajectories pass, turn, stop_and_go at 10 and 30 Hz, 0 and 20 % outliers; stream
(trajectory, rate, outliers) drawn from SeedSequence([seed, trajectory index, rate, round(1000
outliers)]). Every frame is first estimated as the node publishes it: EstimationPipeline with
config/params.yaml (certify_evaluations 0: published uncertified) and the track's prediction as
a hint (shape_estimator.tracking, as bench_streams' InProcess).

Per-frame pass: the first ``--frames`` estimates of each stream, each certified (key: the car)
by pipelines with certify_evaluations = budget (150, 300), no SDP fallback, no time limit, and
ShapeStar's dual_start_rule (shape_estimator.shape_star.DUAL_START_RULES):
- shipped: the trivial certificate (relaxation.objective_gram_dual) every time;
- warm: the previous certificate's final dual of the car plus the change of the data term;
- certified (the product's rule): warm when the carried dual certified its own problem, else shipped;
- select: warm only when its starting penalty is below WARM_START_RATIO x the shipped start's
  (the two penalties cost one spectrum each, counted); select@r: with ratio r (the probe's 0.2);
- split (``--rules split``): the start select takes with half the budget, then the other.
The chain of dual states is each configuration's own (a warm start carries that rule's previous
final dual). Reported per configuration: certified share, median spectra, seconds per
certificate (perf_counter around process_detection, one BLAS thread), certificates one
background core sustains (1 / mean seconds) and certified frames per second (share / mean
seconds).

Scheduled pass (``--schedule-s`` seconds of each stream, budget ``--schedule-budget``): one
background core certifying as the node does, the newest frame of the car whenever it is idle,
each certificate taking its measured time: the share of the stream's frames certified and the
longest time without a certified frame (from the car's first estimate; targets: at most 1 s,
and >= 50 % of frames at 10 Hz).

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/bench_stream_certificates.py [--quick]
        [--frames 8] [--budgets 150,300] [--rules shipped,certified,warm,select,select@0.2] [--schedule-s 3]
        [--trajectories pass,turn,stop_and_go] [--json PATH]

Writes bench/results/stream_certificates.json (--quick: stream_certificates_quick.json).
"""
from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # as the Makefile's RUN_ENV (before numpy)

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from bench.bench_streams import STREAM_OPTIONS, stream_frame  # noqa: E402
from bench.bench_vs_pnp import (parse_list, shipped_models, shipped_node_parameters,  # noqa: E402
                                shipped_pipeline_config, write_results)
from bench.common import RESULTS_DIR, format_table, median, run_record  # noqa: E402
from shape_estimator.pipeline import CertifyRequest, EstimationPipeline  # noqa: E402
from shape_estimator.shape_star import DUAL_START_RULES, WARM_START_RATIO  # noqa: E402
from shape_estimator.synth import StreamConfig, generate_stream  # noqa: E402
from shape_estimator.tracking import TrackerConfig, Trackers  # noqa: E402

TRAJECTORIES = ('pass', 'turn', 'stop_and_go')
RATES_HZ = (10.0, 30.0)
OUTLIER_RATES = (0.0, 0.2)
DEFAULT_SEED = 16
DEFAULT_FRAMES, QUICK_FRAMES = 8, 3
DEFAULT_SCHEDULE_S, QUICK_SCHEDULE_S = 3.0, 1.5
DEFAULT_BUDGETS = (150, 300)
DEFAULT_RULES = 'shipped,certified,warm,select,select@0.2'
FEW_INLIERS = 12   # the per-frame table splits the estimates at this many inliers
TARGETS = {'longest_gap_s_max': 1.0, 'certified_share_at_10hz_min': 0.5}


def draw(model, trajectory: str, rate_hz: float, outliers: float, seed: int, duration_s: float):
    config = StreamConfig(trajectory=trajectory, rate_hz=rate_hz, outlier_rate=outliers, duration_s=duration_s,
                          cars=1, **STREAM_OPTIONS)
    sequence = np.random.SeedSequence([seed, TRAJECTORIES.index(trajectory), int(rate_hz), int(round(1000 * outliers))])
    return generate_stream(model, config, int(sequence.generate_state(1)[0] & 0x7FFFFFFF))


def published(stream, pipeline: EstimationPipeline, model, category: str = 'car') -> list:
    """Every frame estimated as the node publishes it (track prediction as a hint): a list of
    (time_s, car id, Detection, CameraEstimate) of the estimated detections, in stream order."""
    trackers = Trackers({category: model}, pipeline.config.intrinsics, TrackerConfig())
    estimates = []
    for frame in stream.frames:
        stamp_ns = int(round(frame.time_s * 1e9))
        message = stream_frame(frame, category, stamp_ns)
        cars = {d.detection_id: d.track_id for d in frame.detections}
        for detection, track in trackers.associate(stamp_ns, message.detections):
            hypothesis = track.prediction(stamp_ns) if track is not None else None
            hinted = replace(detection, hints=(hypothesis,)) if hypothesis is not None else detection
            result = pipeline.process_detection(hinted)
            if track is not None:
                trackers.update(track, stamp_ns, result.camera if result.ok else None)
            if result.ok and result.camera is not None:
                estimates.append((frame.time_s, cars[detection.index], detection, result.camera))
    return estimates


def certify(pipeline: EstimationPipeline, detection, estimate, key: str) -> dict:
    """One CertifyRequest through the pipeline: certified, spectra, seconds, start."""
    solver = pipeline.solver_for(detection.category)
    before = solver.dual_states.get(key)
    start = time.perf_counter()
    result = pipeline.process_detection(replace(detection, hints=(), certify=CertifyRequest(estimate, key)))
    seconds = time.perf_counter() - start
    state = solver.dual_states.get(key)
    searched = state is not None and state is not before
    return {'certified': bool(result.certified), 'error': result.error, 'seconds': seconds,
            'inliers': int(np.count_nonzero(estimate.weak.inliers)),
            'spectra': state.evaluations if searched else 0, 'start': state.start if searched else '',
            'relative_gap': result.estimate.certificate.relative_gap if result.ok else float('nan')}


def certifying_pipeline(models, config, rule: str, budget: int) -> EstimationPipeline:
    """``rule``: a dual_start_rule, or 'select@r' for 'select' with warm_start_ratio r."""
    name, _, ratio = rule.partition('@')
    options = (('dual_start_rule', name),) + ((('warm_start_ratio', float(ratio)),) if ratio else ())
    return EstimationPipeline(models, replace(config, certify_evaluations=int(budget), sdp_fallback=False,
                                              certify_time_limit_s=0.0, solver_options=options))


def per_frame(streams, models, config, rules, budgets, frames: int) -> dict:
    """{(rule, budget): [record per certificate]} over the first ``frames`` estimates of each stream.
    'shipped' at a smaller budget is read off its run at the largest (the search is deterministic
    and a budget only stops it; its seconds scaled by the spectra it would have used)."""
    records = {}
    largest = max(budgets)
    for rule in rules:
        for budget in sorted(budgets, reverse=True):
            if rule == 'shipped' and budget != largest:
                records[(rule, budget)] = [dict(r, certified=r['certified'] and r['spectra'] <= budget,
                                                spectra=min(r['spectra'], budget),
                                                seconds=r['seconds'] * min(r['spectra'], budget) / max(r['spectra'], 1))
                                           for r in records[(rule, largest)]]
                continue
            out = []
            for info, estimates in streams:
                pipeline = certifying_pipeline(models, config, rule, budget)
                for time_s, car, detection, estimate in estimates[:frames]:
                    out.append(dict(certify(pipeline, detection, estimate, str(car)), time_s=time_s, car=car, **info))
            records[(rule, budget)] = out
            shown = f'{rule} {budget}'
            print(f'  {shown:12s} certified {np.mean([r["certified"] for r in out]):.0%} of {len(out)}, '
                  f'median {median([r["spectra"] for r in out]):.0f} spectra, '
                  f'{np.mean([r["seconds"] for r in out]):.3f} s mean', flush=True)
    return records


def scheduled(streams, models, config, rule: str, budget: int, duration_s: float) -> list:
    """One background core: whenever idle it certifies the newest estimated frame of the car
    certified longest ago (never certified first); each certificate takes its measured time."""
    out = []
    for info, estimates in streams:
        pipeline = certifying_pipeline(models, config, rule, budget)
        estimates = [e for e in estimates if e[0] < duration_s + 1e-9]
        if not estimates:
            continue
        clock, last = estimates[0][0], {}
        certified = {}
        while True:
            pending = {}
            for time_s, car, detection, estimate in estimates:
                if time_s <= clock + 1e-9 and (car not in last or time_s > last[car]):
                    pending[car] = (time_s, detection, estimate)
            if not pending:
                later = [e[0] for e in estimates if e[0] > clock + 1e-9]
                if not later:
                    break
                clock = later[0]
                continue
            car = min(pending, key=lambda c: certified.get(c, [-1.0])[-1])
            time_s, detection, estimate = pending[car]
            record = certify(pipeline, detection, estimate, str(car))
            clock += record['seconds']
            last[car] = time_s
            if record['certified']:
                certified.setdefault(car, []).append(time_s)
            out.append(dict(record, time_s=time_s, car=car, done_s=clock, **info))
        for car in {e[1] for e in estimates}:
            times = [e[0] for e in estimates if e[1] == car]
            marks = [times[0]] + certified.get(car, []) + [times[-1]]
            info_car = dict(info, car=car, frames=len(times), certified_frames=len(certified.get(car, [])),
                            longest_gap_s=float(np.max(np.diff(marks))) if len(marks) > 1 else 0.0,
                            seen_s=times[-1] - times[0])
            out.append(dict(summary=True, **info_car))
    return out


def summarize(records: list) -> dict:
    done = [r for r in records if not r.get('summary')]
    if not done:
        return {'certificates': 0}
    seconds = float(np.mean([r['seconds'] for r in done]))
    share = float(np.mean([r['certified'] for r in done]))
    certified = [r for r in done if r['certified']]
    return {'certificates': len(done), 'certified_share': share,
            'median_spectra': median([r['spectra'] for r in done]),
            'median_spectra_certified': median([r['spectra'] for r in certified]),
            'mean_spectra': float(np.mean([r['spectra'] for r in done])),
            'median_relative_gap': median([r['relative_gap'] for r in done]),
            'mean_seconds': seconds, 'median_seconds': median([r['seconds'] for r in done]),
            'certificates_per_s': 1.0 / seconds if seconds > 0 else float('nan'),
            'certified_per_s': share / seconds if seconds > 0 else float('nan'),
            'warm_started_share': float(np.mean([r['start'] == 'warm' for r in done]))}


def _f(value, digits=2):
    return '-' if value is None or not np.isfinite(value) else f'{value:.{digits}f}'


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--frames', type=int, default=None, help=f'estimates per stream (default {DEFAULT_FRAMES})')
    parser.add_argument('--budgets', default=','.join(map(str, DEFAULT_BUDGETS)))
    parser.add_argument('--rules', default=DEFAULT_RULES,
                        help=f'dual_start_rule values ({", ".join(DUAL_START_RULES)}), select@r: select with '
                             f'warm_start_ratio r (default {DEFAULT_RULES})')
    parser.add_argument('--schedule-s', type=float, default=None,
                        help=f'seconds of each stream in the scheduled pass (default {DEFAULT_SCHEDULE_S:g}; 0: skip)')
    parser.add_argument('--schedule-budget', type=int, default=150)
    parser.add_argument('--schedule-rules', default='shipped,certified,warm,select')
    parser.add_argument('--trajectories', default=','.join(TRAJECTORIES), help='comma-separated subset')
    parser.add_argument('--seed', type=int, default=DEFAULT_SEED)
    parser.add_argument('--quick', action='store_true',
                        help=f'{QUICK_FRAMES} estimates per stream, {QUICK_SCHEDULE_S:g} s scheduled')
    parser.add_argument('--json', default=None)
    args = parser.parse_args(argv)
    frames = args.frames if args.frames is not None else QUICK_FRAMES if args.quick else DEFAULT_FRAMES
    schedule_s = (args.schedule_s if args.schedule_s is not None
                  else QUICK_SCHEDULE_S if args.quick else DEFAULT_SCHEDULE_S)
    budgets = parse_list(args.budgets, int, 'budgets')
    rules = parse_list(args.rules, str, 'rules')
    schedule_rules = parse_list(args.schedule_rules, str, 'schedule-rules')
    trajectories = parse_list(args.trajectories, str, 'trajectories')
    if any(t not in TRAJECTORIES for t in trajectories):
        raise SystemExit(f'--trajectories: choose from {", ".join(TRAJECTORIES)}')
    unknown = [r for r in rules + schedule_rules if r.partition('@')[0] not in DUAL_START_RULES]
    if unknown:
        raise SystemExit(f'unknown rules {unknown}; choose from {DUAL_START_RULES}')
    path = Path(args.json) if args.json else RESULTS_DIR / ('stream_certificates_quick.json' if args.quick
                                                            else 'stream_certificates.json')
    started = time.perf_counter()
    load_before = os.getloadavg()
    values, _ = shipped_node_parameters()
    models = shipped_models(values)
    category = values['default_category']
    model = models[category]
    intrinsics = StreamConfig(**STREAM_OPTIONS).intrinsics
    config = shipped_pipeline_config(values, intrinsics)
    pipeline = EstimationPipeline(models, config)
    duration_s = max(schedule_s, frames / min(RATES_HZ)) + 0.5
    streams = []
    for trajectory in trajectories:
        for rate in RATES_HZ:
            for outliers in OUTLIER_RATES:
                stream = draw(model, trajectory, rate, outliers, args.seed, duration_s)
                info = {'trajectory': trajectory, 'rate_hz': rate, 'outliers': outliers, 'seed': stream.seed}
                streams.append((info, published(stream, pipeline, model, category)))
    print(f'{len(streams)} streams estimated ({time.perf_counter() - started:.0f} s); per-frame pass, '
          f'{frames} estimates each:', flush=True)
    records = per_frame(streams, models, config, rules, budgets, frames)
    groups = ([(f'{rate:g} Hz, {outliers:.0%}', lambda r, a=rate, b=outliers: r['rate_hz'] == a and r['outliers'] == b)
               for rate in RATES_HZ for outliers in OUTLIER_RATES]
              + [(trajectory, lambda r, a=trajectory: r['trajectory'] == a) for trajectory in trajectories]
              + [(f'<= {FEW_INLIERS} inliers', lambda r: r.get('inliers', 0) <= FEW_INLIERS),
                 (f'> {FEW_INLIERS} inliers', lambda r: r.get('inliers', 0) > FEW_INLIERS), ('all', lambda r: True)])
    table = {}
    rows = []
    for (rule, budget), out in records.items():
        for name, keep in groups:
            summary = summarize([r for r in out if keep(r)])
            table.setdefault(f'{rule} {budget}', {})[name] = summary
            if not summary['certificates']:
                continue
            rows.append([f'{rule} {budget}', name, str(summary['certificates']), f'{100 * summary["certified_share"]:.0f} %',
                         _f(summary['median_spectra'], 0), _f(summary['median_spectra_certified'], 0),
                         _f(summary['median_relative_gap'], 3),
                         _f(summary['mean_seconds'], 3), _f(summary['certificates_per_s'], 1),
                         _f(summary['certified_per_s'], 2), f'{100 * summary["warm_started_share"]:.0f} %'])
    print()
    print(format_table(['rule budget', 'frames', 'certs', 'certified', 'spectra', 'spectra (cert.)', 'gap', 's mean',
                        'certs/s', 'certified/s', 'warm'], rows))
    print('certs: certificates tried; spectra: median over all / over the certified ones; gap: median relative gap\n'
          'eq. (24) reached; s mean: seconds per\n'
          'certificate (one BLAS thread); certs/s: what one background core sustains (1 / s mean); certified/s:\n'
          'certified frames per second of that core; warm: share of searches started from the carried dual.')
    schedule = {}
    if schedule_s > 0:
        print(f'\nScheduled pass: {schedule_s:g} s of each stream, budget {args.schedule_budget}, one core:', flush=True)
        srows = []
        for rule in schedule_rules:
            out = scheduled(streams, models, config, rule, args.schedule_budget, schedule_s)
            cars = [r for r in out if r.get('summary')]
            for name, keep in groups:
                if 'inliers' in name:
                    continue
                chosen = [c for c in cars if keep(c)]
                if not chosen:
                    continue
                share = sum(c['certified_frames'] for c in chosen) / max(sum(c['frames'] for c in chosen), 1)
                longest = max(c['longest_gap_s'] for c in chosen)
                within = float(np.mean([c['certified_frames'] > 0 and c['longest_gap_s'] <= TARGETS['longest_gap_s_max']
                                        for c in chosen]))
                summary = dict(summarize([r for r in out if keep(r)]), frames_certified_share=share,
                               longest_gap_s=longest, cars=len(chosen), cars_within_gap_target=within,
                               per_car=chosen)
                schedule.setdefault(rule, {})[name] = summary
                srows.append([rule, name, str(len(chosen)), f'{100 * share:.0f} %', _f(longest, 2),
                              f'{100 * within:.0f} %', f'{100 * summary["certified_share"]:.0f} %',
                              _f(summary['mean_seconds'], 3)])
        print(format_table(['rule', 'streams', 'cars', 'frames certified', 'longest gap s', 'cars certified <= 1 s apart',
                            'certs certified', 's mean'], srows))
        print('frames certified: certified frames / estimated frames; longest gap: the longest time of a car\n'
              'without a certified frame (from its first estimate to its last); cars certified <= 1 s apart: certified at\n'
              'least once and never longer than 1 s without; certs certified: share of the\n'
              'certificates tried that certified.')
    report = {
        **run_record(started, load_before), 'quick': args.quick, 'seed': args.seed,
        'frames_per_stream': frames, 'budgets': budgets, 'rules': rules, 'warm_start_ratio': WARM_START_RATIO,
        'streams': [info for info, _ in streams], 'stream_options': STREAM_OPTIONS,
        'pipeline': {k: v for k, v in vars(config).items() if k != 'intrinsics'},
        'per_frame': table, 'schedule_s': schedule_s, 'schedule_budget': args.schedule_budget,
        'scheduled': schedule, 'targets': TARGETS,
        'records': {f'{rule} {budget}': out for (rule, budget), out in records.items()},
    }
    written = write_results(path, report)
    print(f'\nwrote {written} ({time.perf_counter() - started:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
