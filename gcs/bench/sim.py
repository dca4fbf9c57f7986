"""``gcs bench sim``: simulator render + H.264 encode time per frame, on one core.

Each run flies the camera along the corridor scenario's start (take-off view of the target, the
clockwise turn, then down the corridor; ``FRAMES_PER_RUN`` frames at 30 fps), renders every frame
with :class:`gcs.sim.render.Renderer` and encodes it with the link's
:class:`gcs.link.video.H264Encoder` (libx264, baseline, zero latency, IDR every 15 frames) as the
simulated drone streams it. OpenCV is held to one thread so the figure is honest about one core.
The goal is ``render_encode_ms_median`` ≤ 15 ms at 640×360.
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
from gcs.link.video import H264Encoder
from gcs.sim.render import Renderer
from gcs.sim.world import make_world

FRAMES_PER_RUN = 60
GOAL_MS = 15.0


def bench_poses(frames: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A take-off-turn-cruise camera path in the corridor scenario: (p_B_in_W_m, q_WB) per frame."""
    poses = []
    for k in range(frames):
        s = k / max(1, frames - 1)
        yaw = -0.5 * np.pi * min(1.0, 2.0 * s)  # turn clockwise to face down the corridor
        along = max(0.0, 2.0 * s - 1.0) * 6.0
        p = np.array([0.5 * min(1.0, 2.0 * s), -along, 1.0 + 0.05 * np.sin(7.0 * s)])
        poses.append((p, euler_zyx_to_quat(0.02 * np.sin(11.0 * s), 0.03 * np.cos(5.0 * s), yaw)))
    return poses


def bench_sim(runs: int, config_path: str | None = None) -> dict[str, float | int]:
    """Render and encode ``runs`` × ``FRAMES_PER_RUN`` frames; return per-frame medians [ms].

    Returns:
        ``render_encode_ms_median``, ``render_ms_median``, ``encode_ms_median``, and what was
        measured: ``runs``, ``frames``, ``width_px``, ``height_px``, ``goal_ms``.
    """
    config = load(config_path)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        renderer = Renderer(make_world("corridor", config.sim.seed), config.camera, config.laser, config.sim.seed)
        poses = bench_poses(FRAMES_PER_RUN)
        render_ms, encode_ms, total_ms = [], [], []
        for _ in range(runs):
            encoder = H264Encoder(config.camera.width_px, config.camera.height_px, config.camera.fps, gop=15)
            for index, (p, q) in enumerate(poses):
                t0 = time.perf_counter()
                frame = renderer.render(p, q, index)
                t1 = time.perf_counter()
                encoder.encode(frame.image)
                t2 = time.perf_counter()
                render_ms.append(1e3 * (t1 - t0))
                encode_ms.append(1e3 * (t2 - t1))
                total_ms.append(1e3 * (t2 - t0))
    finally:
        cv2.setNumThreads(threads)
    return {
        "render_encode_ms_median": round(statistics.median(total_ms), 3),
        "render_ms_median": round(statistics.median(render_ms), 3),
        "encode_ms_median": round(statistics.median(encode_ms), 3),
        "runs": runs,
        "frames": len(total_ms),
        "width_px": config.camera.width_px,
        "height_px": config.camera.height_px,
        "goal_ms": GOAL_MS,
    }


def main(args: argparse.Namespace) -> int:
    """Run the bench and print its figures (one JSON object with ``--json``)."""
    results = bench_sim(max(1, args.runs), getattr(args, "config", None))
    if args.json:
        print(json.dumps(results))
    else:
        print(
            f"render + encode: {results['render_encode_ms_median']:.2f} ms/frame median "
            f"(render {results['render_ms_median']:.2f}, encode {results['encode_ms_median']:.2f}; "
            f"goal ≤ {GOAL_MS:.0f} ms; {results['frames']} frames of "
            f"{results['width_px']}×{results['height_px']}, one core)"
        )
    return 0
