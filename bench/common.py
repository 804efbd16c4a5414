"""Small helpers shared by the benchmarks (and the Sec. 7.1 tests): the synthetic problem of
Yang & Carlone (2020), Sec. 7.1, timing with a median, and JSON output.

Run benchmarks from the repository root (``PYTHONPATH=. .venv/bin/python bench/<script>.py``)
so that ``bench.common`` and ``shape_estimator`` are importable.
"""
from __future__ import annotations

import contextlib
import datetime
import gc
import json
import os
import platform
import statistics
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shape_estimator.rotations import random_rotation

RESULTS_DIR = Path(__file__).resolve().parent / 'results'


@dataclass(frozen=True)
class SyntheticProblem:
    """A problem of eq. (11) with its ground truth (caller's units)."""

    keypoints: np.ndarray      # (N, 2)
    basis: np.ndarray          # (K, N, 3)
    coefficients: np.ndarray   # (K,) true c
    rotation: np.ndarray       # (3, 3) true R
    translation: np.ndarray    # (2,) true t


def sec71_problem(num_shapes: int, rng: np.random.Generator, num_keypoints: int = 100,
                  noise_sigma: float = 0.01, coefficient_scale: float = 1.0,
                  translation=(0.0, 0.0), sx: float = 1.0, sy: float = 1.0,
                  basis: np.ndarray | None = None) -> SyntheticProblem:
    """The protocol of Sec. 7.1: basis entries N(0, 1), c ~ U[0, coefficient_scale] (1 in the
    paper), a uniformly random rotation, z_i = Pi R sum_k c_k B_ki + t + eps_i with the
    generative model (9), eps_i ~ N(0, sigma^2 I) (t = 0, s_x = s_y = 1 in the paper).

    Pass ``basis`` to draw a new pose and shape for a fixed basis (the solver is built per basis).
    """
    if basis is None:
        basis = rng.normal(size=(num_shapes, num_keypoints, 3))
    num_shapes, num_keypoints = basis.shape[:2]
    coefficients = rng.uniform(0.0, coefficient_scale, size=num_shapes)
    rotation = random_rotation(rng)
    projection = np.array([[sx, 0.0, 0.0], [0.0, sy, 0.0]])
    shape = np.tensordot(coefficients, basis, axes=1)                     # (N, 3)
    keypoints = (shape @ (projection @ rotation).T + np.asarray(translation, float)
                 + noise_sigma * rng.normal(size=(num_keypoints, 2)))
    return SyntheticProblem(keypoints, basis, coefficients, rotation, np.asarray(translation, float))


def source_state() -> dict:
    """The commit and the uncommitted changes of the source tree the node runs from (the solver
    may be work in progress)."""
    def git(*args):
        try:
            return subprocess.run(['git', *args], cwd=Path(__file__).resolve().parents[1], capture_output=True,
                                  text=True, timeout=10).stdout.rstrip('\n')
        except (OSError, subprocess.SubprocessError):
            return None
    status = git('status', '--porcelain', '--', 'shape_estimator', 'msg_adapters', 'config')
    return {'commit': git('rev-parse', 'HEAD'),
            'uncommitted': [line[3:] for line in status.splitlines() if line.strip()] if status else []}


def run_record(started: float, load_before, load_after=None, **machine) -> dict:
    """The fields a bench's JSON opens with: the date, the source tree, the machine (with the
    ``machine`` extras and OPENBLAS_NUM_THREADS), the load average before the run and after it
    (``load_after``, else now) and the wall time since ``started`` (time.perf_counter())."""
    return {
        'date_utc': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
        'source': source_state(),
        'machine': {**machine_info(), **machine, 'openblas_num_threads': os.environ.get('OPENBLAS_NUM_THREADS')},
        'load_average': {'before': list(load_before),
                         'after': list(os.getloadavg() if load_after is None else load_after)},
        'wall_s': time.perf_counter() - started,
    }


@contextlib.contextmanager
def frozen_heap():
    """While a bench paces messages to a node: the heap so far is left out of the garbage
    collector's full collections. A bench's heap holds every stream and answer so far, and its
    full collections paused the sending loop 50-130 ms; the frames due meanwhile went out in a
    burst, a stall of the bench that the node's figures would show."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def send_paced(offsets_s, period_s: float, send, lead_s: float) -> tuple[float, int]:
    """``send(i)`` for each ``offsets_s[i]`` at time.monotonic() start + offsets_s[i], start
    ``lead_s`` from now, under :func:`frozen_heap`: (start, how many went out more than half
    a ``period_s`` late)."""
    with frozen_heap():
        start = time.monotonic() + lead_s
        late = 0
        for i, offset in enumerate(offsets_s):
            delay = start + offset - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5 * period_s:
                late += 1
            send(i)
    return start, late


def timed(function, *args, **kwargs):
    """(result, wall-clock seconds) of one call."""
    start = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - start


def median(values):
    """Median of the finite values, or NaN when there are none."""
    finite = [float(v) for v in values if v is not None and np.isfinite(v)]
    return statistics.median(finite) if finite else float('nan')


def machine_info() -> dict:
    return {'python': platform.python_version(), 'machine': platform.machine(),
            'cpus': os.cpu_count(), 'numpy': np.__version__}


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if np.isfinite(value) else None   # JSON has no NaN/Inf
    return value


def write_json(path, data) -> Path:
    """Write ``data`` (numpy values allowed; NaN/Inf become null) as indented JSON."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(data), indent=2) + '\n')
    return path


def format_table(header: list[str], rows: list[list[str]]) -> str:
    """A plain-text table with left-aligned first column and right-aligned others."""
    widths = [max(len(str(row[i])) for row in [header] + rows) for i in range(len(header))]
    lines = []
    for index, row in enumerate([header] + rows):
        cells = [str(cell).ljust(widths[0]) if i == 0 else str(cell).rjust(widths[i])
                 for i, cell in enumerate(row)]
        lines.append('  '.join(cells))
        if index == 0:
            lines.append('  '.join('-' * w for w in widths))
    return '\n'.join(lines)
