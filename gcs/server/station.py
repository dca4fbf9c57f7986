"""The running station: a drone link, the pipeline, the 3D scene and the hub, wired together.

``Station`` is owned by the FastAPI lifespan: :meth:`Station.start` on start-up,
:meth:`Station.stop` on shutdown. It is given its link (:func:`gcs.link.open_link` makes one from
the ``--source``); the link brings the simulated drone's child process when there is one.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import threading
import time
from pathlib import Path

from gcs.config import Config, LaserConfig
from gcs.errors import GcsError
from gcs.link import Link
from gcs.messages import Command, DroneState, EkfPhase, FlightState, ImuSample, Land, SelectCamera
from gcs.nav.autopilot import NavInput, NavState
from gcs.pipeline import Pipeline
from gcs.record.flight import FlightRecorder
from gcs.record.library import RecordingLibrary
from gcs.server.commands import ON_THE_GROUND, CommandPath, CommandRefused
from gcs.server.hub import Hub
from gcs.server.scene import Scene
from gcs.server.telemetry import Telemetry, telemetry

log = logging.getLogger(__name__)

TELEMETRY_HZ = 25.0
NAV_RECORD_S = 0.5  # the autopilot's status is recorded at each change of state and at least this often
FPS_WINDOW_S = 2.0
# On the way out a flying drone is told to land, and the station waits this long for it to say it
# has. From 1 m the simulated one takes 2.9 s, so it is often still landing when the station goes
# (a landing drone finishes without it); waiting longer left too little of 5 s under load (3 s of
# wait: exits in up to 4.7 s with the CPU oversubscribed eight times).
LAND_WAIT_S = 2.5
SLOW_STOP_S = 0.5  # a part of the station that takes longer to stop is logged as a warning
# The recording is finished last, with what is left of this (at least RECORDING_STOP_MIN_S, at most
# RECORDING_STOP_S) for its queue to be written; past it the file is left as a crash leaves it.
STOP_BUDGET_S = 4.0
RECORDING_STOP_S = 1.5
RECORDING_STOP_MIN_S = 0.3


@dataclasses.dataclass(frozen=True)
class StationSettings:
    """What the station shows and how it serves.

    Attributes:
        source: the ``--source`` the link was made from, for display.
        viser_host, viser_port: the 3D view's address.
        move_timeout_s: a move without a duration ends (hover) after this long unless repeated:
            a browser that dies with a key held must not fly the drone into a wall.
        world: which world a simulated drone flies (:mod:`gcs.sim.perturb`: ``{"world": "ideal"}``
            or a plant's seed and draws), shown in the status and kept in the recordings; ``None``
            for a real drone.
    """

    source: str = "sim"
    viser_host: str = "127.0.0.1"
    viser_port: int = 8080
    move_timeout_s: float = 1.0
    world: dict | None = None


class Station:
    """Everything behind the HTTP API.

    Args:
        config: every component's options.
        link: the drone's link, not started (the station starts and stops it).
        settings: the 3D view's address and the command policy.
        library: where recordings go; ``None`` records nothing. A live link is recorded from
            start-up on (a replay never is).
    """

    def __init__(self, config: Config, link: Link, settings: StationSettings,
                 library: RecordingLibrary | None = None) -> None:
        self.config = config
        self.link = link
        self.settings = settings
        self.library = library
        self.recorder: FlightRecorder | None = None
        self.simulated = link.simulated
        self.commands = CommandPath(link, lambda: self.recorder, settings.move_timeout_s,
                                    replaying=None if link.replay is None else settings.source, nav=config.nav)
        self.pipeline: Pipeline | None = None
        self.scene: Scene | None = None
        self.hub: Hub | None = None
        self.last_imu: ImuSample | None = None
        self._tasks: list[asyncio.Task] = []
        self._frame_times: list[float] = []
        self._last_phase: EkfPhase | None = None
        self._flight_state: FlightState | None = None
        self.flight_state_received_s: float | None = None  # time.monotonic(): first navdata in this state
        self._stopping: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._starting: asyncio.Task | None = None
        self._stop_requested = False
        self.started_s = time.monotonic()
        self.start_error: GcsError | None = None  # why start failed, said by gcs serve once it is down

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    async def start(self) -> None:
        """Start the link, the 3D view, the pipeline and the recording. When :meth:`request_stop`
        comes first, give up and return: the server stops the station next (:meth:`stop` ends
        whatever had started)."""
        self._loop = asyncio.get_running_loop()
        if self._stop_requested:
            return
        self._starting = asyncio.create_task(self._start(), name="station-start")
        try:
            await self._starting
        except asyncio.CancelledError:
            if not self._stop_requested:
                raise
            log.warning("asked to stop while starting: gave up")

    def request_stop(self) -> None:
        """The station will stop (SIGTERM, Ctrl-C): a :meth:`start` in progress gives up. Safe from a
        signal handler: it sets flags and schedules the rest on the event loop."""
        self._stop_requested = True
        if self.pipeline is not None:
            self.pipeline.abort()
        loop, starting = self._loop, self._starting
        if loop is not None and starting is not None and not starting.done():
            with contextlib.suppress(RuntimeError):  # the loop is closed: nothing is starting then
                loop.call_soon_threadsafe(starting.cancel)

    async def _start(self) -> None:
        loop = asyncio.get_running_loop()
        await self.link.start()
        target = self.link.target_corners_W
        self.hub = Hub(loop, self.config.overlay)
        self.scene = Scene(self.config.camera, host=self.settings.viser_host, port=self.settings.viser_port,
                           target_corners_W=target)
        self.scene.start()
        self.pipeline = Pipeline(self.config, sinks=[self._on_snapshot, self.scene.update],
                                 video_sinks=[self.hub.on_snapshot], target_corners_W=target, realtime=True)
        if self._stop_requested:
            self.pipeline.abort()
        await asyncio.to_thread(self.pipeline.start)  # the estimator process takes a second to import
        replay = self.link.replay
        if replay is not None:
            replay.frame_gate = self._pipeline_free
            replay.on_restart = self._restart_estimators
        elif self.library is not None:
            self.start_recording()
        self._tasks = [
            asyncio.create_task(self._pump_frames(), name="station-frames"),
            asyncio.create_task(self._pump_imu(), name="station-imu"),
            asyncio.create_task(self._pump_states(), name="station-states"),
            asyncio.create_task(self._telemetry(), name="station-telemetry"),
        ]
        if replay is None:
            self._tasks.append(asyncio.create_task(self._autopilot(), name="station-autopilot"))
        log.info("station up: source %s, 3D view on http://%s:%d", self.settings.source,
                 self.settings.viser_host, self.scene.port)

    def begin_stopping(self) -> None:
        """Start stopping now; the server calls this as its shutdown begins (SIGTERM, Ctrl-C), so
        that the landing and the end of the video processing overlap with the viewers' connections
        closing. :meth:`stop` waits for it to finish."""
        if self._stopping is None:
            self._stopping = asyncio.create_task(self._stop(), name="station-stop")

    async def stop(self) -> None:
        """Stop (:meth:`begin_stopping`, if not begun) and wait until everything has: a flying drone
        is landed (:meth:`_land`) while the pipeline and the 3D view end, then the link (and the
        simulated drone's process) ends, then the recording. Each part is bounded and logged with
        its time; one that fails does not keep the others from ending."""
        self.begin_stopping()
        await asyncio.shield(self._stopping)

    async def _stop(self) -> None:
        started = time.monotonic()
        # Side by side: the drone lands, then its link ends; the video processing ends. Landing is
        # the drone's own business, the viewers are leaving, and the pipeline's CPU is better spent
        # on the rest of the stop.
        video = []
        if self.pipeline is not None:
            video.append(("pipeline", asyncio.to_thread(self.pipeline.stop)))
        if self.scene is not None:
            video.append(("3D view", asyncio.to_thread(self.scene.stop)))
        await asyncio.gather(self._land_and_unlink(), _each_logged(video))
        if self.recorder is not None:  # last: it records what the link gave until the end
            left_s = STOP_BUDGET_S - (time.monotonic() - started)
            timeout_s = min(RECORDING_STOP_S, max(RECORDING_STOP_MIN_S, left_s))
            await _each_logged([("recording", asyncio.to_thread(self.stop_recording, timeout_s))])
        took_s = time.monotonic() - started
        log.log(logging.WARNING if took_s > STOP_BUDGET_S else logging.INFO, "station stopped in %.2f s", took_s)

    async def _land_and_unlink(self) -> None:
        await _each_logged([("landing", self._land())])
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self.commands.cancel_move_timer()
        await _each_logged([("link", self.link.stop())])

    async def _land(self) -> None:
        """A drone in the air is told to land, and the station waits until it reports landed, its
        link goes down, or ``LAND_WAIT_S`` pass; on the ground, or replaying, nothing happens."""
        state = self.state
        if self.link.replay is not None or self.hub is None or state is None or state.flight_state in ON_THE_GROUND:
            return
        try:
            self.command(Land(), source="station")
        except CommandRefused as exc:
            log.warning("station stopping with the drone %s: cannot land it (%s)", state.flight_state.value, exc)
            return
        log.warning("station stopping with the drone %s: landing it first", state.flight_state.value)
        started = time.monotonic()
        while time.monotonic() - started < LAND_WAIT_S:
            await asyncio.sleep(0.05)
            state = self.state
            if state is not None and state.flight_state in ON_THE_GROUND:
                log.warning("the drone is %s after %.1f s", state.flight_state.value, time.monotonic() - started)
                return
            if not self.link.health().connected:
                log.warning("the link went down while the drone was landing")
                return
        log.warning("the drone did not report landed within %.1f s (it is %s); stopping anyway", LAND_WAIT_S,
                    self.state.flight_state.value)

    # ---------------------------------------------------------------------------------------
    # Recording and replay

    def start_recording(self) -> Path:
        """Start a new recording in the library; its path.

        Raises:
            CommandRefused: already recording, replaying, or no library.
            RecordingError: the file cannot be created.
        """
        if self.link.replay is not None:
            raise CommandRefused("replaying: a replay is not recorded again")
        if self.library is None:
            raise CommandRefused("recording is off (gcs serve --no-record)")
        if self.recorder is not None:
            raise CommandRefused(f"already recording to {self.recorder.path.name}")
        path = self.library.new_path(self.settings.source)
        recorder = FlightRecorder(path, source=self.settings.source, config=self.config,
                                  target_corners_W=self.link.target_corners_W, world=self.world)
        recorder.start()
        self.library.enforce_cap(keep=path)
        self.recorder = recorder
        self.link.tap = recorder
        return path

    def stop_recording(self, timeout_s: float | None = None) -> Path:
        """Finish the recording in progress; its path. ``timeout_s``: see :meth:`FlightRecorder.stop`.

        Raises:
            CommandRefused: not recording.
        """
        recorder = self.recorder
        if recorder is None:
            raise CommandRefused("not recording")
        self.link.tap = None
        self.recorder = None
        recorder.stop(timeout_s)
        return recorder.path

    async def _pipeline_free(self) -> None:
        """The replay's frame gate: wait until a frame would be processed, not dropped."""
        while not self.pipeline.ready_for_frame():
            await asyncio.sleep(0.002)

    def _restart_estimators(self, reason: str) -> None:
        log.info("estimators restarted: %s", reason)
        self.pipeline.restart()
        self.scene.reset()

    # ---------------------------------------------------------------------------------------
    # Link → pipeline

    async def _pump_frames(self) -> None:
        async for frame in self.link.frames():
            self.pipeline.feed_frame(frame)

    async def _pump_imu(self) -> None:
        async for sample in self.link.imu():
            self.last_imu = sample
            self.pipeline.feed_imu(sample)

    async def _pump_states(self) -> None:
        async for state in self.link.states():
            if state.flight_state != self._flight_state:
                self._flight_state, self.flight_state_received_s = state.flight_state, time.monotonic()
            self.pipeline.feed_state(state)

    def _on_snapshot(self, snapshot) -> None:
        """Count the frame; a new take-off (W fixed anew) clears the drawn trajectories, before the
        scene takes the snapshot."""
        now = time.monotonic()
        self._frame_times = [t for t in self._frame_times if now - t < FPS_WINDOW_S] + [now]
        phase = None if snapshot.ekf is None else snapshot.ekf.phase
        if phase == EkfPhase.ACQUIRING and self._last_phase in (None, EkfPhase.ON_GROUND):
            self.scene.reset()
        self._last_phase = phase
        recorder = self.recorder
        if recorder is not None:
            recorder.snapshot(snapshot)

    @property
    def fps(self) -> float:
        now = time.monotonic()
        recent = [t for t in self._frame_times if now - t < FPS_WINDOW_S]
        return len(recent) / FPS_WINDOW_S

    async def _telemetry(self) -> None:
        """Telemetry at a steady rate (:func:`_ticks`)."""
        async for _ in _ticks(1.0 / TELEMETRY_HZ):
            if self.hub.telemetry_clients:
                self.hub.publish_telemetry(self.telemetry().model_dump_json())

    async def _autopilot(self) -> None:
        """The autopilot's own timer: one step every ``NavConfig.control_period_s`` on a fixed grid,
        whether frames arrive or not (the navdata failsafes must fire when nothing does); its
        commands go through the command path with their source. Manual, it still steps (its status
        is shown) but sends nothing."""
        autopilot = self.commands.autopilot
        last_recorded = -math.inf
        refused_logged = ""
        async for _ in _ticks(autopilot.config.control_period_s):
            t_s = time.monotonic()
            inputs = NavInput.of(t_s, self.state, self.link.health(), self.pipeline.latest_vision,
                                 self.pipeline.latest)
            command = autopilot.step(inputs)
            status = autopilot.status
            self.scene.show_nav(status)
            if status.previous is not None:
                log.info("autopilot: %s → %s: %s", status.previous.value, status.state.value, status.reason)
            recorder = self.recorder
            if recorder is not None and (status.previous is not None or t_s - last_recorded >= NAV_RECORD_S):
                recorder.nav_status(status)
                last_recorded = t_s
            if command is None or autopilot.mode != "autonomous":
                continue
            source = "failsafe" if status.state == NavState.FAILSAFE or status.reason.startswith(
                ("navdata", "battery")) else "autopilot"
            try:
                self.command(command, source=source)
                refused_logged = ""
            except CommandRefused as exc:
                if str(exc) != refused_logged:  # once per reason, not 33 times a second
                    log.warning("autopilot: %s refused: %s", type(command).__name__, exc)
                    refused_logged = str(exc)

    # ---------------------------------------------------------------------------------------
    # Commands

    @property
    def state(self) -> DroneState | None:
        return self.link.state

    def command(self, command: Command, duration_s: float | None = None, source: str = "operator") -> None:
        """Send a command through the one command path (:class:`gcs.server.commands.CommandPath`)."""
        self.commands.command(command, duration_s, source)

    def select_camera(self, camera: str) -> None:
        self.command(SelectCamera(camera))

    def set_laser(self, laser: LaserConfig) -> None:
        self.pipeline.set_laser(laser)

    def reset_ekf(self) -> None:
        """Restart the EKF at its current estimate with an empty map (W kept; the EKF's phase then
        says what it does)."""
        self.pipeline.reset_ekf()

    # ---------------------------------------------------------------------------------------
    # What the browsers see

    def status(self) -> dict:
        health = self.link.health()
        state = self.state
        counters = self.pipeline.counters()
        return _finite({
            "source": self.settings.source,
            "simulated": self.simulated,
            "mode": self.commands.mode,
            "nav": {"state": self.commands.autopilot.status.state.value, "reason": self.commands.autopilot.status.reason},
            "flight_state": state.flight_state.value if state else FlightState.UNKNOWN.value,
            "flight_state_received_s": self.flight_state_received_s,
            "battery_percent": state.battery_percent if state else None,
            "camera": self.link.camera,
            "fps": self.fps,
            "latency_ms": self.hub.latency_ms_median(),
            "uptime_s": time.monotonic() - self.started_s,
            "link": dataclasses.asdict(health),
            "counters": dataclasses.asdict(counters),
            "viewers": self.hub.clients(),
            "resources": self.resources(),
            "viser_port": self.scene.port,
            "processes": {"station": os.getpid(), "estimators": self.pipeline.estimator_pid,
                          "simulator": self.link.child_pid},
            "recording": self.recording_status(),
            "replay": None if self.link.replay is None else self.link.replay.status(),
            "world": self.world,
        })

    @property
    def world(self) -> dict | None:
        """Which world is flown (:attr:`StationSettings.world`), with what the simulated drone says
        of itself (its IMU unit); a replay's is its recording's."""
        if self.link.replay is not None:
            return getattr(self.link.replay, "world", None)
        world = self.settings.world
        told = getattr(self.link, "world", None)
        if world is not None and told is not None:
            world = {**world, **{k: v for k, v in told.items() if k not in world}}
        return world

    def resources(self) -> dict:
        """What the station holds, counted on the objects: tasks on the loop, open file descriptors,
        threads, resident memory, and the queues between its parts. A viewer, a request or a long
        flight that leaves something behind shows as one of them growing."""
        scene_pending, scene_points = self.scene.held()
        recorder = self.recorder
        return {"tasks": len(asyncio.all_tasks()), "fds": _open_fds(), "threads": threading.active_count(),
                "rss_bytes": _rss_bytes(), "pipeline_backlog": self.pipeline.backlog(),
                "scene_pending": scene_pending, "scene_points": scene_points,
                "recording_queued": None if recorder is None else recorder.stats.queued}

    def recording_status(self) -> dict | None:
        recorder = self.recorder
        if recorder is None:
            return None
        return {"file": recorder.path.name, "directory": str(recorder.path.parent), "messages": recorder.stats.messages,
                "bytes_in": recorder.stats.bytes_in, "queued": recorder.stats.queued, "error": recorder.error}

    def telemetry(self) -> Telemetry:
        """What the dashboard shows, 25 times a second (:mod:`gcs.server.telemetry`)."""
        return telemetry(self.state, self.pipeline.latest, self.pipeline.latest_vision, self.last_imu,
                         self.link.health(), mode=self.commands.mode, camera=self.link.camera, fps=self.fps,
                         latency_ms=self.hub.latency_ms_median(), counters=dataclasses.asdict(self.pipeline.counters()),
                         nav=self.commands.autopilot.status)


async def _ticks(period_s: float):
    """Yield on a fixed grid of ``period_s``, so that the time a tick's work takes and the loop's lag
    do not slow the rate; a tick missed entirely is skipped, not made up in a burst."""
    loop = asyncio.get_running_loop()
    due = loop.time()
    while True:
        due += period_s
        now = loop.time()
        if due < now - period_s:
            due = now
        await asyncio.sleep(max(0.0, due - now))
        yield


async def _each_logged(parts: list[tuple[str, object]]) -> None:
    """Await the named coroutines of the stop together; log the ones that fail and how long each
    took (a warning past ``SLOW_STOP_S``; the landing waits up to ``LAND_WAIT_S`` on purpose)."""
    async def timed(name: str, coroutine) -> None:
        started = time.monotonic()
        try:
            await coroutine
        except Exception:
            log.exception("stopping: the %s failed", name)
        took_s = time.monotonic() - started
        slow = took_s > SLOW_STOP_S + (LAND_WAIT_S if name == "landing" else 0.0)
        log.log(logging.WARNING if slow else logging.INFO, "stopping: the %s took %.2f s", name, took_s)

    await asyncio.gather(*(timed(name, coroutine) for name, coroutine in parts))


def _open_fds() -> int | None:
    """This process's open file descriptors (``None`` where ``/proc`` does not say)."""
    try:
        return len(os.listdir("/proc/self/fd")) - 1  # less the one listdir holds open
    except OSError:
        return None


def _rss_bytes() -> int | None:
    """This process's resident memory [bytes] (``None`` where ``/proc`` does not say)."""
    try:
        with open("/proc/self/statm") as file:
            return int(file.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def _finite(value):
    """The message with NaN and ±inf replaced by None: JSON has no such numbers."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if hasattr(value, "tolist"):
        return _finite(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
