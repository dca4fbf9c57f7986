"""The running station: the drone link, the pipeline, the 3D scene and the hub, wired together.

``Station`` is owned by the FastAPI lifespan: :meth:`Station.start` on start-up,
:meth:`Station.stop` on shutdown. With ``source="sim"`` it first starts ``gcs sim`` in a child
process (its own core, and the link really crosses sockets, DESIGN §5).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import subprocess
import sys
import time

import numpy as np

from gcs.config import ArDroneLinkConfig, Config, LaserConfig
from gcs.errors import GcsError
from gcs.link.ardrone.client import ArDroneLink
from gcs.messages import (
    Command,
    EkfSnapshot,
    DroneState,
    Emergency,
    FlatTrim,
    FlightState,
    Hover,
    ImuSample,
    Land,
    Move,
    SelectCamera,
    TakeOff,
)
from gcs.pipeline import Pipeline
from gcs.server.hub import Hub
from gcs.server.scene import Scene

log = logging.getLogger(__name__)

TELEMETRY_HZ = 25.0
SIM_START_TIMEOUT_S = 20.0
FPS_WINDOW_S = 2.0
ON_THE_GROUND = frozenset({FlightState.LANDED, FlightState.EMERGENCY, FlightState.UNKNOWN, FlightState.INIT})


class CommandRefused(GcsError):
    """The drone cannot take this command now (HTTP 409)."""


@dataclasses.dataclass(frozen=True)
class StationSettings:
    """Where the station gets its drone and where it serves.

    Attributes:
        source: ``"sim"``, or ``"ardrone://HOST"``.
        viser_host, viser_port: the 3D view's address.
        sim_port_base: the simulated drone's navdata port (video +1, AT +2, control +5);
            ``None`` means the standard AR.Drone ports.
        move_timeout_s: a move without a duration ends (hover) after this long unless repeated:
            a browser that dies with a key held must not fly the drone into a wall.
        config_path: the config file the station loaded, handed on to the simulated drone.
    """

    source: str = "sim"
    viser_host: str = "127.0.0.1"
    viser_port: int = 8080
    sim_port_base: int | None = None
    move_timeout_s: float = 1.0
    config_path: str | None = None


def _link_config(config: Config, settings: StationSettings) -> tuple[ArDroneLinkConfig, bool]:
    """The link's configuration for the source, and whether it is the simulator."""
    if settings.source == "sim":
        base = settings.sim_port_base
        sim = config.sim
        ports = (sim.navdata_port, sim.video_port, sim.at_port, sim.control_port) if base is None else (
            base, base + 1, base + 2, base + 5)
        return dataclasses.replace(config.ardrone, host="127.0.0.1", navdata_port=ports[0],
                                   video_port=ports[1], at_port=ports[2], control_port=ports[3]), True
    if settings.source.startswith("ardrone://"):
        host = settings.source.removeprefix("ardrone://").strip("/")
        if not host:
            raise GcsError("--source ardrone://HOST needs a host, e.g. ardrone://192.168.1.1")
        return dataclasses.replace(config.ardrone, host=host), False
    if settings.source.endswith(".mcap"):
        raise GcsError(f"replaying {settings.source}: recordings are not supported yet")
    raise GcsError(f"unknown source {settings.source!r}: expected sim, ardrone://HOST or FILE.mcap")


class Station:
    """Everything behind the HTTP API.

    Args:
        config: every component's options.
        settings: the source and the 3D view's address.
    """

    def __init__(self, config: Config, settings: StationSettings) -> None:
        self.config = config
        self.settings = settings
        self.link_config, self.simulated = _link_config(config, settings)
        self.mode = "manual"
        self.link: ArDroneLink | None = None
        self.pipeline: Pipeline | None = None
        self.scene: Scene | None = None
        self.hub: Hub | None = None
        self.last_imu: ImuSample | None = None
        self._sim_process: subprocess.Popen | None = None
        self._tasks: list[asyncio.Task] = []
        self._move_timer: asyncio.TimerHandle | None = None
        self._frame_times: list[float] = []
        self.started_s = time.monotonic()

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        if self.simulated:
            await self._start_sim()
        self.hub = Hub(loop, self.config.overlay)
        target = None
        if self.simulated:
            from gcs.sim.world import make_world

            target = make_world(self.config.sim.scenario, self.config.sim.seed).target_corners_W
        self.scene = Scene(self.config.camera, host=self.settings.viser_host, port=self.settings.viser_port,
                           target_corners_W=target)
        self.scene.start()
        self.pipeline = Pipeline(self.config, sinks=[self.scene.update, self._count_frame],
                                 video_sinks=[self.hub.on_snapshot], target_corners_W=target)
        self.pipeline.start()
        self.link = ArDroneLink(self.link_config, sim_truth=self.simulated)
        await self.link.start()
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
        if self.link is not None:
            await self.link.stop()
        if self.pipeline is not None:
            self.pipeline.stop()
        if self.scene is not None:
            self.scene.stop()
        if self._sim_process is not None:
            self._sim_process.terminate()
            try:
                await asyncio.to_thread(self._sim_process.wait, 5)
            except subprocess.TimeoutExpired:
                self._sim_process.kill()

    async def _start_sim(self) -> None:
        """``gcs sim`` in a child process; returns once it says it is listening."""
        sim = self.config.sim
        args = [sys.executable, "-m", "gcs", "sim", "--scenario", sim.scenario, "--seed", str(sim.seed)]
        if self.settings.sim_port_base is not None:
            args += ["--port-base", str(self.settings.sim_port_base)]
        if self.settings.config_path is not None:
            args += ["--config", str(self.settings.config_path)]  # the same camera, laser, IMU
        self._sim_process = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
        try:
            line = await asyncio.wait_for(asyncio.to_thread(self._sim_process.stdout.readline),
                                          SIM_START_TIMEOUT_S)
            ready = json.loads(line)
        except (asyncio.TimeoutError, json.JSONDecodeError) as exc:
            self._sim_process.kill()
            raise GcsError(f"the simulated drone did not start (ports in use? try --sim-port-base): {exc}") from exc
        log.info("simulated drone (pid %d) ready: %s", self._sim_process.pid, ready)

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

    def _count_frame(self, snapshot) -> None:
        now = time.monotonic()
        self._frame_times = [t for t in self._frame_times if now - t < FPS_WINDOW_S] + [now]

    @property
    def fps(self) -> float:
        now = time.monotonic()
        recent = [t for t in self._frame_times if now - t < FPS_WINDOW_S]
        return len(recent) / FPS_WINDOW_S

    async def _telemetry(self) -> None:
        while True:
            await asyncio.sleep(1.0 / TELEMETRY_HZ)
            if self.hub.telemetry_clients:
                self.hub.publish_telemetry(json.dumps(self.telemetry(), allow_nan=False))

    # ---------------------------------------------------------------------------------------
    # Commands

    @property
    def state(self) -> DroneState | None:
        return None if self.link is None else self.link.state

    def command(self, command: Command, duration_s: float | None = None) -> None:
        """Send a command, or raise :class:`CommandRefused` saying why it cannot go now."""
        if isinstance(command, Emergency):
            self._cancel_move_timer()
            self.link.send(command)  # always, link up or not
            return
        health = self.link.health()
        if not health.connected:
            raise CommandRefused(f"link down: no navdata for {health.navdata.age_s:.1f} s")
        state = self.state
        flight = state.flight_state if state is not None else FlightState.UNKNOWN
        if isinstance(command, Move):
            if flight in ON_THE_GROUND:
                raise CommandRefused(f"the drone is {flight.value}: take off first")
            if flight in (FlightState.TAKING_OFF, FlightState.LANDING):
                raise CommandRefused(f"the drone is {flight.value}: it takes sticks once hovering")
            if self.mode == "autonomous":
                self.mode = "manual"  # the operator's hand on the sticks overrides the autopilot
            self._arm_move_timer(duration_s if duration_s is not None else self.settings.move_timeout_s)
        elif isinstance(command, FlatTrim) and flight not in ON_THE_GROUND:
            raise CommandRefused(f"flat trim needs the drone on the ground; it is {flight.value}")
        elif isinstance(command, (Hover, Land, TakeOff)):
            self._cancel_move_timer()
        self.link.send(command)

    def set_mode(self, mode: str) -> None:
        if mode == "autonomous":
            raise CommandRefused("autonomous flight needs the autopilot, which this build does not have yet")
        self.mode = mode

    def select_camera(self, camera: str) -> None:
        self.command(SelectCamera(camera))

    def set_laser(self, laser: LaserConfig) -> None:
        self.pipeline.set_laser(laser)

    def reset_ekf(self) -> None:
        """Restart the EKF, dead reckoning and the drawn trajectories; W is fixed anew."""
        self.pipeline.reset_ekf()
        self.scene.reset()

    def _arm_move_timer(self, seconds: float) -> None:
        self._cancel_move_timer()
        self._move_timer = asyncio.get_running_loop().call_later(seconds, self.link.send, Hover())

    def _cancel_move_timer(self) -> None:
        if self._move_timer is not None:
            self._move_timer.cancel()
            self._move_timer = None

    # ---------------------------------------------------------------------------------------
    # What the browsers see

    def status(self) -> dict:
        health = self.link.health()
        state = self.state
        counters = self.pipeline.counters()
        return _finite({
            "source": self.settings.source,
            "simulated": self.simulated,
            "mode": self.mode,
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
        })

    def telemetry(self) -> dict:
        state, snap, imu = self.state, self.pipeline.latest, self.last_imu
        health = self.link.health()
        message: dict = {
            "t_s": state.t_s if state else None,
            "flight_state": state.flight_state.value if state else FlightState.UNKNOWN.value,
            "mode": self.mode,
            "camera": self.link.camera,
            "battery_percent": state.battery_percent if state else None,
            "attitude": None if state is None else {
                "roll_rad": state.roll_rad, "pitch_rad": state.pitch_rad, "yaw_rad": state.yaw_rad},
            "altitude_m": state.altitude_m if state else None,
            "velocity_mps": state.velocity_mps if state else None,
            "imu": None if imu is None else {"accel_mps2": imu.accel_mps2, "gyro_rad_s": imu.gyro_rad_s},
            "flow": None,
            "laser": None,
            "pose": {
                "imu": None,
                "truth": None if state is None or state.truth is None else {
                    "p_m": state.truth.p_B_in_W_m, "q_wxyz": state.truth.q_WB},
                "ekf": None,
            },
            "link": {"connected": health.connected, "navdata_age_s": health.navdata.age_s,
                     "video_age_s": health.video.age_s},
            "fps": self.fps,
            "latency_ms": self.hub.latency_ms_median(),
            "counters": dataclasses.asdict(self.pipeline.counters()),
        }
        if snap is not None:
            message["flow"] = {
                "sum_left": snap.flow.sum_left, "sum_right": snap.flow.sum_right, "omega": snap.flow.omega,
                "yaw_command": snap.flow.yaw_command, "confidence": snap.flow.confidence,
                "ttc_s": snap.flow.ttc_s, "features": len(snap.flow.points_left) + len(snap.flow.points_right)}
            message["laser"] = {"valid": snap.laser.valid, "range_m": snap.laser.range_m,
                                "ttc_s": snap.laser.ttc_s, "reason": snap.laser.reason}
            if snap.dead_reckoning is not None:
                message["pose"]["imu"] = {"p_m": snap.dead_reckoning.p_B_in_W_m,
                                          "q_wxyz": snap.dead_reckoning.q_WB}
            if snap.ekf is not None:
                message["pose"]["ekf"] = _ekf_telemetry(snap.ekf)
        return _finite(message)


def _ekf_telemetry(ekf: EkfSnapshot) -> dict:
    """The EKF's pose, its uncertainty and the state of its map, for the browsers."""
    P = np.asarray(ekf.pose_covariance, dtype=float)
    return {
        "p_m": ekf.p_B_in_W_m, "q_wxyz": ekf.q_WB, "v_mps": ekf.v_B_in_W_mps,
        "position_sigma_m": np.sqrt(np.clip(np.diag(P)[:3], 0.0, None)),
        "attitude_sigma_rad": np.sqrt(np.clip(np.diag(P)[3:6], 0.0, None)),
        "position_covariance": P[:3, :3],
        "accel_bias_mps2": ekf.accel_bias_mps2, "gyro_bias_rad_s": ekf.gyro_bias_rad_s,
        "status": ekf.status, "vision_ok": ekf.vision_ok, "target_acquired": ekf.target_acquired,
        "features": len(ekf.feature_ids), "in_view": ekf.n_in_view, "matched": ekf.n_matched,
        "processing_ms": ekf.processing_ms,
    }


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
