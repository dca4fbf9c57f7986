"""A run's rows (the truth and both estimates at every frame) and its scores against the truth.

The metrics (:mod:`gcs.eval.metrics`) are unaligned, since W is fixed at take-off; the report adds
the SE(3)-aligned ATE for the shape alone. Without the known target the EKF is monocular VIO whose
scale only the IMU gives; the report then adds the Sim(3)-aligned ATE and its scale, as the VIO
literature scores such an estimator. Distance travelled is the truth's path length over the run;
drift is the final error over it. IMU-only dead reckoning has no covariance, so no NEES. The
lock-step run (:mod:`gcs.eval.run`), the live one (:mod:`gcs.eval.live`) and a recording's
(:mod:`gcs.eval.offline`) are all scored here, alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gcs.errors import EvalError
from gcs.eval import metrics
from gcs.geometry import quat_multiply
from gcs.messages import EkfPhase, EkfSnapshot, PoseEstimate, SimTruth

RPE_DELTA_S = 1.0  # the RPE's time delta (gcs.eval.metrics explains why time, not distance)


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
        draws: the world flown (``{"world": "ideal"}``, or the real drone's calibration errors and
            per-unit IMU errors: :func:`gcs.sim.perturb.real_world`); ``None``: not known (a
            recording's).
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
    draws: dict | None = None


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
    ``phase_fraction`` (phase → fraction of the frames), ``restarts`` (times it entered
    ``recovering``), and whether "ok" was honest: ``ok_error_max_m`` (the largest position
    error of a frame with status ok or target_acquired; ``None`` without one) and ``ok_over_1m``
    (how many such frames were more than 1 m off)."""
    phase = run.ekf_phase
    after = run.t_s >= run.target_acquired_s if run.target_acquired_s is not None else None
    ok = np.isin(run.ekf_status, ("ok", "target_acquired"))
    error_m = np.linalg.norm(run.ekf.p_B_in_W_m - run.truth.p_B_in_W_m, axis=1) if len(ok) else np.zeros(0)
    ok_errors = error_m[ok & np.isfinite(error_m)]
    names, counts = np.unique(phase.astype(str), return_counts=True) if len(phase) else ([], [])
    entered = (phase[1:] == EkfPhase.RECOVERING.value) & (phase[:-1] != EkfPhase.RECOVERING.value)
    return {
        "ok_fraction_after_acquisition": None if after is None or not after.any() else round(float(ok[after].mean()), 4),
        "phase_fraction": {str(n): round(int(c) / len(phase), 4) for n, c in zip(names, counts)},
        "restarts": int(entered.sum()),
        "ok_error_max_m": round(float(ok_errors.max()), 4) if len(ok_errors) else None,
        "ok_over_1m": int((ok_errors > 1.0).sum()),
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
        **({} if run.draws is None else {"world": run.draws["world"], "draws": run.draws}),
        "wall_s": round(run.wall_s, 3),
        "imu": score(run, run.imu, rpe_delta_s),
        "ekf": ekf,
    }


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


__all__ = ["EkfRow", "EvalRun", "Recorder", "Track", "frame_nees", "report", "score", "status_figures", "summarize"]
