"""A UDP socket on the running asyncio loop that takes in every datagram waiting at each wake-up.

asyncio's own datagram transport reads one datagram per turn of the loop. Behind a busy loop
(twenty video viewers, REST commands at 100/s, the pipeline saturated) a turn takes longer than
the 5 ms between the drone's navdata datagrams, so the intake fell behind the drone and the
socket's buffer held up to 1.6 s of stale navdata: an EMERGENCY reached the drone in 30 ms and
showed on the station 1.6 s later. :class:`UdpEndpoint` reads until the socket is empty (at most
:data:`MAX_PER_WAKE` datagrams, so that a flood cannot keep the loop from its other work).
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import Callable

log = logging.getLogger(__name__)

MAX_PER_WAKE = 256  # datagrams taken in per wake-up of the loop, at most
MAX_DATAGRAM = 65535


class UdpEndpoint:
    """A non-blocking UDP socket read by the running loop (module docstring).

    Use :meth:`open`. Sends never block: a datagram the kernel cannot take now raises
    :class:`OSError` (``BlockingIOError``), as does, on a send-only endpoint, a peer's refusal of an
    earlier one; the caller counts the drop. A reading endpoint takes such errors in as it reads.

    Args:
        sock: a bound, non-blocking UDP socket (connected when ``remote_addr`` was given).
        on_datagram: called with ``(data, addr)`` for each datagram received; ``None``: send only.
        max_per_wake: datagrams taken in per wake-up, at most.
    """

    def __init__(self, sock: socket.socket, on_datagram: Callable[[bytes, tuple], None] | None,
                 max_per_wake: int = MAX_PER_WAKE) -> None:
        self._sock = sock
        self._on_datagram = on_datagram
        self._max_per_wake = max_per_wake
        self._loop = asyncio.get_running_loop()
        self._closed = False
        if on_datagram is not None:
            self._loop.add_reader(sock.fileno(), self._read)

    @classmethod
    def open(cls, on_datagram: Callable[[bytes, tuple], None] | None = None, *,
             local_addr: tuple[str, int] = ("0.0.0.0", 0), remote_addr: tuple[str, int] | None = None,
             max_per_wake: int = MAX_PER_WAKE) -> UdpEndpoint:
        """Bind ``local_addr`` (and connect to ``remote_addr``) on the running loop.

        Raises:
            OSError: the address cannot be bound or connected.
        """
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind(local_addr)
            if remote_addr is not None:
                sock.connect(remote_addr)
        except OSError:
            sock.close()
            raise
        return cls(sock, on_datagram, max_per_wake)

    @property
    def sockname(self) -> tuple[str, int]:
        """The local address and port."""
        return self._sock.getsockname()[:2]

    def sendto(self, data: bytes, addr: tuple[str, int] | None = None) -> None:
        """Send one datagram (to the connected peer when ``addr`` is ``None``).

        Raises:
            OSError: not sent (the kernel's buffer full, the peer refusing, the socket closed).
        """
        if addr is None:
            self._sock.send(data)
        else:
            self._sock.sendto(data, addr)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._on_datagram is not None:
            self._loop.remove_reader(self._sock.fileno())
        self._sock.close()

    def _read(self) -> None:
        for _ in range(self._max_per_wake):
            if self._closed:  # closed by the handler of a datagram before
                return
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # an ICMP error (port unreachable) of an earlier send: read on
                log.debug("udp socket: %s", exc)
                continue
            self._on_datagram(data, addr)


__all__ = ["MAX_PER_WAKE", "UdpEndpoint"]
