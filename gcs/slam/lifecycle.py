"""The EKF's lifecycle: when it runs, when it is lost, how it finds its way back (no I/O).

An operator waits on the ground, takes off, flies, lands and takes off again; the link drops, the
view goes blank, the operator resets the filter. :class:`EkfLifecycle` wraps :class:`~gcs.slam.ekf.Ekf`
so that none of this lets the estimate wander off silently. The phases (:class:`~gcs.messages.EkfPhase`):

- **on the ground** (landed, or in emergency): the filter does not run, so it cannot drift; the
  last estimate is kept for display.
- **acquiring**: from the first IMU sample after take-off, W is fixed there (origin, level,
  heading along x), the filter integrates the IMU and looks for the known target (when the
  source knows one), whose corners give it position, attitude and scale. Without a target, or
  without seeing it within ``acquire_timeout_s``, it tracks natural features as plain monocular
  VIO (scale from the IMU and the depth priors only), and says so.
- **tracking**: vision updates the filter.
- **recovering**: lost (no vision update for ``lost_after_s``, or a position σ beyond
  ``max_position_sigma_m``), or reset by the operator. The filter restarts at its current
  estimate (pose and covariance kept, at least ``min_restart_*``; velocity from the drone's own
  navdata), with an empty map, in the same W, and tracks natural features again; it is tracking
  again after ``recovered_after_frames`` vision updates in a row. A restart resets the velocity,
  so the position's error grows at most linearly while vision is out: never kilometres.

The status a snapshot gives is honest: ``ok`` (a vision update) only while the filter's own
bound on its position error, ``ok_error_sigmas`` σ on its worst axis, is within
``ok_error_bound_m`` (:func:`honest_status`); a vision update with a larger σ (after an IMU gap
coasted blind, a restart that kept the covariance) is ``uncertain``.

Whenever the filter is without the target's scale (recovering, or VIO) it looks for the target
every ``target_search_every_frames`` frames where the target is predicted to be (a search of a
whole textured frame costs tens of ms); found, it re-initialises from it: the PnP pose of the
corners, then the target's own update (as at take-off).

What the filter does not see here: a lost link. Navdata silence shows as IMU gaps, which the filter
bridges (``EkfConfig.max_imu_gap_s``).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import cv2
import numpy as np

from gcs.config import Config, LifecycleConfig
from gcs.geometry import quat_to_rotation
from gcs.messages import DroneState, EkfPhase, EkfSnapshot, FlightState, Frame, ImuSample
from gcs.slam.ekf import Ekf
from gcs.slam.target import find_target, pose_from_target, predicted_roi
from gcs.slam.update import camera_centre, camera_rotation

log = logging.getLogger(__name__)

AIRBORNE = frozenset({FlightState.TAKING_OFF, FlightState.HOVERING, FlightState.FLYING, FlightState.LANDING})
GROUNDED = frozenset({FlightState.LANDED, FlightState.EMERGENCY})  # unknown and init change nothing


class EkfLifecycle:
    """Runs the EKF through its phases (module docstring).

    Feed it every drone state and IMU sample in time order (a state before the IMU sample of the
    same navdata packet), and each frame after the samples that precede it.

    Args:
        config: the EKF's, the lifecycle's and the camera's options.
        target_corners_W: (N, 3) the known target's corners in W [m], or ``None``.
    """

    def __init__(self, config: Config, target_corners_W: np.ndarray | None = None) -> None:
        self._config = config
        self._life = config.lifecycle
        self._target_W = None if target_corners_W is None else np.asarray(target_corners_W, dtype=float)
        self._ekf = Ekf(config)
        self._flying = False
        self._velocity_B: np.ndarray | None = None  # the drone's own estimate, from navdata
        self._last: EkfSnapshot | None = None
        self._set_phase(EkfPhase.ON_GROUND, "on the ground: the filter starts at take-off", 0.0)
        self._last_update_s = -math.inf
        self._updates_in_row = 0
        self._frames_since_search = 0

    # -------------------------------------------------------------------------------------------
    # Inputs

    def feed_state(self, state: DroneState) -> None:
        """A drone state: take-off starts the filter, landing stops it."""
        if np.all(np.isfinite(state.velocity_mps)):
            self._velocity_B = np.asarray(state.velocity_mps, dtype=float)
        if not self._flying and state.flight_state in AIRBORNE:
            self._take_off(state.t_s)
        elif self._flying and state.flight_state in GROUNDED:
            self._flying = False
            self._set_phase(EkfPhase.ON_GROUND, f"{state.flight_state.value}: the filter restarts at the next "
                            "take-off", state.t_s)

    def feed_imu(self, sample: ImuSample) -> None:
        """An IMU sample: propagates the filter while flying."""
        if self._flying:
            self._ekf.feed_imu(sample)

    def feed_frame(self, frame: Frame) -> EkfSnapshot | None:
        """A frame: the filter's update and the phase it leads to. ``None`` before the first flight."""
        if not self._flying:
            return None if self._last is None else self._with_phase(self._last)
        if self._target_W is not None and self._phase != EkfPhase.ACQUIRING and not self._ekf_has_target():
            self._frames_since_search += 1
            if self._frames_since_search >= self._life.target_search_every_frames:
                self._frames_since_search = 0
                self._reinitialise_from_target(frame)
        if frame.camera != "front":
            # The filter's camera model is the front camera's: a bottom-camera frame only shows.
            return None if self._last is None else self._with_phase(self._last)
        snapshot = self._ekf.feed_frame(frame)
        if self._phase != EkfPhase.ACQUIRING and self._ekf.waiting_for_target:
            self._ekf.stop_waiting_for_target()  # the re-initialisation's target update was refused
        self._advance(snapshot, frame.t_s)
        self._last = snapshot
        return self._with_phase(snapshot)

    def reset(self, reason: str = "reset by the operator") -> None:
        """Restart the filter at its current estimate with an empty map (W kept); on the ground
        there is nothing to restart (the next take-off starts it)."""
        state = self._ekf.state
        if self._flying and state is not None:
            self._restart(state.t_s, reason)

    # -------------------------------------------------------------------------------------------
    # Phases

    def _take_off(self, t_s: float) -> None:
        self._flying = True
        self._ekf.reset()
        self._last_update_s, self._updates_in_row, self._frames_since_search = t_s, 0, 0
        if self._target_W is None:
            self._set_phase(EkfPhase.ACQUIRING, "no known target: monocular VIO, scale from the IMU only", t_s)
        else:
            self._ekf.init_target(self._target_W)
            self._set_phase(EkfPhase.ACQUIRING, "looking for the known target", t_s)

    def _advance(self, snapshot: EkfSnapshot, t_s: float) -> None:
        life = self._life
        if snapshot.vision_ok:
            self._last_update_s = t_s
            self._updates_in_row += 1
        else:
            self._updates_in_row = 0
        if self._phase == EkfPhase.ACQUIRING:
            if snapshot.target_acquired:
                self._set_phase(EkfPhase.TRACKING, "the known target fixed position, attitude and scale", t_s)
            elif self._target_W is None and snapshot.vision_ok:
                self._set_phase(EkfPhase.TRACKING, "monocular VIO: no known target, scale from the IMU only", t_s)
            elif self._target_W is not None and t_s - self._phase_since_s >= life.acquire_timeout_s:
                self._ekf.stop_waiting_for_target()
                self._last_update_s = t_s
                self._set_phase(EkfPhase.RECOVERING, f"no known target seen in {life.acquire_timeout_s:g} s: "
                                "monocular VIO without its scale", t_s)
            return
        if self._phase == EkfPhase.RECOVERING and (
                snapshot.target_acquired or self._updates_in_row >= life.recovered_after_frames):
            scale = "with the target's scale" if snapshot.target_acquired else "without the target's scale"
            self._set_phase(EkfPhase.TRACKING, f"tracking again, {scale}, after: {self._reason}", t_s)
            return
        sigma = float(np.sqrt(np.max(np.diag(snapshot.pose_covariance)[:3])))
        if t_s - self._last_update_s >= life.lost_after_s:
            self._restart(t_s, f"lost (no vision update for {t_s - self._last_update_s:.1f} s)")
        elif sigma > life.max_position_sigma_m and t_s - self._phase_since_s >= life.lost_after_s:
            self._restart(t_s, f"lost (position σ {sigma:.1f} m)")

    def _restart(self, t_s: float, reason: str) -> None:
        """Restart at the current estimate (module docstring)."""
        life, state = self._life, self._ekf.state
        P = state.P
        sigma_p = np.maximum(np.sqrt(np.clip(np.diag(P)[0:3], 0.0, None)), life.min_restart_position_sigma_m)
        sigma_th = np.maximum(np.sqrt(np.clip(np.diag(P)[3:6], 0.0, None)), life.min_restart_attitude_sigma_rad)
        v_B_in_W_mps, sigma_v = self._navdata_velocity_W(state.q_WB)
        self._ekf.restart(state.t_s, state.p_B_in_W_m, state.q_WB, v_B_in_W_mps, np.concatenate([sigma_p, sigma_th, sigma_v]))
        self._last_update_s, self._updates_in_row, self._frames_since_search = t_s, 0, 0
        log.info("EKF %s at t=%.2f s: restarted at p_B_in_W_m=%s", reason, t_s, np.round(state.p_B_in_W_m, 2))
        self._set_phase(EkfPhase.RECOVERING, f"{reason}: restarted at the last estimate", t_s)

    def _reinitialise_from_target(self, frame: Frame) -> None:
        """Look for the target where it is predicted; seen, restart at its PnP pose and let the next
        update acquire it."""
        cam, e, state = self._config.camera, self._config.ekf, self._ekf.state
        if state is None:
            return
        corners_C = (self._target_W - camera_centre(state, cam)) @ camera_rotation(state, cam)  # rows: R_CW (x − c)
        roi = predicted_roi(corners_C, cam, self._life.target_search_margin)
        if roi is None:
            return
        image = frame.image
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        px = find_target(grey, e.target_cols, e.target_rows, roi)
        pose = None if px is None else pose_from_target(px, self._target_W, cam)
        if pose is None:
            return
        p_B_in_W_m, q_WB, ordered, rms = pose
        v_B_in_W_mps, sigma_v = self._navdata_velocity_W(q_WB)
        life = self._life
        sigmas = np.concatenate([np.full(3, life.target_position_sigma_m), np.full(3, life.target_attitude_sigma_rad),
                                 sigma_v])
        self._ekf.restart(frame.t_s, p_B_in_W_m, q_WB, v_B_in_W_mps, sigmas)
        self._ekf.init_target(self._target_W, corners_px=ordered)
        log.info("EKF re-initialised from the known target at t=%.2f s (PnP rms %.2f px): p_B_in_W_m=%s", frame.t_s, rms,
                 np.round(p_B_in_W_m, 2))
        self._set_phase(EkfPhase.RECOVERING, "re-initialised from the known target", frame.t_s)

    def _navdata_velocity_W(self, q_WB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The drone's own velocity estimate in W and its σ (3,) for a restart (zero, ±1 m/s,
        without one)."""
        if self._velocity_B is None:
            return np.zeros(3), np.full(3, 1.0)
        return quat_to_rotation(q_WB) @ self._velocity_B, np.full(3, self._life.restart_velocity_sigma_mps)

    def _ekf_has_target(self) -> bool:
        """The filter has the target's scale, or is about to take it."""
        return self._ekf.waiting_for_target or self._ekf.target_acquired

    def _set_phase(self, phase: EkfPhase, reason: str, t_s: float) -> None:
        self._phase, self._reason, self._phase_since_s = phase, reason, t_s

    def _with_phase(self, snapshot: EkfSnapshot) -> EkfSnapshot:
        status = honest_status(snapshot.status, snapshot.pose_covariance, self._life)
        return dataclasses.replace(snapshot, phase=self._phase, phase_reason=self._reason, status=status)


def honest_status(status: str, pose_covariance: np.ndarray, life: LifecycleConfig) -> str:
    """``status`` as the EKF gave it, but ``uncertain`` for an ``ok`` whose position bound
    (``life.ok_error_sigmas`` × the largest position σ, from the (6, 6) ``pose_covariance``
    [m², rad²], position first) exceeds ``life.ok_error_bound_m``: a vision update alone does not
    make a position an operator may trust to a metre."""
    if status != "ok":
        return status
    P = np.asarray(pose_covariance, dtype=float)
    variances = np.diag(P)[:3] if P.shape[:2] == (6, 6) else np.array([math.inf])
    sigma_m = math.sqrt(float(np.max(variances))) if np.all(np.isfinite(variances)) else math.inf
    return "ok" if life.ok_error_sigmas * sigma_m <= life.ok_error_bound_m else "uncertain"
