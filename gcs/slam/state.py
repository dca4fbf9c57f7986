"""The filter's state, its index (variable → slice of ``P``), and the only code that changes ``P``.

Error-state EKF. The nominal state holds the paper's body state (eq. 6) plus the IMU biases and
the map (eq. 5)::

    x = [p_B_in_W_m (3), q_WB (4), v_B_in_W_mps (3), b_a (3), b_g (3), t_d_s (1), R_BC (3×3),
         (fx, fy, cx, cy) (4), s_a (3), s_g (3), m_g (3), y_1, y_2, ...]

with each feature ``y_i`` either inverse depth ``[x y z θ φ ρ]`` (eq. 11–13, 6 values) or a
Euclidean point ``[X Y Z]`` in W (3 values). ``P`` is the covariance of the *error* state::

    δx = [δp (3), δθ (3), δv (3), δb_a (3), δb_g (3), δt_d (1), δφ (3), δk (4), δs_a (3), δs_g (3),
          δm_g (3), δy_1, δy_2, ...]

where the attitude error is a world-frame rotation vector: ``q_WB = exp(δθ) ⊗ q̂_WB``, i.e.
``R = (I + [δθ]×) R̂``; every other error is additive. The quaternion stays unit because it is
only ever changed by multiplying unit quaternions (and re-normalised after each).

The camera's calibration is in the state too, as OpenVINS calibrates it online
(``calib_cam_timeoffset``, ``calib_cam_extrinsics``, ``calib_cam_intrinsics``): ``t_d_s`` is the
camera's clock against the IMU's (a frame stamped ``t`` was exposed at ``t − t_d_s``), ``R_BC`` the
camera's mount with its error a rotation in the camera's frame (``R_BC = R̂_BC Exp(δφ)``), and the
pinhole intrinsics additive. All are constants: the IMU steps leave them as they are, and vision
observes them (:func:`gcs.slam.update.predict`, :func:`gcs.slam.update.add_time_offset_columns`).
The nominal mount and intrinsics live in ``State.camera`` (a :class:`gcs.config.CameraConfig`; the
lever and the distortion are taken as known).

The IMU's own calibration is in the state as well, as OpenVINS estimates its IMU intrinsics
(``Dw``, ``Da``): per-axis scale corrections ``s_a``, ``s_g`` and the gyro's small axis
misalignment ``m_g`` (a rotation vector), so that the filter takes as its input
``f_B = (1 + s_a) ⊙ (a_m − b_a)`` and ``ω_B = (I + [m_g]×) ((1 + s_g) ⊙ (ω_m − b_g))``
(:func:`gcs.slam.propagate.corrected_imu`). They are constants too, all errors additive; the IMU
steps observe them. The first 32 error-state entries are "the IMU block" below: the body, its
biases and the calibration.

The paper's ``ω_B`` is not a separate filter variable: with the IMU as the control input (eq. 7)
the body rate is the gyro reading minus the gyro bias, so ``State.omega_B`` is that value and its
uncertainty is the gyro bias's plus the gyro's white noise.

Only the functions of this module write ``P`` (OpenVINS' StateHelper): :func:`propagate_covariance`,
:func:`ekf_update`, :func:`augment`, :func:`remove_features`, :func:`reparametrize`,
:func:`remove_prior`. :func:`propagate_covariance` moves the IMU block at every IMU sample but
leaves the IMU rows of the cross-covariances and of ``S`` to the product of the samples'
transitions, applied when ``P`` or ``S`` is next read (:attr:`State.P`).

A new inverse-depth feature starts from a depth prior ``N(m, v)`` that is a guess, not a
measurement. It is needed (a ray has no depth until parallax gives it one) and every feature
corrects the whole state from its first match, so the guess spreads into every estimate. The same
functions therefore keep ``State.S``: column ``j`` is ``∂x̂/∂m_j``, how the estimate depends on
feature ``j``'s prior mean, exact for the linearised filter (``(I − KH)`` per update, ``Φ`` per
IMU step). :func:`remove_prior` uses it to take a prior out of every estimate once measurements
know the depth, with the covariance that then holds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit
from scipy.linalg.lapack import dpotrf, dpotrs

from gcs.config import CameraConfig
from gcs.geometry import quat_from_rotvec, quat_multiply, quat_normalize, quat_to_rotation

IMU_DIM = 32
P_SLICE = slice(0, 3)  # δp, position of B in W [m]
THETA_SLICE = slice(3, 6)  # δθ, world-frame attitude error [rad]
V_SLICE = slice(6, 9)  # δv, velocity of B in W [m/s]
BA_SLICE = slice(9, 12)  # δb_a, accelerometer bias in B [m/s²]
BG_SLICE = slice(12, 15)  # δb_g, gyro bias in B [rad/s]
TD_SLICE = slice(15, 16)  # δt_d, the camera's time offset against the IMU [s]
MOUNT_SLICE = slice(16, 19)  # δφ, the camera mount's rotation error in C [rad]
INTRINSICS_SLICE = slice(19, 23)  # δfx, δfy, δcx, δcy [px]
ACCEL_SCALE_SLICE = slice(23, 26)  # δs_a, the accelerometer's per-axis scale correction [1]
GYRO_SCALE_SLICE = slice(26, 29)  # δs_g, the gyro's per-axis scale correction [1]
GYRO_MISALIGNMENT_SLICE = slice(29, 32)  # δm_g, the gyro axes' rotation into B [rad]
IMU_CALIBRATION_SLICE = slice(23, 32)  # δs_a, δs_g, δm_g
POSE_SLICE = slice(0, 6)

INVERSE_DEPTH = "inverse_depth"
XYZ = "xyz"
FEATURE_DIM = {INVERSE_DEPTH: 6, XYZ: 3}


@dataclass(frozen=True)
class PatchView:
    """The camera a feature's patch was cut from (made by :func:`gcs.slam.features.patch_view`).

    Attributes:
        p_C_in_W_m: (3,) camera centre in W [m].
        R_WC: (3, 3) camera-to-world rotation.
        uv: (2,) the patch centre's pixel in that image.
        rays_W: (3, 3) rows: the rays in W (z_C = 1) through the patch centre and the two pixels
            the warp is taken from (fixed for the feature's life, so computed once).
    """

    p_C_in_W_m: np.ndarray
    R_WC: np.ndarray
    uv: np.ndarray
    rays_W: np.ndarray


@dataclass
class Feature:
    """One map feature: its parameters, its appearance and its bookkeeping.

    Attributes:
        id: unique for the filter's lifetime.
        kind: :data:`INVERSE_DEPTH` (``[x y z θ φ ρ]``: anchor in W [m], azimuth, elevation [rad],
            inverse depth [1/m]) or :data:`XYZ` (``[X Y Z]`` in W [m]).
        value: (6,) or (3,) parameters.
        patch: uint8 grey reference patch (odd size, at least 15 × 15) centred on the corner
            where it was first seen.
        confidence: in [0, 1]; up on a match, down on a miss (paper §5).
        is_target: a corner of the known target (known position, fixes the scale, paper §4.2).
        offset: first index of the feature's error in ``P`` (kept up to date by :class:`State`).
        view: where the patch was seen from, to warp it to the current view
            (:func:`gcs.slam.features.warp_templates`); ``None``: matched unwarped.
        residual_px: (2,) running mean of the feature's residual after each update that used it
            (measured minus re-predicted pixel) [px]; ``matches``: how many updates used it.
    """

    id: int
    kind: str
    value: np.ndarray
    patch: np.ndarray
    confidence: float
    is_target: bool = False
    offset: int = 0
    view: PatchView | None = None
    residual_px: np.ndarray = field(default_factory=lambda: np.zeros(2))
    matches: int = 0

    @property
    def dim(self) -> int:
        return FEATURE_DIM[self.kind]

    @property
    def slice(self) -> slice:
        return slice(self.offset, self.offset + self.dim)


class State:
    """Nominal state, feature list and error covariance ``P`` (``dim × dim``).

    Attributes:
        t_s: time of the state [s].
        p_B_in_W_m: (3,) position of B in W [m].
        q_WB: (4,) wxyz unit quaternion, body to world.
        v_B_in_W_mps: (3,) velocity of B in W [m/s].
        b_a: (3,) accelerometer bias in B [m/s²].
        b_g: (3,) gyro bias in B [rad/s].
        t_d_s: the camera–IMU time offset [s]: a frame stamped t was exposed at t − t_d_s.
        s_a, s_g: (3,) the accelerometer's and the gyro's scale corrections (0: the unit reads true).
        m_g: (3,) the gyro's axis misalignment, a rotation vector from its axes to B [rad].
        omega_B: (3,) last bias-corrected body rate [rad/s] (not a filter variable, see module).
        at_exposure: the pose is that of a frame's exposure (:meth:`to_exposure`), not of ``t_s``.
        camera: the camera as the state has calibrated it (its ``R_BC`` and intrinsics; ``None``:
            a state without a camera, whose calibration errors are not applied).
        features: the map, in the order of their blocks in ``P``.
        S_ids: the features whose depth prior is still in, one per column of ``S``.
    """

    def __init__(self, t_s: float, P_imu: np.ndarray) -> None:
        self.t_s = t_s
        self.p_B_in_W_m = np.zeros(3)
        self.q_WB = np.array([1.0, 0.0, 0.0, 0.0])
        self.v_B_in_W_mps = np.zeros(3)
        self.b_a = np.zeros(3)
        self.b_g = np.zeros(3)
        self.t_d_s = 0.0
        self.s_a = np.zeros(3)
        self.s_g = np.zeros(3)
        self.m_g = np.zeros(3)
        self.omega_B = np.zeros(3)
        self.at_exposure = False
        self.camera: CameraConfig | None = None
        self.features: list[Feature] = []
        self._Phi_pending: np.ndarray | None = None
        self._P = np.array(P_imu, dtype=float)
        self._S = np.zeros((self.dim, 0))
        self.S_ids: list[int] = []

    @property
    def dim(self) -> int:
        return self._P.shape[0]

    @property
    def P(self) -> np.ndarray:
        """(dim, dim) error-state covariance, with every IMU step so far applied."""
        self._apply_pending_transition()
        return self._P

    @P.setter
    def P(self, value: np.ndarray) -> None:
        self._apply_pending_transition()  # to S: a new P is computed from the current one
        self._P = value

    @property
    def S(self) -> np.ndarray:
        """(dim, k) sensitivities ``∂x̂/∂m`` to the depth priors still in (module docstring), one
        column per feature in ``S_ids``, with every IMU step so far applied."""
        self._apply_pending_transition()
        return self._S

    @S.setter
    def S(self, value: np.ndarray) -> None:
        self._apply_pending_transition()
        self._S = value

    def _apply_pending_transition(self) -> None:
        """Apply the IMU steps' transition product ``Φ = Φ_k ⋯ Φ_1`` held back by
        :func:`propagate_covariance` to the IMU rows of the cross-covariances and of ``S``.

        The features are static, so each step maps ``P_IF ← Φ_j P_IF`` and ``S_I ← Φ_j S_I`` and
        nothing else reads them between two frames: ``Φ_k (⋯ (Φ_1 P_IF))`` is ``(Φ_k ⋯ Φ_1) P_IF``
        (associativity; only the rounding differs), one (32, 32) × (32, dim − 32) product per
        frame instead of one per sample.
        """
        Phi = self._Phi_pending
        if Phi is None:
            return
        self._Phi_pending = None
        P = self._P
        cross = Phi @ P[:IMU_DIM, IMU_DIM:]
        P[:IMU_DIM, IMU_DIM:] = cross
        P[IMU_DIM:, :IMU_DIM] = cross.T
        if self.S_ids:
            self._S[:IMU_DIM] = Phi @ self._S[:IMU_DIM]

    def copy_nominal(self) -> State:
        """A copy of the nominal values (features' values copied, ``P`` shared, not to be written)."""
        other = State.__new__(State)
        other.t_s = self.t_s
        other.p_B_in_W_m, other.q_WB, other.v_B_in_W_mps = self.p_B_in_W_m.copy(), self.q_WB.copy(), self.v_B_in_W_mps.copy()
        other.b_a, other.b_g, other.omega_B = self.b_a.copy(), self.b_g.copy(), self.omega_B.copy()
        other.t_d_s, other.at_exposure, other.camera = self.t_d_s, self.at_exposure, self.camera
        other.s_a, other.s_g, other.m_g = self.s_a.copy(), self.s_g.copy(), self.m_g.copy()
        other.features = [replace(f, value=f.value.copy(), residual_px=f.residual_px.copy()) for f in self.features]
        other._Phi_pending = None
        other._P = self.P
        return other

    def to_exposure(self) -> None:
        """Move the pose back to a frame's exposure, ``t_d_s`` before the state's time:
        ``p ← p − v t_d``, ``q ← q ⊗ Exp(−ω t_d)`` (constant velocity and rate over a few ms), so
        that vision measures the pose the camera had; :meth:`from_exposure` moves it forward again.

        The error state stays the one of the state's time: the pose at exposure moves by
        ``δp − v δt_d − t_d δv`` and ``δθ − R ω δt_d`` with it, which the measurement Jacobians
        carry (:func:`gcs.slam.update.add_time_offset_columns`) and :meth:`inject` applies. (The
        gyro bias's error moves the rewound attitude by ``t_d δb_g``, a few 1e-4 rad: left out.)
        """
        if self.at_exposure:
            return
        self.at_exposure = True
        if self.t_d_s != 0.0:  # nothing to move: not even the quaternion's last bit
            self._shift_pose(-self.t_d_s)

    def from_exposure(self) -> None:
        """Undo :meth:`to_exposure` with the (updated) offset, velocity and rate."""
        if not self.at_exposure:
            return
        self.at_exposure = False
        if self.t_d_s != 0.0:
            self._shift_pose(self.t_d_s)

    def _shift_pose(self, dt: float) -> None:
        """The pose ``dt`` later at constant velocity and body rate."""
        self.p_B_in_W_m = self.p_B_in_W_m + self.v_B_in_W_mps * dt
        self.q_WB = quat_normalize(quat_multiply(self.q_WB, quat_from_rotvec(self.omega_B * dt)))

    def inject(self, dx: np.ndarray) -> None:
        """Apply an error-state correction: ``x ← x ⊞ δx`` (module docstring); at exposure
        (:meth:`to_exposure`), the rewound pose moves with the offset's and velocity's corrections too."""
        dt_d, dv = float(dx[TD_SLICE.start]), dx[V_SLICE]
        if self.at_exposure and (dt_d != 0.0 or self.t_d_s != 0.0):
            shift = self.v_B_in_W_mps * dt_d + self.t_d_s * dv
            self.q_WB = quat_normalize(quat_multiply(self.q_WB, quat_from_rotvec(-self.omega_B * dt_d)))
            self.p_B_in_W_m = self.p_B_in_W_m - shift
        self.p_B_in_W_m = self.p_B_in_W_m + dx[P_SLICE]
        self.q_WB = quat_normalize(quat_multiply(quat_from_rotvec(dx[THETA_SLICE]), self.q_WB))
        self.v_B_in_W_mps = self.v_B_in_W_mps + dv
        self.b_a = self.b_a + dx[BA_SLICE]
        self.b_g = self.b_g + dx[BG_SLICE]
        self.t_d_s = self.t_d_s + dt_d
        d_calibration = dx[MOUNT_SLICE.start:INTRINSICS_SLICE.stop]
        if self.camera is not None and np.any(d_calibration):  # exactly as it was when not corrected
            self.camera = corrected_camera(self.camera, d_calibration[:3], d_calibration[3:])
        d_imu = dx[ACCEL_SCALE_SLICE.start:GYRO_MISALIGNMENT_SLICE.stop]
        if np.any(d_imu):  # known (σ 0): exactly zero, as before
            self.s_a = self.s_a + d_imu[0:3]
            self.s_g = self.s_g + d_imu[3:6]
            self.m_g = self.m_g + d_imu[6:9]
        if self.features:
            # One addition for the whole map (the features' blocks follow each other from IMU_DIM);
            # each value becomes a view of the sum, which nothing writes in place.
            values = np.concatenate([f.value for f in self.features]) + dx[IMU_DIM:]
            for f in self.features:
                f.value = values[f.offset - IMU_DIM : f.offset - IMU_DIM + len(f.value)]

    def _reindex(self) -> None:
        offset = IMU_DIM
        for f in self.features:
            f.offset = offset
            offset += f.dim


def corrected_camera(camera: CameraConfig, dphi_rad: np.ndarray, dk_px: np.ndarray) -> CameraConfig:
    """``camera`` with its mount turned by ``dphi_rad`` (3,) in its own frame (``R_BC Exp(δφ)``) and
    ``dk_px`` (4,) added to ``(fx, fy, cx, cy)``."""
    R = np.array(camera.R_BC, dtype=float) @ quat_to_rotation(quat_from_rotvec(np.asarray(dphi_rad, dtype=float)))
    fx, fy, cx, cy = np.array([camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px]) + np.asarray(dk_px, dtype=float)
    return replace(camera, fx_px=float(fx), fy_px=float(fy), cx_px=float(cx), cy_px=float(cy),
                   R_BC=tuple(tuple(float(x) for x in row) for row in R))


def _symmetrise(P: np.ndarray) -> np.ndarray:
    return 0.5 * (P + P.T)


def covariance_times(state: State, H: np.ndarray) -> np.ndarray:
    """``P Hᵀ`` (dim, m) for a measurement Jacobian ``H`` (m, dim), as ``(H P)ᵀ`` (``P`` is
    symmetric) by :func:`sparse_rows_dot`: a pixel's row of ``H`` has 9–12 non-zeros (the pose
    and its feature's block) of ``dim``."""
    return sparse_rows_dot(H, state.P).T


@njit(cache=True)
def sparse_rows_dot(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` for an ``A`` (m, n) whose rows are mostly zeros, such as a measurement Jacobian.

    Each row of the product is the sum of the rows of ``B`` (n, k) at ``A``'s non-zeros, scaled by
    them: ``m·nnz·k`` multiply-adds instead of BLAS's ``m·n·k`` (~12 of ~230 columns at 38
    features), and the zeros' products, exact zeros for a finite ``B``, are not added. Compiled
    (numba); the same sums as BLAS up to their order.
    """
    m, n = A.shape
    k = B.shape[1]
    out = np.zeros((m, k))
    for r in range(m):
        for c in range(n):
            a = A[r, c]
            if a != 0.0:
                for j in range(k):
                    out[r, j] += a * B[c, j]
    return out


@njit(cache=True)
def _plus_symmetric_part(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, bool]:
    """``P + (X + Xᵀ)`` and whether it is finite, in one pass over the upper triangle.

    ``x + y = y + x`` exactly, so for an exactly symmetric ``P`` (every writer of ``P`` keeps it
    so) the sum is exactly symmetric: no symmetrisation pass. Compiled (numba): numpy would take
    three passes over n² plus one for the finiteness test.

    Args:
        P: (n, n) symmetric.
        X: (n, n).
    """
    n = P.shape[0]
    out = np.empty((n, n))
    finite = True
    for i in range(n):
        for j in range(i, n):
            value = (X[i, j] + X[j, i]) + P[i, j]
            out[i, j] = out[j, i] = value
            finite &= math.isfinite(value)
    return out, finite


def propagate_covariance(state: State, Phi: np.ndarray, Q: np.ndarray) -> None:
    """``P ← Φ P Φᵀ + Q`` and ``S ← Φ S`` where Φ and Q act on the IMU block only (features are static).

    With ``P = [[P_II, P_IF], [P_FI, P_FF]]``: ``P_II ← Φ P_II Φᵀ + Q`` now (the next step needs
    it), ``P_IF ← Φ P_IF`` and ``S_I ← Φ S_I`` folded into the pending product
    (:meth:`State._apply_pending_transition`), ``P_FF`` unchanged.

    Args:
        Phi: (32, 32) error-state transition of the IMU block.
        Q: (32, 32) discrete process noise of the IMU block.
    """
    P = state._P
    _propagate_imu_block(P, Phi, Q)
    if state.dim > IMU_DIM:
        pending = state._Phi_pending
        state._Phi_pending = Phi if pending is None else Phi @ pending


@njit(cache=True)
def _propagate_imu_block(P: np.ndarray, Phi: np.ndarray, Q: np.ndarray) -> None:
    """``P_II ← ½ (M + Mᵀ)``, ``M = Φ P_II Φᵀ + Q``, in place; compiled (numba): at every IMU
    sample, where numpy's five calls on 32 × 32 cost more than their arithmetic."""
    M = Phi @ np.ascontiguousarray(P[:IMU_DIM, :IMU_DIM]) @ Phi.T + Q
    for i in range(IMU_DIM):
        for j in range(IMU_DIM):
            P[i, j] = 0.5 * (M[i, j] + M[j, i])


MeasureFn = Callable[..., tuple[np.ndarray, np.ndarray]]  # measure(state[, jacobian]) → (h, H)


def ekf_update(state: State, measure: MeasureFn, z: np.ndarray, R_diag: np.ndarray, iterations: int = 1,
               linearization: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
               tolerance: float = 0.0) -> bool:
    """(Iterated) EKF update with a Joseph-form covariance; ``iterations=1`` is the plain EKF.

    Each iterate ``x_i = x₀ ⊞ δx_i`` relinearises ``h``:
    ``δx_{i+1} = K_i (z − h(x_i) + H_i δx_i)``, ``K_i = P H_iᵀ (H_i P H_iᵀ + R)⁻¹`` (Gauss–Newton on
    the prior and the measurements). The covariance uses the Joseph form
    ``(I − KH) P (I − KH)ᵀ + K R Kᵀ`` because it stays symmetric positive semi-definite under
    rounding and for any gain, where ``(I − KH) P`` does not. It is evaluated expanded,
    ``P − K(HP) − (K(HP))ᵀ + K S Kᵀ`` with ``S = H P Hᵀ + R`` (the same matrix for any K), and
    that is ``P + X + Xᵀ`` with ``X = K Wᵀ``, ``W = ½ K S − P Hᵀ``: one n×m×n product, not O(n³).

    Args:
        measure: ``state → (h (m,), H (m, dim))``, the predicted measurements and their Jacobian
            w.r.t. the error state; with a ``tolerance``, also called as ``measure(state, False)``
            for ``h`` alone (``H`` then unused).
        z: (m,) measurements.
        R_diag: (m,) measurement noise variances.
        iterations: Gauss–Newton iterations (≥ 1).
        tolerance: stop iterating early once the last linearisation held: ``h`` at the new iterate
            is within this of its linear prediction ``h_i + H_i (δx_{i+1} − δx_i)`` on every
            component (in the measurements' unit); 0 iterates ``iterations`` times.
        linearization: ``(h, H, P Hᵀ)`` when the caller already has them: the first iterate's
            ``measure(state)`` at the current state and ``P`` times its ``Hᵀ``, which are then not
            evaluated again.

    Returns:
        False (and nothing changed) when the update is not finite or ``S`` is not positive
        definite: the filter then simply keeps its propagated state.
    """
    P = state.P
    dx = np.zeros(state.dim)
    for iteration in range(max(1, iterations)):
        if iteration == 0 and linearization is not None:
            h_i, H_i, PHt_i = linearization
        else:
            trial = state.copy_nominal()
            trial.inject(dx)
            if iteration > 0 and tolerance > 0.0:
                # Did the last linearisation hold? (h alone: the Jacobian costs more, and mostly it did.)
                h_i = measure(trial, False)[0]
                if np.all(np.isfinite(h_i)) and np.max(np.abs(h_i - h - H @ (dx - dx_before))) <= tolerance:
                    break  # its δx, K and H stand
            (h_i, H_i), PHt_i = measure(trial), None
        if not (np.all(np.isfinite(h_i)) and np.all(np.isfinite(H_i)) and np.all(np.isfinite(z))):
            return False
        h, H, PHt = h_i, H_i, PHt_i
        if PHt is None:
            PHt = covariance_times(state, H)
        S = sparse_rows_dot(H, PHt)
        S.flat[:: len(S) + 1] += R_diag
        # LAPACK's Cholesky directly: what scipy's cho_factor / cho_solve call, without their
        # argument checks (S and P Hᵀ are finite here).
        factor, info = dpotrf(S, lower=False, clean=False)
        if info != 0:
            return False
        K_t, info = dpotrs(factor, PHt.T, lower=False)
        K = K_t.T
        dx_before, dx = dx, K @ (z - h + H @ dx)
        if info != 0 or not np.all(np.isfinite(dx)):
            return False
    P_new, finite = _plus_symmetric_part(P, K @ (0.5 * (K @ S) - PHt).T)
    if not finite:
        return False
    state.inject(dx)
    state.P = P_new
    if state.S_ids:  # x⁺ = x + K (z − h(x)): ∂x⁺/∂m = (I − K H) ∂x/∂m (the last iterate's K and H)
        state.S = state.S - K @ sparse_rows_dot(H, state.S)
    return True


def augment(state: State, feature: Feature, J_imu: np.ndarray, cov_new: np.ndarray,
            prior_component: int | None = None) -> None:
    """Append a feature whose initial value depends on the IMU block and on fresh noise.

    ``y = g(x_imu, n)``: ``P_yy = J P_II Jᵀ + cov_new``, ``P_yx = J P_I·``, ``∂y/∂m = J ∂x_imu/∂m``.

    Args:
        feature: the new feature (its offset is set here).
        J_imu: (d, 32) Jacobian of ``y`` w.r.t. the IMU error state (zeros: independent).
        cov_new: (d, d) covariance of ``y`` from the measurement and the depth prior.
        prior_component: the parameter that is the prior's mean (its variance is in ``cov_new``),
            to be taken out later by :func:`remove_prior`; ``None``: no such prior.
    """
    P = state.P
    n, d = state.dim, feature.dim
    cross = J_imu @ P[:IMU_DIM, :]  # (d, n)
    P_new = np.zeros((n + d, n + d))
    P_new[:n, :n] = P
    P_new[n:, :n] = cross
    P_new[:n, n:] = cross.T
    P_new[n:, n:] = _symmetrise(cross[:, :IMU_DIM] @ J_imu.T + cov_new)
    feature.offset = n
    state.features.append(feature)
    state.P = P_new
    S = np.vstack([state.S, J_imu @ state.S[:IMU_DIM]])
    if prior_component is not None:
        column = np.zeros((n + d, 1))
        column[n + prior_component] = 1.0
        S = np.hstack([S, column])
        state.S_ids.append(feature.id)
    state.S = S


def remove_features(state: State, ids: set[int]) -> np.ndarray:
    """Marginalise features out: drop their values and their rows and columns of ``P``.

    Returns:
        (old dim,) bool: the error-state indices kept (True everywhere when ``ids`` is empty).
    """
    keep = np.ones(state.dim, dtype=bool)
    if not ids:
        return keep
    for f in state.features:
        if f.id in ids:
            keep[f.slice] = False
    # Columns, then rows: the same matrix as np.ix_'s gather in a third of the time, and C-ordered
    # (rows first would leave it F-ordered, a second layout for every compiled kernel taking P).
    state.P = state.P[:, keep][keep]
    _drop_priors(state, ids, rows=keep)
    state.features = [f for f in state.features if f.id not in ids]
    state._reindex()
    return keep


def reparametrize(state: State, feature: Feature, kind: str, value: np.ndarray, J: np.ndarray) -> None:
    """Replace a feature's parameters by ``value = g(old)`` of another kind: ``P ← T P Tᵀ``.

    Args:
        kind: the new kind.
        value: the new parameters.
        J: (new dim, old dim) Jacobian ``∂g/∂old``.
    """
    P, S = state.P, state.S
    a, b = feature.offset, feature.offset + feature.dim  # the old block
    d = J.shape[0]
    e = a + d  # the new block is [a, e); the blocks after it move by e − b
    n_new = state.dim - (b - a) + d
    # Slices, not index arrays: the other blocks move as contiguous pieces (np.ix_'s gather and
    # scatter cost ~0.5 ms at 231 states).
    P_new = np.empty((n_new, n_new))
    P_new[:a, :a], P_new[:a, e:], P_new[e:, :a], P_new[e:, e:] = P[:a, :a], P[:a, b:], P[b:, :a], P[b:, b:]
    cross = J @ P[a:b]  # (d, old dim): the new parameters against every error-state index
    P_new[a:e, :a], P_new[a:e, e:] = cross[:, :a], cross[:, b:]
    P_new[:a, a:e], P_new[e:, a:e] = cross[:, :a].T, cross[:, b:].T
    P_new[a:e, a:e] = _symmetrise(cross[:, a:b] @ J.T)
    S_new = np.empty((n_new, S.shape[1]))
    S_new[:a], S_new[a:e], S_new[e:] = S[:a], J @ S[a:b], S[b:]
    feature.kind, feature.value = kind, np.asarray(value, dtype=float)
    state.P = P_new
    state.S = S_new
    _drop_priors(state, {feature.id})  # an XYZ point has no depth parameter: a prior still in it stays in for good
    state._reindex()


def _drop_priors(state: State, ids: set[int], rows: np.ndarray | None = None) -> None:
    """Stop tracking the priors of the features ``ids``; ``rows`` (bool): the rows of ``state.S`` kept."""
    columns = [k for k, i in enumerate(state.S_ids) if i not in ids]
    S = state.S if rows is None else state.S[rows]
    state.S = S[:, columns]
    state.S_ids = [state.S_ids[k] for k in columns]


def _variances_stay_positive(before: np.ndarray, after: np.ndarray) -> bool:
    """Whether every variance ``after`` is positive, except those of states taken as known: a
    calibration state with σ 0 (``EkfConfig.camera_time_offset_sigma_s`` and the like) has variance
    exactly 0 before and, its rows of ``P`` and ``S`` being zeros, after."""
    return bool(np.all((after > 0.0) | ((before == 0.0) & (after == 0.0))))


def remove_prior(state: State, feature: Feature, component: int, prior_mean: float, prior_var: float) -> bool:
    """Take a feature's depth prior ``N(prior_mean, prior_var)`` back out of every estimate.

    Once measurements know the depth the prior is only a bias (a new feature's guess pulls every
    depth, and through them the motion's scale, towards itself). With ``s = ∂x̂/∂m`` (its column
    of ``state.S``) and ``α = s_i`` the prior's weight in its own parameter ``y_i``: had the prior's
    mean been the answer ``y_i'``, then ``y_i' = y_i + α (y_i' − m)``, so the estimate becomes
    ``x̂ + g (y_i − m)`` with ``g = s / (1 − α)``. The prior's error ``w = m − truth`` has
    variance ``v`` and ``Cov(e, w) = s v``, so the error ``e + g (e_i − w)`` has the covariance
    ``P + g P[i, :] + P[:, i] gᵀ − (v − P_ii) g gᵀ``: each estimate the prior had reached keeps
    the correlation with the depth that it now carries. The other priors' sensitivities move
    with the estimate: ``S ← S + g S[i, :]``. In the linear-Gaussian case this is the filter that
    never had the prior.

    Returns:
        False (nothing changed) when the feature has no prior in, the measurements do not outweigh
        it (``α ≥ ½``: ``g`` would amplify the noise) or the result is not finite or a variance not
        positive (a known state's exact zero aside).
    """
    if feature.id not in state.S_ids:
        return False
    k = state.S_ids.index(feature.id)
    s = state.S[:, k]
    i = feature.offset + component
    alpha = float(s[i])
    if not alpha < 0.5:
        return False
    P = state.P
    g = s / (1.0 - alpha)
    dx = g * (feature.value[component] - prior_mean)
    # P + g P_iᵀ + P_i gᵀ − c g gᵀ (P_i = P[:, i] = P[i, :]) is P + Y + Yᵀ with Y = g (P_i − ½ c g)ᵀ:
    # one outer product, and exactly symmetric without a symmetrisation pass.
    P_new, finite = _plus_symmetric_part(P, np.outer(g, P[i] - 0.5 * (prior_var - P[i, i]) * g))
    if not (finite and np.all(np.isfinite(dx)) and _variances_stay_positive(np.diag(P), np.diag(P_new))):
        return False
    _drop_priors(state, {feature.id})
    state.S = state.S + np.outer(g, state.S[i, :])
    state.inject(dx)
    state.P = P_new
    return True
