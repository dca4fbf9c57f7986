"""The station's HTTP side: REST commands, WebSocket video and telemetry, the dashboard.

OpenAPI at ``/docs``. Errors: 422 names the field that failed validation; 409 says why the drone
cannot take a command now (link down, landed and asked to move, ...); emergency is always
accepted. Security (token, cross-origin refusal) is :mod:`gcs.server.security`.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import faulthandler
import json
import logging
import math
import os
import socket
import struct
import sys
import threading
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from gcs import config as gcs_config
from gcs.config import LaserConfig, ardrone_host
from gcs.errors import GcsError, LinkError, RecordingError
from gcs.link import EUROC, check_plant_source, open_link
from gcs.link.faults import parse_fault_spec
from gcs.record.library import RecordingLibrary, default_directory
from gcs.resources import web_dir
from gcs.messages import Emergency, FlatTrim, Hover, Land, Move, TakeOff
from gcs.server.hub import STALL_S, Client
from gcs.server.security import StationGuard, is_loopback, new_token
from gcs.server.commands import CommandRefused
from gcs.server.station import Station, StationSettings
from gcs.server.telemetry import Telemetry
from gcs.sim.perturb import plant_world
from gcs.vision.overlay import LAYERS, layers_of

log = logging.getLogger(__name__)

MAX_WS_MESSAGE = 4096  # a layer toggle is a few dozen bytes
# On SIGTERM or Ctrl-C, how long open connections get to close before their tasks are cancelled and
# the station stops anyway. Unbounded (uvicorn's default), one viewer that stopped reading kept
# the station up for good: the close of a socket with unsent data waits for the peer to read it.
GRACEFUL_SHUTDOWN_S = 1
# How long an idle HTTP connection is kept open. uvicorn's default (5 s) equals httpx's idle expiry
# (5 s): a client reusing its connection just as the server closed it got a ReadError instead of an
# answer, which failed a live flight's status poll. The server must outwait its clients; a stop
# closes idle connections at once whatever this is.
KEEP_ALIVE_S = 30
# From the first SIGTERM or Ctrl-C, the stop (landing included) has this long; past it, every
# thread's stack goes to stderr, for the next engineer, and the process exits at once (its
# children end with it: gcs.lifeline). A station that hangs in its stop is worse than one that
# exits without finishing it: the recording loses under a second, the ports are freed.
EXIT_DEADLINE_S = 4.6
EXIT_OVERRAN = 3
# Once a WebSocket's handler has ended, its peer gets this long to take the last bytes and close;
# then the connection is cut. A plain close waits for the peer to read what is buffered, so a
# viewer that stopped reading kept its socket open for as long as it lived.
WS_CLOSE_GRACE_S = 2.0
# A WebSocket's kernel send buffer [bytes; Linux doubles it]. Autotuned, loopback's grew to 4 MB:
# a hundred JPEGs queued behind a slow viewer (seconds of stale video, defeating latest wins) and
# some 20 s before a viewer that stopped reading filled it and was noticed.
WS_SEND_BUFFER_BYTES = 256 * 1024

Stick = Annotated[float, Field(ge=-1.0, le=1.0)]


# ------------------------------------------------------------------------------------------------
# Models


class CommandResult(BaseModel):
    accepted: bool = True
    command: str


class MoveRequest(BaseModel):
    """Stick fractions in [-1, 1], signs as the FLU angles: roll > 0 right, pitch > 0 forward,
    gaz > 0 up, yaw > 0 turns left. Without ``duration_s`` the move lasts until the next command
    or the station's move timeout (1 s), so hold a key by repeating the request."""

    roll: Stick = 0.0
    pitch: Stick = 0.0
    gaz: Stick = 0.0
    yaw: Stick = 0.0
    duration_s: Annotated[float, Field(gt=0.0, le=10.0)] | None = None


class ModeRequest(BaseModel):
    mode: Literal["manual", "autonomous"]


class CameraRequest(BaseModel):
    camera: Literal["front", "bottom"]


class LaserCalibration(BaseModel):
    """``D = h / tan(m·δy + b)``: h the baseline, m rad per pixel, b the offset."""

    baseline_m: Annotated[float, Field(gt=0.0, le=1.0)]
    m_rad_per_px: Annotated[float, Field(gt=0.0, le=0.1)]
    b_rad: Annotated[float, Field(ge=-0.5, le=0.5)]
    max_range_m: Annotated[float, Field(gt=0.0, le=100.0)]


class ChannelModel(BaseModel):
    age_s: float | None
    packets: int
    bytes: int
    drops: int


class InjectedFaultsModel(BaseModel):
    navdata_relayed: int
    navdata_dropped: int
    navdata_duplicated: int
    navdata_reordered: int
    at_dropped: int
    video_cuts: int
    video_stalls: int
    drone_reboots: int
    video_accepting_s: float | None


class LinkModel(BaseModel):
    connected: bool
    navdata: ChannelModel
    video: ChannelModel
    commands: ChannelModel
    checksum_failures: int
    navdata_lost: int
    navdata_gaps: int
    navdata_longest_gap_s: float
    navdata_wakes: int
    video_reconnects: int
    failsafe_hovers: int
    injected: InjectedFaultsModel | None


class RecordingModel(BaseModel):
    file: str
    directory: str
    messages: int
    bytes_in: int
    queued: int
    error: str | None


class ReplayModel(BaseModel):
    file: str
    position_s: float
    duration_s: float
    speed: float
    achieved_speed: float
    playing: bool
    finished: bool
    damage: str
    note: str


class SeekRequest(BaseModel):
    t_s: Annotated[float, Field(ge=0.0)]


class SpeedRequest(BaseModel):
    speed: Annotated[float, Field(ge=0.25, le=10.0)]


class RecordingFileModel(BaseModel):
    name: str
    bytes: int
    modified: float


class RecordingsModel(BaseModel):
    directory: str | None
    recording: RecordingModel | None
    files: list[RecordingFileModel]


class ViewersModel(BaseModel):
    video: int
    telemetry: int
    pending: int


class ResourcesModel(BaseModel):
    """What the station holds now, counted on the objects themselves: a leak shows as growth."""

    tasks: int
    fds: int | None
    threads: int
    rss_bytes: int | None
    pipeline_backlog: int
    scene_pending: int
    scene_points: int
    recording_queued: int | None


class StatusModel(BaseModel):
    source: str
    simulated: bool
    mode: Literal["manual", "autonomous"]
    nav: dict[str, str]
    flight_state: str
    flight_state_received_s: float | None
    battery_percent: float | None
    camera: str
    fps: float
    latency_ms: float | None
    uptime_s: float
    link: LinkModel
    counters: dict[str, float | int | None]
    viewers: ViewersModel
    resources: ResourcesModel
    viser_port: int
    processes: dict[str, int | None]
    recording: RecordingModel | None
    replay: ReplayModel | None
    # Which world is flown: {"world": "ideal"} (the simulated drone is the filter's model) or
    # {"world": "real", "seed": N, ...its draws} (gcs serve --plant N); a replay's is its recording's;
    # None: a real drone, or a recording that does not say.
    world: dict[str, Any] | None


# ------------------------------------------------------------------------------------------------
# Routes
#
# Every endpoint is ``async``: the station and its link belong to the event loop (a plain ``def``
# would run in the thread pool, beside the loop's own use of the AT socket and timers).


async def _station(request: Request) -> Station:
    return request.app.state.station


StationDep = Annotated[Station, Depends(_station)]


def _send(station: Station, command, name: str, duration_s: float | None = None) -> CommandResult:
    try:
        station.command(command, duration_s)
    except CommandRefused as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from exc
    return CommandResult(command=name)


status_router = APIRouter(prefix="/api", tags=["status"])
commands_router = APIRouter(prefix="/api/commands", tags=["commands"])
settings_router = APIRouter(prefix="/api", tags=["settings"])
stream_router = APIRouter(tags=["streams"])


@status_router.get("/telemetry/schema")
async def telemetry_schema() -> dict:
    """The JSON schema of ``/ws/telemetry``'s messages (the dashboard checks its fields against it)."""
    return Telemetry.model_json_schema()


@status_router.get("/status", response_model=StatusModel)
async def get_status(station: StationDep) -> dict:
    """Link health per channel, flight state, battery, mode, fps, latency, counters."""
    return station.status()


_SIMPLE = {"takeoff": TakeOff, "land": Land, "emergency": Emergency, "hover": Hover, "flat_trim": FlatTrim}


def _simple_command(name: str):
    async def endpoint(station: StationDep) -> CommandResult:
        return _send(station, _SIMPLE[name](), name)

    endpoint.__name__ = f"command_{name}"
    endpoint.__doc__ = {
        "takeoff": "Take off and hover (clears an emergency first).",
        "land": "Land now; sent ahead of anything queued.",
        "emergency": "Cut the motors. Always accepted, link up or not.",
        "hover": "Stop and hold position.",
        "flat_trim": "Re-level the attitude reference; on the ground only.",
    }[name]
    return endpoint


for _name in _SIMPLE:
    commands_router.post(f"/{_name}", response_model=CommandResult,
                         responses={409: {"description": "the drone cannot take it now"}})(_simple_command(_name))


@commands_router.post("/move", response_model=CommandResult, responses={409: {"description": "not flying"}})
async def command_move(body: MoveRequest, station: StationDep) -> CommandResult:
    """Fly with stick fractions (see the model); switches autonomous mode to manual."""
    return _send(station, Move(body.roll, body.pitch, body.gaz, body.yaw), "move", body.duration_s)


@settings_router.post("/mode", responses={409: {"description": "mode not available"}})
async def set_mode(body: ModeRequest, station: StationDep) -> dict:
    """Manual (the operator flies; a flying drone hovers) or autonomous (the autopilot flies the
    corridor strategy, taking off first when on the ground). Any operator command takes over."""
    try:
        station.commands.set_mode(body.mode)
    except CommandRefused as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from exc
    return {"mode": station.commands.mode}


@settings_router.post("/camera", response_model=CommandResult, responses={409: {"description": "link down"}})
async def set_camera(body: CameraRequest, station: StationDep) -> CommandResult:
    """Stream the front or the bottom camera."""
    try:
        station.select_camera(body.camera)
    except CommandRefused as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from exc
    return CommandResult(command=f"camera {body.camera}")


@settings_router.get("/config/laser", response_model=LaserCalibration)
async def get_laser(station: StationDep) -> dict:
    """The laser range finder's calibration in use."""
    return dataclasses.asdict(station.pipeline.laser)


@settings_router.put("/config/laser", response_model=LaserCalibration)
async def put_laser(body: LaserCalibration, station: StationDep) -> dict:
    """Use a new calibration from the next frame on (not written to the config file)."""
    station.set_laser(LaserConfig(**body.model_dump()))
    return dataclasses.asdict(station.pipeline.laser)


recording_router = APIRouter(prefix="/api", tags=["recording"])


@recording_router.get("/recordings", response_model=RecordingsModel)
async def get_recordings(station: StationDep) -> dict:
    """The recording in progress and the recordings in the station's folder, newest first."""
    library = station.library
    return {"directory": None if library is None else str(library.directory),
            "recording": station.recording_status(),
            "files": [] if library is None else [dataclasses.asdict(f) for f in library.files()]}


@recording_router.post("/recording/start", response_model=RecordingModel,
                       responses={409: {"description": "already recording, replaying, or recording off"}})
async def start_recording(station: StationDep) -> dict:
    """Start a new recording (one is started with the station unless ``--no-record``)."""
    try:
        await asyncio.to_thread(station.start_recording)
    except (CommandRefused, RecordingError) as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from exc
    return station.recording_status()


@recording_router.post("/recording/stop", response_model=CommandResult, responses={409: {"description": "not recording"}})
async def stop_recording(station: StationDep) -> CommandResult:
    """Finish the recording in progress (its summary and index are written)."""
    try:
        path = await asyncio.to_thread(station.stop_recording)
    except CommandRefused as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from exc
    return CommandResult(command=f"recording stopped: {path.name}")


replay_router = APIRouter(prefix="/api/replay", tags=["replay"])


def _replay(station: Station):
    if station.link.replay is None:
        raise HTTPException(status_code=409, detail="not replaying: the source is a live drone")
    return station.link.replay


@replay_router.get("", response_model=ReplayModel, responses={409: {"description": "not replaying"}})
async def get_replay(station: StationDep) -> dict:
    """Where the replay is, how long the recording is, its speed."""
    return _replay(station).status()


@replay_router.post("/play", response_model=ReplayModel, responses={409: {"description": "not replaying"}})
async def replay_play(station: StationDep) -> dict:
    """Play (from the start again when it had finished)."""
    replay = _replay(station)
    replay.play()
    return replay.status()


@replay_router.post("/pause", response_model=ReplayModel, responses={409: {"description": "not replaying"}})
async def replay_pause(station: StationDep) -> dict:
    replay = _replay(station)
    replay.pause()
    return replay.status()


@replay_router.post("/speed", response_model=ReplayModel, responses={409: {"description": "not replaying"}})
async def replay_speed(body: SpeedRequest, station: StationDep) -> dict:
    """Replay speed, 0.25 to 10× (the machine may achieve less: every frame is processed)."""
    replay = _replay(station)
    replay.set_speed(body.speed)
    return replay.status()


@replay_router.post("/seek", response_model=ReplayModel,
                    responses={409: {"description": "not replaying"}, 422: {"description": "outside the recording"}})
async def replay_seek(body: SeekRequest, station: StationDep) -> dict:
    """Go to ``t_s`` seconds into the flight. The estimators restart there (the filter cannot jump
    in time); the video resumes at the next keyframe."""
    replay = _replay(station)
    try:
        replay.seek(body.t_s)
    except RecordingError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from exc
    return replay.status()


ekf_router = APIRouter(prefix="/api/ekf", tags=["ekf"])


@ekf_router.post("/reset", response_model=CommandResult)
async def reset_ekf(station: StationDep) -> CommandResult:
    """Restart the EKF at its current estimate with an empty map, from the next frame (W is kept:
    dead reckoning goes on). Its phase says ``recovering`` until vision tracks again, and it looks
    for the known target to re-initialise from it."""
    station.reset_ekf()
    return CommandResult(command="ekf reset")


def _parse_layers(text: str) -> frozenset[str]:
    """Layer names from a WebSocket message ``{"layers": [...]}``; ValueError when malformed."""
    try:
        message = json.loads(text)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None
    layers = message.get("layers") if isinstance(message, dict) else None
    if not isinstance(layers, list) or not all(isinstance(name, str) for name in layers):
        raise ValueError('expected {"layers": [names]}')
    unknown = set(layers) - set(LAYERS)
    if unknown:
        raise ValueError(f"unknown layers {sorted(unknown)}; known: {list(LAYERS)}")
    return frozenset(layers)


async def _serve_client(ws: WebSocket, clients: set[Client], client: Client, send, on_message=None) -> None:
    """Run one client: a sender draining its latest-wins slot, a reader for its messages."""
    await ws.accept()
    clients.add(client)

    async def sender() -> None:
        while True:
            item = await client.get()
            try:
                async with asyncio.timeout(STALL_S):
                    await send(item)
            except TimeoutError:
                log.info("WebSocket client %d stopped reading (a send waited %.0f s): dropped", client.id, STALL_S)
                return

    async def reader() -> None:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            if text is None:
                await ws.send_text(json.dumps({"error": "expected a text message (JSON)"}))
            elif len(text) > MAX_WS_MESSAGE:
                await ws.send_text(json.dumps({"error": f"message over {MAX_WS_MESSAGE} bytes"}))
            elif on_message is not None:
                await on_message(text)

    tasks = [asyncio.create_task(sender()), asyncio.create_task(reader())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        clients.discard(client)
        for task in tasks:
            task.cancel()
        results = await asyncio.gather(*tasks, return_exceptions=True)
        for result in results:
            if isinstance(result, Exception) and not isinstance(result, (WebSocketDisconnect, RuntimeError)):
                log.debug("WebSocket client %d ended: %r", client.id, result)


@stream_router.websocket("/ws/video")
async def ws_video(ws: WebSocket) -> None:
    """JPEG frames with the vision overlays (binary messages), latest wins.

    Send ``{"layers": ["corners", "flow", ...]}`` (text) to choose this viewer's layers.
    """
    station: Station = ws.app.state.station
    hub = station.hub
    client = Client(layers_of(station.config.overlay))

    async def send(item) -> None:
        data, received_s = item
        await ws.send_bytes(data)
        hub.record_sent(received_s)

    async def on_message(text: str) -> None:
        try:
            client.layers = _parse_layers(text)
        except ValueError as exc:  # json.JSONDecodeError included
            await ws.send_text(json.dumps({"error": str(exc)}))
        else:
            await ws.send_text(json.dumps({"layers": sorted(client.layers)}))

    await _serve_client(ws, hub.video_clients, client, send, on_message)


@stream_router.websocket("/ws/telemetry")
async def ws_telemetry(ws: WebSocket) -> None:
    """JSON telemetry at 25 Hz: state, IMU, attitude, altitude, flow, range, TTC, poses, counters."""
    hub = ws.app.state.station.hub
    await _serve_client(ws, hub.telemetry_clients, Client(), ws.send_text)


# ------------------------------------------------------------------------------------------------
# The app


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 naming the fields, like FastAPI's own, but JSON whatever came in.

    FastAPI echoes the offending input, and NaN, ±Infinity (or a number beyond float range) and
    lone surrogates cannot be written as JSON: its handler fails with a 500 on them.
    """
    return JSONResponse(status_code=422, content={"detail": _json_safe(jsonable_encoder(exc.errors()))})


def _json_safe(value):
    """``value`` with non-finite floats as their names and lone surrogates escaped."""
    if isinstance(value, dict):
        return {_json_safe(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    return value


def create_app(station: Station, *, token: str | None, loopback_only: bool) -> FastAPI:
    """The ASGI app around a station (started and stopped by the app's lifespan)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        try:
            try:
                await station.start()
            except GcsError as exc:  # e.g. a port held: said by main in one line, not as a traceback
                station.start_error = exc
            yield
        finally:
            await station.stop()  # also after a failed start: the simulated drone's process must end

    app = FastAPI(title="gcs", summary="Ground control station for one-camera indoor drones",
                  version="0.1.0", lifespan=lifespan)
    app.state.station = station
    app.add_exception_handler(RequestValidationError, _validation_error)
    for router in (status_router, commands_router, settings_router, recording_router, replay_router, ekf_router,
                   stream_router):
        app.include_router(router)
    web = web_dir()
    if web.is_dir():
        app.mount("/", StaticFiles(directory=web, html=True), name="dashboard")
    else:
        log.warning("dashboard files not found in %s: serving the API only", web)
    app.add_middleware(StationGuard, token=token, loopback_only=loopback_only)
    return app


def _server(app: FastAPI, station: Station, **options):
    """The uvicorn server of ``gcs serve``, whose shutdown (SIGTERM, Ctrl-C) is bounded, cuts a start
    in progress short and starts stopping the station at once (landing a flying drone first),
    while the connections close, not after them; its WebSockets are cut ``WS_CLOSE_GRACE_S`` after
    their handler ends if the peer has not closed by then."""
    import uvicorn
    from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

    class StationWebSocket(WebSocketsSansIOProtocol):
        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            sock = transport.get_extra_info("socket")
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, WS_SEND_BUFFER_BYTES)

        async def run_asgi(self) -> None:
            await super().run_asgi()
            self.loop.call_later(WS_CLOSE_GRACE_S, self._cut)

        def _cut(self) -> None:
            if self.disconnected:
                return
            # A reset, not a close: a closed socket with unsent data lingers in the kernel, its
            # buffer held and its peer never told, for as long as the peer keeps its window shut.
            sock = self.transport.get_extra_info("socket")
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.transport.abort()

    class StationServer(uvicorn.Server):
        def handle_exit(self, sig, frame) -> None:
            if not self.should_exit:
                _exit_watchdog(EXIT_DEADLINE_S)
            super().handle_exit(sig, frame)
            station.request_stop()  # a station still starting gives up, it does not finish first

        async def startup(self, sockets=None) -> None:
            await super().startup(sockets)
            if station.start_error is not None:
                self.should_exit = True

        async def shutdown(self, sockets=None) -> None:
            if not self.force_exit:  # a second Ctrl-C: out now
                station.begin_stopping()
            await super().shutdown(sockets)

    return StationServer(uvicorn.Config(app, timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S, timeout_keep_alive=KEEP_ALIVE_S,
                                        ws=StationWebSocket, **options))


def _exit_watchdog(deadline_s: float) -> None:
    """Exit the process ``deadline_s`` from now unless it has exited by then (module constants)."""
    def overran() -> None:
        log.error("the station did not stop within %.1f s of the signal: the threads' stacks, then exit", deadline_s)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stderr.flush()
        os._exit(EXIT_OVERRAN)

    timer = threading.Timer(deadline_s, overran)
    timer.daemon = True
    timer.start()


def main(args) -> int:
    """``gcs serve``."""
    config = gcs_config.load(args.config)
    if args.command == "replay":
        if (args.file is None) == (args.euroc is None):
            raise LinkError("gcs replay takes a recording FILE or --euroc DIR (one of them)")
        args.source = args.file if args.euroc is None else EUROC + args.euroc
    host = ardrone_host(args.source)
    if host is not None:  # a real drone brings its own calibration; the simulated one is the config's
        config, profile = gcs_config.load_drone_profile(config, host)
        if profile is not None:
            print(f"gcs: drone profile {profile} applied over the config", file=sys.stderr, flush=True)
    loopback = is_loopback(args.host)
    token = args.token
    if token is None and not loopback:
        token = new_token()
        print(f"gcs: bound to {args.host}: every /api and /ws request needs the token {token}\n"
              f"     open http://{args.host}:{args.port}/?token={token}", file=sys.stderr, flush=True)
    # viser has no authentication of its own: the 3D view stays on loopback whatever --host says.
    faults = None if args.link_faults is None else parse_fault_spec(args.link_faults)
    plant_seed = getattr(args, "plant", None)
    world = {"world": "ideal"} if args.source == "sim" else None
    check_plant_source(args.source, plant_seed)
    if plant_seed is not None:
        # The station's filter starts from the seed's calibration, drawn round the plant's; the child
        # draws the same plant from the same config file and seed (gcs sim --plant SEED).
        drawn = plant_world(config, plant_seed)
        config, world = drawn.filter_config, drawn.draws
        print(f"gcs: flying seed {plant_seed}'s real-drone plant; the EKF starts from its drawn calibration "
              f"(intrinsics x {drawn.draws['intrinsics_factors']}, mount {drawn.draws['camera_rotation_deg']} deg, "
              f"clock {1000 * drawn.draws['time_offset_error_s']:.1f} ms late)", file=sys.stderr, flush=True)
    link = open_link(args.source, config, sim_port_base=args.sim_port_base, config_path=args.config,
                     replay_speed=args.speed, replay_start_s=args.start, faults=faults, plant_seed=plant_seed)
    if link.replay is not None:
        config = link.replay.config(config)  # a dataset brings its own camera
    library = None
    if config.recording.enabled and not args.no_record and link.replay is None:
        directory = Path(args.record) if args.record else (
            Path(config.recording.directory) if config.recording.directory else default_directory())
        library = RecordingLibrary(directory, config.recording.max_total_mb * 1_000_000)
        print(f"gcs: recording to {directory}/ (--no-record to stop)", file=sys.stderr, flush=True)
    station = Station(config, link, StationSettings(source=args.source, viser_port=args.viser_port, world=world),
                      library)
    app = create_app(station, token=token, loopback_only=loopback)
    print(f"gcs: dashboard on http://{args.host}:{args.port}/  3D view on http://127.0.0.1:{args.viser_port}/",
          file=sys.stderr, flush=True)
    # No per-message deflate: JPEGs do not compress, and zlib on every frame for every viewer
    # was most of the cost of 20 viewers (latency 34 ms against 9 ms for one).
    server = _server(app, station, host=args.host, port=args.port,
                     log_level="warning" if args.verbose == 0 else "info", ws_per_message_deflate=False)
    try:
        server.run()
    except KeyboardInterrupt:  # uvicorn raises the Ctrl-C it handled again once the station is down
        pass
    if station.start_error is not None:
        raise station.start_error
    return 0 if server.started else 3  # 3: uvicorn's start-up failure
