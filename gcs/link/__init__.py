"""Links to drones: one :class:`Link` protocol, whatever the source, and :func:`open_link`.

A link delivers a drone's decoded messages as async streams and takes the station's commands.
Every AR.Drone source decodes with the same sans-IO decoder
(:class:`gcs.link.ardrone.decoder.ArDroneDecoder`), so the pipeline behind a link cannot tell
where the bytes came from. Sources (:func:`open_link`):

- ``sim``: the simulated AR.Drone 2.0, ``gcs sim`` in a child process on loopback
  (:class:`gcs.link.sim.SimulatedArDrone`);
- ``ardrone://HOST``: a real AR.Drone 2.0 (:class:`gcs.link.ardrone.client.ArDroneLink`);
- ``FILE.mcap``: a flight recording, replayed (:class:`gcs.record.replay.ReplayLink`);
- ``euroc:DIR``: a EuRoC MAV dataset folder, replayed the same way (:mod:`gcs.record.euroc`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import AsyncIterator
from typing import Protocol, runtime_checkable

import numpy as np

from gcs.config import Config, ardrone_host
from gcs.errors import ConfigError, LinkError
from gcs.link.faults import FaultSpec
from gcs.link.tap import RawTap
from gcs.messages import Camera, Command, DroneState, Frame, ImuSample, LinkHealth


@runtime_checkable
class Link(Protocol):
    """What the station needs of a drone, whatever the source.

    Attributes:
        simulated: the source is the simulator (its states carry the truth).
        target_corners_W: (N, 3) the known target's corners in W [m] when the source knows
            them (the simulator does), else ``None``.
        child_pid: the process the link runs for its source (the simulator), else ``None``.
        tap: sees the raw bytes from the drone (a recorder), or ``None``; set before ``start``.
        replay: the replay's control when the source is a recording, else ``None``.
    """

    simulated: bool
    target_corners_W: np.ndarray | None
    child_pid: int | None
    tap: RawTap | None
    replay: object | None

    async def start(self) -> None:
        """Open the connection; returns once messages can flow (the drone may not answer yet)."""

    async def stop(self) -> None:
        """Close everything; the streams end."""

    def frames(self) -> AsyncIterator[Frame]:
        """Decoded video frames, latest wins."""

    def imu(self) -> AsyncIterator[ImuSample]:
        """Every IMU sample, in order."""

    def states(self) -> AsyncIterator[DroneState]:
        """Every drone state, in order."""

    def send(self, command: Command) -> None:
        """Hand a command to the drone; emergency and land go out at once."""

    def health(self) -> LinkHealth:
        """Counters and ages per channel."""

    @property
    def state(self) -> DroneState | None:
        """The latest drone state, ``None`` before the first."""

    @property
    def camera(self) -> Camera:
        """The camera the video comes from."""


EUROC = "euroc:"  # a EuRoC MAV dataset folder, replayed


def check_plant_source(source: str, plant_seed: int | None) -> None:
    """Refuse a real-drone plant seed for any source but the simulated drone.

    Raises:
        ConfigError: ``plant_seed`` given with a real drone or a recording.
    """
    if plant_seed is not None and source != "sim":
        raise ConfigError(f"--plant is for the simulated drone (--source sim), not {source!r}: a real drone or a "
                          "recording is what it is")


def open_link(source: str, config: Config, *, sim_port_base: int | None = None,
              config_path: str | None = None, replay_speed: float = 1.0, replay_start_s: float = 0.0,
              faults: FaultSpec | None = None, plant_seed: int | None = None) -> Link:
    """The link for a source string (module docstring); not started yet.

    Args:
        source: ``sim``, ``ardrone://HOST``, a recording's path or ``euroc:DIR`` (a EuRoC MAV
            dataset folder).
        config: the options (the AR.Drone link's timing, the simulator's scenario and ports).
        sim_port_base: move the simulated drone's ports (navdata B, video B+1, AT B+2, control
            B+5); ``None``: the standard ones.
        config_path: the config file in force, handed on to the simulated drone.
        replay_speed, replay_start_s: for a recording or a dataset, its speed and where to start [s].
        faults: put a fault-injecting relay between the station and the drone
            (:mod:`gcs.link.faults`); a live drone's source only.
        plant_seed: the simulated drone is that seed's real-drone plant (``gcs sim --plant``);
            ``sim`` only.

    Raises:
        LinkError: an unknown source or a malformed address.
        ConfigError: ``faults`` for a recording, or a reboot for a real drone.
        RecordingError: a recording that cannot be replayed.
    """
    from gcs.link.ardrone.client import ArDroneLink

    if source == "sim":
        from gcs.link.sim import SimulatedArDrone

        return SimulatedArDrone(config, port_base=sim_port_base, config_path=config_path, faults=faults,
                                plant_seed=plant_seed)
    check_plant_source(source, plant_seed)
    try:
        host = ardrone_host(source)
    except ConfigError as exc:
        raise LinkError(str(exc)) from None
    if host is not None:
        try:
            return ArDroneLink(dataclasses.replace(config.ardrone, host=host), faults=faults)
        except OSError as exc:
            raise LinkError(f"--source {source}: cannot resolve {host!r}: {exc}") from exc
    if faults is not None:
        raise ConfigError(f"link faults are for a live drone (sim or ardrone://HOST), not {source!r}")
    if source.endswith(".mcap"):
        from gcs.record.replay import RecordingTape, ReplayLink

        return ReplayLink(RecordingTape(source, config), speed=replay_speed, start_s=replay_start_s)
    if source.startswith(EUROC):
        from gcs.record.euroc import EurocTape, open_euroc
        from gcs.record.replay import ReplayLink

        tape = EurocTape(open_euroc(source.removeprefix(EUROC)))
        return ReplayLink(tape, speed=replay_speed, start_s=replay_start_s)
    raise LinkError(f"unknown source {source!r}: expected sim, ardrone://HOST, FILE.mcap or euroc:DIR")


__all__ = ["EUROC", "Link", "check_plant_source", "open_link"]
