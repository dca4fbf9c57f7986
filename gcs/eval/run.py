"""``gcs eval``: fly a scenario in lock-step and measure the estimators against the truth.

The run (paper §6.2, with the whole drone simulated): :class:`gcs.sim.firmware.Lockstep` drives the
simulated AR.Drone through the station's own protocol code (the commander's AT datagrams, the
decoder's navdata and H.264), and everything it delivers goes through the station's own
:class:`gcs.pipeline.Pipeline` in lock-step: vision, IMU-only dead reckoning and the EKF through its
lifecycle, in the station's order, on every frame. The drone waits ``wait_s`` on the ground, takes
off facing the known target, hovers ``PilotConfig.hover_s`` (the EKF acquires the target), turns
clockwise towards the free path and follows the scenario's ``World.path_W`` (the pilot:
:mod:`gcs.eval.pilot`) until ``duration`` seconds of simulated time after the take-off command
have passed. At every frame the truth and both estimates are recorded and then scored
(:mod:`gcs.eval.scoring`); the truth and the target's corners are expressed in the W of the
drawn start placement. Several scenarios and seeds run in worker processes (:func:`fly_table`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np

from gcs.config import Config
from gcs.errors import EvalError
from gcs.eval import metrics
from gcs.sim.perturb import ideal_world, real_world
from gcs.eval.pilot import PathPilot, PilotConfig, cruise_speed_mps, start_placement
from gcs.eval.scoring import EkfRow, EvalRun, Recorder, frame_nees, report, summarize
from gcs.eval.tum import write_tum
from gcs.messages import FlightState, Hover, Snapshot, TakeOff
from gcs.pipeline import Pipeline
from gcs.sim.firmware import Lockstep, SimDrone
from gcs.sim.world import SCENARIOS

log = logging.getLogger(__name__)

DEFAULT_DURATION_S = 60.0


def fly(config: Config, scenario: str, seed: int, duration_s: float, pilot: PilotConfig | None = None,
        wait_s: float = 0.0, place_start: bool = True, target: bool = True,
        record: str | Path | None = None, ideal: bool = True, frame_rate_hz: float | None = None) -> EvalRun:
    """Fly one evaluation run in lock-step through the station's pipeline (module doc).

    Args:
        config: every option (camera, IMU noise, dynamics, EKF, ...).
        scenario: one of :data:`gcs.sim.world.SCENARIOS`.
        seed: the world's, renderer's and IMU's seed.
        duration_s: simulated time from the take-off command [s], > 0.
        pilot: the flight; defaults when ``None``.
        wait_s: simulated time on the ground before the take-off command [s] (frames then are
            processed, not recorded).
        place_start: draw the drone's true start from the filter's start prior (module doc);
            False starts it exactly at W's origin, as ``gcs serve``'s simulated drone does.
        record: write the flight to this MCAP file as the station records one (the drone's bytes,
            the commands, what the pipeline made of each frame), on the simulator's clock; the
            start placement goes into its metadata, so that ``gcs eval FILE`` scores it alike.
        target: give the EKF the known target's corners; False runs it as monocular VIO (the
            board is still on the wall, as texture), and the pilot leaves the hover after
            ``PilotConfig.hover_s`` with nothing to wait for.
        ideal: the simulated drone is exactly the filter's model (``config.imu``,
            ``config.camera``); False flies the real-drone plant (``config.plant``,
            ``config.plant_camera``, navdata losses) with the filter's calibration drawn round it
            per seed (:func:`gcs.sim.perturb.real_world`). The run's ``draws`` say which.
        frame_rate_hz: the station takes frames at this rate at most, dropping the others before
            the pipeline, as a station short of CPU keeps the latest frame (``None``: every frame
            of the camera's ``fps``).

    Raises:
        EvalError: a non-positive duration or frame rate, a negative wait, or a run without a
            single frame.
        SimError: an unknown scenario.
        RecordingError: the recording cannot be written.
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise EvalError(f"duration must be a positive number of seconds, got {duration_s!r}")
    if not (math.isfinite(wait_s) and wait_s >= 0):
        raise EvalError(f"the wait on the ground must be ≥ 0 s, got {wait_s!r}")
    if frame_rate_hz is not None and not (math.isfinite(frame_rate_hz) and frame_rate_hz > 0):
        raise EvalError(f"the frame rate must be a positive number of frames per second, got {frame_rate_hz!r}")
    pilot = pilot or PilotConfig()
    started = time.perf_counter()
    world = ideal_world(config) if ideal else real_world(config, seed)
    config = world.filter_config  # from here on, what the station knows
    drone = SimDrone(world.sim_config, scenario, seed, plant=world.real)
    path_length = metrics.path_length_m(drone.world.path_W)
    navigator = PathPilot(drone.world.path_W, pilot, config.drone.euler_angle_max_rad, config.dynamics.drag_per_s,
                          cruise_speed_mps(path_length, duration_s, pilot))
    start = start_placement(config, drone.seed) if place_start else None
    corners = drone.world.target_corners_W
    target_W = corners if start is None else metrics.apply_alignment(corners, *start[:2])
    flight = None
    if record is not None:
        from gcs.record.flight import FlightRecorder  # only when recording

        flight = FlightRecorder(record, source="sim", config=config, target_corners_W=target_W if target else None,
                                clock=lambda: drone.t_s, truth_in_W=None if start is None else start[:2])
        flight.start()
    lockstep = Lockstep(drone, video=True, tap=flight)
    pipeline = Pipeline(config, target_corners_W=target_W if target else None,
                        sinks=[] if flight is None else [flight.snapshot])
    recorder = Recorder()
    # A frame is kept once 1/rate has passed since the last kept, give or take half a camera period.
    min_frame_gap_s = 0.0 if frame_rate_hz is None else 1.0 / frame_rate_hz - 0.5 / config.camera.fps
    last_frame_s = -math.inf

    def send(command) -> None:
        lockstep.send(command)
        if flight is not None:
            flight.command_message(command, "autopilot")

    def feed(step) -> Snapshot | None:
        nonlocal last_frame_s
        if step.state is not None:
            pipeline.feed_state(step.state)
        if step.imu is not None:
            pipeline.feed_imu(step.imu)
        if step.frame is None or step.frame.t_s - last_frame_s < min_frame_gap_s:
            return None
        last_frame_s = step.frame.t_s
        return pipeline.feed_frame(step.frame)

    for step in lockstep.run(wait_s):
        feed(step)
    send(TakeOff())
    hover_since: float | None = None
    last_ekf = None
    for step in lockstep.run(duration_s):
        snapshot = feed(step)
        if snapshot is not None and snapshot.ekf is not None:
            last_ekf = snapshot.ekf
        if snapshot is None or snapshot.state is None or snapshot.state.truth is None:
            continue
        state, truth = snapshot.state, snapshot.state.truth
        recorder.add(snapshot.t_s, truth, snapshot.dead_reckoning, None if snapshot.ekf is None else EkfRow.of(snapshot.ekf),
                     snapshot.estimator_ms, snapshot.estimator_cpu_ms)
        if hover_since is None and state.flight_state == FlightState.HOVERING:
            hover_since = snapshot.t_s
        ready = recorder.target_acquired_s is not None or not target
        hovered = -1.0 if hover_since is None else snapshot.t_s - hover_since
        if recorder.collided:
            send(Hover())
        elif hovered >= pilot.hover_max_s or (hovered >= pilot.hover_s and ready):
            send(navigator.command(truth))
    if flight is not None:
        flight.stop()
    if target and recorder.target_acquired_s is None:
        log.warning("%s seed %d: the EKF never acquired the known target", scenario, seed)
    counters = pipeline.counters()
    draws = dict(world.draws)
    if world.real:
        draws["imu_unit"] = drone.imu.unit.as_dict()
        draws["navdata_lost"] = lockstep.navdata_loss.lost
        draws["navdata_gaps"] = lockstep.navdata_loss.gaps
        draws["video_frames_lost"] = lockstep.video_loss.lost
        if last_ekf is not None:  # what the filter made of the drawn clock offset, at the end
            # as time_offset_error_s: beyond the plant's nominal offset (filter_config.plant is the nominal plant)
            draws["time_offset_estimate_s"] = round(last_ekf.camera_time_offset_s - config.plant.camera_time_offset_s, 5)
            draws["time_offset_estimate_sigma_s"] = round(last_ekf.camera_time_offset_sigma_s, 5)
            # and of the IMU unit, in the unit's terms (imu_unit): its scale factors 1/(1 + s) and
            # the gyro's misalignment, each with its σ
            s, sigma = last_ekf.imu_calibration, last_ekf.imu_calibration_sigma
            draws["imu_estimate"] = {
                "accel_scale": [round(float(1.0 / (1.0 + x)), 6) for x in s[0:3]],
                "gyro_scale": [round(float(1.0 / (1.0 + x)), 6) for x in s[3:6]],
                "gyro_misalignment_rad": [round(float(x), 6) for x in s[6:9]],
                "sigma": [round(float(x), 6) for x in sigma],
            }
    return dataclasses.replace(recorder.run(drone.scenario, drone.seed, duration_s, time.perf_counter() - started, start,
                        legs=navigator.legs, cruise_mps=navigator.cruise_mps, frames_in=counters.frames_in,
                        frames_processed=counters.frames_processed, frames_estimated=counters.estimator_frames,
                        known_target=target), draws=draws)


def tum_paths(path: str | Path) -> dict[str, Path]:
    """Where ``--tum FILE`` writes: the EKF at FILE, the truth and IMU-only beside it.

    ``traj.tum`` gives ``traj.tum`` (EKF), ``traj.truth.tum`` and ``traj.imu.tum``; a name
    without a suffix gets ``.truth`` and ``.imu`` appended.
    """
    file = Path(path)
    suffix = file.suffix
    stem = file.with_suffix("") if suffix else file
    return {
        "ekf": file,
        "truth": stem.with_name(stem.name + ".truth" + suffix),
        "imu": stem.with_name(stem.name + ".imu" + suffix),
    }


def write_tum_files(run: EvalRun, path: str | Path) -> dict[str, Path]:
    """Write the run's trajectories (valid rows) as TUM files (:func:`tum_paths`); returns them."""
    written = {}
    tracks = {"truth": run.truth, "imu": run.imu, "ekf": run.ekf}
    for name, target in tum_paths(path).items():
        track = tracks[name]
        if track is None:
            continue
        valid = track.valid
        written[name] = write_tum(
            target, run.t_s[valid], track.p_B_in_W_m[valid], track.q_WB[valid],
            comment=f"gcs eval {name}: {run.scenario} seed {run.seed}; t x y z qx qy qz qw (W fixed at take-off)",
        )
    return written


def parse_seeds(text: str) -> list[int]:
    """Seeds from ``N``, ``N-M`` (inclusive) or a comma list of those: ``"0-2,7"`` → [0, 1, 2, 7].

    Raises:
        EvalError: anything else, or a range that runs backwards.
    """
    seeds: list[int] = []
    for item in str(text).split(","):
        first, dash, last = item.strip().partition("-")
        try:
            lo = int(first)
            hi = int(last) if dash else lo
        except ValueError:
            raise EvalError(f"--seed: expected N, N-M or a comma list of them, got {text!r}") from None
        if hi < lo:
            raise EvalError(f"--seed: the range {item.strip()!r} runs backwards")
        seeds.extend(range(lo, hi + 1))
    return seeds


def parse_waits(text: str | float) -> list[float]:
    """Waits on the ground from ``S`` or a comma list (``"0,20,60"``), each ≥ 0 s.

    Raises:
        EvalError: anything else.
    """
    waits = []
    for item in str(text).split(","):
        try:
            wait = float(item)
        except ValueError:
            raise EvalError(f"--wait: expected seconds or a comma list of them, got {text!r}") from None
        if not (math.isfinite(wait) and wait >= 0):
            raise EvalError(f"--wait: {item.strip()!r} is not a number of seconds ≥ 0")
        waits.append(wait)
    return waits


def parse_scenarios(text: str) -> list[str]:
    """Scenario names from a comma list (``"corridor,office"``), each one of
    :data:`gcs.sim.world.SCENARIOS` (checked before anything flies)."""
    names = [name.strip() for name in str(text).split(",")]
    if not all(names):
        raise EvalError(f"--scenario: expected a name or a comma list of names, got {text!r}")
    unknown = [name for name in names if name not in SCENARIOS]
    if unknown:
        raise EvalError(f"--scenario: unknown {', '.join(map(repr, unknown))}; expected one of {', '.join(SCENARIOS)}")
    return names


def _fly_and_report(config: Config, scenario: str, seed: int, duration_s: float, wait_s: float = 0.0,
                    place_start: bool = True, target: bool = True, ideal: bool = True,
                    frame_rate_hz: float | None = None) -> tuple[dict, np.ndarray]:
    """One run of a table (module level, so that a worker process can run it): its report and
    the EKF's per-frame pose NEES."""
    run = fly(config, scenario, seed, duration_s, wait_s=wait_s, place_start=place_start, target=target, ideal=ideal,
              frame_rate_hz=frame_rate_hz)
    return report(run), frame_nees(run, run.ekf)["nees_mean"]


def single_threaded_worker() -> None:
    """A table's worker process: OpenCV on one thread. The workers already fill the cores; OpenCV's
    own threads on top only contend (a lock-step run took 22 % less CPU on one thread than on
    two, with the same results to the last digit)."""
    import cv2

    cv2.setNumThreads(1)


def fly_table(config: Config, scenarios: list[str], seeds: list[int], duration_s: float, jobs: int = 1,
              progress=None, wait_s: float = 0.0, place_start: bool = True, target: bool = True,
              ideal: bool = True, frame_rate_hz: float | None = None) -> dict:
    """Every scenario × seed (:func:`fly` and :func:`report` each), ``jobs`` at a time in worker
    processes, and their summary (:func:`summarize`): ``{"runs": [...], "summary": {...}}``.

    Args:
        progress: called with ``(done, total, report)`` as each run finishes.
    """
    work = [(scenario, seed) for scenario in scenarios for seed in seeds]
    results: list[tuple[dict, np.ndarray] | None] = [None] * len(work)
    if jobs <= 1:
        for i, (scenario, seed) in enumerate(work):
            results[i] = _fly_and_report(config, scenario, seed, duration_s, wait_s, place_start, target, ideal,
                                         frame_rate_hz)
            if progress:
                progress(i + 1, len(work), results[i][0])
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn, not fork: a forked child of a process with threads (OpenCV's, a server's) can hang
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=single_threaded_worker) as pool:
            futures = {pool.submit(_fly_and_report, config, scenario, seed, duration_s, wait_s, place_start, target, ideal,
                                   frame_rate_hz): i
                       for i, (scenario, seed) in enumerate(work)}
            for done, future in enumerate(as_completed(futures), start=1):
                results[futures[future]] = future.result()
                if progress:
                    progress(done, len(work), results[futures[future]][0])
    reports = [r[0] for r in results]
    return {"runs": reports, "summary": summarize(reports, [r[1] for r in results])}


__all__ = ["DEFAULT_DURATION_S", "fly", "fly_table", "parse_scenarios", "parse_seeds", "parse_waits", "single_threaded_worker",
           "tum_paths", "write_tum_files"]

