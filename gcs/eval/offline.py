"""``gcs eval FILE``: a recorded flight through the pipeline again, every frame, as fast as the CPU allows.

The drone's recorded bytes are decoded again at their receive times
(:class:`gcs.record.recording.RecordedDrone`) and fed to the station's own
:class:`~gcs.pipeline.Pipeline` in lock-step, with the recording's own config unless another is
given (to tune the filter on yesterday's flight) and the known target it recorded. Deterministic:
the same recording and config give the same estimates bit for bit. A recording of a simulated
drone carries the truth (in navdata), so it is scored as ``gcs eval`` scores a lock-step run, from
the recorded take-off command on (or from the first frame, without one); a real drone's recording
gets the EKF's figures without errors.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

from gcs.config import Config
from gcs.eval.scoring import EkfRow, EvalRun, Recorder, report
from gcs.eval.text import print_report
from gcs.messages import DroneState, Frame, ImuSample
from gcs.pipeline import Pipeline
from gcs.record.flight import COMMANDS
from gcs.record.mcapfile import McapContents
from gcs.record.recording import RecordedDrone, RecordingInfo, inspect_recording, raw_events

log = logging.getLogger(__name__)

Progress = Callable[[float, float], None]  # (seconds done, seconds in all)


def evaluate_recording(path: str | Path, config: Config | None = None,
                       progress: Progress | None = None) -> tuple[EvalRun | None, dict, RecordingInfo]:
    """Run the pipeline over a recording.

    Returns:
        ``(run, figures, info)``: the scored run (``None`` for a recording without truth), what the
        filter did (frames, phases, ok fraction, the final estimate) and what the file says of itself.

    Raises:
        RecordingError: not a recording (an MCAP file without drone data, or no MCAP at all).
    """
    info = inspect_recording(path)
    config = config or info.config or Config()
    drone = RecordedDrone(config.ardrone.full_navdata)
    feed = LockstepFeed(Pipeline(config, target_corners_W=info.target_corners_W))
    contents = McapContents()
    takeoff_s = math.inf if info.counts.get(COMMANDS) else -math.inf
    for event in raw_events(path, contents):
        if event.topic == COMMANDS:
            if event.data.get("command") == "TakeOff" and takeoff_s == math.inf:
                takeoff_s = event.t_s
            continue
        for item in drone.feed(event):
            feed.feed(item, scored=isinstance(item, Frame) and item.received_s > takeoff_s)
        if progress is not None:
            progress(event.t_s - info.start_s, info.duration_s)
    figures = feed.figures(info.duration_s, contents.stats.describe())
    if not feed.recorder.rows["t"]:
        return None, figures, info
    return (feed.run(info.source, info.duration_s, _start(info), known_target=info.target_corners_W is not None),
            figures, info)


class LockstepFeed:
    """The station's inputs into a lock-step :class:`Pipeline`, one at a time, and each scored
    frame's row (its truth and both estimates) for the report."""

    def __init__(self, pipeline: Pipeline) -> None:
        self.pipeline = pipeline
        self.recorder = Recorder()
        self.frames = self.estimates = 0
        self.last_ekf = None
        self._started = time.perf_counter()

    def feed(self, item: DroneState | ImuSample | Frame, scored: bool = True) -> None:
        """One input; a frame that ``scored`` and has truth in its state gets a row."""
        pipeline = self.pipeline
        if isinstance(item, DroneState):
            pipeline.feed_state(item)
        elif isinstance(item, ImuSample):
            pipeline.feed_imu(item)
        else:
            self.frames += 1
            snapshot = pipeline.feed_frame(item)
            if snapshot is None:
                return
            self.estimates += 1
            self.last_ekf = snapshot.ekf or self.last_ekf
            state = snapshot.state
            if scored and state is not None and state.truth is not None:
                self.recorder.add(snapshot.t_s, state.truth, snapshot.dead_reckoning,
                                  None if snapshot.ekf is None else EkfRow.of(snapshot.ekf), snapshot.estimator_ms,
                                  snapshot.estimator_cpu_ms)

    def figures(self, duration_s: float, damage: str) -> dict:
        """What the filter did: frames, time, errors, the final estimate."""
        wall_s = time.perf_counter() - self._started
        counters = self.pipeline.counters()
        last = self.last_ekf
        return {
            "frames": self.frames, "frames_estimated": self.estimates, "wall_s": round(wall_s, 3),
            "realtime_factor": round(duration_s / wall_s, 3) if wall_s > 0 else None,
            "imu_samples": counters.imu_samples, "errors": counters.errors + counters.estimator_errors,
            "damage": damage,
            "final_ekf": None if last is None else {
                "p_B_in_W_m": [round(float(v), 6) for v in last.p_B_in_W_m], "phase": last.phase.value,
                "status": last.status},
        }

    def run(self, name: str, duration_s: float, start: tuple | None, **extra) -> EvalRun:
        """The scored run (there must be rows)."""
        counters = self.pipeline.counters()
        return self.recorder.run(name, 0, duration_s, time.perf_counter() - self._started, start,
                                 frames_in=counters.frames_in, frames_processed=counters.frames_processed,
                                 frames_estimated=counters.estimator_frames, **extra)


def _start(info: RecordingInfo) -> tuple | None:
    """The placement of a placed start in the recorder's ``(R, t, q)`` form, or ``None``."""
    if info.truth_in_W is None:
        return None
    from gcs.geometry import rotation_to_quat

    R, t = info.truth_in_W
    return R, t, rotation_to_quat(R)


def progress_printer(name: str) -> Progress:
    """Progress on stderr: every whole percent on a terminal, every tenth as lines otherwise."""
    shown = [-1]

    def progress(done: float, total: float) -> None:
        fraction = min(1.0, done / total) if total > 0 else 1.0
        step = int(100 * fraction) if sys.stderr.isatty() else int(10 * fraction)
        if step != shown[0]:
            shown[0] = step
            start, end = ("\r", "") if sys.stderr.isatty() else ("", "\n")
            print(f"{start}{name}: {done:6.1f} of {total:.1f} s ({100 * fraction:3.0f} %)", end=end,
                  file=sys.stderr, flush=True)

    return progress


def print_result(result: dict, run: EvalRun | None, header: str, as_json: bool) -> None:
    """An offline evaluation's result: one JSON object, or the header and the report as text."""
    if sys.stderr.isatty():
        print(file=sys.stderr)  # after the progress line
    if as_json:
        print(json.dumps(result))
        return
    print(header)
    if run is None:
        final = result["final_ekf"]
        print("  no truth in it: the EKF ended " + (f"{final['phase']} at {final['p_B_in_W_m']} m" if final else
                                                   "without an estimate"))
        return
    print_report(result["report"], f"  {run.scenario}")


def main(args, config: Config | None) -> int:
    """``gcs eval FILE``: the report of a recording (one JSON object with ``--json``)."""
    run, figures, info = evaluate_recording(args.file, config, progress_printer(args.file))
    result = {"recording": str(info.path), "source": info.source, "recorded_by": info.version,
              "duration_s": round(info.duration_s, 3), **figures}
    if run is not None:
        result["report"] = report(run)
    print_result(result, run, f"{info.path}: {info.duration_s:.1f} s recorded by gcs {info.version} ({info.source}), "
                 f"{figures['frames']} frames, {figures['damage']}; replayed in {figures['wall_s']:.1f} s "
                 f"({figures['realtime_factor']}× real time)", args.json)
    return 0
