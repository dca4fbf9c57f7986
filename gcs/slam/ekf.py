"""The EKF manager: ``feed_imu`` for every IMU sample, ``feed_frame`` for every frame (paper §5).

Per frame (the paper's filter loop, with Civera 2010's 1-point RANSAC):

1. propagate to the frame time (the last IMU sample held over the remainder);
2. before the known target is acquired (when one was given with :meth:`Ekf.init_target`): look for
   the checkerboard; once found, its corners enter the map as XYZ features at their known
   positions and the detected pixels update the state (iterated, since the pose may have drifted
   while only the IMU was integrated), which fixes position, attitude and scale (paper §4.2);
3. predict every feature; those out of view are deleted (only visible features are kept);
4. active search of each one's patch inside its innovation ellipse (NCC ≥ 0.80), the patch first
   warped from the view it was cut in to the predicted view (MonoSLAM; without it, patches stop
   matching once the view has changed by a few tens of % and features live ~1.6 s);
5. 1-point RANSAC on the matches, the EKF update with its inliers, then the rest re-predicted and
   accepted by a χ² gate in a second update;
6. confidence up for the accepted, down for the others; deletion below the threshold, and of
   features whose running mean residual after the updates exceeds ``max_mean_residual_px`` (they
   match, but disagree with the map: a corner on a depth edge slides as the view changes);
7. inverse-depth features whose depth measurements have come to outweigh their prior become
   mature: the prior is taken back out of every estimate it has reached (it is a bias once it is
   no longer needed; :func:`gcs.slam.state.remove_prior`); those whose linearity index is small
   become XYZ;
8. when fewer than ``min_matched_features`` natural features (the known target's corners do not
   count) were accepted: Shi–Tomasi corners in empty image cells, away from the known target's
   outline, become new inverse-depth features, up to ``max_features`` natural ones.

Whatever comes in (no texture, lost frames, IMU gaps, corrupt samples), nothing non-finite enters
the state: updates that would are refused, and the filter degrades to propagation.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import cv2
import numpy as np

from gcs.config import Config
from gcs.errors import SlamError
from gcs.geometry import camera_mount, euler_zyx_to_quat, level_attitude, project, quat_to_rotation
from gcs.inertial import GRAVITY_MPS2
from gcs.messages import EkfSnapshot, Frame, ImuSample
from gcs.slam import features as feat
from gcs.slam.blas import single_threaded_blas
from gcs.slam.propagate import propagate
from gcs.slam.target import find_target
from gcs.slam.state import (
    BA_SLICE, BG_SLICE, IMU_CALIBRATION_SLICE, IMU_DIM, INVERSE_DEPTH, POSE_SLICE, TD_SLICE, V_SLICE, XYZ,
    Feature, State, augment, covariance_times, ekf_update, remove_features, remove_prior, reparametrize,
)
from gcs.slam.update import (
    Prediction, add_time_offset_columns, camera_centre, camera_rotation, in_image, innovation_covariances,
    measurement_fn, one_point_ransac, predict, search_patches,
)

log = logging.getLogger(__name__)

RHO_MIN_PER_M = 0.01  # inverse-depth features nearer infinity are drawn at 100 m
SIGMA_CAP_M = 100.0
LEVEL_TOLERANCE_SIGMAS = 5.0  # a first sample tilted beyond this × init_tilt_sigma_rad: the body is not level
START_SAMPLES = 20  # ...and its attitude is that of the mean specific force of this many samples (0.1 s at 200 Hz)


class Ekf:
    """MonoSLAM-style EKF visual-inertial odometry with the IMU as control input.

    W is fixed where the filter starts (at the first IMU sample, or :meth:`reset`): origin, level,
    x along the camera's optical axis seen from above (the AR.Drone's: the body's x), at rest, as
    the drone sits before take-off. A body that starts level (its first sample's specific force
    within ``LEVEL_TOLERANCE_SIGMAS`` tilt priors of its z: the AR.Drone on the floor) is taken as
    level, its tilt left to the prior ``EkfConfig.init_tilt_sigma_rad``; one that does not (EuRoC's
    IMU has x up) takes its tilt from gravity: the mean specific force of its first
    ``START_SAMPLES`` samples, which the filter waits for (never past a frame) before it starts at
    the first one's time. The known target's corners are given in W, i.e. relative to where the
    drone was put before take-off, which is true only to within the start prior
    (``EkfConfig.init_position_sigma_m``, ``init_yaw_sigma_rad``).

    Args:
        config: uses ``config.ekf``, ``config.imu`` (noise densities) and ``config.camera``.
    """

    def __init__(self, config: Config) -> None:
        self._config = config
        self._ekf = config.ekf
        self._target_W: np.ndarray | None = None
        self._target_px: np.ndarray | None = None
        self.reset()

    # -------------------------------------------------------------------------------------------
    # Control

    def reset(self) -> None:
        """Forget everything: the next IMU sample starts the filter again at the origin.

        The known target, if one was given, is looked for again.
        """
        e, imu = self._ekf, self._config.imu
        sigmas = np.concatenate([
            np.full(3, e.init_position_sigma_m),
            [e.init_tilt_sigma_rad, e.init_tilt_sigma_rad, e.init_yaw_sigma_rad],
            np.full(3, e.init_velocity_sigma_mps),
            np.asarray(e.accel_bias_prior_mps2) if any(e.accel_bias_prior_mps2) else np.full(3, max(imu.accel_turn_on_bias, 1e-6)),
            np.full(3, max(imu.gyro_turn_on_bias, 1e-9)),
            [e.camera_time_offset_sigma_s],  # 0: the offset is taken as known, and so on
            np.full(3, e.camera_rotation_sigma_rad),
            np.asarray(e.intrinsics_sigma_px, dtype=float),
            np.full(3, e.accel_scale_sigma),  # 0: the unit's scale and axes are taken as exact
            np.full(3, e.gyro_scale_sigma),
            np.full(3, e.gyro_misalignment_sigma_rad),
        ])
        self._state: State | None = None
        self._start_samples: list[tuple[float, np.ndarray, np.ndarray]] = []  # (t, f_B, ω_B) of a tilted start
        self._P0 = np.diag(sigmas**2)
        self._last_u: tuple[np.ndarray, np.ndarray] | None = None
        self._last_u_t = -math.inf  # when the last sample held in _last_u was measured
        self._blind_s = 0.0  # time coasted without IMU (:meth:`_bridge`)
        self._next_id = 0
        self._rng = np.random.default_rng(e.ransac_seed)
        self._target_acquired = False
        self._waiting_for_target = self._target_W is not None
        self._frames_waiting = 0
        self._imu_since_frame = 0
        self._imu_dropped = 0
        self._last: EkfSnapshot | None = None

    def _new_state(self, t_s: float, P: np.ndarray) -> State:
        """A state at ``t_s`` with covariance ``P``, its camera's calibration at the prior's mean
        (the configured camera and time offset)."""
        state = State(t_s, P)
        state.t_d_s = self._ekf.camera_time_offset_s
        state.camera = self._config.camera
        return state

    def init_target(self, target_corners_W: np.ndarray, corners_px: np.ndarray | None = None) -> None:
        """Give the known target (paper §4.2): its inner corners' positions in W, row by row.

        Until the target is acquired the filter only propagates and looks for it (a
        ``target_cols × target_rows`` checkerboard) in every frame; ``corners_px`` (N, 2), when
        given, are taken as the detections in the next frame instead.

        Raises:
            SlamError: the arrays have the wrong shape or are not finite.
        """
        e = self._ekf
        n = e.target_cols * e.target_rows
        corners = np.asarray(target_corners_W, dtype=float)
        if corners.shape != (n, 3) or not np.all(np.isfinite(corners)):
            raise SlamError(f"target corners: expected a finite ({n}, 3) array, got shape {corners.shape}")
        if corners_px is not None:
            corners_px = np.asarray(corners_px, dtype=float)
            if corners_px.shape != (n, 2) or not np.all(np.isfinite(corners_px)):
                raise SlamError(f"target pixels: expected a finite ({n}, 2) array, got shape {corners_px.shape}")
        self._target_W, self._target_px = corners, corners_px
        self._target_acquired = False
        self._waiting_for_target = True
        self._frames_waiting = 0

    def stop_waiting_for_target(self) -> None:
        """Track natural features without the known target's scale (plain monocular VIO) instead of
        waiting for it; the target's outline is still kept free of new features."""
        self._waiting_for_target = False
        self._target_px = None

    def restart(self, t_s: float, p_B_in_W_m: np.ndarray, q_WB: np.ndarray, v_B_in_W_mps: np.ndarray, sigmas: np.ndarray) -> None:
        """Start again from a given estimate, with an empty map, in the same W.

        For a filter that lost its way: the pose and velocity come from elsewhere (its last good
        estimate, the target's PnP pose, the drone's own velocity) with the standard deviations
        ``sigmas`` (9,) of ``[δp (m), δθ (rad, world frame), δv (m/s)]``; the bias estimates and
        their covariance are kept (what the view does not change). Not waiting for the target
        afterwards: :meth:`init_target` again to acquire it. The camera's and the IMU's
        calibration are kept with the biases.
        """
        sigmas = np.asarray(sigmas, dtype=float)
        if sigmas.shape != (9,) or not np.all(np.isfinite(sigmas)) or np.any(sigmas <= 0.0):
            raise SlamError(f"restart: expected 9 positive finite standard deviations, got {sigmas!r}")
        old = self._state
        P = self._P0.copy()
        P[:9, :9] = np.diag(sigmas**2)
        if old is not None:
            P[BA_SLICE.start:IMU_DIM, BA_SLICE.start:IMU_DIM] = old.P[BA_SLICE.start:IMU_DIM, BA_SLICE.start:IMU_DIM]
        state = self._new_state(float(t_s), P)
        state.p_B_in_W_m, state.q_WB, state.v_B_in_W_mps = (np.array(p_B_in_W_m, dtype=float), np.array(q_WB, dtype=float),
                                            np.array(v_B_in_W_mps, dtype=float))
        if old is not None:
            state.b_a, state.b_g, state.omega_B = old.b_a.copy(), old.b_g.copy(), old.omega_B.copy()
            state.t_d_s, state.camera = old.t_d_s, old.camera
            state.s_a, state.s_g, state.m_g = old.s_a.copy(), old.s_g.copy(), old.m_g.copy()
        self._state = state
        self._start_samples = []  # a start still waiting for gravity is overruled
        self._target_acquired = False
        self._waiting_for_target = False
        self._target_px = None

    @property
    def waiting_for_target(self) -> bool:
        """The filter only propagates until it sees the known target (:meth:`init_target`)."""
        return self._waiting_for_target and not self._target_acquired

    @property
    def target_acquired(self) -> bool:
        """The known target has fixed position, attitude and scale since the last (re)start."""
        return self._target_acquired

    @property
    def state(self) -> State | None:
        """The filter's state (read it; only this class writes it)."""
        return self._state

    # -------------------------------------------------------------------------------------------
    # IMU

    def feed_imu(self, sample: ImuSample) -> None:
        """Propagate with one IMU sample (it measures the step that ends at ``sample.t_s``).

        Samples that are not finite, beyond the sensor's range or not newer than the state are
        dropped and counted. Gaps longer than one period are bridged with the previous sample
        held, at most ``max_imu_gap_s``, with inflated process noise.
        """
        e = self._ekf
        a = np.asarray(sample.accel_mps2, dtype=float)
        w = np.asarray(sample.gyro_rad_s, dtype=float)
        t = float(sample.t_s)
        if (a.shape != (3,) or w.shape != (3,) or not math.isfinite(t)
                or not all(abs(x) <= e.max_accel_mps2 for x in a.tolist())  # False for NaN and ±inf too
                or not all(abs(x) <= e.max_gyro_rad_s for x in w.tolist())):
            self._imu_dropped += 1
            return
        if self._state is None:
            self._start(t, a, w)
            return
        self._propagate_sample(t, a, w)

    def _propagate_sample(self, t: float, a: np.ndarray, w: np.ndarray) -> None:
        """Propagate the state to ``t`` with a checked sample (:meth:`feed_imu`)."""
        e = self._ekf
        dt = t - self._state.t_s
        if dt <= 0.0:
            self._imu_dropped += 1
            return
        period = 1.0 / self._config.imu.rate_hz
        if dt > 1.5 * period:  # a gap: bridge it (the last sample held, then blind), then this one's period
            self._bridge(dt - period)
            dt = t - self._state.t_s
        propagate(self._state, a, w, dt, self._config.imu, e.imu_noise_scale)
        self._last_u, self._last_u_t = (a, w), t
        self._imu_since_frame += 1

    def _start(self, t: float, a: np.ndarray, w: np.ndarray) -> None:
        """The first samples: a level start at once, a tilted one once ``START_SAMPLES`` are in
        (class docstring)."""
        if self._start_samples and t <= self._start_samples[-1][0]:
            self._imu_dropped += 1
            return
        if self._start_samples or not self._starts_level(a):
            self._start_samples.append((t, a, w))
            if len(self._start_samples) >= START_SAMPLES:
                self._start_from_gravity()
            return
        state = self._new_state(t, self._P0.copy())
        yaw = self._camera_azimuth_rad()
        if yaw != 0.0:  # W's x along the camera's axis; the AR.Drone's looks along the body's x
            state.q_WB = euler_zyx_to_quat(0.0, 0.0, -yaw)
        self._state = state
        self._last_u, self._last_u_t = (a, w), t

    def _starts_level(self, f_B: np.ndarray) -> bool:
        """The specific force ``f_B`` (3,) is within ``LEVEL_TOLERANCE_SIGMAS`` tilt priors of the
        body's z; without gravity in it (under half a g) there is nothing to level by, as before."""
        if float(np.linalg.norm(f_B)) < 0.5 * GRAVITY_MPS2:
            return True
        tilt = math.atan2(math.hypot(f_B[0], f_B[1]), f_B[2])
        return tilt <= LEVEL_TOLERANCE_SIGMAS * self._ekf.init_tilt_sigma_rad

    def _camera_azimuth_rad(self) -> float:
        """The camera's optical axis seen from above the level body: its angle from the body's x [rad]
        (0 when it looks straight up or down)."""
        axis = camera_mount(self._config.camera)[0][:, 2]
        return math.atan2(axis[1], axis[0]) if math.hypot(axis[0], axis[1]) > 1e-9 else 0.0

    def _start_from_gravity(self) -> None:
        """Start at the first waiting sample's time, level by the mean specific force of those
        waiting (at rest: gravity's reaction), then propagate through the others."""
        samples, self._start_samples = self._start_samples, []
        f_B = np.mean([a for _, a, _ in samples], axis=0)
        state = self._new_state(samples[0][0], self._P0.copy())
        state.q_WB = level_attitude(f_B, camera_mount(self._config.camera)[0][:, 2])
        self._state, self._last_u, self._last_u_t = state, samples[0][1:], samples[0][0]
        for t, a, w in samples[1:]:
            self._propagate_sample(t, a, w)
        log.info("EKF started tilted (%d samples of gravity): q_WB=%s", len(samples), np.round(state.q_WB, 4))

    def _bridge(self, duration_s: float) -> None:
        """Propagate across ``duration_s`` without IMU samples, honestly.

        Up to ``max_imu_gap_s`` after the last sample was measured, that sample is held (the
        motion of a few ms rarely changes), with the process noise × ``gap_noise_scale``. Past
        that nothing is known of the motion, so nothing is integrated as if it were: the filter
        coasts (no acceleration, no turn: the held sample's specific force and rate would
        extrapolate a manoeuvre for as long as the gap lasts) and its covariance grows as for
        an unknown acceleration and turn rate of ``blind_accel_density`` and
        ``blind_gyro_density``, so that a gap of seconds leaves a σ of metres, not centimetres.
        """
        if duration_s <= 0.0 or self._last_u is None:
            return
        e, state = self._ekf, self._state
        period = 1.0 / self._config.imu.rate_hz
        held_s = min(duration_s, max(0.0, self._last_u_t + e.max_imu_gap_s - state.t_s))
        if held_s > 0.0:
            steps = max(1, int(math.ceil(held_s / period - 1e-9)))
            scale = e.imu_noise_scale * e.gap_noise_scale
            for _ in range(steps):
                propagate(state, *self._last_u, held_s / steps, self._config.imu, scale)
        blind_s = duration_s - held_s
        if blind_s <= 1e-12:
            return
        blind_imu = dataclasses.replace(self._config.imu, accel_noise_density=e.blind_accel_density,
                                        gyro_noise_density=e.blind_gyro_density)
        steps = max(1, int(math.ceil(blind_s / e.blind_step_s - 1e-9)))
        for _ in range(steps):
            # The specific force of no acceleration, and no turn, each as the IMU would read it
            # (propagate takes the bias estimates and the scale corrections off).
            f_B = quat_to_rotation(state.q_WB).T @ np.array([0.0, 0.0, GRAVITY_MPS2]) / (1.0 + state.s_a) + state.b_a
            propagate(state, f_B, state.b_g.copy(), blind_s / steps, blind_imu)
        self._blind_s += blind_s

    # -------------------------------------------------------------------------------------------
    # Camera

    def feed_frame(self, frame: Frame) -> EkfSnapshot:
        """Run the filter loop on one frame (module docstring) and return the estimate."""
        start = time.perf_counter()
        if self._start_samples:  # a tilted start waits for gravity, but not past a frame
            self._start_from_gravity()
        if self._state is None:
            self._state = self._new_state(float(frame.t_s), self._P0.copy())
        state = self._state
        t = float(frame.t_s) if math.isfinite(frame.t_s) else state.t_s
        if self._last_u is not None and t - state.t_s > self._ekf.max_imu_gap_s:
            # Far ahead of the IMU: a frame on another clock, or the IMU has stopped. Moving the
            # filter's clock there would make every later IMU sample look old and be dropped.
            return self._snapshot(start, "bad_frame", stats=(0, 0, 0, 0), matched_ids=set())
        if t > state.t_s:
            self._bridge_to(t)
        grey = self._grey(frame.image)
        if grey is None:
            return self._snapshot(start, "bad_frame", stats=(0, 0, 0, 0), matched_ids=set())
        state.to_exposure()
        if self._waiting_for_target and not self._target_acquired:
            self._frames_waiting += 1
            # The chessboard search costs tens of ms on a frame without the board: not every frame.
            due = self._target_px is not None or (self._frames_waiting - 1) % self._ekf.target_search_every_frames == 0
            if due and self._acquire_target(grey):
                return self._snapshot(start, "target_acquired", stats=(len(self._target_W),) * 3 + (0,),
                                      matched_ids={f.id for f in state.features})
            return self._snapshot(start, "waiting_for_target", stats=(0, 0, 0, 0), matched_ids=set())
        return self._track(grey, start)

    def snapshot(self) -> EkfSnapshot | None:
        """The latest frame's snapshot (None before the first frame)."""
        return self._last

    def _bridge_to(self, t: float) -> None:
        """Propagate from the last IMU sample to the frame time with that sample held."""
        state = self._state
        dt = t - state.t_s
        if self._last_u is None:
            state.t_s = t
            return
        if dt > 1.5 / self._config.imu.rate_hz:
            self._bridge(dt)
        else:
            propagate(state, *self._last_u, dt, self._config.imu, self._ekf.imu_noise_scale)
        state.t_s = t

    def _grey(self, image: np.ndarray) -> np.ndarray | None:
        cam = self._config.camera
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            return None
        if image.ndim == 3 and image.shape[2] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if image.shape != (cam.height_px, cam.width_px):
            return None
        return image

    # -------------------------------------------------------------------------------------------
    # Known target (paper §4.2)

    def _acquire_target(self, grey: np.ndarray) -> bool:
        e, state = self._ekf, self._state
        cam = state.camera
        px = self._target_px
        self._target_px = None
        if px is None:
            px = find_target(grey, e.target_cols, e.target_rows)
            if px is None:
                return False
            px = self._order_like_prediction(px)
        patches = [feat.extract_patch(grey, uv) for uv in px]
        if any(p is None for p in patches):
            return False
        first = len(state.features)
        for corner_W, patch in zip(self._target_W, patches, strict=True):
            feature = Feature(self._new_id(), XYZ, corner_W.copy(), patch, e.confidence_init, is_target=True)
            augment(state, feature, np.zeros((3, IMU_DIM)), np.eye(3) * e.target_sigma_m**2)
        indices = np.arange(first, len(state.features))
        R = np.full(2 * len(indices), self._pixel_var())
        if not ekf_update(state, measurement_fn(indices, cam), px.reshape(-1), R, e.target_iterations):
            remove_features(state, {state.features[i].id for i in indices})
            return False
        view_p, view_R = camera_centre(state, cam), camera_rotation(state, cam)
        for i, uv in zip(indices, px, strict=True):
            state.features[i].view = feat.patch_view(view_p, view_R, uv, cam)
        self._target_acquired = True
        log.info("known target acquired at t=%.2f s: p_B_in_W_m=%s", state.t_s, np.round(state.p_B_in_W_m, 3))
        return True

    def _order_like_prediction(self, px: np.ndarray) -> np.ndarray:
        """Detected corners in the order of the known ones (a checkerboard's order can be reversed).

        The attitude is what the IMU knows best, so compare the board's direction in the image
        (first corner → last corner) with the direction the predicted projections have.
        """
        ends = self._target_in_camera()[[0, -1]]
        if np.all(ends[:, 2] > 0):
            predicted = ends[1, :2] / ends[1, 2] - ends[0, :2] / ends[0, 2]
            if predicted @ (px[-1] - px[0]) < 0:
                return px[::-1].copy()
        return px

    def _target_in_camera(self) -> np.ndarray:
        """(N, 3) the known target's corners in the camera frame of the current pose."""
        state = self._state
        cam = state.camera
        return (self._target_W - camera_centre(state, cam)) @ camera_rotation(state, cam)  # rows: R_CW (x − c)

    # -------------------------------------------------------------------------------------------
    # Tracking

    @single_threaded_blas()  # the filter's products are too small to gain from a second thread (gcs.slam.blas)
    def _track(self, grey: np.ndarray, start: float) -> EkfSnapshot:
        e, state = self._ekf, self._state
        cam = state.camera
        n_deleted = 0
        if state.features:
            prediction = predict(state, state.features, cam)
            visible = prediction.in_front & in_image(prediction.uv, cam, feat.PATCH_HALF_PX)
            gone = {f.id for f, v in zip(state.features, visible, strict=True) if not v}
            if gone:
                prediction = prediction.subset(visible, remove_features(state, gone))
            n_deleted += len(gone)
        n_in_view = len(state.features)
        accepted: set[int] = set()
        if state.features:
            accepted = self._measure(grey, prediction)
            low = set()
            for f, disagrees in zip(state.features, self._disagreeing(state.features), strict=True):
                f.confidence = feat.update_confidence(f.confidence, f.id in accepted, e)
                if f.confidence < e.confidence_delete or disagrees:
                    low.add(f.id)
            remove_features(state, low)
            n_deleted += len(low)
            self._mature_features()
            self._convert_linear_features()
        # The known target's corners do not count: they leave the view together, and natural
        # features seeded only then would have nothing but their depth prior to keep the scale.
        natural = [f for f in state.features if not f.is_target]
        n_natural_accepted = sum(f.id in accepted for f in natural)
        n_new = 0
        if n_natural_accepted < e.min_matched_features and len(natural) < e.max_features:
            n_new = self._seed(grey, e.max_features - len(natural))
        vision_ok = len(accepted) >= e.min_vision_matches
        return self._snapshot(start, "ok" if vision_ok else "lost",
                              stats=(n_in_view, len(accepted), n_new, n_deleted), matched_ids=accepted)

    def _measure(self, grey: np.ndarray, prediction: Prediction) -> set[int]:
        """Search, RANSAC and update with the features' ``prediction`` at the current state; the
        ids of the features whose match updated the state."""
        e, state = self._ekf, self._state
        cam = state.camera
        pixel_var = self._pixel_var()
        PHt = covariance_times(state, prediction.H)
        S = innovation_covariances(prediction.H, PHt, pixel_var)
        warps = feat.warp_templates(feat.feature_points_W(state.features, RHO_MIN_PER_M),
                                    [f.view for f in state.features], camera_centre(state, cam),
                                    camera_rotation(state, cam), cam)
        templates = feat.warped_templates([f.patch for f in state.features], warps)
        found = search_patches(grey, templates, prediction.uv, S, e)
        idx = np.flatnonzero(~np.isnan(found[:, 0]))
        if not len(idx):
            return set()
        z_arr = found[idx]
        rows = _rows(idx)
        innovation = z_arr - prediction.uv[idx]
        inlier = one_point_ransac(innovation, prediction.H[rows], PHt[:, rows], S[idx], e, self._rng)
        used: list[tuple[np.ndarray, np.ndarray]] = []  # (indices, pixels) of the updates made
        first = idx[inlier]
        r = _rows(first)
        if len(first) and self._update(first, z_arr[inlier], (prediction.uv[first].reshape(-1), prediction.H[r], PHt[:, r])):
            used.append((first, z_arr[inlier]))
        rest = idx[~inlier] if used else idx
        z_rest = z_arr[~inlier] if used else z_arr
        if len(rest):
            again = predict(state, [state.features[i] for i in rest], cam)
            PHt_rest = covariance_times(state, again.H)
            S_rest = innovation_covariances(again.H, PHt_rest, pixel_var)
            nu = z_rest - again.uv
            m2 = np.einsum("ia,iab,ib->i", nu, np.linalg.inv(S_rest), nu)
            ok = again.in_front & (m2 <= e.chi2_gate)
            r = _rows(np.flatnonzero(ok))
            if ok.any() and self._update(rest[ok], z_rest[ok], (again.uv[ok].reshape(-1), again.H[r], PHt_rest[:, r])):
                used.append((rest[ok], z_rest[ok]))
        if not used:
            return set()
        indices = np.concatenate([u[0] for u in used])
        pixels = np.concatenate([u[1] for u in used])
        used_features = [state.features[i] for i in indices.tolist()]
        after = predict(state, used_features, cam, jacobian=False)
        w = e.residual_weight
        means = (1.0 - w) * np.array([f.residual_px for f in used_features]) + w * (pixels - after.uv)
        for f, mean in zip(used_features, means, strict=True):
            f.residual_px = mean
            f.matches += 1
        return {f.id for f in used_features}

    def _disagreeing(self, features: list[Feature]) -> np.ndarray:
        """(N,) bool: the feature's mean residual exceeds ``max_mean_residual_px``, once it has
        averaged over enough updates (1 / ``residual_weight``) to be a mean (one array operation
        for the map: per feature, numpy's scalar calls cost more than the test)."""
        e = self._ekf
        matches = np.array([f.matches for f in features])
        residual = np.array([f.residual_px for f in features]).reshape(-1, 2)
        return (matches * e.residual_weight >= 1.0) & (np.hypot(residual[:, 0], residual[:, 1]) > e.max_mean_residual_px)

    def _update(self, indices: np.ndarray, z: np.ndarray,
                linearization: tuple[np.ndarray, np.ndarray, np.ndarray]) -> bool:
        """The EKF update with the matches ``z`` (K, 2) of the features at ``indices``, whose
        prediction ``(h (2K,), H (2K, dim))`` at the current state and ``P Hᵀ`` are
        ``linearization``. Every match corrects the whole state, a new feature's too: its depth
        prior's share is tracked and taken out again when it matures (:meth:`_mature_features`).
        """
        e, state = self._ekf, self._state
        cam = state.camera
        return ekf_update(state, measurement_fn(indices, cam), z.reshape(-1), np.full(2 * len(indices), self._pixel_var()),
                          e.vision_iterations, linearization, e.vision_linearity_px)

    def _mature_features(self) -> None:
        """Inverse depths that measurements now know (σ_ρ ≤ ``mature_depth_ratio``·ρ and
        ≤ ``mature_prior_ratio``·σ_ρ₀) become mature: their depth prior is taken out of every
        estimate (:func:`gcs.slam.state.remove_prior`)."""
        e, state = self._ekf, self._state
        var0 = e.rho_sigma_per_m**2
        with_prior = set(state.S_ids)
        for f in state.features:
            if f.id not in with_prior:  # a known target's corner, XYZ, or mature already
                continue
            rho, var = float(f.value[5]), state.P[f.offset + 5, f.offset + 5]
            if rho > 0.0 and var <= (e.mature_depth_ratio * rho) ** 2 and var <= e.mature_prior_ratio**2 * var0:
                remove_prior(state, f, 5, e.rho_init_per_m, var0)  # refused: tried again next frame

    def _convert_linear_features(self) -> None:
        state = self._state
        idp = [f for f in state.features if f.kind == INVERSE_DEPTH]
        if not idp:
            return
        rho_index = [f.offset + 5 for f in idp]
        sigma_rho = np.sqrt(np.clip(state.P[rho_index, rho_index], 0.0, None))
        index = feat.linearity_index(np.array([f.value for f in idp]), sigma_rho,
                                     camera_centre(state, state.camera))
        for f in (f for f, linear in zip(idp, index < self._ekf.linearity_threshold, strict=True) if linear):
            xyz, J = feat.inverse_depth_to_xyz(f.value)
            reparametrize(state, f, XYZ, xyz, J)

    def _seed(self, grey: np.ndarray, count: int) -> int:
        """New inverse-depth features at corners in empty cells (paper §5); how many were added."""
        e, state = self._ekf, self._state
        cam = state.camera
        occupied = np.zeros((0, 2))
        if state.features:
            prediction = predict(state, state.features, cam, jacobian=False)
            occupied = prediction.uv[prediction.in_front]
        mask = feat.empty_cells_mask(grey.shape, occupied, e)
        if self._target_W is not None:
            # The board's outline is a depth edge: corners there have no one depth. The known
            # corners say where it is, whether or not they are in the map (back at the board).
            p_C = self._target_in_camera()
            if np.all(p_C[:, 2] > 0):
                uv = project(p_C, cam)
                spacing = np.median(np.linalg.norm(np.diff(uv, axis=0), axis=1))
                lo = np.floor(uv.min(axis=0) - e.target_seed_margin * spacing).astype(int).clip(0)
                hi = np.ceil(uv.max(axis=0) + e.target_seed_margin * spacing).astype(int).clip(0)
                mask[lo[1]:hi[1], lo[0]:hi[0]] = 0
        corners = feat.detect_new_corners(grey, mask, count, e)
        R_WB = quat_to_rotation(state.q_WB)
        pixel_cov = np.eye(2) * self._pixel_var()
        view_p, view_R = camera_centre(state, cam), camera_rotation(state, cam)
        added = 0
        for uv in corners:
            patch = feat.extract_patch(grey, uv)
            if patch is None or not feat.patch_is_textured(patch, e):
                continue
            y, J_imu, J_uv = feat.inverse_depth_from_pixel(state.p_B_in_W_m, R_WB, uv, cam, e.rho_init_per_m)
            add_time_offset_columns(J_imu, state)  # seen from the pose at the frame's exposure
            cov = J_uv @ pixel_cov @ J_uv.T
            cov[5, 5] += e.rho_sigma_per_m**2
            feature = Feature(self._new_id(), INVERSE_DEPTH, y, patch, e.confidence_init,
                              view=feat.patch_view(view_p, view_R, uv, cam))
            augment(state, feature, J_imu, cov, prior_component=5)
            added += 1
        return added

    def _pixel_var(self) -> float:
        """The variance of one pixel coordinate of a match [px²]: the matching noise
        (``pixel_sigma_px``) and the calibration's error as white noise
        (``calibration_pixel_sigma_px``). (The camera–IMU time offset is a state, not noise.)"""
        e = self._ekf
        return e.pixel_sigma_px**2 + e.calibration_pixel_sigma_px**2

    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id

    # -------------------------------------------------------------------------------------------
    # Output

    @staticmethod
    def _feature_points(state: State) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) positions in W and (N,) σ [m] (largest axis of the position covariance)."""
        points, J = feat.feature_points_and_jacobians(state.features, RHO_MIN_PER_M)
        if not state.features:
            return points, np.zeros(0)
        offsets = np.array([f.offset for f in state.features])
        dims = np.array([f.dim for f in state.features])
        return points, feat.position_sigmas(state.P, offsets, dims, J, SIGMA_CAP_M)

    def _pose_covariance(self, P: np.ndarray) -> np.ndarray:
        """The body pose's covariance ``[δp, δθ]`` (6, 6): the filter's, plus the heading error no
        flight observes (``mount_heading_sigma_rad``, about the body's z axis): vision measures the
        camera's attitude and the gyro the body's turns, so a pan of the camera on its mount (or a
        principal point off sideways, which turns every ray alike) is a heading error of the body
        that only a turn about another axis would show. Roll and pitch are measured against
        gravity too, where the mount's state converges."""
        cov = P[POSE_SLICE, POSE_SLICE].copy()
        sigma = self._ekf.mount_heading_sigma_rad
        if sigma > 0.0:
            z_W = quat_to_rotation(self._state.q_WB)[:, 2]
            cov[3:6, 3:6] += sigma**2 * np.outer(z_W, z_W)
        return cov

    def _snapshot(self, start: float, status: str, stats: tuple[int, int, int, int], matched_ids: set[int]) -> EkfSnapshot:
        state = self._state
        state.from_exposure()
        P = state.P
        points, sigma = self._feature_points(state)
        features = state.features
        n_in_view, n_matched, n_new, n_deleted = stats
        snapshot = EkfSnapshot(
            t_s=state.t_s,
            p_B_in_W_m=state.p_B_in_W_m.copy(),
            q_WB=state.q_WB.copy(),
            v_B_in_W_mps=state.v_B_in_W_mps.copy(),
            omega_B_rad_s=state.omega_B.copy(),
            accel_bias_mps2=state.b_a.copy(),
            gyro_bias_rad_s=state.b_g.copy(),
            pose_covariance=self._pose_covariance(P),
            velocity_covariance=P[V_SLICE, V_SLICE].copy(),
            bias_sigma=np.sqrt(np.clip(np.diag(P)[np.r_[BA_SLICE, BG_SLICE]], 0.0, None)),
            feature_ids=np.array([f.id for f in features], dtype=np.int64),
            features_W_m=points,
            feature_confidence=np.array([f.confidence for f in features], dtype=float),
            feature_sigma_m=sigma,
            feature_inverse_depth=np.array([f.kind == INVERSE_DEPTH for f in features], dtype=bool),
            feature_is_target=np.array([f.is_target for f in features], dtype=bool),
            feature_matched=np.array([f.id in matched_ids for f in features], dtype=bool),
            n_in_view=n_in_view,
            n_matched=n_matched,
            n_new=n_new,
            n_deleted=n_deleted,
            vision_ok=status in ("ok", "target_acquired"),
            status=status,
            target_acquired=self._target_acquired,
            imu_samples=self._imu_since_frame,
            imu_dropped=self._imu_dropped,
            processing_ms=(time.perf_counter() - start) * 1000.0,
            camera_time_offset_s=float(state.t_d_s),
            camera_time_offset_sigma_s=float(np.sqrt(max(P[TD_SLICE.start, TD_SLICE.start], 0.0))),
            imu_calibration=np.concatenate([state.s_a, state.s_g, state.m_g]),
            imu_calibration_sigma=np.sqrt(np.clip(np.diag(P)[IMU_CALIBRATION_SLICE], 0.0, None)),
        )
        self._imu_since_frame = 0
        self._last = snapshot
        return snapshot


def _rows(indices: np.ndarray) -> np.ndarray:
    """The rows ``(2i, 2i + 1)`` of stacked ``(u, v)`` measurements of the features at ``indices``."""
    return np.column_stack([2 * indices, 2 * indices + 1]).reshape(-1)
