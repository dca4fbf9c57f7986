"""Unmodified third-party AR.Drone clients fly the simulated drone on loopback.

Each client connects to a :class:`SimServer` (free ports, 127.0.0.1) running in a background
thread, reads battery and attitude from navdata, takes off, moves and lands; the simulator's
truth (read in process from ``server.drone.dynamics``) must follow.

What works, client by client:

- **pyardrone 0.6.1**: navdata (demo and full: every option at the SDK 2.0 size it demands, no
  unknown tag), AT flight, and its own video path — TCP, strip 64 bytes whenever a 4096-byte
  ``recv`` chunk starts with ``PaVE``, forward to UDP, decode with ``cv2.VideoCapture`` — gives
  640×360 frames of the rendered scene. It never sends ``navdata_demo`` itself: a freshly booted
  drone answers in bootstrap (no demo option) until the user sends the CONFIG, as a real one does.
- **ardrone-sdk 0.4.4** (module ``ardrone``): navdata (demo), AT flight. Video cannot work with
  any standard PaVE stream, the real drone's included: see
  :func:`test_ardrone_sdk_video_decoder_rejects_every_standard_pave_packet`. Its network
  process still connects to the video port and reads the stream without losing sync.

And pyardrone constructed with nothing but ``host='127.0.0.1'`` reads navdata and video from a
``gcs sim`` started without port options (skipped when the standard ports are taken).
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from gcs.config import Config
from gcs.link.ardrone.pave import PaveSplitter, decode_pave_header
from gcs.messages import FlightState
from gcs.sim.firmware import SimDrone, SimServer, VideoEncoder
from gcs.sim.render import Renderer
from tests.sim.test_cli_sim import STANDARD_PORTS, gcs_sim, ports_free

pyardrone = pytest.importorskip("pyardrone")
ardrone = pytest.importorskip("ardrone")
import ardrone.constant  # noqa: E402
import ardrone.video  # noqa: E402
import av  # noqa: E402
from pyardrone import at as pyardrone_at  # noqa: E402

SHUTDOWN_TIMEOUT_S = 10.0


@contextlib.contextmanager
def served(drone: SimDrone) -> Iterator[SimServer]:
    """``drone`` served on free loopback ports by a SimServer on its own loop and thread."""
    server = SimServer(drone, "127.0.0.1", 0, 0, 0, 0)
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="sim-server", daemon=True)
    thread.start()

    try:
        asyncio.run_coroutine_threadsafe(server.start(), loop).result(SHUTDOWN_TIMEOUT_S)
        yield server
    finally:
        with contextlib.suppress(Exception):
            asyncio.run_coroutine_threadsafe(server.stop(), loop).result(SHUTDOWN_TIMEOUT_S)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(SHUTDOWN_TIMEOUT_S)
        assert not thread.is_alive(), "the simulator's loop did not stop"
        loop.close()


def wait_for(predicate: Callable[[], object], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def fly_for(server: SimServer, duration_s: float) -> None:
    """Wait ``duration_s`` of simulated time (on a loaded machine the simulator's clock may lag
    the wall clock, then catch up)."""
    end_s = server.drone.t_s + duration_s
    wait_for(lambda: server.drone.t_s >= end_s, 10.0 * duration_s + 5.0, f"{duration_s} s of flight")


def run_with_timeout(action: Callable[[], None], what: str) -> None:
    """Run a client's blocking shutdown in a thread, so a hang fails the test instead."""
    worker = threading.Thread(target=action, name=what, daemon=True)
    worker.start()
    worker.join(SHUTDOWN_TIMEOUT_S)
    assert not worker.is_alive(), f"{what} did not return within {SHUTDOWN_TIMEOUT_S} s"


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return float(10.0 * np.log10(255.0**2 / max(mse, 1e-12)))


def reference_image(server: SimServer, p_B_in_W_m: np.ndarray, q_WB: np.ndarray) -> np.ndarray:
    """What the front camera shows from a pose (a renderer of its own: the server's is busy)."""
    drone = server.drone
    renderer = Renderer(drone.world, drone.config.camera, drone.config.laser, drone.seed)
    return renderer.render(p_B_in_W_m, q_WB, 0).image


# ---------------------------------------------------------------------------------------------
# pyardrone


@contextlib.contextmanager
def pyardrone_on_sim() -> Iterator[tuple[SimServer, pyardrone.ARDrone]]:
    """A served simulated drone and a pyardrone client connected to its ports."""
    with served(SimDrone(Config())) as server:
        client = pyardrone.ARDrone(
            host="127.0.0.1",  # pyardrone keeps navdata only from exactly (host, navdata_port)
            at_port=server.ports["at"],
            navdata_port=server.ports["navdata"],
            video_port=server.ports["video"],
        )
        try:
            yield server, client
        finally:
            close_pyardrone(client, server.ports["video"])


def close_pyardrone(client: pyardrone.ARDrone, video_port: int) -> None:
    """Close a pyardrone client, and end the video threads its ``close()`` leaves running.

    Its relay thread ends at its next ``recv`` (the drone still streams), but its cv2 thread
    leaves its loop only when a read returns after ``close()``, which the relay's last chunk
    need not allow. So feed the capture the drone's video from a connection of our own (it
    starts on an IDR) until the thread is gone: one left inside FFmpeg when the interpreter
    exits can abort the process ("terminate called without an active exception").
    """
    run_with_timeout(client.close, "pyardrone close")
    video = client.video_client
    deadline = time.monotonic() + SHUTDOWN_TIMEOUT_S
    with (socket.create_connection(("127.0.0.1", video_port), timeout=2.0) as stream,
          socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as relay):
        splitter = PaveSplitter()
        while video._video_opencv_thread.is_alive():
            assert time.monotonic() < deadline, "pyardrone's cv2 thread did not end"
            for packet in splitter.feed(stream.recv(65536)):
                for start in range(0, len(packet.payload), 4096):  # pyardrone's chunk size
                    relay.sendto(packet.payload[start:start + 4096], ("localhost", video.redirect_port))
    video._video_client_thread.join(SHUTDOWN_TIMEOUT_S)
    assert not video._video_client_thread.is_alive(), "pyardrone's video relay did not end"


@pytest.mark.slow
def test_pyardrone_flies_the_sim_and_sees_its_video():
    with pyardrone_on_sim() as (server, client):
        truth = server.drone.dynamics
        assert client.navdata_ready.wait(2.0), "no navdata from the simulator"
        assert not hasattr(client.navdata, "demo")  # bootstrap: header and checksum only
        client.send(pyardrone_at.CONFIG("general:navdata_demo", "TRUE"))
        wait_for(lambda: hasattr(client.navdata, "demo"), 1.0, "the demo option")
        demo = client.navdata.demo
        assert demo.vbat_flying_percentage == round(truth.battery_percent) == 100
        assert demo.ctrl_state >> 16 == 2  # landed
        assert (demo.theta, demo.phi, demo.psi) == pytest.approx((0.0, 0.0, 0.0), abs=1.0)  # millideg
        assert not client.state.fly_mask

        # video: its own TCP → UDP → cv2.VideoCapture path decodes the stream
        wait_for(lambda: getattr(client.video_client, "frame", None) is not None, 8.0, "a video frame")
        landed_frame = client.frame
        assert landed_frame.shape == (360, 640, 3)
        landed_view = reference_image(server, truth.p_B_in_W_m, truth.q_WB)
        assert psnr_db(landed_frame, landed_view) > 25.0

        client.takeoff()
        wait_for(lambda: client.navdata.demo.ctrl_state >> 16 == 4, 5.0, "hovering in navdata")
        assert truth.flight_state == FlightState.HOVERING
        assert truth.altitude_m > 0.8
        assert client.state.fly_mask
        assert client.navdata.demo.altitude == pytest.approx(truth.altitude_m * 1000.0, abs=50.0)  # mm
        hover_view = reference_image(server, truth.p_B_in_W_m, truth.q_WB)
        wait_for(lambda: psnr_db(client.frame, hover_view) > psnr_db(client.frame, landed_view) + 3.0,
                 5.0, "frames of the view from the hover altitude")

        p0_m = truth.p_B_in_W_m
        client.move(forward=0.5)
        wait_for(lambda: truth.flight_state == FlightState.FLYING, 5.0, "the PCMD to arrive")
        fly_for(server, 0.6)
        theta_deg = client.navdata.demo.theta / 1000.0  # > 0 nose up
        _, pitch_rad, _ = truth.euler_zyx_rad  # FLU: > 0 nose down
        assert theta_deg < -1.0
        assert theta_deg == pytest.approx(-np.degrees(pitch_rad), abs=1.5)
        client.hover()
        moved_m = truth.p_B_in_W_m - p0_m
        assert moved_m[0] > 0.05  # forward: +x at the start heading
        assert abs(moved_m[1]) < 0.3 * moved_m[0]

        client.land()
        wait_for(lambda: truth.flight_state == FlightState.LANDED, 6.0, "landed")
        assert truth.altitude_m < 0.01
        wait_for(lambda: client.navdata.demo.ctrl_state >> 16 == 2, 1.0, "landed in navdata")

        # full navdata: every option at the size pyardrone demands, nothing it does not know
        client.send(pyardrone_at.CONFIG("general:navdata_demo", "FALSE"))
        wait_for(lambda: hasattr(client.navdata, "altitude"), 1.0, "full navdata")
        time.sleep(0.1)
        assert client.navdata_client._thread.is_alive()  # a bad option would have ended it
        navdata = client.navdata
        assert navdata.phys_measures.phys_accs[2] == pytest.approx(-1000.0, abs=50.0)  # mg, FRD z down
        # ("eular_angles" is pyardrone's spelling)
        expected = {"demo", "time", "raw_measures", "phys_measures", "eular_angles", "altitude"}
        assert expected <= set(vars(navdata))


# ---------------------------------------------------------------------------------------------
# ardrone-sdk


@pytest.fixture
def fork_start_method() -> Iterator[None]:
    """ardrone-sdk reads its port constants in a ``multiprocessing.Process``: only a forked
    child sees the values set here (spawn or forkserver — Python 3.14's default — would re-import
    ``ardrone.constant`` with the standard ports)."""
    previous = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method("fork", force=True)
    yield
    multiprocessing.set_start_method(previous, force=True)


def _halt(client: ardrone.ARDrone) -> None:
    run_with_timeout(client.halt, "ardrone-sdk halt")
    # halt() can race the COMWDG timer as it fires and re-arms itself: cancel until none is left
    deadline = time.monotonic() + SHUTDOWN_TIMEOUT_S
    while client.atcmd.comwdg_timer.is_alive():
        assert time.monotonic() < deadline, "ardrone-sdk's COMWDG timer keeps re-arming"
        with client.atcmd.lock:
            client.atcmd.comwdg_timer.cancel()
        client.atcmd.comwdg_timer.join(0.5)
    assert not client.network_process.is_alive()
    client.atcmd.sock.close()


@contextlib.contextmanager
def ardrone_sdk_client(server: SimServer, monkeypatch: pytest.MonkeyPatch) -> Iterator[ardrone.ARDrone]:
    monkeypatch.setattr(ardrone.constant, "NAVDATA_PORT", server.ports["navdata"])
    monkeypatch.setattr(ardrone.constant, "VIDEO_PORT", server.ports["video"])
    monkeypatch.setattr(ardrone.constant, "COMMAND_PORT", server.ports["at"])
    client = ardrone.ARDrone("127.0.0.1")
    try:
        yield client
    finally:
        _halt(client)


@pytest.mark.slow
def test_ardrone_sdk_flies_the_sim(fork_start_method, monkeypatch):
    with served(SimDrone(Config())) as server, ardrone_sdk_client(server, monkeypatch) as client:
        truth = server.drone.dynamics
        # the forked network process used our ports: it woke navdata, and it holds the only
        # video connection (the simulator renders only while a client is connected)
        wait_for(lambda: "demo" in client.navdata, 3.0, "demo navdata")
        demo = client.navdata["demo"]
        assert demo["battery"] == round(truth.battery_percent) == 100
        assert demo["ctrl_state"] >> 16 == 2  # landed
        assert (demo["theta"], demo["phi"], demo["psi"]) == (0, 0, 0)  # whole degrees
        assert client.navdata["state"]["fly"] == 0
        assert client.navdata["state"]["navdata_demo"] == 1
        wait_for(lambda: server.drone.counters.frames_rendered > 10, 3.0, "its video connection")
        assert client.network_process.is_alive()

        client.set_speed(0.5)
        client.takeoff()
        wait_for(lambda: client.navdata["demo"]["ctrl_state"] >> 16 == 4, 5.0, "hovering in navdata")
        assert truth.altitude_m > 0.8
        assert client.navdata["demo"]["altitude"] == pytest.approx(truth.altitude_m * 1000.0, abs=50.0)
        assert client.navdata["state"]["fly"] == 1

        p0_m = truth.p_B_in_W_m
        client.move_left()
        wait_for(lambda: truth.flight_state == FlightState.FLYING, 5.0, "the PCMD to arrive")
        fly_for(server, 0.6)
        roll_rad, _, _ = truth.euler_zyx_rad
        assert client.navdata["demo"]["phi"] < 0  # left side down
        assert client.navdata["demo"]["phi"] == pytest.approx(np.degrees(roll_rad), abs=2.0)
        client.hover()
        moved_m = truth.p_B_in_W_m - p0_m
        assert moved_m[1] > 0.05  # left: +y at the start heading
        assert abs(moved_m[0]) < 0.3 * moved_m[1]

        client.land()
        wait_for(lambda: truth.flight_state == FlightState.LANDED, 6.0, "landed")
        assert truth.altitude_m < 0.01
        wait_for(lambda: client.navdata["state"]["fly"] == 0, 1.0, "landed in navdata")
        assert client.network_process.is_alive()  # reading our video all along did not kill it


def _sim_pave_packets(count: int) -> list[bytes]:
    drone, encoder = SimDrone(Config()), VideoEncoder(Config())
    packets = []
    for _ in range(count):
        t_s, frame_number, render = drone.render()
        packets += [data for data, _ in encoder.encode(t_s, frame_number, render.image)]
    return packets


def _split_raw(stream: bytes) -> list[bytes]:
    packets, offset = [], 0
    while offset < len(stream):
        header = decode_pave_header(stream, offset)
        end = offset + header.header_size + header.payload_size
        packets.append(stream[offset:end])
        offset = end
    return packets


def test_ardrone_sdk_video_decoder_rejects_every_standard_pave_packet(ardrone_captures):
    """ardrone-sdk 0.4.4 cannot decode any standard PaVE packet, the real drone's included.

    ``ardrone.video.Decoder.decode`` unpacks the header with ``"<4sBBHI…"``: field 0 is the
    signature, 1 version, 2 codec, 3 header_size, 4 payload_size. It then reads
    ``header_size = fields[2]`` (the codec byte) and ``payload_size = fields[3]`` (the header
    size), so its check ``header_size + payload_size == len(data)`` demands ``codec + 64 ==
    len(packet)``: a 4-byte payload for H.264 (codec 4). Every frame raises ``DecodeError``,
    which its network process swallows, so ``ARDrone.image`` stays the black 640×360 picture
    it starts with. (The C extension it replaced, ``video.c``, read the right fields.) No stream
    can satisfy it without leaving the protocol: the frame would have to sit in the header's
    reserved bytes. The same packets decode in PyAV, with the calls that decoder makes, when the
    header is read by its layout.
    """
    real = _split_raw(ardrone_captures["pave.bin"].read_bytes())
    ours = _sim_pave_packets(3)
    for packet in real + ours:
        header = decode_pave_header(packet)
        assert header.header_size + header.payload_size == len(packet)
        assert header.codec + header.header_size != len(packet)  # what the SDK compares
        with pytest.raises(ardrone.video.DecodeError, match="size did not match"):
            ardrone.video.decode(packet)

    for packets in (real[3:], ours):  # the capture starts mid-GOP; its first IDR is packet 3
        codec = av.CodecContext.create("h264", "r")
        sizes = []
        for packet in packets:
            payload = packet[decode_pave_header(packet).header_size:]
            sizes += [(frame.width, frame.height) for frame in codec.decode(av.Packet(payload))]
        assert sizes and set(sizes) == {(640, 360)}


# ---------------------------------------------------------------------------------------------
# An unmodified client on the default ports


@pytest.mark.slow
def test_unmodified_pyardrone_reads_a_default_gcs_sim(tmp_path: Path):
    if not ports_free(list(STANDARD_PORTS.values())):
        pytest.skip("the standard AR.Drone ports 5554-5559 are in use on this machine")
    empty_config = tmp_path / "config.toml"
    empty_config.write_text("")  # the built-in defaults, whatever the user's file says
    with gcs_sim("--duration", "20", "--config", str(empty_config)) as (_, ready):
        assert ready["host"] == "127.0.0.1" and ready["ports"] == STANDARD_PORTS
        client = pyardrone.ARDrone(host="127.0.0.1")  # every port at its default
        try:
            assert client.navdata_ready.wait(3.0), "no navdata on the default ports"
            client.send(pyardrone_at.CONFIG("general:navdata_demo", "TRUE"))
            wait_for(lambda: hasattr(client.navdata, "demo"), 2.0, "the demo option")
            assert client.navdata.demo.vbat_flying_percentage == 100
            assert client.navdata.demo.ctrl_state >> 16 == 2  # landed
            wait_for(lambda: getattr(client.video_client, "frame", None) is not None, 8.0,
                     "a video frame from the default port")
        finally:
            close_pyardrone(client, STANDARD_PORTS["video"])
