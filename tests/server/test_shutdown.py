"""``gcs serve`` ends within 5 s of SIGTERM or Ctrl-C whatever its viewers do, flying or not.

A real station (``ServeProcess``) gets viewers of every kind: ones that read, ones reset without a
close frame (SO_LINGER 0), client processes killed with SIGKILL, and ones that stopped reading
with the station's buffers full (unbounded, uvicorn waited for those for good). Then the signal:
the station, its simulated drone and its estimator process must all be gone in time, a flying
drone landed first and the recording finished. Also with both child processes hung (SIGSTOP),
and with the signal arriving while the station still starts.
"""

from __future__ import annotations

import base64
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
import websockets.sync.client

from gcs.eval.station import ServeProcess
from gcs.record.flight import COMMANDS
from gcs.record.mcapfile import McapContents
from gcs.record.recording import raw_events
from tests.server.conftest import wait_until

pytestmark = pytest.mark.slow

EXIT_WITHIN_S = 5.0


def handshake(port: int, path: str, rcvbuf: int | None = None) -> socket.socket:
    """A raw socket that has opened a WebSocket on ``path`` and reads nothing more."""
    sock = socket.socket()
    if rcvbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
    answer = b""
    while b"\r\n\r\n" not in answer:
        chunk = sock.recv(1)  # byte by byte: nothing past the handshake is read
        assert chunk, f"the station closed the handshake: {answer!r}"
        answer += chunk
    assert answer.startswith(b"HTTP/1.1 101"), answer
    return sock


def reset(sock: socket.socket) -> None:
    """Close with a TCP reset, no close frame: a viewer whose machine or browser died."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    sock.close()


def send_queue(server_port: int, client: socket.socket) -> int | None:
    """The bytes the station's kernel holds unsent to ``client`` (``/proc/net/tcp``'s tx_queue)."""
    client_port = client.getsockname()[1]
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        local, remote = (int(address.rsplit(":", 1)[1], 16) for address in fields[1:3])
        if (local, remote) == (server_port, client_port):
            return int(fields[4].split(":")[0], 16)
    return None


class Viewers:
    """Every kind of viewer, on one station; :meth:`close` lets go of the ones still open."""

    def __init__(self, station: ServeProcess) -> None:
        self.station = station
        self.reading: list = []
        self.stalled: list[socket.socket] = []

    def stall(self, count: int) -> None:
        """Video viewers that stop reading after the handshake (small receive buffers)."""
        self.stalled += [handshake(self.station.port, "/ws/video", rcvbuf=4096) for _ in range(count)]

    def wait_stalled(self, timeout_s: float = 60.0) -> None:
        """Until the kernel's buffers towards every stalled viewer are full (their unsent bytes stay
        the same for 0.5 s): the station's own buffers fill from then on, and closing such a socket
        waits for the viewer to read. Half a MB at the video's rate: a second or two; the station
        drops such a viewer 3 s after that, so stall them just before this."""
        def queues() -> list[int | None]:
            return [send_queue(self.station.port, sock) for sock in self.stalled]

        deadline = time.monotonic() + timeout_s
        before = queues()
        while time.monotonic() < deadline:
            time.sleep(0.5)
            now = queues()
            if all(q is not None and q > 0 and q == b for q, b in zip(now, before)):
                return
            before = now
        pytest.fail(f"the stalled viewers' buffers did not fill in {timeout_s} s: {before}")

    def read(self, path: str, count: int) -> None:
        """Viewers that read everything, left open at the signal."""
        for _ in range(count):
            ws = websockets.sync.client.connect(self.station.ws_url + path, max_size=None)
            threading.Thread(target=self._drain, args=(ws,), daemon=True).start()
            self.reading.append(ws)

    @staticmethod
    def _drain(ws) -> None:
        try:
            for _ in ws:
                pass
        except Exception:
            pass

    def reset(self, path: str, count: int) -> None:
        """Viewers gone with a TCP reset, and ones gone with a FIN right after the handshake."""
        for _ in range(count):
            reset(handshake(self.station.port, path))
            handshake(self.station.port, path).close()

    def kill(self, path: str, count: int) -> None:
        """Viewer processes killed with SIGKILL while reading."""
        code = ("import sys, websockets.sync.client as w\n"
                "ws = w.connect(sys.argv[1], max_size=None)\nprint('open', flush=True)\nfor _ in ws: pass\n")
        clients = [subprocess.Popen([sys.executable, "-c", code, self.station.ws_url + path], stdout=subprocess.PIPE,
                                    text=True) for _ in range(count)]
        for client in clients:
            assert client.stdout.readline().strip() == "open"
        time.sleep(0.5)  # frames on their way
        for client in clients:
            client.kill()
            client.wait()
            client.stdout.close()

    def close(self) -> None:
        for sock in self.stalled:
            sock.close()
        for ws in self.reading:
            ws.close_socket()


def alive(pid: int | None) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    if pid is None:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def processes_of(station: ServeProcess) -> dict[int, str]:
    """Every process running with the station's temporary home (the station and all it started):
    pid → command line."""
    marker = f"HOME={station.home}".encode() + b"\0"
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if marker in (entry / "environ").read_bytes() and alive(int(entry.name)):
                    found[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()[:200]
            except OSError:
                pass
    return found


def signal_and_time(station: ServeProcess, sig: int, group: bool = False) -> float:
    """Send ``sig`` (to the station's whole group: a terminal's Ctrl-C), wait; the seconds it took."""
    started = time.monotonic()
    if group:
        os.killpg(station.process.pid, sig)
    else:
        station.process.send_signal(sig)
    try:
        station.process.wait(30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"gcs serve still up 30 s after signal {sig}: {station.output()[-3000:]}")
    return time.monotonic() - started


def assert_all_gone(station: ServeProcess, pids: dict[str, int | None], took_s: float) -> None:
    left = {name: pid for name, pid in pids.items() if alive(pid)}
    assert took_s < EXIT_WITHIN_S, f"exit took {took_s:.2f} s: {station.output()[-3000:]}"
    assert not left, f"still running after the station: {left}"
    no_stragglers(station)


def no_stragglers(station: ServeProcess) -> None:
    """Nothing the station started outlives it; multiprocessing's resource tracker ends when it
    reads the station's end of its pipe close, a moment after the station."""
    deadline = time.monotonic() + 2.0
    while processes_of(station) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not processes_of(station), f"processes of the station left: {processes_of(station)}"


def test_sigterm_in_flight_with_every_kind_of_viewer_lands_and_exits_within_5_s(start_station):
    station = start_station()
    viewers = Viewers(station)
    try:
        viewers.read("/ws/video", 3)
        viewers.read("/ws/telemetry", 2)
        viewers.reset("/ws/video", 3)
        viewers.reset("/ws/telemetry", 2)
        viewers.kill("/ws/video", 2)
        viewers.kill("/ws/telemetry", 1)
        with httpx.Client(base_url=station.base_url, timeout=10.0) as api:
            assert api.post("/api/commands/takeoff").status_code == 200
            wait_until(lambda: api.get("/api/status").json()["flight_state"] == "hovering", 15.0, "hovering")
            viewers.stall(2)
            status = api.get("/api/status").json()
        viewers.wait_stalled()
        assert status["viewers"]["video"] >= 5 and status["viewers"]["telemetry"] >= 2
        pids = status["processes"]
        assert all(alive(pid) for pid in pids.values()), pids
        took_s = signal_and_time(station, signal.SIGTERM)
    finally:
        viewers.close()
    print(f"\n  SIGTERM in flight: exited in {took_s:.2f} s")
    assert_all_gone(station, pids, took_s)
    output = station.output()
    assert "landing it first" in output, output[-3000:]
    # The recording is finished (footer and all), and ends with the station's Land.
    (path,) = station.record_dir.glob("*.mcap")
    contents = McapContents()
    commands = [event.data for event in raw_events(path, contents) if event.topic == COMMANDS]
    assert contents.stats.complete and not contents.stats.damaged, contents.stats.describe()
    assert commands[-1]["command"] == "Land" and commands[-1]["source"] == "station", commands[-3:]


def test_ctrl_c_to_the_process_group_on_the_ground_exits_within_5_s(start_station):
    station = start_station(process_group=True, record=False)
    viewers = Viewers(station)
    try:
        viewers.read("/ws/video", 2)
        viewers.read("/ws/telemetry", 2)
        viewers.reset("/ws/video", 2)
        viewers.kill("/ws/video", 1)
        pids = station.status()["processes"]
        took_s = signal_and_time(station, signal.SIGINT, group=True)  # the simulated drone gets it too
    finally:
        viewers.close()
    print(f"\n  Ctrl-C on the ground: exited in {took_s:.2f} s")
    assert_all_gone(station, pids, took_s)
    assert station.process.returncode == 0, station.output()[-3000:]
    assert "landing it first" not in station.output()


def test_sigterm_with_its_children_hung_ends_them_within_5_s(start_station):
    """The simulated drone and the estimator process stopped (SIGSTOP: as hung as a process gets,
    SIGTERM waits for them): the station waits for neither past its timeouts, and kills both."""
    station = start_station(record=False)
    viewers = Viewers(station)
    try:
        viewers.read("/ws/video", 2)
        pids = station.status()["processes"]
        for name in ("simulator", "estimators"):
            os.kill(pids[name], signal.SIGSTOP)
        time.sleep(0.5)  # a frame is in the estimators' hands, the link goes quiet
        took_s = signal_and_time(station, signal.SIGTERM)
    finally:
        viewers.close()
    print(f"\n  SIGTERM with hung children: exited in {took_s:.2f} s")
    assert_all_gone(station, pids, took_s)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_while_starting_stops_the_start(sig):
    """The estimator process can take 15 s to start (the EKF compiles); a signal does not wait for it."""
    station = ServeProcess(record=False)
    try:
        station.start(wait=False)
        # The simulated drone started: the station is in its lifespan's start-up.
        wait_until(lambda: len(processes_of(station)) >= 2, 30.0, "the simulated drone started")
        took_s = signal_and_time(station, sig)
        assert took_s < EXIT_WITHIN_S, f"exit took {took_s:.2f} s: {station.output()[-3000:]}"
        time.sleep(0.5)  # a child would have had the time to appear
        no_stragglers(station)
    finally:
        station.stop()
