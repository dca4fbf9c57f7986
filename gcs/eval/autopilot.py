"""``gcs eval --autopilot``: the paper's navigation strategy flown in closed loop, in lock-step.

The simulated AR.Drone runs through :class:`gcs.sim.firmware.Lockstep` (the station's own protocol
code) and every frame through the station's :class:`gcs.pipeline.Pipeline`; the autopilot
(:mod:`gcs.nav.autopilot`) is stepped every ``NavConfig.control_period_s`` of simulated time on
the newest snapshot, the newest navdata and the navdata's age, and its commands go to the drone.
Nothing here looks at the truth to fly: the truth only scores the flight. A run reports whether
the drone touched anything (``collision``), the distance flown and its mean speed, the smallest
clearance between the drone's centre and a wall or obstacle (floor and ceiling aside: altitude is
held), the time spent in each state, the state changes with their reasons, and the EKF's drift
over the flight (:func:`gcs.eval.scoring.report` on the same rows as ``gcs eval``).

The navdata can be cut from a time on (``cut_navdata_s``): from then the station is handed none of
what the decoder makes of the navdata (no state, no IMU sample; the video goes on), as when the
WiFi drops its datagrams, so that the failsafes are tried in the closed loop.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from gcs.config import Config
from gcs.errors import EvalError
from gcs.eval import metrics
from gcs.eval.pilot import start_placement
from gcs.eval.scoring import EkfRow, Recorder, report
from gcs.messages import ChannelHealth, LinkHealth, Snapshot
from gcs.nav.autopilot import Autopilot, NavInput, NavState
from gcs.pipeline import Pipeline
from gcs.sim.firmware import Lockstep, SimDrone
from gcs.sim.world import World

DEFAULT_DURATION_S = 120.0
_NOT_WALLS = ("floor", "ceiling")


def walls_of(world: World) -> World:
    """The world without its floor and ceiling: what a clearance is measured to."""
    return dataclasses.replace(world, surfaces=tuple(s for s in world.surfaces if s.name not in _NOT_WALLS))


def fly_autopilot(config: Config, scenario: str, seed: int, duration_s: float, *, laser: bool = True,
                  estimate: bool = True, cut_navdata_s: float | None = None) -> dict:
    """Fly one autonomous run in lock-step (module doc) and report it.

    Args:
        config: every option; ``config.nav`` is the autopilot's.
        scenario, seed: the simulator's world.
        duration_s: simulated time from the autopilot's engagement on the ground [s], > 0.
        laser: False flies on the flow alone (``NavConfig.use_laser`` off).
        estimate: False skips the estimators (quick tuning runs only: no EKF, so no target
            acquisition and no drift figures).
        cut_navdata_s: from this simulated time on, no navdata reaches the station.

    Returns:
        The report (module doc): ``collision``, ``distance_m``, ``mean_speed_mps``,
        ``min_clearance_m``, ``time_in_state_s``, ``transitions``, ``ekf`` (drift and the rest of
        ``gcs eval``'s figures, ``None`` without the estimators), and the flight's ``track``
        (time, truth position, state) only when asked by the caller through :func:`fly_track`.

    Raises:
        EvalError: a non-positive duration.
        SimError: an unknown scenario.
    """
    return _fly(config, scenario, seed, duration_s, laser, estimate, cut_navdata_s)[0]


def fly_track(config: Config, scenario: str, seed: int, duration_s: float, *, laser: bool = True,
              estimate: bool = True, cut_navdata_s: float | None = None) -> tuple[dict, list[tuple]]:
    """:func:`fly_autopilot` and the flight's ticks: ``(t_s, command, status, truth, laser)`` for
    each control tick (for tests that look at what happened when)."""
    return _fly(config, scenario, seed, duration_s, laser, estimate, cut_navdata_s, keep_ticks=True)


def _fly(config: Config, scenario: str, seed: int, duration_s: float, laser: bool, estimate: bool,
         cut_navdata_s: float | None, keep_ticks: bool = False) -> tuple[dict, list[tuple]]:
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise EvalError(f"duration must be a positive number of seconds, got {duration_s!r}")
    started = time.perf_counter()
    nav = dataclasses.replace(config.nav, use_laser=laser)
    config = dataclasses.replace(config, nav=nav)
    drone = SimDrone(config, scenario, seed)
    walls = walls_of(drone.world)
    start = start_placement(config, drone.seed)
    target_W = metrics.apply_alignment(drone.world.target_corners_W, *start[:2])
    lockstep = Lockstep(drone, video=True)
    pipeline = Pipeline(config, target_corners_W=target_W, estimate=estimate)
    autopilot = Autopilot(nav)
    recorder = Recorder()
    ticks_per_control = max(1, round(nav.control_period_s / 0.005))
    time_in_state: dict[str, float] = {}
    transitions: list[dict] = []
    ticks: list[tuple] = []
    latest: Snapshot | None = None
    state = truth = None
    last_navdata_s = -math.inf
    min_clearance = math.inf
    distance = 0.0
    previous_p = None
    collision_s = None
    autopilot.engage(0.0, None)
    for k, step in enumerate(lockstep.run(duration_s)):
        cut = cut_navdata_s is not None and step.t_s >= cut_navdata_s
        if step.state is not None:
            truth = step.state.truth
            if not cut:
                state, last_navdata_s = step.state, step.t_s
                pipeline.feed_state(step.state)
        if step.imu is not None and not cut:
            pipeline.feed_imu(step.imu)
        if step.frame is not None:
            snapshot = pipeline.feed_frame(step.frame)
            if snapshot is not None:
                latest = snapshot
                if estimate and snapshot.state is not None and snapshot.state.truth is not None:
                    recorder.add(snapshot.t_s, snapshot.state.truth, snapshot.dead_reckoning,
                                 None if snapshot.ekf is None else EkfRow.of(snapshot.ekf), snapshot.estimator_ms,
                                 snapshot.estimator_cpu_ms)
        if truth is not None:
            p = np.asarray(truth.p_B_in_W_m, dtype=float)
            if truth.p_B_in_W_m[2] > 0.3:  # in the air: the walls' clearance
                min_clearance = min(min_clearance, walls.distance_to_surfaces(p))
            if previous_p is not None:
                distance += float(np.linalg.norm(p[:2] - previous_p[:2]))
            previous_p = p
            if truth.collided and collision_s is None:
                collision_s = step.t_s
        if k % ticks_per_control:
            continue
        health = LinkHealth(connected=step.t_s - last_navdata_s < config.ardrone.navdata_timeout_s,
                            navdata=ChannelHealth(age_s=step.t_s - last_navdata_s))
        command = autopilot.step(NavInput.of(step.t_s, state, health, latest, latest))
        status = autopilot.status
        time_in_state[status.state.value] = time_in_state.get(status.state.value, 0.0) + nav.control_period_s
        if status.previous is not None:
            transitions.append({"t_s": round(step.t_s, 3), "from": status.previous.value, "to": status.state.value,
                                "reason": status.reason})
        if command is not None:
            lockstep.send(command)
        if keep_ticks:
            ticks.append((step.t_s, command, status, truth, None if latest is None else latest.laser))
    flown_s = max(sum(v for k, v in time_in_state.items() if k not in (NavState.TAKE_OFF.value,)), 1e-9)
    ekf = None
    if estimate and recorder.rows["t"]:
        run = recorder.run(drone.scenario, drone.seed, duration_s, time.perf_counter() - started, start, legs=0,
                           cruise_mps=nav.cruise_mps)
        ekf = report(run)["ekf"]
    result = {
        "scenario": drone.scenario,
        "seed": drone.seed,
        "duration_s": duration_s,
        "laser": laser,
        "estimators": estimate,
        "collision": collision_s is not None,
        "collision_s": collision_s,
        "distance_m": round(distance, 3),
        "mean_speed_mps": round(distance / flown_s, 4),
        "min_clearance_m": round(min_clearance, 3) if math.isfinite(min_clearance) else None,
        "time_in_state_s": {k: round(v, 2) for k, v in time_in_state.items()},
        "transitions": transitions,
        "ekf": ekf,
        "wall_s": round(time.perf_counter() - started, 2),
    }
    return result, ticks


__all__ = ["DEFAULT_DURATION_S", "fly_autopilot", "fly_track", "walls_of"]
