"""Run-time configuration of the node process over loopback DDS (issue 15, defects 10 and 11):
a parameter change that rebuilds the solvers (Shape*'s relaxation for the car, about a second)
does not block the executor, is still refused synchronously when invalid, and applies once
built; the node started by its entry point sizes the BLAS thread pools of itself and of its
solver processes whatever the environment says."""
import re
import sys
import threading
import time
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PolygonStamped

from msg_adapters.estimates import status_values
from msg_adapters.keypoints import polygon_stamped_from_frame
from ros_testing import REPO_ROOT, TIMEOUT_S, Estimator, TestPeer, toy_model, wait_until
from shape_estimator.detections import Detection, Frame
from shape_estimator.models import load_model, save_model
from shape_estimator.synth import SceneConfig, generate_scene

pytestmark = pytest.mark.ros
CAR_FILE = str(REPO_ROOT / 'config' / 'models' / 'car.yaml')
CAR = load_model(CAR_FILE)
# What the executor may spend in the set-parameters callback (validation, no solver build):
# before the fix it built Shape*'s car relaxation there: 0.51-0.55 s measured here (1.1 s in the issue).
CALLBACK_BUDGET_S = 0.3
# What OpenBLAS, OpenMP and MKL read; unset, OpenBLAS starts one thread per core.
BLAS_THREAD_VARIABLES = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS', 'BLIS_NUM_THREADS',
                         'GOTO_NUM_THREADS')


@pytest.fixture(scope='module')
def peer():
    participant = TestPeer('test_node_reconfigure_peer')
    yield participant
    participant.close()


def car_message(stamp_ns, seed=0):
    scene = generate_scene(CAR, SceneConfig(camera='weak'), seed)
    return polygon_stamped_from_frame(Frame(stamp_ns, 'cam', [Detection.create('car', scene.keypoints,
                                                                                  scene.weights, 0)]))


@pytest.mark.parametrize('processes', [2, 0])
def test_a_solver_rebuild_does_not_block_the_executor(peer, processes):
    estimator = Estimator(peer, f'reconfigure_{processes}', PolygonStamped, dict(
        input_type='polygon_stamped', categories=['car'], model_files=[CAR_FILE], default_category='car',
        solver='altern', solver_processes=processes))
    try:
        certificates, *_ = estimator.send(car_message(1))
        assert status_values(certificates.status[0])['solver'] == 'altern'
        # The peer's service clients are made (and matched) before anything is timed.
        estimator.get('solver')
        estimator.set(solver='altern')                         # the same value: nothing to rebuild
        # Meanwhile another client asks the node for a parameter every 50 ms.
        latencies, stop = [], threading.Event()

        def ping():
            while not stop.is_set():
                start = time.monotonic()
                estimator.get('solver')
                latencies.append(time.monotonic() - start)
                time.sleep(0.05)
        pinger = threading.Thread(target=ping, daemon=True)
        pinger.start()
        time.sleep(0.3)
        start = time.monotonic()
        result, = estimator.set(solver='shape_star')           # builds the car's relaxation (K = 12)
        set_s = time.monotonic() - start
        time.sleep(2.0)
        stop.set()
        pinger.join(10.0)
        assert result.successful, result.reason
        assert set_s < CALLBACK_BUDGET_S, f'set_parameters took {set_s:.2f} s'
        assert latencies and max(latencies) < CALLBACK_BUDGET_S, f'get_parameters up to {max(latencies):.2f} s'
        callback = re.search(r'parameters changed \(solver=shape_star\) in ([0-9.]+) ms', estimator.process.log())
        print(f'\nsolver_processes={processes}: set_parameters {1e3 * set_s:.0f} ms (callback '
              f'{callback.group(1) if callback else "?"} ms), get_parameters max {1e3 * max(latencies):.0f} ms '
              f'over {len(latencies)} calls', file=sys.stderr)
        # The change applies once built; frames are answered all along.
        deadline = time.monotonic() + TIMEOUT_S
        stamp = 2
        while True:
            certificates, *_ = estimator.send(car_message(stamp, stamp))
            if status_values(certificates.status[0])['solver'] == 'shape_star' or time.monotonic() > deadline:
                break
            stamp += 1
        assert status_values(certificates.status[0])['solver'] == 'shape_star'
        # Invalid values are still refused synchronously, with their reason.
        refused, = estimator.set(solver='magic')
        assert not refused.successful and 'unknown solver' in refused.reason
        refused, = estimator.set(atomically=True, solver='bnb_l1', alpha=1.0)
        assert not refused.successful and 'alpha' in refused.reason, refused.reason
        assert estimator.get('solver', 'alpha') == {'solver': 'shape_star', 'alpha': 0.0}
    finally:
        estimator.process.close()


def test_the_entry_point_sizes_blas_threads_of_node_and_solver_processes(peer, tmp_path):
    toy = tmp_path / 'toy.yaml'
    save_model(toy_model(0), toy)
    entry_point = Path(sys.executable).parent / 'shape_estimator_node'
    assert entry_point.exists(), 'make setup installs the entry point'
    estimator = Estimator(peer, 'reconfigure_blas', PolygonStamped, dict(
        input_type='polygon_stamped', categories=['toy'], model_files=[str(toy)], default_category='toy',
        solver='shape_star', solver_processes=2, diagnostics_period_s=0.5), health=True,
        command=[str(entry_point)], unset_environment=BLAS_THREAD_VARIABLES)
    try:
        scene = generate_scene(toy_model(0), SceneConfig(camera='weak'), 3)
        certificates, *_ = estimator.send(polygon_stamped_from_frame(Frame(1, 'cam', [
            Detection.create('toy', scene.keypoints, scene.weights, 0)])))
        assert certificates.status[0].level == DiagnosticStatus.OK
        assert wait_until(lambda: len(estimator.health_reports()) > 0, 10.0)
        values = status_values(estimator.health_reports()[-1])
        assert values['blas_threads_node'] == '1' and values['blas_threads_workers'] == '1', values
    finally:
        estimator.process.close()
