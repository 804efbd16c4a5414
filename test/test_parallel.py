"""shape_estimator.parallel: frames solved in worker processes give the in-process results,
follow parameter changes, survive a worker that dies (only its own frame is lost), and the
workers use one BLAS thread each whatever the environment says."""
import os
import signal
import time
from dataclasses import replace

import numpy as np
import pytest

from shape_estimator.detections import Detection, Frame
from shape_estimator.models import BasisModel
from shape_estimator.parallel import BLAS_THREAD_VARIABLES, PipelineBuildError, ProcessPool, WorkerDied
from shape_estimator.pipeline import EstimationPipeline, PipelineConfig
from shape_estimator.synth import SceneConfig, generate_scene

RNG = np.random.default_rng(0)
BASE = RNG.uniform(-1.0, 1.0, size=(12, 3))
TOY = BasisModel(name='toy', units='m', keypoint_names=tuple(f'k{i}' for i in range(12)),
                 shapes=BASE[None] + 0.3 * RNG.normal(size=(3, 12, 3)))


def frames(count, seed=0):
    out = []
    for i in range(count):
        scene = generate_scene(TOY, SceneConfig(camera='weak', noise_px=0.5), seed + i)
        out.append(Frame(i, 'cam', [Detection.create('toy', scene.keypoints, scene.weights, 0)]))
    return out


@pytest.fixture(scope='module')
def pool():
    workers = ProcessPool(2)
    workers.warm_up()
    yield workers
    workers.shutdown()


def test_worker_results_equal_the_in_process_results(pool):
    pipeline = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='shape_sharp', noise_bound=3.0))
    batch = frames(6)
    futures = [pool.submit(pipeline, frame) for frame in batch]
    parallel = [future.result(timeout=120) for future in futures]
    for frame, result in zip(batch, parallel):
        expected = pipeline.process(frame)
        assert result.stamp_ns == frame.stamp_ns
        got, want = result.results[0], expected.results[0]
        assert got.ok and want.ok and got.certified == want.certified
        np.testing.assert_allclose(got.estimate.rotation, want.estimate.rotation, atol=1e-9)
        np.testing.assert_allclose(got.estimate.coefficients, want.estimate.coefficients, rtol=1e-9, atol=1e-12)


def test_a_split_frame_gives_the_whole_frame_results_in_its_order(pool):
    """submit_split deals a frame's detections over the workers: the same results, in the
    frame's order, as the frame solved in one piece (a rejected detection among them too)."""
    pipeline = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='shape_sharp', noise_bound=3.0))
    detections = [replace(f.detections[0], index=10 + i) for i, f in enumerate(frames(5, seed=40))]
    detections[3] = Detection.create('toy', np.full((12, 2), np.nan), np.ones(12), 13)
    frame = Frame(7, 'cam', detections)
    split = pool.submit_split(pipeline, frame).result(timeout=120)
    whole = pipeline.process(frame)
    assert split.stamp_ns == 7 and split.frame_id == 'cam'
    assert [r.index for r in split.results] == [10, 11, 12, 13, 14]
    for got, want in zip(split.results, whole.results):
        assert got.ok == want.ok and got.error == want.error
        if want.ok:
            np.testing.assert_allclose(got.estimate.rotation, want.estimate.rotation, atol=1e-9)
            np.testing.assert_allclose(got.coefficients, want.coefficients, rtol=1e-9, atol=1e-12)
    single = pool.submit_split(pipeline, Frame(8, 'cam', detections[:1])).result(timeout=120)
    np.testing.assert_allclose(single.results[0].estimate.rotation, whole.results[0].estimate.rotation, atol=1e-9)


def test_a_new_pipeline_reaches_the_workers(pool):
    frame = frames(1, seed=20)[0]
    certified = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='shape_star'))
    local = certified.reconfigured(solver='altern')
    first = pool.submit(certified, frame).result(timeout=120).results[0]
    second = pool.submit(local, frame).result(timeout=120).results[0]
    assert first.certified and not second.certified
    assert 'altern' in second.estimate.solver
    # and back: the first pipeline is still known (workers keep a few)
    assert pool.submit(certified, frame).result(timeout=120).results[0].certified


def test_a_dead_worker_fails_only_its_frame_and_is_replaced(pool):
    pipeline = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='shape_star'))
    pool.prepare(pipeline).result(timeout=120)
    restarts = pool.restarts
    slow = [pool.submit(pipeline, frame, delay_s=2.0) for frame in frames(2, seed=25)]
    time.sleep(0.7)                                   # one frame in each worker
    victim = pool.pids()[0]
    os.kill(victim, signal.SIGKILL)                   # e.g. the OOM killer
    outcomes = []
    for future in slow:
        try:
            outcomes.append(future.result(timeout=120).results[0].certified)
        except WorkerDied as error:
            outcomes.append(str(error))
    assert sum(o is True for o in outcomes) == 1, outcomes
    died = [o for o in outcomes if o is not True][0]
    assert f'solver process {victim} died (killed by SIGKILL)' in died, died
    # An idle worker killed: nothing is lost, the next frames are solved.
    deadline = time.monotonic() + 60
    while len(pool.pids()) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    os.kill(pool.pids()[1], signal.SIGKILL)
    time.sleep(0.2)
    results = [pool.submit(pipeline, frame).result(timeout=120) for frame in frames(4, seed=30)]
    assert all(r.results[0].certified for r in results)
    assert pool.restarts == restarts + 2


def test_processes_must_be_positive():
    with pytest.raises(ValueError):
        ProcessPool(0)


def test_prepare_builds_the_pipeline_in_every_worker(pool):
    pipeline = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='shape_star', gap_tolerance=2e-3))
    assert pool.prepare(pipeline).result(timeout=120) is None
    result = pool.submit(pipeline, frames(1, seed=40)[0]).result(timeout=120).results[0]
    assert result.certified and result.estimate.certificate.gap_tolerance == 2e-3
    # A spec the workers cannot build: the reason comes back.
    from shape_estimator.parallel import PipelineSpec
    bad = PipelineSpec({'toy': TOY}, PipelineConfig(solver='bnb_l1', alpha=1.0))
    with pytest.raises(PipelineBuildError, match='alpha'):
        pool.prepare(bad).result(timeout=120)


def test_workers_use_one_blas_thread_whatever_the_environment(monkeypatch):
    for name in BLAS_THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)      # OpenBLAS would start one thread per core
    workers = ProcessPool(1)
    try:
        workers.warm_up()
        pipeline = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='shape_star'))
        workers.submit(pipeline, frames(1)[0]).result(timeout=120)       # scipy and SCS loaded too
        counts, = workers.blas_threads()
        assert len(counts) >= 2 and set(counts.values()) == {1}, counts
        assert not any(name in os.environ for name in BLAS_THREAD_VARIABLES)   # the caller's is untouched
    finally:
        workers.shutdown()


def test_shutdown_does_not_wait_for_a_solve():
    workers = ProcessPool(1)
    workers.warm_up()
    pipeline = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='altern'))
    future = workers.submit(pipeline, frames(1)[0], delay_s=30.0)
    time.sleep(0.5)
    pid = workers.pids()[0]
    start = time.monotonic()
    workers.shutdown()
    assert time.monotonic() - start < 3.0
    assert not os.path.exists(f'/proc/{pid}') or open(f'/proc/{pid}/stat').read().split(')')[1].split()[0] == 'Z'
    with pytest.raises((WorkerDied, Exception)):
        future.result(timeout=5)
