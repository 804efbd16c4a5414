"""Smooth car streams played into the running node at their real rate (bench_streams.py --node).

The node is the real ShapeEstimatorNode as its own process (bench_node_rate.NodeProcess: the
shipped config/params.yaml plus overrides), PointCloud2 input whose detection ids are the
stream's per-frame ids (no persistent ids: the node's tracker associates), intrinsics as
parameters, and background certification on (``background_certify_evaluations``). One node
process per setting and outlier rate; its streams follow each other with a pause longer than
the tracker's coast, so that no track outlives its stream.

Per frame: the send time (monotonic, just before publish) and the arrival of its
~/estimates message (the typed ShapeEstimateArray, matched by header stamp); per detection the
entry of that message (matched by index = detection id) and, when one arrives, the entry of
~/certified for the same stamp and index (a background certificate of that frame).
"""
from __future__ import annotations

import tempfile
import time

import numpy as np

from bench.bench_node_rate import NodeProcess, Participant, health_values
from bench.common import send_paced

NODE = 'bench_streams_estimator'
STARTUP_TIMEOUT_S = 60.0
DRAIN_TIMEOUT_S = 10.0          # after a stream's last frame, for its answers
CERTIFICATE_WAIT_S = 2.0        # then for the background certificate of its last frames
PAUSE_S = 1.5                   # between streams: longer than the tracker's max_coast_s (1 s)


class StreamPeer(Participant):
    """The benchmark's participant: the keypoint publisher (sensor-data QoS, as a detector) and
    reliable subscribers to the node's ~/estimates, ~/certified and /diagnostics."""

    def __init__(self, name: str = NODE):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile, qos_profile_sensor_data
        from sensor_msgs.msg import PointCloud2

        from msg_adapters import typed
        super().__init__('bench_streams_peer')
        self.name = name
        self.estimates = {}        # stamp ns -> (arrival, message)
        self.certified = {}        # (stamp ns, index) -> (arrival, entry)
        self.health = []           # (stamp ns, values) of our node
        reliable = QoSProfile(depth=200)
        estimate_type = typed.message_type()
        self.node.create_subscription(estimate_type, f'/{name}/estimates', self._on_estimates, reliable)
        self.node.create_subscription(estimate_type, f'/{name}/certified', self._on_certified, reliable)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, reliable)
        self.publisher = self.node.create_publisher(PointCloud2, f'/{name}/keypoints', qos_profile_sensor_data)
        self.start()

    def _on_estimates(self, message):
        from msg_adapters.typed import stamp_ns_of
        now = time.monotonic()
        with self.lock:
            self.estimates.setdefault(stamp_ns_of(message.header), (now, message))

    def _on_certified(self, message):
        from msg_adapters.typed import stamp_ns_of
        now = time.monotonic()
        with self.lock:
            for entry in message.estimates:
                self.certified.setdefault((stamp_ns_of(message.header), int(entry.index)), (now, entry))

    def _on_diagnostics(self, message):
        from msg_adapters.typed import stamp_ns_of
        with self.lock:
            for status in message.status:
                if status.name == f'/{self.name}: health':
                    self.health.append((stamp_ns_of(message.header), health_values(status)))

    def latest_health(self) -> dict | None:
        with self.lock:
            return self.health[-1][1] if self.health else None

    def wait_for_node(self, timeout_s: float, topics=('estimates', 'certified')) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (self.publisher.get_subscription_count() >= 1
                    and all(self.node.count_publishers(f'/{self.name}/{t}') >= 1 for t in topics)
                    and self.latest_health() is not None):
                time.sleep(1.0)   # our subscriptions matched by the node's publishers too
                return True
            time.sleep(0.05)
        return False


class NodeSession:
    """One node process with its overrides; :meth:`play` sends a stream at its real rate and
    returns what came back."""

    def __init__(self, peer: StreamPeer, env: dict, overrides: dict, categories):
        self.peer, self.env, self.overrides, self.categories = peer, env, overrides, list(categories)
        self._directory = tempfile.TemporaryDirectory(prefix='bench_streams_')
        self.node = NodeProcess(env, overrides, self._directory.name, name=peer.name)
        self.log_tail = ''
        self.exit_code = None

    def __enter__(self) -> 'NodeSession':
        self.node.start()
        topics = ('estimates', 'certified') if self.overrides.get('background_certify_evaluations') else ('estimates',)
        if not self.peer.wait_for_node(STARTUP_TIMEOUT_S, topics) or not self.node.running():
            log = self.node.log()
            self.__exit__(None, None, None)
            raise RuntimeError(f'node did not come up within {STARTUP_TIMEOUT_S:g} s; its log:\n{log[-4000:]}')
        return self

    def __exit__(self, *exc):
        self.exit_code = self.node.stop()
        log = self.node.log()
        self.tracebacks = log.count('Traceback')
        self.log_tail = log[-4000:] if (self.exit_code or self.tracebacks) else ''
        self._directory.cleanup()

    def play(self, stream, category: str) -> dict:
        """Every frame of ``stream`` published at its stamp's offset from now; then the drain.
        Returns {frame index: dict(stamp_ns, sent, arrival, message)} and the certificates
        received for the stream's frames {(stamp_ns, index): (arrival, entry)}."""
        from msg_adapters.keypoints import point_cloud2_from_frame
        from bench.bench_streams import stream_frame
        base_ns = time.time_ns() + 200_000_000
        messages = [(frame, base_ns + int(round(frame.time_s * 1e9))) for frame in stream.frames]
        messages = [(frame, stamp, point_cloud2_from_frame(stream_frame(frame, category, stamp), self.categories))
                    for frame, stamp in messages]
        sent = {}

        def send(i):
            frame, stamp, message = messages[i]
            sent[frame.index] = (stamp, time.monotonic())
            self.peer.publisher.publish(message)
        _, late = send_paced([frame.time_s for frame, _, _ in messages], 1.0 / stream.config.rate_hz, send,
                             lead_s=0.2)
        stamps = {stamp for stamp, _ in sent.values()}
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while time.monotonic() < deadline:
            with self.peer.lock:
                if stamps <= set(self.peer.estimates):
                    break
            time.sleep(0.05)
        time.sleep(CERTIFICATE_WAIT_S)
        with self.peer.lock:
            estimates = {s: v for s, v in self.peer.estimates.items() if s in stamps}
            certified = {k: v for k, v in self.peer.certified.items() if k[0] in stamps}
        frames = {index: dict(stamp_ns=stamp, sent=send_time, arrival=estimates.get(stamp, (None, None))[0],
                              message=estimates.get(stamp, (None, None))[1])
                  for index, (stamp, send_time) in sent.items()}
        time.sleep(PAUSE_S)
        return {'frames': frames, 'certified': certified, 'sent_late': late}


def outcomes_of(message, certified: dict, stamp_ns: int, outcome_type) -> list:
    """DetectionOutcome per entry of a ShapeEstimateArray; ``certified`` the ~/certified
    entries by (stamp, index)."""
    from msg_adapters.typed import pose_of
    outcomes = []
    for entry in message.estimates:
        index = int(entry.index)
        background = certified.get((stamp_ns, index))
        certificate = background[1].certificate if background is not None else entry.certificate
        common = dict(index=index, track_id=str(entry.track_id) or None, solve_ms=float(entry.solve_time) * 1e3,
                      fused_coefficients=(np.asarray(entry.fused_coefficients, dtype=float)
                                          if len(entry.fused_coefficients) else None),
                      certified=bool(entry.certificate.certified) or (background is not None
                                                                     and bool(certificate.certified)),
                      certificate_gap=float(certificate.relative_gap))
        if int(entry.level) >= 2:
            outcomes.append(outcome_type(error=str(entry.message) or 'error', **common))
            continue
        rotation, position = pose_of(entry.pose)
        fused_pose = pose_of(entry.fused_pose) if entry.fused_pose_valid else (None, None)
        outcomes.append(outcome_type(
            rotation=rotation, position=position, fused_position=fused_pose[1],
            coefficients=np.asarray(entry.coefficients, dtype=float),
            suspect=str(entry.message) if int(entry.level) == 1 else '', **common))
    return outcomes
