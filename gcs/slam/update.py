"""The camera measurement: projection of map features (paper eq. 9–10), active search, 1-point RANSAC.

Measurement model: the camera is fixed on the body, its centre at ``p_C_in_B_m`` and its axes
``R_BC`` in B (:class:`gcs.config.CameraConfig`; the AR.Drone's sits at the body origin), so it
is at ``p_C_in_W_m = p_B_in_W_m + R_WB p_C_in_B_m`` and the ray to a feature in C is ``h_C = R_CW h_W`` with
``R_CW = (R_WB R_BC)ᵀ`` (eq. 9) and

- XYZ feature ``p``: ``h_W = p − p_C_in_W_m``;
- inverse-depth feature ``[a θ φ ρ]``: ``h_W = ρ (a − p_C_in_W_m) + m(θ, φ)``, which is eq. 12's
  ``p − p_C_in_W_m`` times ρ: the same direction, and finite for a point at infinity (ρ = 0).

The pixel is :func:`gcs.geometry.project` of ``h_C`` (eq. 10 with the lens's distortion).
With ``R_WB = (I + [δθ]×) R̂_WB`` (so ``p_C_in_W_m`` moves by ``−[R̂_WB p_C_in_B_m]× δθ``) the Jacobians
are ``∂h_C/∂δθ = R_CW [h_W + ρ R̂_WB p_C_in_B_m]×`` (ρ = 1 for XYZ),
``∂h_C/∂δp = −R_CW`` (XYZ) or ``−ρ R_CW`` (inverse depth), ``∂h_C/∂p = R_CW``,
``∂h_C/∂a = ρ R_CW``, ``∂h_C/∂(θ, φ) = R_CW ∂m/∂(θ, φ)``, ``∂h_C/∂ρ = R_CW (a − p_C_in_W_m)``; chained with
``∂uv/∂h_C = ∂uv/∂(x, y) · ∂(x, y)/∂h_C``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from gcs.config import CameraConfig, EkfConfig
from gcs.geometry import camera_mount, project, quat_to_rotation
from gcs.slam.features import PATCH_HALF_PX, projection_jacobian_at, ray_direction_and_jacobian, stacked_features
from gcs.slam.state import P_SLICE, THETA_SLICE, Feature, State, sparse_rows_dot

MIN_DEPTH_COSINE = 0.1  # rays more than ~84° off the optical axis are not in view
_P0, _TH0 = P_SLICE.start, THETA_SLICE.start  # as ints: numba freezes int globals, not slices


@dataclass(frozen=True)
class Prediction:
    """Predicted pixels of a list of features and their Jacobian.

    Attributes:
        uv: (N, 2) predicted pixels (0 where ``in_front`` is False).
        H: (2N, dim) Jacobian of the stacked ``(u, v)`` w.r.t. the error state (rows of features
            not in front are 0).
        in_front: (N,) the feature is in front of the camera (projectable).
    """

    uv: np.ndarray
    H: np.ndarray
    in_front: np.ndarray

    def subset(self, keep: np.ndarray, columns: np.ndarray) -> Prediction:
        """The prediction of the features where ``keep`` (N,) is True, ``H`` cut to the error-state
        indices where ``columns`` is True (what :func:`gcs.slam.state.remove_features` keeps)."""
        rows = np.repeat(keep, 2)
        return Prediction(self.uv[keep], self.H[np.ix_(rows, columns)], self.in_front[keep])


def camera_rotation(state: State, camera: CameraConfig) -> np.ndarray:
    """``R_WC = R_WB R_BC``: the camera-to-world rotation of the state's pose."""
    return quat_to_rotation(state.q_WB) @ camera_mount(camera)[0]


def camera_centre(state: State, camera: CameraConfig) -> np.ndarray:
    """``p_C_in_W_m = p_B_in_W_m + R_WB p_C_in_B_m``: the camera centre of the state's pose in W [m] (3,)."""
    return state.p_B_in_W_m + quat_to_rotation(state.q_WB) @ camera_mount(camera)[1]


def predict(state: State, features: list[Feature], camera: CameraConfig, jacobian: bool = True) -> Prediction:
    """Project ``features`` (a subset of ``state.features``) with the state's pose (module docstring).

    ``jacobian=False`` leaves ``H`` empty (0 × dim): only the pixels are wanted. The per-feature
    arithmetic is compiled (:func:`_rays_in_world`, :func:`_fill_jacobian`); the pixels are
    :func:`gcs.geometry.project`'s.
    """
    n = len(features)
    R_WB = quat_to_rotation(state.q_WB)
    R_BC, p_C_in_B_m = camera_mount(camera)
    R_WC, lever_W = R_WB @ R_BC, R_WB @ p_C_in_B_m
    p_C_in_W_m = state.p_B_in_W_m + lever_W
    values, starts, idp = stacked_features(features)
    h_W, dm = _rays_in_world(values, starts, idp, p_C_in_W_m)
    h_C = h_W @ R_WC  # rows: R_CW h_W
    norm = np.sqrt(np.add.reduce(h_C * h_C, axis=1))  # np.linalg.norm's own arithmetic, without its checks
    in_front = np.isfinite(norm) & (h_C[:, 2] > MIN_DEPTH_COSINE * np.maximum(norm, 1e-12))
    uv = np.zeros((n, 2))
    H = np.zeros((2 * n if jacobian else 0, state.dim))
    if not in_front.any():
        return Prediction(uv, H, in_front)
    k = np.flatnonzero(in_front)
    uv[k] = project(h_C[k], camera)
    if jacobian:
        offsets = np.array([f.offset for f in features], dtype=np.int64)
        _fill_jacobian(H, k, h_C, h_W, dm, idp, values, starts, offsets, p_C_in_W_m, R_WC, lever_W,
                       camera.fx_px, camera.fy_px, camera.k1, camera.k2, camera.p1, camera.p2)
    return Prediction(uv, H, in_front)


@njit(cache=True)
def _rays_in_world(values: np.ndarray, starts: np.ndarray, idp: np.ndarray, p_C_in_W_m: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``h_W`` (N, 3) of each feature (module docstring) and, for inverse depth, ``∂m/∂(θ, φ)``
    (N, 2, 3; zero for XYZ).

    Args:
        values: the features' parameters one after the other; feature ``i``'s start at ``starts[i]``.
        idp: (N,) inverse depth (else XYZ).
        p_C_in_W_m: (3,) the camera centre in W [m].
    """
    n = len(starts)
    h_W, dm = np.empty((n, 3)), np.zeros((n, 2, 3))
    for i in range(n):
        y = values[starts[i] : starts[i] + (6 if idp[i] else 3)]
        if idp[i]:
            m, dm_dtheta, dm_dphi = ray_direction_and_jacobian(y[3:4], y[4:5])
            for a in range(3):
                h_W[i, a] = y[5] * (y[a] - p_C_in_W_m[a]) + m[0, a]
                dm[i, 0, a], dm[i, 1, a] = dm_dtheta[0, a], dm_dphi[0, a]
        else:
            for a in range(3):
                h_W[i, a] = y[a] - p_C_in_W_m[a]
    return h_W, dm


@njit(cache=True)
def _fill_jacobian(H: np.ndarray, front: np.ndarray, h_C: np.ndarray, h_W: np.ndarray, dm: np.ndarray,
                   idp: np.ndarray, values: np.ndarray, starts: np.ndarray, offsets: np.ndarray, p_C_in_W_m: np.ndarray,
                   R_WC: np.ndarray, lever_W: np.ndarray, fx: float, fy: float, k1: float, k2: float, p1: float,
                   p2: float) -> None:
    """The rows ``(2i, 2i + 1)`` of ``H`` of the features ``front`` (in front of the camera), in place.

    ``∂uv/∂h_W = ∂uv/∂(x, y) · ∂(x, y)/∂h_C · R_CW`` with ``∂(x, y)/∂h_C = [[1/z, 0, −x/z],
    [0, 1/z, −y/z]]``, then the module docstring's ``∂h_C`` terms: ``δp`` (−ρ, ρ = 1 for XYZ),
    ``δθ`` (``[h_W + ρ lever_W]×``), and the feature's own block (``[ρ I, ∂m/∂θ, ∂m/∂φ, a − p_C_in_W_m]``
    for inverse depth, ``I`` for XYZ).

    Args:
        H: (2N, dim) zeros, written here.
        front: indices of the features in front.
        h_C, h_W: (N, 3) rays in C and in W; dm: (N, 2, 3) ``∂m/∂(θ, φ)`` (:func:`_rays_in_world`).
        values, starts, idp: the features' parameters (:func:`_rays_in_world`); offsets: (N,) their
            first index in the error state.
        p_C_in_W_m: (3,) the camera centre ``p_C_in_W_m`` [m]; R_WC: (3, 3) the camera's rotation;
            lever_W: (3,) ``R_WB p_C_in_B_m``, the camera centre from the body origin in W [m].
        fx, fy, k1, k2, p1, p2: the camera's focal lengths [px] and distortion.
    """
    J_xy_h = np.zeros((2, 3))
    for i in front:
        z = h_C[i, 2]
        x, y = h_C[i, 0] / z, h_C[i, 1] / z
        J_xy_h[0, 0] = J_xy_h[1, 1] = 1.0 / z
        J_xy_h[0, 2], J_xy_h[1, 2] = -x / z, -y / z
        J = projection_jacobian_at(x, y, fx, fy, k1, k2, p1, p2) @ J_xy_h @ R_WC.T  # ∂uv/∂h_W (2, 3)
        v = values[starts[i] : starts[i] + (6 if idp[i] else 3)]
        rho = v[5] if idp[i] else 1.0
        # h_W + ρ lever_W: the ray from the body origin (the attitude turns the camera round it)
        g0, g1, g2 = h_W[i, 0] + rho * lever_W[0], h_W[i, 1] + rho * lever_W[1], h_W[i, 2] + rho * lever_W[2]
        o = offsets[i]
        for r in range(2):
            row = 2 * i + r
            Jr = J[r]
            for a in range(3):
                H[row, _P0 + a] = -Jr[a] * rho
            # δθ: J [g]×, [g]× = [[0, −g2, g1], [g2, 0, −g0], [−g1, g0, 0]]
            H[row, _TH0 + 0] = Jr[1] * g2 - Jr[2] * g1
            H[row, _TH0 + 1] = -Jr[0] * g2 + Jr[2] * g0
            H[row, _TH0 + 2] = Jr[0] * g1 - Jr[1] * g0
            if idp[i]:
                for a in range(3):
                    H[row, o + a] = rho * Jr[a]
                H[row, o + 3] = Jr[0] * dm[i, 0, 0] + Jr[1] * dm[i, 0, 1] + Jr[2] * dm[i, 0, 2]
                H[row, o + 4] = Jr[0] * dm[i, 1, 0] + Jr[1] * dm[i, 1, 1] + Jr[2] * dm[i, 1, 2]
                H[row, o + 5] = Jr[0] * (v[0] - p_C_in_W_m[0]) + Jr[1] * (v[1] - p_C_in_W_m[1]) + Jr[2] * (v[2] - p_C_in_W_m[2])
            else:
                for a in range(3):
                    H[row, o + a] = Jr[a]


def in_image(uv: np.ndarray, camera: CameraConfig, margin_px: float) -> np.ndarray:
    """(N,) pixels at least ``margin_px`` inside the image."""
    return (
        (uv[:, 0] >= margin_px) & (uv[:, 0] <= camera.width_px - 1 - margin_px)
        & (uv[:, 1] >= margin_px) & (uv[:, 1] <= camera.height_px - 1 - margin_px)
    )


def innovation_covariances(H: np.ndarray, PHt: np.ndarray, pixel_var: float) -> np.ndarray:
    """Per-feature 2×2 blocks ``S_i = H_i P H_iᵀ + σ² I`` (N, 2, 2) from ``H`` (2N, n) and ``P Hᵀ``."""
    n = H.shape[0] // 2
    S = H.reshape(n, 2, -1) @ PHt.T.reshape(n, 2, -1).transpose(0, 2, 1)  # batched matmul: ~7× einsum's speed
    S[:, 0, 0] += pixel_var
    S[:, 1, 1] += pixel_var
    return S


def search_boxes(uv_pred: np.ndarray, S: np.ndarray, image_shape: tuple[int, int], config: EkfConfig) -> np.ndarray:
    """The active search's boxes of candidate centres: the innovation ellipses' bounding boxes.

    The ellipse ``dᵀ S⁻¹ d ≤ χ²`` spans ``±√(χ² S_uu)`` in u and ``±√(χ² S_vv)`` in v round the
    predicted pixel; each half-width is at least 1 px and at most ``max_search_half_px``, and
    the box is cut to the centres whose template stays in the image.

    Args:
        uv_pred: (N, 2) predicted pixels.
        S: (N, 2, 2) innovation covariances [px²].
        image_shape: ``(height, width)`` [px].

    Returns:
        (N, 4) int ``[u0, u1, v0, v1]``, inclusive; empty where ``u1 < u0`` or ``v1 < v0``.
    """
    h_img, w_img = image_shape
    cap = config.max_search_half_px
    half = np.clip(np.sqrt(config.chi2_gate * np.maximum(S[:, [0, 1], [0, 1]], 0.0)), 1.0, cap)  # (N, 2)
    lo = np.maximum(np.floor(uv_pred - half), PATCH_HALF_PX)
    hi = np.minimum(np.ceil(uv_pred + half), np.array([w_img, h_img]) - 1 - PATCH_HALF_PX)
    return np.column_stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]]).astype(int)


def search_patches(grey: np.ndarray, templates: list[np.ndarray | None], uv_pred: np.ndarray, S: np.ndarray,
                   config: EkfConfig) -> np.ndarray:
    """Active search (paper §5): each template's best NCC match inside its innovation ellipse.

    Every candidate centre of the ellipse ``dᵀ S⁻¹ d ≤ χ²`` round the predicted pixel (its box:
    :func:`search_boxes`) is scored by normalised cross-correlation (``cv2.TM_CCOEFF_NORMED``),
    and the peak is refined to sub-pixel by a parabola through its neighbours in u and in v
    (:func:`_subpixel`). The box's best is taken when it lies in the ellipse (nearly always);
    otherwise the box is masked to the ellipse first (:func:`_best_in_ellipse`).

    Args:
        templates: N templates (odd size, ``2 PATCH_HALF_PX + 1``), None: not searched.
        uv_pred: (N, 2) predicted pixels.
        S: (N, 2, 2) innovation covariances [px²].

    Returns:
        (N, 2) matched pixels; NaN where there is no template, the ellipse has left the image, or
        the best score is below ``ncc_threshold``.
    """
    matches = np.full((len(templates), 2), np.nan)
    boxes = search_boxes(uv_pred, S, grey.shape, config).tolist()
    # Python floats: per feature, numpy's indexing and scalar conversions cost more than the tests.
    S_list, uv_list = S.reshape(-1, 4).tolist(), uv_pred.tolist()
    threshold, gate, half = config.ncc_threshold, config.chi2_gate, PATCH_HALF_PX
    for k, (template, (u0, u1, v0, v1)) in enumerate(zip(templates, boxes, strict=True)):
        if template is None or u1 < u0 or v1 < v0:
            continue
        score = cv2.matchTemplate(grey[v0 - half : v1 + half + 1, u0 - half : u1 + half + 1], template,
                                  cv2.TM_CCOEFF_NORMED)
        _, best, _, (j, i) = cv2.minMaxLoc(score)
        if math.isfinite(best) and best < threshold:
            continue  # nothing in the box reaches the threshold, so nothing in the ellipse
        s_uu, s_uv, _, s_vv = S_list[k]
        u_pred, v_pred = uv_list[k]
        if not _match_in_ellipse(score, j, i, best, u0, v0, u_pred, v_pred, s_uu, s_uv, s_vv, gate, True, matches, k):
            best, (j, i) = _best_in_ellipse(score, (u0, v0), (u_pred, v_pred), (s_uu, s_uv, s_vv), config)
            if best >= threshold:
                _match_in_ellipse(score, j, i, best, u0, v0, u_pred, v_pred, s_uu, s_uv, s_vv, gate, False, matches, k)
    return matches


@njit(cache=True)
def _match_in_ellipse(score: np.ndarray, j: int, i: int, best: float, u0: int, v0: int, u_pred: float, v_pred: float,
                      s_uu: float, s_uv: float, s_vv: float, gate: float, test_ellipse: bool, matches: np.ndarray,
                      k: int) -> bool:
    """Write ``matches[k]``, the sub-pixel peak at ``score[i, j]`` (pixel ``(u0 + j, v0 + i)``), if
    it lies in the ellipse ``dᵀ S⁻¹ d ≤ gate`` round ``(u_pred, v_pred)`` (or ``test_ellipse`` is
    False: the peak of a masked score); False (nothing written) when it does not, or the peak is
    not finite. Compiled (numba): the per-match arithmetic, in Python floats' double precision.
    """
    if test_ellipse:
        det = s_uu * s_vv - s_uv * s_uv
        du, dv = u0 + j - u_pred, v0 + i - v_pred
        if not (math.isfinite(best) and (s_vv * du * du - 2.0 * s_uv * du * dv + s_uu * dv * dv) / det <= gate):
            return False
    rows, cols = score.shape
    # np.float64, not float(): numba's float() of a float32 stays float32, and so would the parabola.
    sub_u = _subpixel(np.float64(score[i, j - 1]), best, np.float64(score[i, j + 1])) if 0 < j < cols - 1 else 0.0
    sub_v = _subpixel(np.float64(score[i - 1, j]), best, np.float64(score[i + 1, j])) if 0 < i < rows - 1 else 0.0
    matches[k, 0] = u0 + j + sub_u
    matches[k, 1] = v0 + i + sub_v
    return True


def _best_in_ellipse(score: np.ndarray, corner: tuple[int, int], uv_pred: tuple[float, float],
                     S: tuple[float, float, float], config: EkfConfig) -> tuple[float, tuple[int, int]]:
    """The best score (and its ``(column, row)``) of the centres inside the ellipse ``dᵀ S⁻¹ d ≤ χ²``.

    ``score`` (rows: v, columns: u) is masked in place with ``dᵀ S⁻¹ d`` written as separable
    terms plus the cross term; a centre outside, or with no defined correlation (NaN), scores −1.
    An ellipse smaller than a pixel keeps its nearest centre.

    Args:
        corner: ``(u0, v0)``, the pixel of ``score[0, 0]``.
        uv_pred: the predicted pixel (the ellipse's centre).
        S: ``(S_uu, S_uv, S_vv)`` [px²].
    """
    (u0, v0), (u_pred, v_pred), (s_uu, s_uv, s_vv) = corner, uv_pred, S
    det = s_uu * s_vv - s_uv * s_uv
    du = np.arange(u0, u0 + score.shape[1]) - u_pred
    dv = np.arange(v0, v0 + score.shape[0]) - v_pred
    m2 = (s_vv / det * du * du)[None, :] + (s_uu / det * dv * dv)[:, None] - np.outer(2.0 * s_uv / det * dv, du)
    outside = ~(m2 <= config.chi2_gate)
    if outside.all():
        outside.flat[int(np.argmin(m2))] = False  # the ellipse is under a pixel
    outside |= np.isnan(score)  # no defined correlation
    score[outside] = -1.0
    _, best, _, loc = cv2.minMaxLoc(score)
    return best, loc


@njit(cache=True)
def _subpixel(before: float, peak: float, after: float) -> float:
    """Offset of the vertex of the parabola through ``(−1, before), (0, peak), (1, after)`` (0 when a
    neighbour was masked out of the ellipse, or when the three are not a peak), clamped to ±½
    (``min(0.5, max(−0.5, x))`` spelled out, with Python's result for NaN: −½)."""
    if before < -0.5 or after < -0.5:
        return 0.0
    denom = before - 2.0 * peak + after
    if denom >= -1e-9:
        return 0.0
    x = 0.5 * (before - after) / denom
    x = x if x > -0.5 else -0.5
    return x if x < 0.5 else 0.5


def one_point_ransac(innovation: np.ndarray, H: np.ndarray, PHt: np.ndarray, S: np.ndarray,
                     config: EkfConfig, rng: np.random.Generator) -> np.ndarray:
    """1-point RANSAC (Civera, Grasa, Davison & Montiel 2010): the low-innovation inliers.

    Each hypothesis is the EKF update with one match ``i`` alone,
    ``δx_i = P H_iᵀ S_i⁻¹ ν_i``; every other match is predicted with it linearly,
    ``ν_j − H_j δx_i``, and is an inlier when that residual is within ``ransac_threshold_px``.
    The prior makes one point enough to fix the few degrees of freedom it does not already know.
    Hypotheses: up to ``ransac_hypotheses`` distinct matches drawn at random, all evaluated at once.

    Args:
        innovation: (M, 2) measured minus predicted pixels.
        H: (2M, n) Jacobian rows of the matches.
        PHt: (n, 2M) ``P Hᵀ``.
        S: (M, 2, 2) innovation covariances.

    Returns:
        (M,) bool mask of the best hypothesis's inliers (all True when M < 2).
    """
    m = len(innovation)
    if m < 2:
        return np.ones(m, dtype=bool)
    picks = rng.choice(m, size=min(m, config.ransac_hypotheses), replace=False)
    gains = np.linalg.solve(S[picks], innovation[picks][:, :, None])[:, :, 0]  # (k, 2): S_i⁻¹ ν_i
    PHb = PHt.reshape(PHt.shape[0], m, 2)
    dx = np.einsum("nka,ka->nk", PHb[:, picks, :], gains)  # (n, k)
    residual = innovation.reshape(-1, 1) - sparse_rows_dot(H, dx)  # (2M, k)
    err = np.hypot(residual[0::2], residual[1::2])  # (M, k)
    inliers = err < config.ransac_threshold_px
    best = int(np.argmax(inliers.sum(axis=0)))
    return inliers[:, best]


def measurement_fn(indices: np.ndarray, camera: CameraConfig):
    """``(state, jacobian) → (h, H)`` for the features at ``indices`` of ``state.features``, for
    :func:`~gcs.slam.state.ekf_update` (``H`` empty without ``jacobian``)."""

    def measure(state: State, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray]:
        prediction = predict(state, [state.features[i] for i in indices], camera, jacobian)
        return prediction.uv.reshape(-1), prediction.H

    return measure
