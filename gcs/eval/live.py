"""``gcs eval --live``: fly ``gcs serve`` as an operator does, and score it as lock-step eval does.

A real ``gcs serve`` on its simulated drone runs in a subprocess, in real time (:class:`ServeProcess`).
The harness connects as an operator's browser would: the telemetry WebSocket, ``viewers`` video
WebSockets that draw nothing, and ``/api/status`` polled at ``poll_hz``. It waits ``wait_s`` on
the ground, takes off over REST, hovers until the EKF has the known target (at most
``PilotConfig.hover_max_s``), then flies the scenario's free path with the lock-step evaluation's
pilot (:class:`gcs.eval.run.PathPilot`) on the simulator's truth as the telemetry gives it,
``command_hz`` ``POST /api/commands/move`` a second, each lasting a little longer than the gap to
the next (a harness that dies leaves a hovering drone). After ``duration_s`` from the take-off
command it lands.

With ``autopilot`` the harness flies nothing itself: it switches the station to autonomous
(``POST /api/mode``, which takes off) and watches, as an operator who engaged the autopilot does,
until ``duration_s`` has passed or the drone touched something; then it takes the drone back
(manual) and lands. The flight is scored as ``gcs eval --autopilot`` scores a lock-step one
(:func:`autopilot_live_report`: collision, distance, mean speed, clearance, time per state, the
state changes and their reasons, from the telemetry's truth and ``nav``), beside the same EKF and
station figures.

Every telemetry message gives one row (truth, IMU-only and EKF at one frame's time, the EKF's
status and phase), scored by :func:`gcs.eval.run.report` like a lock-step run, plus what only the
live station shows: frames that arrived and went through each stage (from the status counters over
the flight), the estimators' rate, frame-to-JPEG latency, CPU per process (station, simulator,
estimator process, from ``/proc``), and the EKF positions that lie beyond a wall from the truth.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import os
import statistics
import sys
import time

import httpx
import numpy as np
import websockets

from gcs.config import Config
from gcs.errors import EvalError
from gcs.eval import metrics
from gcs.eval.autopilot import FlightScore, parse_sensors, print_flights, summarize_flights, walls_of
from gcs.eval.pilot import PathPilot, PilotConfig, cruise_speed_mps
from gcs.eval.scoring import EkfRow, EvalRun, Recorder, report
from gcs.eval.station import ServeProcess
from gcs.link.faults import parse_fault_spec
from gcs.messages import PoseEstimate, SimTruth
from gcs.sim.world import World, make_world

log = logging.getLogger(__name__)

CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")
TELEMETRY_TIMEOUT_S = 5.0
# A station on a machine that other work oversubscribes (load average 15 on 2 cores) took over a
# minute to start: one slow start must not end a table of flights.
START_TIMEOUT_S = 180.0


@dataclasses.dataclass(frozen=True)
class LiveOptions:
    """One live flight.

    Attributes:
        scenario, seed: the simulated world.
        duration_s: wall-clock seconds from the take-off command to the landing command [s].
        wait_s: seconds on the ground before the take-off [s].
        viewers: video WebSocket viewers connected throughout.
        poll_hz: ``/api/status`` polls per second.
        command_hz: pilot commands per second.
        pilot: the pilot's gains and hover times.
        link_faults: the station flies through a fault-injecting relay with this SPEC
            (:mod:`gcs.link.faults`), or ``None``.
        autopilot: the station's autopilot flies (module docstring), not the harness's pilot.
        laser: with ``autopilot``, False flies on the flow alone (``[nav] use_laser``).
        ideal: the station's simulated drone is exactly the filter's model; False flies the seed's
            real-drone plant with the EKF on the calibration drawn round it (``gcs serve --plant
            SEED``, the lock-step evaluation's world for the seed: :func:`gcs.sim.perturb.plant_world`).
    """

    scenario: str = "corridor"
    seed: int = 0
    duration_s: float = 15.0
    wait_s: float = 0.0
    viewers: int = 1
    poll_hz: float = 10.0
    command_hz: float = 10.0
    pilot: PilotConfig = dataclasses.field(default_factory=PilotConfig)
    link_faults: str | None = None
    autopilot: bool = False
    laser: bool = True
    ideal: bool = True


# ------------------------------------------------------------------------------------------------
# From telemetry to rows


def _truth(message: dict) -> SimTruth | None:
    truth = message["pose"]["truth"]
    if truth is None:
        return None
    return SimTruth(message["pose"]["t_s"], np.array(truth["p_B_in_W_m"], dtype=float), np.array(truth["q_WB"], dtype=float),
                    np.array(truth["v_B_in_W_mps"], dtype=float), math.nan, bool(truth["collided"]))


def _imu(message: dict) -> PoseEstimate | None:
    imu = message["pose"]["imu"]
    if imu is None:
        return None
    nan = np.full(3, np.nan)
    return PoseEstimate(message["pose"]["t_s"], np.array(imu["p_B_in_W_m"], dtype=float), np.array(imu["q_WB"], dtype=float),
                        nan)


def _ekf(message: dict) -> EkfRow | None:
    ekf = message["pose"]["ekf"]
    if ekf is None:
        return None
    return EkfRow(np.array(ekf["p_B_in_W_m"], dtype=float), np.array(ekf["q_WB"], dtype=float),
                  np.array(ekf["pose_covariance"], dtype=float), int(ekf["in_view"]), bool(ekf["vision_ok"]),
                  ekf["status"], ekf["phase"], bool(ekf["target_acquired"]))


def beyond_walls(world: World, truth_p: np.ndarray, estimate_p: np.ndarray, margin_m: float = 0.05) -> np.ndarray:
    """(N,) bool: the estimate lies on the other side of a surface from the truth (a wall, the floor,
    the ceiling between them), i.e. outside the room the drone is in. NaN rows are False."""
    ok = np.all(np.isfinite(estimate_p), axis=1)
    out = np.zeros(len(truth_p), dtype=bool)
    gap = estimate_p[ok] - truth_p[ok]
    distance = np.linalg.norm(gap, axis=1)
    far = distance > margin_m
    if far.any():
        hit = world.ray_cast(truth_p[ok][far], gap[far])
        crossed = np.zeros(int(ok.sum()), dtype=bool)
        crossed[np.flatnonzero(far)] = hit < distance[far] - margin_m
        out[np.flatnonzero(ok)] = crossed
    return out


def _cpu_s(pid: int | None) -> float | None:
    """CPU time (user + system) of a process so far [s], ``None`` if it is gone."""
    if pid is None:
        return None
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS_PER_S  # utime, stime (fields 14, 15)


# ------------------------------------------------------------------------------------------------
# The flight


@dataclasses.dataclass
class _Flight:
    messages: list[tuple[float, dict]] = dataclasses.field(default_factory=list)  # (received, telemetry)
    polls: list[tuple[float, float, dict]] = dataclasses.field(default_factory=list)  # (sent, answer s, status)
    frames: list[int] = dataclasses.field(default_factory=list)  # per viewer
    commands: int = 0
    refused: int = 0

    def latest(self) -> dict | None:
        return self.messages[-1][1] if self.messages else None


async def _telemetry(url: str, flight: _Flight) -> None:
    async with websockets.connect(url, max_size=2**22) as ws:
        async for text in ws:
            flight.messages.append((time.monotonic(), json.loads(text)))


async def _viewer(url: str, flight: _Flight, index: int) -> None:
    async with websockets.connect(url, max_size=2**23) as ws:
        async for _ in ws:
            flight.frames[index] += 1


async def _poll(api: httpx.AsyncClient, hz: float, flight: _Flight) -> None:
    while True:
        sent = time.monotonic()
        response = await api.get("/api/status")
        response.raise_for_status()
        flight.polls.append((sent, time.monotonic() - sent, response.json()))
        await asyncio.sleep(max(0.0, 1.0 / hz - (time.monotonic() - sent)))


async def _wait_for(flight: _Flight, predicate, timeout_s: float, what: str) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        latest = flight.latest()
        if latest is not None and predicate(latest):
            return latest
        if time.monotonic() > deadline:
            raise EvalError(f"the live station did not show {what} within {timeout_s:.0f} s")
        await asyncio.sleep(0.05)


async def _fly(station: ServeProcess, options: LiveOptions, config: Config, world: World) -> dict:
    """Connect, wait, take off, fly, land; the raw material of the report."""
    flight = _Flight(frames=[0] * options.viewers)
    query = "" if station.token is None else f"?token={station.token}"
    tasks = [asyncio.create_task(_telemetry(f"{station.ws_url}/ws/telemetry{query}", flight))]
    tasks += [asyncio.create_task(_viewer(f"{station.ws_url}/ws/video{query}", flight, k))
              for k in range(options.viewers)]
    async with httpx.AsyncClient(base_url=station.base_url, headers=station.headers(), timeout=5.0) as api:
        tasks.append(asyncio.create_task(_poll(api, options.poll_hz, flight)))

        async def post(path: str, body: dict | None = None) -> bool:
            response = await api.post(path, json=body)
            if response.status_code == 409:
                flight.refused += 1
                return False
            response.raise_for_status()
            return True

        try:
            await _wait_for(flight, lambda m: m["flight_state"] == "landed", TELEMETRY_TIMEOUT_S, "a landed drone")
            await asyncio.sleep(options.wait_s)
            status = (await api.get("/api/status")).json()
            pids = status["processes"]
            cpu0 = {name: _cpu_s(pid) for name, pid in pids.items()}
            frames0 = list(flight.frames)
            t_command = time.monotonic()
            if options.autopilot:
                t_end = await _watch_autopilot(flight, tasks, post, options.duration_s, t_command)
                legs, cruise_mps = 0, config.nav.cruise_mps
            else:
                t_end, legs, cruise_mps = await _fly_path(flight, tasks, post, options, config, world, t_command)
            cpu1 = {name: _cpu_s(pid) for name, pid in pids.items()}
            viewer_frames = [b - a for a, b in zip(frames0, flight.frames, strict=True)]
            if options.autopilot:
                await post("/api/mode", {"mode": "manual"})
            await post("/api/commands/land")
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    return {"flight": flight, "t_command": t_command, "t_end": t_end, "cpu0": cpu0, "cpu1": cpu1,
            "viewer_frames": viewer_frames, "legs": legs, "cruise_mps": cruise_mps}


async def _fly_path(flight: _Flight, tasks: list[asyncio.Task], post, options: LiveOptions, config: Config,
                    world: World, t_command: float) -> tuple[float, int, float]:
    """Take off and fly the scenario's free path with the lock-step pilot until ``duration_s`` from
    ``t_command``; the end's time, the legs flown and the cruise speed."""
    await post("/api/commands/takeoff")
    pilot = options.pilot
    navigator = PathPilot(world.path_W, pilot, config.drone.euler_angle_max_rad, config.dynamics.drag_per_s,
                          cruise_speed_mps(metrics.path_length_m(world.path_W), options.duration_s, pilot))
    hover_since: float | None = None
    acquired = False
    period = 1.0 / options.command_hz
    while time.monotonic() - t_command < options.duration_s:
        for task in tasks:
            if task.done():
                task.result()  # a connection failed: say why
        message = flight.latest()
        truth = _truth(message)
        acquired = acquired or bool(message["pose"]["ekf"] and message["pose"]["ekf"]["target_acquired"])
        if hover_since is None and message["flight_state"] == "hovering":
            hover_since = time.monotonic()
        hovered = -1.0 if hover_since is None else time.monotonic() - hover_since
        if truth is not None and truth.collided:
            await post("/api/commands/hover")
        elif truth is not None and (hovered >= pilot.hover_max_s or (hovered >= pilot.hover_s and acquired)):
            move = navigator.command(truth)
            flight.commands += 1
            await post("/api/commands/move", {"roll": move.roll, "pitch": move.pitch, "gaz": move.gaz,
                                              "yaw": move.yaw, "duration_s": 3.0 * period})
        await asyncio.sleep(period)
    return time.monotonic(), navigator.legs, navigator.cruise_mps


async def _watch_autopilot(flight: _Flight, tasks: list[asyncio.Task], post, duration_s: float,
                           t_command: float) -> float:
    """Engage the autopilot and watch until ``duration_s`` from ``t_command`` or a collision; the
    end's time."""
    if not await post("/api/mode", {"mode": "autonomous"}):
        raise EvalError("the station refused the autopilot (POST /api/mode answered 409)")
    while time.monotonic() - t_command < duration_s:
        for task in tasks:
            if task.done():
                task.result()  # a connection failed: say why
        truth = flight.latest()["pose"]["truth"]
        if truth is not None and truth["collided"]:
            break  # the drone is on the floor: the flight is over
        await asyncio.sleep(0.1)
    return time.monotonic()


def finite_median(values) -> float | None:
    """The median of the finite values, to 3 decimals; ``None`` when there are none."""
    values = [v for v in values if v is not None and math.isfinite(v)]
    return round(statistics.median(values), 3) if values else None


def _station_figures(raw: dict, camera_fps: float) -> dict:
    """What the status polls and /proc say about the flight window."""
    flight, t0, t1 = raw["flight"], raw["t_command"], raw["t_end"]
    polls = [(sent, answer, status) for sent, answer, status in flight.polls if t0 <= sent <= t1]
    if len(polls) < 2:
        raise EvalError(f"{len(polls)} status polls during the flight: the station is not answering")
    first, last = polls[0][2], polls[-1][2]
    dt = last["uptime_s"] - first["uptime_s"]
    delta = {k: last["counters"][k] - first["counters"][k] for k in (
        "frames_in", "frames_processed", "frames_dropped", "estimator_frames", "estimator_skipped",
        "estimator_errors", "imu_samples", "imu_dropped")}
    frames_in = max(delta["frames_in"], 1)
    cpu = {}
    for name in raw["cpu0"]:
        a, b = raw["cpu0"][name], raw["cpu1"][name]
        cpu[name] = None if a is None or b is None else round(100.0 * (b - a) / (t1 - t0), 1)
    return {
        "window_s": round(dt, 2),
        **delta,
        "input_fps": round(delta["frames_in"] / dt, 2),
        "input_ratio": round(delta["frames_in"] / dt / camera_fps, 4),
        "vision_fraction": round(delta["frames_processed"] / frames_in, 4),
        "estimator_fraction": round(delta["estimator_frames"] / frames_in, 4),
        "estimator_fps": round(delta["estimator_frames"] / dt, 2),
        "latency_ms_median": finite_median(s["latency_ms"] for _, _, s in polls),
        "vision_ms_median": finite_median(s["counters"]["processing_ms_median"] for _, _, s in polls),
        "estimator_ms_median": finite_median(s["counters"]["estimator_ms_median"] for _, _, s in polls),
        "rest_ms_median": finite_median(1000.0 * answer for _, answer, _ in polls),
        "viewers": len(raw["viewer_frames"]),
        "viewer_fps_median": finite_median(n / (t1 - t0) for n in raw["viewer_frames"]) if raw["viewer_frames"] else None,
        "cpu_percent": cpu,
        "commands": flight.commands,
        "commands_refused": flight.refused,
        "link": last["link"],  # what it lost (and what a fault relay did), at the end of the flight
    }


@dataclasses.dataclass(frozen=True)
class LiveFlight:
    """One live flight: the scored run, the station's figures (:func:`_station_figures`) and, when
    the autopilot flew, its figures (:func:`autopilot_live_report`)."""

    run: EvalRun
    station: dict
    autopilot: dict | None = None


def fly_live(options: LiveOptions, config: Config | None = None) -> LiveFlight:
    """One live flight (module docstring).

    Raises:
        EvalError: the station did not start, did not answer, or gave no frame to score.
    """
    config = config or Config()
    world = make_world(options.scenario, options.seed)
    sections = {"sim": {"scenario": options.scenario, "seed": options.seed}}
    if options.autopilot:
        sections["nav"] = {"use_laser": options.laser}
    if not options.ideal:
        # The plant and the spreads its calibration is drawn with, as this config has them
        # (``--departures`` applied): the station and its simulated drone both read them.
        sections.update(plant_sections(config))
    started = time.perf_counter()
    if options.link_faults is not None:
        parse_fault_spec(options.link_faults)  # refused here, in one line, rather than by the station
    with ServeProcess(config=sections, link_faults=options.link_faults, start_timeout_s=START_TIMEOUT_S,
                      plant=None if options.ideal else options.seed) as station:
        raw = asyncio.run(_fly(station, options, config, world))
    recorder, seen = Recorder(), set()
    for received, message in raw["flight"].messages:
        t_s = message["pose"]["t_s"]
        truth = _truth(message)
        if received < raw["t_command"] or received > raw["t_end"] or t_s is None or truth is None or t_s in seen:
            continue
        seen.add(t_s)
        ekf = message["pose"]["ekf"]
        recorder.add(t_s, truth, _imu(message), _ekf(message), math.nan if ekf is None else ekf["processing_ms"],
                     math.nan)
    figures = _station_figures(raw, config.camera.fps)
    told = raw["flight"].polls[-1][2].get("world") if raw["flight"].polls else None
    if told is None or told.get("world") != ("ideal" if options.ideal else "real"):
        raise EvalError(f"the live station says it flies {told!r}, not the {'ideal' if options.ideal else 'real'} "
                        "drone asked for")
    run = recorder.run(options.scenario, options.seed, options.duration_s, time.perf_counter() - started,
                       legs=raw["legs"], cruise_mps=raw["cruise_mps"], frames_in=figures["frames_in"],
                       frames_processed=figures["frames_processed"], frames_estimated=figures["estimator_frames"])
    run = dataclasses.replace(run, draws=told)
    autopilot = None
    if options.autopilot:
        autopilot = autopilot_live_report(raw["flight"].messages, raw["t_command"], raw["t_end"], world)
    return LiveFlight(run, figures, autopilot)


def plant_sections(config: Config) -> dict:
    """The config sections a live station and its simulated drone draw a plant's world from
    (``[plant]``, ``[plant_camera]``, ``[calibration_spread]``), as dicts for ``tomli_w``."""
    return {name: dataclasses.asdict(getattr(config, name)) for name in ("plant", "plant_camera", "calibration_spread")}


def autopilot_live_report(messages: list[tuple[float, dict]], t_command: float, t_end: float,
                          world: World) -> dict:
    """The lock-step autopilot's figures (:func:`gcs.eval.autopilot.fly_autopilot`) from a live
    flight's telemetry between the engagement and the end: ``collision`` (and when, from the
    engagement), ``distance_m`` (the truth's horizontal path), ``mean_speed_mps`` over the mission
    (take-off and manual left out), ``min_clearance_m`` to the walls in the air,
    ``time_in_state_s`` and ``transitions`` (from the telemetry's ``nav``, 25 a second: a state
    shorter than a telemetry period can fall between two messages, and its change with it; the
    autopilot's own count of changes is ``transitions_count``)."""
    score = FlightScore(walls_of(world))
    counts: list[int] = []
    previous_state = previous_t = None
    for received, message in messages:
        if received < t_command or received > t_end:
            continue
        t = received - t_command
        nav, truth = message.get("nav"), message["pose"]["truth"]
        state = None if nav is None else nav["state"]
        if nav is not None:
            counts.append(nav["transitions"])
        if previous_t is not None and previous_state is not None:
            score.in_state(previous_state, t - previous_t)
        if state is not None and previous_state is not None and state != previous_state:
            score.change(t, previous_state, state, nav["reason"])
        previous_state, previous_t = state, t
        if truth is not None:
            score.truth(t, truth["p_B_in_W_m"], truth["collided"])
    return {**score.figures(), "transitions_count": counts[-1] - counts[0] if counts else 0}


def live_report(flight: LiveFlight, options: LiveOptions, world: World) -> dict:
    """:func:`gcs.eval.run.report` of a live run, with the station's figures, the EKF rows beyond
    a wall, the goal for the final error (0.1 m + 2 % of the distance), and the autopilot's figures
    when it flew (``autopilot``)."""
    run = flight.run
    result = report(run)
    result.update(mode="live", wait_s=options.wait_s, station=flight.station)
    if flight.autopilot is not None:
        result.update(autopilot=flight.autopilot, laser=options.laser)
    ekf = result["ekf"]
    ekf["beyond_walls"] = int(beyond_walls(world, run.truth.p_B_in_W_m, run.ekf.p_B_in_W_m).sum())
    ekf["final_error_goal_m"] = round(0.1 + 0.02 * result["distance_m"], 4)
    ekf["timeline"] = _timeline(run)
    return result


def _timeline(run: EvalRun) -> list[list]:
    """``[t from the first row (s), phase, status]`` wherever phase or status change."""
    out: list[list] = []
    for t, phase, status in zip(run.t_s, run.ekf_phase, run.ekf_status, strict=True):
        if not out or (out[-1][1], out[-1][2]) != (phase, status):
            out.append([round(float(t - run.t_s[0]), 2), str(phase), str(status)])
    return out


def summarize_live(reports: list[dict]) -> dict:
    """Medians over live flights of what the live goals are about."""
    def med(get) -> float | None:
        return finite_median(get(r) for r in reports)

    return {
        "runs": len(reports),
        "vision_fraction_median": med(lambda r: r["station"]["vision_fraction"]),
        "estimator_fraction_median": med(lambda r: r["station"]["estimator_fraction"]),
        "input_ratio_median": med(lambda r: r["station"]["input_ratio"]),
        "latency_ms_median": med(lambda r: r["station"]["latency_ms_median"]),
        "ekf_final_error_m_median": med(lambda r: r["ekf"]["final_error_m"]),
        "ekf_drift_percent_median": med(lambda r: r["ekf"]["drift_percent"]),
        "ekf_ok_fraction_after_acquisition_median": med(lambda r: r["ekf"]["ok_fraction_after_acquisition"]),
        "final_error_within_goal": sum(r["ekf"]["final_error_m"] is not None
                                       and r["ekf"]["final_error_m"] <= r["ekf"]["final_error_goal_m"] for r in reports),
        "beyond_walls": sum(r["ekf"]["beyond_walls"] for r in reports),
    }


def main(args, config: Config) -> int:
    """``gcs eval --live``: one flight per scenario × seed × wait (× sensor set, with
    ``--autopilot``), one after the other (each with a station of its own); one report, or with
    several ``{"runs": [...], "summary": {...}}`` (and the autopilot's ``autopilot_summary``)."""
    from gcs.eval.run import parse_scenarios, parse_seeds, parse_waits  # the CLI's parsers

    autopilot = bool(getattr(args, "autopilot", False))
    if autopilot and (getattr(args, "ray", None) is not None or getattr(args, "no_estimators", False)):
        raise EvalError("--ray and --no-estimators are for lock-step autopilot runs, not --live")
    scenarios = parse_scenarios(args.scenario) if args.scenario else [config.sim.scenario]
    seeds = parse_seeds(args.seed) if args.seed is not None else [config.sim.seed]
    waits = parse_waits(args.wait)
    sensors = parse_sensors(args.sensors) if autopilot else [True]
    duration = args.duration if args.duration is not None else LiveOptions.duration_s
    work = [LiveOptions(scenario, seed, duration, wait, viewers=args.viewers, link_faults=args.link_faults,
                        autopilot=autopilot, laser=laser, ideal=bool(args.ideal))
            for laser in sensors for scenario in scenarios for seed in seeds for wait in waits]
    reports = []
    for k, options in enumerate(work, start=1):
        result = live_report(fly_live(options, config), options, make_world(options.scenario, options.seed))
        reports.append(result)
        e, st = result["ekf"], result["station"]
        flown = ""
        if autopilot:
            a = result["autopilot"]
            flown = (f"autopilot ({'flow+laser' if options.laser else 'flow'}): "
                     f"{'COLLISION' if a['collision'] else 'no collision'}, {a['distance_m']:.1f} m at "
                     f"{a['mean_speed_mps']:.2f} m/s; ")
        world = "ideal drone" if options.ideal else "real-drone plant"
        print(f"[{k}/{len(work)}] live {options.scenario} seed {options.seed} ({world}), {options.wait_s:g} s on the ground: "
              f"{flown}EKF final error {_text(e['final_error_m'], 3)} m (goal {e['final_error_goal_m']:.3f}), "
              f"ok {_text(e['ok_fraction_after_acquisition'], 3)} after acquisition; frames {st['vision_fraction']:.3f} "
              f"through vision, {st['estimator_fraction']:.3f} through the estimators", file=sys.stderr, flush=True)
    flights = [{**r["autopilot"], "scenario": r["scenario"], "seed": r["seed"], "laser": r["laser"]}
               for r in reports if "autopilot" in r]
    result = reports[0] if len(reports) == 1 else {"runs": reports, "summary": summarize_live(reports)}
    if flights and len(reports) > 1:
        result["autopilot_summary"] = summarize_flights(flights)
    if args.json:
        print(json.dumps(result))
        return 0
    _print(result)
    if flights:
        print()
        print_flights({"runs": flights, "summary": summarize_flights(flights)})
        for r in reports:
            for t in r["autopilot"]["transitions"]:
                print(f"{r['scenario']} seed {r['seed']} {t['t_s']:8.2f} s  {t['from']} → {t['to']}: {t['reason']}")
    return 0


def _text(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _print(result: dict) -> None:
    runs = result["runs"] if "runs" in result else [result]
    print("| scenario | seed | world | wait [s] | distance [m] | EKF final error [m] | goal [m] | ok after acq. | beyond walls "
          "| vision | estimators | latency [ms] | CPU station / sim / EKF [%] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in runs:
        e, st = r["ekf"], r["station"]
        cpu = st["cpu_percent"]
        print(f"| {r['scenario']} | {r['seed']} | {r.get('world', 'n/a')} | {r['wait_s']:g} | {r['distance_m']:.1f} | {_text(e['final_error_m'], 3)} "
              f"| {e['final_error_goal_m']:.3f} | {_text(e['ok_fraction_after_acquisition'], 3)} | {e['beyond_walls']} "
              f"| {st['vision_fraction']:.3f} | {st['estimator_fraction']:.3f} | {_text(st['latency_ms_median'], 1)} "
              f"| {cpu.get('station')} / {cpu.get('simulator')} / {cpu.get('estimators')} |")
