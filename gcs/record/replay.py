"""A recording as a link: the recorded drone, decoded again, at the pace it flew (or faster).

``gcs replay FILE`` (the same as ``gcs serve --source FILE``) runs the station on a
:class:`ReplayLink`: its raw events (:mod:`gcs.record.recording`) go through the AR.Drone decoder
at their recorded times, scaled by the speed, and out as the link's streams, so that everything
behind it — the pipeline, the dashboard, the 3D view — is the station's own. It answers no command
(there is no drone to take one). Its control (:meth:`ReplayLink.play`, :meth:`~ReplayLink.pause`,
:meth:`~ReplayLink.set_speed`, :meth:`~ReplayLink.seek`) moves in the flight's own time.

Before each frame the replay waits for the station's frame gate (the pipeline is free), so that
every frame is processed as in flight: a speed the machine cannot keep up with slows down instead
of dropping frames, and the status says what speed it achieves. A seek starts the decoder afresh
(the video resumes at the next keyframe) and asks the station to restart its estimators, which it
must: the filter cannot jump across time.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path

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


class ReplayLink:
    """A :class:`gcs.link.Link` whose drone is a recording (module docstring).

    Args:
        path: the recording.
        config: the link's options (how the drone was configured: full navdata or not).
        speed: replay speed, within :data:`SPEEDS`.
        start_s: where to start, seconds into the flight.

    Raises:
        RecordingError: not a recording, or a speed or start outside the recording's range.
    """

    simulated = False
    child_pid = None
    tap: RawTap | None = None  # a replay is not recorded again

    def __init__(self, path: str | Path, config: Config, *, speed: float = 1.0, start_s: float = 0.0) -> None:
        self.info = inspect_recording(path)
        self.path = Path(path)
        self.simulated = self.info.simulated
        self.target_corners_W = self.info.target_corners_W
        self._full_navdata = config.ardrone.full_navdata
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
        self._drone = RecordedDrone(self._full_navdata)
        self._task: asyncio.Task | None = None
        self._resume = asyncio.Event()
        self._decoder_thread: concurrent.futures.ThreadPoolExecutor | None = None
        self.frame_gate: Callable[[], Awaitable[None]] | None = None  # the station: wait until the pipeline is free
        self.on_restart: Callable[[str], None] | None = None  # the station: restart the estimators (reason)
        self.replay = self

    # ---------------------------------------------------------------------------------------
    # The Link

    async def start(self) -> None:
        self._decoder_thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="replay-h264")
        self._resume.set()
        self._task = asyncio.create_task(self._play(self._position_s), name="replay")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._decoder_thread is not None:
            self._decoder_thread.shutdown(wait=True, cancel_futures=True)
        for stream in (self._frames, self._imu, self._states):
            stream.close()

    def frames(self) -> AsyncIterator[Frame]:
        return self._frames.subscribe()

    def imu(self) -> AsyncIterator[ImuSample]:
        return self._imu.subscribe()

    def states(self) -> AsyncIterator[DroneState]:
        return self._states.subscribe()

    def send(self, command: Command) -> None:
        raise LinkError(f"replaying {self.path.name}: there is no drone to take {type(command).__name__}")

    def health(self) -> LinkHealth:
        """The channels as the recording had them, at the replay's position."""
        now = self.info.start_s + self._position_s
        decoder = self._drone.decoder
        nav = decoder.navdata_health(now)
        return LinkHealth(connected=nav.age_s < 1.0, navdata=nav, video=decoder.video_health(now, self._frames.dropped),
                          commands=ChannelHealth(), checksum_failures=decoder.checksum_failures, reconnects=0)

    @property
    def state(self) -> DroneState | None:
        return self._drone.decoder.state

    @property
    def camera(self) -> Camera:
        return self._drone.camera

    # ---------------------------------------------------------------------------------------
    # The control

    def status(self) -> dict:
        return {"file": str(self.path), "position_s": round(self._position_s, 3),
                "duration_s": round(self.info.duration_s, 3), "speed": self._speed,
                "achieved_speed": round(self._achieved_speed, 3), "playing": self._playing and not self._finished,
                "finished": self._finished, "damage": self.info.stats.describe(), "note": self._note}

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
        self._drone = RecordedDrone(self._full_navdata)
        self._position_s, self._finished = target, False
        self._note = (f"moved to {target:.1f} s: the estimators started afresh there (a filter cannot jump in time), "
                      "the video at the next keyframe")
        if self.on_restart is not None:
            self.on_restart(self._note)
        self._task = asyncio.get_running_loop().create_task(self._play(target), name="replay")

    def _check_speed(self, speed: float) -> None:
        if not SPEEDS[0] <= speed <= SPEEDS[1]:
            raise RecordingError(f"replay speed {speed:g}: expected {SPEEDS[0]:g} to {SPEEDS[1]:g}")

    def _check_time(self, t_s: float) -> float:
        if not 0.0 <= t_s <= self.info.duration_s:
            raise RecordingError(f"{t_s:g} s is outside the recording (0 to {self.info.duration_s:.1f} s)")
        return float(t_s)

    # ---------------------------------------------------------------------------------------
    # Playing

    async def _play(self, from_s: float) -> None:
        loop = asyncio.get_running_loop()
        drone, t0 = self._drone, self.info.start_s
        anchor_wall, anchor_s = loop.time(), from_s
        speed = self._speed
        for event in raw_events(self.path):
            offset_s = event.t_s - t0
            if offset_s < from_s and event.topic in (RAW_NAVDATA, RAW_VIDEO):
                continue  # before the start: not decoded (the decoder starts at the first keyframe after it)
            if not self._resume.is_set() or speed != self._speed:
                await self._resume.wait()
                anchor_wall, anchor_s, speed = loop.time(), self._position_s, self._speed
            delay = anchor_wall + (offset_s - anchor_s) / speed - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            if event.topic == RAW_VIDEO:
                items = await loop.run_in_executor(self._decoder_thread, drone.feed, event)
            else:
                items = drone.feed(event)
            for item in items:
                if isinstance(item, Frame):
                    if self.frame_gate is not None:
                        await self.frame_gate()
                    self._frames.publish(item)
                elif isinstance(item, ImuSample):
                    self._imu.publish(item)
                else:
                    self._states.publish(item)
            played_wall = loop.time() - anchor_wall
            self._position_s = max(self._position_s, offset_s)
            if played_wall > 0.5:
                self._achieved_speed = (offset_s - anchor_s) / played_wall
        self._finished = True
        log.info("replay of %s finished", self.path.name)
