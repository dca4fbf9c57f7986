"""``ArDroneLink``: the asyncio client of an AR.Drone 2.0 (real, or ``gcs sim`` on loopback).

The sockets and timers around the two sans-IO halves of the protocol that every AR.Drone source
shares: :class:`~gcs.link.ardrone.decoder.ArDroneDecoder` (received bytes → messages) and
:class:`~gcs.link.ardrone.commander.ArDroneCommander` (commands → AT datagrams per tick).

- navdata (UDP): wakes the drone by a datagram from the navdata socket; only datagrams from the
  drone's navdata address:port are decoded (others are dropped and counted). Silence for
  ``navdata_timeout_s`` wakes it again, and the next packet may come from a rebooted drone, which
  is configured again. Each turn of the loop takes in every datagram waiting
  (:class:`gcs.link.udp.UdpEndpoint`), so a busy loop cannot fall behind the drone's 200 Hz.
- commands (UDP): one datagram every ``keepalive_s`` (the commander's tick), at once for
  emergency and land. A move held while no navdata came for ``hover_when_silent_s`` becomes a
  hover (a failsafe, counted): nobody can see where the drone goes; the operator moves it again.
- video (TCP): PaVE + H.264, decoded in a worker thread so that the event loop stays free; the
  connection is remade after ``video_reconnect_s`` when it fails, ends or goes quiet (a drone whose
  video server is back gets a new connection within that, and the new stream starts on an IDR).

Consumers read async streams (:meth:`frames`, :meth:`imu`, :meth:`states`): frames are latest
wins, IMU samples and states are kept in order (bounded, drops counted).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import logging
import socket
import time
from collections.abc import AsyncIterator, Callable

from gcs.config import ArDroneLinkConfig
from gcs.link.ardrone.commander import ArDroneCommander, session_configs
from gcs.link.ardrone.decoder import ArDroneDecoder
from gcs.link.faults import FaultRelay, FaultSpec
from gcs.link.stream import Broadcast
from gcs.link.tap import RawTap
from gcs.link.udp import UdpEndpoint
from gcs.messages import Camera, ChannelHealth, Command, DroneState, Frame, Hover, ImuSample, LinkHealth

log = logging.getLogger(__name__)

WAKE_UP = b"\x01\x00\x00\x00"
VIDEO_SILENCE_S = 2.0  # no video bytes this long on an open connection: reconnect
VIDEO_CONNECT_TIMEOUT_S = 2.0  # a connection not made by then is tried again
CONNECTED_WITHIN_S = 1.0  # navdata this recent means the link is up
IMU_BUFFER = 4000  # 20 s of 200 Hz samples per consumer before the oldest are dropped
STATE_BUFFER = 400


class ArDroneLink:
    """The link to one AR.Drone 2.0 (module docstring); a :class:`gcs.link.Link`.

    Args:
        config: addresses, ports and timing.
        sim_truth: ask for the simulator's truth option (only ``gcs sim`` knows the key; a real
            drone ignores it).
        clock: the receive clock, monotonic seconds (injectable for tests).
        faults: talk to the drone through a fault-injecting relay (:mod:`gcs.link.faults`).
        reboot: what reboots the drone, for a ``reboot=`` fault (the simulated drone's).

    Raises:
        ConfigError: ``faults`` asks for a reboot and ``reboot`` is ``None``.
    """

    simulated = False
    target_corners_W = None  # a real drone's source knows no target
    child_pid = None
    replay = None

    def __init__(
        self,
        config: ArDroneLinkConfig,
        *,
        sim_truth: bool = False,
        clock: Callable[[], float] = time.monotonic,
        faults: FaultSpec | None = None,
        reboot: Callable[[], None] | None = None,
    ) -> None:
        self._config = config
        self._clock = clock
        self._host_ip = socket.gethostbyname(config.host)
        self._relay = None if faults is None else FaultRelay(
            faults, self._host_ip, config.navdata_port, config.video_port, config.at_port, reboot=reboot, clock=clock)
        self._decoder = ArDroneDecoder(full_navdata=config.full_navdata)
        self._commander = ArDroneCommander(session_configs(config.full_navdata, sim_truth))
        self._frames: Broadcast[Frame] = Broadcast(1)
        self._imu: Broadcast[ImuSample] = Broadcast(IMU_BUFFER)
        self._states: Broadcast[DroneState] = Broadcast(STATE_BUFFER)
        self._foreign_datagrams = 0
        self._sent_packets = self._sent_bytes = self._sent_drops = 0
        self._sent_last_s = float("-inf")
        self._navdata_wakes = self._video_reconnects = self._failsafe_hovers = 0
        self._tasks: list[asyncio.Task] = []
        self._decoder_thread: concurrent.futures.ThreadPoolExecutor | None = None
        self._nav_socket: UdpEndpoint | None = None
        self._at_socket: UdpEndpoint | None = None
        self.tap: RawTap | None = None  # sees every byte from the drone, as it arrives (a recorder)

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    async def start(self) -> None:
        """Open the sockets and start talking; returns at once (the drone may not answer yet)."""
        if self._relay is not None:  # the relay is the drone now, as far as the sockets go
            await self._relay.start()
            ports = self._relay.ports
            self._host_ip = "127.0.0.1"
            self._config = dataclasses.replace(self._config, navdata_port=ports["navdata"], video_port=ports["video"],
                                               at_port=ports["at"])
        self._decoder_thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="h264")
        self._nav_socket = UdpEndpoint.open(self._on_navdata)  # every datagram waiting, at each turn of the loop
        self._at_socket = UdpEndpoint.open(remote_addr=(self._host_ip, self._config.at_port))
        self._wake()
        self._tasks = [
            asyncio.create_task(self._navdata_watchdog(), name="ardrone-navdata"),
            asyncio.create_task(self._control_loop(), name="ardrone-control"),
            asyncio.create_task(self._video_loop(), name="ardrone-video"),
        ]

    async def stop(self) -> None:
        """Stop every task and close the sockets; the streams end."""
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)  # a cancel of stop() itself goes through
        self._tasks = []
        for endpoint in (self._nav_socket, self._at_socket):
            if endpoint is not None:
                endpoint.close()
        if self._decoder_thread is not None:
            self._decoder_thread.shutdown(wait=True, cancel_futures=True)
        if self._relay is not None:
            await self._relay.stop()
        for stream in (self._frames, self._imu, self._states):
            stream.close()

    async def __aenter__(self) -> ArDroneLink:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # ---------------------------------------------------------------------------------------
    # What consumers see

    def frames(self) -> AsyncIterator[Frame]:
        """Decoded video frames, latest wins."""
        return self._frames.subscribe()

    def imu(self) -> AsyncIterator[ImuSample]:
        """Every IMU sample, in order."""
        return self._imu.subscribe()

    def states(self) -> AsyncIterator[DroneState]:
        """Every drone state, in order."""
        return self._states.subscribe()

    @property
    def state(self) -> DroneState | None:
        """The latest drone state, ``None`` before the first navdata."""
        return self._decoder.state

    @property
    def navdata_address(self) -> tuple[str, int] | None:
        """The local address navdata arrives on (``None`` before :meth:`start`)."""
        if self._nav_socket is None:
            return None
        return self._nav_socket.sockname

    @property
    def camera(self) -> Camera:
        """The camera the video stream is from, as last acknowledged."""
        return self._commander.camera

    def health(self) -> LinkHealth:
        now = self._clock()
        nav = self._decoder.navdata_health(now, self._foreign_datagrams)
        return LinkHealth(
            connected=nav.age_s < CONNECTED_WITHIN_S,
            navdata=nav,
            video=self._decoder.video_health(now, self._frames.dropped),
            commands=ChannelHealth(now - self._sent_last_s, self._sent_packets, self._sent_bytes, self._sent_drops),
            checksum_failures=self._decoder.checksum_failures,
            navdata_lost=self._decoder.navdata_lost,
            navdata_gaps=self._decoder.navdata_gaps,
            navdata_longest_gap_s=self._decoder.navdata_longest_gap_s,
            navdata_wakes=self._navdata_wakes,
            video_reconnects=self._video_reconnects,
            failsafe_hovers=self._failsafe_hovers,
            injected=None if self._relay is None else self._relay.injected(),
        )

    # ---------------------------------------------------------------------------------------
    # Commands

    def send(self, command: Command) -> None:
        """Queue a command; emergency and land go out at once, before anything else queued."""
        if self._commander.send(command, self._decoder.flags):
            self._tick(urgent=True)

    def _tick(self, urgent: bool = False) -> None:
        """Send one tick's datagrams."""
        if self._at_socket is None:
            return
        now = self._clock()
        silence_s = self._decoder.navdata_health(now).age_s
        listening = silence_s <= self._config.navdata_timeout_s
        if silence_s > self._config.hover_when_silent_s and self._commander.moving and self._decoder.state is not None:
            self._commander.send(Hover(), self._decoder.flags)
            self._failsafe_hovers += 1
            log.warning("no navdata for %.2f s during a move: hovering", silence_s)
        for datagram in self._commander.tick(now, self._decoder.flags, listening, urgent):
            try:
                self._at_socket.sendto(datagram)
            except OSError as exc:
                self._sent_drops += 1
                log.debug("AT send failed: %s", exc)
                continue
            self._sent_packets += 1
            self._sent_bytes += len(datagram)
            self._sent_last_s = now

    async def _control_loop(self) -> None:
        while True:
            self._tick()
            await asyncio.sleep(self._config.keepalive_s)

    # ---------------------------------------------------------------------------------------
    # Navdata

    def _wake(self) -> None:
        if self._nav_socket is not None:
            try:
                self._nav_socket.sendto(WAKE_UP, (self._host_ip, self._config.navdata_port))
            except OSError as exc:  # the next watchdog turn wakes it again
                log.debug("navdata wake-up not sent: %s", exc)

    async def _navdata_watchdog(self) -> None:
        heard = False  # navdata since the last wake-up
        while True:
            await asyncio.sleep(self._config.navdata_timeout_s / 2)
            now = self._clock()
            age = self._decoder.navdata_health(now).age_s
            if age > self._config.navdata_timeout_s:
                if heard:
                    # Lost: whatever answers next may be a rebooted drone with a new count and
                    # its configuration reset.
                    self._navdata_wakes += 1
                    self._decoder.navdata_silent()
                    if self.tap is not None:
                        self.tap.link_event("navdata_silent", now)
                    log.info("navdata silent for %.1f s: waking the drone", age)
                heard = False
                self._wake()
            else:
                heard = True

    def _on_navdata(self, data: bytes, addr: tuple) -> None:
        if addr[0] != self._host_ip or addr[1] != self._config.navdata_port:
            self._foreign_datagrams += 1
            return
        now = self._clock()
        if self.tap is not None:
            self.tap.navdata(data, now)
        decoded = self._decoder.navdata(data, now)
        if decoded is None:
            return
        if decoded.resumed:
            self._commander.reconfigure()  # back after a silence: the drone may have rebooted
        self._states.publish(decoded.state)
        if decoded.imu is not None:
            self._imu.publish(decoded.imu)

    # ---------------------------------------------------------------------------------------
    # Video

    async def _video_loop(self) -> None:
        loop = asyncio.get_running_loop()
        first, connected_before = True, False
        while True:
            if not first:
                await asyncio.sleep(self._config.video_reconnect_s)
            first = False
            try:
                async with asyncio.timeout(VIDEO_CONNECT_TIMEOUT_S):
                    reader, writer = await asyncio.open_connection(self._host_ip, self._config.video_port)
            except (OSError, asyncio.TimeoutError) as exc:
                log.debug("video connect failed: %s", exc)
                continue
            self._video_reconnects += connected_before
            connected_before = True
            self._decoder.new_video_stream()
            tapped_camera = None
            if self.tap is not None:
                self.tap.link_event("video_connected", self._clock())
            try:
                while True:
                    async with asyncio.timeout(VIDEO_SILENCE_S):
                        data = await reader.read(1 << 16)
                    if not data:
                        break
                    now = self._clock()
                    if self.tap is not None:
                        if self.camera != tapped_camera:  # a replay must know which camera it shows
                            tapped_camera = self.camera
                            self.tap.link_event(f"camera:{tapped_camera}", now)
                        self.tap.video(data, now)
                    frames = await loop.run_in_executor(
                        self._decoder_thread, self._decoder.video, data, now, self.camera)
                    for frame in frames:
                        self._frames.publish(frame)
            except (OSError, asyncio.TimeoutError, asyncio.IncompleteReadError) as exc:
                log.info("video connection lost: %s", exc)
            finally:
                writer.close()
                with contextlib.suppress(OSError):
                    await writer.wait_closed()
