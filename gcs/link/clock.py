"""Timestamps from a drone's clocks, made continuous and comparable."""

from __future__ import annotations

import math


class Unwrapper:
    """Extend a counter that wraps at ``period`` into a monotonic value.

    The AR.Drone's navdata time keeps seconds in 11 bits (wraps every 2048 s) and PaVE keeps
    milliseconds in 32 bits. A step back of more than half a period is taken as a wrap; a
    smaller step back is jitter or reordering and is returned unchanged (not unwrapped).
    """

    def __init__(self, period: float) -> None:
        self._period = period
        self._offset = 0.0
        self._last: float | None = None

    def __call__(self, value: float) -> float:
        if self._last is not None and value < self._last - self._period / 2:
            self._offset += self._period
        elif self._last is not None and value > self._last + self._period / 2:
            # A late packet from before the last wrap.
            return value + self._offset - self._period
        self._last = value
        return value + self._offset


class ClockMap:
    """Map one clock onto another by the smallest observed offset between them.

    Given pairs (remote time, local receive time), ``local − remote`` is the clock offset plus a
    transport delay that is never negative; its minimum over the samples is the best estimate of
    the offset (the fastest packet). Used to put video timestamps on the navdata clock when the
    drone's two clocks differ.
    """

    def __init__(self) -> None:
        self._offset = math.inf

    def observe(self, remote_s: float, local_s: float) -> None:
        self._offset = min(self._offset, local_s - remote_s)

    def to_local(self, remote_s: float) -> float:
        """``remote_s`` on the local clock; needs at least one :meth:`observe` first."""
        return remote_s + self._offset

    def to_remote(self, local_s: float) -> float:
        """``local_s`` on the remote clock; the inverse of :meth:`to_local`."""
        return local_s - self._offset
