"""Map features: Shi–Tomasi corners and 15×15 patches, inverse depth (paper eq. 11–13), confidence.

Each feature keeps a 31 × 31 reference patch and the camera it was cut from; every frame its
15 × 15 template is that patch warped to the predicted view (:func:`warp_templates`,
:func:`warped_templates`), as MonoSLAM does, so that it still correlates after the view has grown,
shrunk or rolled.

Inverse depth (Civera, Davison & Montiel 2008): ``y = [x y z θ φ ρ]``, the point
``p = [x y z] + m(θ, φ) / ρ`` (eq. 12) with the anchor ``[x y z]`` the camera centre in W where the
feature was first seen and ``m`` the unit ray (eq. 13)::

    m_c(θ, φ) = [cos φ sin θ, −sin φ, cos φ cos θ]

The paper (and Civera) write eq. 13 in a camera-like world (x right, y down, z forward); our W is
x forward, y left, z up, so the angles are taken in the frame A of a level camera at W's origin
looking along W's x: ``m_W = R_WA m_c`` (the AR.Drone's ``R_BC``: its camera starts level, looking
along W's x). θ is then the azimuth about the vertical and φ the elevation, and the
parametrisation's singularity (φ = ±90°) is straight up or down, where a forward camera never
looks. A is fixed in W, not taken from the camera's mount: on a body whose x points up (EuRoC's),
the mount's frame would put the singularity in the middle of the view.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit

from gcs.config import CameraConfig, EkfConfig
from gcs.geometry import camera_mount, project, skew, undistort_normalized
from gcs.slam.state import IMU_DIM, INTRINSICS_SLICE, INVERSE_DEPTH, MOUNT_SLICE, P_SLICE, THETA_SLICE, PatchView

PATCH_HALF_PX = 7  # 15 × 15 templates (paper §4.6)...
REFERENCE_HALF_PX = 15  # ...warped from a 31 × 31 reference patch (room for a 2× smaller view)
WARP_STEP_PX = 4.0  # the warp's local affine map from pixels this far right of and below the centre
MAX_WARP_SCALE = 3.0  # a view more than this much larger or smaller than the reference: no match
REFINE_HALF_PX = 6  # a seed corner found at half resolution is refined within this of its place (the coarse
# maximum of blurred texture can sit a few pixels off the fine one)


# The angles' frame A in W (module docstring): columns are A's axes (x right, y down, z forward).
R_WA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_WA.setflags(write=False)
# R_WA's rows as a tuple: numba compiles a tuple of floats in as constants, where a global array
# is unpickled at every call of a cached kernel that reads it (~2.5 µs each).
_R_WA_ROWS = tuple(tuple(row) for row in R_WA.tolist())


def ray_direction(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit rays ``m_W(θ, φ)`` (eq. 13, module docstring). theta, phi: (N,). Returns (N, 3)."""
    return ray_direction_and_jacobian(theta, phi)[0]


@njit(cache=True)
def ray_direction_and_jacobian(theta: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``m_W(θ, φ)``, ``∂m_W/∂θ`` and ``∂m_W/∂φ``, each (N, 3), from one evaluation of the four
    sines and cosines per ray; compiled (numba), also called from the prediction's kernel.

    In the angles' frame A ``m_c = [cφ sθ, −sφ, cφ cθ]``, ``∂m_c/∂θ = [cφ cθ, 0, −cφ sθ]``,
    ``∂m_c/∂φ = [−sφ sθ, −cφ, −sφ cθ]``; each is rotated to W by ``R_WA``.
    """
    n = len(theta)
    m, d_theta, d_phi = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    for i in range(n):
        s_t, c_t, s_p, c_p = math.sin(theta[i]), math.cos(theta[i]), math.sin(phi[i]), math.cos(phi[i])
        m_c = (c_p * s_t, -s_p, c_p * c_t)
        dt_c = (c_p * c_t, 0.0, -c_p * s_t)
        dp_c = (-s_p * s_t, -c_p, -s_p * c_t)
        for a in range(3):
            r = _R_WA_ROWS[a]
            m[i, a] = r[0] * m_c[0] + r[1] * m_c[1] + r[2] * m_c[2]
            d_theta[i, a] = r[0] * dt_c[0] + r[1] * dt_c[1] + r[2] * dt_c[2]
            d_phi[i, a] = r[0] * dp_c[0] + r[1] * dp_c[1] + r[2] * dp_c[2]
    return m, d_theta, d_phi


def ray_angles(d_W: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Azimuth θ, elevation φ of a (not necessarily unit) direction in W, and ``∂(θ, φ)/∂d_W`` (2, 3).

    In the angles' frame A ``d_c = R_WAᵀ d_W = (x, y, z)``: ``θ = atan2(x, z)``,
    ``φ = atan2(−y, √(x² + z²))``, both invariant to the length of ``d``.
    """
    x, y, z = R_WA.T @ d_W
    rxz2 = x * x + z * z
    rxz = np.sqrt(rxz2)
    n2 = rxz2 + y * y
    J_c = np.array([[z / rxz2, 0.0, -x / rxz2], [y * x / (rxz * n2), -rxz / n2, y * z / (rxz * n2)]])
    return float(np.arctan2(x, z)), float(np.arctan2(-y, rxz)), J_c @ R_WA.T


def projection_jacobian_normalized(xy: np.ndarray, camera: CameraConfig) -> np.ndarray:
    """``∂(u, v)/∂(x, y)`` (N, 2, 2) of the distorted projection at normalised coordinates ``xy`` (N, 2)
    (:func:`projection_jacobian_at`)."""
    J = np.empty((len(xy), 2, 2))
    for i, (x, y) in enumerate(np.asarray(xy, dtype=float).tolist()):
        J[i] = projection_jacobian_at(x, y, camera.fx_px, camera.fy_px, camera.k1, camera.k2, camera.p1, camera.p2)
    return J


@njit(cache=True)
def projection_jacobian_at(x: float, y: float, fx: float, fy: float, k1: float, k2: float, p1: float,
                           p2: float) -> np.ndarray:
    """``∂(u, v)/∂(x, y)`` (2, 2) of the distorted projection at the normalised point ``(x, y)``.

    ``u = fx (d x + 2 p1 x y + p2 (r² + 2 x²)) + cx``, ``v = fy (d y + p1 (r² + 2 y²) + 2 p2 x y) + cy``,
    ``d = 1 + k1 r² + k2 r⁴``, ``∂d/∂x = 2x (k1 + 2 k2 r²)``. The tangential terms are added last,
    so that without them (p1 = p2 = 0) the result is the radial one to the bit. Compiled (numba):
    the prediction's kernel evaluates it for every feature.
    """
    r2 = x * x + y * y
    d = 1.0 + k1 * r2 + k2 * r2 * r2
    dd = 2.0 * (k1 + 2.0 * k2 * r2)
    cross = 2.0 * p1 * x + 2.0 * p2 * y  # ∂t_x/∂y = ∂t_y/∂x
    J = np.empty((2, 2))
    J[0, 0] = fx * (d + x * x * dd + (2.0 * p1 * y + 6.0 * p2 * x))
    J[0, 1] = fx * x * y * dd + fx * cross
    J[1, 0] = fy * x * y * dd + fy * cross
    J[1, 1] = fy * (d + y * y * dd + (6.0 * p1 * y + 2.0 * p2 * x))
    return J


def inverse_depth_from_pixel(
    p_B_in_W_m: np.ndarray, R_WB: np.ndarray, uv: np.ndarray, camera: CameraConfig, rho_per_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A new inverse-depth feature seen at pixel ``uv`` from the body pose ``(p_B_in_W_m, R_WB)``.

    The anchor is the camera centre ``p_C_in_W_m = p_B_in_W_m + R_WB p_C_in_B_m`` (the camera's mount,
    :func:`gcs.geometry.camera_mount`), the ray ``d_W = R_WB R_BC [x_n, y_n, 1]`` with ``(x_n, y_n)``
    the undistorted normalised pixel, and ``ρ`` the prior (its variance is added by the caller).
    Jacobians for :func:`gcs.slam.state.augment`: ``∂anchor/∂δp = I``,
    ``∂anchor/∂δθ = −[R_WB p_C_in_B_m]×``; ``∂d_W/∂δθ = −[d_W]×``;
    ``∂d_W/∂uv = R_WB R_BC [∂(x_n, y_n)/∂uv; 0]`` with ``∂(x_n, y_n)/∂uv`` the inverse of the
    projection's Jacobian. The camera's calibration (:mod:`gcs.slam.state`): ``∂d_W/∂δφ =
    −R_WB R_BC [r_C]×`` (``r_C = [x_n, y_n, 1]``), and the intrinsics move ``(x_n, y_n)`` as the pixel
    does, backwards: ``∂(x_n, y_n)/∂(fx, fy, cx, cy) = −∂(x_n, y_n)/∂uv [[x_d, 0, 1, 0], [0, y_d, 0, 1]]``.

    Args:
        p_B_in_W_m: (3,) body position in W [m].
        R_WB: (3, 3) body-to-world rotation.
        uv: (2,) pixel.
        rho_per_m: initial inverse depth [1/m].

    Returns:
        ``(y (6,), J_imu (6, 23), J_uv (6, 2))`` (J_imu without the time offset: :func:`gcs.slam.update.add_time_offset_columns`).
    """
    R_BC, p_C_in_B_m = camera_mount(camera)
    lever_W = R_WB @ p_C_in_B_m
    xy = undistort_normalized(uv, camera)
    d_W = R_WB @ R_BC @ np.array([xy[0, 0], xy[0, 1], 1.0])
    theta, phi, J_ang = ray_angles(d_W)
    y = np.array([*(p_B_in_W_m + lever_W), theta, phi, rho_per_m])
    J_imu = np.zeros((6, IMU_DIM))
    J_imu[0:3, P_SLICE] = np.eye(3)
    if np.any(p_C_in_B_m):  # a camera off the body origin swings round it with the attitude
        J_imu[0:3, THETA_SLICE] = -skew(lever_W)
    J_imu[3:5, THETA_SLICE] = J_ang @ -skew(d_W)
    R_WC = R_WB @ R_BC
    J_imu[3:5, MOUNT_SLICE] = J_ang @ -(R_WC @ skew(np.array([xy[0, 0], xy[0, 1], 1.0])))
    J_xy_uv = np.linalg.inv(projection_jacobian_normalized(xy, camera)[0])
    x_d, y_d = (uv[0] - camera.cx_px) / camera.fx_px, (uv[1] - camera.cy_px) / camera.fy_px
    J_imu[3:5, INTRINSICS_SLICE] = J_ang @ R_WC[:, :2] @ -(J_xy_uv @ np.array([[x_d, 0.0, 1.0, 0.0], [0.0, y_d, 0.0, 1.0]]))
    J_uv = np.zeros((6, 2))
    J_uv[3:5, :] = J_ang @ (R_WB @ R_BC[:, :2]) @ J_xy_uv
    return y, J_imu, J_uv


def inverse_depth_to_xyz(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Euclidean point of an inverse-depth feature (eq. 12) and its Jacobian (3, 6)."""
    y = np.asarray(y, dtype=float)
    J = inverse_depth_jacobians(y[None, :], y[5:6])[0]
    return y[0:3] + ray_direction(y[3:4], y[4:5])[0] / float(y[5]), J


@njit(cache=True)
def inverse_depth_jacobians(y: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """``∂p/∂[x y z θ φ ρ]`` (N, 3, 6) of eq. 12 for inverse-depth features ``y`` (N, 6), evaluated
    at the inverse depths ``rho`` (N,) (the features' own, or clamped by the caller):
    ``[I, (∂m/∂θ)/ρ, (∂m/∂φ)/ρ, −m/ρ²]``. Compiled (numba), also called from :func:`_map_points`."""
    m, dm_dtheta, dm_dphi = ray_direction_and_jacobian(y[:, 3], y[:, 4])
    J = np.zeros((len(y), 3, 6))
    for i in range(len(y)):
        for a in range(3):
            J[i, a, a] = 1.0
            J[i, a, 3] = dm_dtheta[i, a] / rho[i]
            J[i, a, 4] = dm_dphi[i, a] / rho[i]
            J[i, a, 5] = -m[i, a] / (rho[i] * rho[i])
    return J


def feature_points_W(features: list, rho_min_per_m: float) -> np.ndarray:
    """(N, 3) the features' points in W: XYZ as they are, inverse depth by eq. 12 with ρ at least
    ``rho_min_per_m`` (points nearer infinity are put at ``1/rho_min_per_m``)."""
    return _map_points(*stacked_features(features), rho_min_per_m, False)[0]


def feature_points_and_jacobians(features: list, rho_min_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`feature_points_W` and each point's Jacobian w.r.t. its feature's parameters (N, 3, 6):
    ``[I 0]`` for XYZ, :func:`inverse_depth_jacobians` at the clamped ρ for inverse depth."""
    return _map_points(*stacked_features(features), rho_min_per_m, True)


def stacked_features(features: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The features' parameters one after the other, each one's first index there, and which are
    inverse depth: the compiled kernels' view of a feature list."""
    idp = np.array([f.kind == INVERSE_DEPTH for f in features], dtype=bool)
    dims = np.where(idp, 6, 3)
    values = np.concatenate([f.value for f in features]) if features else np.zeros(0)
    return values, np.cumsum(dims) - dims, idp


@njit(cache=True)
def _map_points(values: np.ndarray, starts: np.ndarray, idp: np.ndarray, rho_min_per_m: float,
                jacobians: bool) -> tuple[np.ndarray, np.ndarray]:
    """The points (N, 3) of :func:`feature_points_W` and, with ``jacobians``, their Jacobians
    (N, 3, 6; zeros otherwise), from the stacked parameters (:func:`stacked_features`)."""
    n = len(starts)
    points, J = np.empty((n, 3)), np.zeros((n, 3, 6))
    for i in range(n):
        if idp[i]:
            y = values[starts[i] : starts[i] + 6].reshape(1, 6)
            rho = np.array([max(y[0, 5], rho_min_per_m)])
            m = ray_direction_and_jacobian(y[:, 3], y[:, 4])[0]
            for a in range(3):
                points[i, a] = y[0, a] + m[0, a] / rho[0]
            if jacobians:
                J[i] = inverse_depth_jacobians(y, rho)[0]
        else:
            for a in range(3):
                points[i, a] = values[starts[i] + a]
                J[i, a, a] = 1.0
    return points, J


_FLOAT_MAX = float(np.finfo(float).max)


@njit(cache=True)
def position_sigmas(P: np.ndarray, offsets: np.ndarray, dims: np.ndarray, J: np.ndarray, cap_m: float) -> np.ndarray:
    """Each feature's positional σ: the square root of the largest eigenvalue of ``J_i P_ii J_iᵀ``.

    ``P_ii`` is the feature's block of ``P`` and ``J_i`` the Jacobian of its point in W w.r.t.
    its parameters (:func:`inverse_depth_jacobians`; ``[I 0]`` for XYZ). A non-finite
    covariance counts as ``cap_m²``; σ is at most ``cap_m``. Compiled (numba): one loop over the
    map instead of gathering its blocks with fancy indexing.

    Args:
        P: (n, n) error-state covariance.
        offsets: (N,) first index of each feature's block.
        dims: (N,) block sizes (3 or 6).
        J: (N, 3, 6) Jacobians (the first ``dims[i]`` columns are used).
        cap_m: largest σ reported [m].

    Returns:
        (N,) σ [m].
    """
    sigma = np.empty(len(offsets))
    JB, C, cov = np.empty((3, 6)), np.empty((3, 3)), np.empty((3, 3))
    for i in range(len(offsets)):
        o, d = offsets[i], dims[i]
        for a in range(3):
            for c in range(d):
                JB[a, c] = 0.0
                for k in range(d):
                    JB[a, c] += J[i, a, k] * P[o + k, o + c]
        for a in range(3):
            for b in range(3):
                C[a, b] = 0.0
                for c in range(d):
                    C[a, b] += JB[a, c] * J[i, b, c]
        for a in range(3):
            for b in range(3):
                c = 0.5 * (C[a, b] + C[b, a])
                if math.isnan(c) or c == math.inf:
                    c = cap_m * cap_m
                elif c == -math.inf:
                    c = -_FLOAT_MAX  # as np.nan_to_num
                cov[a, b] = c
        largest = np.linalg.eigvalsh(cov)[-1]
        sigma[i] = min(math.sqrt(max(largest, 0.0)), cap_m)
    return sigma


def linearity_index(y: np.ndarray, sigma_rho: np.ndarray, p_camera_W: np.ndarray) -> np.ndarray:
    """Civera et al.'s linearity index of the inverse-depth → XYZ map: small means XYZ is safe.

    ``L = 4 σ_d / d₁ · |cos α|``: ``σ_d = σ_ρ / ρ²`` the depth's standard deviation along the ray
    from the anchor, ``d₁`` the distance from the current camera to the point, ``α`` the angle
    between the anchor's ray and the current camera's ray (Civera 2008, §VI).

    Args:
        y: (N, 6) inverse-depth features.
        sigma_rho: (N,) their inverse depth's standard deviation [1/m].
        p_camera_W: (3,) the current camera centre in W [m].

    Returns:
        (N,) indices; ``inf`` where ρ ≤ 0 (at or beyond infinity) or the camera is at the point.
    """
    y = np.atleast_2d(y)
    rho = y[:, 5]
    ok = rho > 1e-6
    safe_rho = np.where(ok, rho, 1.0)
    m = ray_direction(y[:, 3], y[:, 4])
    h = y[:, 0:3] + m / safe_rho[:, None] - p_camera_W
    d1 = np.linalg.norm(h, axis=1)
    ok &= d1 > 1e-6
    d1 = np.where(ok, d1, 1.0)
    cos_alpha = np.einsum("ij,ij->i", m, h) / d1
    index = 4.0 * np.asarray(sigma_rho) / (safe_rho * safe_rho) / d1 * np.abs(cos_alpha)
    return np.where(ok, index, np.inf)


def extract_patch(grey: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """The reference patch (31 × 31) centred on ``uv`` (sub-pixel, bilinear), or None when its
    central 15 × 15 template would leave the image (beyond that the border is replicated)."""
    u, v = float(uv[0]), float(uv[1])
    h, w = grey.shape
    if not (PATCH_HALF_PX <= u <= w - 1 - PATCH_HALF_PX and PATCH_HALF_PX <= v <= h - 1 - PATCH_HALF_PX):
        return None
    size = 2 * REFERENCE_HALF_PX + 1
    return cv2.getRectSubPix(grey, (size, size), (u, v))


def central_template(patch: np.ndarray) -> np.ndarray:
    """The 15 × 15 centre of a reference patch (the template of a view like the reference's)."""
    c = patch.shape[0] // 2
    return patch[c - PATCH_HALF_PX : c + PATCH_HALF_PX + 1, c - PATCH_HALF_PX : c + PATCH_HALF_PX + 1]


def patch_view(p_C_in_W_m: np.ndarray, R_WC: np.ndarray, uv: np.ndarray, camera: CameraConfig) -> PatchView:
    """The :class:`~gcs.slam.state.PatchView` of a patch cut at pixel ``uv`` by the camera at
    ``(p_C_in_W_m, R_WC)``, with the rays :func:`warp_templates` needs."""
    uv = np.array(uv, dtype=float)
    offsets = np.array([[0.0, 0.0], [WARP_STEP_PX, 0.0], [0.0, WARP_STEP_PX]])
    xy = undistort_normalized(uv[None, :] + offsets, camera)
    rays_W = np.column_stack([xy, np.ones(3)]) @ R_WC.T
    return PatchView(np.array(p_C_in_W_m, dtype=float), np.array(R_WC, dtype=float), uv, rays_W)


def warp_templates(points_W: np.ndarray, views: list, p_C_in_W_m: np.ndarray, R_WC: np.ndarray,
                   camera: CameraConfig) -> np.ndarray:
    """Each feature's local affine map from its reference view to the current view (MonoSLAM's
    patch warping: the patch taken as a plane through the point, facing the reference camera).

    Two pixels ``WARP_STEP_PX`` from the reference centre are back-projected onto that plane and
    projected with the current camera; their offsets from the centre's projection give
    ``A = ∂uv_now/∂uv_ref``.

    Args:
        points_W: (N, 3) the features' current points in W [m].
        views: N :class:`gcs.slam.state.PatchView` (``None``: the identity map).
        p_C_in_W_m, R_WC: the current camera centre in W and camera-to-world rotation.

    Returns:
        (N, 2, 2) maps; NaN where the plane or a point is behind a camera, or the scale is beyond
        ``MAX_WARP_SCALE``.
    """
    known = [i for i, v in enumerate(views) if v is not None]
    maps = np.tile(np.eye(2), (len(views), 1, 1))
    if known:
        maps[known] = _warp_maps(points_W[known], [views[i] for i in known], p_C_in_W_m, R_WC, camera)
    return maps


def _warp_maps(points_W: np.ndarray, views: list, p_C_in_W_m: np.ndarray, R_WC: np.ndarray,
               camera: CameraConfig) -> np.ndarray:
    n = len(views)
    ref_p = np.array([v.p_C_in_W_m for v in views])
    rays_W = np.array([v.rays_W for v in views])  # (n, 3 points, 3)
    h_C, front = _patch_plane_in_camera(points_W, ref_p, rays_W, p_C_in_W_m, R_WC)
    uv_now = np.full((n, 3, 2), np.nan)
    if front.any():
        uv_now[front] = project(h_C[front].reshape(-1, 3), camera).reshape(-1, 3, 2)
    return _affine_maps(uv_now)


@njit(cache=True)
def _patch_plane_in_camera(points_W: np.ndarray, ref_p: np.ndarray, rays_W: np.ndarray, p_C_in_W_m: np.ndarray,
                           R_WC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference rays' points on each patch's plane, in the current camera (:func:`warp_templates`).

    The plane passes through the feature's point with the normal ``n`` from the reference centre
    ``c`` to it, at distance ``d``; the ray ``r`` meets it at ``c + λ r``, ``λ = d / (r · n)``, and
    that point is ``R_CW (c + λ r − p_C_in_W_m)`` in the current camera.

    Args:
        points_W: (n, 3) the features' points; ref_p: (n, 3) reference centres; rays_W: (n, 3, 3)
            the reference rays (rows); p_C_in_W_m, R_WC: the current camera.

    Returns:
        ``(h_C (n, 3, 3), front (n,))``: front where every λ is finite (ray not parallel to the
        plane) and every point is in front of the current camera.
    """
    n = len(points_W)
    h_C, front = np.empty((n, 3, 3)), np.ones(n, dtype=np.bool_)
    for i in range(n):
        to_point = points_W[i] - ref_p[i]
        dist = math.sqrt(to_point[0] * to_point[0] + to_point[1] * to_point[1] + to_point[2] * to_point[2])
        normal = to_point / max(dist, 1e-9)
        for k in range(3):
            ray = rays_W[i, k]
            along = ray[0] * normal[0] + ray[1] * normal[1] + ray[2] * normal[2]
            lam = dist / along if along > 1e-6 else math.nan
            d = ref_p[i] + lam * ray - p_C_in_W_m
            for a in range(3):
                h_C[i, k, a] = d[0] * R_WC[0, a] + d[1] * R_WC[1, a] + d[2] * R_WC[2, a]
            front[i] &= math.isfinite(lam) and h_C[i, k, 2] > 1e-6
    return h_C, front


@njit(cache=True)
def _affine_maps(uv_now: np.ndarray) -> np.ndarray:
    """``A`` (n, 2, 2) from the current pixels of the reference centre and of the two pixels
    ``WARP_STEP_PX`` right of and below it (n, 3, 2): columns ``(uv₁ − uv₀, uv₂ − uv₀) / step``;
    NaN where not finite or the scale ``det A`` is beyond ``MAX_WARP_SCALE``."""
    n = len(uv_now)
    A = np.empty((n, 2, 2))
    for i in range(n):
        for c in range(2):
            A[i, 0, c] = (uv_now[i, c + 1, 0] - uv_now[i, 0, 0]) / WARP_STEP_PX
            A[i, 1, c] = (uv_now[i, c + 1, 1] - uv_now[i, 0, 1]) / WARP_STEP_PX
        det = A[i, 0, 0] * A[i, 1, 1] - A[i, 0, 1] * A[i, 1, 0]
        if not (math.isfinite(det) and MAX_WARP_SCALE**-2 < det < MAX_WARP_SCALE**2):
            A[i] = math.nan
    return A


def warped_templates(patches: list[np.ndarray], maps: np.ndarray) -> list[np.ndarray | None]:
    """The 15 × 15 templates of the current view: each reference patch resampled through its map
    ``A`` (:func:`warp_templates`, (N, 2, 2)); None where ``A`` is NaN.

    The template pixel at offset ``d`` from the centre is the patch's at ``A⁻¹ d``: the inverse
    maps are formed for all patches at once, the resampling is ``cv2.warpAffine`` per patch.
    """
    maps = np.asarray(maps, dtype=float).reshape(-1, 2, 2)
    a, b, c, d = maps[:, 0, 0], maps[:, 0, 1], maps[:, 1, 0], maps[:, 1, 1]
    det = a * d - b * c
    usable = np.isfinite(det) & (det != 0.0)
    det = np.where(usable, det, 1.0)
    M = np.empty((len(maps), 2, 3))
    M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1] = d / det, -b / det, -c / det, a / det  # A⁻¹
    centres = np.array([patch.shape[0] // 2 for patch in patches])
    M[:, :, 2] = centres[:, None] - M[:, :, :2].sum(axis=2) * PATCH_HALF_PX  # template centre → patch centre
    size = 2 * PATCH_HALF_PX + 1
    return [
        cv2.warpAffine(patch, M_i, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                       borderMode=cv2.BORDER_REPLICATE) if ok else None
        for patch, M_i, ok in zip(patches, M, usable, strict=True)
    ]


def _cell_edges(length: int, cells: int) -> np.ndarray:
    """Pixel edges of ``cells`` equal grid cells along a side of ``length`` pixels (the last one
    may be shorter)."""
    size = -(-length // cells)
    return np.minimum(np.arange(cells + 1) * size, length)


def empty_cells_mask(shape: tuple[int, int], occupied_uv: np.ndarray, config: EkfConfig) -> np.ndarray:
    """uint8 mask (H, W), 255 inside the grid cells that hold none of ``occupied_uv`` (N, 2)."""
    h, w = shape
    rows, cols = config.grid_rows, config.grid_cols
    free = np.ones((rows, cols), dtype=bool)
    if len(occupied_uv):
        c = np.clip((occupied_uv[:, 0] * cols / w).astype(int), 0, cols - 1)
        r = np.clip((occupied_uv[:, 1] * rows / h).astype(int), 0, rows - 1)
        free[r, c] = False
    mask = np.zeros((h, w), dtype=np.uint8)
    row_edges, col_edges = _cell_edges(h, rows), _cell_edges(w, cols)
    for r, c in zip(*np.nonzero(free), strict=True):
        mask[row_edges[r] : row_edges[r + 1], col_edges[c] : col_edges[c + 1]] = 255
    border = PATCH_HALF_PX + config.seed_border_px
    mask[:border, :] = mask[-border:, :] = 0
    mask[:, :border] = mask[:, -border:] = 0
    return mask


def detect_new_corners(grey: np.ndarray, mask: np.ndarray, count: int, config: EkfConfig) -> np.ndarray:
    """Up to ``count`` Shi–Tomasi corners inside ``mask`` (uint8, H×W; :func:`empty_cells_mask`),
    at most one per grid cell, strongest first.

    Corners are scored as ``cv2.goodFeaturesToTrack`` scores them (the minimum eigenvalue of the
    gradients' structure tensor, ``cv2.cornerMinEigenVal``), coarse to fine: each open cell's
    best is found on the image at half resolution (a quarter of the work; the 15 × 15 patches
    are tracked at a larger scale than a pixel anyway), and only the corners kept are refined at
    full resolution, within ``REFINE_HALF_PX`` of where the coarse level put them. As in
    ``goodFeaturesToTrack``, a corner must score at least ``corner_quality`` times the best one in
    the mask, and corners closer than ``corner_min_distance_px`` to a stronger one are dropped.

    Returns:
        (K, 2) float pixel positions, K ≤ count.
    """
    if count <= 0 or not mask.any():
        return np.zeros((0, 2))
    h, w = grey.shape
    block = config.corner_block_size_px
    coarse = cv2.cornerMinEigenVal(cv2.pyrDown(grey), block, ksize=3)
    coarse_mask = np.ascontiguousarray(mask[::2, ::2][: coarse.shape[0], : coarse.shape[1]])
    row_edges, col_edges = _cell_edges(h, config.grid_rows), _cell_edges(w, config.grid_cols)
    candidates: list[tuple[float, int, int, int]] = []  # (coarse score, u, v, cell)
    for r in range(config.grid_rows):
        for c in range(config.grid_cols):
            y0, y1 = (row_edges[r] + 1) // 2, (row_edges[r + 1] + 1) // 2
            x0, x1 = (col_edges[c] + 1) // 2, (col_edges[c + 1] + 1) // 2
            cell_mask = coarse_mask[y0:y1, x0:x1]
            if y1 <= y0 or x1 <= x0 or not cell_mask.any():
                continue
            _, best, _, (j, i) = cv2.minMaxLoc(coarse[y0:y1, x0:x1], cell_mask)
            if best > 0.0:
                candidates.append((best, 2 * (x0 + j), 2 * (y0 + i), r * config.grid_cols + c))
    if not candidates:
        return np.zeros((0, 2))
    candidates.sort(reverse=True)
    floor = config.corner_quality * candidates[0][0]
    min_d2 = float(config.corner_min_distance_px) ** 2
    pad = REFINE_HALF_PX + block // 2 + 2  # the eigenvalue's support round a pixel (3×3 Sobel)
    kept: list[tuple[float, float]] = []
    for score, u, v, cell in candidates:
        if score < floor or len(kept) == count:
            break
        r, c = divmod(cell, config.grid_cols)
        # the refinement window, inside the cell and the mask
        x0, x1 = max(u - REFINE_HALF_PX, col_edges[c]), min(u + REFINE_HALF_PX + 1, col_edges[c + 1])
        y0, y1 = max(v - REFINE_HALF_PX, row_edges[r]), min(v + REFINE_HALF_PX + 1, row_edges[r + 1])
        window_mask = mask[y0:y1, x0:x1]
        if not window_mask.any():
            continue
        ya, yb, xa, xb = max(y0 - pad, 0), min(y1 + pad, h), max(x0 - pad, 0), min(x1 + pad, w)
        fine = cv2.cornerMinEigenVal(grey[ya:yb, xa:xb], block, ksize=3)[y0 - ya : y1 - ya, x0 - xa : x1 - xa]
        _, _, _, (j, i) = cv2.minMaxLoc(fine, window_mask)
        uf, vf = float(x0 + j), float(y0 + i)
        if all((uf - ku) ** 2 + (vf - kv) ** 2 >= min_d2 for ku, kv in kept):
            kept.append((uf, vf))
    return np.array(kept, dtype=float).reshape(-1, 2)


def patch_is_textured(patch: np.ndarray, config: EkfConfig) -> bool:
    """Enough contrast for a stable correlation peak (a flat patch correlates with anything)."""
    return float(central_template(patch).std()) >= config.min_patch_std


def update_confidence(confidence: float, matched: bool, config: EkfConfig) -> float:
    """Paper §5: up on a match, down on a miss, clamped to [0, 1]."""
    step = config.confidence_up if matched else -config.confidence_down
    return min(1.0, max(0.0, confidence + step))
