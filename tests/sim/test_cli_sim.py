"""``gcs sim``: the ready line, the port layout, the defaults, a clean stop after ``--duration``, and a
configuration that a flood of CONFIG keys over UDP cannot grow."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import select
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from gcs.cli import build_parser
from gcs.config import Config
from gcs.eval.station import free_ports
from gcs.link.ardrone import at
from gcs.link.ardrone.navdata import DroneFlags, decode_navdata
from gcs.sim.firmware import CONFIG_VALUE_MAX_BYTES, MODELLED_CONFIG_KEYS, OTHER_CONFIG_KEYS_MAX, server_from_config
from gcs.sim.world import make_world

STANDARD_PORTS = {"navdata": 5554, "video": 5555, "at": 5556, "control": 5559}
PORT_OFFSETS = {"navdata": 0, "video": 1, "at": 2, "control": 5}  # from --port-base


def ports_free(ports: list[int]) -> bool:
    """Whether every port is free for both UDP and TCP on 127.0.0.1 (racy, as any such check)."""
    for port in ports:
        for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
            with socket.socket(socket.AF_INET, kind) as probe:
                if kind == socket.SOCK_STREAM:  # as asyncio's servers do: TIME_WAIT is no obstacle
                    probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    probe.bind(("127.0.0.1", port))
                except OSError:
                    return False
    return True


@pytest.fixture
def empty_config(tmp_path: Path) -> Path:
    """A config file with nothing in it: the built-in defaults, whatever the user's file says."""
    path = tmp_path / "config.toml"
    path.write_text("")
    return path


@contextlib.contextmanager
def gcs_sim(*args: str) -> Iterator[tuple[subprocess.Popen, dict]]:
    """``gcs sim ARGS`` as a child process, once it printed its ready line (parsed)."""
    env = {k: v for k, v in os.environ.items() if k != "GCS_CONFIG"}
    process = subprocess.Popen([sys.executable, "-m", "gcs.cli", "sim", *args], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([process.stdout], [], [], 30.0)
        line = process.stdout.readline() if ready else ""
        if not line:
            _, err = process.communicate(timeout=10)
            if "Address already in use" in err:
                pytest.skip(f"a port was taken between the check and the bind: {err.splitlines()[-1]}")
            raise AssertionError(f"gcs sim printed no ready line; stderr:\n{err}")
        yield process, json.loads(line)
    finally:
        if process.returncode is None:
            process.terminate()
            process.communicate(timeout=10)


def _bootstrap_navdata(navdata_port: int) -> tuple[bytes, tuple]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
        client.settimeout(2.0)
        client.bind(("127.0.0.1", 0))
        client.sendto(b"\x01\x00\x00\x00", ("127.0.0.1", navdata_port))
        return client.recvfrom(4096)


def test_defaults_are_the_standard_ports_on_loopback():
    args = build_parser().parse_args(["sim"])
    assert (args.port_base, args.host, args.scenario, args.seed, args.duration) == (None,) * 5
    sim = Config().sim
    assert sim.host == "127.0.0.1"
    defaults = {"navdata": sim.navdata_port, "video": sim.video_port, "at": sim.at_port,
                "control": sim.control_port}
    assert defaults == STANDARD_PORTS


def test_server_from_config_binds_the_config_ports_or_the_port_base():
    base = free_ports(6)
    moved = {name: base + offset for name, offset in PORT_OFFSETS.items()}
    # without a port base: the config's ports (moved here, so the test does not need 5554–5559)
    config = Config()
    config = dataclasses.replace(config, sim=dataclasses.replace(
        config.sim, navdata_port=moved["navdata"], video_port=moved["video"], at_port=moved["at"],
        control_port=moved["control"]))

    async def bound(**kwargs) -> dict[str, int]:
        server = server_from_config(config, **kwargs)
        await server.start()
        try:
            return dict(server.ports)
        finally:
            await server.stop()

    assert asyncio.run(bound()) == moved
    other = free_ports(6)
    assert asyncio.run(bound(port_base=other)) == {name: other + k for name, k in PORT_OFFSETS.items()}


@pytest.mark.slow
def test_gcs_sim_prints_its_ports_serves_them_and_stops_after_the_duration(empty_config: Path):
    base = free_ports(6)
    started_s = time.monotonic()
    args = ("--port-base", str(base), "--duration", "2", "--config", str(empty_config))
    with gcs_sim(*args) as (process, ready):
        corners = ready.pop("target_corners_W")  # what a parent needs to know of the known target
        assert ready.pop("world") == {"world": "ideal"}  # without --plant, exactly the filter's model
        assert ready == {"scenario": "corridor", "seed": 0, "host": "127.0.0.1",
                         "ports": {name: base + offset for name, offset in PORT_OFFSETS.items()}}
        np.testing.assert_array_equal(corners, make_world("corridor", 0).target_corners_W)
        data, sender = _bootstrap_navdata(base)
        assert sender == ("127.0.0.1", base)
        assert decode_navdata(data).flags & DroneFlags.BOOTSTRAP
        with socket.create_connection(("127.0.0.1", base + 5), timeout=2.0) as control:
            assert b"general:navdata_demo = TRUE\n" in control.recv(4096)
            # a video client still connected when the duration ends
            with socket.create_connection(("127.0.0.1", base + 1), timeout=2.0) as video:
                assert video.recv(4, socket.MSG_WAITALL) == b"PaVE"
                _, err = process.communicate(timeout=15)
    assert process.returncode == 0
    assert time.monotonic() - started_s < 15.0
    assert "Traceback" not in err and "ERROR" not in err, err


@pytest.mark.slow
def test_gcs_sim_flies_the_scenario_it_is_given_and_names_the_known_ones_for_another(empty_config: Path):
    base = free_ports(6)
    args = ("--scenario", "door", "--seed", "3", "--port-base", str(base), "--duration", "1",
            "--config", str(empty_config))
    with gcs_sim(*args) as (process, ready):
        assert (ready["scenario"], ready["seed"]) == ("door", 3)
        np.testing.assert_array_equal(ready["target_corners_W"], make_world("door", 3).target_corners_W)
        process.communicate(timeout=15)
    assert process.returncode == 0
    env = {k: v for k, v in os.environ.items() if k != "GCS_CONFIG"}
    unknown = subprocess.run([sys.executable, "-m", "gcs.cli", "sim", "--scenario", "moon", "--port-base", str(base),
                              "--config", str(empty_config)], env=env, capture_output=True, text=True, timeout=60)
    assert unknown.returncode == 2
    assert "unknown scenario 'moon'" in unknown.stderr and "door" in unknown.stderr
    assert "Traceback" not in unknown.stderr


def _control_file(port: int) -> str:
    """The configuration ``gcs sim`` sends a control-port client (all of it: it comes at once)."""
    with socket.create_connection(("127.0.0.1", port), timeout=2.0) as control:
        control.settimeout(0.5)
        data = b""
        with contextlib.suppress(TimeoutError):
            while chunk := control.recv(65536):
                data += chunk
    return data.decode()


@pytest.mark.slow
def test_gcs_sim_keeps_its_configuration_bounded_against_a_flood_of_config_keys(empty_config: Path):
    base = free_ports(6)
    with gcs_sim("--port-base", str(base), "--config", str(empty_config)) as (process, ready):
        at_address = ("127.0.0.1", ready["ports"]["at"])
        sequencer = at.AtSequencer()
        keys = 3000
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
            flood = [at.Config(f"flood:key_{k}", "v" * 40) for k in range(keys)]
            oversize = [at.Config("general:ardrone_name", "n" * (CONFIG_VALUE_MAX_BYTES + 1)),
                        at.Config("video:video_channel", "1" * (CONFIG_VALUE_MAX_BYTES + 1))]
            datagrams = at.pack_datagrams(sequencer.stamp([*flood, *oversize, at.Config("control:altitude_max",
                                                                                         "800")]))
            assert len(datagrams) > 200 and all(len(d) <= 1024 for d in datagrams)
            for datagram in datagrams:
                client.sendto(datagram, at_address)
                time.sleep(0.001)  # loopback UDP drops a burst past the socket's buffer
        time.sleep(0.2)
        lines = _control_file(ready["ports"]["control"]).splitlines()
        flooded = [line for line in lines if line.startswith("flood:")]
        assert len(flooded) == OTHER_CONFIG_KEYS_MAX, lines[:5]
        assert flooded == sorted(f"flood:key_{k} = {'v' * 40}" for k in range(OTHER_CONFIG_KEYS_MAX))
        assert "control:altitude_max = 800" in lines and "video:video_channel = 0" in lines  # modelled: kept
        assert not any(line.startswith("general:ardrone_name") for line in lines)
        assert len(lines) <= len(MODELLED_CONFIG_KEYS) + OTHER_CONFIG_KEYS_MAX
        assert process.poll() is None
