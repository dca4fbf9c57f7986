"""Rotations and the camera model shared by the simulator, the vision steps and the filter.

Quaternions are ``[w, x, y, z]`` (Hamilton, unit); ``q_AB`` rotates vectors from frame B into
frame A: ``v_A = R(q_AB) v_B``. Pure functions on numpy arrays.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from gcs.config import CameraConfig

# The AR.Drone 2.0's front camera C (OpenCV: x right, y down, z forward) in its body B (FLU):
# columns are C's axes in B. CameraConfig's default mount; the simulator renders with it.
R_BC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def quat_multiply(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Hamilton product ``q ⊗ r`` of two wxyz quaternions."""
    w0, x0, y0, z0 = np.asarray(q, dtype=float).tolist()  # Python floats: the same IEEE arithmetic, faster
    w1, x1, y1, z1 = np.asarray(r, dtype=float).tolist()
    return np.array(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ]
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit wxyz quaternion."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with non-negative w (the same rotation, one representative)."""
    w, x, y, z = np.asarray(q, dtype=float).tolist()
    norm = math.sqrt(w * w + x * x + y * y + z * z) or math.nan  # no rotation to scale to: NaN, not a raise
    if w < 0:
        norm = -norm
    return np.array([w / norm, x / norm, y / norm, z / norm])


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """3×3 rotation matrix of a unit wxyz quaternion."""
    w, x, y, z = np.asarray(q, dtype=float).tolist()
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit wxyz quaternion (w ≥ 0) of a 3×3 rotation matrix (Shepperd's method)."""
    trace = np.trace(R)
    candidates = np.array([trace, R[0, 0], R[1, 1], R[2, 2]])
    i = int(np.argmax(candidates))
    if i == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif i == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif i == 2:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_from_rotvec(theta: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation vector ``theta`` (axis × angle [rad]); exact for small angles."""
    x, y, z = np.asarray(theta, dtype=float).tolist()
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return quat_normalize(np.array([1.0, 0.5 * x, 0.5 * y, 0.5 * z]))
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * x, s * y, s * z])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis × angle, angle in [0, π]) of a unit wxyz quaternion."""
    q = quat_normalize(q)
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * np.arctan2(s, q[0]) / s * q[1:]


def euler_zyx_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """``q_WB`` of ZYX Euler angles: yaw about z, then pitch about y, then roll about x."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler_zyx(q: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) [rad] of a wxyz quaternion, ZYX convention; pitch in [-π/2, π/2]."""
    w, x, y, z = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def skew(v: np.ndarray) -> np.ndarray:
    """3×3 matrix ``[v]×`` with ``[v]× u = v × u``."""
    x, y, z = np.asarray(v, dtype=float).tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


@functools.lru_cache(maxsize=16)
def camera_mount(camera: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """The camera's mount on the body as arrays: ``(R_BC (3, 3), p_C_in_B_m (3,))``.

    Read-only and cached per camera: the filter asks for them several times a frame.
    """
    R = np.array(camera.R_BC, dtype=float)
    t = np.array(camera.p_C_in_B_m, dtype=float)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"camera mount: expected a 3 × 3 R_BC and a 3-vector p_C_in_B_m, got {R.shape} and {t.shape}")
    R.setflags(write=False)
    t.setflags(write=False)
    return R, t


def level_attitude(f_B: np.ndarray, forward_B: np.ndarray) -> np.ndarray:
    """``q_WB`` of a body at rest in the level frame W whose z is up and whose x is the horizontal
    direction of ``forward_B``.

    At rest the accelerometer reads gravity's reaction, so ``f_B`` is W's z (up) in B. W's x is
    ``forward_B`` with its vertical part removed; when ``forward_B`` is (nearly) vertical, the
    body axis nearest the horizontal is used instead.

    Args:
        f_B: (3,) specific force in B [m/s²], not zero.
        forward_B: (3,) the direction in B that W's heading follows (the camera's optical axis).

    Returns:
        (4,) wxyz ``q_WB``.
    """
    f = np.asarray(f_B, dtype=float)
    norm = float(np.linalg.norm(f))
    if not (math.isfinite(norm) and norm > 0.0):
        raise ValueError(f"level_attitude: expected a finite non-zero specific force, got {f_B!r}")
    up = f / norm
    ahead = np.asarray(forward_B, dtype=float)
    horizontal = ahead - (ahead @ up) * up
    if np.linalg.norm(horizontal) < 1e-6 * max(float(np.linalg.norm(ahead)), 1e-300):
        axis = np.eye(3)[int(np.argmin(np.abs(up)))]
        horizontal = axis - (axis @ up) * up
    x = horizontal / np.linalg.norm(horizontal)
    R_BW = np.column_stack([x, np.cross(up, x), up])  # W's axes in B
    return rotation_to_quat(R_BW.T)


def camera_matrix(camera: CameraConfig) -> np.ndarray:
    """3×3 intrinsic matrix K."""
    return np.array(
        [[camera.fx_px, 0.0, camera.cx_px], [0.0, camera.fy_px, camera.cy_px], [0.0, 0.0, 1.0]]
    )


def distortion_coefficients(camera: CameraConfig) -> np.ndarray:
    """OpenCV ``(k1, k2, p1, p2, k3)`` for the camera's radial-tangential distortion."""
    return np.array([camera.k1, camera.k2, camera.p1, camera.p2, 0.0])


def _tangential(xy: np.ndarray, camera: CameraConfig) -> np.ndarray:
    """(N, 2) the tangential part of the distortion at normalised ``xy`` (N, 2):
    ``(2 p1 x y + p2 (r² + 2 x²), p1 (r² + 2 y²) + 2 p2 x y)``."""
    x, y = xy[:, 0], xy[:, 1]
    r2, xy2 = x * x + y * y, 2.0 * x * y
    return np.column_stack([camera.p1 * xy2 + camera.p2 * (r2 + 2.0 * x * x),
                            camera.p1 * (r2 + 2.0 * y * y) + camera.p2 * xy2])


def project(p_C: np.ndarray, camera: CameraConfig) -> np.ndarray:
    """Pixel coordinates of points in the camera frame, with radial-tangential distortion.

    ``x = X/Z, y = Y/Z``, ``d = 1 + k1 r² + k2 r⁴`` with ``r² = x² + y²``, ``u = fx·(d·x + t_x) + cx``,
    ``v = fy·(d·y + t_y) + cy`` (the paper's eq. 10 plus distortion; ``t`` the tangential part,
    :class:`gcs.config.CameraConfig`).

    Args:
        p_C: (N, 3) points in C [m]; Z must be > 0.

    Returns:
        (N, 2) pixel coordinates.
    """
    p_C = np.atleast_2d(p_C)
    xy = p_C[:, :2] / p_C[:, 2:3]
    r2 = np.sum(xy * xy, axis=1, keepdims=True)
    d = 1.0 + camera.k1 * r2 + camera.k2 * r2 * r2
    if camera.p1 == 0.0 and camera.p2 == 0.0:  # radial only (the AR.Drone): the fewer operations of old
        return np.column_stack(
            [camera.fx_px * d[:, 0] * xy[:, 0] + camera.cx_px, camera.fy_px * d[:, 0] * xy[:, 1] + camera.cy_px]
        )
    distorted = d * xy + _tangential(xy, camera)
    return np.column_stack([camera.fx_px * distorted[:, 0] + camera.cx_px, camera.fy_px * distorted[:, 1] + camera.cy_px])


def undistort_normalized(uv: np.ndarray, camera: CameraConfig, iterations: int = 8) -> np.ndarray:
    """Normalised undistorted coordinates ``(X/Z, Y/Z)`` of pixels: the inverse of :func:`project`.

    Fixed-point iteration ``xy ← (x_d − t(xy)) / d(xy)`` from the distorted normalised point.

    Args:
        uv: (N, 2) pixel coordinates.
        iterations: fixed-point steps; a lens's mild distortion converges in a few (the
            AR.Drone's to 10⁻⁸ px in 8; EuRoC's cam0, k1 = −0.28, to 0.011 px, 10⁻⁴ px in 12).

    Returns:
        (N, 2) normalised coordinates.
    """
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    xd = np.column_stack([(uv[:, 0] - camera.cx_px) / camera.fx_px, (uv[:, 1] - camera.cy_px) / camera.fy_px])
    xy = xd.copy()
    tangential = camera.p1 != 0.0 or camera.p2 != 0.0
    for _ in range(iterations):
        r2 = np.sum(xy * xy, axis=1, keepdims=True)
        radial = 1.0 + camera.k1 * r2 + camera.k2 * r2 * r2
        xy = (xd - _tangential(xy, camera)) / radial if tangential else xd / radial
    return xy
