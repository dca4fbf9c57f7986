"""The video overlay: what the paper's Fig. 5 shows, and more.

Layers (:data:`LAYERS`), each switchable:

- ``corners``: the tracked features as circles (blue, as in Fig. 5);
- ``flow``: each feature's flow vector, coloured per hemifield (left orange, right cyan);
- ``bars``: the two hemifields' flow magnitudes as horizontal bars at the top left and right, and
  the commanded yaw as a bar from the top centre towards the side the drone turns to (Fig. 5's
  green lines);
- ``laser``: the laser dot ringed, with its range;
- ``ttc``: the times to collision of the laser and of the flow expansion;
- ``warnings``: low flow confidence, wall close, collision imminent.

Cheap, because it runs on every frame: drawing is on a copy, all circles and vectors of a layer in
one ``cv2.polylines`` call. No I/O here.
"""

from __future__ import annotations

import math
from collections.abc import Collection

import cv2
import numpy as np

from gcs.config import OverlayConfig
from gcs.errors import VisionError
from gcs.messages import FlowResult, LaserReading

LAYERS: tuple[str, ...] = ("corners", "flow", "bars", "laser", "ttc", "warnings")

# BGR
_BLUE = (255, 80, 0)
_LEFT = (0, 140, 255)
_RIGHT = (255, 220, 0)
_GREEN = (0, 230, 0)
_RED = (0, 0, 255)
_WHITE = (255, 255, 255)
_BLACK = (0, 0, 0)
_YELLOW = (0, 230, 255)

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 8, endpoint=False)),
                    np.sin(np.linspace(0, 2 * np.pi, 8, endpoint=False))], axis=1)
_SHIFT = 2  # fixed-point bits for sub-pixel drawing
_BAR_PX_PER_FLOW = 20.0  # bar length per pixel of mean flow


def layers_of(config: OverlayConfig) -> frozenset[str]:
    """The layers a config switches on."""
    return frozenset(name for name in LAYERS if getattr(config, name))


def draw_overlay(
    image: np.ndarray,
    flow: FlowResult | None = None,
    laser: LaserReading | None = None,
    config: OverlayConfig | None = None,
    layers: Collection[str] | None = None,
) -> np.ndarray:
    """A copy of ``image`` with the vision results drawn on it.

    Args:
        image: (H, W, 3) uint8 BGR frame.
        flow: the frame's flow result, or None.
        laser: the frame's laser reading, or None.
        config: sizes and thresholds (and the default layers).
        layers: which of :data:`LAYERS` to draw; ``None`` means those ``config`` switches on.

    Returns:
        (H, W, 3) uint8 BGR; ``image`` itself is untouched.

    Raises:
        VisionError: ``image`` is not an (H, W, 3) uint8 array, or a layer name is unknown.
    """
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise VisionError(f"expected an (H, W, 3) uint8 BGR image, got {getattr(image, 'shape', type(image).__name__)}")
    config = config or OverlayConfig()
    active = layers_of(config) if layers is None else frozenset(layers)
    unknown = active - set(LAYERS)
    if unknown:
        raise VisionError(f"unknown overlay layer(s) {sorted(unknown)}; expected some of {list(LAYERS)}")
    out = image.copy()
    scale = max(min(out.shape[0] / 360.0, out.shape[1] / 640.0), 0.25)  # text and bars follow the size
    if flow is not None:
        if "corners" in active:
            _corners(out, flow)
        if "flow" in active:
            _vectors(out, flow.points_left, flow.flow_left, config.flow_scale, _LEFT)
            _vectors(out, flow.points_right, flow.flow_right, config.flow_scale, _RIGHT)
        if "bars" in active:
            _bars(out, flow, scale)
    if laser is not None and "laser" in active:
        _laser(out, laser, scale)
    if "ttc" in active:
        _ttc(out, flow, laser, config, scale)
    if "warnings" in active:
        _warnings(out, flow, laser, config, scale)
    return out


def _fixed(points: np.ndarray) -> np.ndarray:
    """Sub-pixel positions as the int32 fixed-point coordinates that ``shift=_SHIFT`` expects."""
    finite = np.nan_to_num(np.asarray(points, dtype=np.float64), nan=-1e4, posinf=1e4, neginf=-1e4)
    return np.round(np.clip(finite, -1e4, 1e4) * (1 << _SHIFT)).astype(np.int32)


def _corners(out: np.ndarray, flow: FlowResult) -> None:
    points = np.concatenate([flow.points_left, flow.points_right])
    if len(points):
        octagons = points[:, None, :] + 3.0 * _CIRCLE[None]
        cv2.polylines(out, list(_fixed(octagons)), True, _BLUE, 1, cv2.LINE_8, _SHIFT)


def _vectors(out: np.ndarray, points: np.ndarray, flow: np.ndarray, gain: float, colour) -> None:
    if len(points):
        segments = np.stack([points, points + gain * flow], axis=1)
        cv2.polylines(out, list(_fixed(segments)), False, colour, 1, cv2.LINE_8, _SHIFT)


def _bar(out: np.ndarray, x0: float, y: int, length: float, colour, thickness: int) -> None:
    cv2.line(out, (int(x0), y), (int(round(x0 + length)), y), colour, thickness, cv2.LINE_AA)


def _bars(out: np.ndarray, flow: FlowResult, scale: float) -> None:
    width = out.shape[1]
    half = width / 2.0
    y = int(14 * scale)
    thick = max(int(4 * scale), 1)
    mean_left = flow.sum_left / max(len(flow.flow_left), 1)
    mean_right = flow.sum_right / max(len(flow.flow_right), 1)
    room = half * 0.8
    _bar(out, 10 * scale, y, min(mean_left * _BAR_PX_PER_FLOW * scale, room), _GREEN, thick)
    _bar(out, width - 10 * scale, y, -min(mean_right * _BAR_PX_PER_FLOW * scale, room), _GREEN, thick)
    # the balance Ω, drawn towards the side that flows more (the nearer side)
    cv2.line(out, (int(half), y - thick), (int(half), y + thick), _WHITE, 1)
    _bar(out, half, y + 2 * thick, -float(np.clip(flow.omega, -1, 1)) * room * 0.5, _GREEN, thick)


def _text(out: np.ndarray, text: str, origin: tuple[int, int], colour, scale: float) -> None:
    size = 0.45 * scale
    cv2.putText(out, text, origin, _FONT, size, _BLACK, max(int(3 * scale), 2), cv2.LINE_AA)
    cv2.putText(out, text, origin, _FONT, size, colour, max(int(scale), 1), cv2.LINE_AA)


def _laser(out: np.ndarray, laser: LaserReading, scale: float) -> None:
    if laser.pixel is None or not all(math.isfinite(c) for c in laser.pixel):
        return
    x, y = laser.pixel
    centre = (int(round(x)), int(round(y)))
    colour = _GREEN if laser.valid else _RED
    cv2.circle(out, centre, max(int(7 * scale), 3), colour, 1, cv2.LINE_AA)
    label = f"{laser.range_m:.2f} m" if laser.valid else laser.reason
    _text(out, label, (centre[0] + int(10 * scale), centre[1] + int(4 * scale)), colour, scale)


def _format_ttc(ttc_s: float) -> str:
    return f"{ttc_s:4.1f} s" if math.isfinite(ttc_s) else "  -- "


def _ttc(out: np.ndarray, flow: FlowResult | None, laser: LaserReading | None, config: OverlayConfig,
         scale: float) -> None:
    y = out.shape[0] - int(10 * scale)
    x = int(10 * scale)
    for name, ttc_s in (("laser", laser.ttc_s if laser else math.inf), ("flow", flow.ttc_s if flow else math.inf)):
        colour = _RED if ttc_s < config.ttc_warning_s else _WHITE
        _text(out, f"TTC {name} {_format_ttc(ttc_s)}", (x, y), colour, scale)
        x += int(150 * scale)


def _warnings(out: np.ndarray, flow: FlowResult | None, laser: LaserReading | None, config: OverlayConfig,
              scale: float) -> None:
    lines = []
    if flow is not None and flow.confidence < config.low_confidence:
        lines.append(("LOW FLOW CONFIDENCE", _YELLOW))
    if laser is not None and laser.valid and laser.range_m < config.wall_close_m:
        lines.append(("WALL CLOSE", _RED))
    ttcs = [r.ttc_s for r in (flow, laser) if r is not None]
    if any(t < config.ttc_warning_s for t in ttcs):
        lines.append(("COLLISION", _RED))
    y = int(40 * scale)
    for text, colour in lines:
        (w, _), _ = cv2.getTextSize(text, _FONT, 0.45 * scale, max(int(scale), 1))
        _text(out, text, ((out.shape[1] - w) // 2, y), colour, scale)
        y += int(18 * scale)
