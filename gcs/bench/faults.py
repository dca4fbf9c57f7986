"""``gcs bench faults``: what the station does when things go wrong, on a real ``gcs serve``.

Each part runs a station of its own (:class:`gcs.eval.station.ServeProcess`, its simulated drone
on loopback) and drives it as browsers and operators do, over REST and WebSockets:

- **EMERGENCY under load**: ``viewers`` video viewers draining the video, REST commands at
  ``rest_hz`` from other clients, ``cpu_load`` processes spinning on the CPU beside the station's
  vision and estimators; ``tries`` times the drone takes off, hovers and is sent EMERGENCY. The
  latency is from just before the ``POST`` to the station taking in the first navdata that shows
  the emergency state (``flight_state_received_s`` in ``/api/status``: both are
  ``time.monotonic()``, one clock for every process of the machine).
- **Viewer storm**: ``clients`` WebSocket clients (video and telemetry) connecting and leaving in
  a loop for ``seconds``, a third of them without a close frame (the TCP connection cut), while
  one viewer stays connected throughout and one stops reading (a socket that never reads, its
  receive buffer small). The station's own counts (``resources`` and ``viewers`` in
  ``/api/status``: tasks, file descriptors, viewers, filled slots) before and after; the staying
  viewer's frame rate during the storm against before it; when the station cut the stalled one.
- **Long flight**: take off, fly a pattern (turns, climbs, short legs out and back) for
  ``seconds``, taking off again should the drone end up on the floor; ``/api/status`` sampled
  every ``sample_s``: resident memory at ``memory_at_s`` and at the end, the queues between the
  station's parts, the trajectory points kept, the counters' balance, the latency early and late.

The machine is shared: the figures are what was measured, load included; ``cpu`` names the
processor.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import dataclasses
import json
import logging
import os
import random
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import time

import httpx
import websockets

from gcs.bench.common import cpu_name
from gcs.errors import GcsError
from gcs.eval.station import ServeProcess

log = logging.getLogger(__name__)

GOAL_EMERGENCY_MEDIAN_MS = 100.0
GOAL_EMERGENCY_MAX_MS = 250.0
GOAL_STEADY_RATIO = 0.9
GOAL_MEMORY_GROWTH = 0.10
FLYING = ("hovering", "flying")
ON_THE_FLOOR = ("landed", "emergency")
START_TIMEOUT_S = 300.0  # for a station to be ready: the shared machine may be loaded many times over
STATE_TIMEOUT_S = 60.0  # for a take-off, or an emergency to show (the machine may be loaded)
BASELINE_S = 10.0  # the staying viewer's frame rate before the storm, measured over this long
SETTLE_S = 30.0  # after the storm, for the station to let go of what the clients held
PARTS = ("emergency", "storm", "flight")
STALL_RCVBUF = 4096  # the stalled viewer's receive buffer [bytes]: its window fills within a frame


@dataclasses.dataclass(frozen=True)
class FaultOptions:
    """Every part's size (``gcs bench faults``' flags, whose defaults are the figures' own)."""

    tries: int
    viewers: int
    rest_hz: float
    cpu_load: int
    storm_clients: int
    storm_s: float
    flight_s: float
    memory_at_s: float
    sample_s: float
    parts: tuple[str, ...] = PARTS


# ------------------------------------------------------------------------------------------------
# Clients


async def _status(api: httpx.AsyncClient) -> dict:
    response = await api.get("/api/status")
    response.raise_for_status()
    return response.json()


async def _wait_state(api: httpx.AsyncClient, states: tuple[str, ...], timeout_s: float = STATE_TIMEOUT_S,
                      period_s: float = 0.05, since_s: float | None = None) -> dict:
    """The first status in one of ``states``; with ``since_s``, also with ``flight_state_received_s``
    after it: the flight state is the link's latest, its time the station's own intake of it, which
    can come a moment later."""
    deadline = time.monotonic() + timeout_s
    while True:
        status = await _status(api)
        received_s = status["flight_state_received_s"]
        if status["flight_state"] in states and (since_s is None or (received_s is not None and received_s > since_s)):
            return status
        if time.monotonic() > deadline:
            raise GcsError(f"the drone was {status['flight_state']}, not {'/'.join(states)}, after {timeout_s:.0f} s")
        await asyncio.sleep(period_s)


async def _take_off(api: httpx.AsyncClient) -> None:
    """Take off (from an emergency too, once the drone is on the floor) and wait until it hovers."""
    await _wait_state(api, ON_THE_FLOOR + FLYING)
    deadline = time.monotonic() + STATE_TIMEOUT_S
    while (await _status(api))["flight_state"] not in FLYING:
        if time.monotonic() > deadline:
            raise GcsError(f"the drone did not take off within {STATE_TIMEOUT_S:.0f} s")
        await api.post("/api/commands/takeoff")  # 409 while the link is down: try again
        await asyncio.sleep(0.5)


class _Viewer:
    """A video or telemetry WebSocket that reads everything, counting messages with their times.

    With ``reconnect``, a connection the station ends is made again and counted (``reconnects``):
    a long flight must not end because its viewer once was; otherwise the end is an error.
    """

    def __init__(self, url: str, reconnect: bool = False) -> None:
        self.url = url
        self.reconnect = reconnect
        self.reconnects = 0
        self.times: list[float] = []

    async def run(self) -> None:
        while True:
            try:
                async with websockets.connect(self.url, max_size=2**23) as ws:
                    async for _ in ws:
                        self.times.append(time.monotonic())
            except (OSError, websockets.WebSocketException):
                if not self.reconnect:
                    raise
            if not self.reconnect:
                raise GcsError(f"the station closed the viewer of {self.url}")
            self.reconnects += 1
            await asyncio.sleep(0.5)

    def rate(self, t0: float, t1: float) -> float:
        return sum(t0 <= t < t1 for t in self.times) / (t1 - t0)


async def _rest_load(api: httpx.AsyncClient, hz: float, answered: list[float]) -> None:
    """Commands at ``hz`` (hover: harmless in every state), each answer's time kept [s]."""
    period = 1.0 / hz
    due = time.monotonic()
    while True:
        due += period
        sent = time.monotonic()
        await api.post("/api/commands/hover")
        answered.append(time.monotonic() - sent)
        await asyncio.sleep(max(0.0, due - time.monotonic()))


def _spin_processes(count: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)
            for _ in range(count)]


def _end(processes: list[subprocess.Popen]) -> None:
    for process in processes:
        process.kill()
    for process in processes:
        process.wait()


async def _cancel(tasks: list[asyncio.Task]) -> None:
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


def _median(values) -> float | None:
    values = [v for v in values if v is not None]
    return round(statistics.median(values), 2) if values else None


# ------------------------------------------------------------------------------------------------
# EMERGENCY under load


async def emergency_under_load(station: ServeProcess, options: FaultOptions) -> dict:
    """EMERGENCY's latency, ``options.tries`` times, with the load of the module docstring."""
    viewers = [_Viewer(f"{station.ws_url}/ws/video") for _ in range(options.viewers)]
    tasks = [asyncio.create_task(v.run()) for v in viewers]
    answered: list[float] = []
    latencies_ms: list[float] = []
    answers_ms: list[float] = []
    clients = 4  # the REST load comes from several clients (connections) at once
    spinners = _spin_processes(options.cpu_load)
    try:
        async with contextlib.AsyncExitStack() as stack:
            api = await stack.enter_async_context(httpx.AsyncClient(base_url=station.base_url, timeout=10.0))
            for _ in range(clients):
                loader = await stack.enter_async_context(httpx.AsyncClient(base_url=station.base_url, timeout=10.0))
                tasks.append(asyncio.create_task(_rest_load(loader, options.rest_hz / clients, answered)))
            first = await _status(api)
            t_first = time.monotonic()
            for _ in range(options.tries):
                await _take_off(api)
                await asyncio.sleep(random.uniform(0.5, 1.0))  # the estimators at work; off the keep-alive grid
                sent = time.monotonic()
                response = await api.post("/api/commands/emergency")
                answers_ms.append((time.monotonic() - sent) * 1000.0)
                response.raise_for_status()
                status = await _wait_state(api, ("emergency",), period_s=0.01, since_s=sent)
                latencies_ms.append((status["flight_state_received_s"] - sent) * 1000.0)
            last = await _status(api)
            t_last = time.monotonic()
            for task in tasks:
                if task.done():
                    task.result()  # a viewer or a load client failed: say why
    finally:
        _end(spinners)
        await _cancel(tasks)
    counters = {k: last["counters"][k] - first["counters"][k]
                for k in ("frames_in", "frames_processed", "frames_dropped", "estimator_frames", "estimator_skipped")}
    frames_in = max(counters["frames_in"], 1)
    return {
        "tries": len(latencies_ms),
        "latency_ms_median": _median(latencies_ms),
        "latency_ms_max": round(max(latencies_ms), 2),
        "latencies_ms": [round(v, 2) for v in latencies_ms],
        "answer_ms_median": _median(answers_ms),
        "viewers": options.viewers,
        "viewer_fps_median": _median(v.rate(t_first, t_last) for v in viewers),
        "rest_hz": round(len(answered) / (t_last - t_first), 1),
        "rest_ms_median": _median(1000.0 * a for a in answered),
        "cpu_load_processes": options.cpu_load,
        # how busy the pipeline was: the frames vision dropped (newest wins), the estimators skipped
        "vision_fraction": round(counters["frames_processed"] / frames_in, 3),
        "estimator_fraction": round(counters["estimator_frames"] / frames_in, 3),
        "load_average_1min": os.getloadavg()[0],
        "goal_median_ms": GOAL_EMERGENCY_MEDIAN_MS,
        "goal_max_ms": GOAL_EMERGENCY_MAX_MS,
    }


# ------------------------------------------------------------------------------------------------
# Viewer storm


def _stalled_socket(station: ServeProcess) -> socket.socket:
    """A video WebSocket, handshake done, that never reads again (its receive buffer tiny)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, STALL_RCVBUF)
    sock.settimeout(10.0)
    sock.connect(("127.0.0.1", station.port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(f"GET /ws/video HTTP/1.1\r\nHost: 127.0.0.1:{station.port}\r\nUpgrade: websocket\r\n"
                 f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(1)
        if not chunk:
            raise GcsError("the station closed the stalling viewer's handshake")
        head += chunk
    if not head.startswith(b"HTTP/1.1 101"):
        raise GcsError(f"the stalling viewer was refused: {head.splitlines()[0]!r}")
    return sock


def _cut_by_peer(sock: socket.socket) -> bool:
    """Whether the station has cut the connection (hang-up or reset), without reading from it."""
    poller = select.poll()
    poller.register(sock, select.POLLHUP | select.POLLERR | getattr(select, "POLLRDHUP", 0))
    return any(events & (select.POLLHUP | select.POLLERR | getattr(select, "POLLRDHUP", 0))
               for _, events in poller.poll(0))


async def _storm_client(url_of, deadline: float, rng: random.Random, counts: dict) -> None:
    """Connect, read a while, leave (a third of the times with no close frame); again until ``deadline``."""
    k = 0
    while time.monotonic() < deadline:
        kind = ("video", "telemetry")[k % 2]
        k += 1
        try:
            async with contextlib.AsyncExitStack() as stack:
                ws = await stack.enter_async_context(websockets.connect(url_of(kind), max_size=2**23, close_timeout=1))
                counts["connects"] += 1
                stay = time.monotonic() + rng.uniform(0.2, 2.0)
                with contextlib.suppress(TimeoutError):
                    while (left := stay - time.monotonic()) > 0:
                        async with asyncio.timeout(left):
                            await ws.recv()
                if rng.random() < 1 / 3:
                    ws.transport.abort()  # gone without a close frame
                    counts["aborted"] += 1
        except (OSError, websockets.WebSocketException) as exc:
            counts["errors"] += 1
            counts["last_error"] = repr(exc)
            await asyncio.sleep(0.2)


def _held(status: dict) -> dict:
    resources, viewers = status["resources"], status["viewers"]
    return {"tasks": resources["tasks"], "fds": resources["fds"], "threads": resources["threads"],
            "video_viewers": viewers["video"], "telemetry_viewers": viewers["telemetry"],
            "filled_slots": viewers["pending"]}


# The staying viewer, in a process of its own: in the storm's process its reads would wait behind
# the hundred others', and what it got would measure this bench, not the station. It prints the
# time.monotonic() of each message (one clock for every process of the machine).
STEADY_VIEWER = """
import sys, time
from websockets.sync.client import connect
with connect(sys.argv[1], max_size=2**23) as ws:
    for _ in ws:
        print(f"{time.monotonic():.4f}", flush=True)
"""


class _SteadyViewer:
    """:data:`STEADY_VIEWER` in a subprocess, its message times read back from a file."""

    def __init__(self, url: str, path) -> None:
        self._path = path
        with open(path, "w") as out:
            self._process = subprocess.Popen([sys.executable, "-c", STEADY_VIEWER, url], stdin=subprocess.DEVNULL,
                                             stdout=out, stderr=subprocess.DEVNULL)

    @property
    def times(self) -> list[float]:
        with open(self._path) as file:
            return [float(line) for line in file.read().splitlines()[:-1]]  # the last may be half written

    def rate(self, t0: float, t1: float) -> float:
        return sum(t0 <= t < t1 for t in self.times) / (t1 - t0)

    def alive(self) -> bool:
        return self._process.poll() is None

    def stop(self) -> None:
        self._process.kill()
        self._process.wait()


async def viewer_storm(station: ServeProcess, options: FaultOptions) -> dict:
    """The storm of the module docstring; what it left behind and what the staying viewer got."""
    tasks: list[asyncio.Task] = []
    counts = {"connects": 0, "aborted": 0, "errors": 0, "last_error": None}
    folder = tempfile.TemporaryDirectory(prefix="gcs-bench-storm-")
    steady = _SteadyViewer(f"{station.ws_url}/ws/video", os.path.join(folder.name, "steady"))
    try:
        async with httpx.AsyncClient(base_url=station.base_url, timeout=10.0) as api:
            deadline = time.monotonic() + STATE_TIMEOUT_S
            while not steady.times:
                if not steady.alive() or time.monotonic() > deadline:
                    raise GcsError("the staying viewer got no video")
                await asyncio.sleep(0.1)
            t0 = time.monotonic()
            await asyncio.sleep(BASELINE_S)
            before = _held(await _status(api))
            t_storm = time.monotonic()
            stalled = await asyncio.to_thread(_stalled_socket, station)
            stalled_cut_s = None
            deadline = t_storm + options.storm_s
            rng = random.Random(0)
            tasks += [asyncio.create_task(_storm_client(lambda kind: f"{station.ws_url}/ws/{kind}", deadline,
                                                        random.Random(rng.random()), counts))
                      for _ in range(options.storm_clients)]
            peak = dict(before)
            while time.monotonic() < deadline:
                await asyncio.sleep(0.5)
                now = _held(await _status(api))
                peak = {k: max(peak[k], now[k]) for k in peak}
                if stalled_cut_s is None and _cut_by_peer(stalled):
                    stalled_cut_s = round(time.monotonic() - t_storm, 2)
            await asyncio.gather(*tasks)
            t_end = time.monotonic()
            # the steady viewer's share, and the station letting go of the stalled one, settle now
            settle_deadline = t_end + SETTLE_S
            while True:
                if stalled_cut_s is None and _cut_by_peer(stalled):
                    stalled_cut_s = round(time.monotonic() - t_storm, 2)
                after = _held(await _status(api))
                settled = all(after[k] <= before[k] for k in ("tasks", "fds", "video_viewers", "telemetry_viewers"))
                if (settled and stalled_cut_s is not None) or time.monotonic() > settle_deadline:
                    break
                await asyncio.sleep(0.25)
            stalled.close()
            if not steady.alive():
                raise GcsError("the station dropped the staying viewer")
        baseline_fps = steady.rate(t0, t_storm)
        storm_fps = steady.rate(t_storm, t_end)
    finally:
        await _cancel(tasks)
        steady.stop()
        folder.cleanup()
    return {
        "clients": options.storm_clients,
        "seconds": options.storm_s,
        "connects": counts["connects"],
        "left_without_close": counts["aborted"],
        "client_errors": counts["errors"],
        "last_client_error": counts["last_error"],
        "before": before,
        "peak": peak,
        "after": after,
        "left_behind": {k: after[k] - before[k] for k in before},
        "steady_fps_before": round(baseline_fps, 2),
        "steady_fps_during": round(storm_fps, 2),
        "steady_ratio": round(storm_fps / baseline_fps, 3) if baseline_fps else None,
        "stalled_viewer_cut_after_s": stalled_cut_s,
        "goal_steady_ratio": GOAL_STEADY_RATIO,
    }


# ------------------------------------------------------------------------------------------------
# Long flight

# The pattern: (stick fractions roll, pitch, gaz, yaw; seconds), out and back so that the drone
# stays near where it took off.
PATTERN = (((0, 0, 0, 0.5), 3.0), ((0, 0, 0, -0.5), 3.0), ((0, 0, 0.4, 0), 1.0), ((0, 0, -0.4, 0), 1.0),
           ((0, 0.2, 0, 0), 1.0), ((0, -0.2, 0, 0), 1.0), ((0.2, 0, 0, 0), 1.0), ((-0.2, 0, 0, 0), 1.0))
MOVE_HZ = 5.0


async def _pilot(api: httpx.AsyncClient, flight: dict) -> None:
    """Fly ``PATTERN`` round and round; take off again whenever the drone is back on the floor."""
    period = 1.0 / MOVE_HZ
    while True:
        for (roll, pitch, gaz, yaw), seconds in PATTERN:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    response = await api.post("/api/commands/move", json={
                        "roll": roll, "pitch": pitch, "gaz": gaz, "yaw": yaw, "duration_s": 2 * period})
                    if response.status_code == 409:  # on the floor (a wall, an emergency): up again
                        flight["takeoffs"] += 1
                        await _take_off(api)
                    flight["moves"] += 1
                except (httpx.HTTPError, GcsError) as exc:  # a slow answer or take-off: say so, fly on
                    flight["pilot_errors"] += 1
                    log.info("long flight: %r", exc)
                await asyncio.sleep(period)


def _third_median(samples: list[dict], key, which: int) -> float | None:
    n = len(samples)
    part = samples[which * n // 3:(which + 1) * n // 3] if n >= 3 else samples
    return _median(key(s) for s in part)


async def long_flight(station: ServeProcess, options: FaultOptions) -> dict:
    """The long flight of the module docstring."""
    viewer = _Viewer(f"{station.ws_url}/ws/video", reconnect=True)
    telemetry = _Viewer(f"{station.ws_url}/ws/telemetry", reconnect=True)
    tasks = [asyncio.create_task(viewer.run()), asyncio.create_task(telemetry.run())]
    flight = {"takeoffs": 1, "moves": 0, "pilot_errors": 0, "status_errors": 0}
    samples: list[dict] = []
    try:
        async with httpx.AsyncClient(base_url=station.base_url, timeout=10.0) as api:
            await _take_off(api)
            t0 = time.monotonic()
            tasks.append(asyncio.create_task(_pilot(api, flight)))
            while (t := time.monotonic() - t0) < options.flight_s:
                await asyncio.sleep(min(options.sample_s, max(0.0, options.flight_s - t)))
                sent = time.monotonic()
                try:
                    status = await _status(api)
                except httpx.HTTPError as exc:
                    flight["status_errors"] += 1
                    log.info("long flight: status: %r", exc)
                    continue
                status["t_s"], status["rest_ms"] = time.monotonic() - t0, (time.monotonic() - sent) * 1000.0
                samples.append(status)
                for task in tasks:
                    if task.done():
                        task.result()
            await api.post("/api/commands/land")
    finally:
        await _cancel(tasks)
    if not samples:
        raise GcsError("the long flight took no sample of the station")
    mark = min(samples, key=lambda s: abs(s["t_s"] - options.memory_at_s))
    end = samples[-1]
    rss_mark, rss_end = mark["resources"]["rss_bytes"], end["resources"]["rss_bytes"]
    counters = end["counters"]
    resources = [s["resources"] for s in samples]
    return {
        "seconds": round(end["t_s"], 1),
        "samples": len(samples),
        "memory_mark_s": round(mark["t_s"], 1),
        "rss_mb_at_mark": round(rss_mark / 1e6, 1),
        "rss_mb_end": round(rss_end / 1e6, 1),
        "rss_growth": round(rss_end / rss_mark - 1.0, 4),
        "rss_mb_series": [[round(s["t_s"]), round(s["resources"]["rss_bytes"] / 1e6, 1)] for s in samples],
        "max": {k: max(r[k] or 0 for r in resources) for k in (
            "tasks", "fds", "threads", "pipeline_backlog", "scene_pending", "scene_points", "recording_queued")},
        "end": {k: end["resources"][k] for k in ("tasks", "fds", "threads", "scene_points")},
        # every frame in is processed or dropped, give or take those in the stages now
        "frames_unaccounted": counters["frames_in"] - counters["frames_processed"] - counters["frames_dropped"],
        "frames_in": counters["frames_in"],
        "estimator_frames": counters["estimator_frames"],
        "estimator_restarts": counters["estimator_restarts"],
        "imu_dropped": counters["imu_dropped"],
        "latency_ms_first_third": _third_median(samples, lambda s: s["latency_ms"], 0),
        "latency_ms_last_third": _third_median(samples, lambda s: s["latency_ms"], 2),
        "rest_ms_first_third": _third_median(samples, lambda s: s["rest_ms"], 0),
        "rest_ms_last_third": _third_median(samples, lambda s: s["rest_ms"], 2),
        "viewer_fps": round(viewer.rate(t0, t0 + end["t_s"]), 2),
        "telemetry_hz": round(telemetry.rate(t0, t0 + end["t_s"]), 2),
        "takeoffs": flight["takeoffs"],
        "pilot_errors": flight["pilot_errors"],
        "status_errors": flight["status_errors"],
        "viewer_reconnects": viewer.reconnects,
        "telemetry_reconnects": telemetry.reconnects,
        "moves": flight["moves"],
        "goal_rss_growth": GOAL_MEMORY_GROWTH,
    }


# ------------------------------------------------------------------------------------------------
# The bench


def _part(run, options: FaultOptions) -> dict:
    """One part on a station of its own."""
    with ServeProcess(start_timeout_s=START_TIMEOUT_S) as station:
        return asyncio.run(run(station, options))


def bench_faults(options: FaultOptions) -> dict:
    """Every part (module docstring); one JSON-able dict."""
    runs = {"emergency": emergency_under_load, "storm": viewer_storm, "flight": long_flight}
    result = {name: _part(run, options) if name in options.parts and not (name == "flight" and options.flight_s == 0)
              else None for name, run in runs.items()}
    # Link faults (a relay that drops, delays and cuts the drone's traffic) have a bench of their
    # own, gcs.bench.linkfaults; its dict goes in here as result["link"].
    result["cpu"] = cpu_name()
    return result


def main(args: argparse.Namespace) -> int:
    """Run the bench and print its figures (one JSON object with ``--json``)."""
    options = FaultOptions(tries=args.tries, viewers=args.viewers, rest_hz=args.rest_hz, cpu_load=args.cpu_load,
                           storm_clients=args.storm_clients, storm_s=args.storm_seconds,
                           flight_s=args.flight_seconds, memory_at_s=args.memory_at, sample_s=args.sample,
                           parts=tuple(args.parts.split(",")))
    unknown = set(options.parts) - set(PARTS)
    if unknown or not options.parts:
        raise GcsError(f"--parts takes a comma-separated list of {', '.join(PARTS)}; got {args.parts!r}")
    for name, value in (("tries", options.tries), ("viewers", options.viewers), ("storm-clients", options.storm_clients)):
        if value < 1:
            raise GcsError(f"--{name} must be at least 1, got {value}")
    for name, value in (("rest-hz", options.rest_hz), ("storm-seconds", options.storm_s), ("sample", options.sample_s)):
        if not value > 0:
            raise GcsError(f"--{name} must be > 0, got {value}")
    if options.cpu_load < 0 or options.flight_s < 0 or not 0 <= options.memory_at_s:
        raise GcsError("--cpu-load, --flight-seconds and --memory-at must not be negative")
    result = bench_faults(options)
    if args.json:
        print(json.dumps(result))
        return 0
    e, s, f = result["emergency"], result["storm"], result["flight"]
    if e is not None:
        print(f"EMERGENCY under load ({e['viewers']} video viewers, REST at {e['rest_hz']:.0f}/s, "
              f"{e['cpu_load_processes']} CPU spinners; {result['cpu']}):\n"
              f"  POST to the emergency state received: median {e['latency_ms_median']} ms, max "
              f"{e['latency_ms_max']} ms over {e['tries']} tries (goal ≤ {GOAL_EMERGENCY_MEDIAN_MS:.0f} / "
              f"≤ {GOAL_EMERGENCY_MAX_MS:.0f})")
    if s is not None:
        print(f"viewer storm ({s['clients']} clients, {s['seconds']:.0f} s, {s['connects']} connections, "
              f"{s['left_without_close']} left without a close frame):\n"
              f"  left behind {s['left_behind']}\n"
              f"  the staying viewer got {s['steady_ratio']} of its frame rate (goal ≥ {GOAL_STEADY_RATIO}); "
              f"the stalled viewer was cut after {s['stalled_viewer_cut_after_s']} s")
    if f is not None:
        print(f"long flight ({f['seconds']:.0f} s): resident memory {f['rss_mb_at_mark']} MB at "
              f"{f['memory_mark_s']:.0f} s, {f['rss_mb_end']} MB at the end ({100 * f['rss_growth']:+.1f} %, "
              f"goal within ±{100 * GOAL_MEMORY_GROWTH:.0f} %); latency {f['latency_ms_first_third']} → "
              f"{f['latency_ms_last_third']} ms; most held {f['max']}")
    return 0
