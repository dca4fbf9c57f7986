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

Over scenarios × seeds × sensor sets (:func:`autopilot_table`) the runs go to worker processes, or,
with ``--ray``, to Ray tasks (a local Ray, or a cluster by address); Ray is an optional extra
(``pip install 'gcs[ray]'``), imported only when asked for.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

from gcs.config import Config
from gcs.errors import EvalError
from gcs.eval import metrics
from gcs.eval.laser import LaserScore, print_laser
from gcs.eval.laser import figures as finder_figures
from gcs.eval.laser import summarize as summarize_laser
from gcs.eval.pilot import start_placement
from gcs.eval.scoring import EkfRow, Recorder, report
from gcs.messages import ChannelHealth, Command, LinkHealth, Snapshot
from gcs.nav.autopilot import Autopilot, NavInput, NavState
from gcs.pipeline import Pipeline
from gcs.sim.firmware import Lockstep, SimDrone
from gcs.sim.world import World
from gcs.vision.laser import RangeFinder

DEFAULT_DURATION_S = 120.0
_NOT_WALLS = ("floor", "ceiling")


def walls_of(world: World) -> World:
    """The world without its floor and ceiling: what a clearance is measured to."""
    return dataclasses.replace(world, surfaces=tuple(s for s in world.surfaces if s.name not in _NOT_WALLS))


class FlightScore:
    """A flight's figures as it goes, the same for a lock-step flight and a live one: the truth's
    horizontal path, its clearance to the walls in the air (``walls``: :func:`walls_of`), the first
    touch, the time in each state and the changes of state (:meth:`figures`)."""

    def __init__(self, walls: World) -> None:
        self._walls = walls
        self._time_in_state: dict[str, float] = {}
        self.transitions: list[dict] = []
        self._distance_m = 0.0
        self._min_clearance_m = math.inf
        self._previous_p: np.ndarray | None = None
        self._collision_s: float | None = None

    def truth(self, t_s: float, p_B_in_W_m, collided: bool) -> None:
        """The true position [m] at ``t_s`` and whether the body has touched anything."""
        p = np.asarray(p_B_in_W_m, dtype=float)
        if p[2] > 0.3:  # in the air: the walls' clearance
            self._min_clearance_m = min(self._min_clearance_m, self._walls.distance_to_surfaces(p))
        if self._previous_p is not None:
            self._distance_m += float(np.linalg.norm(p[:2] - self._previous_p[:2]))
        self._previous_p = p
        if collided and self._collision_s is None:
            self._collision_s = t_s

    def in_state(self, state: str, seconds: float) -> None:
        self._time_in_state[state] = self._time_in_state.get(state, 0.0) + seconds

    def change(self, t_s: float, previous: str, state: str, reason: str) -> None:
        self.transitions.append({"t_s": round(t_s, 3), "from": previous, "to": state, "reason": reason})

    def figures(self) -> dict:
        """``collision``, ``collision_s``, ``distance_m``, ``mean_speed_mps`` (over the mission: from
        the take-off's end until the autopilot lets go, a crash or EMERGENCY), ``min_clearance_m``,
        ``time_in_state_s``, ``transitions``."""
        flown_s = max(sum(v for k, v in self._time_in_state.items() if k not in (NavState.TAKE_OFF, NavState.MANUAL)),
                      1e-9)
        return {
            "collision": self._collision_s is not None,
            "collision_s": None if self._collision_s is None else round(self._collision_s, 3),
            "distance_m": round(self._distance_m, 3),
            "mean_speed_mps": round(self._distance_m / flown_s, 4),
            "min_clearance_m": round(self._min_clearance_m, 3) if math.isfinite(self._min_clearance_m) else None,
            "time_in_state_s": {k: round(v, 2) for k, v in self._time_in_state.items()},
            "transitions": self.transitions,
        }


def fly_autopilot(config: Config, scenario: str, seed: int, duration_s: float, *, laser: bool = True,
                  estimate: bool = True, cut_navdata_s: float | None = None, laser_truth: bool = False) -> dict:
    """Fly one autonomous run in lock-step (module doc) and report it.

    Args:
        config: every option; ``config.nav`` is the autopilot's.
        scenario, seed: the simulator's world.
        duration_s: simulated time from the autopilot's engagement on the ground [s], > 0.
        laser: False flies on the flow alone (``NavConfig.use_laser`` off).
        estimate: False skips the estimators (quick tuning runs only: no EKF, so no target
            acquisition and no drift figures).
        cut_navdata_s: from this simulated time on, no navdata reaches the station.
        laser_truth: the autopilot flies on the simulator's true dot (a perfect finder, with the
            station's calibration and range filter) instead of the station's finder, which still
            reads every frame and is scored: the frames are then the same whatever the finder.

    Returns:
        The report (module doc): ``collision``, ``distance_m``, ``mean_speed_mps``,
        ``min_clearance_m``, ``time_in_state_s``, ``transitions``, ``ekf`` (drift and the rest of
        ``gcs eval``'s figures, ``None`` without the estimators), ``laser_counts`` (the station's
        finder against the truth's dot on every frame: :class:`gcs.eval.laser.LaserScore`), and
        the flight's ``track`` (time, truth position, state) only when asked by the caller
        through :func:`fly_track`.

    Raises:
        EvalError: a non-positive duration.
        SimError: an unknown scenario.
    """
    return _fly(config, scenario, seed, duration_s, laser, estimate, cut_navdata_s, laser_truth=laser_truth)[0]


def fly_track(config: Config, scenario: str, seed: int, duration_s: float, *, laser: bool = True,
              estimate: bool = True, cut_navdata_s: float | None = None,
              operator: Sequence[tuple[float, Command]] = ()) -> tuple[dict, list[tuple]]:
    """:func:`fly_autopilot` and the flight's ticks: ``(t_s, command, status, truth, laser, state)``
    for each control tick (for tests that look at what happened when).

    Args:
        operator: ``(t_s, command)`` the operator sends during the flight: at the first simulator
            step from ``t_s`` on, it takes the drone from the autopilot and goes to the drone, as
            the station's command path does.
    """
    return _fly(config, scenario, seed, duration_s, laser, estimate, cut_navdata_s, keep_ticks=True,
                operator=operator)


def _fly(config: Config, scenario: str, seed: int, duration_s: float, laser: bool, estimate: bool,
         cut_navdata_s: float | None, keep_ticks: bool = False,
         operator: Sequence[tuple[float, Command]] = (), laser_truth: bool = False) -> tuple[dict, list[tuple]]:
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise EvalError(f"duration must be a positive number of seconds, got {duration_s!r}")
    started = time.perf_counter()
    nav = dataclasses.replace(config.nav, use_laser=laser)
    config = dataclasses.replace(config, nav=nav)
    drone = SimDrone(config, scenario, seed)
    score = FlightScore(walls_of(drone.world))
    start = start_placement(config, drone.seed)
    target_W = metrics.apply_alignment(drone.world.target_corners_W, *start[:2])
    lockstep = Lockstep(drone, video=True)
    pipeline = Pipeline(config, target_corners_W=target_W, estimate=estimate)
    autopilot = Autopilot(nav)
    recorder = Recorder()
    laser_score = LaserScore()
    perfect_finder = RangeFinder(config.camera, config.laser, config.laser_finder) if laser_truth else None
    ticks_per_control = max(1, round(nav.control_period_s / 0.005))
    ticks: list[tuple] = []
    latest: Snapshot | None = None
    state = truth = None
    last_navdata_s = -math.inf
    autopilot.engage(0.0, None)
    from_operator = sorted(operator, key=lambda event: event[0])
    for k, step in enumerate(lockstep.run(duration_s)):
        while from_operator and step.t_s >= from_operator[0][0]:
            _, command = from_operator.pop(0)
            autopilot.take_over(step.t_s, f"the operator took over: {type(command).__name__}")
            lockstep.send(command)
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
            if snapshot is not None and step.render is not None:
                laser_score.add(step.render.laser_pixel, step.render.laser_range_m, snapshot.laser)
                if perfect_finder is not None:
                    pixel = step.render.laser_pixel
                    snapshot = dataclasses.replace(snapshot, laser=perfect_finder.read(
                        pixel, "" if pixel is not None else "no dot", snapshot.t_s))
            if snapshot is not None:
                latest = snapshot
                if estimate and snapshot.state is not None and snapshot.state.truth is not None:
                    recorder.add(snapshot.t_s, snapshot.state.truth, snapshot.dead_reckoning,
                                 None if snapshot.ekf is None else EkfRow.of(snapshot.ekf), snapshot.estimator_ms,
                                 snapshot.estimator_cpu_ms)
        if truth is not None:
            score.truth(step.t_s, truth.p_B_in_W_m, truth.collided)
        if k % ticks_per_control:
            continue
        health = LinkHealth(connected=step.t_s - last_navdata_s < config.ardrone.navdata_timeout_s,
                            navdata=ChannelHealth(age_s=step.t_s - last_navdata_s))
        command = autopilot.step(NavInput.of(step.t_s, state, health, latest, latest))
        status = autopilot.status
        score.in_state(status.state.value, nav.control_period_s)
        if status.previous is not None:
            score.change(step.t_s, status.previous.value, status.state.value, status.reason)
        if command is not None:
            lockstep.send(command)
        if keep_ticks:
            ticks.append((step.t_s, command, status, truth, None if latest is None else latest.laser, state))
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
        **score.figures(),
        "ekf": ekf,
        "laser_truth": laser_truth,
        "laser_counts": laser_score.counts(),
        "wall_s": round(time.perf_counter() - started, 2),
    }
    return result, ticks


SENSORS = {"flow+laser": True, "flow": False}  # a sensor set's name → the laser is on


def parse_sensors(text: str) -> list[bool]:
    """``--sensors``: ``flow+laser``, ``flow`` (the laser disabled) or ``both``; laser on/off per set."""
    text = str(text).strip()
    if text == "both":
        return [True, False]
    if text not in SENSORS:
        raise EvalError(f"--sensors: expected flow+laser, flow or both, got {text!r}")
    return [SENSORS[text]]


def _sensor_name(laser: bool) -> str:
    return "flow+laser" if laser else "flow"


def summarize_flights(runs: list[dict]) -> dict:
    """Per sensor set: flights, collisions, the share without one, mean speed (the mean of the
    flights' mean speeds), mean distance; and the same per scenario (the dead end's featureless
    wall on its own)."""
    def figures(group: list[dict]) -> dict:
        n = len(group)
        collisions = sum(1 for r in group if r["collision"])
        return {"flights": n, "collisions": collisions,
                "no_collision_percent": round(100.0 * (n - collisions) / n, 1) if n else None,
                "mean_speed_mps": round(float(np.mean([r["mean_speed_mps"] for r in group])), 3) if n else None,
                "mean_distance_m": round(float(np.mean([r["distance_m"] for r in group])), 2) if n else None}

    summary: dict = {}
    for laser in (True, False):
        group = [r for r in runs if r["laser"] == laser]
        if not group:
            continue
        entry = figures(group)
        entry["per_scenario"] = {name: figures([r for r in group if r["scenario"] == name])
                                 for name in dict.fromkeys(r["scenario"] for r in group)}
        summary[_sensor_name(laser)] = entry
    return summary


def _fly_one(config: Config, scenario: str, seed: int, duration_s: float, laser: bool, estimate: bool,
             laser_truth: bool = False) -> dict:
    """One run of a table (module level, so that a worker process or a Ray task can run it)."""
    result = fly_autopilot(config, scenario, seed, duration_s, laser=laser, estimate=estimate, laser_truth=laser_truth)
    result.pop("transitions")  # the table keeps the figures; one run's story is in its own report
    return result


def _ray_runner(address: str | None) -> Callable:
    """Ray tasks of :func:`_fly_one`, on a local Ray (``address`` ``None``) or a cluster."""
    try:
        import ray  # noqa: PLC0415  (an optional extra: only when asked for)
    except ImportError:
        raise EvalError("--ray needs Ray, which is not installed: pip install 'gcs[ray]' (or run without --ray: "
                        "worker processes)") from None
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    return ray.remote(num_cpus=1)(_fly_one)


def autopilot_table(config: Config, scenarios: list[str], seeds: list[int], duration_s: float,
                    sensors: list[bool], *, jobs: int = 1, estimate: bool = True, ray_address: str | None = None,
                    use_ray: bool = False, progress: Callable[[int, int, dict], None] | None = None,
                    laser_truth: bool = False) -> dict:
    """Every scenario × seed × sensor set flown (:func:`fly_autopilot`), ``jobs`` at a time in
    worker processes, or as Ray tasks with ``use_ray``; ``{"runs": [...], "summary": ...,
    "laser": ...}`` (:func:`summarize_flights`, and the range finder's figures against the truth,
    :func:`gcs.eval.laser.summarize`, each run's counts replaced by its figures, ``laser_finder``),
    the runs in the order asked for."""
    work = [(scenario, seed, laser) for laser in sensors for scenario in scenarios for seed in seeds]
    results: list[dict | None] = [None] * len(work)
    if use_ray:
        task = _ray_runner(ray_address)
        import ray  # noqa: PLC0415  (there: _ray_runner checked it)

        pending = {task.remote(config, scenario, seed, duration_s, laser, estimate, laser_truth): i
                   for i, (scenario, seed, laser) in enumerate(work)}
        done = 0
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ready[0])
            results[i] = ray.get(ready[0])
            done += 1
            if progress:
                progress(done, len(work), results[i])
    elif jobs <= 1:
        for i, (scenario, seed, laser) in enumerate(work):
            results[i] = _fly_one(config, scenario, seed, duration_s, laser, estimate, laser_truth)
            if progress:
                progress(i + 1, len(work), results[i])
    else:
        import multiprocessing  # noqa: PLC0415
        from concurrent.futures import ProcessPoolExecutor, as_completed  # noqa: PLC0415

        # spawn, not fork: a forked child of a process with threads (OpenCV's) can hang
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_fly_one, config, scenario, seed, duration_s, laser, estimate, laser_truth): i
                       for i, (scenario, seed, laser) in enumerate(work)}
            for done, future in enumerate(as_completed(futures), start=1):
                results[futures[future]] = future.result()
                if progress:
                    progress(done, len(work), results[futures[future]])
    runs = [r for r in results if r is not None]
    return {"duration_s": duration_s, "runs": runs, "summary": summarize_flights(runs),
            "laser": laser_figures(runs)}


def laser_figures(runs: list[dict]) -> dict:
    """The finder's figures over ``runs`` (:func:`gcs.eval.laser.summarize`), each run's
    ``laser_counts`` replaced by its own figures (``laser_finder``), in place."""
    summary = summarize_laser(runs)
    for run in runs:
        counts = run.pop("laser_counts", None)
        if counts is not None:
            run["laser_finder"] = finder_figures(counts)
    return summary


def print_flights(result: dict) -> None:
    """The table of autonomous flights (one row per flight) and its summary, as Markdown."""
    print("| scenario | seed | sensors | collision | distance [m] | mean speed [m/s] | min clearance [m] |")
    print("|---|---|---|---|---|---|---|")
    for r in result["runs"]:
        clearance = "–" if r["min_clearance_m"] is None else f"{r['min_clearance_m']:.2f}"
        print(f"| {r['scenario']} | {r['seed']} | {_sensor_name(r['laser'])} | {'yes' if r['collision'] else 'no'} "
              f"| {r['distance_m']:.1f} | {r['mean_speed_mps']:.2f} | {clearance} |")
    print()
    print("| sensors | scenario | flights | without collision [%] | mean speed [m/s] |")
    print("|---|---|---|---|---|")
    for name, entry in result["summary"].items():
        for scenario, e in entry["per_scenario"].items():
            print(f"| {name} | {scenario} | {e['flights']} | {e['no_collision_percent']} | {e['mean_speed_mps']} |")
        print(f"| {name} | **all** | {entry['flights']} | **{entry['no_collision_percent']}** "
              f"| **{entry['mean_speed_mps']}** |")


def main(args: argparse.Namespace, config: Config) -> int:
    """``gcs eval --autopilot``: one flight's report, or the table of several (``--json``: one
    JSON object). ``gcs eval --laser``: the same flights flown on the truth's dot, and the range
    finder's table against the truth (:mod:`gcs.eval.laser`)."""
    from gcs.eval.run import parse_scenarios, parse_seeds  # noqa: PLC0415

    if args.plot or args.tum or args.record or args.no_target:
        raise EvalError("--autopilot and --laser report their own figures: no --plot, --tum, --record or --no-target")
    laser_truth = bool(getattr(args, "laser", False))
    duration = DEFAULT_DURATION_S if args.duration is None else args.duration
    if not (math.isfinite(duration) and duration > 0):
        raise EvalError(f"--duration: expected a positive number of seconds, got {duration!r}")
    scenarios = parse_scenarios(args.scenario) if args.scenario else [config.sim.scenario]
    seeds = parse_seeds(args.seed) if args.seed is not None else [config.sim.seed]
    sensors = parse_sensors(args.sensors)
    if laser_truth and sensors != [True]:
        raise EvalError("--laser flies on the laser: --sensors flow+laser only")
    use_ray = args.ray is not None
    if len(scenarios) * len(seeds) * len(sensors) == 1 and not use_ray:
        result = fly_autopilot(config, scenarios[0], seeds[0], duration, laser=sensors[0],
                               estimate=not args.no_estimators, laser_truth=laser_truth)
        table = {"runs": [result], "summary": summarize_flights([result])}
        table["laser"] = laser_figures(table["runs"])
        if args.json:
            print(json.dumps(result))
        elif laser_truth:
            print_laser(table["laser"])
        else:
            print_flights(table)
            for t in result["transitions"]:
                print(f"{t['t_s']:8.2f} s  {t['from']} → {t['to']}: {t['reason']}")
        return 0
    jobs = args.jobs if args.jobs is not None else min(len(scenarios) * len(seeds) * len(sensors), os.cpu_count() or 1)
    if jobs < 1:
        raise EvalError(f"--jobs: expected at least 1, got {jobs}")

    def progress(done: int, total: int, r: dict) -> None:
        print(f"[{done}/{total}] {r['scenario']} seed {r['seed']} {_sensor_name(r['laser'])}: "
              f"{'COLLISION' if r['collision'] else 'no collision'}, {r['distance_m']:.1f} m at "
              f"{r['mean_speed_mps']:.2f} m/s ({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)

    address = None if args.ray in (None, "local") else args.ray
    result = autopilot_table(config, scenarios, seeds, duration, sensors, jobs=jobs, estimate=not args.no_estimators,
                             ray_address=address, use_ray=use_ray, progress=progress, laser_truth=laser_truth)
    if args.json:
        print(json.dumps(result))
    elif laser_truth:
        print_laser(result["laser"])
    else:
        print_flights(result)
    return 0


__all__ = ["DEFAULT_DURATION_S", "SENSORS", "FlightScore", "autopilot_table", "fly_autopilot", "fly_track",
           "laser_figures", "main", "parse_sensors", "summarize_flights", "walls_of"]
