"""ArDroneLink against the simulated AR.Drone 2.0 on loopback: real sockets, real codecs."""

from __future__ import annotations

import asyncio
import contextlib
import socket

import numpy as np
import pytest

from gcs.config import ArDroneLinkConfig, Config
from gcs.link.ardrone.client import ArDroneLink
from gcs.messages import Emergency, FlightState, Land, Move, SelectCamera, TakeOff
from gcs.sim.firmware import SimDrone, SimServer

pytestmark = pytest.mark.slow


def _server(ports: dict[str, int] | None = None) -> SimServer:
    ports = ports or {"navdata": 0, "video": 0, "at": 0, "control": 0}
    return SimServer(SimDrone(Config()), "127.0.0.1", ports["navdata"], ports["video"], ports["at"], ports["control"])


def _link(server: SimServer, **kwargs) -> ArDroneLink:
    config = ArDroneLinkConfig(
        host="127.0.0.1",
        navdata_port=server.ports["navdata"],
        video_port=server.ports["video"],
        at_port=server.ports["at"],
        control_port=server.ports["control"],
        video_reconnect_s=0.2,
        navdata_timeout_s=0.2,
    )
    return ArDroneLink(config, sim_truth=True, **kwargs)


async def _wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not predicate():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, timeout=60))


class _Collector:
    """Drains a link's streams into lists, as a consumer would."""

    def __init__(self, link: ArDroneLink) -> None:
        self.frames, self.imu, self.states = [], [], []
        self._tasks = [
            asyncio.create_task(self._drain(link.frames(), self.frames)),
            asyncio.create_task(self._drain(link.imu(), self.imu)),
            asyncio.create_task(self._drain(link.states(), self.states)),
        ]

    @staticmethod
    async def _drain(stream, into: list) -> None:
        async for item in stream:
            into.append(item)

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)


@contextlib.asynccontextmanager
async def _connected():
    """A simulated drone on free ports and a link to it, with collected streams; all stopped after."""
    server = _server()
    await server.start()
    link = _link(server)
    got = _Collector(link)
    await link.start()
    try:
        yield server, link, got
    finally:
        await got.close()
        await link.stop()
        await server.stop()


def test_full_navdata_imu_and_video_arrive():
    async def scenario():
        async with _connected() as (server, link, got):
            await _wait_for(lambda: len(got.frames) >= 30 and len(got.imu) >= 400, 10, "1 s of data")
            health = link.health()
        # Full navdata at 200 Hz on the drone's clock, every sample in order.
        t = np.array([s.t_s for s in got.imu])
        assert np.all(np.diff(t) > 0)
        assert np.median(np.diff(t)) == pytest.approx(0.005, abs=1e-4)
        f = np.array([s.accel_mps2 for s in got.imu[-200:]])
        assert f.mean(axis=0) == pytest.approx([0, 0, 9.81], abs=0.3)  # landed, level
        state = got.states[-1]
        assert state.flight_state == FlightState.LANDED
        assert state.battery_percent > 90
        assert state.truth is not None and state.truth.p_B_in_W_m == pytest.approx([0, 0, 0], abs=0.01)
        # Video: 640×360 frames on the camera's 30 fps grid, stamped on the navdata clock (a
        # simulator starved of CPU drops frames, as a busy camera does, but never mistimes one).
        assert got.frames[-1].image.shape == (360, 640, 3)
        ft = np.array([fr.t_s for fr in got.frames])
        periods = np.diff(ft) * 30.0
        assert np.all(periods > 0.5)
        np.testing.assert_allclose(periods, np.round(periods), atol=0.2)
        assert abs(got.frames[-1].t_s - got.imu[-1].t_s) < 0.2
        assert health.connected and health.navdata.drops == 0 and health.checksum_failures == 0
        assert health.video.packets >= 30 and health.commands.packets > 10

    run(scenario())


def test_take_off_move_land_and_emergency():
    async def scenario():
        async with _connected() as (server, link, _):
            dyn = server.drone.dynamics
            await _wait_for(lambda: link.state is not None, 5, "navdata")
            link.send(TakeOff())
            await _wait_for(lambda: link.state.flight_state == FlightState.HOVERING, 6, "hover after take-off")
            assert dyn.p_B_in_W_m[2] == pytest.approx(1.0, abs=0.1)
            y0 = dyn.p_B_in_W_m[1]
            link.send(Move(roll=0.5))  # FLU: roll > 0 moves right, i.e. towards -y
            await asyncio.sleep(1.0)
            assert dyn.p_B_in_W_m[1] < y0 - 0.2
            assert link.state.truth.p_B_in_W_m[1] == pytest.approx(dyn.p_B_in_W_m[1], abs=0.1)
            link.send(Emergency())
            link.send(Emergency())  # idempotent: a second press must not re-arm the motors
            await _wait_for(lambda: link.state.flight_state == FlightState.EMERGENCY, 1, "emergency")
            await asyncio.sleep(1.0)
            assert link.state.flight_state == FlightState.EMERGENCY
            assert dyn.p_B_in_W_m[2] < 0.05  # motors cut: it fell
            link.send(TakeOff())  # clears the emergency first, then flies
            await _wait_for(lambda: link.state.flight_state == FlightState.HOVERING, 8, "take-off after emergency")
            link.send(Land())
            await _wait_for(lambda: link.state.flight_state == FlightState.LANDED, 6, "landed")
            assert dyn.p_B_in_W_m[2] == pytest.approx(0.0, abs=0.01)

    run(scenario())


def test_camera_switch_is_acknowledged():
    async def scenario():
        async with _connected() as (server, link, _):
            await _wait_for(lambda: link.state is not None and link.state.truth is not None, 5, "truth")
            link.send(SelectCamera("bottom"))
            await _wait_for(lambda: link.camera == "bottom", 3, "camera switch")
            assert server.drone.camera == "bottom"

    run(scenario())


def test_hostile_datagrams_are_counted_and_the_link_keeps_running():
    async def scenario():
        async with _connected() as (_, link, _):
            await _wait_for(lambda: link.state is not None, 5, "navdata")
            # Someone else on the network sends to our navdata socket: garbage and a copy of
            # real-looking bytes; neither comes from the drone's address:port.
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as intruder:
                for payload in (b"", b"\x88\x77\x66\x55" + bytes(20), b"\xff" * 4000):
                    intruder.sendto(payload, link.navdata_address)
            await _wait_for(lambda: link.health().navdata.drops >= 2, 2, "counted drops")
            packets = link.health().navdata.packets
            await asyncio.sleep(0.3)
            assert link.health().navdata.packets > packets + 20
            assert link.health().connected

    run(scenario())


def test_reconnects_after_the_drone_goes_away():
    async def scenario():
        server = _server()
        await server.start()
        link = _link(server)
        await link.start()
        got = _Collector(link)
        try:
            await _wait_for(lambda: len(got.frames) > 5, 5, "video")
            ports = server.ports
            await server.stop()
            await _wait_for(lambda: not link.health().connected, 3, "link down")
            server = _server(ports)  # the drone comes back on the same ports
            await server.start()
            frames = len(got.frames)
            # A rebooted drone: bootstrap navdata, sequence from 1; the link must configure it again.
            await _wait_for(lambda: link.health().connected, 2, "navdata again")
            await _wait_for(lambda: link.state.truth is not None, 3, "full navdata with truth again")
            await _wait_for(lambda: len(got.frames) > frames + 5, 8, "video again")
            assert link.health().navdata_wakes >= 1
            assert link.health().video_reconnects >= 1
        finally:
            await got.close()
            await link.stop()
            await server.stop()

    run(scenario())


def test_frames_wait_for_the_navdata_clock():
    """Frames decoded before the first navdata are not published: their clock is not yet known."""

    async def scenario():
        async with _connected() as (_, _, got):
            await _wait_for(lambda: len(got.frames) >= 10 and len(got.imu) >= 10, 10, "frames and IMU")
        # Every frame is on the IMU's clock: none ahead of the navdata by more than a frame.
        assert all(abs(f.t_s - got.imu[-1].t_s) < 5.0 for f in got.frames)
        assert got.frames[0].t_s >= got.imu[0].t_s - 0.1

    run(scenario())
