"""The simulated AR.Drone 2.0's ultrasound altimeter: the pose in, the firmware's altitude out.

The sensor sits under the hull and looks along the body's −z axis. Every ``1 / rate_hz`` it
measures the range to the first surface along that ray (the floor, or the top of a box the drone
flies over), with Gaussian noise; the firmware turns the slant range into a height with the
attitude (``range · cos tilt``, exact over a flat floor). No echo (nothing within
``range_max_m``, or the sensor not facing down) gives a reading without a height: the firmware
then carries its altitude on without it (:class:`gcs.sim.dynamics.DroneDynamics`). One ray, not
the real transducer's cone of some 25°: an edge below is seen where the body crosses it.
Deterministic for a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gcs.config import UltrasoundConfig
from gcs.errors import SimError
from gcs.geometry import quat_to_rotation
from gcs.sim.world import World


def height_from_slant_range(range_m: float, q_WB: np.ndarray) -> float:
    """Height [m] of a range measured along body −z above a level surface, with attitude ``q_WB``."""
    return range_m * float(quat_to_rotation(q_WB)[2, 2])


@dataclass(frozen=True, slots=True)
class UltrasoundReading:
    """One measurement.

    Attributes:
        echo: an echo came back within the sensor's range.
        height_m: the height above the surface below [m] it gives; ``nan`` without an echo.
    """

    echo: bool
    height_m: float


class Ultrasound:
    """The downward range finder the altitude hold flies on.

    Args:
        world: the scene whose surfaces echo.
        config: rate, noise and range.
        seed: seeds the noise.

    Raises:
        SimError: a rate that is not a positive number.
    """

    def __init__(self, world: World, config: UltrasoundConfig, seed: int) -> None:
        if not (math.isfinite(config.rate_hz) and config.rate_hz > 0.0):
            raise SimError(f"ultrasound rate must be a positive number of Hz, got {config.rate_hz!r}")
        self._world = world
        self._config = config
        self._rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5553])  # its own stream
        self._next_t_s = 0.0

    def measure(self, t_s: float, p_B_in_W_m: np.ndarray, q_WB: np.ndarray) -> UltrasoundReading | None:
        """The measurement due at ``t_s`` from the body pose ``(p_B_in_W_m, q_WB)``; ``None`` when
        none is due (one every ``1 / rate_hz`` on the caller's clock)."""
        if t_s + 1e-9 < self._next_t_s:
            return None
        self._next_t_s += 1.0 / self._config.rate_hz
        down_W = -quat_to_rotation(q_WB)[:, 2]
        if down_W[2] >= 0.0:  # on its side or upside down: the floor is not below the sensor
            return UltrasoundReading(echo=False, height_m=math.nan)
        range_m = float(self._world.ray_cast(np.asarray(p_B_in_W_m, dtype=float)[None, :], down_W[None, :])[0])
        if not range_m <= self._config.range_max_m:
            return UltrasoundReading(echo=False, height_m=math.nan)
        range_m = max(0.0, range_m + self._config.noise_m * float(self._rng.standard_normal()))
        return UltrasoundReading(echo=True, height_m=height_from_slant_range(range_m, q_WB))
