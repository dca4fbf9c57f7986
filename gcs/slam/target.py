"""The known target (paper §4.2): finding the checkerboard in a frame and the pose it gives.

The target is a checkerboard of ``cols × rows`` inner corners whose positions in W are known. Seen
in a frame, its corners fix the camera's pose in W, scale included: that is how the EKF starts with
scale, and how it is re-initialised after it lost its way.
"""

from __future__ import annotations

import cv2
import numpy as np

from gcs.config import CameraConfig
from gcs.geometry import camera_matrix, camera_mount, distortion_coefficients, project, rotation_to_quat

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)


def find_target(grey: np.ndarray, cols: int, rows: int,
                roi: tuple[int, int, int, int] | None = None) -> np.ndarray | None:
    """The checkerboard's inner corners in ``grey``, refined to sub-pixel.

    A search over a whole textured frame without the board costs tens of ms; where the board is
    expected, ``roi`` keeps it to that region (:func:`predicted_roi`).

    Args:
        grey: (H, W) uint8 image.
        cols, rows: inner corners per row and per column.
        roi: ``(x0, y0, x1, y1)`` pixel box to search in, or ``None`` for the whole frame.

    Returns:
        (cols·rows, 2) pixels of the whole frame in OpenCV's order (row by row, which may be the
        board's order or its reverse: the board looks the same turned by 180°), or ``None`` when
        not found.
    """
    x0, y0 = (0, 0) if roi is None else roi[:2]
    region = grey if roi is None else grey[roi[1]:roi[3], roi[0]:roi[2]]
    if min(region.shape) < 16:
        return None
    found, corners = cv2.findChessboardCorners(
        region, (cols, rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_FAST_CHECK)
    if not found:
        return None
    corners = cv2.cornerSubPix(region, corners, (5, 5), (-1, -1), _SUBPIX_CRITERIA)
    return corners.reshape(-1, 2).astype(float) + (x0, y0)


def predicted_roi(corners_C: np.ndarray, camera: CameraConfig, margin: float,
                  min_inside: float = 0.8) -> tuple[int, int, int, int] | None:
    """Where to look for the board: its predicted corners' box, grown by ``margin`` × its size on
    every side (for the pose's error), clipped to the image.

    Args:
        corners_C: (N, 3) the board's corners in the camera frame of the predicted pose [m].
        margin: growth per side, as a fraction of the box's width and height.
        min_inside: the fraction of the predicted corners that must be inside the image.

    Returns:
        ``(x0, y0, x1, y1)``, or ``None`` when the board is not predicted in view (behind the
        camera, or fewer than ``min_inside`` of its corners in the image).
    """
    if np.any(corners_C[:, 2] <= 0.0):
        return None
    uv = project(corners_C, camera)
    w, h = camera.width_px, camera.height_px
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    if inside.mean() < min_inside:
        return None
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    grow = margin * (hi - lo)
    x0, y0 = np.floor(np.maximum(lo - grow, 0)).astype(int)
    x1, y1 = np.ceil(np.minimum(hi + grow, (w, h))).astype(int)
    return int(x0), int(y0), int(x1), int(y1)


def pose_from_target(px: np.ndarray, corners_W: np.ndarray, camera: CameraConfig
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """The body pose in W that the detected corners give (PnP), with the order resolved.

    The detection's order is the board's or its reverse (:func:`find_target`); of the two PnP
    solutions, the one that holds the camera upright (its image's y axis pointing down in W, as
    on a flying multirotor; for the AR.Drone's mount, the body's z up) is taken. The camera's
    mount (``R_BC``, ``p_C_in_B_m``) takes its pose to the body's.

    Args:
        px: (N, 2) detected corners.
        corners_W: (N, 3) the corners' positions in W [m], in the board's order.
        camera: the intrinsics and distortion.

    Returns:
        ``(p_B_in_W (3,), q_WB (4,), px (N, 2) in the order of corners_W, rms reprojection error
        [px])``, or ``None`` when neither order gives an upright pose in front of the board.
    """
    K, dist = camera_matrix(camera), distortion_coefficients(camera)
    R_BC, p_C_in_B_m = camera_mount(camera)
    best = None
    for ordered in (px, px[::-1]):
        ok, rvec, tvec = cv2.solvePnP(corners_W, ordered, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            continue
        R_CW = cv2.Rodrigues(rvec)[0]
        R_WB = R_CW.T @ R_BC.T  # R_WC R_CB
        p_B_in_W_m = (-R_CW.T @ tvec).ravel() - R_WB @ p_C_in_B_m  # the camera centre, less the mount's lever
        p_C = corners_W @ R_CW.T + tvec.ravel()
        upright = -R_CW[1, 2]  # the image's down axis (R_WC's column y) against W's down
        if upright <= 0.0 or np.any(p_C[:, 2] <= 0.0):
            continue  # upside down, or the board behind the camera
        rms = float(np.sqrt(np.mean(np.sum((project(p_C, camera) - ordered) ** 2, axis=1))))
        if best is None or upright > best[0]:
            best = (upright, p_B_in_W_m, rotation_to_quat(R_WB), np.ascontiguousarray(ordered), rms)
    return None if best is None else best[1:]
