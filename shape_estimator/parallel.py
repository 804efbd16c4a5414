"""Frames solved in worker processes, for callers that stream frames (the node).

The solvers are numpy code on small matrices, so they hold the GIL most of the time: a second
thread in one process adds about 15 % of throughput here, a second process doubles it. Each
worker process keeps its own EstimationPipeline (solvers, SCS workspaces, relaxations) and
rebuilds it only when the caller's pipeline changes (a parameter change): every job carries the
models, the settings and a generation number, and a worker whose generation differs rebuilds.

Frames and results cross the process boundary through multiprocessing's pipes (pickled by
multiprocessing, between this process and the workers it spawned; nothing read from a file or
the network is unpickled). Workers are started with 'spawn' (no fork of a process that runs
DDS threads) and ignore SIGINT: the parent decides when they stop.
"""
from __future__ import annotations

import concurrent.futures
import itertools
import multiprocessing
import signal
import time

from .detections import Frame
from .pipeline import EstimationPipeline, FrameResult

_worker = {'generation': None, 'pipeline': None}
# A priming job holds its worker this long after building the pipeline, so that the other
# priming jobs go to the other (idle) workers.
PRIME_HOLD_S = 0.2


def _initialize_worker():
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _ready() -> bool:
    return True


def _pipeline(generation: int, models, config) -> EstimationPipeline:
    if _worker['generation'] != generation:
        _worker['pipeline'] = EstimationPipeline(models, config, _worker['pipeline'])
        _worker['generation'] = generation
    return _worker['pipeline']


def _prime(generation: int, models, config) -> None:
    _pipeline(generation, models, config)
    time.sleep(PRIME_HOLD_S)


def _process(generation: int, models, config, frame: Frame, delay_s: float) -> FrameResult:
    pipeline = _pipeline(generation, models, config)
    if delay_s > 0:
        time.sleep(delay_s)      # test aid: emulate a slow solver (the node's debug_solve_delay_s)
    return pipeline.process(frame)


class ProcessPool:
    """``processes`` worker processes, each with its own copy of the caller's pipeline."""

    def __init__(self, processes: int):
        if processes < 1:
            raise ValueError('processes must be >= 1')
        self.processes = int(processes)
        self._generations = itertools.count()
        self._pipeline, self._generation = None, None
        self._executor = self._start()

    def _start(self) -> concurrent.futures.ProcessPoolExecutor:
        return concurrent.futures.ProcessPoolExecutor(
            max_workers=self.processes, mp_context=multiprocessing.get_context('spawn'),
            initializer=_initialize_worker)

    def warm_up(self, timeout_s: float = 120.0) -> None:
        """Start every worker now (they import numpy, scipy and the solvers: about a second
        each) instead of on the first frames."""
        try:
            futures = [self._executor.submit(_ready) for _ in range(self.processes)]
            for future in concurrent.futures.as_completed(futures, timeout=timeout_s):
                future.result()
        except (concurrent.futures.process.BrokenProcessPool, concurrent.futures.TimeoutError) as error:
            self._executor.shutdown(wait=False, cancel_futures=True)
            raise OSError(f'solver_processes: the worker processes did not start ({error!r})') from None

    def _generation_of(self, pipeline: EstimationPipeline) -> int:
        if pipeline is not self._pipeline:
            self._pipeline, self._generation = pipeline, next(self._generations)
        return self._generation

    def submit(self, pipeline: EstimationPipeline, frame: Frame, delay_s: float = 0.0) -> concurrent.futures.Future:
        """Process ``frame`` with (a worker's copy of) ``pipeline``; a Future of its FrameResult."""
        return self._executor.submit(_process, self._generation_of(pipeline), pipeline.models, pipeline.config,
                                     frame, float(delay_s))

    def prime(self, pipeline: EstimationPipeline) -> list[concurrent.futures.Future]:
        """Build ``pipeline`` in every worker now (Shape*'s relaxation and certificate data for
        K = 12 take about a second), so that no frame pays for it; one job per worker."""
        generation = self._generation_of(pipeline)
        return [self._executor.submit(_prime, generation, pipeline.models, pipeline.config)
                for _ in range(self.processes)]

    def restart(self) -> None:
        """After a worker died (BrokenProcessPool): a fresh set of workers, primed with the
        last pipeline submitted."""
        self._executor.shutdown(wait=False, cancel_futures=True)
        self._executor = self._start()
        if self._pipeline is not None:
            self.prime(self._pipeline)

    def shutdown(self) -> None:
        """Cancel what has not started and wait for the solves in progress."""
        self._executor.shutdown(wait=True, cancel_futures=True)
