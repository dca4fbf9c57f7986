"""Synthetic pipeline snapshots with a known moving pose, for the 3D view's tests."""

from __future__ import annotations

import time

import numpy as np

from gcs.geometry import euler_zyx_to_quat
from gcs.messages import (
    DroneState,
    EkfSnapshot,
    FlightState,
    FlowResult,
    Frame,
    LaserReading,
    PoseEstimate,
    SimTruth,
    Snapshot,
)


def target_grid_W(columns: int = 7, rows: int = 5, square_m: float = 0.075) -> np.ndarray:
    """(rows·columns, 3) inner corners [m] of a checkerboard on the wall x = 1.59 m, row by row."""
    gy, gz = np.meshgrid(np.arange(columns) * square_m, np.arange(rows) * square_m)
    y = (columns - 1) * square_m / 2 - gy.ravel()
    z = 1.0 + (rows - 1) * square_m / 2 - gz.ravel()
    return np.column_stack([np.full(y.size, 1.59), y, z])


def circle_pose(k: int, n: int, radius_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Pose k of n on a half circle at 1 m height, facing along the path: (p_B_in_W_m, q_WB)."""
    angle = np.pi * k / n
    p_B_in_W_m = np.array([radius_m * np.sin(angle), radius_m * (1 - np.cos(angle)), 1.0])
    return p_B_in_W_m, euler_zyx_to_quat(0.0, 0.0, angle)


def make_snapshot(k: int, p_B_in_W_m: np.ndarray, q_WB: np.ndarray, *,
                  p_dead_reckoning_W_m: np.ndarray | None = None, truth: bool = True,
                  image: np.ndarray | None = None) -> Snapshot:
    """A snapshot at frame k: truth (optional) at the pose, dead reckoning at its own position.

    Args:
        k: frame number (30 fps).
        p_B_in_W_m, q_WB: the true pose.
        p_dead_reckoning_W_m: the dead-reckoned position, ``None`` for no dead reckoning.
        truth: include the simulator truth.
        image: (360, 640, 3) uint8 BGR frame; a colour gradient moving with k when omitted.
    """
    t_s = k / 30.0
    if image is None:
        image = np.zeros((360, 640, 3), np.uint8)
        image[..., 0] = (np.arange(640) // 3 + 5 * k) % 256
        image[..., 1] = (np.arange(360) * 255 // 359)[:, None]
        image[..., 2] = 128
    roll, pitch, yaw = 0.0, 0.0, float(2 * np.arctan2(q_WB[3], q_WB[0]))
    sim_truth = (SimTruth(t_s, p_B_in_W_m, q_WB, np.zeros(3), laser_range_m=1.0, collided=False)
                 if truth else None)
    state = DroneState(t_s, FlightState.FLYING, 80.0, roll, pitch, yaw, float(p_B_in_W_m[2]),
                       np.zeros(3), truth=sim_truth)
    empty = np.zeros((0, 2), np.float32)
    flow = FlowResult(t_s, empty, empty, empty, empty, 0.0, 0.0, 0.0, 0.0, 0.0)
    laser = LaserReading(t_s, valid=False, reason="no dot")
    dead_reckoning = (None if p_dead_reckoning_W_m is None
                      else PoseEstimate(t_s, p_dead_reckoning_W_m, q_WB, np.zeros(3)))
    frame = Frame(t_s, image, k, received_s=time.monotonic())
    return Snapshot(t_s, frame, state, flow, laser, dead_reckoning)


def flight(n: int) -> list[Snapshot]:
    """n snapshots along the half circle; dead reckoning drifts sideways by 1 cm a frame."""
    snapshots = []
    for k in range(n):
        p_B_in_W_m, q_WB = circle_pose(k, n)
        drift_W_m = np.array([0.0, 0.01 * k, 0.0])
        snapshots.append(make_snapshot(k, p_B_in_W_m, q_WB, p_dead_reckoning_W_m=p_B_in_W_m + drift_W_m))
    return snapshots


def ekf_snapshot(t_s: float, p_B_in_W_m: np.ndarray, q_WB: np.ndarray, features_W_m: np.ndarray,
                 confidence: np.ndarray, sigma_m: np.ndarray, position_sigma_m: float = 0.05) -> EkfSnapshot:
    """An EKF estimate at the given pose with the given map (ids 0..N-1, none matched)."""
    n = len(features_W_m)
    covariance = np.diag([position_sigma_m**2] * 3 + [1e-4] * 3)
    return EkfSnapshot(
        t_s, p_B_in_W_m, q_WB, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), covariance,
        np.eye(3) * 1e-4, np.full(6, 1e-3), np.arange(n), np.asarray(features_W_m, float),
        np.asarray(confidence, float), np.asarray(sigma_m, float), np.zeros(n, bool), np.zeros(n, bool),
        np.zeros(n, bool), n, 0, 0, 0, True, "ok", True,
    )
