"""The simulated AR.Drone 2.0 as a link: ``gcs sim`` in a child process, flown over loopback.

The simulator runs in its own process (its own core, and the link really crosses sockets); this
link starts it, waits until it says it listens, and then talks to it with the same
:class:`~gcs.link.ardrone.client.ArDroneLink` a real drone gets, asking also for the simulator's
truth option. The child prints one JSON line when ready, with its ports and the known target's
corners, which is how the station knows the target without building the world itself.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import os
import signal
import subprocess
import sys
from collections.abc import AsyncIterator

import numpy as np

from gcs.config import Config
from gcs.errors import LinkError
from gcs.link.ardrone.client import ArDroneLink
from gcs.link.faults import FaultSpec
from gcs.link.tap import RawTap
from gcs.messages import Camera, Command, DroneState, Frame, ImuSample, LinkHealth

log = logging.getLogger(__name__)

START_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 1.0  # for the child to end on SIGTERM before it is killed


class SimulatedArDrone:
    """A :class:`gcs.link.Link` to ``gcs sim`` in a child process (module docstring).

    Args:
        config: the simulator's scenario, seed and ports, and the AR.Drone link's timing.
        port_base: move the drone's ports (navdata B, video B+1, AT B+2, control B+5); ``None``:
            the configured ones.
        config_path: the config file in force, handed to the child (the same camera, laser, IMU).
        faults: talk to the child through a fault-injecting relay (:mod:`gcs.link.faults`); its
            ``reboot=`` reboots the child (SIGUSR1).
        plant_seed: the child is that seed's real-drone plant (``gcs sim --plant SEED``);
            ``None``: the ideal drone.

    Attributes:
        world: which world the child says it flies, from its ready line (``{"world": "ideal"}``, or
            the plant's seed and draws with its IMU unit); ``None`` until started.
    """

    simulated = True
    replay = None

    def __init__(self, config: Config, *, port_base: int | None = None, config_path: str | None = None,
                 faults: FaultSpec | None = None, plant_seed: int | None = None) -> None:
        sim = config.sim
        ports = (sim.navdata_port, sim.video_port, sim.at_port, sim.control_port) if port_base is None else (
            port_base, port_base + 1, port_base + 2, port_base + 5)
        self._link_config = dataclasses.replace(
            config.ardrone, host="127.0.0.1", navdata_port=ports[0], video_port=ports[1], at_port=ports[2],
            control_port=ports[3])
        self._args = [sys.executable, "-m", "gcs", "sim", "--scenario", sim.scenario, "--seed", str(sim.seed)]
        if port_base is not None:
            self._args += ["--port-base", str(port_base)]
        if config_path is not None:
            self._args += ["--config", str(config_path)]
        if plant_seed is not None:
            self._args += ["--plant", str(plant_seed)]
        self.world: dict | None = None
        self._process: subprocess.Popen | None = None
        self._link = ArDroneLink(self._link_config, sim_truth=True, faults=faults, reboot=self._reboot_child)
        self.target_corners_W: np.ndarray | None = None
        self.child_pid: int | None = None

    async def start(self) -> None:
        """Start the child and connect once it listens.

        Raises:
            LinkError: the child exited or said nothing within ``START_TIMEOUT_S``.
        """
        # The child ends with the station however the station ends (gcs.lifeline): --exit-with
        # names its parent, and stdin is a pipe the station never writes to, only holds.
        self._process = subprocess.Popen([*self._args, "--exit-with", str(os.getpid())], stdout=subprocess.PIPE,
                                         stdin=subprocess.PIPE, text=True)
        self.child_pid = self._process.pid
        try:
            async with asyncio.timeout(START_TIMEOUT_S):
                line = await asyncio.to_thread(self._process.stdout.readline)
            ready = json.loads(line)
        except (asyncio.TimeoutError, json.JSONDecodeError) as exc:
            await self._end_child()
            raise LinkError(f"the simulated drone did not start (exit code {self._process.returncode}): "
                            f"{type(exc).__name__}") from None
        if "error" in ready:  # a port held: the child says which
            await self._end_child()
            raise LinkError(f"the simulated drone could not start: {ready['error']} (or --sim-port-base B)")
        self.target_corners_W = np.asarray(ready["target_corners_W"], dtype=float)
        self.world = ready.get("world")
        log.info("simulated drone (pid %d) ready: %s seed %s on ports %s", self.child_pid, ready["scenario"],
                 ready["seed"], ready["ports"])
        await self._link.start()

    def _reboot_child(self) -> None:
        """Reboot the simulated drone (``gcs sim`` reboots on SIGUSR1)."""
        if self._process is not None and self._process.poll() is None:
            os.kill(self._process.pid, signal.SIGUSR1)

    async def stop(self) -> None:
        await self._link.stop()
        await self._end_child()

    async def _end_child(self) -> None:
        if self._process is None:
            return
        if self._process.poll() is None:
            self._process.terminate()
            try:
                await asyncio.to_thread(self._process.wait, STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.warning("the simulated drone (pid %d) did not end on SIGTERM within %.1f s: killing it",
                            self._process.pid, STOP_TIMEOUT_S)
                self._process.kill()
                await asyncio.to_thread(self._process.wait)
        self._process.stdin.close()

    @property
    def tap(self) -> RawTap | None:
        return self._link.tap

    @tap.setter
    def tap(self, tap: RawTap | None) -> None:
        self._link.tap = tap

    def frames(self) -> AsyncIterator[Frame]:
        return self._link.frames()

    def imu(self) -> AsyncIterator[ImuSample]:
        return self._link.imu()

    def states(self) -> AsyncIterator[DroneState]:
        return self._link.states()

    def send(self, command: Command) -> None:
        self._link.send(command)

    def health(self) -> LinkHealth:
        return self._link.health()

    @property
    def state(self) -> DroneState | None:
        return self._link.state

    @property
    def camera(self) -> Camera:
        return self._link.camera
