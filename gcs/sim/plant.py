"""What of the plant (:class:`gcs.config.PlantConfig`) the simulator applies outside the IMU: the
camera's late clock and the navdata link's losses.

Pure state machines on the simulator's ticks, no I/O: :class:`PoseHistory` gives the body pose a
little in the past (a frame stamped ``t`` was exposed at ``t − offset``), :class:`NavdataLoss`
says which navdata datagrams the WiFi loses. Both are deterministic for a seed.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from gcs.config import PlantConfig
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
