"""``gcs bench vision``: time per frame of the vision steps against plain OpenCV doing their job.

The frames are, by default, a fixed simulated sequence rendered once (corridor, 60 frames flying
towards the end wall with a gentle yaw, the laser dot in view, a 200 Hz gyro); with ``--video FILE``
the frames of a PaVE capture or raw Annex-B H.264 file, decoded once (a video has no IMU, so the
flow is not de-rotated there, and no laser dot). They are pushed through flow (up to 400 features),
laser and overlay ``--runs`` times, single-threaded (``cv2.setNumThreads(1)``), beside two
baselines timed in the same loop on the same frames:

- bare LK: ``cv2.calcOpticalFlowPyrLK`` alone on the same grey frame pairs, from the flow step's
  features, with the same window, levels and stop criteria (``vision_to_lk_ratio``: the whole
  vision step against it);
- the plain tracker (:class:`PlainTracker`): the flow step's tracking job done the way OpenCV's
  ``lk_track.py`` sample does it (``flow_to_tracker_ratio``: the flow step against it).

Medians are over every frame pair of every run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

from gcs.bench.common import cpu_name
from gcs.config import CameraConfig, Config, FlowConfig, load
from gcs.errors import VideoError, VisionError
from gcs.geometry import euler_zyx_to_quat
from gcs.link.ardrone.pave import PaveSplitter, decode_pave_frames
from gcs.link.video import H264Decoder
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
GOAL_TRACKER_RATIO = 1.2
FB_MAX_ERROR_PX = 1.0  # the plain tracker's forward–backward bound, lk_track.py's

_EMPTY = np.zeros((0, 2), dtype=np.float32)
T = TypeVar("T")


@dataclass(frozen=True)
class Frames:
    """The frames a benchmark runs on, with their times and gyro samples.

    Attributes:
        source: what they are, for the report.
        frames: (H, W, 3) uint8 BGR images.
        times_s: their times [s].
        imu: per frame, the gyro samples since the previous one (empty lists for a video).
    """

    source: str
    frames: list[np.ndarray]
    times_s: list[float]
    imu: list[list[ImuSample]]


class PlainTracker:
    """The plain OpenCV tracker the flow step is measured against: the same tracking job, no more.

    Per frame it does what OpenCV's ``samples/python/lk_track.py`` does: grey conversion;
    pyramidal LK of the tracks from the previous frame; LK back from the new positions with the
    same parameters; a track is kept where both passes found it, the round trip lands within
    1 px (per axis) of where it started, and the new position is in the image. Then Shi–Tomasi
    re-detection (``goodFeaturesToTrack``) with a mask of discs round the kept tracks, drawn with
    ``cv2.circle``. Both calls get their images, as in the sample, so OpenCV builds the
    pyramids inside each call.

    Why that is the fair comparison: it is the tracking that :class:`~gcs.vision.flow.FlowBalancer`
    does, with its numbers, in the form an OpenCV user writes first. The feature cap (per
    hemifield, split at the image centre), the LK window, levels and stop criteria, the corner
    quality, distance and block size, and the re-detection rule (at most every
    ``reseed_interval_frames`` frames per hemifield, and only when it keeps fewer than
    ``reseed_below_fraction`` of its cap) all come from the same :class:`FlowConfig`, so both
    detect as often for the same losses and track as many features. The flow step's extra work
    (de-rotation, nearness, balance, expansion, smoothing, its result) is what the ratio prices;
    its cheaper backward pass (a smaller window, fewer levels, started at the old position) is one
    of its own choices, so the tracker keeps the sample's full backward pass.

    Args:
        config: the flow step's options.
    """

    def __init__(self, config: FlowConfig):
        self.config = config
        self._lk = {
            "winSize": (config.lk_window_px, config.lk_window_px),
            "maxLevel": config.lk_levels,
            "criteria": (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.lk_iterations, 0.03),
        }
        self._prev: np.ndarray | None = None
        self._tracks = _EMPTY
        self._since_detection = [config.reseed_interval_frames] * 2  # per hemifield

    @property
    def tracks(self) -> np.ndarray:
        """(N, 2) float32 pixel positions the next frame will be tracked from."""
        return self._tracks

    def step(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Track into ``image`` and top the hemifields up.

        Args:
            image: (H, W, 3) uint8 BGR frame.

        Returns:
            ``(old, new)``: (N, 2) float32 positions of the tracks kept, in the previous frame
            and in this one; empty on the first frame and after a size change.
        """
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        p0 = p1 = _EMPTY
        if self._prev is None or self._prev.shape != grey.shape:
            self._since_detection = [self.config.reseed_interval_frames] * 2  # a new view: detect at once
        elif len(self._tracks):
            p0, p1 = self._track(self._prev, grey)
        self._prev = grey
        self._tracks = self._redetect(grey, p1)
        return p0, p1

    def _track(self, prev: np.ndarray, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p0 = self._tracks.reshape(-1, 1, 2)
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, grey, p0, None, **self._lk)
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(grey, prev, p1, None, **self._lk)
        error = np.abs(back - p0).reshape(-1, 2).max(axis=1)
        p0, p1 = p0.reshape(-1, 2), p1.reshape(-1, 2)
        height, width = grey.shape
        good = (status.ravel() == 1) & (status_back.ravel() == 1) & (error < FB_MAX_ERROR_PX)
        good &= (p1[:, 0] >= 0) & (p1[:, 0] <= width - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= height - 1)
        return p0[good], p1[good]

    def _redetect(self, grey: np.ndarray, tracks: np.ndarray) -> np.ndarray:
        c = self.config
        height, width = grey.shape
        cap = c.max_features_per_side
        kept = []
        for index, (x0, x1) in enumerate(((0, width // 2), (width // 2, width))):
            side = tracks[(tracks[:, 0] >= x0) & (tracks[:, 0] < x1)][:cap]
            need = cap - len(side)
            if self._since_detection[index] >= c.reseed_interval_frames and need > (1.0 - c.reseed_below_fraction) * cap:
                mask = np.full((height, x1 - x0), 255, dtype=np.uint8)
                for x, y in side - (x0, 0):
                    cv2.circle(mask, (round(x), round(y)), c.corner_min_distance_px, 0, -1)
                corners = cv2.goodFeaturesToTrack(
                    grey[:, x0:x1], maxCorners=need, qualityLevel=c.corner_quality,
                    minDistance=c.corner_min_distance_px, mask=mask, blockSize=c.corner_block_size_px,
                )
                if corners is not None:
                    side = np.concatenate([side, corners.reshape(-1, 2) + (x0, 0)])
                self._since_detection[index] = 0
            else:
                self._since_detection[index] += 1
            kept.append(side)
        return np.concatenate(kept).astype(np.float32)


def simulated_sequence(config: Config) -> Frames:
    """The rendered corridor frames and the gyro samples before each."""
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
    return Frames("simulated corridor", frames, [k * dt for k in range(FRAMES)], imu)


def video_sequence(path: Path, camera: CameraConfig) -> Frames:
    """The frames of a PaVE capture or raw Annex-B H.264 file, decoded with the link's decoder.

    PaVE frames are timed by their headers; raw H.264 by the SPS frame rate, else ``camera.fps``.

    Raises:
        VideoError: the file cannot be read, or fewer than 2 frames decode from it.
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise VideoError(f"cannot read {path}: {exc.strerror}") from exc
    decoder = H264Decoder()
    splitter = PaveSplitter()
    packets = splitter.feed(data)
    splitter.finish()
    truncated = splitter.stats.truncated_bytes > 0
    if packets or truncated:
        decoded = [frame for packet in packets for frame in decode_pave_frames(decoder, packet)]
        frames, times = [f.image for f in decoded], [f.t_s for f in decoded]
        kind = "PaVE"
    else:
        frames = decoder.decode_annexb(data) + decoder.flush()
        fps = decoder.framerate or camera.fps
        times = [k / fps for k in range(len(frames))]
        kind = "raw H.264"
    if len(frames) < 2:
        if kind == "PaVE":
            found = f"{len(frames)} frame(s) in {len(packets)} complete PaVE packet(s)"
            if truncated:
                found += ", and the file ends inside a packet (truncated?)"
        elif frames:
            found = "1 frame of raw H.264"
        else:
            found = "no PaVE packet and no decodable Annex-B H.264 (not a video?)"
        raise VideoError(f"{path}: {found}; the bench needs at least 2 frames")
    return Frames(f"{path} ({kind}; no IMU, so the flow is not de-rotated)", frames, times, [[] for _ in frames])


def _timed(function: Callable[..., T], *args: Any, **kwargs: Any) -> tuple[T, float]:
    """``function(*args, **kwargs)`` and the seconds it took."""
    start = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - start


def measure(config: Config, runs: int, sequence: Frames | None = None) -> dict:
    """Run the benchmark; the figures as a dict (ms are medians per frame pair).

    Args:
        config: the station's config (camera, flow, laser, overlay).
        runs: passes over the sequence (at least 1).
        sequence: the frames; the simulated corridor when ``None``.
    """
    sequence = sequence or simulated_sequence(config)
    frames = sequence.frames
    greys = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]
    names = ("flow", "laser", "overlay", "vision", "lk", "tracker")
    times: dict[str, list[float]] = {name: [] for name in names}
    features, tracker_features, derotated = [], [], []
    valid_laser = 0
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for run in range(max(runs, 1)):
            balancer = FlowBalancer(config.camera, config.flow)
            finder = RangeFinder(config.camera, config.laser, config.laser_finder)
            tracker = PlainTracker(config.flow)
            for k, frame in enumerate(frames):
                points, tracks = balancer.points, tracker.tracks
                t_s = sequence.times_s[k]
                # Odd runs time the tracker first, so that neither of the two always finds the frame
                # already in the cache.
                tracker_s = _timed(tracker.step, frame)[1] if run % 2 else 0.0
                flow, flow_s = _timed(balancer.step, frame, t_s, sequence.imu[k])
                laser, laser_s = _timed(finder.step, frame, t_s)
                overlay_s = _timed(draw_overlay, frame, flow, laser, config.overlay)[1]
                if not run % 2:
                    tracker_s = _timed(tracker.step, frame)[1]
                if k == 0 or len(points) == 0:
                    continue  # no flow on the first frame
                lk_s = _timed(cv2.calcOpticalFlowPyrLK, greys[k - 1], greys[k], points.reshape(-1, 1, 2), None,
                              **balancer.lk_params)[1]
                for name, value in (("flow", flow_s), ("laser", laser_s), ("overlay", overlay_s),
                                    ("vision", flow_s + laser_s + overlay_s), ("lk", lk_s), ("tracker", tracker_s)):
                    times[name].append(1000.0 * value)
                features.append(len(points))
                tracker_features.append(len(tracks))
                derotated.append(flow.derotated)
                valid_laser += laser.valid
    finally:
        cv2.setNumThreads(threads)
    if not features:
        raise VisionError(f"{sequence.source}: no frame pair with features to track, nothing to time")
    medians = {f"{name}_ms_median": statistics.median(values) for name, values in times.items()}
    ratio = medians["vision_ms_median"] / medians["lk_ms_median"]
    tracker_ratio = medians["flow_ms_median"] / medians["tracker_ms_median"]
    height, width = frames[0].shape[:2]
    return {
        "source": sequence.source,
        "cpu": cpu_name(),
        "frames": len(frames),
        "runs": max(runs, 1),
        "image_size": [width, height],
        "features_median": statistics.median(features),
        "tracker_features_median": statistics.median(tracker_features),
        "derotated_fraction": sum(derotated) / len(derotated),
        "laser_valid_fraction": valid_laser / len(features),
        **medians,
        "vision_to_lk_ratio": ratio,
        "flow_to_tracker_ratio": tracker_ratio,
        "goal_ms": GOAL_MS,
        "goal_ratio": GOAL_RATIO,
        "goal_flow_to_tracker_ratio": GOAL_TRACKER_RATIO,
        "meets_ms_goal": medians["vision_ms_median"] <= GOAL_MS,
        "meets_ratio_goal": ratio <= GOAL_RATIO,
        "meets_flow_to_tracker_goal": tracker_ratio <= GOAL_TRACKER_RATIO,
        "threads": 1,
    }


def main(args: argparse.Namespace) -> int:
    """The ``gcs bench vision`` handler."""
    config = load(args.config)
    sequence = video_sequence(Path(args.video), config.camera) if args.video else None
    result = measure(config, args.runs, sequence)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    width, height = result["image_size"]
    print(f"vision step on {result['source']}, {width}×{height}, {result['features_median']:.0f} features, "
          f"1 thread, median of {result['runs']}×{result['frames'] - 1} frames ({result['cpu']}):")
    labels = {"vision": "whole step", "lk": "bare LK", "tracker": "plain tracker"}
    for name in ("flow", "laser", "overlay", "vision", "lk", "tracker"):
        print(f"  {labels.get(name, name):>13}: {result[f'{name}_ms_median']:6.2f} ms")
    print(f"  whole step / bare LK: {result['vision_to_lk_ratio']:.2f} (goal ≤ {GOAL_RATIO}); "
          f"goal ≤ {GOAL_MS} ms: {'met' if result['meets_ms_goal'] else 'missed'}")
    print(f"  flow / plain tracker: {result['flow_to_tracker_ratio']:.2f} (goal ≤ {GOAL_TRACKER_RATIO}): "
          f"{'met' if result['meets_flow_to_tracker_goal'] else 'missed'}")
    return 0
