"""``gcs eval --euroc DIR`` and ``gcs export --euroc DIR``: the EuRoC MAV dataset's layout
(:mod:`gcs.record.euroc`) through the station's pipeline, and a flight written in it.

A dataset has no known target, so the EKF runs as monocular VIO whose scale only the IMU gives,
from the first row on (the dataset's drone is already flying). Its W is fixed by the filter's
start (position zero, W's z up, W's x along the camera's axis seen from above); the ground truth
is taken into that W at the first scored frame (the rotation about the vertical and the
translation that put the truth's camera axis and position on the filter's there), so that the
unaligned figures mean what they mean for ``gcs eval``: the error grown since the start. The
report adds the Sim(3)-aligned ATE and its scale, as the VIO literature scores such an estimator.

``gcs export --euroc DIR`` flies a scenario in lock-step without the known target (or takes a
recording) and writes what the station received from the first state in the air on: the frames
the decoder gave, the IMU samples, the simulator's truth as ground truth, and ``sensor.yaml``
files with the config's camera and IMU. Evaluating that folder gives the flight's own figures:
the same inputs in the same order (``cam0/received.csv`` keeps when each frame reached the
station).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from gcs.config import Config
from gcs.errors import EvalError
from gcs.eval.offline import LockstepFeed, Progress, print_result, progress_printer
from gcs.eval.scoring import EvalRun, report
from gcs.geometry import quat_to_rotation, rotation_to_quat
from gcs.messages import DroneState
from gcs.pipeline import Pipeline
from gcs.record.euroc import EurocDataset, EurocWriter, open_euroc
from gcs.slam.lifecycle import AIRBORNE


def evaluate_euroc(directory: str | Path, config: Config, duration_s: float | None = None,
                   progress: Progress | None = None) -> tuple[EvalRun | None, dict, EurocDataset]:
    """Run the pipeline over a dataset folder in lock-step.

    Args:
        directory: the folder (``DIR/mav0/...``).
        config: the options; the dataset's camera and IMU noise replace the config's.
        duration_s: only the first seconds; ``None``: all of it.
        progress: called with (seconds done, seconds in all).

    Returns:
        ``(run, figures, dataset)``: the scored run (``None`` without ground truth), what the
        filter did (with ``evaluated_s``, the seconds of the dataset it ran over), and the dataset.

    Raises:
        RecordingError: not a dataset folder (:func:`gcs.record.euroc.open_euroc`).
    """
    dataset = open_euroc(directory)
    until = dataset.duration_s if duration_s is None else min(duration_s, dataset.duration_s)
    config = dataset.config(config)
    feed = LockstepFeed(Pipeline(config, target_corners_W=None))
    for entry in dataset.timeline(until_s=until):
        for item in dataset.items(entry):
            feed.feed(item)
        if progress is not None:
            progress(entry.t_s, until)
    figures = {**feed.figures(until, dataset.stats.describe()), "evaluated_s": round(until, 3)}
    rows = feed.recorder.rows
    start = _start(rows, config)
    if start is None:
        return None, figures, dataset
    run = feed.run(f"euroc:{Path(directory).resolve().name}", until, start, known_target=False)
    return dataclasses.replace(run, start="aligned at the first frame"), figures, dataset


def _start(rows: dict, config: Config) -> tuple | None:
    """The ``(R, t, q)`` that takes the truth into the filter's W (module docstring), from the
    first row with both, or ``None`` when there is no such row."""
    axis_B = np.array(config.camera.R_BC)[:, 2]  # the camera's optical axis in B
    for p_truth, q_truth, p_ekf, q_ekf in zip(rows["truth_p"], rows["truth_q"], rows["ekf_p"], rows["ekf_q"]):
        if not np.all(np.isfinite(q_ekf)):
            continue
        truth_axis, ekf_axis = quat_to_rotation(q_truth) @ axis_B, quat_to_rotation(q_ekf) @ axis_B
        yaw = math.atan2(ekf_axis[1], ekf_axis[0]) - math.atan2(truth_axis[1], truth_axis[0])
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return R, np.asarray(p_ekf) - R @ np.asarray(p_truth), rotation_to_quat(R)
    return None


def main(args, config: Config) -> int:
    """``gcs eval --euroc DIR``: the report of a dataset (one JSON object with ``--json``)."""
    if args.file or args.live or args.scenario or args.seed is not None or args.record or args.plot or args.tum:
        raise EvalError("--euroc DIR takes no FILE, --live, --scenario, --seed, --record, --plot or --tum")
    run, figures, dataset = evaluate_euroc(args.euroc, config, args.duration, progress_printer(args.euroc))
    result = {"dataset": str(dataset.root), "duration_s": round(dataset.duration_s, 3), **figures}
    if run is not None:
        result["report"] = report(run)
    print_result(result, run, f"{dataset.root}: {figures['evaluated_s']:.1f} of {dataset.duration_s:.1f} s, "
                 f"{figures['frames']} frames, "
                 f"{figures['damage']}; replayed in {figures['wall_s']:.1f} s ({figures['realtime_factor']}× real time)",
                 args.json)
    return 0


# -------------------------------------------------------------------------------------------------
# Export


def export_recording(recording: str | Path, directory: str | Path, config: Config | None = None) -> dict:
    """Write a recording's inputs, from the first state in the air on, as a dataset folder.

    Raises:
        RecordingError: not a recording, or the folder cannot be written.
    """
    from gcs.record.recording import RecordedDrone, inspect_recording, raw_events

    info = inspect_recording(recording)
    config = config or info.config or Config()
    writer = EurocWriter(directory, config.camera, config.imu)
    drone, airborne = RecordedDrone(config.ardrone.full_navdata), False
    try:
        for event in raw_events(recording):
            for item in drone.feed(event):
                airborne = airborne or (isinstance(item, DroneState) and item.flight_state in AIRBORNE)
                if airborne:
                    writer.add(item)
    finally:
        written = writer.close()
    return {"recording": str(recording), **written}


def export_main(args) -> int:
    """``gcs export --euroc DIR [FILE]``: a flight (flown now, or a recording) as a dataset."""
    from gcs import config as gcs_config
    from gcs.eval.run import fly

    config = gcs_config.load(args.config)

    if args.file is not None:
        if args.scenario or args.seed is not None:
            raise EvalError("a recording is exported as it is: FILE takes no --scenario or --seed")
        written = export_recording(args.file, args.euroc, None if args.config is None else config)
    else:
        scenario = args.scenario or config.sim.scenario
        seed = config.sim.seed if args.seed is None else args.seed
        with tempfile.TemporaryDirectory(prefix="gcs-export-") as scratch:
            recording = Path(scratch) / "flight.mcap"
            print(f"gcs: flying {scenario} seed {seed} for {args.duration:g} s in lock-step", file=sys.stderr,
                  flush=True)
            fly(config, scenario, seed, args.duration, wait_s=args.wait, place_start=False, target=False,
                record=recording)
            written = export_recording(recording, args.euroc, config)
        written = {**written, "recording": None, "scenario": scenario, "seed": seed}
    if args.json:
        print(json.dumps(written))
    else:
        print(f"{written['directory']}: {written['frames']} frames, {written['imu']} IMU rows, "
              f"{written['truth']} ground-truth rows")
    return 0


__all__ = ["evaluate_euroc", "export_main", "export_recording", "main"]
