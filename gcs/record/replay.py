"""A recording as a link: the recorded drone, decoded again, at the pace it flew (or faster).

``gcs replay FILE`` (the same as ``gcs serve --source FILE``) runs the station on a
:class:`ReplayLink`: its raw events (:mod:`gcs.record.recording`) go through the AR.Drone decoder
at their recorded times, scaled by the speed, and out as the link's streams, so that everything
behind it — the pipeline, the dashboard, the 3D view — is the station's own. It answers no command
(there is no drone to take one). Its control (:meth:`ReplayLink.play`, :meth:`~ReplayLink.pause`,
:meth:`~ReplayLink.set_speed`, :meth:`~ReplayLink.seek`) moves in the flight's own time.

Nothing plays before the station listens, and before each frame the replay waits until the
station has taken every state and IMU sample before it and its frame gate says the pipeline is
free, so that every frame is processed, after what precedes it, as in flight: a speed the machine cannot keep up with slows down instead
of dropping frames, and the status says what speed it achieves. A seek starts the decoder afresh
(the video resumes at the next keyframe) and asks the station to restart its estimators, which it
must: the filter cannot jump across time.

What plays is a tape: a recording (:class:`RecordingTape`, the drone's bytes through the
decoder) or a EuRoC dataset folder (:class:`gcs.record.euroc.EurocTape`, its rows as the
station's inputs).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import functools
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path
from typing import Protocol

import numpy as np

from gcs.config import Config
from gcs.errors import LinkError, RecordingError
from gcs.link.stream import Broadcast
from gcs.link.tap import RawTap
from gcs.messages import Camera, ChannelHealth, Command, DroneState, Frame, ImuSample, LinkHealth
from gcs.record.flight import RAW_NAVDATA, RAW_VIDEO
from gcs.record.recording import RecordedDrone, inspect_recording, raw_events

log = logging.getLogger(__name__)

SPEEDS = (0.25, 10.0)  # the speeds a replay takes
IMU_BUFFER = 4000
STATE_BUFFER = 400


class Tape(Protocol):
    """What a replay plays: timed steps that each give some of the station's inputs."""

    name: str
    duration_s: float
    simulated: bool
    target_corners_W: np.ndarray | None
    damage: str
    world: dict | None  # which world a simulated drone flew (the recording's ``world`` metadata), if said

    def steps(self, from_s: float) -> Iterator[tuple[float, bool, Callable[[], list]]]:
        """From ``from_s`` on: ``(seconds into the tape, costly, inputs)``; a costly step (a video
        decode, an image read) runs off the event loop. Each call starts afresh (a seek)."""

    def config(self, base: Config) -> Config:
        """The station's config for this tape (a dataset brings its own camera)."""

    def health(self, position_s: float, frames_dropped: int) -> LinkHealth:
        """The channels' counters and ages as the tape had them there."""

    @property
    def state(self) -> DroneState | None:
        """The latest drone state played."""

    @property
    def camera(self) -> Camera:
        """The camera the video comes from."""


class RecordingTape:
    """A flight recording as a :class:`Tape`: its raw events through a fresh :class:`RecordedDrone`.

    Raises:
        RecordingError: not a recording.
    """

    def __init__(self, path: str | Path, config: Config) -> None:
        self.info = inspect_recording(path)
        self.path = Path(path)
        self.name = str(self.path)
        self.duration_s = self.info.duration_s
        self.simulated = self.info.simulated
        self.target_corners_W = self.info.target_corners_W
        self.world = self.info.world
        self.damage = self.info.stats.describe()
        self._full_navdata = config.ardrone.full_navdata
        self._drone = RecordedDrone(self._full_navdata)

    def steps(self, from_s: float) -> Iterator[tuple[float, bool, Callable[[], list]]]:
        self._drone = drone = RecordedDrone(self._full_navdata)
        t0 = self.info.start_s
        for event in raw_events(self.path):
            offset_s = event.t_s - t0
            if offset_s < from_s and event.topic in (RAW_NAVDATA, RAW_VIDEO):
                continue  # before the start: not decoded (the decoder starts at the first keyframe after it)
            yield offset_s, event.topic == RAW_VIDEO, functools.partial(drone.feed, event)

    def config(self, base: Config) -> Config:
        return base

    def health(self, position_s: float, frames_dropped: int) -> LinkHealth:
        now = self.info.start_s + position_s
        decoder = self._drone.decoder
        nav = decoder.navdata_health(now)
        return LinkHealth(connected=nav.age_s < 1.0, navdata=nav, video=decoder.video_health(now, frames_dropped),
                          commands=ChannelHealth(), checksum_failures=decoder.checksum_failures)

    @property
    def state(self) -> DroneState | None:
        return self._drone.decoder.state

    @property
    def camera(self) -> Camera:
        return self._drone.camera


class ReplayLink:
    """A :class:`gcs.link.Link` whose drone is a tape (module docstring).

    Args:
        tape: what plays: a recording or a dataset.
        speed: replay speed, within :data:`SPEEDS`.
        start_s: where to start, seconds into the flight.

    Raises:
        RecordingError: a speed or start outside the tape's range.
    """

    child_pid = None
    tap: RawTap | None = None  # a replay is not recorded again

    def __init__(self, tape: Tape, *, speed: float = 1.0, start_s: float = 0.0) -> None:
        self.tape = tape
        self.simulated = tape.simulated
        self.target_corners_W = tape.target_corners_W
        self.world = tape.world
        self._check_speed(speed)
        self._speed = speed
        self._position_s = self._check_time(start_s)
        self._playing = True
        self._finished = False
        self._note = ""
        self._achieved_speed = 0.0
        self._frames: Broadcast[Frame] = Broadcast(1)
        self._imu: Broadcast[ImuSample] = Broadcast(IMU_BUFFER)
        self._states: Broadcast[DroneState] = Broadcast(STATE_BUFFER)
        self._task: asyncio.Task | None = None
        self._resume = asyncio.Event()
        self._worker: concurrent.futures.ThreadPoolExecutor | None = None
        self.frame_gate: Callable[[], Awaitable[None]] | None = None  # the station: wait until the pipeline is free
        self.on_restart: Callable[[str], None] | None = None  # the station: restart the estimators (reason)
        self.replay = self

    def config(self, base: Config) -> Config:
        """The station's config for this replay (:meth:`Tape.config`)."""
        return self.tape.config(base)

    # ---------------------------------------------------------------------------------------
    # The Link

    async def start(self) -> None:
        self._worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="replay-decode")
        self._resume.set()
        self._task = asyncio.create_task(self._play(self._position_s), name="replay")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)  # a cancel of stop() itself goes through
        if self._worker is not None:
            self._worker.shutdown(wait=True, cancel_futures=True)
        for stream in (self._frames, self._imu, self._states):
            stream.close()

    def frames(self) -> AsyncIterator[Frame]:
        return self._frames.subscribe()

    def imu(self) -> AsyncIterator[ImuSample]:
        return self._imu.subscribe()

    def states(self) -> AsyncIterator[DroneState]:
        return self._states.subscribe()

    def send(self, command: Command) -> None:
        raise LinkError(f"replaying {Path(self.tape.name).name}: there is no drone to take {type(command).__name__}")

    def health(self) -> LinkHealth:
        """The channels as the tape had them, at the replay's position."""
        return self.tape.health(self._position_s, self._frames.dropped)

    @property
    def state(self) -> DroneState | None:
        return self.tape.state

    @property
    def camera(self) -> Camera:
        return self.tape.camera

    # ---------------------------------------------------------------------------------------
    # The control

    def status(self) -> dict:
        return {"file": self.tape.name, "position_s": round(self._position_s, 3),
                "duration_s": round(self.tape.duration_s, 3), "speed": self._speed,
                "achieved_speed": round(self._achieved_speed, 3), "playing": self._playing and not self._finished,
                "finished": self._finished, "damage": self.tape.damage, "note": self._note}

    def play(self) -> None:
        if self._finished:
            self.seek(0.0)
        self._playing = True
        self._resume.set()

    def pause(self) -> None:
        self._playing = False
        self._resume.clear()

    def set_speed(self, speed: float) -> None:
        self._check_speed(speed)
        self._speed = speed
        self._resume.set()  # the pacing re-bases on the new speed

    def seek(self, t_s: float) -> None:
        """Go to ``t_s`` seconds into the flight: the decoder starts afresh, the estimators restart."""
        target = self._check_time(t_s)
        if self._task is not None:
            self._task.cancel()
        self._position_s, self._finished = target, False
        video = ", the video at the next keyframe" if isinstance(self.tape, RecordingTape) else ""
        self._note = f"moved to {target:.1f} s: the estimators started afresh there (a filter cannot jump in time){video}"
        if self.on_restart is not None:
            self.on_restart(self._note)
        self._task = asyncio.get_running_loop().create_task(self._play(target), name="replay")

    def _check_speed(self, speed: float) -> None:
        if not SPEEDS[0] <= speed <= SPEEDS[1]:
            raise RecordingError(f"replay speed {speed:g}: expected {SPEEDS[0]:g} to {SPEEDS[1]:g}")

    def _check_time(self, t_s: float) -> float:
        if not 0.0 <= t_s <= self.tape.duration_s:
            raise RecordingError(f"{t_s:g} s is outside the recording (0 to {self.tape.duration_s:.1f} s)")
        return float(t_s)

    # ---------------------------------------------------------------------------------------
    # Playing

    async def _play(self, from_s: float) -> None:
        loop = asyncio.get_running_loop()
        streams = (self._states, self._imu, self._frames)
        while not all(stream.subscribers for stream in streams):  # nothing played before the station listens
            await asyncio.sleep(0.01)
        anchor_wall, anchor_s = loop.time(), from_s
        speed = self._speed
        for offset_s, costly, inputs in self.tape.steps(from_s):
            if not self._resume.is_set() or speed != self._speed:
                await self._resume.wait()
                anchor_wall, anchor_s, speed = loop.time(), self._position_s, self._speed
            delay = anchor_wall + (offset_s - anchor_s) / speed - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            items = await loop.run_in_executor(self._worker, inputs) if costly else inputs()
            for item in items:
                if isinstance(item, Frame):
                    # Every state, sample and frame before it taken by the station, and the pipeline
                    # free: the frame is processed after what precedes it, never dropped.
                    while any(stream.backlog for stream in streams):
                        await asyncio.sleep(0.001)
                    if self.frame_gate is not None:
                        await self.frame_gate()
                    # received now, as far as the station's latency goes (the tape's times are its own)
                    self._frames.publish(dataclasses.replace(item, received_s=time.monotonic()))
                elif isinstance(item, ImuSample):
                    self._imu.publish(item)
                else:
                    self._states.publish(item)
            played_wall = loop.time() - anchor_wall
            self._position_s = max(self._position_s, offset_s)
            if played_wall > 0.5:
                self._achieved_speed = (offset_s - anchor_s) / played_wall
        self._finished = True
        log.info("replay of %s finished", self.tape.name)
