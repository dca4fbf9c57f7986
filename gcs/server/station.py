"""The running station: a drone link, the pipeline, the 3D scene and the hub, wired together.

``Station`` is owned by the FastAPI lifespan: :meth:`Station.start` on start-up,
:meth:`Station.stop` on shutdown. It is given its link (:func:`gcs.link.open_link` makes one from
the ``--source``); the link brings the simulated drone's child process when there is one.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import os
import time
from pathlib import Path

from gcs.config import Config, LaserConfig
from gcs.link import Link
from gcs.messages import Command, DroneState, EkfPhase, FlightState, ImuSample, SelectCamera
from gcs.pipeline import Pipeline
from gcs.record.flight import FlightRecorder
from gcs.record.library import RecordingLibrary
from gcs.server.commands import CommandPath, CommandRefused
from gcs.server.hub import Hub
from gcs.server.scene import Scene
from gcs.server.telemetry import Telemetry, telemetry

log = logging.getLogger(__name__)

TELEMETRY_HZ = 25.0
FPS_WINDOW_S = 2.0


@dataclasses.dataclass(frozen=True)
class StationSettings:
    """What the station shows and how it serves.

    Attributes:
        source: the ``--source`` the link was made from, for display.
        viser_host, viser_port: the 3D view's address.
        move_timeout_s: a move without a duration ends (hover) after this long unless repeated:
            a browser that dies with a key held must not fly the drone into a wall.
    """

    source: str = "sim"
    viser_host: str = "127.0.0.1"
    viser_port: int = 8080
    move_timeout_s: float = 1.0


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
                                    replaying=None if link.replay is None else settings.source)
        self.pipeline: Pipeline | None = None
        self.scene: Scene | None = None
        self.hub: Hub | None = None
        self.last_imu: ImuSample | None = None
        self._tasks: list[asyncio.Task] = []
        self._frame_times: list[float] = []
        self._last_phase: EkfPhase | None = None
        self.started_s = time.monotonic()

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        await self.link.start()
        target = self.link.target_corners_W
        self.hub = Hub(loop, self.config.overlay)
        self.scene = Scene(self.config.camera, host=self.settings.viser_host, port=self.settings.viser_port,
                           target_corners_W=target)
        self.scene.start()
        self.pipeline = Pipeline(self.config, sinks=[self._on_snapshot, self.scene.update],
                                 video_sinks=[self.hub.on_snapshot], target_corners_W=target, realtime=True)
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
        log.info("station up: source %s, 3D view on http://%s:%d", self.settings.source,
                 self.settings.viser_host, self.scene.port)

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await self.link.stop()
        if self.pipeline is not None:
            await asyncio.to_thread(self.pipeline.stop)
        if self.recorder is not None:
            await asyncio.to_thread(self.stop_recording)
        if self.scene is not None:
            self.scene.stop()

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
                                  target_corners_W=self.link.target_corners_W)
        recorder.start()
        self.library.enforce_cap(keep=path)
        self.recorder = recorder
        self.link.tap = recorder
        return path

    def stop_recording(self) -> Path:
        """Finish the recording in progress; its path.

        Raises:
            CommandRefused: not recording.
        """
        recorder = self.recorder
        if recorder is None:
            raise CommandRefused("not recording")
        self.link.tap = None
        self.recorder = None
        recorder.stop()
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
        """Telemetry at a steady rate: ticks on a fixed grid, so that the time a tick takes and
        the loop's lag do not slow it; a tick missed entirely is skipped, not sent in a burst."""
        loop = asyncio.get_running_loop()
        period = 1.0 / TELEMETRY_HZ
        due = loop.time()
        while True:
            due += period
            now = loop.time()
            if due < now - period:
                due = now
            await asyncio.sleep(max(0.0, due - now))
            if self.hub.telemetry_clients:
                self.hub.publish_telemetry(self.telemetry().model_dump_json())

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
            "flight_state": state.flight_state.value if state else FlightState.UNKNOWN.value,
            "battery_percent": state.battery_percent if state else None,
            "camera": self.link.camera,
            "fps": self.fps,
            "latency_ms": self.hub.latency_ms_median(),
            "uptime_s": time.monotonic() - self.started_s,
            "link": dataclasses.asdict(health),
            "counters": dataclasses.asdict(counters),
            "viewers": {"video": len(self.hub.video_clients), "telemetry": len(self.hub.telemetry_clients)},
            "viser_port": self.scene.port,
            "processes": {"station": os.getpid(), "estimators": self.pipeline.estimator_pid,
                          "simulator": self.link.child_pid},
            "recording": self.recording_status(),
            "replay": None if self.link.replay is None else self.link.replay.status(),
        })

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
                         latency_ms=self.hub.latency_ms_median(), counters=dataclasses.asdict(self.pipeline.counters()))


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
