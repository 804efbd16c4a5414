"""shape_estimator.parallel: frames solved in worker processes give the in-process results,
follow parameter changes, and survive a worker that dies."""
import concurrent.futures
import os

import numpy as np
import pytest

from shape_estimator.detections import Detection, Frame
from shape_estimator.models import BasisModel
from shape_estimator.parallel import ProcessPool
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


def test_a_new_pipeline_reaches_the_workers(pool):
    frame = frames(1, seed=20)[0]
    certified = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='shape_star'))
    local = certified.reconfigured(solver='altern')
    first = pool.submit(certified, frame).result(timeout=120).results[0]
    second = pool.submit(local, frame).result(timeout=120).results[0]
    assert first.certified and not second.certified
    assert 'altern' in second.estimate.solver


def test_a_dead_worker_is_replaced(pool):
    pipeline = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='shape_star'))
    crash = pool._executor.submit(os._exit, 3)        # a worker dies (e.g. killed by the OOM killer)
    with pytest.raises(concurrent.futures.process.BrokenProcessPool):
        crash.result(timeout=120)
    pool.restart()
    result = pool.submit(pipeline, frames(1, seed=30)[0]).result(timeout=120)
    assert result.results[0].certified


def test_processes_must_be_positive():
    with pytest.raises(ValueError):
        ProcessPool(0)


def test_priming_builds_the_pipeline_in_the_workers(pool):
    pipeline = EstimationPipeline({'toy': TOY}, PipelineConfig(solver='shape_star', gap_tolerance=2e-3))
    primed = pool.prime(pipeline)
    assert len(primed) == pool.processes
    assert all(future.result(timeout=120) is None for future in primed)
    result = pool.submit(pipeline, frames(1, seed=40)[0]).result(timeout=120).results[0]
    assert result.certified and result.estimate.certificate.gap_tolerance == 2e-3
