"""The visual laser range finder (paper §3.1, Fig. 1, eq. 1–3, Table 1).

A green laser beside the camera, parallel to the optical axis and ``h`` below it, puts a dot ``δy``
pixels below the focal centre; the ray to the dot makes the angle ``θ = m·δy + b`` with the optical
axis and the range is ``D = h / tan θ``. The dot is a small, round peak of added green light,
``2G − max(R, B)``, standing out of its surroundings (a ring round it): not of raw green, so that
white or grey surfaces (high G, but as high R and B) do not look like the dot, and not above an
absolute level, which the video's compression takes a small dot under (:func:`find_dot`). Time to
collision comes from an α-β filter on the range.

The pure functions do the math; :class:`RangeFinder` holds the range filter. No I/O here.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from gcs.config import CameraConfig, LaserConfig, LaserFinderConfig
from gcs.errors import VisionError
from gcs.messages import LaserReading

log = logging.getLogger(__name__)


def _check_bgr(image: np.ndarray) -> None:
    if (not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3
            or image.size == 0):
        shape = getattr(image, "shape", None)
        dtype = getattr(image, "dtype", type(image).__name__)
        raise VisionError(f"expected a non-empty (H, W, 3) uint8 BGR image, got shape {shape} dtype {dtype}")


def green_dominance(image: np.ndarray) -> np.ndarray:
    """``max(G − max(R, B), 0)`` per pixel.

    Args:
        image: (H, W, 3) uint8 BGR.

    Returns:
        (H, W) uint8.

    Raises:
        VisionError: when ``image`` is not an (H, W, 3) uint8 array.
    """
    _check_bgr(image)
    blue, green, red = cv2.split(np.ascontiguousarray(image))
    return cv2.subtract(green, cv2.max(blue, red))  # saturates at 0


def search_window(camera: CameraConfig, laser: LaserConfig, config: LaserFinderConfig,
                  width: int, height: int) -> tuple[int, int, int, int]:
    """Where in a ``width`` × ``height`` frame the dot can be: ``(x0, x1, y0, y1)``, half-open.

    The laser ray is parallel to the optical axis and offset along the image's vertical, so its
    dot runs down the column through the focal centre, from ``δy(max_range_m)`` (far) to
    ``δy(min_range_m)`` (near) below the centre, by the calibration inverted:
    ``δy = (atan(h / D) − b) / m``. The band is ``search_half_width_px`` either side (the dot
    moves only up and down that column, whatever the drone does; a few pixels allow for the
    principal point's and the laser's alignment errors) and 3 px above and below; 0 searches the
    whole frame. Frames of another size than the camera's,
    and calibrations that cannot be inverted (m ≤ 0), are searched whole.
    """
    if (config.search_half_width_px <= 0 or (width, height) != (camera.width_px, camera.height_px)
            or not laser.m_rad_per_px > 0 or not 0 < config.min_range_m < laser.max_range_m):
        return 0, width, 0, height
    half = config.search_half_width_px
    far, near = (
        (math.atan(laser.baseline_m / d) - laser.b_rad) / laser.m_rad_per_px
        for d in (laser.max_range_m, config.min_range_m)
    )
    lo, hi = sorted((far, near))
    x0 = int(np.clip(round(camera.cx_px) - half, 0, width))
    x1 = int(np.clip(round(camera.cx_px) + half + 1, 0, width))
    y0 = int(np.clip(math.floor(camera.cy_px + lo) - 3, 0, height))
    y1 = int(np.clip(math.ceil(camera.cy_px + hi) + 3 + 1, 0, height))
    return x0, x1, y0, y1


def dot_response(image: np.ndarray) -> np.ndarray:
    """``2G − max(R, B)`` per pixel, 3 × 3 box-averaged: green light added to a surface.

    A laser dot raises the green channel (brightness, which H.264 keeps at full resolution in
    luma) and the green dominance ``G − max(R, B)`` (colour, which H.264 halves in resolution and
    quantises coarsely); the sum weighs both, so that a dot the video has dimmed or desaturated
    still stands out, on a white wall (dominance) as on a dark or green one (brightness). The box
    average takes out single-pixel noise and compression ringing.

    Args:
        image: (H, W, 3) uint8 BGR.

    Returns:
        (H, W) float32, in [−255, 510].
    """
    _check_bgr(image)
    blue, green, red = cv2.split(np.ascontiguousarray(image))
    response = 2.0 * green.astype(np.float32) - cv2.max(blue, red).astype(np.float32)
    return cv2.blur(response, (3, 3))


def ring_kernel(inner_px: int, outer_px: int) -> np.ndarray:
    """A (2·outer + 1)² uint8 kernel of the pixels whose distance from its centre is in
    [``inner_px``, ``outer_px`` + ½]: the surroundings a dot is compared with."""
    yy, xx = np.mgrid[-outer_px : outer_px + 1, -outer_px : outer_px + 1]
    r = np.hypot(xx, yy)
    return ((r >= inner_px) & (r <= outer_px + 0.5)).astype(np.uint8)


def find_dot(image: np.ndarray, config: LaserFinderConfig, window: tuple[int, int, int, int] | None = None,
             previous: tuple[float, float] | None = None) -> tuple[tuple[float, float] | None, str]:
    """The sub-pixel centroid of the laser dot, or why there is none.

    A laser dot is a small round spot of added green light, brighter than *all* of its
    surroundings; a green surface (a floor patch, a poster, a green wall) is green over an area
    larger than the spot, or long and thin (the far floor's patches are flattened by perspective).
    So, on :func:`dot_response`:

    1. *contrast*: the response minus its maximum over a ring ``ring_inner_px``–``ring_outer_px``
       round each pixel (a spot of σ ≈ 1.6 px has faded by then); a pixel is a candidate where this
       is at least ``min_contrast``, it is a local maximum, and its (3 × 3 averaged) green dominance
       is at least ``min_dominance`` (a white speck is bright, not green) or stands that far above
       the (signed) dominance's maximum on the ring: green light added to a surface of a strong
       colour that is not green (magenta, purple, red, blue), whose colour the video's halved
       chroma mixes into the small dot's. Relative, not absolute: the video's compression lowers
       a small dot's green from 255 to 170–195. On a noisy image
       the contrast must also be ``noise_contrast_factor`` times the median roughness of the
       response (its mean absolute difference between neighbouring pixels).
    2. *shape*: the candidate's pixels above half its contrast (connected to it) fit in
       ``max_dot_size_px`` each way and are no more than ``max_dot_aspect`` times longer one way
       than the other (plus a pixel).
    3. the strongest candidate is the dot, unless another (more than 3 px away) has at least
       ``candidate_peak_fraction`` of its contrast: "ambiguous".

    Given the ``previous`` frame's dot, a candidate within ``track_dx_px`` across and
    ``track_dy_px`` along the column of it needs only ``track_contrast_fraction`` of the contrast:
    the dot is fixed to the camera (it moves only along its column, as the range changes, a few
    pixels a frame at most), while the scene's green moves with the scene, so a dot once found is
    kept through the frames where a texture edge or a green wall beside it takes its contrast down.

    Its centroid is weighted by the response above the half level. Only peaks inside ``window``
    count, and no nearer the image's edge than the ring's radius; the ring looks beyond the window.

    Args:
        image: (H, W, 3) uint8 BGR frame.
        config: the detection thresholds.
        window: ``(x0, x1, y0, y1)`` to search, or ``None`` for the whole image.
        previous: the dot's ``(x, y)`` in the frame before, or ``None``.

    Returns:
        ``((x, y), "")`` in pixels, or ``(None, reason)``: ``"no dot"`` or ``"ambiguous"``.

    Raises:
        VisionError: when ``image`` is not an (H, W, 3) uint8 array.
    """
    _check_bgr(image)
    height, width = image.shape[:2]
    x0, x1, y0, y1 = (0, width, 0, height) if window is None else window
    edge = config.ring_outer_px  # a peak needs its whole ring in the image: a clipped one sees less
    x0, x1, y0, y1 = max(x0, edge), min(x1, width - edge), max(y0, edge), min(y1, height - edge)
    if x1 <= x0 or y1 <= y0:
        return None, "no dot"
    margin = config.ring_outer_px + 1  # the ring of a peak at the window's edge, and the box average
    ax0, ax1, ay0, ay1 = max(x0 - margin, 0), min(x1 + margin, width), max(y0 - margin, 0), min(y1 + margin, height)
    area = image[ay0:ay1, ax0:ax1]
    response = dot_response(area)
    blue, green, red = cv2.split(np.ascontiguousarray(area))
    dominance = cv2.blur(cv2.subtract(green, cv2.max(blue, red)), (3, 3))
    ring = ring_kernel(config.ring_inner_px, config.ring_outer_px)
    surroundings = cv2.dilate(response, ring)
    # Green light added to a surface that is not green: on a magenta or purple wall the video's
    # halved chroma mixes the surface's colour into the small dot's, and its own dominance falls
    # under min_dominance (15-40, its contrast 200 and more), but it is still far greener than
    # everything round it. A white speck on a grey surface is no greener than the surface.
    signed = cv2.blur(green.astype(np.float32) - cv2.max(blue, red).astype(np.float32), (3, 3))
    greener = signed - cv2.dilate(signed, ring)
    contrast = response - surroundings
    # Noise, not texture: the median of the response's pixel-to-pixel roughness is a few units
    # on surfaces (their edges are a small share of the pixels) and tens on a noisy image,
    # whose random peaks would otherwise pass the contrast test here and there.
    roughness = float(np.median(np.abs(np.diff(response, axis=1))))
    min_contrast = max(float(config.min_contrast), config.noise_contrast_factor * roughness)
    inner = (slice(y0 - ay0, y1 - ay0), slice(x0 - ax0, x1 - ax0))
    searched = contrast[inner]
    floor = min_contrast
    if previous is not None and config.track_contrast_fraction < 1:
        floor = max(config.track_contrast_fraction * min_contrast, config.noise_contrast_factor * roughness)
    green_enough = (dominance[inner] >= config.min_dominance) | (greener[inner] >= config.min_dominance)
    peaks = ((searched >= floor) & green_enough
             & (searched >= cv2.dilate(searched, np.ones((3, 3), np.uint8))))
    ys, xs = np.nonzero(peaks)
    if len(ys) == 0:
        return None, "no dot"
    ys, xs = ys + (y0 - ay0), xs + (x0 - ax0)
    order = np.argsort(-contrast[ys, xs], kind="stable")
    r = config.ring_outer_px
    dots: list[tuple[int, int, float, tuple[float, float]]] = []
    for i in order[: _MAX_CANDIDATES]:
        y, x = int(ys[i]), int(xs[i])
        if any(abs(y - dy) <= 3 and abs(x - dx) <= 3 for dy, dx, _, _ in dots):
            continue  # a plateau's other maximum
        peak = float(contrast[y, x])
        if peak < min_contrast and not (previous is not None and abs(x + ax0 - previous[0]) <= config.track_dx_px
                                        and abs(y + ay0 - previous[1]) <= config.track_dy_px):
            continue  # weaker than a dot must be, and not where the dot was a frame ago
        top, left = max(y - r, 0), max(x - r, 0)
        box = response[top : y + r + 1, left : x + r + 1]
        half = float(surroundings[y, x]) + 0.5 * peak
        _, labels, stats, _ = cv2.connectedComponentsWithStats((box >= half).astype(np.uint8), connectivity=8)
        label = labels[y - top, x - left]
        if label == 0:
            continue
        w, h = int(stats[label, cv2.CC_STAT_WIDTH]), int(stats[label, cv2.CC_STAT_HEIGHT])
        if max(w, h) > config.max_dot_size_px or max(w, h) > config.max_dot_aspect * min(w, h) + 1:
            continue  # broad, or long and thin: a surface
        weights = np.where(labels == label, box - half + 1.0, 0.0)
        gy, gx = np.mgrid[top : top + box.shape[0], left : left + box.shape[1]]
        total = float(weights.sum())
        centroid = (float((weights * gx).sum() / total + ax0), float((weights * gy).sum() / total + ay0))
        dots.append((y, x, peak, centroid))
    if not dots:
        return None, "no dot"
    if len(dots) > 1 and dots[1][2] >= config.candidate_peak_fraction * dots[0][2]:
        return None, "ambiguous"
    return dots[0][3], ""


_MAX_CANDIDATES = 6  # the strongest peaks looked at; a frame with more bright green specks is ambiguous anyway


def delta_y_px(pixel: tuple[float, float], camera: CameraConfig) -> float:
    """The dot's offset below the focal centre [px]: ``v − cy`` on the image as it comes.

    As in the paper, on the raw (distorted) image: the calibration of m and b absorbs the lens's
    mild distortion along the column through the centre where the dot runs.
    """
    return float(pixel[1] - camera.cy_px)


def range_from_delta_y(delta_y: np.ndarray | float, m_rad_per_px: float, b_rad: float, baseline_m: float) -> np.ndarray:
    """Eq. (1)–(2): ``D = h / tan(m·δy + b)`` [m]; ``nan`` where ``θ`` is outside (0, π/2)."""
    theta = m_rad_per_px * np.asarray(delta_y, dtype=float) + b_rad
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((theta > 0) & (theta < math.pi / 2), baseline_m / np.tan(theta), np.nan)


@dataclass(frozen=True)
class LaserFit:
    """A least-squares fit of ``D = h / tan(m·δy + b)``.

    Attributes:
        m_rad_per_px, b_rad, baseline_m: the model.
        baseline_fitted: ``h`` came out of the fit (else it was given, or the data could not
            determine it and it was held at the value given as fallback).
        baseline_rel_std: the fit's relative standard error of ``h`` when it was tried (``nan``
            otherwise).
        relative_errors: (N,) ``(predicted − actual) / actual`` per sample.
    """

    m_rad_per_px: float
    b_rad: float
    baseline_m: float
    baseline_fitted: bool
    baseline_rel_std: float
    relative_errors: np.ndarray


def fit_calibration(
    delta_y: np.ndarray,
    range_m: np.ndarray,
    baseline_m: float | None = None,
    fallback_baseline_m: float = LaserConfig.baseline_m,
    max_baseline_rel_std: float = 0.25,
) -> LaserFit:
    """Fit m and b (and h when not given) to (δy, range) samples.

    What is minimised is the *relative range error* ``(D(δy) − D) / D``: it is what the drone
    cares about (a 5 cm error at 25 cm is worse than at 2 m), whereas residuals in θ or in 1/D
    weight the near samples far more than the far ones.

    ``h`` is only seen through the curvature of ``tan``: for small θ, ``D ≈ h / (m·δy + b)`` and
    ``(h, m, b)`` and ``(k·h, k·m, k·b)`` give the same ranges. When ``baseline_m`` is ``None`` the
    three are fitted, and if the fit leaves ``h`` undetermined (relative standard error above
    ``max_baseline_rel_std``) ``h`` is held at ``fallback_baseline_m`` and m, b fitted alone: the
    ranges are as good either way, and a physical ``h`` is kept.

    Args:
        delta_y: (N,) dot offsets [px], N ≥ 2 (N ≥ 3 to fit h).
        range_m: (N,) true ranges [m], > 0.
        baseline_m: known h [m], or ``None`` to fit it.
        fallback_baseline_m: h used when it cannot be fitted [m], > 0.
        max_baseline_rel_std: the identifiability bound on h.

    Raises:
        VisionError: too few samples, non-finite or non-positive values, or no fit found.
    """
    delta_y = np.asarray(delta_y, dtype=float)
    range_m = np.asarray(range_m, dtype=float)
    if delta_y.shape != range_m.shape or delta_y.ndim != 1:
        raise VisionError(f"expected two equal-length 1-D arrays, got shapes {delta_y.shape} and {range_m.shape}")
    if len(delta_y) < 2:
        raise VisionError(f"need at least 2 samples to fit m and b, got {len(delta_y)}")
    if not (np.all(np.isfinite(delta_y)) and np.all(np.isfinite(range_m))):
        raise VisionError("samples must be finite numbers")
    if np.any(range_m <= 0):
        raise VisionError(f"ranges must be > 0 m, got {range_m[range_m <= 0].tolist()}")
    if np.ptp(delta_y) <= 0:
        raise VisionError("all samples have the same δy: the line θ = m·δy + b is undetermined")
    for name, value in (("baseline", baseline_m), ("fallback baseline", fallback_baseline_m)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise VisionError(f"{name} must be a positive number of metres, got {value}")

    def residuals(params: np.ndarray, h: float | None) -> np.ndarray:
        m, b, h = (*params, h) if h is not None else params
        theta = np.clip(m * delta_y + b, 1e-6, math.pi / 2 - 1e-6)
        return h / np.tan(theta) / range_m - 1.0

    def fit_mb(h: float) -> np.ndarray:
        # Start from the line through θ = atan(h / D), weighted like relative range errors
        # (dD/D ≈ dθ/θ for small θ), then refine on the exact model.
        theta = np.arctan(h / range_m)
        A = np.column_stack([delta_y, np.ones_like(delta_y)]) / theta[:, None]
        start = np.linalg.lstsq(A, np.ones_like(theta), rcond=None)[0]
        result = least_squares(residuals, start, args=(h,), method="lm")
        if not result.success:
            raise VisionError(f"the fit of m and b did not converge: {result.message}")
        return result.x

    h = baseline_m if baseline_m is not None else fallback_baseline_m
    m, b = fit_mb(h)
    fitted, rel_std = False, float("nan")
    if baseline_m is None and len(delta_y) >= 3:
        result = least_squares(residuals, [m, b, h], args=(None,), method="lm")
        rel_std = _relative_std(result, index=2)
        if result.success and result.x[2] > 0 and rel_std <= max_baseline_rel_std:
            m, b, h = result.x
            fitted = True
        else:
            log.info("h is not determined by these samples (relative std %.2g): held at %.4g m", rel_std, h)
    errors = residuals(np.array([m, b]), h)
    return LaserFit(float(m), float(b), float(h), fitted, rel_std, errors)


def _relative_std(result, index: int) -> float:
    """Relative standard error of parameter ``index`` of a least-squares result (Gauss–Newton)."""
    J = result.jac
    dof = max(len(result.fun) - len(result.x), 1)
    sigma2 = float(result.fun @ result.fun) / dof
    try:
        covariance = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        return float("inf")
    std = math.sqrt(max(covariance[index, index], 0.0))
    value = abs(result.x[index])
    return float(std / value) if value > 0 else float("inf")


class RangeFinder:
    """The range finder step: one call per frame, holding the α-β range filter.

    Args:
        camera: intrinsics of the frames.
        laser: the calibration ``m``, ``b``, ``h`` and the maximum range.
        config: the dot detection and filter options.
    """

    def __init__(self, camera: CameraConfig | None = None, laser: LaserConfig | None = None,
                 config: LaserFinderConfig | None = None):
        self.camera = camera or CameraConfig()
        self.laser = laser or LaserConfig()
        self.config = config or LaserFinderConfig()
        self._range_m = float("nan")
        self._rate_mps = 0.0
        self._t_s = float("nan")
        self._window_size: tuple[int, int] | None = None
        self._window = (0, 0, 0, 0)
        self._previous: tuple[float, float] | None = None

    def reset(self) -> None:
        """Forget the range filter and the previous frame's dot."""
        self._range_m, self._rate_mps, self._t_s = float("nan"), 0.0, float("nan")
        self._previous = None

    def step(self, image: np.ndarray, t_s: float) -> LaserReading:
        """Find the dot in ``image`` and update the range filter.

        Args:
            image: (H, W, 3) uint8 BGR frame.
            t_s: its time [s].

        Returns:
            The reading; invalid (``range_m`` nan, ``reason`` set) without exactly one dot or when
            the dot is beyond ``max_range_m``. The dot found is the next frame's ``previous``
            (:func:`find_dot`). The rate and TTC come from the filter, which
            coasts through short gaps and restarts after ``max_gap_s``.

        Raises:
            VisionError: ``image`` is not an (H, W, 3) uint8 image.
        """
        window = None
        if isinstance(image, np.ndarray) and image.ndim == 3:
            size = (image.shape[1], image.shape[0])
            if self._window_size != size:
                self._window = search_window(self.camera, self.laser, self.config, *size)
                self._window_size = size
            window = self._window
        pixel, reason = find_dot(image, self.config, window, self._previous)
        self._previous = pixel
        return self.read(pixel, reason, t_s)

    def read(self, pixel: tuple[float, float] | None, reason: str, t_s: float) -> LaserReading:
        """The reading of a dot found at ``pixel`` (or of none, for ``reason``) at ``t_s``: its range
        by the calibration, and the range filter updated.

        :meth:`step` calls it on what :func:`find_dot` found; an evaluation can hand it the
        simulator's true dot, to fly on a perfect finder with the same calibration and filter.
        """
        dy = float("nan")
        range_m = float("nan")
        if pixel is not None:
            dy = delta_y_px(pixel, self.camera)
            range_m = float(range_from_delta_y(dy, self.laser.m_rad_per_px, self.laser.b_rad, self.laser.baseline_m))
            if not math.isfinite(range_m) or range_m > self.laser.max_range_m:
                reason, range_m = "out of range", float("nan")
        valid = math.isfinite(range_m)
        self._update_filter(range_m if valid else None, float(t_s))
        return LaserReading(
            t_s=float(t_s),
            valid=valid,
            range_m=range_m,
            pixel=pixel,
            delta_y_px=dy if valid else float("nan"),
            reason=reason,
            range_rate_mps=self._rate_mps,
            ttc_s=self._ttc(float(t_s)),
        )

    def _update_filter(self, range_m: float | None, t_s: float) -> None:
        """α-β filter: zero lag on a constant closing speed, which is what TTC assumes."""
        c = self.config
        if not math.isfinite(t_s):
            return
        alive = math.isfinite(self._range_m) and t_s - self._t_s <= c.max_gap_s
        if range_m is None:
            if not alive:
                self.reset()
            return
        dt = t_s - self._t_s
        if not alive or not dt > 0:
            if not alive:
                self._range_m, self._rate_mps, self._t_s = range_m, 0.0, t_s
            return
        predicted = self._range_m + self._rate_mps * dt
        residual = range_m - predicted
        self._range_m = predicted + c.range_alpha * residual
        self._rate_mps += c.range_beta * residual / dt
        self._t_s = t_s

    def _ttc(self, t_s: float) -> float:
        """Time to collision at ``t_s``, coasting on the filter's range rate through a gap."""
        if math.isfinite(self._range_m) and -self._rate_mps > self.config.min_closing_speed_mps:
            elapsed = t_s - self._t_s if t_s > self._t_s else 0.0
            return max(self._range_m / -self._rate_mps - elapsed, 0.0)
        return float("inf")
