"""What of the plant (:class:`gcs.config.PlantConfig`) the simulator applies outside the IMU: the
camera's late clock, its exposure, and the losses of the navdata and video links.

Pure state machines on the simulator's ticks and frames, no I/O, each deterministic for a seed:
:class:`PoseHistory` gives the body pose a little in the past (a frame stamped ``t`` was exposed
at ``t − offset``); :class:`CameraExposure` blurs a frame by the camera's turn during its exposure
and drifts its brightness as an auto-exposure does; :class:`NavdataLoss` says which navdata
datagrams the WiFi loses and :class:`VideoLoss` which encoded frames never leave the drone.
"""

from __future__ import annotations

import collections
import math

import cv2
import numpy as np

from gcs.config import CameraConfig, PlantConfig
from gcs.geometry import quat_normalize


class PoseHistory:
    """The body poses of the last ticks, to render a frame at its exposure time.

    Args:
        horizon_s: how far back a pose is asked for [s] (the camera's time offset).
        tick_s: the simulator's tick [s].
    """

    def __init__(self, horizon_s: float, tick_s: float) -> None:
        self._poses: collections.deque[tuple[float, np.ndarray, np.ndarray]] = collections.deque(
            maxlen=int(math.ceil(max(horizon_s, 0.0) / tick_s)) + 2)

    def add(self, t_s: float, p_B_in_W_m: np.ndarray, q_WB: np.ndarray) -> None:
        """Keep the pose at ``t_s`` (times increase)."""
        self._poses.append((float(t_s), np.array(p_B_in_W_m, dtype=float), np.array(q_WB, dtype=float)))

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(p_B_in_W_m, q_WB)`` at ``t_s``, linear between the two ticks around it (normalised
        quaternion interpolation: a tick turns by far less than a degree); clamped to the oldest
        and newest kept poses.

        Raises:
            IndexError: no pose was added.
        """
        poses = self._poses
        if t_s <= poses[0][0]:
            return poses[0][1].copy(), poses[0][2].copy()
        for (t0, p0, q0), (t1, p1, q1) in zip(poses, list(poses)[1:]):
            if t0 <= t_s <= t1:
                a = 0.0 if t1 == t0 else (t_s - t0) / (t1 - t0)
                q1 = q1 if float(q0 @ q1) >= 0.0 else -q1
                return p0 + a * (p1 - p0), quat_normalize(q0 + a * (q1 - q0))
        return poses[-1][1].copy(), poses[-1][2].copy()


class NavdataLoss:
    """Which navdata datagrams the link loses: single losses and bursts (:class:`PlantConfig`).

    Args:
        plant: the loss fraction, the burst rate and the longest silence.
        seed: the draws' seed.
    """

    MIN_GAP_S = 0.020  # a burst is what the real capture counts as a gap: a silence over 20 ms

    def __init__(self, plant: PlantConfig, seed: int) -> None:
        self._plant = plant
        self._rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x6E6176])  # apart from the IMU's draws
        self._silent_until_s = -math.inf
        self.lost = 0
        self.gaps = 0

    def loses(self, t_s: float, tick_s: float) -> bool:
        """Whether the datagram sent at ``t_s`` (one per tick of ``tick_s``) is lost."""
        plant, rng = self._plant, self._rng
        if t_s < self._silent_until_s:
            self.lost += 1
            return True
        if rng.random() < plant.navdata_gap_rate_per_s * tick_s:
            # The silence between the last datagram received and the next one is the gap's length.
            gap_s = rng.uniform(self.MIN_GAP_S, max(plant.navdata_gap_max_s, self.MIN_GAP_S))
            self._silent_until_s = t_s - tick_s + gap_s
            self.gaps += 1
            self.lost += 1
            return True
        if rng.random() < plant.navdata_loss_fraction:
            self.lost += 1
            return True
        return False


def motion_blur_kernel(omega_C_rad_s: np.ndarray, fx_px: float, fy_px: float, exposure_s: float) -> np.ndarray | None:
    """The blur of a frame exposed for ``exposure_s`` while the camera turns at ``omega_C_rad_s``
    (in C: x right, y down, z forward): a line kernel along the image motion at the principal
    point, ``(−ω_y·fx, ω_x·fy)·exposure`` long. ``None`` when the line is under half a pixel.

    The turn about the optical axis (the image's own rotation, no motion at the centre) and the
    camera's translation (a few pixels a second at room depths) are left out: the yaw and pitch
    rates of a turning drone smear by tens of pixels a second at a focal length of ~560 px.
    """
    dx_px = -float(omega_C_rad_s[1]) * fx_px * exposure_s
    dy_px = float(omega_C_rad_s[0]) * fy_px * exposure_s
    length_px = math.hypot(dx_px, dy_px)
    if length_px < 0.5:
        return None
    half = int(math.ceil(length_px / 2.0))
    kernel = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    samples = int(math.ceil(length_px)) * 4 + 1
    for a in np.linspace(-0.5, 0.5, samples):  # the exposure's instants, spread into the pixels around
        x, y = half + a * dx_px, half + a * dy_px
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        kernel[y0, x0] += (1 - fx) * (1 - fy)
        if x0 + 1 <= 2 * half:
            kernel[y0, x0 + 1] += fx * (1 - fy)
        if y0 + 1 <= 2 * half:
            kernel[y0 + 1, x0] += (1 - fx) * fy
        if x0 + 1 <= 2 * half and y0 + 1 <= 2 * half:
            kernel[y0 + 1, x0 + 1] += fx * fy
    return kernel / kernel.sum()


class CameraExposure:
    """The plant camera's exposure of each frame: motion blur over ``exposure_s`` from the camera's
    turn (:func:`motion_blur_kernel`), and a brightness gain that wanders as an auto-exposure
    hunts: ``log gain`` an Ornstein–Uhlenbeck process (σ ``exposure_gain_sigma``, time constant
    ``exposure_gain_tau_s``) stepped once per frame.

    Args:
        plant: the exposure time and the gain's wander.
        camera: the plant's camera (its focal lengths).
        seed: the gain's draws.
    """

    def __init__(self, plant: PlantConfig, camera: CameraConfig, seed: int) -> None:
        self._plant, self._camera = plant, camera
        self._rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x657870])  # apart from the other draws
        self._log_gain = float(self._rng.normal(0.0, plant.exposure_gain_sigma))
        self._last_t_s: float | None = None

    @property
    def gain(self) -> float:
        """The last frame's brightness gain (1 is the scene as rendered)."""
        return math.exp(self._log_gain)

    def expose(self, image: np.ndarray, t_s: float, omega_C_rad_s: np.ndarray) -> np.ndarray:
        """The frame at ``t_s`` as the camera took it; ``image`` (BGR uint8) is not changed."""
        plant = self._plant
        if self._last_t_s is not None and plant.exposure_gain_tau_s > 0.0:
            decay = math.exp(-max(t_s - self._last_t_s, 0.0) / plant.exposure_gain_tau_s)
            self._log_gain = (decay * self._log_gain
                              + plant.exposure_gain_sigma * math.sqrt(1.0 - decay * decay) * float(self._rng.normal()))
        self._last_t_s = t_s
        kernel = motion_blur_kernel(omega_C_rad_s, self._camera.fx_px, self._camera.fy_px, plant.exposure_s)
        out = image if kernel is None else cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        gain = self.gain
        return out.copy() if out is image and gain == 1.0 else cv2.convertScaleAbs(out, alpha=gain)


class VideoLoss:
    """Which encoded frames never leave the drone: each P-frame is lost with probability
    ``video_frame_loss_fraction`` (an IDR never: the drone's encoder keys the stream on it). The
    stream's byte position still counts a lost frame, as the drone's counter counts what it
    encoded; what follows it up to the next IDR is predicted from a picture the station never got.

    Args:
        plant: the loss fraction.
        seed: the draws' seed.
    """

    def __init__(self, plant: PlantConfig, seed: int) -> None:
        self._fraction = plant.video_frame_loss_fraction
        self._rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x766964])
        self.lost = 0

    def loses(self, keyframe: bool) -> bool:
        """Whether the next encoded frame (an IDR when ``keyframe``) is lost."""
        if keyframe or self._fraction <= 0.0 or self._rng.random() >= self._fraction:
            return False
        self.lost += 1
        return True
