"""``gcs bench serve``: the station under load, 20 video viewers and REST polling at 10 Hz.

A real ``gcs serve`` (simulated drone, every port free and on loopback) runs in a subprocess; this
process connects ``VIEWERS`` WebSocket video viewers that just drain their frames and polls
``/api/status`` at ``POLL_HZ``. After a warm-up, each run is a measurement window; the figures come
from the station's own status:

- ``fps_ratio``: frames processed by the pipeline over the window / the camera's frame rate
  (goal ≥ 0.95);
- ``latency_ms_median``: frame receipt to JPEG out of the server, the station's ``latency_ms``
  sampled at every poll (goal ≤ 15 ms);
- ``pipeline_ms_median``: the pipeline's own time per frame (``processing_ms_median``);
- ``input_ratio``: frames that reached the pipeline / the camera's rate: below 1 the simulated
  drone (or the link) did not keep up, whatever the station did;
- ``frames_dropped``, ``frames_in``, ``viewers`` and what the viewers received (``viewer_fps_median``).

Every figure is the median over ``--runs`` windows of one station. The machine is shared: the
numbers are what was measured, load included.

:class:`ServeProcess` (a ``gcs serve`` subprocess on free ports) is also what the server tests use.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from pathlib import Path

from gcs.config import load
from gcs.errors import GcsError
from gcs.server.security import is_loopback

VIEWERS = 20
POLL_HZ = 10.0
WARMUP_S = 3.0
WINDOW_S = 10.0
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0
SIM_PORT_SPAN = 6  # navdata B, video B+1, AT B+2, control B+5
GOAL_FPS_RATIO = 0.95
GOAL_LATENCY_MS = 15.0


# ------------------------------------------------------------------------------------------------
# A station in a subprocess


def _is_free(port: int) -> bool:
    """Whether ``port`` can be bound on loopback, over TCP and over UDP."""
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        with socket.socket(socket.AF_INET, kind) as sock:
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def free_ports(count: int, rng: random.Random | None = None) -> int:
    """The first of ``count`` consecutive ports free on loopback (TCP and UDP).

    Raises:
        GcsError: no such block was found after many tries.
    """
    rng = rng or random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 60000 - count)
        if all(_is_free(base + k) for k in range(count)):
            return base
    raise GcsError(f"no {count} consecutive free ports on loopback")


@dataclasses.dataclass
class ServeProcess:
    """``gcs serve`` on free ports in a subprocess, started by :meth:`start`, ended by :meth:`stop`.

    Attributes:
        host: the address the station binds (``--host``); requests go to 127.0.0.1 anyway.
        token: ``--token``; ``None`` lets the station generate one when ``host`` is not loopback,
            which :meth:`start` then reads from its stderr.
        port, viser_port, sim_port_base: chosen free by :meth:`start`.
    """

    host: str = "127.0.0.1"
    token: str | None = None
    port: int = 0
    viser_port: int = 0
    sim_port_base: int = 0
    process: subprocess.Popen | None = None
    sim_pid: int | None = None
    log_path: Path | None = None

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def start(self) -> None:
        """Start the station and return once it serves status with the link up and frames processed.

        Raises:
            GcsError: the station exited or was not ready within ``START_TIMEOUT_S``.
        """
        base = free_ports(SIM_PORT_SPAN + 2)
        self.port, self.viser_port, self.sim_port_base = base, base + 1, base + 2
        args = [sys.executable, "-m", "gcs", "serve", "--host", self.host, "--port", str(self.port),
                "--viser-port", str(self.viser_port), "--sim-port-base", str(self.sim_port_base)]
        if self.token is not None:
            args += ["--token", self.token]
        fd, name = tempfile.mkstemp(prefix="gcs-serve-", suffix=".log")
        self.log_path = Path(name)
        with os.fdopen(fd, "w") as log_file:
            self.process = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=log_file,
                                            stderr=subprocess.STDOUT)
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise GcsError(f"gcs serve exited with {self.process.returncode}: {self.output()}")
            if self.token is None and not is_loopback(self.host):
                self.token = self._printed_token()
            status = self._try_status()
            if status is not None and status["link"]["connected"] and status["counters"]["frames_processed"] > 0:
                self.sim_pid = status["processes"]["simulator"]
                return
            time.sleep(0.2)
        output = self.output()
        self.stop()
        raise GcsError(f"gcs serve was not ready in {START_TIMEOUT_S:.0f} s: {output}")

    def stop(self) -> None:
        """Stop the station as Ctrl-C does (its lifespan stops the simulated drone), kill if stuck."""
        if self.process is None:
            return
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        if self._sim_alive():
            os.kill(self.sim_pid, signal.SIGKILL)  # the station could not end it
        if self.log_path is not None:
            self.log_path.unlink(missing_ok=True)
        self.process = None

    def output(self) -> str:
        """What the station printed so far (stdout and stderr)."""
        return "" if self.log_path is None else self.log_path.read_text(errors="replace")

    def headers(self) -> dict[str, str]:
        return {} if self.token is None else {"Authorization": f"Bearer {self.token}"}

    def status(self) -> dict:
        """``GET /api/status`` (with the token if there is one)."""
        request = urllib.request.Request(self.base_url + "/api/status", headers=self.headers())
        with urllib.request.urlopen(request, timeout=5) as response:
            return json.loads(response.read())

    def _try_status(self) -> dict | None:
        try:
            return self.status()
        except (urllib.error.URLError, ConnectionError, TimeoutError, json.JSONDecodeError):
            return None

    def _printed_token(self) -> str | None:
        marker = "needs the token "
        for line in self.output().splitlines():
            if marker in line:
                return line.split(marker, 1)[1].split()[0]
        return None

    def _sim_alive(self) -> bool:
        """Whether our simulated drone still runs (checked by its command line: pids are reused)."""
        if self.sim_pid is None:
            return False
        try:
            cmdline = Path(f"/proc/{self.sim_pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            return False
        return b"sim" in cmdline and str(self.sim_port_base).encode() in cmdline

    def __enter__(self) -> ServeProcess:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# ------------------------------------------------------------------------------------------------
# The bench


async def _viewer(url: str, received: list[int], index: int) -> None:
    import websockets

    async with websockets.connect(url, max_size=2**23) as ws:
        async for _ in ws:
            received[index] += 1


async def _poller(station: ServeProcess, samples: list[dict]) -> None:
    while True:
        t0 = time.monotonic()
        status = await asyncio.to_thread(station.status)
        samples.append({"t_s": t0, "rest_ms": (time.monotonic() - t0) * 1000.0, "status": status})
        await asyncio.sleep(max(0.0, 1.0 / POLL_HZ - (time.monotonic() - t0)))


def _median(values: Sequence[float]) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def _window(samples: list[dict], camera_fps: float, received: list[int], received0: list[int],
            seconds: float) -> dict:
    """One window's figures from the status polls taken in it."""
    if len(samples) < 2:
        raise GcsError(f"{len(samples)} status polls in {seconds} s: the station is not answering")
    first, last = samples[0]["status"], samples[-1]["status"]
    dt_s = last["uptime_s"] - first["uptime_s"]
    delta = {k: last["counters"][k] - first["counters"][k]
             for k in ("frames_in", "frames_processed", "frames_dropped")}
    return {
        "fps_ratio": delta["frames_processed"] / dt_s / camera_fps,
        "input_ratio": delta["frames_in"] / dt_s / camera_fps,
        "latency_ms_median": _median([s["status"]["latency_ms"] for s in samples]),
        "pipeline_ms_median": _median([s["status"]["counters"]["processing_ms_median"] for s in samples]),
        "rest_ms_median": _median([s["rest_ms"] for s in samples]),
        "viewer_fps_median": statistics.median((r - r0) / seconds for r, r0 in zip(received, received0)),
        "viewers_seen": min(s["status"]["viewers"]["video"] for s in samples),
        "polls": len(samples),
        **delta,
    }


async def _measure(station: ServeProcess, camera_fps: float, runs: int, seconds: float) -> list[dict]:
    query = "" if station.token is None else f"?token={station.token}"
    received = [0] * VIEWERS
    samples: list[dict] = []
    tasks = [asyncio.create_task(_viewer(f"{station.ws_url}/ws/video{query}", received, k)) for k in range(VIEWERS)]
    tasks.append(asyncio.create_task(_poller(station, samples)))
    try:
        await asyncio.sleep(WARMUP_S)
        windows = []
        for _ in range(runs):
            for task in tasks:
                if task.done():
                    task.result()  # a viewer or the poller failed: say why
            start, received0 = len(samples), list(received)
            await asyncio.sleep(seconds)
            windows.append(_window(samples[start:], camera_fps, received, received0, seconds))
        return windows
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


def bench_serve(runs: int, seconds: float, camera_fps: float) -> dict:
    """Start a station, load it, measure ``runs`` windows of ``seconds``; the medians.

    Returns:
        ``fps_ratio``, ``input_ratio``, ``latency_ms_median``, ``pipeline_ms_median``, ``rest_ms_median``,
        ``viewer_fps_median``, ``frames_in``, ``frames_processed``, ``frames_dropped`` (per window),
        and what was measured: ``viewers``, ``poll_hz``, ``window_s``, ``runs``, ``camera_fps``.
    """
    with ServeProcess() as station:
        windows = asyncio.run(_measure(station, camera_fps, runs, seconds))
    result = {key: _median([w[key] for w in windows]) for key in windows[0]}
    for key in ("latency_ms_median", "pipeline_ms_median", "rest_ms_median"):
        if result[key] is not None:
            result[key] = round(result[key], 2)
    result["fps_ratio"] = round(result["fps_ratio"], 4)
    result["input_ratio"] = round(result["input_ratio"], 4)
    result["viewer_fps_median"] = round(result["viewer_fps_median"], 2)
    result.update(viewers=VIEWERS, poll_hz=POLL_HZ, window_s=seconds, runs=runs, camera_fps=camera_fps)
    return result


def main(args: argparse.Namespace) -> int:
    """Run the bench and print its figures (one JSON object with ``--json``)."""
    config = load(args.config)
    result = bench_serve(max(1, args.runs), args.seconds, config.camera.fps)
    if args.json:
        print(json.dumps(result))
    else:
        latency = result["latency_ms_median"]
        print(
            f"processed {result['fps_ratio']:.3f} of the camera's {result['camera_fps']:.0f} fps "
            f"(goal ≥ {GOAL_FPS_RATIO}); {result['input_ratio']:.3f} arrived; "
            f"dropped {result['frames_dropped']:.0f} of {result['frames_in']:.0f}\n"
            f"frame to JPEG out: {latency if latency is None else f'{latency:.1f}'} ms median "
            f"(goal ≤ {GOAL_LATENCY_MS:.0f}); pipeline {result['pipeline_ms_median']} ms per frame\n"
            f"{result['viewers']} viewers got {result['viewer_fps_median']:.1f} fps each; "
            f"/api/status at {result['poll_hz']:.0f} Hz answered in {result['rest_ms_median']} ms\n"
            f"median of {result['runs']} windows of {result['window_s']:.0f} s"
        )
    return 0
