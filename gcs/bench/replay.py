"""``gcs bench replay``: how much faster than real time a recording goes through the full pipeline.

A flight of ``--seconds`` is recorded once in lock-step (corridor, seed from the config, as ``gcs eval
--record`` records one, into a temporary file), then evaluated ``--runs`` times with ``gcs eval
FILE``'s code: the H.264 decoded again, vision and the estimators on every frame, in one process.
``realtime_factor`` is the recording's duration over the wall time of one evaluation (median of
the runs; goal ≥ 2, aim 5); ``cpu_realtime_factor`` the same over the process's CPU time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from gcs.bench.common import cpu_name
from gcs.config import load
from gcs.eval.offline import evaluate_recording
from gcs.eval.run import fly

GOAL_FACTOR = 2.0
AIM_FACTOR = 5.0


def bench_replay(config, seconds: float, runs: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="gcs-bench-replay-") as folder:
        path = Path(folder) / "flight.mcap"
        fly(config, "corridor", config.sim.seed, seconds, record=path)
        size = path.stat().st_size
        walls, cpus, frames = [], [], 0
        for _ in range(runs):
            started, started_cpu = time.perf_counter(), time.process_time()
            _, figures, info = evaluate_recording(path, config)
            walls.append(time.perf_counter() - started)
            cpus.append(time.process_time() - started_cpu)
            frames = figures["frames"]
    wall, cpu = statistics.median(walls), statistics.median(cpus)
    return {
        "recording_s": round(info.duration_s, 3), "recording_mb": round(size / 1e6, 2), "frames": frames,
        "runs": runs, "wall_s_median": round(wall, 3), "cpu_s_median": round(cpu, 3),
        "realtime_factor": round(info.duration_s / wall, 3), "cpu_realtime_factor": round(info.duration_s / cpu, 3),
        "ms_per_frame": round(1000 * wall / max(frames, 1), 3), "goal_factor": GOAL_FACTOR, "aim_factor": AIM_FACTOR,
        "cpu": cpu_name(),
    }


def main(args: argparse.Namespace) -> int:
    result = bench_replay(load(args.config), args.seconds, max(1, args.runs))
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"a {result['recording_s']:.0f} s recording ({result['recording_mb']} MB, {result['frames']} frames) through "
          f"the full pipeline: {result['realtime_factor']}× real time (goal ≥ {GOAL_FACTOR:g}, aim {AIM_FACTOR:g}); "
          f"{result['ms_per_frame']} ms a frame; median of {result['runs']} on {result['cpu']}")
    return 0
