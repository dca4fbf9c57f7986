"""Optical-flow balancing's cue (paper §3.2, Fig. 2): how much more the left side flows than the right.

Per frame: grey image; Shi–Tomasi corners in the left and right hemifields (up to
``max_features_per_side`` each, re-detected where tracks were lost); pyramidal Lucas–Kanade from the
previous frame; the paper's balance ``Ω = (Σ‖OF_L‖ − Σ‖OF_R‖) / (Σ‖OF_L‖ + Σ‖OF_R‖)`` (eq. 4).
This module measures; what the drone does about it (the yaw law's gain, smoothing and
saturation) is the autopilot's (:mod:`gcs.nav.balance`).

Beyond the paper, each switchable in :class:`gcs.config.FlowConfig`:

- the balance of the hemifields' *lateral nearness* (:func:`lateral_nearness`) rather than of
  their raw flow sums, so that where the texture happens to be (near the centre, where flow is
  small, or at the edges; many tracks or few) does not decide the turn, the walls' distances do;
  ``balance_cue = "flow"`` gives the paper's law;
- forward–backward check: a track is kept only if tracking it back lands where it started;
- de-rotation: the rotation between the frames, integrated from the gyro, predicts each feature's
  rotational flow through the camera model, and that is subtracted (rotational flow does not
  depend on distance, so it says nothing about which side is closer);
- a confidence from the feature counts and the flow magnitude, so that a blank view or a still
  drone is not mistaken for a balanced corridor;
- the divergence of the flow in the central region, a time-to-collision cue.

The pure functions do the math; :class:`FlowBalancer` holds the previous frame, the tracks and the
expansion filter. No I/O here.
"""

from __future__ import annotations

import logging
import math
import statistics
from collections.abc import Sequence

import cv2
import numpy as np

from gcs.config import CameraConfig, FlowConfig
from gcs.errors import ConfigError, VisionError
from gcs.geometry import camera_mount, project, quat_multiply, quat_to_rotation, undistort_normalized
from gcs.messages import FlowResult, ImuSample

log = logging.getLogger(__name__)

_EMPTY = np.zeros((0, 2), dtype=np.float32)
# Fixed-point steps of undistort_normalized: each shrinks the error by ~|2·k1·r²| (≈ 0.07 for the
# AR.Drone's k1 = −0.03), so 5 leave well under 0.01 px, for less than the default 8's cost.
_UNDISTORT_ITERATIONS = 5


def to_grey(image: np.ndarray) -> np.ndarray:
    """The grey image of a BGR or grey frame.

    Args:
        image: (H, W, 3) BGR or (H, W) grey, uint8.

    Returns:
        (H, W) uint8, C-contiguous.

    Raises:
        VisionError: when ``image`` is not a uint8 image of one of those shapes.
    """
    if not isinstance(image, np.ndarray):
        raise VisionError(f"expected a numpy image, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise VisionError(f"expected a uint8 image, got dtype {image.dtype}")
    if image.size == 0:
        raise VisionError(f"expected a non-empty image, got shape {image.shape}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2GRAY)
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    raise VisionError(f"expected an (H, W, 3) BGR or (H, W) grey image, got shape {image.shape}")


def balance(left: float, right: float, floor: float = 0.0) -> float:
    """The paper's eq. (4), ``(L − R) / (L + R)``, regularised: ``(L − R) / (L + R + floor)``.

    ``L`` and ``R`` are the hemifields' flow magnitudes (sums as in the paper, or means). With
    ``floor = 0`` it is the paper's law exactly; a floor at the tracker's noise level keeps flows
    that are nothing but noise (a hovering or purely rotating drone, after de-rotation) from
    commanding full turns, because the ratio of two noise levels can be anything.

    Returns:
        In [-1, 1]; > 0 means more flow on the left (the left side is closer); 0 when nothing flows.
    """
    total = left + right + max(floor, 0.0)
    if not total > 1e-9:
        return 0.0
    return float((left - right) / total)


def lateral_nearness(points_px: np.ndarray, flow_px: np.ndarray, camera: CameraConfig,
                     min_lateral_norm: float) -> np.ndarray:
    """Each feature's lateral nearness ``fx·|Δx| / x̄²`` [px], from its horizontal flow.

    For a camera translating along its axis by ``v·Δt``, a point at lateral offset ``X`` and depth
    ``Z`` is seen at ``x = X / Z`` and moves by ``Δx = x² · v·Δt / X``: ``|Δx| / x² = v·Δt / |X|``,
    the inverse of its lateral distance whatever its depth. On a wall, that is the wall's
    distance; on the floor, the point's sideways offset. Multiplied by ``fx`` it reads in pixels
    (the flow the point would have at 45°).

    Args:
        points_px: (N, 2) positions in the newer frame.
        flow_px: (N, 2) their flow (rotation removed).
        camera: the intrinsics.
        min_lateral_norm: features with ``|x̄|`` below this (near the centre column, where the
            division amplifies noise) get ``nan``.

    Returns:
        (N,) nearness [px]; ``nan`` for the features skipped.
    """
    if len(points_px) == 0:
        return np.zeros(0)
    # Both frames' positions in one call: its cost is mostly per call, not per point.
    x1, x0 = np.split(undistort_normalized(np.concatenate([points_px, points_px - flow_px]), camera,
                                           _UNDISTORT_ITERATIONS)[:, 0], 2)
    x_mean = 0.5 * (x0 + x1)
    ok = np.abs(x_mean) >= max(min_lateral_norm, 1e-6)
    near = np.full(len(points_px), np.nan)
    near[ok] = camera.fx_px * np.abs(x1 - x0)[ok] / x_mean[ok] ** 2
    return near


def integrate_gyro(samples: Sequence[ImuSample], t0_s: float, t1_s: float,
                   max_angle_rad: float = math.inf) -> np.ndarray | None:
    """The body rotation ``R_B0B1`` from time ``t0_s`` to ``t1_s``, integrated from gyro samples.

    Each sample's rate is held from its time to the next sample's (the first is extended back to
    ``t0_s``, the last forward to ``t1_s``), and the small rotations are composed in time order:
    ``q_B0B1 = exp(ω₀ Δt₀) ⊗ exp(ω₁ Δt₁) ⊗ …``. Exact for a constant rate.

    Args:
        samples: the IMU samples between the two frames (body FLU rates); samples with a
            non-finite time or rate are skipped.
        t0_s, t1_s: the two frame times [s].
        max_angle_rad: the largest plausible rotation between two frames (the sum of
            ``|ω|·Δt``, so that a wild rate cannot wrap round to a small rotation).

    Returns:
        (3, 3) rotation taking vectors in B1 to B0, or ``None`` when no usable sample is there,
        the interval is empty or the rotation exceeds ``max_angle_rad``.
    """
    if not (math.isfinite(t0_s) and math.isfinite(t1_s)) or t1_s <= t0_s:
        return None
    # The checks in one array pass, not numpy calls per sample: at 200 Hz a frame brings several.
    shaped = [sample for sample in samples if np.shape(sample.gyro_rad_s) == (3,)]
    times = np.array([sample.t_s for sample in shaped], dtype=float)
    rates = np.array([sample.gyro_rad_s for sample in shaped], dtype=float).reshape(-1, 3)
    usable = np.isfinite(times) & np.isfinite(rates).all(axis=1)
    if not usable.any():
        return None
    order = np.argsort(times[usable], kind="stable")  # stable: samples of equal time keep their order
    times, rates = np.clip(times[usable][order], t0_s, t1_s), rates[usable][order]
    bounds = np.concatenate([[t0_s], times[1:], [t1_s]])
    steps = rates * np.diff(bounds)[:, None]  # (N, 3) rotation vectors
    angles = np.linalg.norm(steps, axis=1)
    if angles.sum() > max_angle_rad:
        return None
    # exp of each step as a quaternion, vectorised; then composed in time order
    half = 0.5 * angles
    scale = np.where(angles > 1e-12, np.sin(half) / np.maximum(angles, 1e-300), 0.5)
    quats = np.column_stack([np.cos(half), steps * scale[:, None]])
    q = quats[0]
    for r in quats[1:]:
        q = quat_multiply(q, r)
    return quat_to_rotation(q / np.linalg.norm(q))


def rotate_pixels(points_px: np.ndarray, R_B0B1: np.ndarray, camera: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Where a pure rotation of the body moves the image of distant points.

    A point seen along bearing ``f₀`` in C0 is seen along ``f₁ = R_C0C1ᵀ f₀`` in C1, with
    ``R_C0C1 = R_BCᵀ R_B0B1 R_BC`` (``R_BC``: the camera's mount); its rotational flow is
    ``project(f₁) − p₀`` whatever its distance. (A camera off the body origin is also moved a
    little by the rotation, which distant points do not show.)

    Args:
        points_px: (N, 2) pixel positions in the older frame.
        R_B0B1: (3, 3) body rotation between the frames (:func:`integrate_gyro`).
        camera: the intrinsics and distortion of the frames.

    Returns:
        ``(predicted_px, ok)``: (N, 2) float32 positions in the newer frame, and (N,) bool, False
        where the rotated bearing falls behind the camera.
    """
    if len(points_px) == 0:
        return _EMPTY, np.zeros(0, dtype=bool)
    R_BC = camera_mount(camera)[0]
    R_C0C1 = R_BC.T @ R_B0B1 @ R_BC
    xy = undistort_normalized(points_px, camera, _UNDISTORT_ITERATIONS)
    f0 = np.column_stack([xy, np.ones(len(xy))])
    f1 = f0 @ R_C0C1  # rows: (R_C0C1ᵀ f₀)ᵀ
    ok = f1[:, 2] > 1e-3
    if ok.all():  # the usual case, without the copies of the masked one
        return project(f1, camera).astype(np.float32), ok
    predicted = np.zeros((len(f1), 2))
    if np.any(ok):
        predicted[ok] = project(f1[ok], camera)
    return predicted.astype(np.float32), ok


def expansion_rate(points_px: np.ndarray, flow_px: np.ndarray, centre_px: tuple[float, float], dt_s: float) -> float:
    """Divergence of the flow, as ``1 / time to collision`` [1/s].

    The flow is fitted as an affine field ``f = t + A (p − c)`` by least squares. Approaching a
    fronto-parallel surface at distance Z with speed v, a feature at ``p₀`` in the older frame
    moves by ``(p₀ − c)·v·Δt / Z₁``, so ``trace(A) / (2 Δt) = v / Z₁ = 1 / TTC`` at the newer frame.

    Args:
        points_px: (N, 2) feature positions in the older frame; N ≥ 3 and not collinear.
        flow_px: (N, 2) their flow to the newer frame (rotation removed).
        centre_px: the focus of expansion assumed, the image centre for forward flight.
        dt_s: time between the frames [s], > 0.

    Returns:
        The expansion rate [1/s]; > 0 when approaching, ``nan`` when the fit is degenerate.
    """
    if len(points_px) < 3 or not dt_s > 0:
        return float("nan")
    d = np.asarray(points_px, dtype=float) - np.asarray(centre_px, dtype=float)
    X = np.column_stack([np.ones(len(d)), d])
    coef, _, rank, _ = np.linalg.lstsq(X, np.asarray(flow_px, dtype=float), rcond=None)
    if rank < 3:
        return float("nan")
    return float((coef[1, 0] + coef[2, 1]) / (2.0 * dt_s))


def confidence(n_left: int, n_right: int, mean_flow_px: float, config: FlowConfig) -> float:
    """How much the balance can be trusted, in [0, 1].

    The product of a count factor (the poorer hemifield's tracks against
    ``min_features_per_side``: the balance needs both sides) and a motion factor (the mean flow
    above the tracker's noise ``flow_noise_px``, against ``min_flow_px``: when nothing moves, equal
    sums mean nothing).
    """
    count = min(1.0, min(n_left, n_right) / max(config.min_features_per_side, 1))
    above_noise = mean_flow_px - config.flow_noise_px
    motion = min(1.0, above_noise / config.min_flow_px) if config.min_flow_px > 0 else float(above_noise > 0)
    return float(max(0.0, count * motion))


class FlowBalancer:
    """The flow-balancing cue: one call per frame, holding the previous frame, the tracks and the
    expansion filter.

    Args:
        camera: intrinsics of the frames (for de-rotation); frames of another size are tracked
            without de-rotation, split at their own centre.
        config: the options.
    """

    def __init__(self, camera: CameraConfig | None = None, config: FlowConfig | None = None):
        self.camera = camera or CameraConfig()
        self.config = config or FlowConfig()
        c = self.config
        if c.balance_cue not in ("flow", "nearness"):
            raise ConfigError(f"flow.balance_cue: expected 'flow' or 'nearness', got {c.balance_cue!r}")
        self._window = (c.lk_window_px, c.lk_window_px)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, c.lk_iterations, 0.03)
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame, the tracks and the expansion filter."""
        self._prev_grey: np.ndarray | None = None
        self._prev_t_s = float("nan")
        self._points = _EMPTY
        self._frames_since_detection = [self.config.reseed_interval_frames] * 2  # per hemifield
        self._expansion_per_s = 0.0

    @property
    def points(self) -> np.ndarray:
        """(N, 2) float32 pixel positions of the features that the next frame will be tracked from."""
        return self._points.copy()

    @property
    def lk_params(self) -> dict:
        """The Lucas–Kanade parameters of the forward pass (window, levels, stop criteria)."""
        return {"winSize": self._window, "maxLevel": self.config.lk_levels, "criteria": self._criteria}

    def step(self, image: np.ndarray, t_s: float, imu: Sequence[ImuSample] = ()) -> FlowResult:
        """Track the features into ``image`` and compute the balance.

        Args:
            image: (H, W, 3) BGR or (H, W) grey uint8 frame.
            t_s: its time [s].
            imu: the IMU samples since the previous frame (for de-rotation).

        Returns:
            The flow result; on the first frame, after a size change or on a frame too small to
            track, it has no flow and confidence 0.

        Raises:
            VisionError: ``image`` is not a uint8 image, or OpenCV rejected it.
        """
        grey = to_grey(image)
        try:
            return self._step(grey, float(t_s), imu)
        except cv2.error as exc:
            self.reset()
            raise VisionError(f"optical flow failed on a {grey.shape} frame: {exc}") from exc

    # ----------------------------------------------------------------------------------------

    def _step(self, grey: np.ndarray, t_s: float, imu: Sequence[ImuSample]) -> FlowResult:
        c = self.config
        height, width = grey.shape
        if min(height, width) < c.min_frame_px:
            self.reset()
            return self._still(t_s)
        prev = self._prev_grey
        if prev is None or prev.shape != grey.shape:
            self.reset()
            self._prev_grey, self._prev_t_s = grey, t_s
            self._points = self._reseed(grey, _EMPTY)
            return self._still(t_s)

        matched = (width, height) == (self.camera.width_px, self.camera.height_px)
        split_x = self.camera.cx_px if matched else width / 2.0
        p0, p1 = self._track(prev, grey, self._points)
        flow = p1 - p0
        derotated = False
        dt_s = t_s - self._prev_t_s
        if c.derotate and matched and len(p0):
            R_B0B1 = integrate_gyro(imu, self._prev_t_s, t_s, c.max_rotation_rad)
            if R_B0B1 is not None:
                predicted, ok = rotate_pixels(p0, R_B0B1, self.camera)
                p0, p1, flow = p0[ok], p1[ok], (p1 - predicted)[ok]
                derotated = True
            else:
                log.debug("no usable gyro samples between %.3f and %.3f s: flow not de-rotated", self._prev_t_s, t_s)

        left = p1[:, 0] < split_x
        magnitude = np.linalg.norm(flow, axis=1)
        sum_left, sum_right = float(magnitude[left].sum()), float(magnitude[~left].sum())
        n_left, n_right = int(left.sum()), int((~left).sum())
        if c.balance_cue == "nearness" and matched:
            near = lateral_nearness(p1, flow, self.camera, c.min_lateral_norm)
            finite = np.isfinite(near)
            # statistics.median of a list: np.median's value ((a + b) / 2 of the middle two) for a
            # fifth of its cost on a few hundred features.
            near_left, near_right = near[left & finite].tolist(), near[~left & finite].tolist()
            omega = balance(statistics.median(near_left) if near_left else 0.0,
                            statistics.median(near_right) if near_right else 0.0, 2.0 * c.nearness_floor_px)
        else:
            omega = balance(sum_left, sum_right, (n_left + n_right) * c.flow_noise_px)
        mean_flow = (sum_left + sum_right) / max(n_left + n_right, 1)
        conf = confidence(n_left, n_right, mean_flow, c)
        if c.derotate and not derotated:
            conf *= 0.5  # rotation may be inside the balance
        self._update_expansion(p0, flow, (split_x, height / 2.0), dt_s, (width, height))

        self._prev_grey, self._prev_t_s = grey, t_s
        self._points = self._reseed(grey, p1)
        ttc = 1.0 / self._expansion_per_s if self._expansion_per_s > 1e-3 else float("inf")
        return FlowResult(
            t_s=t_s,
            points_left=p1[left],
            flow_left=flow[left].astype(np.float32),
            points_right=p1[~left],
            flow_right=flow[~left].astype(np.float32),
            sum_left=sum_left,
            sum_right=sum_right,
            omega=omega,
            confidence=conf,
            expansion_rate_per_s=self._expansion_per_s,
            ttc_s=ttc,
            derotated=derotated,
        )

    def _still(self, t_s: float) -> FlowResult:
        """A result without flow: nothing to balance."""
        return FlowResult(t_s, _EMPTY, _EMPTY, _EMPTY, _EMPTY, 0.0, 0.0, 0.0, 0.0)

    def _track(self, prev: np.ndarray, grey: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pyramidal LK of ``points`` from ``prev`` into ``grey``; the (old, new) positions kept."""
        if len(points) == 0:
            return _EMPTY, _EMPTY
        height, width = grey.shape
        p0 = points.reshape(-1, 1, 2)
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, grey, p0, None, **self.lk_params)
        good = status.ravel() == 1
        if self.config.fb_check:
            # Track back from the new position, starting at the old one: a true match converges
            # there at once, a wrong one drifts off or fails, so the backward pass needs neither
            # the forward pass's pyramid depth nor its window (a fifth of its cost, same verdicts
            # on the bench sequence as a full independent backward track to within 0.5 %).
            fb_window = (self.config.fb_window_px, self.config.fb_window_px)
            back, status_back, _ = cv2.calcOpticalFlowPyrLK(
                grey, prev, p1, p0.copy(), winSize=fb_window, maxLevel=self.config.fb_levels,
                criteria=self._criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            )
            error = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
            good &= (status_back.ravel() == 1) & (error < self.config.fb_max_error_px)
        p0, p1 = p0.reshape(-1, 2), p1.reshape(-1, 2)
        inside = (p1[:, 0] >= 0) & (p1[:, 0] <= width - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= height - 1)
        good &= inside & np.all(np.isfinite(p1), axis=1)
        return p0[good], p1[good]

    def _reseed(self, grey: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Cap each hemifield at its maximum and re-detect corners in those that lost tracks."""
        c = self.config
        height, width = grey.shape
        split = int(round(self.camera.cx_px)) if (width, height) == (self.camera.width_px, self.camera.height_px) else width // 2
        kept = []
        for index, (x0, x1) in enumerate(((0, split), (split, width))):
            side = points[(points[:, 0] >= x0) & (points[:, 0] < x1)][: c.max_features_per_side]
            need = c.max_features_per_side - len(side)
            due = self._frames_since_detection[index] >= c.reseed_interval_frames
            if due and need > (1.0 - c.reseed_below_fraction) * c.max_features_per_side and x1 - x0 >= c.lk_window_px:
                side = np.concatenate([side, self._detect(grey[:, x0:x1], side - (x0, 0), need) + (x0, 0)])
                self._frames_since_detection[index] = 0
            else:
                self._frames_since_detection[index] += 1
            kept.append(side)
        return np.concatenate(kept).astype(np.float32)

    def _detect(self, grey: np.ndarray, existing: np.ndarray, count: int) -> np.ndarray:
        """Up to ``count`` Shi–Tomasi corners in ``grey`` away from the ``existing`` (N, 2) points."""
        c = self.config
        mask = np.full(grey.shape, 255, dtype=np.uint8)
        if len(existing):
            ij = np.round(existing).astype(int)
            ij[:, 0] = np.clip(ij[:, 0], 0, grey.shape[1] - 1)
            ij[:, 1] = np.clip(ij[:, 1], 0, grey.shape[0] - 1)
            mask[ij[:, 1], ij[:, 0]] = 0
            size = 2 * c.corner_min_distance_px + 1
            mask = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_RECT, (size, size)))
        corners = cv2.goodFeaturesToTrack(
            grey, maxCorners=count, qualityLevel=c.corner_quality, minDistance=c.corner_min_distance_px,
            mask=mask, blockSize=c.corner_block_size_px,
        )
        return _EMPTY if corners is None else corners.reshape(-1, 2).astype(np.float32)

    def _update_expansion(self, p0: np.ndarray, flow: np.ndarray, centre: tuple[float, float], dt_s: float,
                          size: tuple[int, int]) -> None:
        c = self.config
        if not c.expansion:
            return
        half_w, half_h = c.central_fraction * size[0] / 2.0, c.central_fraction * size[1] / 2.0
        central = (np.abs(p0[:, 0] - centre[0]) < half_w) & (np.abs(p0[:, 1] - centre[1]) < half_h)
        rate = float("nan")
        if central.sum() >= c.min_central_features:
            rate = expansion_rate(p0[central], flow[central], centre, dt_s)
        if math.isfinite(rate):
            self._expansion_per_s += c.expansion_alpha * (rate - self._expansion_per_s)
