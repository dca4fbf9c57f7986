"""``gcs bench slam``: the EKF's time per frame against the number of features in view.

A lock-step flight is recorded once (corridor, seed from the config: take-off facing the target, a
short hover, the clockwise turn and down the corridor, as ``gcs eval`` flies it), keeping every
decoded frame and the IMU samples before it. It is then replayed into a fresh
:class:`gcs.slam.ekf.Ekf` per feature count N, with the EKF's own options set to keep N features in
view: ``EkfConfig.max_features`` (the cap) = N, ``min_matched_features`` the same fraction of the
cap as in the configuration given, so that it re-seeds as often as it does in operation, and a
seeding grid of at least 2 × cap cells so that there is room for them. Features leave the view
between re-seedings, so a cap of N keeps fewer than N in view (~80 %); when the median in view is
off, the cap is searched (secant steps, at most ``CAP_TRIES`` replays) and the replay nearest N in
view is reported (``features_in_view_median`` and ``max_features`` say what it had and which cap).
Forcing ``min_matched_features`` = N instead would seed in most frames, where operation seeds in
~3 % of them (``gcs eval``). Only the last ``--frames`` frames are timed, once the map has filled. A
frame's time is its ``feed_imu`` calls plus ``feed_frame``. The vision steps
(:class:`~gcs.vision.flow.FlowBalancer` and :class:`~gcs.vision.laser.RangeFinder`) are timed on
the same frames. Single-threaded OpenCV, as the other benches. Goal: ≤ 10 ms per frame at 30
features.

Every figure is given twice: wall-clock (``perf_counter``, what the issue asks for) and the
process's CPU time (``process_time``, ``cpu_*`` keys), which stays meaningful on a machine whose
cores are shared with other work, where wall-clock per frame includes the time spent waiting.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import time

import cv2
import numpy as np

from gcs.config import Config, load
from gcs.eval.run import PathPilot, PilotConfig
from gcs.messages import FlightState, Frame, ImuSample, TakeOff
from gcs.sim.firmware import Lockstep, SimDrone
from gcs.sim.world import World
from gcs.slam.ekf import Ekf
from gcs.vision.flow import FlowBalancer
from gcs.vision.laser import RangeFinder

FEATURE_COUNTS = (10, 25, 50, 100)
LEAD_IN_S = 4.5  # take-off, hover and the start of the turn before the timed frames; the map fills meanwhile
HOVER_S = 0.5
GOAL_MS = 10.0
GOAL_FEATURES = 30
CAP_TRIES = 3  # replays per feature count, to find the cap that keeps that many in view


@dataclasses.dataclass(frozen=True)
class RecordedFrame:
    """One frame of the recorded flight and the IMU samples since the previous one."""

    imu: tuple[ImuSample, ...]
    frame: Frame


def record_flight(config: Config, frames: int, lead_in_s: float = LEAD_IN_S,
                  scenario: str = "corridor") -> tuple[list[RecordedFrame], World]:
    """Fly ``lead_in_s`` plus ``frames`` frames in lock-step; returns the frames and the world."""
    drone = SimDrone(config, scenario, config.sim.seed)
    lockstep = Lockstep(drone, video=True)
    pilot = PathPilot(drone.world.path_W, PilotConfig(), config.drone.euler_angle_max_rad, config.dynamics.drag_per_s)
    lockstep.send(TakeOff())
    recorded: list[RecordedFrame] = []
    pending: list[ImuSample] = []
    hover_since: float | None = None
    for step in lockstep.run(lead_in_s + frames / config.camera.fps + 0.1):
        if step.imu is not None:
            pending.append(step.imu)
        if step.frame is None or step.state is None:
            continue
        recorded.append(RecordedFrame(tuple(pending), step.frame))
        pending = []
        if hover_since is None and step.state.flight_state == FlightState.HOVERING:
            hover_since = step.t_s
        if hover_since is not None and step.t_s - hover_since >= HOVER_S and step.state.truth is not None:
            lockstep.send(pilot.command(step.state.truth))
    return recorded, drone.world


def ekf_config_for(config: Config, features: int) -> Config:
    """``config`` with the EKF set to keep ``features`` features in view (module doc)."""
    cells = 2 * features
    cols = max(config.ekf.grid_cols, math.ceil(math.sqrt(cells * config.camera.width_px / config.camera.height_px)))
    rows = max(config.ekf.grid_rows, math.ceil(cells / cols))
    ratio = config.ekf.min_matched_features / max(config.ekf.max_features, 1)
    ekf = dataclasses.replace(config.ekf, max_features=features,
                              min_matched_features=max(1, round(ratio * features)), grid_cols=cols, grid_rows=rows)
    return dataclasses.replace(config, ekf=ekf)


def time_ekf(
    config: Config, recorded: list[RecordedFrame], target_corners_W: np.ndarray, timed: int
) -> tuple[list[float], list[float], list[int]]:
    """Replay into a fresh EKF; (wall ms, CPU ms, features in view) of the last ``timed`` frames."""
    ekf = Ekf(config)
    ekf.init_target(target_corners_W)
    wall_ms, cpu_ms, in_view = [], [], []
    first_timed = len(recorded) - timed
    for index, item in enumerate(recorded):
        t0, c0 = time.perf_counter(), time.process_time()
        for sample in item.imu:
            ekf.feed_imu(sample)
        snapshot = ekf.feed_frame(item.frame)
        if index >= first_timed:
            wall_ms.append(1e3 * (time.perf_counter() - t0))
            cpu_ms.append(1e3 * (time.process_time() - c0))
            in_view.append(snapshot.n_in_view)
    return wall_ms, cpu_ms, in_view


def time_vision(config: Config, recorded: list[RecordedFrame], timed: int) -> tuple[list[float], list[float]]:
    """Flow + laser (wall ms, CPU ms) per frame on the last ``timed`` frames (flow tracks from the one before)."""
    flow = FlowBalancer(config.camera, config.flow)
    laser = RangeFinder(config.camera, config.laser, config.laser_finder)
    wall_ms, cpu_ms = [], []
    first_timed = len(recorded) - timed
    for index, item in enumerate(recorded[max(0, first_timed - 1):], start=max(0, first_timed - 1)):
        t0, c0 = time.perf_counter(), time.process_time()
        flow.step(item.frame.image, item.frame.t_s, item.imu)
        laser.step(item.frame.image, item.frame.t_s)
        if index >= first_timed:
            wall_ms.append(1e3 * (time.perf_counter() - t0))
            cpu_ms.append(1e3 * (time.process_time() - c0))
    return wall_ms, cpu_ms


def search_cap(features: int, replay) -> tuple[int, tuple]:
    """The cap that keeps ``features`` in view: secant steps on (cap, median in view), at most
    ``CAP_TRIES`` replays, starting at a cap of ``features``.

    Args:
        replay: ``cap → (..., median in view)``, one timed replay at that cap.

    Returns:
        ``(cap, replay(cap))`` of the replay whose median in view came nearest ``features``.
    """
    tried = {features: replay(features)}
    cap = features
    for _ in range(CAP_TRIES - 1):
        view = tried[cap][-1]
        if view <= 0 or abs(view - features) <= max(1.0, 0.05 * features):
            break
        below = [c for c in tried if tried[c][-1] < features]
        above = [c for c in tried if tried[c][-1] > features]
        if below and above:  # bracketed: interpolate between the nearest caps either side
            lo, hi = max(below), min(above)
            if hi - lo <= 1:
                break
            step = lo + (features - tried[lo][-1]) * (hi - lo) / (tried[hi][-1] - tried[lo][-1])
            cap = min(max(round(step), lo + 1), hi - 1)
        else:  # scale by the shortfall (or excess)
            cap = max(1, round(cap * features / view))
        if cap in tried:
            break
        tried[cap] = replay(cap)
    best = min(tried, key=lambda c: (abs(tried[c][-1] - features), c))
    return best, tried[best]


def bench_slam(config: Config, frames: int, runs: int = 1, lead_in_s: float = LEAD_IN_S,
               counts: tuple[int, ...] = FEATURE_COUNTS) -> dict:
    """Record, then replay ``runs`` times per feature count; per-frame medians [ms].

    Args:
        config: every option; the EKF's cap is varied over ``counts`` and its own
            ``max_features``.
        frames: frames timed per replay (after ``lead_in_s`` of take-off and hover).
        runs: replays per feature count.

    Returns:
        ``ms_per_frame`` (feature count → median wall ms), ``cpu_ms_per_frame`` (the same in
        CPU ms), ``features_in_view_median`` (feature count → median of what the EKF actually
        had in view), ``max_features`` (feature count → the cap that gave it),
        ``vision_ms_median``, ``vision_cpu_ms_median``, and ``frames``, ``runs``, ``goal_ms``,
        ``goal_features``.
    """
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        recorded, world = record_flight(config, frames, lead_in_s)
        timed = min(frames, len(recorded))
        ms_per_frame, cpu_per_frame, in_view, caps = {}, {}, {}, {}
        vision_wall: list[float] = []
        vision_cpu: list[float] = []

        def replay(cap: int) -> tuple[list[float], list[float], float]:
            wall_all, cpu_all, view_all = [], [], []
            for _ in range(runs):
                wall, cpu, view = time_ekf(ekf_config_for(config, cap), recorded, world.target_corners_W, timed)
                wall_all += wall
                cpu_all += cpu
                view_all += view
            return wall_all, cpu_all, float(statistics.median(view_all))

        for features in sorted({*counts, GOAL_FEATURES}):
            cap, (wall, cpu, view) = search_cap(features, replay)
            ms_per_frame[str(features)] = round(statistics.median(wall), 3)
            cpu_per_frame[str(features)] = round(statistics.median(cpu), 3)
            in_view[str(features)] = view
            caps[str(features)] = cap
        for _ in range(runs):
            wall, cpu = time_vision(config, recorded, timed)
            vision_wall += wall
            vision_cpu += cpu
    finally:
        cv2.setNumThreads(threads)
    return {
        "ms_per_frame": ms_per_frame,
        "cpu_ms_per_frame": cpu_per_frame,
        "features_in_view_median": in_view,
        "max_features": caps,
        "vision_ms_median": round(statistics.median(vision_wall), 3),
        "vision_cpu_ms_median": round(statistics.median(vision_cpu), 3),
        "frames": timed,
        "runs": runs,
        "goal_ms": GOAL_MS,
        "goal_features": GOAL_FEATURES,
    }


def main(args: argparse.Namespace) -> int:
    """Run the bench and print its figures (one JSON object with ``--json``)."""
    config = load(getattr(args, "config", None))
    results = bench_slam(config, max(1, args.frames), max(1, args.runs))
    if args.json:
        print(json.dumps(results))
    else:
        print(f"EKF per frame (median over {results['frames']} frames × {results['runs']} runs; "
              f"vision steps {results['vision_ms_median']:.2f} ms, CPU {results['vision_cpu_ms_median']:.2f} ms):")
        for count, ms in results["ms_per_frame"].items():
            print(f"  {count:>4} features in view (median {results['features_in_view_median'][count]:.0f}, "
                  f"cap {results['max_features'][count]}): {ms:.2f} ms, CPU {results['cpu_ms_per_frame'][count]:.2f} ms")
        print(f"goal ≤ {GOAL_MS:.0f} ms at {GOAL_FEATURES} features")
    return 0
