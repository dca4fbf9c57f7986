"""Sources: one Link protocol, one factory, clear errors for what cannot be opened."""

from __future__ import annotations

import asyncio
import os
import socket

import numpy as np
import pytest

from gcs.config import Config
from gcs.errors import LinkError, RecordingError
from gcs.eval.station import free_ports
from gcs.link import Link, open_link
from gcs.link.ardrone.client import ArDroneLink
from gcs.link.sim import SimulatedArDrone
from gcs.sim.world import make_world


@pytest.mark.parametrize(("source", "message"), [
    ("foo", "unknown source 'foo'"),
    ("", "unknown source ''"),
    ("ardrone://", "needs a host"),
    ("ardrone:///", "needs a host"),
    ("SIM", "unknown source"),
])
def test_unknown_sources_say_what_is_expected(source, message):
    with pytest.raises(LinkError, match=message):
        open_link(source, Config())


def test_a_recording_that_is_not_there_is_a_clear_error(tmp_path):
    with pytest.raises(RecordingError, match="No such file"):
        open_link(str(tmp_path / "flight.mcap"), Config())
    (tmp_path / "notes.mcap").write_text("not a recording")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        open_link(str(tmp_path / "notes.mcap"), Config())


def test_each_source_is_a_link():
    real = open_link("ardrone://127.0.0.1", Config())
    assert isinstance(real, ArDroneLink) and isinstance(real, Link)
    assert not real.simulated and real.target_corners_W is None and real.child_pid is None
    sim = open_link("sim", Config(), sim_port_base=free_ports(6))
    assert isinstance(sim, SimulatedArDrone) and isinstance(sim, Link) and sim.simulated


@pytest.mark.slow
def test_the_simulated_drone_brings_its_target_and_its_process():
    async def run() -> tuple:
        link = SimulatedArDrone(Config(), port_base=free_ports(6))
        await link.start()
        try:
            pid = link.child_pid
            async for state in link.states():
                if state.truth is not None:  # once the link's CONFIG handshake asked for it
                    return pid, link.target_corners_W, state
        finally:
            await link.stop()

    pid, corners, state = asyncio.run(asyncio.wait_for(run(), 60))
    assert pid is not None and state.truth is not None
    np.testing.assert_array_equal(corners, make_world("corridor", 0).target_corners_W)


@pytest.mark.slow
def test_a_simulated_drone_that_cannot_bind_its_ports_is_a_clear_error():
    base = free_ports(6)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", base))  # its navdata port
        link = SimulatedArDrone(Config(), port_base=base)
        with pytest.raises(LinkError, match=rf"could not start: the navdata port 127.0.0.1:{base}/udp is held by "
                                            rf"pid {os.getpid()} "):
            asyncio.run(asyncio.wait_for(link.start(), 60))
