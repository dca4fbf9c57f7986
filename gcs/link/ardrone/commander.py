"""What the station wants an AR.Drone 2.0 to do, as the AT datagrams of each tick (no I/O).

The drone forgets nothing it is told, but it hears UDP, which may be lost, and it hovers when no
command came for 50 ms. So the station does not send a command once: it holds what it wants and
says all of it again every tick (``ArDroneLinkConfig.keepalive_s``):

- REF with the take-off bit while flying is wanted (cleared to land), and the emergency bit as
  a *toggle*: set until navdata shows the drone entered (or, to take off again, left) the
  emergency state, so that a repeated REF never flips it back;
- PCMD with the current sticks (or hover);
- one-shot commands (FTRIM) and the CONFIG handshake: send one CONFIG, wait for the drone's ack
  bit, answer ``CTRL 5``, wait for the bit to clear, then the next (as node's ar-drone does; a
  drone that never acks is not waited on past ``CONFIG_ACK_TIMEOUT_S``);
- COMWDG when navdata says the drone's com watchdog tripped.

Emergency and land are urgent: :meth:`ArDroneCommander.send` says so, and the caller ticks at once.
The socket link (:class:`gcs.link.ardrone.client.ArDroneLink`) and the lock-step simulator
(:class:`gcs.sim.firmware.Lockstep`) both fly the drone through this class.
"""

from __future__ import annotations

import collections
import logging

from gcs.link.ardrone import at
from gcs.link.ardrone.navdata import SIM_TRUTH_CONFIG_KEY, DroneFlags
from gcs.messages import Camera, Command, Emergency, FlatTrim, Hover, Land, Move, SelectCamera, SetConfig, TakeOff

log = logging.getLogger(__name__)

CONFIG_ACK_TIMEOUT_S = 0.5  # node's ar-drone waits as long; a drone that never acks is not waited on


def session_configs(full_navdata: bool, sim_truth: bool) -> list[tuple[str, str]]:
    """The CONFIGs a drone must get after every (re)connection: it may have rebooted.

    Args:
        full_navdata: ask for every option at ~200 Hz (``general:navdata_demo`` FALSE).
        sim_truth: ask for the simulator's truth option (only ``gcs sim`` knows the key).
    """
    configs = [("general:navdata_demo", "FALSE")] if full_navdata else []
    if sim_truth:
        configs.append((SIM_TRUTH_CONFIG_KEY, "TRUE"))
    return configs


class ArDroneCommander:
    """Holds what the drone should do and says it again every tick (module docstring).

    Args:
        session: the CONFIGs of :func:`session_configs`, sent first and again after
            :meth:`reconfigure`.
    """

    def __init__(self, session: list[tuple[str, str]]) -> None:
        self._sequencer = at.AtSequencer()
        self._session = list(session)
        self._flying_wanted = False
        self._emergency_wanted = False
        self._clear_emergency = False
        self._sticks = at.Pcmd()
        self._one_shots: collections.deque[at.AtCommand] = collections.deque()
        self._configs: collections.deque[tuple[str, str]] = collections.deque(self._session)
        self._config_sent_s: float | None = None  # a CONFIG is waiting for its ack
        self._config_acked = False  # its ack came; CTRL 5 sent, waiting for the bit to clear
        self.camera: Camera = "front"  # the camera of the video stream, as last acknowledged
        self._pending_camera: Camera | None = None

    def send(self, command: Command, flags: DroneFlags | None) -> bool:
        """Take a command (``flags``: the drone's latest state bits); True when it must go out at
        once (emergency, land), before the next tick.

        Raises:
            TypeError: not a ``gcs.messages`` command.
            gcs.link.ardrone.at.AtArgumentError: a ``Move`` with a NaN or an unknown camera.
        """
        match command:
            case Emergency():
                self._emergency_wanted, self._clear_emergency = True, False
                self._flying_wanted = False
                self._sticks = at.Pcmd()
                return True
            case Land():
                self._flying_wanted = False
                self._sticks = at.Pcmd()
                return True
            case TakeOff():
                self._emergency_wanted = False
                self._clear_emergency = bool(flags is not None and flags & DroneFlags.EMERGENCY)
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
        return False

    @property
    def moving(self) -> bool:
        """The sticks held are a move (not a hover)."""
        return bool(self._sticks.flag & at.PCMD_PROGRESSIVE)

    def reconfigure(self) -> None:
        """The drone may have rebooted: queue the session's CONFIGs again (those not queued)."""
        self._configs.extend(c for c in self._session if c not in self._configs)

    def tick(self, now_s: float, flags: DroneFlags | None, listening: bool, urgent: bool = False) -> list[bytes]:
        """The datagrams to send now.

        Args:
            now_s: monotonic seconds (the CONFIG ack timeout's clock).
            flags: the drone's latest state bits (``None`` before the first navdata).
            listening: navdata is arriving, so a CONFIG can be acknowledged.
            urgent: only REF and PCMD (an emergency or a landing going out at once).
        """
        commands: list[at.AtCommand] = [self._ref(flags), self._sticks]
        if not urgent:
            commands += self._next_config(now_s, flags, listening)
            while self._one_shots:
                commands.append(self._one_shots.popleft())
            if flags is not None and flags & DroneFlags.COM_WATCHDOG:
                commands.append(at.Comwdg())
        return at.pack_datagrams(self._sequencer.stamp(commands))

    def _ref(self, flags: DroneFlags | None) -> at.Ref:
        in_emergency = bool(flags is not None and flags & DroneFlags.EMERGENCY)
        if self._emergency_wanted and in_emergency:
            self._emergency_wanted = False
        if self._clear_emergency and flags is not None and not in_emergency:
            self._clear_emergency = False
        toggle = (self._emergency_wanted and not in_emergency) or (self._clear_emergency and in_emergency)
        takeoff = self._flying_wanted and not self._clear_emergency
        return at.Ref(at.REF_BASE | (at.REF_TAKEOFF_BIT if takeoff else 0) | (at.REF_EMERGENCY_BIT if toggle else 0))

    def _next_config(self, now_s: float, flags: DroneFlags | None, listening: bool) -> list[at.AtCommand]:
        """The CONFIG handshake: send, wait for the ack bit, CTRL 5, wait for it to clear."""
        acked = bool(flags is not None and flags & DroneFlags.COMMAND_ACK)
        if self._config_sent_s is not None:
            if not self._config_acked and acked:
                self._config_acked = True
                return [at.Ctrl(at.CTRL_ACK)]
            if self._config_acked and not acked:
                self._config_done()
            elif now_s - self._config_sent_s > CONFIG_ACK_TIMEOUT_S:
                log.warning("drone did not acknowledge CONFIG %s in time", self._configs[0])
                self._config_done()
                return [at.Ctrl(at.CTRL_ACK)]
            else:
                return []
        if not self._configs or acked or not listening:
            return []  # nothing to send, the last ack not cleared yet, or nobody listening
        key, value = self._configs[0]
        self._config_sent_s, self._config_acked = now_s, False
        if key == "video:video_channel":
            self._pending_camera = "front" if value == "0" else "bottom"
        return [at.Config(key, value)]

    def _config_done(self) -> None:
        self._configs.popleft()
        self._config_sent_s, self._config_acked = None, False
        if self._pending_camera is not None:
            self.camera, self._pending_camera = self._pending_camera, None
