"""The command path: every command to the drone, from whoever sends it, goes through one
:class:`CommandPath` that decides whether it can go now, sends it and records it with its source.

The policy: a replay takes no command; EMERGENCY always goes out, link up or not; anything else
needs the link; sticks (a move) need the drone in the air and settled (not taking off or landing),
and take the drone from the autopilot (manual at once); a move ends in a hover unless it is
repeated within its duration (a browser that dies with a key held must not fly the drone into a
wall); flat trim needs the drone on the ground.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from gcs.errors import GcsError
from gcs.link import Link
from gcs.messages import Command, Emergency, FlatTrim, FlightState, Hover, Land, Move, TakeOff
from gcs.record.flight import FlightRecorder

ON_THE_GROUND = frozenset({FlightState.LANDED, FlightState.EMERGENCY, FlightState.UNKNOWN, FlightState.INIT})
MODES = ("manual", "autonomous")


class CommandRefused(GcsError):
    """The drone cannot take this command now (HTTP 409)."""


class CommandPath:
    """Decides, sends and records every command (module docstring).

    Args:
        link: the drone's link.
        recorder: the session's recorder now (``None``: not recording); asked at every command.
        move_timeout_s: how long a move without a duration lasts before the hover.
        replaying: the name of the recording being replayed, or ``None`` for a live drone.
    """

    def __init__(self, link: Link, recorder: Callable[[], FlightRecorder | None], move_timeout_s: float,
                 replaying: str | None = None) -> None:
        self._link = link
        self._recorder = recorder
        self._move_timeout_s = move_timeout_s
        self._replaying = replaying
        self._move_timer: asyncio.TimerHandle | None = None
        self.mode = "manual"

    def command(self, command: Command, duration_s: float | None = None, source: str = "operator") -> None:
        """Send a command, or raise :class:`CommandRefused` saying why it cannot go now.

        Args:
            duration_s: a move's duration; ``None``: the move timeout.
            source: who sends it (recorded with it): ``operator``, ``timer``, ...
        """
        if self._replaying is not None:
            raise CommandRefused(f"replaying {self._replaying}: commands reach no drone")
        if isinstance(command, Emergency):
            self.cancel_move_timer()
            self._send(command, source)  # always, link up or not
            return
        health = self._link.health()
        if not health.connected:
            raise CommandRefused(f"link down: no navdata for {health.navdata.age_s:.1f} s")
        state = self._link.state
        flight = state.flight_state if state is not None else FlightState.UNKNOWN
        if isinstance(command, Move):
            if flight in ON_THE_GROUND:
                raise CommandRefused(f"the drone is {flight.value}: take off first")
            if flight in (FlightState.TAKING_OFF, FlightState.LANDING):
                raise CommandRefused(f"the drone is {flight.value}: it takes sticks once hovering")
            self.mode = "manual"  # the operator's hand on the sticks overrides the autopilot
            self._arm_move_timer(duration_s if duration_s is not None else self._move_timeout_s)
        elif isinstance(command, FlatTrim) and flight not in ON_THE_GROUND:
            raise CommandRefused(f"flat trim needs the drone on the ground; it is {flight.value}")
        elif isinstance(command, (Hover, Land, TakeOff)):
            self.cancel_move_timer()
        self._send(command, source)

    def set_mode(self, mode: str) -> None:
        """``manual`` or ``autonomous`` (refused: there is no autopilot in this build)."""
        if mode not in MODES:
            raise CommandRefused(f"unknown mode {mode!r}: expected one of {', '.join(MODES)}")
        if mode == "autonomous":
            raise CommandRefused("autonomous flight needs the autopilot, which this build does not have yet")
        self.mode = mode

    def cancel_move_timer(self) -> None:
        if self._move_timer is not None:
            self._move_timer.cancel()
            self._move_timer = None

    def _send(self, command: Command, source: str) -> None:
        self._link.send(command)
        recorder = self._recorder()
        if recorder is not None:
            recorder.command_message(command, source)

    def _arm_move_timer(self, seconds: float) -> None:
        self.cancel_move_timer()
        self._move_timer = asyncio.get_running_loop().call_later(seconds, self._send, Hover(), "timer")


__all__ = ["CommandPath", "CommandRefused", "MODES", "ON_THE_GROUND"]
