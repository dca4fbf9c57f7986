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

The baseline is ``gcs bench vision``'s "bare LK": one ``cv2.calcOpticalFlowPyrLK`` of the features
that :class:`~gcs.vision.flow.FlowBalancer` tracks from the previous frame into this one, with its
``lk_params``, on the same recorded frame pairs. It is timed right after each timed EKF frame of
every replay, so that both see the same load on a shared machine; ``ekf_to_lk_ratio`` (wall) and
``ekf_to_lk_cpu_ratio`` (CPU) divide the EKF's median at ``GOAL_FEATURES`` by the bare LK's median
in the same replays. Goal: ≤ ``GOAL_RATIO``.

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

from gcs.bench.common import cpu_name
from gcs.config import Config, load
from gcs.eval.pilot import PathPilot, PilotConfig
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
GOAL_RATIO = 1.5  # EKF at GOAL_FEATURES over one bare LK call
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


@dataclasses.dataclass(frozen=True)
class LkPair:
    """The bare LK call of one frame: the previous and this grey frame, and the features that the
    flow step tracks between them ((N, 1, 2) float32)."""

    prev_grey: np.ndarray
    grey: np.ndarray
    points: np.ndarray


@dataclasses.dataclass
class Timings:
    """Per timed frame: the EKF's wall and CPU ms, its features in view, and the bare LK's wall and
    CPU ms on the same frame pair (empty where a frame had no LK pair)."""

    wall_ms: list[float] = dataclasses.field(default_factory=list)
    cpu_ms: list[float] = dataclasses.field(default_factory=list)
    in_view: list[int] = dataclasses.field(default_factory=list)
    lk_wall_ms: list[float] = dataclasses.field(default_factory=list)
    lk_cpu_ms: list[float] = dataclasses.field(default_factory=list)

    def extend(self, other: Timings) -> None:
        for name in ("wall_ms", "cpu_ms", "in_view", "lk_wall_ms", "lk_cpu_ms"):
            getattr(self, name).extend(getattr(other, name))


def lk_pairs(config: Config, recorded: list[RecordedFrame]) -> list[LkPair | None]:
    """Run the flow step over the flight once; per frame, the bare LK call it makes (None on the
    first frame and where it tracks nothing), as ``gcs bench vision`` times it."""
    flow = FlowBalancer(config.camera, config.flow)
    pairs: list[LkPair | None] = []
    prev_grey = None
    for item in recorded:
        points = flow.points
        flow.step(item.frame.image, item.frame.t_s, item.imu)
        grey = cv2.cvtColor(item.frame.image, cv2.COLOR_BGR2GRAY)
        pairs.append(LkPair(prev_grey, grey, points.reshape(-1, 1, 2)) if prev_grey is not None and len(points) else None)
        prev_grey = grey
    return pairs


def time_bare_lk(pair: LkPair, lk_params: dict) -> tuple[float, float]:
    """(wall ms, CPU ms) of one ``cv2.calcOpticalFlowPyrLK`` call on ``pair``."""
    t0, c0 = time.perf_counter(), time.process_time()
    cv2.calcOpticalFlowPyrLK(pair.prev_grey, pair.grey, pair.points, None, **lk_params)
    return 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)


def time_ekf(config: Config, recorded: list[RecordedFrame], target_corners_W: np.ndarray, timed: int,
             pairs: list[LkPair | None] | None = None) -> Timings:
    """Replay into a fresh EKF; the last ``timed`` frames' timings, with the bare LK call of each
    frame's ``pairs`` entry timed right after the frame (when ``pairs`` is given)."""
    ekf = Ekf(config)
    ekf.init_target(target_corners_W)
    lk_params = FlowBalancer(config.camera, config.flow).lk_params
    timings = Timings()
    first_timed = len(recorded) - timed
    for index, item in enumerate(recorded):
        t0, c0 = time.perf_counter(), time.process_time()
        for sample in item.imu:
            ekf.feed_imu(sample)
        snapshot = ekf.feed_frame(item.frame)
        if index >= first_timed:
            timings.wall_ms.append(1e3 * (time.perf_counter() - t0))
            timings.cpu_ms.append(1e3 * (time.process_time() - c0))
            timings.in_view.append(snapshot.n_in_view)
            if pairs is not None and pairs[index] is not None:
                wall, cpu = time_bare_lk(pairs[index], lk_params)
                timings.lk_wall_ms.append(wall)
                timings.lk_cpu_ms.append(cpu)
    return timings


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
        ``lk_ms_median`` and ``lk_cpu_ms_median`` (the bare LK call, timed in the
        ``GOAL_FEATURES`` replays), ``ekf_to_lk_ratio`` and ``ekf_to_lk_cpu_ratio`` (the EKF at
        ``GOAL_FEATURES`` over it), ``meets_ratio_goal`` (the CPU ratio, the EKF's own cost, ≤
        ``GOAL_RATIO``), ``vision_ms_median``, ``vision_cpu_ms_median``, ``cpu_model``, and
        ``frames``, ``runs``, ``goal_ms``, ``goal_features``, ``goal_ratio``, ``threads`` (OpenCV's).
    """
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        recorded, world = record_flight(config, frames, lead_in_s)
        pairs = lk_pairs(config, recorded)
        timed = min(frames, len(recorded))
        ms_per_frame, cpu_per_frame, in_view, caps = {}, {}, {}, {}
        vision_wall: list[float] = []
        vision_cpu: list[float] = []

        def replay(cap: int) -> tuple[Timings, float]:
            timings = Timings()
            for _ in range(runs):
                timings.extend(time_ekf(ekf_config_for(config, cap), recorded, world.target_corners_W, timed, pairs))
            return timings, float(statistics.median(timings.in_view))

        for features in sorted({*counts, GOAL_FEATURES}):
            cap, (timings, view) = search_cap(features, replay)
            ms_per_frame[str(features)] = round(statistics.median(timings.wall_ms), 3)
            cpu_per_frame[str(features)] = round(statistics.median(timings.cpu_ms), 3)
            in_view[str(features)] = view
            caps[str(features)] = cap
            if features == GOAL_FEATURES:
                lk_wall, lk_cpu = statistics.median(timings.lk_wall_ms), statistics.median(timings.lk_cpu_ms)
        for _ in range(runs):
            wall, cpu = time_vision(config, recorded, timed)
            vision_wall += wall
            vision_cpu += cpu
    finally:
        cv2.setNumThreads(threads)
    goal = str(GOAL_FEATURES)
    cpu_ratio = cpu_per_frame[goal] / lk_cpu
    return {
        "ms_per_frame": ms_per_frame,
        "cpu_ms_per_frame": cpu_per_frame,
        "features_in_view_median": in_view,
        "max_features": caps,
        "lk_ms_median": round(lk_wall, 3),
        "lk_cpu_ms_median": round(lk_cpu, 3),
        "ekf_to_lk_ratio": round(ms_per_frame[goal] / lk_wall, 3),
        "ekf_to_lk_cpu_ratio": round(cpu_ratio, 3),
        "meets_ratio_goal": cpu_ratio <= GOAL_RATIO,
        "vision_ms_median": round(statistics.median(vision_wall), 3),
        "vision_cpu_ms_median": round(statistics.median(vision_cpu), 3),
        "cpu_model": cpu_name(),
        "frames": timed,
        "runs": runs,
        "goal_ms": GOAL_MS,
        "goal_features": GOAL_FEATURES,
        "goal_ratio": GOAL_RATIO,
        "threads": 1,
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
        print(f"bare LK {results['lk_ms_median']:.2f} ms, CPU {results['lk_cpu_ms_median']:.2f} ms; EKF at "
              f"{GOAL_FEATURES} features / bare LK: {results['ekf_to_lk_ratio']:.2f}, CPU "
              f"{results['ekf_to_lk_cpu_ratio']:.2f} (goal ≤ {GOAL_RATIO}: "
              f"{'met' if results['meets_ratio_goal'] else 'missed'}); {results['cpu_model']}")
        print(f"goal ≤ {GOAL_MS:.0f} ms at {GOAL_FEATURES} features")
    return 0
