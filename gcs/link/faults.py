"""A fault-injecting relay between the station and an AR.Drone: a bad WiFi link, on purpose.

``gcs serve --link-faults SPEC`` (and the tests) put :class:`FaultRelay` between the station's
:class:`~gcs.link.ardrone.client.ArDroneLink` and the drone (the simulated one, or a real one):
the link talks to the relay's loopback ports as it would to the drone, and the relay passes the
traffic on, losing, repeating, reordering and delaying navdata, losing AT commands, cutting or
stalling the video stream and, for the simulated drone, rebooting it mid-flight. What it did is
counted (:class:`~gcs.messages.InjectedFaults`), so that a test can compare what was done to the
link with what the station says it lost.

The SPEC is comma-separated ``key=value`` items; times are seconds since the relay started
(the station's start), probabilities are in [0, 1]::

    loss=P             each navdata datagram is dropped with probability P
    burst=D/E          every E s (first at E), all navdata is dropped for D s (0 < D < E)
    reorder=P          a navdata datagram is held back and sent after the next one
    dup=P              a navdata datagram is sent twice
    delay=S            every navdata datagram arrives S s late (0 ≤ S ≤ 2)
    at_loss=P          each AT datagram (station → drone) is dropped with probability P
    video_cut=T[/D]    at T s the video connection is closed and none accepted for D s (default 0.5)
    video_stall=T/D    at T s the video bytes stop for D s, the connection left open
    reboot=T[/D]       at T s the drone reboots: nothing gets through for D s (default 1), then it
                       answers as a drone that forgot its configuration (the simulated drone only)
    seed=N             the random draws' seed (default 0): a run repeats

for instance ``loss=0.1,burst=0.1/3,reorder=0.01,dup=0.01,delay=0.02,video_cut=20,reboot=40``.
A SPEC that is not this grammar is refused with a :class:`~gcs.errors.ConfigError` that says
which item and why (:func:`parse_fault_spec`).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import random
import time
from collections.abc import Callable

from gcs.errors import ConfigError
from gcs.link.udp import UdpEndpoint
from gcs.messages import InjectedFaults

log = logging.getLogger(__name__)

SPEC_MAX_CHARS = 500
MAX_DELAY_S = 2.0
MAX_TIME_S = 1e6  # a scheduled fault later than ~11 days is a typo
DEFAULT_VIDEO_CUT_S = 0.5
DEFAULT_REBOOT_S = 1.0
REORDER_HOLD_S = 0.05  # a held-back datagram goes out after this if no other comes
VIDEO_CHUNK = 1 << 16


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    """What the relay does to the link (module docstring: the SPEC grammar).

    Attributes:
        loss, reorder, dup: probabilities per navdata datagram.
        burst_s, burst_every_s: navdata blackouts of ``burst_s`` every ``burst_every_s`` [s]
            (0: none).
        delay_s: navdata latency added [s].
        at_loss: probability per AT datagram.
        video_cut_at_s, video_cut_s: when the video connection is cut [s since start] and for how
            long no new one is accepted [s]; ``None``: never.
        video_stall_at_s, video_stall_s: when the video bytes stop and for how long [s].
        reboot_at_s, reboot_s: when the drone reboots and how long it is unreachable [s].
        seed: the random draws' seed.
    """

    loss: float = 0.0
    burst_s: float = 0.0
    burst_every_s: float = 0.0
    reorder: float = 0.0
    dup: float = 0.0
    delay_s: float = 0.0
    at_loss: float = 0.0
    video_cut_at_s: float | None = None
    video_cut_s: float = DEFAULT_VIDEO_CUT_S
    video_stall_at_s: float | None = None
    video_stall_s: float = 0.0
    reboot_at_s: float | None = None
    reboot_s: float = DEFAULT_REBOOT_S
    seed: int = 0

    def in_burst(self, t_s: float) -> bool:
        """Whether ``t_s`` [s since start] falls in a navdata blackout ``[kE, kE + D)``, k ≥ 1."""
        if self.burst_every_s <= 0.0 or t_s < self.burst_every_s:
            return False
        return t_s % self.burst_every_s < self.burst_s


_PROBABILITIES = ("loss", "reorder", "dup", "at_loss")
_KEYS = ("loss", "burst", "reorder", "dup", "delay", "at_loss", "video_cut", "video_stall", "reboot", "seed")


def _number(item: str, text: str, low: float, high: float, *, low_open: bool = False) -> float:
    """``text`` as a finite float in ``[low, high]`` (``(low, high]`` when ``low_open``)."""
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"link faults: {item!r}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ConfigError(f"link faults: {item!r}: {text!r} is not a finite number")
    if value < low or value > high or (low_open and value == low):
        bracket = "(" if low_open else "["
        raise ConfigError(f"link faults: {item!r}: {value:g} is outside {bracket}{low:g}, {high:g}]")
    return value


def _parts(item: str, value: str, count: tuple[int, ...]) -> list[str]:
    parts = value.split("/")
    if len(parts) not in count:
        shapes = " or ".join({1: "X", 2: "X/Y"}[n] for n in count)
        raise ConfigError(f"link faults: {item!r}: expected {shapes}, got {len(parts)} parts")
    return parts


def parse_fault_spec(text: str) -> FaultSpec:
    """The :class:`FaultSpec` a SPEC string (module docstring) says.

    Raises:
        ConfigError: empty, too long, not ``key=value`` items, an unknown or repeated key, a value
            that is not a finite number in its range; the message names the item.
    """
    if not isinstance(text, str) or not text.strip():
        raise ConfigError("link faults: empty SPEC: expected key=value items, e.g. loss=0.1,burst=0.1/3")
    if len(text) > SPEC_MAX_CHARS:
        raise ConfigError(f"link faults: SPEC of {len(text)} characters, at most {SPEC_MAX_CHARS}")
    if not text.isprintable() or not text.isascii():
        raise ConfigError("link faults: SPEC has characters that are not printable ASCII")
    fields: dict = {}
    seen: set[str] = set()
    for raw in text.split(","):
        item = raw.strip()
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise ConfigError(f"link faults: {item!r}: expected key=value (keys: {', '.join(_KEYS)})")
        if key not in _KEYS:
            raise ConfigError(f"link faults: unknown key {key!r} (keys: {', '.join(_KEYS)})")
        if key in seen:
            raise ConfigError(f"link faults: {key!r} given twice")
        seen.add(key)
        if key in _PROBABILITIES:
            fields[key] = _number(item, _parts(item, value, (1,))[0], 0.0, 1.0)
        elif key == "delay":
            fields["delay_s"] = _number(item, _parts(item, value, (1,))[0], 0.0, MAX_DELAY_S)
        elif key == "burst":
            duration, every = _parts(item, value, (2,))
            every_s = _number(item, every, 0.0, MAX_TIME_S, low_open=True)
            burst_s = _number(item, duration, 0.0, every_s, low_open=True)
            if burst_s >= every_s:
                raise ConfigError(f"link faults: {item!r}: a burst of {burst_s:g} s every {every_s:g} s "
                                  "leaves no link at all")
            fields["burst_s"], fields["burst_every_s"] = burst_s, every_s
        elif key in ("video_cut", "reboot"):
            parts = _parts(item, value, (1, 2))
            fields[f"{key}_at_s"] = _number(item, parts[0], 0.0, MAX_TIME_S)
            if len(parts) == 2:
                fields[f"{key}_s"] = _number(item, parts[1], 0.0, 60.0, low_open=True)
        elif key == "video_stall":
            at_s, duration = _parts(item, value, (2,))
            fields["video_stall_at_s"] = _number(item, at_s, 0.0, MAX_TIME_S)
            fields["video_stall_s"] = _number(item, duration, 0.0, 60.0, low_open=True)
        elif key == "seed":
            if not value.isdigit() or len(value) > 18:
                raise ConfigError(f"link faults: {item!r}: the seed is a whole number ≥ 0")
            fields["seed"] = int(value)
    return FaultSpec(**fields)


# ------------------------------------------------------------------------------------------------
# The relay


def _send(endpoint: UdpEndpoint, data: bytes, addr: tuple | None = None) -> bool:
    """Send a relayed datagram; whether it went (the other side not there yet refuses it)."""
    try:
        endpoint.sendto(data, addr)
    except OSError as exc:
        log.debug("relay socket: %s", exc)
        return False
    return True


class FaultRelay:
    """Relays one AR.Drone's navdata (UDP), AT (UDP) and video (TCP) with faults (module docstring).

    The station side listens on loopback ports of its own (:attr:`ports`); the drone side talks
    to ``drone_host`` from sockets of its own, so the drone sees one client, the relay.

    Args:
        spec: the faults.
        drone_host: the drone's address (an IP).
        navdata_port, video_port, at_port: the drone's ports.
        reboot: makes the drone reboot (the simulated drone's), for ``spec.reboot_at_s``; ``None``
            when the drone cannot be rebooted from here (then a reboot in the spec is refused).
        clock: monotonic seconds (injectable).

    Raises:
        ConfigError: the spec asks for a reboot and nothing can reboot the drone.
    """

    def __init__(self, spec: FaultSpec, drone_host: str, navdata_port: int, video_port: int, at_port: int, *,
                 reboot: Callable[[], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        if spec.reboot_at_s is not None and reboot is None:
            raise ConfigError("link faults: reboot= needs the simulated drone (--source sim): "
                              "a real drone cannot be rebooted by the relay")
        self.spec = spec
        self._drone = (drone_host, navdata_port, video_port, at_port)
        self._reboot = reboot
        self._clock = clock
        self._rng = random.Random(spec.seed)
        self._start_s = 0.0
        self._counts = {f.name: 0 for f in dataclasses.fields(InjectedFaults) if f.name != "video_accepting_s"}
        self._video_accepting_s: float | None = None
        self._station_nav: UdpEndpoint | None = None
        self._drone_nav: UdpEndpoint | None = None
        self._station_at: UdpEndpoint | None = None
        self._drone_at: UdpEndpoint | None = None
        self._station_addr: tuple | None = None
        self._held: bytes | None = None  # a navdata datagram held back (reorder)
        self._held_timer: asyncio.TimerHandle | None = None
        self._video_server: asyncio.Server | None = None
        self._video_port = 0
        self._video_tasks: set[asyncio.Task] = set()
        self._video_writers: set[asyncio.StreamWriter] = set()
        self._video_refused_until_s = -math.inf
        self._video_stalled_until_s = -math.inf
        self._down_until_s = -math.inf  # a reboot: nothing gets through
        self._timers: list[asyncio.TimerHandle] = []
        self._closing = False

    # --------------------------------------------------------------------------------------------
    # Lifecycle

    async def start(self) -> None:
        """Bind the station-side ports and the drone-side sockets; schedule the timed faults."""
        host, navdata_port, _, at_port = self._drone
        self._station_nav = UdpEndpoint.open(self._from_station_navdata, local_addr=("127.0.0.1", 0))
        self._drone_nav = UdpEndpoint.open(self._from_drone_navdata, remote_addr=(host, navdata_port))
        self._station_at = UdpEndpoint.open(self._from_station_at, local_addr=("127.0.0.1", 0))
        self._drone_at = UdpEndpoint.open(remote_addr=(host, at_port))
        self._video_server = await asyncio.start_server(self._on_video_client, "127.0.0.1", 0)
        self._video_port = self._video_server.sockets[0].getsockname()[1]
        self._start_s = self._clock()
        spec = self.spec
        if spec.video_cut_at_s is not None:
            self._at(spec.video_cut_at_s, lambda: self.cut_video(spec.video_cut_s))
        if spec.video_stall_at_s is not None:
            self._at(spec.video_stall_at_s, lambda: self.stall_video(spec.video_stall_s))
        if spec.reboot_at_s is not None:
            self._at(spec.reboot_at_s, lambda: self.reboot_drone(spec.reboot_s))
        log.warning("link faults injected (%s): the station talks to the drone through a relay", spec)

    async def stop(self) -> None:
        """Close every socket and connection; the timed faults not yet due never come."""
        self._closing = True
        for timer in self._timers:
            timer.cancel()
        if self._held_timer is not None:
            self._held_timer.cancel()
        for transport in (self._station_nav, self._drone_nav, self._station_at, self._drone_at):
            if transport is not None:
                transport.close()
        if self._video_server is not None:
            self._video_server.close()
        self._close_video()
        if self._video_tasks:
            await asyncio.wait(self._video_tasks, timeout=1.0)

    @property
    def ports(self) -> dict[str, int]:
        """The station-side ports: ``navdata``, ``video`` and ``at`` on 127.0.0.1."""
        return {"navdata": self._station_nav.sockname[1], "video": self._video_port,
                "at": self._station_at.sockname[1]}

    def injected(self) -> InjectedFaults:
        """What the relay did so far."""
        accepting = None if self._video_accepting_s is None else self._video_accepting_s - self._start_s
        return InjectedFaults(**self._counts, video_accepting_s=accepting)

    def _now(self) -> float:
        """Seconds since :meth:`start`."""
        return self._clock() - self._start_s

    def _at(self, t_s: float, action: Callable[[], None]) -> None:
        loop = asyncio.get_running_loop()
        self._timers.append(loop.call_later(max(0.0, t_s - self._now()), action))

    def _down(self) -> bool:
        return self._clock() < self._down_until_s

    # --------------------------------------------------------------------------------------------
    # Navdata and AT

    def _from_station_navdata(self, data: bytes, addr: tuple) -> None:
        self._station_addr = addr  # wake-ups: navdata goes back to whoever sent the last one
        if not self._down() and self._drone_nav is not None:
            _send(self._drone_nav, data)

    def _from_drone_navdata(self, data: bytes, addr: tuple) -> None:
        spec, rng = self.spec, self._rng
        if self._station_addr is None or self._down() or spec.in_burst(self._now()) or (
                spec.loss > 0.0 and rng.random() < spec.loss):
            self._counts["navdata_dropped"] += 1
            return
        if self._held is None and spec.reorder > 0.0 and rng.random() < spec.reorder:
            self._held = data  # out after the next datagram (or after REORDER_HOLD_S: late, in order)
            self._held_timer = asyncio.get_running_loop().call_later(REORDER_HOLD_S, self._release_held)
            return
        copies = 1
        if spec.dup > 0.0 and rng.random() < spec.dup:  # (a held datagram goes out once: not counted)
            copies = 2
            self._counts["navdata_duplicated"] += 1
        for _ in range(copies):
            self._emit(data)
        self._release_held(reordered=True)

    def _release_held(self, reordered: bool = False) -> None:
        """Send the datagram held back: after a newer one (``reordered``, counted), or late on its
        own when no newer one came in time."""
        if self._held_timer is not None:
            self._held_timer.cancel()
            self._held_timer = None
        if self._held is not None:
            held, self._held = self._held, None
            self._counts["navdata_reordered"] += reordered
            self._emit(held)

    def _emit(self, data: bytes) -> None:
        """Send a navdata datagram to the station, ``delay_s`` late."""
        if self.spec.delay_s > 0.0:  # not kept: after stop, _send_navdata sends nothing
            asyncio.get_running_loop().call_later(self.spec.delay_s, self._send_navdata, data)
        else:
            self._send_navdata(data)

    def _send_navdata(self, data: bytes) -> None:
        if self._closing or self._station_nav is None or self._station_addr is None:
            return
        if _send(self._station_nav, data, self._station_addr):
            self._counts["navdata_relayed"] += 1

    def _from_station_at(self, data: bytes, addr: tuple) -> None:
        if self._down() or (self.spec.at_loss > 0.0 and self._rng.random() < self.spec.at_loss):
            self._counts["at_dropped"] += 1
            return
        if self._drone_at is not None:
            _send(self._drone_at, data)

    # --------------------------------------------------------------------------------------------
    # Video

    async def _on_video_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._video_tasks.add(task)
        self._video_writers.add(writer)
        drone_writer = None
        try:
            if self._clock() < self._video_refused_until_s or self._down():
                return  # accepted by the listening socket before the cut closed it: dropped at once
            host, _, video_port, _ = self._drone
            try:
                drone_reader, drone_writer = await asyncio.open_connection(host, video_port)
            except OSError as exc:
                log.debug("relay: the drone's video port: %s", exc)
                return
            self._video_writers.add(drone_writer)
            upstream = asyncio.create_task(self._pump(reader, drone_writer, stall=False))
            try:
                await self._pump(drone_reader, writer, stall=True)
            finally:
                upstream.cancel()
                with contextlib.suppress(asyncio.CancelledError, OSError):
                    await upstream
        finally:
            for w in (writer, drone_writer):
                if w is not None:
                    self._video_writers.discard(w)
                    w.close()
            self._video_tasks.discard(task)

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, stall: bool) -> None:
        """Copy bytes until either side closes; with ``stall``, hold them while the video is stalled
        (the drone's side then backs up, as it does behind a stalled WiFi link)."""
        with contextlib.suppress(OSError, ConnectionError):
            while data := await reader.read(VIDEO_CHUNK):
                wait_s = self._video_stalled_until_s - self._clock()
                if stall and wait_s > 0.0:
                    await asyncio.sleep(wait_s)
                writer.write(data)
                await writer.drain()

    def _close_video(self) -> None:
        for writer in list(self._video_writers):
            writer.close()

    def cut_video(self, duration_s: float) -> None:
        """Close the video connections now and accept none for ``duration_s``."""
        self._counts["video_cuts"] += 1
        self._video_refused_until_s = max(self._video_refused_until_s, self._clock() + duration_s)
        self._close_video()
        log.info("link faults: video cut for %.2f s", duration_s)
        self._refuse_video()

    def _refuse_video(self) -> None:
        """Stop listening until the refusal ends (a connection attempt is refused, as by a drone
        whose video server is down), then listen again on the same port."""
        if self._video_server is not None:
            self._video_server.close()
            self._video_server = None
        self._listen_later()

    def _listen_later(self) -> None:
        wait_s = max(self._video_refused_until_s, self._down_until_s) - self._clock()
        self._timers.append(asyncio.get_running_loop().call_later(
            max(0.0, wait_s), lambda: asyncio.ensure_future(self._listen_again())))

    async def _listen_again(self) -> None:
        if self._closing or self._video_server is not None:
            return
        if self._clock() < max(self._video_refused_until_s, self._down_until_s):
            self._listen_later()  # a later cut or a reboot came meanwhile
            return
        try:
            self._video_server = await asyncio.start_server(self._on_video_client, "127.0.0.1", self._video_port)
        except OSError as exc:
            log.warning("relay: cannot listen for video on %d again: %s", self._video_port, exc)
            return
        self._video_accepting_s = self._clock()
        log.info("link faults: video accepted again")

    def stall_video(self, duration_s: float) -> None:
        """Hold the video bytes for ``duration_s``, the connection left open."""
        self._counts["video_stalls"] += 1
        self._video_stalled_until_s = self._clock() + duration_s
        log.info("link faults: video stalled for %.2f s", duration_s)

    def reboot_drone(self, duration_s: float) -> None:
        """Reboot the drone and let nothing through for ``duration_s``: no navdata, no commands, no
        video connection."""
        if self._reboot is None:
            return
        self._counts["drone_reboots"] += 1
        self._down_until_s = self._clock() + duration_s
        self._video_refused_until_s = max(self._video_refused_until_s, self._down_until_s)
        try:
            self._reboot()
        except OSError as exc:
            log.warning("relay: could not reboot the drone: %s", exc)
        self._close_video()
        log.info("link faults: drone rebooted, unreachable for %.2f s", duration_s)
        self._refuse_video()


__all__ = ["FaultRelay", "FaultSpec", "parse_fault_spec"]
