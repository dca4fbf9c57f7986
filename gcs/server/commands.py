"""The command path: every command to the drone, from whoever sends it, goes through one
:class:`CommandPath` that decides whether it can go now, sends it and records it with its source.

The policy: a replay takes no command; EMERGENCY always goes out, link up or not, and so do the
failsafes' hover and land (the drone may still hear the station when its navdata no longer
arrives); anything else needs the link; sticks (a move) need the drone in the air and settled (not
taking off or landing); a move ends in a hover unless it is repeated within its duration (a
browser that dies with a key held must not fly the drone into a wall); flat trim needs the drone
on the ground.

The mode belongs to the autopilot (:class:`gcs.nav.autopilot.Autopilot`), which the path holds:
:meth:`CommandPath.set_mode` engages or disengages it, and any command of the operator's, EMERGENCY
included, takes the drone from it at once (manual) before it is sent. The autopilot's own commands
come back through :meth:`CommandPath.command` with the source ``autopilot`` or ``failsafe``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

from gcs.errors import GcsError
from gcs.link import Link
from gcs.config import NavConfig
from gcs.messages import Command, Emergency, FlatTrim, FlightState, Hover, Land, Move, SelectCamera, TakeOff
from gcs.nav.autopilot import MODES, Autopilot
from gcs.record.flight import FlightRecorder

ON_THE_GROUND = frozenset({FlightState.LANDED, FlightState.EMERGENCY, FlightState.UNKNOWN, FlightState.INIT})
_COMMAND_NAMES = {TakeOff: "takeoff", Land: "land", Emergency: "emergency", Hover: "hover", FlatTrim: "flat_trim",
                  Move: "move", SelectCamera: "camera"}


class CommandRefused(GcsError):
    """The drone cannot take this command now (HTTP 409)."""


class CommandPath:
    """Decides, sends and records every command (module docstring).

    Args:
        link: the drone's link.
        recorder: the session's recorder now (``None``: not recording); asked at every command.
        move_timeout_s: how long a move without a duration lasts before the hover.
        replaying: the name of the recording being replayed, or ``None`` for a live drone.
        nav: the autopilot's options.
    """

    def __init__(self, link: Link, recorder: Callable[[], FlightRecorder | None], move_timeout_s: float,
                 replaying: str | None = None, nav: NavConfig | None = None) -> None:
        self._link = link
        self._recorder = recorder
        self._move_timeout_s = move_timeout_s
        self._replaying = replaying
        self._move_timer: asyncio.TimerHandle | None = None
        self.autopilot = Autopilot(nav if nav is not None else NavConfig())

    @property
    def mode(self) -> str:
        """``manual`` or ``autonomous``: the autopilot's."""
        return self.autopilot.mode

    def command(self, command: Command, duration_s: float | None = None, source: str = "operator") -> None:
        """Send a command, or raise :class:`CommandRefused` saying why it cannot go now.

        Args:
            duration_s: a move's duration; ``None``: the move timeout.
            source: who sends it (recorded with it): ``operator``, ``autopilot``, ``failsafe``,
                ``timer``, ``station``. The operator's take the drone from the autopilot.
        """
        if self._replaying is not None:
            raise CommandRefused(f"replaying {self._replaying}: commands reach no drone")
        if source == "operator" and self.autopilot.mode == "autonomous":
            name = _COMMAND_NAMES.get(type(command), type(command).__name__)
            self.autopilot.take_over(time.monotonic(), f"the operator took over: {name}")
        if isinstance(command, Emergency) or (source == "failsafe" and isinstance(command, (Hover, Land))):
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
            self._arm_move_timer(duration_s if duration_s is not None else self._move_timeout_s)
        elif isinstance(command, FlatTrim) and flight not in ON_THE_GROUND:
            raise CommandRefused(f"flat trim needs the drone on the ground; it is {flight.value}")
        elif isinstance(command, (Hover, Land, TakeOff)):
            self.cancel_move_timer()
        self._send(command, source)

    def set_mode(self, mode: str) -> None:
        """``manual`` (the operator flies; the drone hovers where it is) or ``autonomous`` (the
        autopilot flies: on the ground it takes off first).

        Raises:
            CommandRefused: an unknown mode; autonomous while replaying, with the link down, or with
                the drone in emergency (the operator clears it with a take-off first).
        """
        if mode not in MODES:
            raise CommandRefused(f"unknown mode {mode!r}: expected one of {', '.join(MODES)}")
        now = time.monotonic()
        if mode == "manual":
            if self.autopilot.mode == "autonomous":
                self.autopilot.take_over(now, "the operator chose manual")
                state = self._link.state
                if state is not None and state.flight_state not in ON_THE_GROUND and self._link.health().connected:
                    self.command(Hover(), source="operator")
            return
        if self._replaying is not None:
            raise CommandRefused(f"replaying {self._replaying}: there is no drone to fly")
        health = self._link.health()
        if not health.connected:
            raise CommandRefused(f"link down: no navdata for {health.navdata.age_s:.1f} s")
        state = self._link.state
        if state is not None and state.flight_state == FlightState.EMERGENCY:
            raise CommandRefused("the drone is in emergency: take off (which clears it) or land first")
        if state is not None and state.flight_state == FlightState.LANDING:
            raise CommandRefused("the drone is landing: engage the autopilot once it has landed or taken off")
        self.cancel_move_timer()
        self.autopilot.engage(now, state)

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
