"""The autopilot: the navigation strategy the paper proposes in §7, as a state machine.

Take off facing the known target (the EKF starts with its scale), hover, turn clockwise until a
traversable path is seen, follow the corridor by optical-flow balancing, and when the time to
collision falls below a threshold stop and turn towards the side of less flow until the laser's
range exceeds a minimum. The states (:class:`NavState`):

| state | command | leaves for |
|---|---|---|
| ``take_off`` | TakeOff, once | ``acquire_target`` once the drone hovers |
| ``acquire_target`` | hold still | ``hover`` when the EKF has the target, or after ``acquire_max_s`` |
| ``hover`` | hold still | ``search`` after ``hover_s`` |
| ``search`` | turn clockwise on the spot, holding while a clear path is confirmed | ``follow_corridor`` once the path is clear; ``land`` after ``search_max_s`` |
| ``follow_corridor`` | cruise (slower when frames come seldom: :func:`cruise_mps`), yaw from the balance law | ``avoid`` on a short TTC or range; ``hover`` when vision is lost |
| ``avoid`` | brake, then turn towards the side of less flow | ``follow_corridor`` once the path is clear; ``land`` after ``search_max_s`` |
| ``land`` | Land, once | (stays) |
| ``failsafe`` | Hover, once | ``hover`` when navdata is back; ``land`` when it stays silent |

``manual`` is the autopilot disengaged: it sends nothing. Failsafes come first at every step:
the drone in emergency disengages it (EMERGENCY always wins), navdata silent for
``navdata_hover_s`` hovers, for ``navdata_land_s`` lands, a battery below
``battery_land_percent`` lands. Without the laser (``use_laser = False``, the flow alone) the
flow's own time to collision stops the drone, and turns go by angle (``turn_rad``), since a
turning camera sees no depth.

A path is *clear* when the laser's range exceeds ``clear_range_m``, or no dot is found in range (it
is farther than the finder sees), for ``clear_frames`` frames in a row: one frame's reading can be
a dot lost in the texture. While following, a frame without a dot soon after a near one is the
dot missed (:func:`dot_lost`): it neither counts towards a stop nor breaks the count. A turn
holds its heading while it confirms a clear frame, so that how many frames confirm it does not
depend on the turn rate or on how many frames the station keeps up with. A dot nearer than
``min_trusted_range_m`` is taken for no dot: the drone stops at ``stop_range_m``, long before a
wall could be that near, and the finder's lowest rows look at the far floor, whose green patches
pass for a dot; unless a dot nearer than ``stop_range_m`` was read just before (:func:`wall_near`):
then it is that wall come nearer (a drone braking from cruise, a turn towards a side wall). Stick
values follow :class:`gcs.messages.Move` (FLU: yaw > 0 turns left); forward speed is a set-point,
flown by a speed loop on the navdata's body velocity, and the altitude is held on the navdata's
altitude.

:func:`nav_step` is pure: the memory and one control tick's inputs in, the next memory, the
command (``None``: nothing new to send) and the status out; :class:`Autopilot` holds the memory.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

import numpy as np

from gcs.config import NavConfig
from gcs.messages import (
    Command,
    DroneState,
    EkfPhase,
    EkfSnapshot,
    FlightState,
    FlowResult,
    Hover,
    Land,
    LaserReading,
    LinkHealth,
    Move,
    Snapshot,
    TakeOff,
)
from gcs.nav.balance import balance_yaw

MODES = ("manual", "autonomous")
IN_THE_AIR = frozenset({FlightState.HOVERING, FlightState.FLYING})
_FAR_REASONS = frozenset({"no dot", "out of range"})  # the laser's dot farther than it sees


class NavState(enum.StrEnum):
    """Where the strategy is (module doc)."""

    MANUAL = "manual"
    TAKE_OFF = "take_off"
    ACQUIRE_TARGET = "acquire_target"
    HOVER = "hover"
    SEARCH = "search"
    FOLLOW_CORRIDOR = "follow_corridor"
    AVOID = "avoid"
    LAND = "land"
    FAILSAFE = "failsafe"


@dataclass(frozen=True, slots=True)
class NavInput:
    """One control tick's inputs.

    Attributes:
        t_s: the autopilot's clock [s] (the station's monotonic clock; the simulator's in lock-step).
        state: the drone's newest navdata state.
        navdata_age_s: time since the last navdata [s].
        flow, laser: the newest frame's vision (``None`` before the first).
        ekf: the newest EKF snapshot (``None``: not running).
    """

    t_s: float
    state: DroneState | None
    navdata_age_s: float
    flow: FlowResult | None = None
    laser: LaserReading | None = None
    ekf: EkfSnapshot | None = None

    @classmethod
    def of(cls, t_s: float, state: DroneState | None, health: LinkHealth, seen: Snapshot | None,
           estimated: Snapshot | None) -> NavInput:
        """From the link (its newest state and health) and the pipeline's newest snapshots (the
        newest through vision, the newest through the estimators)."""
        return cls(t_s, state, health.navdata.age_s, None if seen is None else seen.flow,
                   None if seen is None else seen.laser, None if estimated is None else estimated.ekf)


@dataclass(frozen=True, slots=True)
class NavMemory:
    """What the strategy carries from one tick to the next."""

    mode: str = "manual"
    state: NavState = NavState.MANUAL
    reason: str = "manual: the operator flies"
    entered_s: float = math.nan  # when the state began; nan: not yet stepped (the first step's time)
    entry_sent: bool = False  # the state's one-shot command (TakeOff, Land, Hover) has gone
    yaw_command: float = 0.0  # the balance law's output after the newest frame
    frame_t_s: float = -math.inf  # the newest frame the law has seen
    frame_period_s: float = math.nan  # the running mean of the interval between frames it has seen
    clear_frames: int = 0  # frames in a row whose laser saw a clear path
    near_frames: int = 0  # frames in a row whose laser range was below stop_range_m
    dot_range_m: float = math.nan  # the newest trusted laser range...
    dot_t_s: float = -math.inf  # ...and its frame's time
    turn_sign: float = -1.0  # search and avoidance: +1 turns left, −1 right (clockwise)
    turn_from_rad: float = math.nan  # the navdata yaw where the turn began
    braked: bool = False  # avoiding: stopped, now turning
    few_features_since_s: float = math.nan
    ekf_phase: EkfPhase | None = None
    transitions: int = 0


@dataclass(frozen=True, slots=True)
class NavStatus:
    """What the autopilot is doing, for telemetry, the 3D view and the recording.

    Attributes:
        t_s: the tick's time [s].
        mode: ``manual`` or ``autonomous``.
        state: the strategy's state; ``reason`` why it is there.
        state_s: time in the state [s].
        yaw_command: the balance law's yaw stick, FLU (> 0 turns left).
        speed_set_mps: the forward speed set-point [m/s] (``nan`` when not flying a speed).
        previous: the state before, when this tick changed it (else ``None``).
        transitions: changes of state so far.
    """

    t_s: float
    mode: str
    state: NavState
    reason: str
    state_s: float
    yaw_command: float
    speed_set_mps: float
    previous: NavState | None
    transitions: int


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _go(memory: NavMemory, state: NavState, reason: str, t_s: float, **changes) -> NavMemory:
    return dataclasses.replace(memory, state=state, reason=reason, entered_s=t_s, entry_sent=False, braked=False,
                               turn_from_rad=math.nan, transitions=memory.transitions + 1, **changes)


def engage(memory: NavMemory, t_s: float, state: DroneState | None) -> NavMemory:
    """Autonomous from now: on the ground it takes off first; in the air it hovers, then searches."""
    if memory.mode == "autonomous":
        return memory
    flying = state is not None and state.flight_state in IN_THE_AIR
    memory = dataclasses.replace(memory, mode="autonomous", yaw_command=0.0, few_features_since_s=math.nan)
    if flying:
        return _go(memory, NavState.HOVER, "engaged in the air", t_s)
    return _go(memory, NavState.TAKE_OFF, "engaged on the ground", t_s)


def take_over(memory: NavMemory, t_s: float, reason: str) -> NavMemory:
    """Manual from now (the operator's command, EMERGENCY): the autopilot sends nothing more."""
    if memory.mode == "manual":
        return memory
    return _go(dataclasses.replace(memory, mode="manual"), NavState.MANUAL, reason, t_s)


def wall_near(memory: NavMemory, t_s: float, config: NavConfig) -> bool:
    """Whether a trusted dot nearer than ``stop_range_m`` was read within ``lost_dot_s`` before
    ``t_s``: a wall is that near, and a dot nearer still is the same wall come nearer, not the far
    floor (:func:`trusted`)."""
    return t_s - memory.dot_t_s <= config.lost_dot_s and memory.dot_range_m < config.stop_range_m


def trusted(laser: LaserReading | None, config: NavConfig, near_before: bool = False) -> LaserReading | None:
    """The reading as the strategy takes it: a dot nearer than ``min_trusted_range_m`` is taken
    for no dot (module doc), unless ``near_before`` (:func:`wall_near`): braking from cruise, or
    turning in front of a wall, a drone stopped at ``stop_range_m`` can come that near, and that
    wall is then no clear path."""
    if laser is not None and laser.valid and laser.range_m < config.min_trusted_range_m and not near_before:
        return dataclasses.replace(laser, valid=False, range_m=math.nan, reason="no dot",
                                   ttc_s=math.inf)
    return laser


def dot_lost(memory: NavMemory, laser: LaserReading | None, t_s: float, config: NavConfig) -> bool:
    """Whether a frame without a dot is the dot missed rather than gone beyond range: a dot nearer
    than ``clear_range_m`` was read within ``lost_dot_s`` before. A wall near enough to matter
    shows a dot; one that vanished from a wall that near was not read, it did not go away (a wall
    does not move off, and a straight flight does not turn the dot off it)."""
    return (laser is not None and not laser.valid and laser.reason == "no dot"
            and t_s - memory.dot_t_s <= config.lost_dot_s and memory.dot_range_m < config.clear_range_m)


def path_clear(laser: LaserReading | None, config: NavConfig, near_before: bool = False) -> tuple[bool, str]:
    """Whether the laser sees a traversable path ahead (module doc), and what it saw; ``near_before``
    as for :func:`trusted`."""
    laser = trusted(laser, config, near_before)
    if laser is None:
        return False, "no frame"
    if laser.valid:
        return laser.range_m > config.clear_range_m, f"range {laser.range_m:.2f} m"
    return laser.reason in _FAR_REASONS, f"laser: {laser.reason}"


def too_close(memory: NavMemory, inputs: NavInput, config: NavConfig) -> str | None:
    """Why the drone must stop, or ``None``.

    With the laser: its range below ``stop_range_m``, or its time to collision below
    ``ttc_stop_s`` at a range within ``clear_range_m``, for ``near_frames`` frames in a row (a
    range rate is only as good as the ranges it comes from: one stray dot in the scene's own
    green, or a wall swept past in a turn, is not a wall ahead; an ambiguous frame neither counts
    nor breaks the run, since near a wall the dot is often among the wall's own green); or else the
    flow's time to collision below ``flow_ttc_stop_s``, for the wall the laser missed. Without the
    laser: the flow's time to collision below ``ttc_stop_s``."""
    if config.use_laser:
        laser = trusted(inputs.laser, config, wall_near(memory, inputs.t_s, config))
        if laser is None:
            return None
        flow = inputs.flow
        if memory.near_frames < config.near_frames:
            if flow is not None and flow.ttc_s < config.flow_ttc_stop_s:  # the laser missed a wall
                return f"flow TTC {flow.ttc_s:.1f} s"
            return None
        if laser.valid and laser.ttc_s < config.ttc_stop_s:
            return f"laser TTC {laser.ttc_s:.1f} s at {laser.range_m:.2f} m"
        return f"laser range {laser.range_m:.2f} m"
    flow = inputs.flow
    if flow is not None and flow.ttc_s < config.ttc_stop_s:
        return f"flow TTC {flow.ttc_s:.1f} s"
    return None


def hold(state: DroneState | None, speed_mps: float, yaw: float, config: NavConfig) -> Move:
    """The sticks that fly ``speed_mps`` forward at the set altitude with ``yaw``: feed-forward plus a
    proportional loop on the navdata's body velocity, side-slip damped by roll."""
    if state is None:
        return Move(yaw=float(yaw))
    v_B = np.asarray(state.velocity_mps, dtype=float)
    v_x, v_y = (float(v_B[0]), float(v_B[1])) if v_B.shape == (3,) and np.all(np.isfinite(v_B)) else (0.0, 0.0)
    pitch = config.speed_feed_forward_per_mps * speed_mps + config.speed_gain * (speed_mps - v_x)
    roll = config.lateral_gain * v_y  # moving left (v_y > 0): tilt right (roll > 0)
    altitude = state.altitude_m if math.isfinite(state.altitude_m) else config.altitude_m
    gaz = config.altitude_gain_per_m * (config.altitude_m - altitude)
    clip = config.stick_max
    return Move(roll=float(np.clip(roll, -clip, clip)), pitch=float(np.clip(pitch, -clip, clip)),
                gaz=float(np.clip(gaz, -config.gaz_max, config.gaz_max)), yaw=float(np.clip(yaw, -1.0, 1.0)))


def _watch_vision(memory: NavMemory, inputs: NavInput, config: NavConfig) -> tuple[NavMemory, bool]:
    """Track the flow's feature count and the EKF's phase; whether the EKF lost its way this tick."""
    flow, t_s = inputs.flow, inputs.t_s
    if flow is not None:
        features = len(flow.points_left) + len(flow.points_right)
        if features >= config.min_features:
            memory = dataclasses.replace(memory, few_features_since_s=math.nan)
        elif not math.isfinite(memory.few_features_since_s):
            memory = dataclasses.replace(memory, few_features_since_s=t_s)
    phase = None if inputs.ekf is None else inputs.ekf.phase
    lost = phase == EkfPhase.RECOVERING and memory.ekf_phase == EkfPhase.TRACKING
    return dataclasses.replace(memory, ekf_phase=phase), lost


def _vision_lost(memory: NavMemory, inputs: NavInput, config: NavConfig, ekf_lost: bool) -> str | None:
    """Why vision is lost (the EKF lost its way, or too few flow features for a while), or ``None``."""
    if ekf_lost:
        return f"vision lost: EKF {inputs.ekf.phase_reason}"
    since = memory.few_features_since_s
    if math.isfinite(since) and inputs.t_s - since >= config.vision_lost_s:
        return f"vision lost: fewer than {config.min_features} features for {config.vision_lost_s:.1f} s"
    return None


def _turned_rad(memory: NavMemory, state: DroneState | None) -> float:
    if state is None or not math.isfinite(memory.turn_from_rad):
        return 0.0
    return abs(_wrap(state.yaw_rad - memory.turn_from_rad))


def _turn(memory: NavMemory, inputs: NavInput, config: NavConfig, stick: float) -> tuple[NavMemory, Command, str | None]:
    """One tick of a turn on the spot; why it ends (a clear path, or the angle without the laser)."""
    state = inputs.state
    if not math.isfinite(memory.turn_from_rad) and state is not None:
        memory = dataclasses.replace(memory, turn_from_rad=state.yaw_rad)
    if config.use_laser:
        seen = path_clear(inputs.laser, config, wall_near(memory, inputs.t_s, config))[1]
        done = f"path clear for {memory.clear_frames} frames: {seen}" if memory.clear_frames >= config.clear_frames else None
        if memory.clear_frames > 0:
            stick = 0.0  # the newest frame saw a way: hold the heading while the next frames confirm it
    else:
        turned = _turned_rad(memory, state)
        done = f"turned {math.degrees(turned):.0f}°" if turned >= config.turn_rad else None
    return memory, hold(state, 0.0, memory.turn_sign * stick, config), done


def _frame_period(memory: NavMemory, t_s: float, config: NavConfig) -> float:
    """The running mean of the frame interval with a frame at ``t_s`` (the first frame: none yet)."""
    if not math.isfinite(memory.frame_t_s):
        return memory.frame_period_s
    interval = t_s - memory.frame_t_s
    if math.isnan(memory.frame_period_s):
        return interval
    return (1.0 - config.frame_period_alpha) * memory.frame_period_s + config.frame_period_alpha * interval


def cruise_mps(memory: NavMemory, config: NavConfig) -> float:
    """The forward speed to follow a corridor at: ``cruise_mps``, or slower when the frames come so
    seldom that it would fly more than ``max_step_per_frame_m`` between two (a station short of
    CPU: at 2.5 frames a second, 0.25 m/s instead of 0.9)."""
    if not memory.frame_period_s > 0.0:
        return config.cruise_mps
    return min(config.cruise_mps, config.max_step_per_frame_m / memory.frame_period_s)


def nav_step(memory: NavMemory, inputs: NavInput, config: NavConfig) -> tuple[NavMemory, Command | None, NavStatus]:
    """One control tick of the strategy (module doc).

    Returns:
        ``(memory, command, status)``: the next memory, the command to send now (``None``: nothing),
        and what the autopilot is doing.
    """
    before = memory.state
    t_s, state = inputs.t_s, inputs.state
    if math.isnan(memory.entered_s):  # the first step: the initial state began now
        memory = dataclasses.replace(memory, entered_s=t_s)
    flow = inputs.flow
    if flow is not None and flow.t_s > memory.frame_t_s:  # the law and the laser's counts move once per frame
        laser = trusted(inputs.laser, config, wall_near(memory, flow.t_s, config))
        # a dot missed soon after a near one is no clear path in a turn either: the turn goes on
        # (a turn holds its heading on a clear frame, and would keep the dot on what hid it)
        clear = path_clear(laser, config, True)[0] and not dot_lost(memory, laser, flow.t_s, config)
        near_frames = memory.near_frames
        if (laser is None or laser.valid or laser.reason in _FAR_REASONS) and not dot_lost(memory, laser, flow.t_s,
                                                                                           config):
            near = laser is not None and laser.valid and (laser.range_m < config.stop_range_m or (
                laser.range_m < config.clear_range_m and laser.ttc_s < config.ttc_stop_s))
            near_frames = near_frames + 1 if near else 0
        # else (ambiguous, a green area, a near dot lost): the dot is among a near wall's own
        # green, or the video's compression dimmed it for a few frames; the count holds
        dot_range_m, dot_t_s = memory.dot_range_m, memory.dot_t_s
        if laser is not None and laser.valid:
            dot_range_m, dot_t_s = laser.range_m, flow.t_s
        memory = dataclasses.replace(memory, frame_t_s=flow.t_s,
                                     frame_period_s=_frame_period(memory, flow.t_s, config),
                                     yaw_command=balance_yaw(memory.yaw_command, flow.omega, flow.confidence, config),
                                     clear_frames=memory.clear_frames + 1 if clear else 0,
                                     near_frames=near_frames, dot_range_m=dot_range_m, dot_t_s=dot_t_s)
    memory, ekf_lost = _watch_vision(memory, inputs, config)
    command: Command | None = None
    speed = math.nan
    if memory.mode == "autonomous":
        memory, command, speed = _autonomous(memory, inputs, config, ekf_lost)
    status = NavStatus(t_s, memory.mode, memory.state, memory.reason, t_s - memory.entered_s, memory.yaw_command,
                       speed, before if memory.state != before else None, memory.transitions)
    return memory, command, status


def _autonomous(memory: NavMemory, inputs: NavInput, config: NavConfig,
                ekf_lost: bool) -> tuple[NavMemory, Command | None, float]:
    t_s, state = inputs.t_s, inputs.state
    flight = state.flight_state if state is not None else FlightState.UNKNOWN
    age = inputs.navdata_age_s
    S = NavState
    # failsafes first
    # (a take-off is what clears an emergency)
    if flight == FlightState.EMERGENCY and age < config.navdata_hover_s and memory.state != S.TAKE_OFF:
        return take_over(memory, t_s, "the drone is in emergency"), None, math.nan
    if age >= config.navdata_land_s:
        if memory.state != S.LAND:
            memory = _go(memory, S.LAND, f"navdata silent for {age:.1f} s", t_s)
    elif age >= config.navdata_hover_s:
        if memory.state not in (S.FAILSAFE, S.LAND):
            memory = _go(memory, S.FAILSAFE, f"navdata silent for {age:.1f} s: hover", t_s)
    elif memory.state == S.FAILSAFE:
        memory = _go(memory, S.HOVER, "navdata back", t_s)
    if (state is not None and age < config.navdata_hover_s and state.battery_percent < config.battery_land_percent
            and memory.state not in (S.LAND, S.TAKE_OFF)):
        memory = _go(memory, S.LAND, f"battery {state.battery_percent:.0f} % < {config.battery_land_percent:.0f} %", t_s)

    elapsed = t_s - memory.entered_s
    if memory.state in (S.TAKE_OFF, S.LAND, S.FAILSAFE):
        if not memory.entry_sent:
            once = {S.TAKE_OFF: TakeOff(), S.LAND: Land(), S.FAILSAFE: Hover()}[memory.state]
            return dataclasses.replace(memory, entry_sent=True), once, math.nan
        if memory.state == S.TAKE_OFF and flight in IN_THE_AIR:
            memory = _go(memory, S.ACQUIRE_TARGET, "airborne: facing the target", t_s)
        else:
            return memory, None, math.nan
    if memory.state == S.ACQUIRE_TARGET:
        if inputs.ekf is not None and inputs.ekf.target_acquired:
            memory = _go(memory, S.HOVER, "target acquired: the EKF has its scale", t_s)
        elif elapsed >= config.acquire_max_s:
            memory = _go(memory, S.HOVER, f"no target within {config.acquire_max_s:.0f} s", t_s)
        else:
            return memory, hold(state, 0.0, 0.0, config), 0.0
    if memory.state == S.HOVER:
        if t_s - memory.entered_s >= config.hover_s:
            memory = _go(memory, S.SEARCH, "hovered: turning clockwise for a path", t_s, turn_sign=-1.0)
        else:
            return memory, hold(state, 0.0, 0.0, config), 0.0
    if memory.state == S.SEARCH:
        if t_s - memory.entered_s >= config.search_max_s:
            return _go(memory, S.LAND, f"no path in {config.search_max_s:.0f} s of search", t_s), None, math.nan
        memory, command, done = _turn(memory, inputs, config, config.search_yaw)
        if done is None:
            return memory, command, 0.0
        memory = _go(memory, S.FOLLOW_CORRIDOR, done, t_s)
    if memory.state == S.FOLLOW_CORRIDOR:
        lost = _vision_lost(memory, inputs, config, ekf_lost)
        if lost is not None:
            return _go(memory, S.HOVER, lost, t_s, few_features_since_s=math.nan), hold(state, 0.0, 0.0, config), 0.0
        close = too_close(memory, inputs, config)
        if close is None:
            cruise = cruise_mps(memory, config)
            return memory, hold(state, cruise, memory.yaw_command, config), cruise
        flow = inputs.flow
        less_flow_left = flow is not None and flow.omega < 0.0  # Ω < 0: the right side flows more
        side = "left" if less_flow_left else "right"
        memory = _go(memory, S.AVOID, f"{close}: stop, turn {side} (less flow)", t_s,
                     turn_sign=1.0 if less_flow_left else -1.0)
    # avoid
    if t_s - memory.entered_s >= config.search_max_s:
        return _go(memory, S.LAND, f"no way out in {config.search_max_s:.0f} s of turning", t_s), None, math.nan
    if not memory.braked:
        v_x = 0.0 if state is None else float(np.asarray(state.velocity_mps, dtype=float)[0])
        if not abs(v_x) < config.stopped_mps:
            return memory, hold(state, 0.0, 0.0, config), 0.0
        memory = dataclasses.replace(memory, braked=True)
    memory, command, done = _turn(memory, inputs, config, config.search_yaw)
    if done is None:
        return memory, command, 0.0
    memory = _go(memory, S.FOLLOW_CORRIDOR, done, t_s)
    cruise = cruise_mps(memory, config)
    return memory, hold(state, cruise, memory.yaw_command, config), cruise


class Autopilot:
    """The strategy's memory between ticks, and the mode that belongs to it.

    Args:
        config: gains, thresholds, failsafes.
    """

    def __init__(self, config: NavConfig) -> None:
        self.config = config
        self.memory = NavMemory()
        self.status = NavStatus(0.0, "manual", NavState.MANUAL, self.memory.reason, 0.0, 0.0, math.nan, None, 0)
        self._stepped_state = NavState.MANUAL  # the state the last step reported

    @property
    def mode(self) -> str:
        return self.memory.mode

    def engage(self, t_s: float, state: DroneState | None) -> None:
        self.memory = engage(self.memory, t_s, state)
        self._show(t_s)

    def take_over(self, t_s: float, reason: str) -> None:
        self.memory = take_over(self.memory, t_s, reason)
        self._show(t_s)

    def _show(self, t_s: float) -> None:
        """The status says at once what the mode change did (the next step says it again, as a change)."""
        m = self.memory
        self.status = dataclasses.replace(self.status, t_s=t_s, mode=m.mode, state=m.state, reason=m.reason,
                                          state_s=0.0, previous=None, transitions=m.transitions)

    def step(self, inputs: NavInput) -> Command | None:
        """One control tick (:func:`nav_step`); the command to send now, or ``None``. The status's
        ``previous`` is against the last step's, so that a change between steps (the operator
        taking over) is reported as one."""
        self.memory, command, status = nav_step(self.memory, inputs, self.config)
        previous = self._stepped_state if status.state != self._stepped_state else None
        self.status = dataclasses.replace(status, previous=previous)
        self._stepped_state = status.state
        return command


__all__ = ["Autopilot", "MODES", "NavInput", "NavMemory", "NavState", "NavStatus", "engage", "hold", "nav_step",
           "path_clear", "take_over", "too_close", "trusted", "wall_near"]
