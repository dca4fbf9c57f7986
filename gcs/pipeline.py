"""The station's pipeline: link messages in, one :class:`~gcs.messages.Snapshot` per frame out.

One worker thread does the CPU work (DESIGN §2). Frames are *latest wins*: when the worker is
still busy with one frame, a newer frame replaces the waiting one and the replaced one is counted
as dropped; nothing queues without bound. IMU samples are never dropped: each is integrated, in
time order, before the frame it precedes; the ones newer than a frame wait for the next.

Feeding (:meth:`Pipeline.feed_frame`, :meth:`~Pipeline.feed_imu`, :meth:`~Pipeline.feed_state`)
is cheap and thread-safe, for the event loop; results go to the ``sinks``, called on the worker
thread (they must hand off anything slow).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from gcs.config import Config
from gcs.errors import VisionError
from gcs.inertial import DeadReckoning
from gcs.slam import Ekf
from gcs.messages import DroneState, FlightState, FlowResult, Frame, ImuSample, LaserReading, Snapshot
from gcs.vision.flow import FlowBalancer
from gcs.vision.laser import RangeFinder

log = logging.getLogger(__name__)

Sink = Callable[[Snapshot], None]
IMU_BACKLOG = 2000  # 10 s at 200 Hz: far more than can wait between two frames
TIMING_WINDOW = 300  # frames over which the per-frame time is summarised


@dataclasses.dataclass(frozen=True)
class PipelineCounters:
    """Frames in, processed and dropped (replaced while waiting, or failed)."""

    frames_in: int
    frames_processed: int
    frames_dropped: int
    imu_samples: int
    imu_dropped: int
    errors: int
    processing_ms_median: float


def _no_flow(t_s: float) -> FlowResult:
    """A flow result that says nothing was tracked (confidence 0)."""
    none = np.zeros((0, 2), np.float32)
    return FlowResult(t_s, none, none, none, none, 0.0, 0.0, 0.0, 0.0, 0.0)


class Pipeline:
    """Runs the vision steps, IMU dead reckoning and the EKF on every frame it can keep up with.

    Args:
        config: camera, laser, vision and EKF options.
        sinks: called with each snapshot, on the worker thread.
        video_sinks: called earlier, as soon as the vision steps are done and before the EKF, with
            a snapshot whose ``ekf`` is ``None``: the operator's video need not wait for the
            filter.
        target_corners_W: (N, 3) the known target's corners in W, which fix the EKF's scale
            (paper §4.2); ``None`` runs the EKF as plain monocular VIO.
    """

    def __init__(self, config: Config, sinks: Sequence[Sink] = (), *, video_sinks: Sequence[Sink] = (),
                 target_corners_W: np.ndarray | None = None) -> None:
        self._config = config
        self._sinks = list(sinks)
        self._video_sinks = list(video_sinks)
        self._flow = FlowBalancer(config.camera, config.flow)
        self._laser = RangeFinder(config.camera, config.laser, config.laser_finder)
        self._dead_reckoning = DeadReckoning()
        self._target_corners_W = target_corners_W
        self._ekf = Ekf(config)
        if target_corners_W is not None:
            self._ekf.init_target(target_corners_W)
        self._ekf_reset_wanted = False
        self._lock = threading.Condition()
        self._pending: Frame | None = None
        self._imu: collections.deque[ImuSample] = collections.deque()
        self._state: DroneState | None = None
        self._running = False
        self._thread: threading.Thread | None = None
        self._frames_in = self._processed = self._dropped = self._errors = 0
        self._imu_in = self._imu_dropped = 0
        self._times_ms: collections.deque[float] = collections.deque(maxlen=TIMING_WINDOW)
        self.latest: Snapshot | None = None

    # ---------------------------------------------------------------------------------------
    # Feeding (any thread)

    def feed_frame(self, frame: Frame) -> None:
        with self._lock:
            self._frames_in += 1
            if self._pending is not None:
                self._dropped += 1
            self._pending = frame
            self._lock.notify()

    def feed_imu(self, sample: ImuSample) -> None:
        with self._lock:
            self._imu_in += 1
            if len(self._imu) >= IMU_BACKLOG:
                self._imu.popleft()
                self._imu_dropped += 1
            self._imu.append(sample)

    def feed_state(self, state: DroneState) -> None:
        with self._lock:
            self._state = state

    def set_laser(self, laser) -> None:
        """Use a new laser calibration from the next frame on."""
        with self._lock:
            self._config = dataclasses.replace(self._config, laser=laser)
            self._laser = RangeFinder(self._config.camera, laser, self._config.laser_finder)

    def reset_ekf(self) -> None:
        """Restart the EKF (and dead reckoning) before the next frame; W is fixed anew there."""
        with self._lock:
            self._ekf_reset_wanted = True

    @property
    def laser(self):
        return self._config.laser

    def counters(self) -> PipelineCounters:
        with self._lock:
            times = sorted(self._times_ms)
            return PipelineCounters(
                self._frames_in, self._processed, self._dropped, self._imu_in, self._imu_dropped,
                self._errors, times[len(times) // 2] if times else math.nan,
            )

    # ---------------------------------------------------------------------------------------
    # The worker

    def start(self) -> None:
        self._running = True
        self._thread = threading.Thread(target=self._run, name="gcs-pipeline", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        with self._lock:
            self._running = False
            self._lock.notify()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _take(self) -> tuple[Frame, list[ImuSample], DroneState | None] | None:
        with self._lock:
            while self._running and self._pending is None:
                self._lock.wait()
            if not self._running:
                return None
            frame, self._pending = self._pending, None
            if self._ekf_reset_wanted:
                self._ekf_reset_wanted = False
                self._reset_estimators()
            samples = []
            while self._imu and self._imu[0].t_s <= frame.t_s:
                samples.append(self._imu.popleft())
            return frame, samples, self._state

    def _run(self) -> None:
        while (work := self._take()) is not None:
            frame, samples, state = work
            try:
                seen = self.see(frame, samples, state)
                self._emit(self._video_sinks, seen)
                snapshot = self.estimate(seen, samples)
            except Exception:  # a bad frame must never stop the station
                log.exception("pipeline failed on frame %d", frame.frame_number)
                with self._lock:
                    self._errors += 1
                    self._dropped += 1
                continue
            self.latest = snapshot
            self._emit(self._sinks, snapshot)

    @staticmethod
    def _emit(sinks: Sequence[Sink], snapshot: Snapshot) -> None:
        for sink in sinks:
            try:
                sink(snapshot)
            except Exception:
                log.exception("snapshot sink %r failed", sink)

    def process(self, frame: Frame, samples: Sequence[ImuSample], state: DroneState | None) -> Snapshot:
        """One frame through every step; the IMU ``samples`` are those since the last frame."""
        return self.estimate(self.see(frame, samples, state), samples)

    def see(self, frame: Frame, samples: Sequence[ImuSample], state: DroneState | None) -> Snapshot:
        """The vision steps and dead reckoning: everything the video overlay needs (no EKF yet)."""
        started = time.perf_counter()
        self._update_dead_reckoning(samples, state)
        try:
            flow = self._flow.step(frame.image, frame.t_s, samples)
        except VisionError as exc:
            log.warning("flow skipped on frame %d: %s", frame.frame_number, exc)
            flow = _no_flow(frame.t_s)
        try:
            laser = self._laser.step(frame.image, frame.t_s)
        except VisionError as exc:
            laser = LaserReading(frame.t_s, valid=False, reason=str(exc))
        elapsed_ms = (time.perf_counter() - started) * 1000.0
        return Snapshot(frame.t_s, frame, state, flow, laser, self._dead_reckoning.estimate(),
                        processing_ms=elapsed_ms)

    def estimate(self, seen: Snapshot, samples: Sequence[ImuSample]) -> Snapshot:
        """The EKF step on a frame that :meth:`see` has processed."""
        started = time.perf_counter()
        for sample in samples:
            self._ekf.feed_imu(sample)
        # The filter's camera model is the front camera's: bottom-camera frames only propagate.
        ekf = self._ekf.feed_frame(seen.frame) if seen.frame.camera == "front" else self._ekf.snapshot()
        elapsed_ms = seen.processing_ms + (time.perf_counter() - started) * 1000.0
        with self._lock:
            self._processed += 1
            self._times_ms.append(elapsed_ms)
        return dataclasses.replace(seen, ekf=ekf, processing_ms=elapsed_ms)

    def _reset_estimators(self) -> None:
        self._ekf.reset()
        if self._target_corners_W is not None:
            self._ekf.init_target(self._target_corners_W)
        self._dead_reckoning = DeadReckoning()

    def _update_dead_reckoning(self, samples: Sequence[ImuSample], state: DroneState | None) -> None:
        dr = self._dead_reckoning
        if not dr.started and state is not None and state.flight_state not in (
            FlightState.LANDED, FlightState.UNKNOWN, FlightState.INIT, FlightState.EMERGENCY
        ):
            # W is fixed at take-off: start from the first sample of the flight.
            t0 = samples[0].t_s if samples else state.t_s
            roll = state.roll_rad if math.isfinite(state.roll_rad) else 0.0
            pitch = state.pitch_rad if math.isfinite(state.pitch_rad) else 0.0
            dr.start(t0, roll, pitch)
        for sample in samples:
            dr.feed(sample)
