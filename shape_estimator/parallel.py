"""Frames solved in worker processes, for callers that stream frames (the node).

The solvers are numpy code on small matrices, so they hold the GIL most of the time: a second
thread in one process adds about 15 % of throughput here, a second process doubles it. Each
worker process keeps its own EstimationPipeline (solvers, SCS workspaces, relaxations) per
:class:`PipelineSpec` (models + settings, numbered by generation) and keeps the last few, so
that a caller can have a new spec built in every worker (:meth:`ProcessPool.prepare`) while
frames are still solved with the previous one.

One thread per worker ("slot") hands it one job at a time over its own pipe and waits for the
answer or for the process to die. A worker that dies (SIGKILL, OOM killer, a crash in native
code) fails only the job it held, with :class:`WorkerDied`; the slot starts a new process,
builds the current spec in it and goes on; the other workers are not touched.

Workers die with their parent: each asks the kernel for SIGKILL when its parent dies
(``prctl(PR_SET_PDEATHSIG)``, Linux) and also watches its parent's pid, so that SIGKILL of the
caller leaves no worker (and so no multiprocessing resource tracker, which exits when the last
process holding its pipe is gone). :meth:`ProcessPool.shutdown` kills the workers instead of
waiting for their solves. Workers ignore SIGINT (the parent decides when they stop).

BLAS thread pools: ``threads`` > 0 (default 1) sets OPENBLAS_NUM_THREADS, OMP_NUM_THREADS,
MKL_NUM_THREADS and BLIS_NUM_THREADS in the environment each worker is spawned with (read by
every BLAS library when it loads) and sets the loaded OpenBLAS libraries again in the worker
(:func:`limit_blas_threads`). The matrices are small: with two workers on two cores, a second
BLAS thread per process costs CPU and gains nothing.

Frames and results cross the process boundary through multiprocessing pipes (pickled, between
this process and the workers it spawned; nothing read from a file or the network is
unpickled). Workers are started with 'spawn' (no fork of a process that runs DDS threads).
"""
from __future__ import annotations

import collections
import concurrent.futures
import ctypes
import dataclasses
import gc
import itertools
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
import weakref

from .detections import Frame

BLAS_THREAD_VARIABLES = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS', 'BLIS_NUM_THREADS')
_OPENBLAS_SET = ('openblas_set_num_threads', 'scipy_openblas_set_num_threads64_', 'scipy_openblas_set_num_threads',
                 'openblas_set_num_threads64_')
_OPENBLAS_GET = ('openblas_get_num_threads', 'scipy_openblas_get_num_threads64_', 'scipy_openblas_get_num_threads',
                 'openblas_get_num_threads64_')
START_TIMEOUT_S = 120.0          # a worker imports numpy, scipy and the solvers (about a second)
MAX_START_FAILURES = 5           # consecutive failed starts of one slot before the pool gives up
PIPELINES_KEPT = 3               # generations a worker keeps (active, being prepared, one spare)
PARENT_POLL_S = 0.5
_generations = itertools.count(1)
_spawn_lock = threading.Lock()   # the environment is set around a spawn


# ------------------------------------------------------------------ BLAS threads
def _loaded_openblas() -> list:
    """(file name, ctypes handle) of every OpenBLAS library loaded in this process (Linux)."""
    try:
        with open('/proc/self/maps') as maps:
            paths = []
            for line in maps:
                parts = line.split(maxsplit=5)
                if len(parts) == 6 and 'openblas' in os.path.basename(parts[5]).lower():
                    path = parts[5].strip()
                    if path not in paths:
                        paths.append(path)
    except OSError:
        return []
    libraries = []
    for path in paths:
        try:
            libraries.append((os.path.basename(path), ctypes.CDLL(path, mode=os.RTLD_NOLOAD)))
        except OSError:
            pass
    return libraries


def _symbol(library, names):
    for name in names:
        function = getattr(library, name, None)
        if function is not None:
            return function
    return None


def blas_threads() -> dict:
    """{library file: threads} of the OpenBLAS libraries loaded in this process (numpy, scipy,
    SCS and OpenCV each bundle one)."""
    counts = {}
    for name, library in _loaded_openblas():
        get = _symbol(library, _OPENBLAS_GET)
        if get is not None:
            get.restype = ctypes.c_int
            counts[name] = int(get())
    return counts


def limit_blas_threads(threads: int, environment: bool = True) -> dict:
    """Use ``threads`` BLAS threads in this process: set every loaded OpenBLAS library now and,
    with ``environment``, the variables that libraries loaded later (and child processes) read.
    Returns :func:`blas_threads`. ``threads`` <= 0 changes nothing."""
    if threads > 0:
        if environment:
            for variable in BLAS_THREAD_VARIABLES:
                os.environ[variable] = str(int(threads))
        for _, library in _loaded_openblas():
            set_threads = _symbol(library, _OPENBLAS_SET)
            if set_threads is not None:
                set_threads.argtypes = [ctypes.c_int]
                set_threads(int(threads))
    return blas_threads()


# ------------------------------------------------------------------ what a worker builds
class PipelineSpec:
    """The models ({category: BasisModel}) and PipelineConfig a worker builds a pipeline from,
    with a generation number of its own (newer specs have larger numbers)."""

    __slots__ = ('models', 'config', 'generation', '__weakref__')

    def __init__(self, models, config):
        self.models, self.config, self.generation = models, config, next(_generations)

    def __repr__(self):
        return f'PipelineSpec(generation={self.generation}, solver={self.config.solver!r})'


_specs_of_pipelines = weakref.WeakKeyDictionary()


def spec_of(pipeline) -> PipelineSpec:
    """A PipelineSpec as is; for an EstimationPipeline, the same spec every time it is passed."""
    if isinstance(pipeline, PipelineSpec):
        return pipeline
    spec = _specs_of_pipelines.get(pipeline)
    if spec is None:
        spec = _specs_of_pipelines[pipeline] = PipelineSpec(pipeline.models, pipeline.config)
    return spec


class WorkerDied(RuntimeError):
    """The worker process holding a job died before it answered."""


class PipelineBuildError(RuntimeError):
    """A worker could not build a PipelineSpec (the message says why)."""


class _NotDelivered(WorkerDied):
    """The worker was found dead before a request was sent to it."""


# ------------------------------------------------------------------ the worker process
def _die_with_parent(parent_pid: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)         # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:                          # the parent died before prctl
        os._exit(1)

    def watch():   # also when prctl is missing, or the parent thread that spawned us has ended
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)
    threading.Thread(target=watch, name='parent_watch', daemon=True).start()


def _worker_main(connection, parent_pid: int, threads: int, niceness: int = 0) -> None:
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if niceness > 0:
        os.nice(niceness)      # a background pool yields the cores to the estimates
    from .pipeline import EstimationPipeline
    limit_blas_threads(threads, environment=False)
    # The imports (and below, the first pipeline) out of the full collections' reach, which
    # otherwise pause a solve for tens of milliseconds now and then (as in the node).
    gc.freeze()
    pipelines = collections.OrderedDict()                  # generation -> EstimationPipeline
    models_by_key = collections.OrderedDict()              # the caller's models, by its key
    connection.send(('ready', os.getpid(), blas_threads()))
    while True:
        try:
            message = connection.recv()
        except (EOFError, OSError):
            return
        kind = message[0]
        try:
            if kind == 'build':
                _, generation, models_key, models, config = message
                models = models_by_key.setdefault(models_key, models)   # the same objects: solvers re-used
                while len(models_by_key) > PIPELINES_KEPT:
                    models_by_key.popitem(last=False)
                if generation not in pipelines:
                    previous = next(reversed(pipelines.values()), None)
                    pipelines[generation] = EstimationPipeline(models, config, previous)
                    while len(pipelines) > PIPELINES_KEPT:
                        pipelines.popitem(last=False)
                if len(pipelines) == 1:
                    gc.freeze()       # the first pipeline usually lives as long as the process
                reply = ('built', generation, limit_blas_threads(threads, environment=False))
            elif kind == 'solve':
                _, generation, frame, delay_s = message
                pipeline = pipelines.get(generation)
                if pipeline is None:
                    reply = ('missing', generation)
                else:
                    if delay_s > 0:
                        time.sleep(delay_s)   # test aid: emulate a slow solver (debug_solve_delay_s)
                    reply = ('result', pipeline.process(frame))
            elif kind == 'info':
                reply = ('info', blas_threads())
            else:
                reply = ('error', f'unknown request {kind!r}')
        except Exception as error:   # a build that fails (ProblemError), or a bug: report it
            reply = ('error', f'{type(error).__name__}: {error}')
        connection.send(reply)


# ------------------------------------------------------------------ the caller's side
def _describe_exit(process) -> str:
    process.join(0.5)
    code = process.exitcode
    if code is None:
        return 'stopped answering'
    if code < 0:
        try:
            return f'killed by {signal.Signals(-code).name}'
        except ValueError:
            return f'killed by signal {-code}'
    return f'exited with code {code}'


class _Slot:
    """One worker process and the thread that talks to it."""

    def __init__(self, pool: 'ProcessPool', index: int):
        self.pool, self.index = pool, index
        self.process = self.connection = None
        self.pid = None
        self.blas = {}
        self.built = collections.OrderedDict()       # generations built in the current process
        self.builds = collections.deque()            # (spec, _Preparation) to build when idle
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f'solver_process_{index}', daemon=True)

    # -- process
    def _start(self) -> None:
        context = multiprocessing.get_context('spawn')
        parent, child = context.Pipe()
        process = context.Process(target=_worker_main, args=(child, os.getpid(), self.pool.threads, self.pool.nice),
                                  name=f'shape_estimator_solver_{self.index}', daemon=True)
        with _spawn_lock:
            saved = {name: os.environ.get(name) for name in BLAS_THREAD_VARIABLES}
            if self.pool.threads > 0:
                os.environ.update({name: str(self.pool.threads) for name in BLAS_THREAD_VARIABLES})
            try:
                process.start()
            finally:
                for name, value in saved.items():
                    if value is None:
                        os.environ.pop(name, None)
                    else:
                        os.environ[name] = value
        child.close()
        self.process, self.connection, self.built = process, parent, collections.OrderedDict()
        reply = self._receive(START_TIMEOUT_S)
        if reply[0] != 'ready':
            raise WorkerDied(f'solver process did not start: {reply}')
        _, self.pid, self.blas = reply

    def _discard(self) -> None:
        process, connection = self.process, self.connection
        self.process = self.connection = None
        self.pid = None
        if connection is not None:
            connection.close()
        if process is not None:
            if process.is_alive():
                process.kill()
            process.join(1.0)

    def kill(self) -> None:
        process = self.process
        if process is not None and process.is_alive():
            try:
                process.kill()
            except (OSError, AttributeError):
                pass

    def _receive(self, timeout_s=None):
        connection, process = self.connection, self.process
        ready = multiprocessing.connection.wait([connection, process.sentinel], timeout_s)
        if connection in ready or connection.poll():
            try:
                return connection.recv()
            except (EOFError, OSError):
                pass
        elif not ready:
            self.kill()
            raise WorkerDied(f'solver process {self.pid or process.pid} did not answer within {timeout_s} s')
        raise WorkerDied(f'solver process {self.pid or process.pid} died ({_describe_exit(process)})')

    def _call(self, message):
        if not self.process.is_alive():
            raise _NotDelivered(f'solver process {self.pid} died while idle ({_describe_exit(self.process)})')
        try:
            self.connection.send(message)
        except (BrokenPipeError, EOFError, OSError):
            raise _NotDelivered(f'solver process {self.pid} died while idle ({_describe_exit(self.process)})') \
                from None
        return self._receive()

    def _build(self, spec: PipelineSpec) -> str:
        """Build ``spec`` in the worker unless it has it; '' or the reason it could not."""
        if spec.generation in self.built:
            return ''
        reply = self._call(('build', spec.generation, id(spec.models), spec.models, spec.config))
        if reply[0] != 'built':
            return reply[1]
        self.built[spec.generation] = True
        while len(self.built) > PIPELINES_KEPT:
            self.built.popitem(last=False)
        self.blas = reply[2]
        return ''

    # -- the slot's thread
    def _run(self) -> None:
        failures = 0
        pool = self.pool
        while not pool.closed:
            if self.process is None:
                try:
                    self._start()
                    for spec in pool.specs_to_build():
                        self._build(spec)
                    failures = 0
                    self.ready.set()
                except WorkerDied as error:
                    self._discard()
                    failures += 1
                    if pool.closed:
                        break
                    if failures >= MAX_START_FAILURES:
                        pool.give_up(f'solver process {self.index}: {error} ({failures} times)')
                        break
                    pool.closed_event.wait(min(5.0, 0.25 * 2 ** failures))
                    continue
            task = pool.next_task(self)
            if task is None:
                break
            if task[0] == 'dead':                      # died while idle: nothing is lost
                reason = f'solver process {self.pid} died while idle ({_describe_exit(self.process)})'
                self._discard()
                pool.count_restart(reason)
                continue
            try:
                self._do(task)
            except _NotDelivered as error:             # the job never reached the dead worker
                pool.requeue(task)
                self._discard()
                pool.count_restart(str(error))
            except WorkerDied as error:
                self._fail(task, error)
                self._discard()
                if not pool.closed:
                    pool.count_restart(str(error))
        self._discard()

    def _do(self, task) -> None:
        kind, item = task
        if kind == 'build':
            spec, preparation = item
            try:
                reason = self._build(spec)
            finally:
                self.pool.release_build()
            preparation.done(reason)
            return
        future, spec, frame, delay_s = item
        if not future.running() and not future.set_running_or_notify_cancel():
            return                                    # cancelled (a requeued job is running already)
        for _ in range(2):
            reason = self._build(spec)
            if reason:
                future.set_exception(PipelineBuildError(reason))
                return
            reply = self._call(('solve', spec.generation, frame, float(delay_s)))
            if reply[0] == 'missing':                 # the worker evicted it: build again
                self.built.pop(spec.generation, None)
                continue
            if reply[0] == 'result':
                future.set_result(reply[1])
            else:
                future.set_exception(RuntimeError(reply[1]))
            return
        future.set_exception(RuntimeError(f'solver process {self.pid}: pipeline {spec.generation} keeps missing'))

    def _fail(self, task, error) -> None:
        kind, item = task
        if kind == 'build':
            item[1].done('')             # the replacement process builds it when it starts
        elif not item[0].done():
            item[0].set_exception(error)


class _Preparation:
    """Counts the slots that still have to build one spec; resolves ``future``."""

    def __init__(self, count: int):
        self.future = concurrent.futures.Future()
        self.future.set_running_or_notify_cancel()
        self._remaining, self._errors, self._lock = count, [], threading.Lock()
        if count == 0:
            self.future.set_result(None)

    def done(self, reason: str) -> None:
        with self._lock:
            if reason:
                self._errors.append(reason)
            self._remaining -= 1
            if self._remaining or self.future.done():
                return
        if self._errors:
            self.future.set_exception(PipelineBuildError(self._errors[0]))
        else:
            self.future.set_result(None)

    def cancel(self) -> None:
        if not self.future.done():
            self.future.set_exception(concurrent.futures.CancelledError())


class ProcessPool:
    """``processes`` worker processes, each with its own copy of the caller's pipelines.

    ``submit(pipeline, frame)`` -> Future of the FrameResult (``pipeline``: a PipelineSpec or an
    EstimationPipeline, of which only ``models`` and ``config`` cross to the worker);
    ``prepare(pipeline)`` -> Future resolved once every worker has built it. Thread-safe.
    """

    def __init__(self, processes: int, threads: int = 1, nice: int = 0):
        """``nice`` > 0: the workers lower their scheduling priority by that much (a background
        pool that only takes the cores the others leave)."""
        if processes < 1:
            raise ValueError('processes must be >= 1')
        self.processes, self.threads, self.nice = int(processes), int(threads), max(0, int(nice))
        self.closed = False
        self.closed_event = threading.Event()
        self.failed = ''                              # why the pool gave up (a worker cannot start)
        self.restarts = 0
        self.last_restart = ''
        self._condition = threading.Condition()
        self._jobs = collections.deque()
        self._building = False                        # one prepared build at a time across workers
        self._active = self._prepared = None          # the spec of the last submit / prepare
        self._preparations = []
        self._slots = [_Slot(self, i) for i in range(self.processes)]
        for slot in self._slots:
            slot.thread.start()

    # -- for the slots
    def specs_to_build(self) -> list:
        with self._condition:
            specs = [s for s in (self._active, self._prepared) if s is not None]
        return sorted(set(specs), key=lambda s: s.generation)

    def next_task(self, slot: _Slot):
        with self._condition:
            while True:
                if self.closed:
                    return None
                if slot.process is not None and not slot.process.is_alive():
                    return 'dead', None
                if slot.builds and not self._building:
                    self._building = True
                    return 'build', slot.builds.popleft()
                if self._jobs:
                    return 'job', self._jobs.popleft()
                self._condition.wait(0.5)

    def requeue(self, task) -> None:
        kind, item = task
        with self._condition:
            if kind == 'build':
                self._building = False
            else:
                self._jobs.appendleft(item)
            self._condition.notify_all()
        if kind == 'build':                       # outside the lock: it may run the caller's callbacks
            item[1].done('')                      # (the replacement builds the pool's specs on start)

    def release_build(self) -> None:
        with self._condition:
            self._building = False
            self._condition.notify_all()

    def count_restart(self, reason: str) -> None:
        with self._condition:
            self.restarts += 1
            self.last_restart = reason

    def give_up(self, reason: str) -> None:
        with self._condition:
            self.failed = reason
        self.shutdown()

    # -- for the caller
    def warm_up(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Wait until every worker has started (they import numpy, scipy and the solvers)."""
        deadline = time.monotonic() + timeout_s
        for slot in self._slots:
            while not slot.ready.wait(0.1):
                if self.failed or time.monotonic() > deadline:
                    self.shutdown()
                    raise OSError(f'solver_processes: the worker processes did not start '
                                  f'({self.failed or f"not within {timeout_s:g} s"})')

    def submit(self, pipeline, frame: Frame, delay_s: float = 0.0) -> concurrent.futures.Future:
        """Process ``frame`` with (a worker's copy of) ``pipeline``; a Future of its FrameResult.
        The Future fails with WorkerDied if its worker dies meanwhile."""
        spec = spec_of(pipeline)
        future = concurrent.futures.Future()
        with self._condition:
            if self.closed:
                raise RuntimeError(f'the solver processes are stopped{": " + self.failed if self.failed else ""}')
            if self._active is None or spec.generation > self._active.generation:
                self._active = spec
            self._jobs.append((future, spec, frame, delay_s))
            self._condition.notify_all()
        return future

    def submit_split(self, pipeline, frame: Frame, delay_s: float = 0.0) -> concurrent.futures.Future:
        """As :meth:`submit`, with the frame's detections solved side by side: each detection
        is a job of its own, and a worker that is done takes the next, so a frame of three cars
        on two workers waits for about the slowest two solves, whichever detections are slow
        (dealing them into two fixed halves waited for the slower half). The Future's
        FrameResult has the detections' results in the frame's order and the longest job's
        process_ms; it fails as the first job that fails."""
        if len(self._slots) <= 1 or len(frame.detections) <= 1:
            return self.submit(pipeline, frame, delay_s)
        futures = [self.submit(pipeline, dataclasses.replace(frame, detections=[detection]), delay_s)
                   for detection in frame.detections]
        combined = concurrent.futures.Future()
        combined.set_running_or_notify_cancel()
        remaining = [len(futures)]
        lock = threading.Lock()

        def part_done(_):
            with lock:
                remaining[0] -= 1
                if remaining[0]:
                    return
            try:
                results = [future.result() for future in futures]
            except BaseException as error:   # noqa: B902 - the frame fails as its job did
                combined.set_exception(error)
                return
            merged = [detection_result for result in results for detection_result in result.results]
            combined.set_result(dataclasses.replace(results[0], results=merged,
                                                    process_ms=max(r.process_ms for r in results)))
        for future in futures:
            future.add_done_callback(part_done)
        return combined

    def prepare(self, pipeline) -> concurrent.futures.Future:
        """Build ``pipeline`` in every worker, one worker at a time (the others keep solving
        with what they have); a Future resolved when all have it (PipelineBuildError if a
        worker could not build it)."""
        spec = spec_of(pipeline)
        with self._condition:
            if self.closed:
                raise RuntimeError('the solver processes are stopped')
            preparation = _Preparation(len(self._slots))
            self._preparations = [p for p in self._preparations if not p.future.done()] + [preparation]
            if self._prepared is None or spec.generation > self._prepared.generation:
                self._prepared = spec
            for slot in self._slots:
                slot.builds.append((spec, preparation))
            self._condition.notify_all()
        return preparation.future

    def prime(self, pipeline) -> list:
        """Compatibility: :meth:`prepare` as a list of one Future."""
        return [self.prepare(pipeline)]

    def pids(self) -> list:
        return [slot.pid for slot in self._slots if slot.pid is not None]

    def blas_threads(self) -> list:
        """Per live worker, {OpenBLAS library: threads} as the worker last reported it."""
        return [dict(slot.blas) for slot in self._slots if slot.pid is not None]

    def alive(self) -> int:
        return sum(1 for slot in self._slots if slot.process is not None and slot.process.is_alive())

    def shutdown(self, timeout_s: float = 2.0) -> None:
        """Stop now: pending jobs are cancelled, workers killed (a solve in progress is not
        waited for), the slot threads joined."""
        with self._condition:
            self.closed = True
            jobs, self._jobs = list(self._jobs), collections.deque()
            preparations, self._preparations = self._preparations, []
            self._condition.notify_all()
        self.closed_event.set()
        for future, *_ in jobs:
            future.cancel()
        for preparation in preparations:
            preparation.cancel()
        for slot in self._slots:
            slot.kill()
        if threading.current_thread() in [slot.thread for slot in self._slots]:
            return
        deadline = time.monotonic() + timeout_s
        for slot in self._slots:
            slot.thread.join(max(0.0, deadline - time.monotonic()))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.shutdown()
