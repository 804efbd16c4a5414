"""Probe (not a product feature): a known road plane as a prior on the fused frames' poses.

Runs bench_streams' in-process streams with the tracker given the road (camera height, pitch)
exactly and with a mount error, and prints the fused / single shape error ratios.

    PYTHONPATH=. .venv/bin/python bench/probe_ground_prior.py SETTING RATE STREAMS
"""
import sys

import bench.bench_streams as streams_bench
from shape_estimator.camera import GroundPlane
from shape_estimator.pipeline import EstimationPipeline
from shape_estimator.synth import StreamConfig
from shape_estimator.tracking import TrackerConfig

CASES = [None, (0.05, 1.0, 0.0, 0.0), (0.05, 1.0, 0.05, 0.5), (0.05, 1.0, 0.1, 1.0)]   # sigmas, mount errors


def main():
    setting, rate, count = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
    values, _ = streams_bench.shipped_node_parameters()
    models = streams_bench.shipped_models(values)
    intrinsics = StreamConfig(**streams_bench.STREAM_OPTIONS).intrinsics
    pipeline = EstimationPipeline(models, streams_bench.shipped_pipeline_config(values, intrinsics))
    for case in CASES:
        def config(stream, ground, case=case):
            if case is None:
                return TrackerConfig()
            c = stream.config
            return TrackerConfig(ground=GroundPlane.from_mount(c.camera_height_m + case[2], c.camera_pitch_deg + case[3],
                                                               c.camera_roll_deg, case[0], case[1]))
        streams_bench.tracker_config = config
        shape = streams_bench.run_setting(setting, [rate], count, 8.0, 16, models['car'], pipeline, 'car',
                                          ground=True)[rate]['shape']
        print(case, setting, rate, 'fused/single 1 s / 5 s %.2f / %.2f, per car %.2f / %.2f' % (
            shape['fused_1s_over_single'], shape['fused_5s_over_single'],
            shape['fused_1s_over_own_single_per_car'], shape['fused_5s_over_own_single_per_car']), flush=True)


if __name__ == '__main__':
    main()
