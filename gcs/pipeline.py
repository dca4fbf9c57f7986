"""The station's one processing path: link messages in, one :class:`~gcs.messages.Snapshot` per frame out.

Two stages, in this order for every frame:

1. **vision** (:class:`Vision`): optical-flow balancing and the laser range finder, what the
   operator's video overlay and the autopilot need at once;
2. **estimators** (:class:`Estimators`): IMU-only dead reckoning and the EKF through its lifecycle
   (:class:`gcs.slam.lifecycle.EkfLifecycle`), fed every drone state and IMU sample in time order
   up to the frame, then the frame.

The same code runs in two modes, which differ only in whether frames may be dropped:

- **lock-step** (``realtime=False``: ``gcs eval``, replays): :meth:`Pipeline.feed_frame` runs both
  stages on every frame in the caller's thread and returns the snapshot. Deterministic.
- **real time** (``realtime=True``: ``gcs serve``): the feeds are cheap and thread-safe, for the
  event loop. The vision stage runs in a worker thread and the estimators in a worker *process*
  (:class:`EstimatorProcess`), so that neither waits for the other and the EKF's Python work does
  not hold the station's GIL. Each stage takes the newest frame when it is free (*latest wins*:
  a frame replaced while waiting is counted as dropped, nothing queues without bound); IMU samples
  and states are never dropped by a stage: the estimators integrate every one, in order, before
  the frame they precede.

Results go to the ``video_sinks`` after vision (snapshot without estimates: the video need not
wait for the filter) and to the ``sinks`` after the estimators, called on the stage's thread
(they must hand off anything slow).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

import gcs.slam as slam_package
from gcs.config import Config, LaserConfig
from gcs.errors import VisionError
from gcs.inertial import DeadReckoning
from gcs.lifeline import die_with_parent
from gcs.messages import (
    DroneState,
    EkfSnapshot,
    FlightState,
    FlowResult,
    Frame,
    ImuSample,
    LaserReading,
    PoseEstimate,
    Snapshot,
)
from gcs.slam.lifecycle import AIRBORNE, GROUNDED, EkfLifecycle
from gcs.vision.flow import FlowBalancer
from gcs.vision.laser import RangeFinder

log = logging.getLogger(__name__)

Sink = Callable[[Snapshot], None]
BACKLOG = 2000  # IMU samples (10 s at 200 Hz) and states kept waiting for a frame; older ones are dropped
TIMING_WINDOW = 300  # frames over which the per-frame times are summarised
# The estimator process loads (or, the first run after an install, compiles) the EKF's kernels
# before it says it is ready: ~15 s to compile on a quiet machine, minutes on a loaded one. Alive
# and compiling, it is waited for up to this long, with a word every WORKER_START_REPORT_S; dead,
# it fails at once.
WORKER_START_TIMEOUT_S = 600.0
WORKER_START_REPORT_S = 30.0
STOP_TIMEOUT_S = 1.0  # for a worker to end when the pipeline stops, before it is left (thread) or killed (process)


# ------------------------------------------------------------------------------------------------
# The stages (no threads, no I/O)


def _no_flow(t_s: float) -> FlowResult:
    """A flow result that says nothing was tracked (confidence 0)."""
    none = np.zeros((0, 2), np.float32)
    return FlowResult(t_s, none, none, none, none, 0.0, 0.0, 0.0, 0.0, 0.0)


class Vision:
    """Flow balancing and the laser range finder on one frame."""

    def __init__(self, config: Config) -> None:
        self._config = config
        self._flow = FlowBalancer(config.camera, config.flow)
        self._laser = RangeFinder(config.camera, config.laser, config.laser_finder)

    @property
    def laser_config(self) -> LaserConfig:
        return self._laser.laser

    def set_laser(self, laser: LaserConfig) -> None:
        """Use a new laser calibration from the next frame on."""
        self._laser = RangeFinder(self._config.camera, laser, self._config.laser_finder)

    def reset(self) -> None:
        """Forget the previous frame and the filters (the next frame does not follow the last)."""
        self._flow.reset()
        self._laser = RangeFinder(self._config.camera, self._laser.laser, self._config.laser_finder)

    def step(self, frame: Frame, imu: Sequence[ImuSample]) -> tuple[FlowResult, LaserReading]:
        """The frame's flow and laser reading; ``imu``: the samples since the previous frame (for
        de-rotation). A step that fails says so in its result, it never raises."""
        try:
            flow = self._flow.step(frame.image, frame.t_s, imu)
        except VisionError as exc:
            log.warning("flow skipped on frame %d: %s", frame.frame_number, exc)
            flow = _no_flow(frame.t_s)
        try:
            laser = self._laser.step(frame.image, frame.t_s)
        except VisionError as exc:
            laser = LaserReading(frame.t_s, valid=False, reason=str(exc))
        return flow, laser


@dataclasses.dataclass(frozen=True, slots=True)
class Estimate:
    """What the estimators made of one frame.

    Attributes:
        dead_reckoning: IMU-only integration since take-off (``None`` before the first).
        ekf: the EKF's snapshot, with its phase (``None`` before the first flight).
        wall_ms: the estimators' time for this frame, IMU propagation included [ms].
        cpu_ms: the same in their thread's CPU time [ms].
    """

    dead_reckoning: PoseEstimate | None
    ekf: EkfSnapshot | None
    wall_ms: float
    cpu_ms: float


class Estimators:
    """Dead reckoning and the EKF lifecycle, both with W fixed at take-off, both running only in
    flight (from the first state that says the drone is airborne to the one that says it landed).

    Args:
        config: the options.
        target_corners_W: (N, 3) the known target's corners in W [m], or ``None``.
    """

    def __init__(self, config: Config, target_corners_W: np.ndarray | None = None) -> None:
        self._config, self._target = config, target_corners_W
        self._start_afresh()

    def _start_afresh(self) -> None:
        self._lifecycle = EkfLifecycle(self._config, self._target)
        self._dead_reckoning = DeadReckoning()
        self._flying = False

    def step(self, states: Sequence[DroneState], imu: Sequence[ImuSample], frame: Frame,
             reset: str | None = None) -> Estimate:
        """Feed the states and IMU samples since the last frame (merged in time order, a state
        before the IMU sample of the same packet), then the frame. ``reset`` first: ``"ekf"``, the
        operator's reset of the EKF (:meth:`EkfLifecycle.reset`); ``"all"``, both estimators start
        afresh, as before the first take-off (a replay that jumped in time)."""
        started, started_cpu = time.perf_counter(), time.thread_time()
        if reset == "all":
            self._start_afresh()
        elif reset == "ekf":
            self._lifecycle.reset()
        events: list[tuple[float, int, DroneState | ImuSample]] = [(s.t_s, 0, s) for s in states]
        events += [(s.t_s, 1, s) for s in imu]
        events.sort(key=lambda e: (e[0], e[1]))
        for _, kind, item in events:
            if kind == 0:
                self._feed_state(item)
            else:
                self._lifecycle.feed_imu(item)
                if self._flying:  # on the ground it would only drift; its last estimate is held
                    self._dead_reckoning.feed(item)
        ekf = self._lifecycle.feed_frame(frame)
        return Estimate(self._dead_reckoning.estimate(), ekf, (time.perf_counter() - started) * 1000.0,
                        (time.thread_time() - started_cpu) * 1000.0)

    def _feed_state(self, state: DroneState) -> None:
        self._lifecycle.feed_state(state)
        if not self._flying and state.flight_state in AIRBORNE:
            self._flying = True
            roll = state.roll_rad if math.isfinite(state.roll_rad) else 0.0
            pitch = state.pitch_rad if math.isfinite(state.pitch_rad) else 0.0
            self._dead_reckoning.start(state.t_s, roll, pitch)  # W is fixed at take-off
        elif self._flying and state.flight_state in GROUNDED:
            self._flying = False


# ------------------------------------------------------------------------------------------------
# The estimators in a worker process


def warm_up(config: Config, frames: int = 12) -> None:
    """Run the estimators once over a short synthetic flight (a textured view sliding past, the IMU
    at rest), so that the EKF's compiled kernels are loaded (or, on the first run after an install,
    compiled: ~15 s) before a real take-off needs them, not during it."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (config.camera.height_px, config.camera.width_px + 4 * frames),
                                            dtype=np.uint8), (3, 3), 0)
    estimators = Estimators(config, None)
    flying = DroneState(0.0, FlightState.HOVERING, 100.0, 0.0, 0.0, 0.0, 1.0, np.zeros(3))
    period = 1.0 / config.imu.rate_hz
    t_s = 0.0
    for k in range(frames):
        imu = []
        for _ in range(round(1.0 / config.camera.fps / period)):
            t_s += period
            imu.append(ImuSample(t_s, np.array([0.0, 0.0, 9.80665]), np.zeros(3)))
        image = np.ascontiguousarray(texture[:, 4 * k:4 * k + config.camera.width_px])
        estimators.step([flying] if k == 0 else [], imu, Frame(t_s, image, k))


def _worker_main(conn: multiprocessing.connection.Connection, parent_pid: int, config: Config,
                 target_corners_W: np.ndarray | None) -> None:
    """The estimator process: one :meth:`Estimators.step` per message, until the pipe closes
    (which is also how it ends when the station dies, however it dies). The station's death also
    ends it while it warms up and reads no pipe: the parent-death signal (:mod:`gcs.lifeline`)."""
    die_with_parent(parent_pid)
    cv2.setNumThreads(1)  # one core's worth: the other belongs to vision and the link
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the station stops us
    warm_up(config)
    estimators = Estimators(config, target_corners_W)
    conn.send("ready")
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        try:
            result: Estimate | str = estimators.step(*message)
        except Exception as exc:  # a bad frame must never stop the estimators
            log.exception("estimators failed")
            result = f"{type(exc).__name__}: {exc}"
        try:
            conn.send(result)
        except (BrokenPipeError, OSError):
            return


class EstimatorProcess:
    """:class:`Estimators` in a spawned child process, called like the class itself.

    One step at a time: :meth:`step` sends the inputs and waits for the estimate. If the process
    dies, the next :meth:`step` starts a new one (the estimators start afresh: the EKF waits for
    the next take-off) and the death is counted in :attr:`restarts`. :meth:`close` ends it for
    good, from any thread, also while it starts or steps.
    """

    def __init__(self, config: Config, target_corners_W: np.ndarray | None) -> None:
        self._args = (os.getpid(), config,
                      None if target_corners_W is None else np.asarray(target_corners_W, dtype=float))
        self._context = multiprocessing.get_context("spawn")  # fork: a child of a threaded process can hang
        self._process: multiprocessing.process.BaseProcess | None = None
        self._conn: multiprocessing.connection.Connection | None = None
        self._in_step = False  # a step has sent its inputs and not had its answer yet
        self._closed = False
        self.restarts = 0

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def start(self) -> None:
        """Start the process; returns once it has loaded the EKF's compiled kernels (:func:`warm_up`).

        Raises:
            RuntimeError: it did not start within ``WORKER_START_TIMEOUT_S``, or :meth:`close` was
                called meanwhile.
        """
        if self._closed:
            raise RuntimeError("the estimator process is closed")
        parent, child = self._context.Pipe()
        self._process = self._context.Process(target=_worker_main, args=(child, *self._args),
                                              name="gcs-estimators", daemon=True)
        self._process.start()
        child.close()
        self._conn = parent
        if not any(Path(slam_package.__file__).parent.glob("__pycache__/*.nbi")):
            log.warning("compiling the EKF's kernels for this machine (the first run after an install, ~15 s)")
        started = time.monotonic()
        next_report = started + WORKER_START_REPORT_S
        ready = False
        process = self._process
        try:  # in slices: a station told to stop while the kernels compile must not wait for them
            while not self._closed and process.is_alive() and time.monotonic() < started + WORKER_START_TIMEOUT_S:
                if parent.poll(0.1):
                    ready = parent.recv() == "ready"
                    break
                if time.monotonic() >= next_report:
                    log.warning("the estimator process is still loading its kernels (%.0f s)", time.monotonic() - started)
                    next_report += WORKER_START_REPORT_S
        except (EOFError, OSError):
            ready = False
        if not ready:
            code = process.exitcode
            self.stop()
            if self._closed:
                raise RuntimeError("the estimator process was closed while it started")
            if code is not None:
                raise RuntimeError(f"the estimator process exited with code {code} while it started")
            raise RuntimeError(f"the estimator process did not start within {WORKER_START_TIMEOUT_S:.0f} s")

    def stop(self) -> None:
        """End the process: terminated (it keeps nothing worth a clean exit, and a clean exit with
        numba loaded took over a second under load), killed if still there after
        ``STOP_TIMEOUT_S``. Safe from two threads at once (each ends what it took)."""
        process, conn = self._process, self._conn
        self._process = self._conn = None
        if process is not None:
            process.terminate()
            process.join(timeout=STOP_TIMEOUT_S)
            if process.is_alive():
                log.warning("the estimator process (pid %s) did not end on SIGTERM: killing it", process.pid)
                process.kill()
                process.join(timeout=STOP_TIMEOUT_S)
        if conn is not None and not self._in_step:
            conn.close()  # else the step's thread still reads it: it sees the end, and the object closes when dropped

    def abort(self) -> None:
        """From now on nothing starts the process, and a :meth:`start` in progress gives up within
        0.1 s; only sets a flag (safe from a signal handler). :meth:`close` ends the process."""
        self._closed = True

    def close(self) -> None:
        """End the process for good: a later :meth:`step` raises instead of starting a new one."""
        self.abort()
        self.stop()

    def step(self, states: Sequence[DroneState], imu: Sequence[ImuSample], frame: Frame,
             reset: str | None = None) -> Estimate:
        """:meth:`Estimators.step` in the child.

        Raises:
            RuntimeError: the step failed in the child (its error), or the child died (it is
                restarted for the next step).
        """
        if self._process is None:
            self.start()
        conn = self._conn
        if conn is None:  # closed by another thread since
            raise RuntimeError("the estimator process was closed")
        try:
            self._in_step = True
            conn.send((list(states), list(imu), frame, reset))
            result = conn.recv()
        except (EOFError, OSError) as exc:
            if self._closed:
                raise RuntimeError("the estimator process was closed") from exc
            self.restarts += 1
            log.error("the estimator process died (%s); starting a new one", exc)
            self.stop()
            raise RuntimeError(f"the estimator process died: {exc}") from exc
        finally:
            self._in_step = False
        if isinstance(result, str):
            raise RuntimeError(result)
        return result


# ------------------------------------------------------------------------------------------------
# The pipeline


@dataclasses.dataclass(frozen=True)
class PipelineCounters:
    """Frames through each stage, and what was dropped.

    Attributes:
        frames_in: frames fed.
        frames_processed: frames through vision.
        frames_dropped: frames replaced while waiting for vision, or that failed in it.
        estimator_frames: frames through the estimators.
        estimator_skipped: frames vision saw that the estimators skipped (replaced while waiting).
        estimator_errors: estimator steps that failed (their frames are skipped).
        estimator_restarts: times the estimator process died and was started again.
        imu_samples, imu_dropped: IMU samples fed, and dropped because no frame came for so long
            that more than ``BACKLOG`` waited.
        errors: vision steps that failed.
        processing_ms_median: vision's time per frame [ms] (median of the last frames).
        estimator_ms_median: the estimators' own time per frame [ms].
    """

    frames_in: int
    frames_processed: int
    frames_dropped: int
    estimator_frames: int
    estimator_skipped: int
    estimator_errors: int
    estimator_restarts: int
    imu_samples: int
    imu_dropped: int
    errors: int
    processing_ms_median: float
    estimator_ms_median: float


def _median(values: collections.deque[float]) -> float:
    ordered = sorted(values)
    return ordered[len(ordered) // 2] if ordered else math.nan


def _take_until(queue: collections.deque, t_s: float) -> list:
    """Pop the items of a time-ordered deque up to ``t_s``."""
    items = []
    while queue and queue[0].t_s <= t_s:
        items.append(queue.popleft())
    return items


def _grey(frame: Frame) -> Frame:
    """The frame with a grey image: a third of the bytes to the estimator process (the EKF works on
    grey, converted the same way)."""
    if frame.image.ndim != 3:
        return frame
    return dataclasses.replace(frame, image=cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY))


class Pipeline:
    """Vision and the estimators on every frame they can keep up with (module docstring).

    Args:
        config: camera, laser, vision, EKF and lifecycle options.
        sinks: called with each full snapshot.
        video_sinks: called with each snapshot after vision, before the estimators (``ekf`` and
            ``dead_reckoning`` are ``None``).
        target_corners_W: (N, 3) the known target's corners in W, which fix the EKF's scale
            (paper §4.2); ``None`` runs the EKF as plain monocular VIO.
        realtime: worker thread and process, latest frame wins (``gcs serve``); else every frame
            in the caller's thread (lock-step).
    """

    def __init__(self, config: Config, sinks: Sequence[Sink] = (), *, video_sinks: Sequence[Sink] = (),
                 target_corners_W: np.ndarray | None = None, realtime: bool = False) -> None:
        self._sinks = list(sinks)
        self._video_sinks = list(video_sinks)
        self._vision = Vision(config)
        self.realtime = realtime
        self._estimators: Estimators | EstimatorProcess = (
            EstimatorProcess(config, target_corners_W) if realtime else Estimators(config, target_corners_W))
        self._lock = threading.Condition()
        # Waiting for vision: the newest frame, and every state and IMU sample not yet taken.
        self._pending: Frame | None = None
        self._in_vision = False  # a frame is in the vision stage (real time)
        self._imu: collections.deque[ImuSample] = collections.deque()
        self._states: collections.deque[DroneState] = collections.deque()
        self._latest_state: DroneState | None = None
        # Waiting for the estimators: the newest seen snapshot, and the inputs since their last step.
        self._seen: Snapshot | None = None
        self._estimator_imu: list[ImuSample] = []
        self._estimator_states: list[DroneState] = []
        self._reset: str | None = None
        self._vision_reset = False
        self._running = False
        self._stopped = False
        self._threads: list[threading.Thread] = []
        self._frames_in = self._processed = self._dropped = self._errors = 0
        self._estimated = self._estimator_skipped = self._estimator_errors = 0
        self._imu_in = self._imu_dropped = 0
        self._vision_ms: collections.deque[float] = collections.deque(maxlen=TIMING_WINDOW)
        self._estimator_ms: collections.deque[float] = collections.deque(maxlen=TIMING_WINDOW)
        self.latest: Snapshot | None = None
        self.latest_vision: Snapshot | None = None

    # ---------------------------------------------------------------------------------------
    # Feeding (any thread)

    def feed_imu(self, sample: ImuSample) -> None:
        with self._lock:
            self._imu_in += 1
            if len(self._imu) >= BACKLOG:
                self._imu.popleft()
                self._imu_dropped += 1
            self._imu.append(sample)

    def feed_state(self, state: DroneState) -> None:
        with self._lock:
            if len(self._states) >= BACKLOG:
                self._states.popleft()
            self._states.append(state)

    def feed_frame(self, frame: Frame) -> Snapshot | None:
        """A frame: in lock-step, processed at once and its snapshot returned (``None`` if a stage
        failed); in real time, queued for the vision thread (latest wins) and ``None`` returned."""
        with self._lock:
            self._frames_in += 1
            if self.realtime:
                if self._pending is not None:
                    self._dropped += 1
                self._pending = frame
                self._lock.notify_all()
                return None
            work = self._take_for_vision(frame)
        seen = self._see(*work)
        with self._lock:
            self._hand_to_estimators(seen, work[1], work[2])
            if seen is None:
                return None
            work = self._take_for_estimators()
        return self._estimate(*work)

    def set_laser(self, laser: LaserConfig) -> None:
        """Use a new laser calibration from the next frame on."""
        with self._lock:
            self._vision.set_laser(laser)

    def reset_ekf(self) -> None:
        """Restart the EKF at its current estimate before the next frame (W kept)."""
        with self._lock:
            self._reset = self._reset or "ekf"

    def restart(self) -> None:
        """Start vision and the estimators afresh before the next frame, as before the first
        take-off: the input jumps in time (a replay's seek)."""
        with self._lock:
            self._reset = "all"
            self._vision_reset = True

    def ready_for_frame(self) -> bool:
        """No frame waits for either stage: a frame fed now is processed, not dropped (a replay
        feeds every frame this way)."""
        with self._lock:
            return self._pending is None and not self._in_vision and self._seen is None

    def backlog(self) -> int:
        """IMU samples and drone states waiting for either stage (bounded by ``BACKLOG`` each)."""
        with self._lock:
            return len(self._imu) + len(self._states) + len(self._estimator_imu) + len(self._estimator_states)

    @property
    def laser(self) -> LaserConfig:
        return self._vision.laser_config

    @property
    def estimator_pid(self) -> int | None:
        """The estimator process's pid (real time only)."""
        return self._estimators.pid if isinstance(self._estimators, EstimatorProcess) else None

    def counters(self) -> PipelineCounters:
        with self._lock:
            restarts = self._estimators.restarts if isinstance(self._estimators, EstimatorProcess) else 0
            return PipelineCounters(
                self._frames_in, self._processed, self._dropped, self._estimated, self._estimator_skipped,
                self._estimator_errors, restarts, self._imu_in, self._imu_dropped, self._errors,
                _median(self._vision_ms), _median(self._estimator_ms),
            )

    # ---------------------------------------------------------------------------------------
    # The stages' work (callers hold the lock only where they say so)

    def _take_for_vision(self, frame: Frame) -> tuple[Frame, list[ImuSample], list[DroneState]]:
        """(lock held, in the stage's thread) The frame with the samples and states up to it."""
        if self._vision_reset:
            self._vision_reset = False
            self._vision.reset()
        imu, states = _take_until(self._imu, frame.t_s), _take_until(self._states, frame.t_s)
        if states:
            self._latest_state = states[-1]
        return frame, imu, states

    def _see(self, frame: Frame, imu: list[ImuSample], states: list[DroneState]) -> Snapshot | None:
        started = time.perf_counter()
        try:
            flow, laser = self._vision.step(frame, imu)
        except Exception:  # a bad frame must never stop the station
            log.exception("vision failed on frame %d", frame.frame_number)
            with self._lock:
                self._errors += 1
                self._dropped += 1
            return None
        elapsed_ms = (time.perf_counter() - started) * 1000.0
        seen = Snapshot(frame.t_s, frame, self._latest_state, flow, laser, vision_ms=elapsed_ms)
        with self._lock:
            self._processed += 1
            self._vision_ms.append(elapsed_ms)
        self.latest_vision = seen
        self._emit(self._video_sinks, seen)
        return seen

    def _hand_to_estimators(self, seen: Snapshot | None, imu: list[ImuSample], states: list[DroneState]) -> None:
        """(lock held) Queue a seen frame for the estimators, latest wins; its inputs always (also
        those of a frame that vision failed on, ``seen`` ``None``)."""
        if seen is not None:
            if self._seen is not None:
                self._estimator_skipped += 1
            self._seen = seen
        self._estimator_imu += imu
        self._estimator_states += states
        if len(self._estimator_imu) > BACKLOG:  # the estimators have stalled
            self._imu_dropped += len(self._estimator_imu) - BACKLOG
            del self._estimator_imu[:-BACKLOG]
            del self._estimator_states[:-BACKLOG]
        self._lock.notify_all()

    def _take_for_estimators(self) -> tuple[Snapshot, list[DroneState], list[ImuSample], str | None]:
        """(lock held) The newest seen frame and every input since the estimators' last step."""
        seen, self._seen = self._seen, None
        states, imu = self._estimator_states, self._estimator_imu
        self._estimator_states, self._estimator_imu = [], []
        reset, self._reset = self._reset, None
        return seen, states, imu, reset

    def _estimate(self, seen: Snapshot, states: list[DroneState], imu: list[ImuSample],
                  reset: str | None) -> Snapshot | None:
        frame = _grey(seen.frame) if self.realtime else seen.frame
        try:
            estimate = self._estimators.step(states, imu, frame, reset)
        except Exception as exc:
            stopping = self.realtime and not self._running  # the process is being ended
            log.log(logging.DEBUG if stopping else logging.ERROR, "estimators failed on frame %d: %s",
                    seen.frame.frame_number, exc)
            with self._lock:
                self._estimator_errors += 1
            return None
        snapshot = dataclasses.replace(seen, dead_reckoning=estimate.dead_reckoning, ekf=estimate.ekf,
                                       estimator_ms=estimate.wall_ms, estimator_cpu_ms=estimate.cpu_ms)
        with self._lock:
            self._estimated += 1
            self._estimator_ms.append(estimate.wall_ms)
        self.latest = snapshot
        self._emit(self._sinks, snapshot)
        return snapshot

    @staticmethod
    def _emit(sinks: Sequence[Sink], snapshot: Snapshot) -> None:
        for sink in sinks:
            try:
                sink(snapshot)
            except Exception:
                log.exception("snapshot sink %r failed", sink)

    # ---------------------------------------------------------------------------------------
    # Real time: the workers

    def start(self) -> None:
        """Start the vision thread and the estimator process (real time only).

        Raises:
            RuntimeError: the estimator process did not start, or :meth:`abort` or :meth:`stop`
                came first.
        """
        if not self.realtime:
            raise RuntimeError("a lock-step pipeline runs in its caller's thread: there is nothing to start")
        self._estimators.start()
        with self._lock:
            if self._stopped:
                raise RuntimeError("the pipeline was stopped while it started")
            self._running = True
            self._threads = [threading.Thread(target=self._vision_loop, name="gcs-vision", daemon=True),
                             threading.Thread(target=self._estimator_loop, name="gcs-estimators", daemon=True)]
            for thread in self._threads:
                thread.start()

    def abort(self) -> None:
        """Make a :meth:`start` in progress give up soon (it waits for the estimator process, whose
        first start compiles the EKF for ~15 s). Only sets flags: safe from a signal handler."""
        if isinstance(self._estimators, EstimatorProcess):
            self._estimators.abort()

    def stop(self) -> None:
        """Stop the workers for good: each thread ends after the frame in hand, the estimator
        process is ended (:meth:`EstimatorProcess.close`). Bounded: a thread stuck past
        ``STOP_TIMEOUT_S`` is left to die with the station (the threads are daemons)."""
        with self._lock:
            self._running = False
            self._stopped = True
            self._lock.notify_all()
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for thread in self._threads:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))
            if thread.is_alive():
                log.warning("pipeline: the %s thread did not end within %.1f s", thread.name, STOP_TIMEOUT_S)
        self._threads = []
        if isinstance(self._estimators, EstimatorProcess):
            self._estimators.close()

    def _vision_loop(self) -> None:
        while True:
            with self._lock:
                while self._running and self._pending is None:
                    self._lock.wait()
                if not self._running:
                    return
                frame, self._pending = self._pending, None
                work = self._take_for_vision(frame)
                self._in_vision = True
            seen = self._see(*work)
            with self._lock:
                self._in_vision = False
                self._hand_to_estimators(seen, work[1], work[2])

    def _estimator_loop(self) -> None:
        while True:
            with self._lock:
                while self._running and self._seen is None:
                    self._lock.wait()
                if not self._running:
                    return
                work = self._take_for_estimators()
            self._estimate(*work)
