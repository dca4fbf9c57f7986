"""``ArDroneLink``: the asyncio client of an AR.Drone 2.0 (real, or ``gcs sim`` on loopback).

What it does on the wire (``shared/protocols/ardrone2.md``):

- navdata (UDP): wakes the drone by a datagram from the navdata socket, then asks for full
  navdata (``general:navdata_demo`` FALSE, ~200 Hz) and, against the simulator, for the truth
  option; each CONFIG waits for the drone's ack bit, is answered with ``CTRL 5,0``, and the next
  waits for the bit to clear. Silence for ``navdata_timeout_s`` wakes it again.
- commands (UDP): every ``keepalive_s`` one datagram with REF (take-off / land / emergency, held
  until navdata shows the new state) and PCMD (the current sticks), so the drone's 50 ms com
  watchdog never trips; one-shot commands (FTRIM, CONFIG, CTRL, COMWDG) ride in the same
  datagram. Emergency and land are sent at once, ahead of everything else.
- video (TCP): PaVE + H.264, decoded in a worker thread so the event loop stays free; the
  connection is remade after ``video_reconnect_s`` when it fails or goes quiet.

Consumers read async streams (:meth:`frames`, :meth:`imu`, :meth:`states`): frames are latest
wins, IMU samples and states are kept in order (bounded, drops counted).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import dataclasses
import logging
import socket
import time
from collections.abc import AsyncIterator, Callable

from gcs.config import ArDroneLinkConfig
from gcs.errors import ProtocolError
from gcs.link.ardrone import at
from gcs.link.ardrone.navdata import (
    SIM_TRUTH_CONFIG_KEY,
    DroneFlags,
    Navdata,
    decode_navdata,
    to_drone_state,
    to_imu_sample,
)
from gcs.link.ardrone.pave import PaveSplitter
from gcs.link.clock import ClockMap, Unwrapper
from gcs.link.stream import Broadcast
from gcs.link.video import H264Decoder
from gcs.messages import (
    ChannelHealth,
    Command,
    DroneState,
    Emergency,
    FlatTrim,
    Frame,
    Hover,
    ImuSample,
    Land,
    LinkHealth,
    Move,
    SelectCamera,
    SetConfig,
    TakeOff,
)

log = logging.getLogger(__name__)

WAKE_UP = b"\x01\x00\x00\x00"
CONFIG_ACK_TIMEOUT_S = 0.5  # node's ar-drone waits as long; a drone that never acks is not waited on
VIDEO_SILENCE_S = 2.0  # no video bytes this long on an open connection: reconnect
CONNECTED_WITHIN_S = 1.0  # navdata this recent means the link is up
IMU_BUFFER = 4000  # 20 s of 200 Hz samples per consumer before the oldest are dropped
STATE_BUFFER = 400
NAVDATA_TIME_PERIOD_S = 2048.0  # 11-bit seconds
PAVE_TIME_PERIOD_S = 2**32 / 1000.0
SAME_CLOCK_S = 2.0  # video and navdata timestamps this close are taken to share a clock


@dataclasses.dataclass
class _Counters:
    packets: int = 0
    bytes: int = 0
    drops: int = 0
    last_s: float = float("-inf")

    def health(self, now_s: float) -> ChannelHealth:
        return ChannelHealth(now_s - self.last_s, self.packets, self.bytes, self.drops)


class _NavdataProtocol(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, tuple], None]) -> None:
        self._on_datagram = on_datagram

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable
        log.debug("navdata socket: %s", exc)


class ArDroneLink:
    """The link to one AR.Drone 2.0.

    Args:
        config: addresses, ports and timing.
        sim_truth: ask for the simulator's truth option (only ``gcs sim`` knows the key; a real
            drone ignores it).
        clock: the receive clock, monotonic seconds (injectable for tests).
    """

    def __init__(
        self,
        config: ArDroneLinkConfig,
        *,
        sim_truth: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._config = config
        self._clock = clock
        self._host_ip = socket.gethostbyname(config.host)
        self._frames: Broadcast[Frame] = Broadcast(1)
        self._imu: Broadcast[ImuSample] = Broadcast(IMU_BUFFER)
        self._states: Broadcast[DroneState] = Broadcast(STATE_BUFFER)
        self._nav = _Counters()
        self._video = _Counters()
        self._commands = _Counters()
        self._checksum_failures = 0
        self._reconnects = 0
        self._tasks: list[asyncio.Task] = []
        self._decoder_thread: concurrent.futures.ThreadPoolExecutor | None = None
        self._nav_transport: asyncio.DatagramTransport | None = None
        self._at_transport: asyncio.DatagramTransport | None = None
        self._sequencer = at.AtSequencer()
        # Drone state as navdata last reported it.
        self._flags: DroneFlags | None = None
        self._last_sequence: int | None = None
        self._state: DroneState | None = None
        self._nav_time = Unwrapper(NAVDATA_TIME_PERIOD_S)
        self._nav_clock = ClockMap()
        self._video_clock = ClockMap()
        self._latest_nav_t: float | None = None
        self._nav_has_time = False
        self._early_frames = 0  # decoded before the first navdata: not published
        # What the operator asked for; REF and PCMD repeat it every tick.
        self._flying_wanted = False
        self._emergency_wanted = False
        self._clear_emergency = False
        self._sticks = at.Pcmd()
        self._one_shots: collections.deque[at.AtCommand] = collections.deque()
        self._configs: collections.deque[tuple[str, str]] = collections.deque()
        self._config_sent_s: float | None = None  # a CONFIG is waiting for its ack
        self._config_acked = False  # its ack came; CTRL 5 sent, waiting for the bit to clear
        self._camera = "front"
        self._pending_camera: str | None = None
        # What the drone must be told after every (re)connection: it may have rebooted.
        self._session_configs: list[tuple[str, str]] = []
        if config.full_navdata:
            self._session_configs.append(("general:navdata_demo", "FALSE"))
        if sim_truth:
            self._session_configs.append((SIM_TRUTH_CONFIG_KEY, "TRUE"))
        self._configs.extend(self._session_configs)

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    async def start(self) -> None:
        """Open the sockets and start talking; returns at once (the drone may not answer yet)."""
        loop = asyncio.get_running_loop()
        self._decoder_thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="h264")
        self._nav_transport, _ = await loop.create_datagram_endpoint(
            lambda: _NavdataProtocol(self._on_navdata), local_addr=("0.0.0.0", 0)
        )
        self._at_transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=(self._host_ip, self._config.at_port)
        )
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
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        for transport in (self._nav_transport, self._at_transport):
            if transport is not None:
                transport.close()
        if self._decoder_thread is not None:
            self._decoder_thread.shutdown(wait=True, cancel_futures=True)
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
        return self._state

    @property
    def navdata_address(self) -> tuple[str, int] | None:
        """The local address navdata arrives on (``None`` before :meth:`start`)."""
        if self._nav_transport is None:
            return None
        return self._nav_transport.get_extra_info("sockname")[:2]

    @property
    def camera(self) -> str:
        """The camera the video stream is from, as last acknowledged."""
        return self._camera

    def health(self) -> LinkHealth:
        now = self._clock()
        nav = self._nav.health(now)
        return LinkHealth(
            connected=nav.age_s < CONNECTED_WITHIN_S,
            navdata=nav,
            video=dataclasses.replace(self._video.health(now), drops=self._video.drops + self._frames.dropped),
            commands=self._commands.health(now),
            checksum_failures=self._checksum_failures,
            reconnects=self._reconnects,
        )

    # ---------------------------------------------------------------------------------------
    # Commands

    def send(self, command: Command) -> None:
        """Queue a command; emergency and land go out at once, before anything else queued."""
        match command:
            case Emergency():
                self._emergency_wanted, self._clear_emergency = True, False
                self._flying_wanted = False
                self._sticks = at.Pcmd()
                self._tick(urgent=True)
            case Land():
                self._flying_wanted = False
                self._sticks = at.Pcmd()
                self._tick(urgent=True)
            case TakeOff():
                self._emergency_wanted = False
                self._clear_emergency = bool(self._flags is not None and self._flags & DroneFlags.EMERGENCY)
                self._flying_wanted = True
            case Hover() | Move():
                self._sticks = at.to_at(command)
            case FlatTrim():
                self._one_shots.append(at.Ftrim())
            case SelectCamera() | SetConfig():
                config = at.to_at(command)
                self._configs.append((config.key, config.value))
            case _:
                raise TypeError(f"not a gcs command: {command!r}")

    def _ref(self) -> at.Ref:
        in_emergency = bool(self._flags is not None and self._flags & DroneFlags.EMERGENCY)
        if self._emergency_wanted and in_emergency:
            self._emergency_wanted = False
        if self._clear_emergency and self._flags is not None and not in_emergency:
            self._clear_emergency = False
        toggle = (self._emergency_wanted and not in_emergency) or (self._clear_emergency and in_emergency)
        takeoff = self._flying_wanted and not self._clear_emergency
        return at.Ref(at.REF_BASE | (at.REF_TAKEOFF_BIT if takeoff else 0) | (at.REF_EMERGENCY_BIT if toggle else 0))

    def _next_config(self, now: float) -> list[at.AtCommand]:
        """The CONFIG handshake: send, wait for the ack bit, CTRL 5, wait for it to clear."""
        acked = bool(self._flags is not None and self._flags & DroneFlags.COMMAND_ACK)
        if self._config_sent_s is not None:
            if not self._config_acked and acked:
                self._config_acked = True
                return [at.Ctrl(at.CTRL_ACK)]
            if self._config_acked and not acked:
                self._config_done()
            elif now - self._config_sent_s > CONFIG_ACK_TIMEOUT_S:
                log.warning("drone did not acknowledge CONFIG %s in time", self._configs[0])
                self._config_done()
                return [at.Ctrl(at.CTRL_ACK)]
            else:
                return []
        if not self._configs or acked or now - self._nav.last_s > self._config.navdata_timeout_s:
            return []  # nothing to send, the last ack not cleared yet, or nobody listening
        key, value = self._configs[0]
        self._config_sent_s, self._config_acked = now, False
        if key == "video:video_channel":
            self._pending_camera = "front" if value == "0" else "bottom"
        return [at.Config(key, value)]

    def _config_done(self) -> None:
        self._configs.popleft()
        self._config_sent_s, self._config_acked = None, False
        if self._pending_camera is not None:
            self._camera, self._pending_camera = self._pending_camera, None

    def _tick(self, urgent: bool = False) -> None:
        """Send one datagram: REF, PCMD and whatever one-shot commands are due."""
        if self._at_transport is None:
            return
        commands: list[at.AtCommand] = [self._ref(), self._sticks]
        if not urgent:
            commands += self._next_config(self._clock())
            while self._one_shots:
                commands.append(self._one_shots.popleft())
            if self._flags is not None and self._flags & DroneFlags.COM_WATCHDOG:
                commands.append(at.Comwdg())
        for datagram in at.pack_datagrams(self._sequencer.stamp(commands)):
            try:
                self._at_transport.sendto(datagram)
            except OSError as exc:
                self._commands.drops += 1
                log.debug("AT send failed: %s", exc)
                continue
            self._commands.packets += 1
            self._commands.bytes += len(datagram)
            self._commands.last_s = self._clock()

    async def _control_loop(self) -> None:
        while True:
            self._tick()
            await asyncio.sleep(self._config.keepalive_s)

    # ---------------------------------------------------------------------------------------
    # Navdata

    def _wake(self) -> None:
        if self._nav_transport is not None:
            self._nav_transport.sendto(WAKE_UP, (self._host_ip, self._config.navdata_port))

    async def _navdata_watchdog(self) -> None:
        while True:
            await asyncio.sleep(self._config.navdata_timeout_s / 2)
            if self._clock() - self._nav.last_s > self._config.navdata_timeout_s:
                if self._nav.packets and self._last_sequence is not None:
                    # Lost: whatever answers next may be a rebooted drone with a new count
                    # and its configuration reset.
                    self._reconnects += 1
                    self._last_sequence = None
                    log.info("navdata silent for %.1f s: waking the drone", self._clock() - self._nav.last_s)
                self._wake()

    def _on_navdata(self, data: bytes, addr: tuple) -> None:
        now = self._clock()
        if addr[0] != self._host_ip or addr[1] != self._config.navdata_port:
            self._nav.drops += 1
            return
        self._nav.bytes += len(data)
        try:
            navdata = decode_navdata(data)
        except ProtocolError as exc:
            self._nav.drops += 1
            log.debug("navdata dropped: %s", exc)
            return
        if not navdata.checksum_ok:
            self._checksum_failures += 1
            self._nav.drops += 1
            return
        last = self._last_sequence
        # Not newer than the last packet: reordered or repeated, drop (after a silence the count
        # starts afresh, see _navdata_watchdog).
        if last is not None and navdata.sequence <= last:
            self._nav.drops += 1
            return
        if last is None and self._nav.packets:
            # Back after a silence: the drone may have rebooted, so configure it afresh.
            self._configs.extend(c for c in self._session_configs if c not in self._configs)
        self._last_sequence = navdata.sequence
        self._nav.packets += 1
        self._nav.last_s = now
        self._on_valid_navdata(navdata, now)

    def _on_valid_navdata(self, navdata: Navdata, now: float) -> None:
        self._flags = navdata.flags
        self._nav_has_time = navdata.time is not None
        if self._nav_has_time:
            t_s = self._nav_time(navdata.time.t_s)
            self._nav_clock.observe(t_s, now)
        else:
            t_s = now
        self._latest_nav_t = t_s
        state = to_drone_state(navdata, t_s)
        self._state = state
        self._states.publish(state)
        sample = to_imu_sample(navdata, t_s)
        if sample is not None:
            self._imu.publish(sample)

    # ---------------------------------------------------------------------------------------
    # Video

    def _video_time(self, pave_t_s: float, now: float) -> float | None:
        """A PaVE timestamp on the clock of the navdata, and so of the IMU samples.

        ``None`` until navdata says which clock that is (with full navdata: until its time
        option arrives, not in the bootstrap packets before it): a frame on the wrong clock would
        poison whatever fuses frames with IMU samples.
        """
        self._video_clock.observe(pave_t_s, now)
        nav_t = self._latest_nav_t
        if nav_t is None or (self._config.full_navdata and not self._nav_has_time):
            return None
        if not self._nav_has_time:
            return self._video_clock.to_local(pave_t_s)  # demo navdata: all on the receive clock
        if abs(pave_t_s - nav_t) < SAME_CLOCK_S:
            return pave_t_s  # one clock: the simulator's, or a drone whose clocks agree
        return self._nav_clock.to_remote(self._video_clock.to_local(pave_t_s))

    async def _video_loop(self) -> None:
        loop = asyncio.get_running_loop()
        first = True
        while True:
            if not first:
                self._reconnects += 1
                await asyncio.sleep(self._config.video_reconnect_s)
            first = False
            try:
                reader, writer = await asyncio.wait_for(
                    asyncio.open_connection(self._host_ip, self._config.video_port),
                    timeout=self._config.video_reconnect_s * 2,
                )
            except (OSError, asyncio.TimeoutError) as exc:
                log.debug("video connect failed: %s", exc)
                continue
            splitter, decoder = PaveSplitter(), H264Decoder()
            drops_before, self._early_frames = self._video.drops, 0
            try:
                while True:
                    data = await asyncio.wait_for(reader.read(1 << 16), timeout=VIDEO_SILENCE_S)
                    if not data:
                        break
                    self._video.bytes += len(data)
                    for packet in splitter.feed(data):
                        images = await loop.run_in_executor(
                            self._decoder_thread, decoder.decode, packet.payload, packet.header.display_size
                        )
                        now = self._clock()
                        self._video.packets += 1
                        self._video.last_s = now
                        t_s = self._video_time(packet.header.t_s, now)
                        if t_s is None:
                            self._early_frames += len(images)
                            continue
                        for image in images:
                            self._frames.publish(Frame(t_s, image, packet.header.frame_number, self._camera, now))
                    split, decoded = splitter.stats, decoder.stats
                    self._video.drops = drops_before + self._early_frames + (
                        split.oversized + split.bad_headers + decoded.errors + decoded.skipped_after_error
                    )
            except (OSError, asyncio.TimeoutError, asyncio.IncompleteReadError) as exc:
                log.info("video connection lost: %s", exc)
            finally:
                writer.close()
                with contextlib.suppress(OSError):
                    await writer.wait_closed()
