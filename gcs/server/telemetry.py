"""What the dashboard is sent 25 times a second (``/ws/telemetry``), as a typed model.

:class:`Telemetry` is the contract between the station and the browser: the station builds one
per tick (:func:`telemetry`), ``GET /api/telemetry/schema`` serves its JSON schema, and the
dashboard checks at start-up that every field it reads is in that schema. Numbers that are not
finite (NaN: a source that does not report a value) go out as ``null``. Names say frame and unit
as in the code: ``p_B_in_W_m`` (B's position in W [m]), ``q_WB`` (B-to-W rotation, w x y z),
``v_B_in_W_mps`` (B's velocity in W [m/s]).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict

from gcs.messages import DroneState, EkfPhase, EkfSnapshot, FlightState, ImuSample, LinkHealth, Snapshot

Vector = list[float | None]
Matrix = list[list[float | None]]


class _Model(BaseModel):
    model_config = ConfigDict(ser_json_inf_nan="null", extra="forbid")


class Attitude(_Model):
    roll_rad: float | None
    pitch_rad: float | None
    yaw_rad: float | None


class ImuReading(_Model):
    accel_mps2: Vector
    gyro_rad_s: Vector


class FlowReading(_Model):
    sum_left: float | None
    sum_right: float | None
    omega: float | None
    yaw_command: float | None
    confidence: float | None
    ttc_s: float | None
    features: int


class LaserReading(_Model):
    valid: bool
    range_m: float | None
    ttc_s: float | None
    reason: str


class TruthPose(_Model):
    p_B_in_W_m: Vector
    q_WB: Vector
    v_B_in_W_mps: Vector
    collided: bool


class ImuPose(_Model):
    p_B_in_W_m: Vector
    q_WB: Vector


class EkfPose(_Model):
    p_B_in_W_m: Vector
    q_WB: Vector
    v_B_in_W_mps: Vector
    position_sigma_m: Vector
    attitude_sigma_rad: Vector
    position_covariance: Matrix
    pose_covariance: Matrix
    accel_bias_mps2: Vector
    gyro_bias_rad_s: Vector
    status: str
    vision_ok: bool
    target_acquired: bool
    phase: str
    phase_reason: str
    features: int
    in_view: int
    matched: int
    processing_ms: float | None


class Poses(_Model):
    """The poses of the newest frame through the estimators, all at its time ``t_s``."""

    t_s: float | None
    imu: ImuPose | None
    truth: TruthPose | None
    ekf: EkfPose | None


class PhaseWhy(_Model):
    phase: str
    reason: str


class LinkAges(_Model):
    connected: bool
    navdata_age_s: float | None
    video_age_s: float | None


class Telemetry(_Model):
    t_s: float | None
    flight_state: str
    mode: str
    camera: str
    battery_percent: float | None
    attitude: Attitude | None
    altitude_m: float | None
    velocity_mps: Vector | None
    imu: ImuReading | None
    flow: FlowReading | None
    laser: LaserReading | None
    pose: Poses
    ekf_phase: PhaseWhy
    link: LinkAges
    fps: float
    latency_ms: float | None
    counters: dict[str, float | int | None]


ON_GROUND = PhaseWhy(phase=EkfPhase.ON_GROUND.value, reason="on the ground: the filter starts at take-off")


def telemetry(state: DroneState | None, estimated: Snapshot | None, seen: Snapshot | None, imu: ImuSample | None,
              health: LinkHealth, *, mode: str, camera: str, fps: float, latency_ms: float,
              counters: dict) -> Telemetry:
    """One tick's telemetry.

    Args:
        state: the drone's newest state.
        estimated: the newest frame through the estimators (its poses compare at one time).
        seen: the newest frame through vision (flow and laser).
        imu: the newest IMU sample.
    """
    at_frame = estimated.state if estimated is not None and estimated.state is not None else state
    truth = None if at_frame is None else at_frame.truth
    ekf = None if estimated is None else estimated.ekf
    dead_reckoning = None if estimated is None else estimated.dead_reckoning
    return Telemetry(
        t_s=None if state is None else state.t_s,
        flight_state=(state.flight_state if state else FlightState.UNKNOWN).value,
        mode=mode,
        camera=camera,
        battery_percent=None if state is None else state.battery_percent,
        attitude=None if state is None else Attitude(roll_rad=state.roll_rad, pitch_rad=state.pitch_rad,
                                                     yaw_rad=state.yaw_rad),
        altitude_m=None if state is None else state.altitude_m,
        velocity_mps=None if state is None else _vector(state.velocity_mps),
        imu=None if imu is None else ImuReading(accel_mps2=_vector(imu.accel_mps2), gyro_rad_s=_vector(imu.gyro_rad_s)),
        flow=None if seen is None else FlowReading(
            sum_left=seen.flow.sum_left, sum_right=seen.flow.sum_right, omega=seen.flow.omega,
            yaw_command=seen.flow.yaw_command, confidence=seen.flow.confidence, ttc_s=seen.flow.ttc_s,
            features=len(seen.flow.points_left) + len(seen.flow.points_right)),
        laser=None if seen is None else LaserReading(valid=seen.laser.valid, range_m=seen.laser.range_m,
                                                     ttc_s=seen.laser.ttc_s, reason=seen.laser.reason),
        pose=Poses(
            t_s=None if estimated is None else estimated.t_s,
            imu=None if dead_reckoning is None else ImuPose(p_B_in_W_m=_vector(dead_reckoning.p_B_in_W_m),
                                                            q_WB=_vector(dead_reckoning.q_WB)),
            truth=None if truth is None else TruthPose(p_B_in_W_m=_vector(truth.p_B_in_W_m), q_WB=_vector(truth.q_WB),
                                                       v_B_in_W_mps=_vector(truth.v_B_in_W_mps), collided=truth.collided),
            ekf=None if ekf is None else _ekf_pose(ekf)),
        ekf_phase=ON_GROUND if ekf is None else PhaseWhy(phase=ekf.phase.value, reason=ekf.phase_reason),
        link=LinkAges(connected=health.connected, navdata_age_s=health.navdata.age_s, video_age_s=health.video.age_s),
        fps=fps,
        latency_ms=latency_ms,
        counters=counters,
    )


def _ekf_pose(ekf: EkfSnapshot) -> EkfPose:
    """The EKF's pose, its uncertainty and the state of its map."""
    P = np.asarray(ekf.pose_covariance, dtype=float)
    return EkfPose(
        p_B_in_W_m=_vector(ekf.p_B_in_W_m), q_WB=_vector(ekf.q_WB), v_B_in_W_mps=_vector(ekf.v_B_in_W_mps),
        position_sigma_m=_vector(np.sqrt(np.clip(np.diag(P)[:3], 0.0, None))),
        attitude_sigma_rad=_vector(np.sqrt(np.clip(np.diag(P)[3:6], 0.0, None))),
        position_covariance=P[:3, :3].tolist(), pose_covariance=P.tolist(),
        accel_bias_mps2=_vector(ekf.accel_bias_mps2), gyro_bias_rad_s=_vector(ekf.gyro_bias_rad_s),
        status=ekf.status, vision_ok=ekf.vision_ok, target_acquired=ekf.target_acquired, phase=ekf.phase.value,
        phase_reason=ekf.phase_reason, features=len(ekf.feature_ids), in_view=ekf.n_in_view, matched=ekf.n_matched,
        processing_ms=ekf.processing_ms)


def _vector(values: Sequence[float] | np.ndarray) -> list[float]:
    return np.asarray(values, dtype=float).tolist()


__all__ = ["Telemetry", "telemetry"]
