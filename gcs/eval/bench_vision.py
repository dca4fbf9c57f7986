"""``gcs bench vision``: time per frame of the vision steps against a bare OpenCV LK call.

A fixed simulated sequence is rendered once (corridor, 60 frames flying towards the end wall with a
gentle yaw, the laser dot in view), then pushed through flow (up to 400 features), laser and
overlay ``--runs`` times, single-threaded (``cv2.setNumThreads(1)``). The baseline is
``cv2.calcOpticalFlowPyrLK`` alone on the same grey frame pairs, from the same features, with the
same window, levels and stop criteria. Medians are over every frame pair of every run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import cv2
import numpy as np

from gcs.config import load
from gcs.geometry import euler_zyx_to_quat
from gcs.messages import ImuSample
from gcs.sim.render import Renderer
from gcs.sim.world import make_world
from gcs.vision.flow import FlowBalancer
from gcs.vision.laser import RangeFinder
from gcs.vision.overlay import draw_overlay

FRAMES = 60
SPEED_MPS = 0.5
YAW_AMPLITUDE_RAD = 0.08
YAW_PERIOD_S = 2.0
IMU_HZ = 200.0
GOAL_MS = 6.0
GOAL_RATIO = 1.5


def _sequence(config) -> tuple[list[np.ndarray], list[list[ImuSample]], float]:
    """The rendered frames, the gyro samples before each, and the frame interval."""
    world = make_world("corridor", 0)
    renderer = Renderer(world, config.camera, config.laser, seed=0)
    dt = 1.0 / config.camera.fps
    omega = 2 * np.pi / YAW_PERIOD_S
    frames, imu = [], []
    for k in range(FRAMES):
        t = k * dt
        yaw = -np.pi / 2 + YAW_AMPLITUDE_RAD * np.sin(omega * t)
        p = np.array([0.5, -14.6 - SPEED_MPS * t, 1.0])  # the end wall (y = −18) comes into laser range
        frames.append(renderer.render(p, euler_zyx_to_quat(0.0, 0.0, yaw), k).image)
        times = np.arange(t, t - dt, -1.0 / IMU_HZ)[::-1] if k else np.array([])
        rate = YAW_AMPLITUDE_RAD * omega * np.cos(omega * times)
        imu.append([ImuSample(float(s), np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, r])) for s, r in zip(times, rate)])
    return frames, imu, dt


def measure(config, runs: int) -> dict:
    """Run the benchmark; the figures as a dict (ms are medians per frame pair)."""
    frames, imu, dt = _sequence(config)
    greys = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]
    times: dict[str, list[float]] = {"flow": [], "laser": [], "overlay": [], "vision": [], "lk": []}
    features = []
    valid_laser = 0
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for _ in range(max(runs, 1)):
            balancer = FlowBalancer(config.camera, config.flow)
            finder = RangeFinder(config.camera, config.laser, config.laser_finder)
            for k, frame in enumerate(frames):
                points = balancer.points
                t0 = time.perf_counter()
                flow = balancer.step(frame, k * dt, imu[k])
                t1 = time.perf_counter()
                laser = finder.step(frame, k * dt)
                t2 = time.perf_counter()
                draw_overlay(frame, flow, laser, config.overlay)
                t3 = time.perf_counter()
                if k == 0 or len(points) == 0:
                    continue  # no flow on the first frame
                lk0 = time.perf_counter()
                cv2.calcOpticalFlowPyrLK(greys[k - 1], greys[k], points.reshape(-1, 1, 2), None, **balancer.lk_params)
                lk1 = time.perf_counter()
                for name, value in (("flow", t1 - t0), ("laser", t2 - t1), ("overlay", t3 - t2),
                                    ("vision", t3 - t0), ("lk", lk1 - lk0)):
                    times[name].append(1000.0 * value)
                features.append(len(points))
                valid_laser += laser.valid
    finally:
        cv2.setNumThreads(threads)
    medians = {f"{name}_ms_median": statistics.median(values) for name, values in times.items()}
    ratio = medians["vision_ms_median"] / medians["lk_ms_median"]
    return {
        "frames": FRAMES,
        "runs": max(runs, 1),
        "image_size": [config.camera.width_px, config.camera.height_px],
        "features_median": statistics.median(features),
        "laser_valid_fraction": valid_laser / len(features),
        **medians,
        "vision_to_lk_ratio": ratio,
        "goal_ms": GOAL_MS,
        "goal_ratio": GOAL_RATIO,
        "meets_ms_goal": medians["vision_ms_median"] <= GOAL_MS,
        "meets_ratio_goal": ratio <= GOAL_RATIO,
        "threads": 1,
    }


def main(args: argparse.Namespace) -> int:
    """The ``gcs bench vision`` handler."""
    result = measure(load(args.config), args.runs)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"vision step, {result['image_size'][0]}×{result['image_size'][1]}, "
          f"{result['features_median']:.0f} features, 1 thread, median of {result['runs']}×{FRAMES - 1} frames:")
    for name in ("flow", "laser", "overlay", "vision", "lk"):
        label = {"vision": "whole step", "lk": "bare LK"}.get(name, name)
        print(f"  {label:>10}: {result[f'{name}_ms_median']:6.2f} ms")
    print(f"  ratio to bare LK: {result['vision_to_lk_ratio']:.2f} (goal ≤ {GOAL_RATIO}); "
          f"goal ≤ {GOAL_MS} ms: {'met' if result['meets_ms_goal'] else 'missed'}")
    return 0
