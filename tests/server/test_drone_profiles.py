"""A laser calibration belongs to the drone it was measured on: ``gcs laser calibrate --source
ardrone://HOST`` writes that drone's profile, ``gcs serve --source ardrone://HOST`` applies it, and
a station on the simulated drone keeps the simulator's own laser model.

Both stations run as a user runs them, in a home of the test's own, where the calibration was
written first by the command line; the real drone is a ``gcs sim`` on loopback reached as
``ardrone://127.0.0.1`` (its ports moved by the station's config).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import httpx
import pytest

from gcs.config import LaserConfig
from gcs.eval.station import SIM_PORT_SPAN, ServeProcess, free_ports
from tests.vision.test_calibrate import TABLE_1_DELTA_Y, TABLE_1_RANGE_M

pytestmark = pytest.mark.slow


def user_env(home) -> dict[str, str]:
    env = {**os.environ, "HOME": str(home), "XDG_CONFIG_HOME": str(home / ".config"),
           "XDG_DATA_HOME": str(home / ".local" / "share")}
    env.pop("GCS_CONFIG", None)
    return env


def calibrate(home, csv, host: str) -> dict:
    """``gcs laser calibrate CSV --source ardrone://HOST --json`` as the user of ``home``."""
    result = subprocess.run([sys.executable, "-m", "gcs", "laser", "calibrate", str(csv), "--source",
                             f"ardrone://{host}", "--json"], env=user_env(home), capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def laser_in_use(station: ServeProcess) -> dict:
    return httpx.get(station.base_url + "/api/config/laser", timeout=10.0).json()


def test_calibration_is_the_drones_and_the_simulated_drone_keeps_its_own(tmp_path):
    home = tmp_path / "home"
    csv = tmp_path / "table1.csv"
    csv.write_text("delta_y_px,range_m\n" + "".join(f"{d},{r}\n" for d, r in zip(TABLE_1_DELTA_Y, TABLE_1_RANGE_M)))
    for host in ("192.168.1.1", "127.0.0.1"):
        written = calibrate(home, csv, host)
        assert written["written_to"] == str(home / ".config" / "gcs" / "drones" / f"{host}.toml")
    assert not (home / ".config" / "gcs" / "config.toml").exists()
    fitted = {"baseline_m": written["h"], "m_rad_per_px": written["m"], "b_rad": written["b"]}
    assert fitted["m_rad_per_px"] != LaserConfig().m_rad_per_px

    # The simulated drone, the user's config (none: the defaults): the simulator's laser model.
    sim = ServeProcess(config=None, record=False, home=home)
    try:
        sim.start()
        assert laser_in_use(sim) == dataclasses.asdict(LaserConfig())
        assert "drone profile" not in sim.output()
    finally:
        sim.home = None  # not removed: the real drone's station uses it next
        sim.stop()

    # A "real" drone at 127.0.0.1: its profile applies over the config, max_range_m stays the config's.
    base = free_ports(SIM_PORT_SPAN)
    drone = subprocess.Popen([sys.executable, "-m", "gcs", "sim", "--port-base", str(base)], env=user_env(home),
                             stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    try:
        assert json.loads(drone.stdout.readline())["ports"]["navdata"] == base
        ports = {"navdata_port": base, "video_port": base + 1, "at_port": base + 2, "control_port": base + 5}
        real = ServeProcess(config={"ardrone": ports, "laser": {"max_range_m": 2.5}}, source="ardrone://127.0.0.1",
                            record=False, home=home)
        with real:
            assert laser_in_use(real) == {**fitted, "max_range_m": 2.5}
            profile = home / ".config" / "gcs" / "drones" / "127.0.0.1.toml"
            assert f"drone profile {profile} applied over the config" in real.output()
    finally:
        drone.terminate()
        drone.wait(10)
        drone.stdout.close()
