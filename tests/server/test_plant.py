"""``gcs serve --plant SEED``: the simulated drone is the seed's real-drone plant, the station's EKF
starts from the seed's drawn calibration (as one lock-step ``gcs eval --seed SEED`` run has them),
and the status and the recording say so. Bad seeds and sources are refused before anything starts."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import httpx
import numpy as np
import pytest

from gcs.cli import main
from gcs.config import Config
from gcs.eval.station import SIM_PORT_SPAN, ServeProcess, free_ports
from gcs.link.ardrone.navdata import decode_navdata
from gcs.record.flight import FlightRecorder
from gcs.record.recording import inspect_recording
from gcs.sim.firmware import SimDrone, server_from_config
from gcs.sim.perturb import plant_world, real_world
from tests.server.conftest import wait_until

SEED = 2


@pytest.mark.parametrize("args, said", [
    (["serve", "--plant", "-1"], "--plant: expected a seed from 0 to 4294967295, got -1"),
    (["serve", "--plant", str(2**32)], "--plant: expected a seed from 0"),
    (["serve", "--plant", "one"], "argument --plant: invalid int value: 'one'"),
    (["serve", "--plant", "1", "--source", "ardrone://192.168.1.1"], "--plant is for the simulated drone"),
    (["sim", "--plant", "-3", "--duration", "1"], "--plant: expected a seed from 0"),
    (["sim", "--plant", "2", "--seed", "1", "--duration", "1"], "--plant 2 is the drone's seed too"),
])
def test_a_bad_plant_seed_or_source_is_refused_before_anything_starts(args, said, tmp_path, monkeypatch, capsys):
    for name in ("GCS_CONFIG", "XDG_CONFIG_HOME", "XDG_DATA_HOME"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    with contextlib.suppress(SystemExit):  # argparse's own refusals exit 2
        assert main(args) == 2
    err = capsys.readouterr().err
    assert said in err, err
    assert "dashboard on" not in err and not (tmp_path / ".local").exists()  # nothing started, nothing recorded


def test_the_plants_world_is_the_lock_step_runs_world_of_the_seed():
    config = Config()
    world = plant_world(config, SEED)
    lock_step = real_world(config, SEED)
    assert world.filter_config.camera == lock_step.filter_config.camera
    assert world.filter_config.ekf == lock_step.filter_config.ekf
    assert world.sim_config.plant == lock_step.sim_config.plant
    assert world.sim_config.sim.seed == world.filter_config.sim.seed == SEED
    assert world.draws == {**lock_step.draws, "seed": SEED}
    # the simulated drone of gcs sim --plant is the lock-step run's: same IMU unit, a lossy link
    server = server_from_config(world.sim_config, seed=SEED, plant=True)
    lock_step_drone = SimDrone(lock_step.sim_config, "corridor", SEED, plant=True)
    assert server.drone.imu.unit.as_dict() == lock_step_drone.imu.unit.as_dict()
    assert server.navdata_loss is not None and server_from_config(config).navdata_loss is None


def test_a_recording_says_which_world_it_flew(tmp_path):
    world = {**plant_world(Config(), SEED).draws}
    path = tmp_path / "plant.mcap"
    recorder = FlightRecorder(path, source="sim", config=Config(), target_corners_W=None, world=world)
    recorder.start()
    recorder.navdata(b"\x88\x77\x66\x55" + bytes(20), time.monotonic())  # not a valid packet: still a raw event
    recorder.stop()
    assert inspect_recording(path).world == world
    plain = tmp_path / "plain.mcap"
    recorder = FlightRecorder(plain, source="sim", config=Config(), target_corners_W=None)
    recorder.start()
    recorder.navdata(bytes(24), time.monotonic())
    recorder.stop()
    assert inspect_recording(plain).world is None  # an older station's recording says nothing


@pytest.mark.slow
def test_gcs_serve_flies_the_seeds_plant_with_the_filter_on_its_drawn_calibration():
    """A real ``gcs serve --plant 2``: the status names the world and the draws, the IMU unit the
    child reports is the lock-step drone's, and the recording keeps the world and the filter's
    drawn camera (what a replay and ``gcs eval FILE`` run with)."""
    config = Config()
    world = plant_world(config, SEED)
    with ServeProcess(plant=SEED, config={"sim": {"scenario": "corridor"}}) as station, \
            httpx.Client(base_url=station.base_url, timeout=10) as api:
        status = api.get("/api/status").json()
        told = status["world"]
        assert told["world"] == "real" and told["seed"] == SEED
        assert told["intrinsics_factors"] == world.draws["intrinsics_factors"]
        assert told["time_offset_error_s"] == world.draws["time_offset_error_s"]
        assert told["imu_unit"] == SimDrone(world.sim_config, "corridor", SEED, plant=True).imu.unit.as_dict()
        wait_until(lambda: (api.get("/api/status").json()["recording"] or {}).get("messages", 0) > 100, 20.0,
                   "messages recorded")
        name = api.get("/api/status").json()["recording"]["file"]
        assert api.post("/api/recording/stop").status_code == 200
        info = inspect_recording(station.record_dir / name)
        assert info.world["world"] == "real" and info.world["seed"] == SEED
        assert info.config.camera == world.filter_config.camera != config.camera
        assert math.isclose(info.config.ekf.camera_time_offset_s, world.filter_config.ekf.camera_time_offset_s)
        assert not np.allclose(info.config.camera.R_BC, config.plant_camera.R_BC)


def test_gcs_serve_without_plant_says_it_flies_the_ideal_drone(api):
    assert api.get("/api/status").json()["world"] == {"world": "ideal"}


class _Navdata(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.sequences: list[int] = []

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.sequences.append(decode_navdata(data).sequence)


def _lost_on_the_socket(config: Config, plant: bool, seconds: float) -> tuple[int, int | None, int]:
    """Run a simulated drone in real time for ``seconds``, a client waking its navdata every 0.2 s:
    (sequence numbers missing on the socket, the server's own count of losses, datagrams received)."""

    async def scenario() -> tuple[int, int | None, int]:
        server = server_from_config(config, seed=SEED, plant=plant, port_base=free_ports(SIM_PORT_SPAN))
        await server.start()
        loop = asyncio.get_running_loop()
        transport, receiver = await loop.create_datagram_endpoint(_Navdata, local_addr=("127.0.0.1", 0))
        try:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                transport.sendto(b"\x01\x00\x00\x00", ("127.0.0.1", server.ports["navdata"]))
                await asyncio.sleep(0.2)
        finally:
            transport.close()
            await server.stop()
        seq = receiver.sequences
        missing = sum(b - a - 1 for a, b in zip(seq, seq[1:]) if b > a)
        return missing, None if server.navdata_loss is None else server.navdata_loss.lost, len(seq)

    return asyncio.run(asyncio.wait_for(scenario(), seconds + 10.0))


@pytest.mark.slow
def test_the_plants_navdata_is_lost_on_the_socket_as_in_lock_step_and_the_ideal_drones_is_not():
    """On loopback nothing is lost but what the plant's WiFi loses: the sequence numbers missing
    are the server's own count (1 % singly and bursts of 20–39 ms: a few in 4 s of 200 Hz)."""
    world = plant_world(Config(), SEED)
    missing, lost, received = _lost_on_the_socket(world.sim_config, True, 4.0)
    assert received > 100 and lost is not None and lost > 0
    assert missing == lost, (missing, lost, received)
    missing, lost, received = _lost_on_the_socket(Config(), False, 2.0)
    assert received > 100 and lost is None and missing == 0
