"""``gcs eval``: fly a scenario in lock-step and measure the estimators against the truth.

The run (paper §6.2, with the whole drone simulated): :class:`gcs.sim.firmware.Lockstep` drives the
simulated AR.Drone through the station's own protocol code (the commander's AT datagrams, the
decoder's navdata and H.264), and everything it delivers goes through the station's own
:class:`gcs.pipeline.Pipeline` in lock-step: vision, IMU-only dead reckoning and the EKF through its
lifecycle, in the station's order, on every frame. The drone waits ``wait_s`` on the ground, takes
off facing the known target, hovers ``PilotConfig.hover_s`` (the EKF acquires the target), turns
clockwise towards the free path and follows the scenario's ``World.path_W`` out and back, again
and again, until ``duration`` seconds of simulated time after the take-off command have passed. At
every frame the truth and both estimates are recorded.

The pilot (:class:`PathPilot`) flies on the simulator's *truth*: it is the evaluation harness, not
an estimator, and flying the same path whatever the estimators do keeps runs comparable. It is a
pure-pursuit controller: aim at the point ``look_ahead_m`` further along the path, yaw towards it,
fly forward at the cruise speed when facing it (slower the larger the heading error, turning on the
spot at the ends of the path) and damp sideways drift with roll. The cruise speed is paced so that
the path is flown once, one way, in the run's duration (:func:`cruise_speed_mps`, between
``min_cruise_mps`` and ``max_cruise_mps``): an out-and-back flight would let a scale error cancel
in the final drift (back at the start, a 20 % scale error leaves no final error). Paths too short
for that (the office) are flown out and back; ``legs`` in the report says so, and ``max_error_m``
is there for that case.

The metrics (:mod:`gcs.eval.metrics`) are unaligned, since W is fixed at take-off; the report
adds the SE(3)-aligned ATE for the shape alone. Without the known target (``target=False``,
``--no-target``) the EKF is monocular VIO whose scale only the IMU gives; the report then adds the
Sim(3)-aligned ATE and its scale, as the VIO literature scores such an estimator. Both estimators start at W's origin, heading along
x, and the EKF believes that to within its prior (``EkfConfig.init_position_sigma_m`` and
``init_yaw_sigma_rad``); the operator who puts a real drone on its mark before take-off gets that
right only to within the same error. So a run draws where the drone truly sits from that prior
(:func:`start_placement`) and expresses the truth and the target's corners in that W: a filter
started exactly at the truth would be judged more certain than it is (a NEES too low) at the
start. Distance travelled is the truth's path length over the run; drift is the final error over
it. IMU-only dead reckoning has no covariance, so no NEES.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gcs import config as gcs_config
from gcs.config import Config
from gcs.errors import EvalError
from gcs.eval import metrics
from gcs.eval.tum import write_tum
from gcs.geometry import euler_zyx_to_quat, quat_multiply, quat_to_euler_zyx, quat_to_rotation
from gcs.inertial import GRAVITY_MPS2
from gcs.messages import EkfPhase, EkfSnapshot, FlightState, Hover, Move, PoseEstimate, SimTruth, Snapshot, TakeOff
from gcs.pipeline import Pipeline
from gcs.sim.firmware import Lockstep, SimDrone
from gcs.sim.world import SCENARIOS

log = logging.getLogger(__name__)

RPE_DELTA_S = 1.0  # the RPE's time delta (gcs.eval.metrics explains why time, not distance)
DEFAULT_DURATION_S = 60.0


@dataclass(frozen=True)
class PilotConfig:
    """The evaluation flight: how long to hover at the target, and how to follow the path."""

    hover_s: float = 2.0  # hover facing the target after take-off before leaving [s]...
    hover_max_s: float = 8.0  # ...and until the EKF has the target, but never longer than this [s]
    max_cruise_mps: float = 0.7  # forward speed along the path: paced to fly it once (module doc)...
    min_cruise_mps: float = 0.3  # ...but not slower than this
    lead_in_s: float = 6.0  # take-off, hover and the first turn take about this long [s]
    look_ahead_m: float = 1.0  # pure pursuit: aim this far along the path
    end_tolerance_m: float = 0.4  # this close to an end of the path: turn round
    yaw_gain: float = 1.0  # yaw stick per rad of heading error
    yaw_stick_max: float = 0.5
    full_speed_heading_rad: float = 0.1  # heading error below this: cruise speed
    stop_heading_rad: float = 0.6  # heading error above this: turn on the spot
    speed_gain: float = 0.6  # pitch stick per m/s of forward speed error
    lateral_gain: float = 0.6  # roll stick per m/s of sideways speed
    stick_max: float = 0.4


def start_placement(config: Config, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the drone truly sits in W before take-off, drawn from the filters' own prior (module
    doc): a translation and a yaw (the tilt is the floor's and gravity's, and the sensors already
    draw their biases from the priors' values). Deterministic for a seed.

    Returns:
        ``(R, t, q)``: the start pose's rotation (3, 3), position (3,) [m] and quaternion (4,) in
        W; a point ``x`` in the simulator's frame is ``R x + t`` in W.
    """
    rng = np.random.default_rng((seed, 0x57A27))  # its own stream: the simulator's draws stay as they were
    e = config.ekf
    t = rng.normal(0.0, e.init_position_sigma_m, 3)
    yaw = float(rng.normal(0.0, e.init_yaw_sigma_rad))
    q = euler_zyx_to_quat(0.0, 0.0, yaw)
    return quat_to_rotation(q), t, q


def cruise_speed_mps(path_length_m: float, duration_s: float, pilot: PilotConfig) -> float:
    """The speed that flies the path once in what is left of the run after the lead-in."""
    available_s = duration_s - pilot.lead_in_s
    if available_s <= 0:
        return pilot.max_cruise_mps
    return float(np.clip(path_length_m / available_s, pilot.min_cruise_mps, pilot.max_cruise_mps))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class PathPilot:
    """Pure pursuit along a polyline, out and back, on the simulator's truth (module doc).

    Args:
        path_W: (K, 3) path centre line in W [m]; only x and y are used (altitude is held).
        pilot: gains and speeds.
        euler_angle_max_rad: the tilt of a full stick (for the speed feed-forward).
        drag_per_s: the airframe's linear drag: steady speed ``v`` needs a tilt ``atan(v·drag/g)``.
        cruise_mps: forward speed [m/s]; ``pilot.max_cruise_mps`` when ``None``.
    """

    def __init__(self, path_W: np.ndarray, pilot: PilotConfig, euler_angle_max_rad: float, drag_per_s: float,
                 cruise_mps: float | None = None) -> None:
        xy = np.asarray(path_W, dtype=float)[:, :2]
        if len(xy) < 2:
            raise EvalError(f"the path needs at least two points, got {len(xy)}")
        self._xy = xy
        self._s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        self._pilot = pilot
        self._tilt_max = euler_angle_max_rad
        self._drag = drag_per_s
        self.cruise_mps = pilot.max_cruise_mps if cruise_mps is None else float(cruise_mps)
        self.direction = +1  # +1 out along the path, −1 back
        self.legs = 0  # turn-rounds so far

    @property
    def length_m(self) -> float:
        return float(self._s[-1])

    def _point(self, s: float) -> np.ndarray:
        s = float(np.clip(s, 0.0, self._s[-1]))
        return np.array([np.interp(s, self._s, self._xy[:, 0]), np.interp(s, self._s, self._xy[:, 1])])

    def _progress(self, p_xy: np.ndarray) -> float:
        """Arc length of the path point nearest ``p_xy``."""
        a, b = self._xy[:-1], self._xy[1:]
        ab = b - a
        u = np.clip(np.einsum("ij,ij->i", p_xy - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        d = np.linalg.norm(a + u[:, None] * ab - p_xy, axis=1)
        k = int(np.argmin(d))
        return float(self._s[k] + u[k] * (self._s[k + 1] - self._s[k]))

    def command(self, truth: SimTruth) -> Move:
        """The stick command for the drone at ``truth``."""
        pilot = self._pilot
        p_xy = truth.p_B_in_W_m[:2]
        s = self._progress(p_xy)
        if self.direction > 0 and s >= self.length_m - pilot.end_tolerance_m:
            self.direction, self.legs = -1, self.legs + 1
        elif self.direction < 0 and s <= pilot.end_tolerance_m:
            self.direction, self.legs = +1, self.legs + 1
        goal = self._point(s + self.direction * pilot.look_ahead_m)
        yaw = float(quat_to_euler_zyx(truth.q_WB)[2])
        to_goal = goal - p_xy
        error = _wrap(math.atan2(to_goal[1], to_goal[0]) - yaw) if np.linalg.norm(to_goal) > 1e-6 else 0.0
        full, stop = pilot.full_speed_heading_rad, pilot.stop_heading_rad
        speed_fraction = float(np.clip((stop - abs(error)) / (stop - full), 0.0, 1.0))
        end_s = self.length_m if self.direction > 0 else 0.0
        speed_fraction *= float(np.clip(abs(end_s - s) / pilot.look_ahead_m, 0.3, 1.0))
        v_target = self.cruise_mps * speed_fraction
        v_B = quat_to_rotation(truth.q_WB).T @ truth.v_B_in_W_mps
        feed_forward = math.atan(v_target * self._drag / GRAVITY_MPS2) / self._tilt_max
        pitch = feed_forward + pilot.speed_gain * (v_target - v_B[0])
        roll = pilot.lateral_gain * v_B[1]  # moving left (v_y > 0): tilt right (roll > 0)
        yaw_stick = pilot.yaw_gain * error
        clip = pilot.stick_max
        return Move(
            roll=float(np.clip(roll, -clip, clip)),
            pitch=float(np.clip(pitch, -clip, clip)),
            gaz=0.0,
            yaw=float(np.clip(yaw_stick, -pilot.yaw_stick_max, pilot.yaw_stick_max)),
        )


@dataclass(frozen=True)
class Track:
    """One trajectory sampled at the run's frame times; rows are NaN where there is no estimate.

    Attributes:
        p_B_in_W_m: (N, 3) positions [m].
        q_WB: (N, 4) wxyz orientations.
        pose_cov: (N, 6, 6) the estimator's covariance of ``[δp, δθ]`` (position [m], world-frame
            attitude error [rad], :func:`gcs.eval.metrics.pose_errors`), or ``None``.
    """

    p_B_in_W_m: np.ndarray
    q_WB: np.ndarray
    pose_cov: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: the rows with an estimate."""
        return np.all(np.isfinite(self.p_B_in_W_m), axis=1) & np.all(np.isfinite(self.q_WB), axis=1)


@dataclass(frozen=True)
class EvalRun:
    """What an evaluation flight recorded, one row per camera frame from take-off on.

    Attributes:
        scenario, seed: the world flown.
        duration_s: simulated time flown after the take-off command [s].
        t_s: (N,) frame times on the drone's clock [s].
        truth: the simulator's truth.
        imu: IMU-only dead reckoning.
        ekf: the EKF.
        collided: the drone touched a surface (the pilot failed; the numbers are still valid).
        wall_s: wall-clock time of the run [s].
        legs: how many times the pilot turned round at an end of the path.
        cruise_mps: the pilot's cruise speed [m/s].
        ekf_in_view: (N,) features the EKF predicted in view per frame.
        ekf_vision_ok: (N,) bool: the frame's matches updated the EKF.
        ekf_status, ekf_phase: (N,) the EKF's status and lifecycle phase per frame (str).
        ekf_ms: (N,) the estimators' time per frame (the IMU samples since the previous frame
            included) [ms], wall-clock; ``ekf_cpu_ms`` the same in their thread's CPU time.
        target_acquired_s: when the EKF acquired the known target [s], ``None`` if never.
        frames_in, frames_processed, frames_estimated: frames that arrived, went through vision,
            went through the estimators (all of them, in lock-step; the live harness counts drops).
        start: ``"drawn"`` (the true start drawn from the filter's start prior) or ``"exact"``
            (at W's origin, as ``gcs serve``'s simulated drone starts).
        known_target: the EKF was given the known target; without it, it is monocular VIO
            whose scale only the IMU gives, and :func:`score` adds the Sim(3)-aligned figures.
    """

    scenario: str
    seed: int
    duration_s: float
    t_s: np.ndarray
    truth: Track
    imu: Track
    ekf: Track
    collided: bool
    wall_s: float
    legs: int = 0
    cruise_mps: float = 0.0
    ekf_in_view: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    ekf_vision_ok: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    ekf_status: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    ekf_phase: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    ekf_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ekf_cpu_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    target_acquired_s: float | None = None
    frames_in: int = 0
    frames_processed: int = 0
    frames_estimated: int = 0
    start: str = "exact"
    known_target: bool = True


@dataclass(frozen=True)
class EkfRow:
    """What a frame's row needs of the EKF (from a snapshot, or from the station's telemetry)."""

    p_B_in_W_m: np.ndarray
    q_WB: np.ndarray
    pose_covariance: np.ndarray
    n_in_view: int
    vision_ok: bool
    status: str
    phase: str
    target_acquired: bool

    @classmethod
    def of(cls, ekf: EkfSnapshot) -> EkfRow:
        return cls(ekf.p_B_in_W_m, ekf.q_WB, ekf.pose_covariance, ekf.n_in_view, ekf.vision_ok, ekf.status,
                   ekf.phase.value, ekf.target_acquired)


class Recorder:
    """Collects an :class:`EvalRun`'s rows, one per frame from take-off on; shared by the lock-step
    and the live evaluation so that both are scored alike."""

    def __init__(self) -> None:
        self.rows: dict[str, list] = {name: [] for name in (
            "t", "truth_p", "truth_q", "imu_p", "imu_q", "ekf_p", "ekf_q", "ekf_P", "in_view", "vision_ok", "status",
            "phase", "ms", "cpu_ms")}
        self.collided = False
        self.target_acquired_s: float | None = None

    def add(self, t_s: float, truth: SimTruth, imu: PoseEstimate | None, ekf: EkfRow | None,
            ms: float, cpu_ms: float) -> None:
        """One frame: the truth and both estimates at its time (``None``: no estimate yet)."""
        rows, nan3, nan4 = self.rows, np.full(3, np.nan), np.full(4, np.nan)
        self.collided = self.collided or truth.collided
        rows["t"].append(t_s)
        rows["truth_p"].append(truth.p_B_in_W_m)
        rows["truth_q"].append(truth.q_WB)
        rows["imu_p"].append(nan3 if imu is None else imu.p_B_in_W_m)
        rows["imu_q"].append(nan4 if imu is None else imu.q_WB)
        on_ground = ekf is None or ekf.phase == EkfPhase.ON_GROUND.value
        rows["ekf_p"].append(nan3 if on_ground else ekf.p_B_in_W_m)
        rows["ekf_q"].append(nan4 if on_ground else ekf.q_WB)
        rows["ekf_P"].append(np.full((6, 6), np.nan) if on_ground else ekf.pose_covariance)
        rows["in_view"].append(0 if ekf is None else ekf.n_in_view)
        rows["vision_ok"].append(ekf is not None and ekf.vision_ok)
        rows["status"].append("none" if ekf is None else ekf.status)
        rows["phase"].append(EkfPhase.ON_GROUND.value if ekf is None else ekf.phase)
        rows["ms"].append(ms)
        rows["cpu_ms"].append(cpu_ms)
        if ekf is not None and ekf.target_acquired and self.target_acquired_s is None:
            self.target_acquired_s = t_s

    def run(self, scenario: str, seed: int, duration_s: float, wall_s: float, start: tuple | None = None,
            **extra) -> EvalRun:
        """The run so far; ``start``: the start placement ``(R, t, q)`` that takes the truth into W."""
        rows = self.rows
        if not rows["t"]:
            raise EvalError(f"{duration_s} s gave no camera frame with truth to evaluate")
        truth_p, truth_q = np.array(rows["truth_p"]), np.array(rows["truth_q"])
        if start is not None:
            R, t, q = start
            truth_p = metrics.apply_alignment(truth_p, R, t)
            truth_q = np.array([quat_multiply(q, row) for row in truth_q])
        return EvalRun(
            scenario=scenario, seed=seed, duration_s=float(duration_s), t_s=np.array(rows["t"]),
            truth=Track(truth_p, truth_q),
            imu=Track(np.array(rows["imu_p"]), np.array(rows["imu_q"])),
            ekf=Track(np.array(rows["ekf_p"]), np.array(rows["ekf_q"]), np.array(rows["ekf_P"])),
            collided=self.collided, wall_s=wall_s,
            ekf_in_view=np.array(rows["in_view"], dtype=int), ekf_vision_ok=np.array(rows["vision_ok"], dtype=bool),
            ekf_status=np.array(rows["status"], dtype=object), ekf_phase=np.array(rows["phase"], dtype=object),
            ekf_ms=np.array(rows["ms"], dtype=float), ekf_cpu_ms=np.array(rows["cpu_ms"], dtype=float),
            target_acquired_s=self.target_acquired_s, start="exact" if start is None else "drawn", **extra,
        )


def fly(config: Config, scenario: str, seed: int, duration_s: float, pilot: PilotConfig | None = None,
        wait_s: float = 0.0, place_start: bool = True, target: bool = True,
        record: str | Path | None = None) -> EvalRun:
    """Fly one evaluation run in lock-step through the station's pipeline (module doc).

    Args:
        config: every option (camera, IMU noise, dynamics, EKF, ...).
        scenario: one of :data:`gcs.sim.world.SCENARIOS`.
        seed: the world's, renderer's and IMU's seed.
        duration_s: simulated time from the take-off command [s], > 0.
        pilot: the flight; defaults when ``None``.
        wait_s: simulated time on the ground before the take-off command [s] (frames then are
            processed, not recorded).
        place_start: draw the drone's true start from the filter's start prior (module doc);
            False starts it exactly at W's origin, as ``gcs serve``'s simulated drone does.
        record: write the flight to this MCAP file as the station records one (the drone's bytes,
            the commands, what the pipeline made of each frame), on the simulator's clock; the
            start placement goes into its metadata, so that ``gcs eval FILE`` scores it alike.
        target: give the EKF the known target's corners; False runs it as monocular VIO (the
            board is still on the wall, as texture), and the pilot leaves the hover after
            ``PilotConfig.hover_s`` with nothing to wait for.

    Raises:
        EvalError: a non-positive duration or a negative wait, or a run without a single frame.
        SimError: an unknown scenario.
        RecordingError: the recording cannot be written.
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise EvalError(f"duration must be a positive number of seconds, got {duration_s!r}")
    if not (math.isfinite(wait_s) and wait_s >= 0):
        raise EvalError(f"the wait on the ground must be ≥ 0 s, got {wait_s!r}")
    pilot = pilot or PilotConfig()
    started = time.perf_counter()
    drone = SimDrone(config, scenario, seed)
    path_length = metrics.path_length_m(drone.world.path_W)
    navigator = PathPilot(drone.world.path_W, pilot, config.drone.euler_angle_max_rad, config.dynamics.drag_per_s,
                          cruise_speed_mps(path_length, duration_s, pilot))
    start = start_placement(config, drone.seed) if place_start else None
    corners = drone.world.target_corners_W
    target_W = corners if start is None else metrics.apply_alignment(corners, *start[:2])
    flight = None
    if record is not None:
        from gcs.record.flight import FlightRecorder  # only when recording

        flight = FlightRecorder(record, source="sim", config=config, target_corners_W=target_W if target else None,
                                clock=lambda: drone.t_s, truth_in_W=None if start is None else start[:2])
        flight.start()
    lockstep = Lockstep(drone, video=True, tap=flight)
    pipeline = Pipeline(config, target_corners_W=target_W if target else None,
                        sinks=[] if flight is None else [flight.snapshot])
    recorder = Recorder()

    def send(command) -> None:
        lockstep.send(command)
        if flight is not None:
            flight.command_message(command, "autopilot")

    def feed(step) -> Snapshot | None:
        if step.state is not None:
            pipeline.feed_state(step.state)
        if step.imu is not None:
            pipeline.feed_imu(step.imu)
        return None if step.frame is None else pipeline.feed_frame(step.frame)

    for step in lockstep.run(wait_s):
        feed(step)
    send(TakeOff())
    hover_since: float | None = None
    for step in lockstep.run(duration_s):
        snapshot = feed(step)
        if snapshot is None or snapshot.state is None or snapshot.state.truth is None:
            continue
        state, truth = snapshot.state, snapshot.state.truth
        recorder.add(snapshot.t_s, truth, snapshot.dead_reckoning, None if snapshot.ekf is None else EkfRow.of(snapshot.ekf),
                     snapshot.estimator_ms, snapshot.estimator_cpu_ms)
        if hover_since is None and state.flight_state == FlightState.HOVERING:
            hover_since = snapshot.t_s
        ready = recorder.target_acquired_s is not None or not target
        hovered = -1.0 if hover_since is None else snapshot.t_s - hover_since
        if recorder.collided:
            send(Hover())
        elif hovered >= pilot.hover_max_s or (hovered >= pilot.hover_s and ready):
            send(navigator.command(truth))
    if flight is not None:
        flight.stop()
    if target and recorder.target_acquired_s is None:
        log.warning("%s seed %d: the EKF never acquired the known target", scenario, seed)
    counters = pipeline.counters()
    return recorder.run(drone.scenario, drone.seed, duration_s, time.perf_counter() - started, start,
                        legs=navigator.legs, cruise_mps=navigator.cruise_mps, frames_in=counters.frames_in,
                        frames_processed=counters.frames_processed, frames_estimated=counters.estimator_frames,
                        known_target=target)


def score(run: EvalRun, track: Track, rpe_delta_s: float = RPE_DELTA_S) -> dict[str, float | int | list | None]:
    """The metrics of one estimator's track against the run's truth, over its valid rows.

    Returns:
        ``ate_rmse_m`` (unaligned), ``ate_rmse_se3_m`` (after the SE(3) Umeyama alignment), for a
        run without the known target also ``ate_rmse_sim3_m`` and ``sim3_scale`` (after the
        Sim(3) Umeyama alignment, with the scale that takes the estimate to the truth, as monocular
        VIO is scored), ``rpe_m`` and ``rpe_deg`` (RMSE over ``rpe_delta_s``), ``drift_percent`` (final error over
        the whole run's distance), ``final_error_m``, ``max_error_m``, ``nees_mean`` (6-DoF pose NEES of
        ``[δp, δθ]``; its consistent value is 6), ``nees_position_mean`` and
        ``nees_attitude_mean`` (3 each), ``nees_bounds95`` (χ² bounds of the 6-DoF mean) and
        ``samples``; the NEES keys are ``None`` without a covariance.
    """
    valid = track.valid
    if not np.any(valid):
        raise EvalError("the estimator produced no pose to evaluate")
    t = run.t_s[valid]
    p, q = track.p_B_in_W_m[valid], track.q_WB[valid]
    p_ref, q_ref = run.truth.p_B_in_W_m[valid], run.truth.q_WB[valid]
    R, t_align, _ = metrics.align_umeyama(p, p_ref) if len(p) >= 3 else (np.eye(3), np.zeros(3), 1.0)
    rpe = metrics.relative_pose_error(t, p, q, p_ref, q_ref, delta_s=rpe_delta_s)
    distance = metrics.path_length_m(run.truth.p_B_in_W_m)
    nees = {"nees_mean": None, "nees_position_mean": None, "nees_attitude_mean": None, "nees_bounds95": None}
    if track.pose_cov is not None:
        for key, values in frame_nees(run, track).items():
            finite = values[np.isfinite(values)]
            if len(finite):
                nees[key] = _round(float(finite.mean()))
                if key == "nees_mean":
                    nees["nees_bounds95"] = [round(b, 4) for b in metrics.nees_bounds(len(finite), 6)]
    figures = {
        "ate_rmse_m": _round(metrics.ate_rmse_m(p, p_ref)),
        "ate_rmse_se3_m": _round(metrics.ate_rmse_m(metrics.apply_alignment(p, R, t_align), p_ref)),
    }
    if not run.known_target:
        R3, t3, s3 = metrics.align_umeyama(p, p_ref, with_scale=True) if len(p) >= 3 else (np.eye(3), np.zeros(3), 1.0)
        figures["ate_rmse_sim3_m"] = _round(metrics.ate_rmse_m(metrics.apply_alignment(p, R3, t3, s3), p_ref))
        figures["sim3_scale"] = _round(s3)
    return {
        **figures,
        "rpe_m": _round(rpe.translation_rmse_m),
        "rpe_deg": _round(rpe.rotation_rmse_deg),
        "drift_percent": _round(metrics.final_drift_percent(p, p_ref, distance)),
        "final_error_m": _round(float(np.linalg.norm(p[-1] - p_ref[-1]))),
        "max_error_m": _round(float(np.max(np.linalg.norm(p - p_ref, axis=1)))),
        **nees,
        "samples": int(valid.sum()),
    }


NEES_PARTS = {"nees_mean": slice(0, 6), "nees_position_mean": slice(0, 3), "nees_attitude_mean": slice(3, 6)}


def frame_nees(run: EvalRun, track: Track) -> dict[str, np.ndarray]:
    """(frames,) NEES of ``track`` at every frame of the run, for each part of the pose error
    ``[δp, δθ]`` in :data:`NEES_PARTS` (whole pose, position, attitude): NaN where the track has no
    estimate, and everywhere when it has no covariance. The errors are computed once for all parts."""
    out = {key: np.full(len(run.t_s), np.nan) for key in NEES_PARTS}
    if track.pose_cov is None:
        return out
    valid = track.valid
    errors = metrics.pose_errors(track.p_B_in_W_m[valid], track.q_WB[valid], run.truth.p_B_in_W_m[valid],
                                 run.truth.q_WB[valid])
    P = track.pose_cov[valid]
    for key, part in NEES_PARTS.items():
        out[key][valid] = metrics.nees(errors[:, part], P[:, part, part])
    return out


def _round(x: float) -> float | None:
    return round(float(x), 6) if math.isfinite(x) else None


def status_figures(run: EvalRun) -> dict:
    """How the EKF's lifecycle went: ``ok_fraction_after_acquisition`` (frames with status ok or
    target_acquired, from the target's acquisition on; ``None`` if never acquired),
    ``phase_fraction`` (phase → fraction of the frames) and ``restarts`` (times it entered
    ``recovering``)."""
    phase = run.ekf_phase
    after = run.t_s >= run.target_acquired_s if run.target_acquired_s is not None else None
    ok = np.isin(run.ekf_status, ("ok", "target_acquired"))
    names, counts = np.unique(phase.astype(str), return_counts=True) if len(phase) else ([], [])
    entered = (phase[1:] == EkfPhase.RECOVERING.value) & (phase[:-1] != EkfPhase.RECOVERING.value)
    return {
        "ok_fraction_after_acquisition": None if after is None or not after.any() else round(float(ok[after].mean()), 4),
        "phase_fraction": {str(n): round(int(c) / len(phase), 4) for n, c in zip(names, counts)},
        "restarts": int(entered.sum()),
    }


def report(run: EvalRun, rpe_delta_s: float = RPE_DELTA_S) -> dict:
    """The JSON of ``gcs eval``: the run, ``distance_m``, and the metrics under ``imu`` and ``ekf``.

    ``ekf`` adds what the filter did: ``target_acquired_s``, ``features_in_view_median``,
    ``vision_ok_fraction`` (frames whose matches updated it), :func:`status_figures`,
    ``ms_per_frame_median`` (wall) and ``cpu_ms_per_frame_median`` (its thread's CPU time:
    meaningful on a loaded machine). ``frames`` counts the rows; ``frames_in``,
    ``frames_processed`` and ``frames_estimated`` what went through each stage.
    """
    ekf = score(run, run.ekf, rpe_delta_s)
    ekf.update({
        "target_acquired_s": run.target_acquired_s,
        "features_in_view_median": float(np.median(run.ekf_in_view)),
        "vision_ok_fraction": round(float(np.mean(run.ekf_vision_ok)), 4),
        **status_figures(run),
        "ms_per_frame_median": round(float(np.median(run.ekf_ms)), 3),
        "cpu_ms_per_frame_median": round(float(np.median(run.ekf_cpu_ms)), 3),
    })
    return {
        "scenario": run.scenario,
        "seed": run.seed,
        "duration_s": run.duration_s,
        "frames": int(len(run.t_s)),
        "frames_in": run.frames_in,
        "frames_processed": run.frames_processed,
        "frames_estimated": run.frames_estimated,
        "distance_m": round(metrics.path_length_m(run.truth.p_B_in_W_m), 4),
        "collided": run.collided,
        "legs": run.legs,
        "cruise_mps": round(run.cruise_mps, 3),
        "rpe_delta_s": rpe_delta_s,
        "alignment": "none (W fixed at take-off); ate_rmse_se3_m after SE(3) Umeyama"
                     + ("" if run.known_target else ", ate_rmse_sim3_m after Sim(3) Umeyama (sim3_scale)"),
        "start": run.start,
        "wall_s": round(run.wall_s, 3),
        "imu": score(run, run.imu, rpe_delta_s),
        "ekf": ekf,
    }


def tum_paths(path: str | Path) -> dict[str, Path]:
    """Where ``--tum FILE`` writes: the EKF at FILE, the truth and IMU-only beside it.

    ``traj.tum`` gives ``traj.tum`` (EKF), ``traj.truth.tum`` and ``traj.imu.tum``; a name
    without a suffix gets ``.truth`` and ``.imu`` appended.
    """
    file = Path(path)
    suffix = file.suffix
    stem = file.with_suffix("") if suffix else file
    return {
        "ekf": file,
        "truth": stem.with_name(stem.name + ".truth" + suffix),
        "imu": stem.with_name(stem.name + ".imu" + suffix),
    }


def write_tum_files(run: EvalRun, path: str | Path) -> dict[str, Path]:
    """Write the run's trajectories (valid rows) as TUM files (:func:`tum_paths`); returns them."""
    written = {}
    tracks = {"truth": run.truth, "imu": run.imu, "ekf": run.ekf}
    for name, target in tum_paths(path).items():
        track = tracks[name]
        if track is None:
            continue
        valid = track.valid
        written[name] = write_tum(
            target, run.t_s[valid], track.p_B_in_W_m[valid], track.q_WB[valid],
            comment=f"gcs eval {name}: {run.scenario} seed {run.seed}; t x y z qx qy qz qw (W fixed at take-off)",
        )
    return written


def parse_seeds(text: str) -> list[int]:
    """Seeds from ``N``, ``N-M`` (inclusive) or a comma list of those: ``"0-2,7"`` → [0, 1, 2, 7].

    Raises:
        EvalError: anything else, or a range that runs backwards.
    """
    seeds: list[int] = []
    for item in str(text).split(","):
        first, dash, last = item.strip().partition("-")
        try:
            lo = int(first)
            hi = int(last) if dash else lo
        except ValueError:
            raise EvalError(f"--seed: expected N, N-M or a comma list of them, got {text!r}") from None
        if hi < lo:
            raise EvalError(f"--seed: the range {item.strip()!r} runs backwards")
        seeds.extend(range(lo, hi + 1))
    return seeds


def parse_waits(text: str | float) -> list[float]:
    """Waits on the ground from ``S`` or a comma list (``"0,20,60"``), each ≥ 0 s.

    Raises:
        EvalError: anything else.
    """
    waits = []
    for item in str(text).split(","):
        try:
            wait = float(item)
        except ValueError:
            raise EvalError(f"--wait: expected seconds or a comma list of them, got {text!r}") from None
        if not (math.isfinite(wait) and wait >= 0):
            raise EvalError(f"--wait: {item.strip()!r} is not a number of seconds ≥ 0")
        waits.append(wait)
    return waits


def parse_scenarios(text: str) -> list[str]:
    """Scenario names from a comma list (``"corridor,office"``), each one of
    :data:`gcs.sim.world.SCENARIOS` (checked before anything flies)."""
    names = [name.strip() for name in str(text).split(",")]
    if not all(names):
        raise EvalError(f"--scenario: expected a name or a comma list of names, got {text!r}")
    unknown = [name for name in names if name not in SCENARIOS]
    if unknown:
        raise EvalError(f"--scenario: unknown {', '.join(map(repr, unknown))}; expected one of {', '.join(SCENARIOS)}")
    return names


def _fly_and_report(config: Config, scenario: str, seed: int, duration_s: float, wait_s: float = 0.0,
                    place_start: bool = True, target: bool = True) -> tuple[dict, np.ndarray]:
    """One run of a table (module level, so that a worker process can run it): its report and
    the EKF's per-frame pose NEES."""
    run = fly(config, scenario, seed, duration_s, wait_s=wait_s, place_start=place_start, target=target)
    return report(run), frame_nees(run, run.ekf)["nees_mean"]


def fly_table(config: Config, scenarios: list[str], seeds: list[int], duration_s: float, jobs: int = 1,
              progress=None, wait_s: float = 0.0, place_start: bool = True, target: bool = True) -> dict:
    """Every scenario × seed (:func:`fly` and :func:`report` each), ``jobs`` at a time in worker
    processes, and their summary (:func:`summarize`): ``{"runs": [...], "summary": {...}}``.

    Args:
        progress: called with ``(done, total, report)`` as each run finishes.
    """
    work = [(scenario, seed) for scenario in scenarios for seed in seeds]
    results: list[tuple[dict, np.ndarray] | None] = [None] * len(work)
    if jobs <= 1:
        for i, (scenario, seed) in enumerate(work):
            results[i] = _fly_and_report(config, scenario, seed, duration_s, wait_s, place_start, target)
            if progress:
                progress(i + 1, len(work), results[i][0])
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn, not fork: a forked child of a process with threads (OpenCV's, a server's) can hang
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_fly_and_report, config, scenario, seed, duration_s, wait_s, place_start, target): i
                       for i, (scenario, seed) in enumerate(work)}
            for done, future in enumerate(as_completed(futures), start=1):
                results[futures[future]] = future.result()
                if progress:
                    progress(done, len(work), results[futures[future]][0])
    reports = [r[0] for r in results]
    return {"runs": reports, "summary": summarize(reports, [r[1] for r in results])}


def summarize(reports: list[dict], ekf_nees: list[np.ndarray]) -> dict:
    """The summary of a table of runs: the EKF's drift (median, mean, range, how many
    runs ≤ 1 %), IMU-only's median drift and its ratio to the EKF's, the runs' mean NEES, and the
    Monte Carlo NEES across runs (:func:`gcs.eval.metrics.monte_carlo_nees`; ``ekf_nees``: each
    run's per-frame NEES)."""

    def stats(values: list[float]) -> dict[str, float]:
        v = np.array([np.nan if x is None else x for x in values], dtype=float)
        return {"median": _round(np.nanmedian(v)), "mean": _round(np.nanmean(v)), "min": _round(np.nanmin(v)),
                "max": _round(np.nanmax(v))}

    ekf = [r["ekf"] for r in reports]
    drift = stats([e["drift_percent"] for e in ekf])
    imu_median = _round(float(np.median([r["imu"]["drift_percent"] for r in reports])))
    mc = metrics.monte_carlo_nees(ekf_nees, 6)
    return {
        "runs": len(reports),
        "ekf_drift_percent": {**drift, "at_most_1_percent": sum(e["drift_percent"] <= 1.0 for e in ekf)},
        "imu_drift_percent_median": imu_median,
        "imu_to_ekf_drift_ratio": _round(imu_median / drift["median"]) if drift["median"] else None,
        "ekf_nees_mean": stats([e["nees_mean"] for e in ekf]),
        "ekf_monte_carlo_nees": {key: (_round(v) if isinstance(v, float) else v) for key, v in mc.items()},
        "ekf_cpu_ms_per_frame_median": _round(float(np.median([e["cpu_ms_per_frame_median"] for e in ekf]))),
    }


def _print_table(result: dict) -> None:
    """The README's table (one row per run) and the summary, as Markdown."""
    print("| scenario | seed | distance [m] | EKF ATE [m] | EKF RPE [m] | EKF drift [%] | EKF NEES "
          "| IMU-only ATE [m] | IMU-only drift [%] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in result["runs"]:
        e, i = r["ekf"], r["imu"]
        print(f"| {r['scenario']} | {r['seed']} | {r['distance_m']:.1f} | {_text(e['ate_rmse_m'], 3)} "
              f"| {_text(e['rpe_m'], 3)} | {_text(e['drift_percent'], 2)} | {_text(e['nees_mean'], 1)} "
              f"| {_text(i['ate_rmse_m'], _digits(i['ate_rmse_m']))} | {_text(i['drift_percent'], 0)} |")
    s = result["summary"]
    d, n, mc = s["ekf_drift_percent"], s["ekf_nees_mean"], s["ekf_monte_carlo_nees"]
    print(f"\n{s['runs']} runs. EKF drift median {_text(d['median'], 2)} % ({_text(d['min'], 2)}–"
          f"{_text(d['max'], 2)} %, mean {_text(d['mean'], 2)} %, {d['at_most_1_percent']} runs ≤ 1 %); "
          f"IMU-only median {_text(s['imu_drift_percent_median'], 0)} %, "
          f"{_text(s['imu_to_ekf_drift_ratio'], 0)}× the EKF's.")
    print(f"EKF NEES, runs' means: median {_text(n['median'], 2)} ({_text(n['min'], 2)}–{_text(n['max'], 2)}), "
          f"mean {_text(n['mean'], 2)}. Monte Carlo (mean across runs per frame, {mc['frames']} frames): "
          f"median {_text(mc['anees_median'], 2)}, inside [{mc['bounds95'][0]:.2f}, {mc['bounds95'][1]:.2f}] "
          f"in {_text(100 * mc['inside_fraction'], 0)} % of frames ({_text(100 * mc['above_fraction'], 0)} % "
          f"above, {_text(100 * mc['below_fraction'], 0)} % below). EKF CPU median "
          f"{_text(s['ekf_cpu_ms_per_frame_median'], 1)} ms/frame.")


def main(args: argparse.Namespace) -> int:
    """``gcs eval``: fly, score, and print (one JSON object with ``--json``); several scenarios or
    seeds: the table of runs and its summary (:func:`fly_table`)."""
    if args.file is not None:
        if args.live or args.scenario or args.seed is not None or args.plot or args.tum or args.record:
            raise EvalError("a recording is evaluated alone: FILE takes no --live, --scenario, --seed, --plot, "
                            "--tum or --record")
        from gcs.eval.offline import main as offline_main

        # The recording's own config unless another is named: it is what was in force in flight.
        return offline_main(args, gcs_config.load(args.config) if args.config else None)
    config = gcs_config.load(getattr(args, "config", None))
    if args.euroc is not None:
        from gcs.eval.euroc import main as euroc_main  # a dataset replayed: no simulator, no known target

        return euroc_main(args, config)
    if args.live:
        if args.plot or args.tum or args.jobs is not None or args.record or args.no_target:
            raise EvalError("--plot, --tum, --record, --jobs and --no-target are for lock-step runs, not --live "
                            "(the live station records its flights itself)")
        from gcs.eval.live import main as live_main

        return live_main(args, config)
    waits = parse_waits(args.wait)
    if len(waits) != 1:
        raise EvalError("--wait: a list of waits is for --live; a lock-step run takes one")
    wait = waits[0]
    duration = DEFAULT_DURATION_S if args.duration is None else args.duration
    scenarios = parse_scenarios(args.scenario) if args.scenario else [config.sim.scenario]
    seeds = parse_seeds(args.seed) if args.seed is not None else [config.sim.seed]
    if len(scenarios) * len(seeds) > 1:
        if args.plot or args.tum or args.record:
            raise EvalError("--plot, --tum and --record write one run: give one scenario and one seed")
        jobs = args.jobs if args.jobs is not None else min(len(scenarios) * len(seeds), os.cpu_count() or 1)
        if jobs < 1:
            raise EvalError(f"--jobs: expected at least 1, got {jobs}")

        def progress(done: int, total: int, r: dict) -> None:
            e = r["ekf"]
            print(f"[{done}/{total}] {r['scenario']} seed {r['seed']}: EKF drift {_text(e['drift_percent'], 2)} %, "
                  f"NEES {_text(e['nees_mean'], 1)} ({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)

        result = fly_table(config, scenarios, seeds, duration, jobs, progress, wait, not args.exact_start,
                           not args.no_target)
        if args.json:
            print(json.dumps(result))
        else:
            _print_table(result)
        return 0
    scenario, seed = scenarios[0], seeds[0]
    run = fly(config, scenario, seed, duration, wait_s=wait, place_start=not args.exact_start,
              target=not args.no_target, record=args.record)
    result = report(run)
    if args.plot:
        from gcs.eval.plots import write_figures  # matplotlib only when plotting

        result["plots"] = [str(p) for p in write_figures(run, args.plot)]
    if args.tum:
        result["tum"] = {name: str(p) for name, p in write_tum_files(run, args.tum).items()}
    if args.json:
        print(json.dumps(result))
    else:
        print_report(result, f"{scenario} seed {seed}")
    return 0


def print_report(result: dict, title: str) -> None:
    """One run's :func:`report` as a few lines of text."""
    print(f"{title}: {result['duration_s']:g} s, {result['frames']} frames, {result['distance_m']:.2f} m travelled")
    for name in ("ekf", "imu"):
        m = result[name]
        nees = "" if m["nees_mean"] is None else (f", NEES {_text(m['nees_mean'], 2)} "
                                                  f"(95 % bounds {m['nees_bounds95']})")
        sim3 = "" if "sim3_scale" not in m else (f", Sim(3) ATE {_text(m['ate_rmse_sim3_m'], 3)} m "
                                                 f"at scale {_text(m['sim3_scale'], 3)}")
        print(f"  {name}: ATE {_text(m['ate_rmse_m'], 3)} m{sim3}, RPE({result['rpe_delta_s']:g} s) "
              f"{_text(m['rpe_m'], 3)} m, drift {_text(m['drift_percent'], 2)} %{nees}")
    e = result["ekf"]
    if "sim3_scale" in e:  # no known target: nothing to acquire
        ok = f"  ekf vision updates in {_text(_percent(e['vision_ok_fraction']), 0)} % of the frames"
    else:
        ok = (f"  ekf status ok in {_text(_percent(e['ok_fraction_after_acquisition']), 0)} % of the frames after "
              f"the target's acquisition at {_text(e['target_acquired_s'], 1)} s")
    print(f"{ok}; {e['restarts']} restarts; "
          f"phases {', '.join(f'{k} {100 * v:.0f} %' for k, v in e['phase_fraction'].items())}")


def _percent(fraction: float | None) -> float | None:
    return None if fraction is None else 100.0 * fraction


def _text(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _digits(value: float | None) -> int:
    """Decimals for a length that may be millimetres or kilometres."""
    return 0 if value is not None and abs(value) >= 10 else 3


__all__ = ["EvalRun", "PathPilot", "PilotConfig", "Track", "fly", "fly_table", "frame_nees", "main", "parse_seeds",
           "parse_scenarios", "print_report", "report", "score", "summarize", "tum_paths", "write_tum_files"]
