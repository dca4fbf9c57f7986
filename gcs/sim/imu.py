"""The simulated AR.Drone 2.0's MEMS IMU: truth in, noisy 200 Hz samples out.

Per axis and sample of period ``dt`` (the discretisation of the continuous-time densities in
:class:`gcs.config.ImuConfig`)::

    b_k = b_{k-1} + σ_walk · √dt · N(0, 1)          b_0 ~ N(0, σ_turn_on²), drawn once
    y_k = x_k + b_k + (σ_density / √dt) · N(0, 1)

for the specific force (gravity included, ``(0, 0, +9.81)`` at rest and level) and the body rate,
both in B (FLU). A sample stamped ``t_s`` measures the step that ends at ``t_s``: propagate from
``t_s − dt`` to ``t_s`` with it. Deterministic for a seed.
"""

from __future__ import annotations

import math

import numpy as np

from gcs.config import ImuConfig
from gcs.errors import SimError
from gcs.messages import ImuSample


class ImuModel:
    """A 6-axis MEMS IMU with white noise, bias random walk and a turn-on bias.

    Args:
        config: noise densities and bias magnitudes.
        seed: seeds every random draw (turn-on bias, walk, noise).
    """

    def __init__(self, config: ImuConfig, seed: int) -> None:
        self._config = config
        self._rng = np.random.default_rng(seed)
        self._accel_bias = self._rng.normal(0.0, config.accel_turn_on_bias, 3)
        self._gyro_bias = self._rng.normal(0.0, config.gyro_turn_on_bias, 3)

    @classmethod
    def ideal(cls) -> ImuModel:
        """A perfect IMU: no noise, no bias; it reports the truth bit for bit."""
        zero = ImuConfig(
            accel_noise_density=0.0,
            gyro_noise_density=0.0,
            accel_bias_walk=0.0,
            gyro_bias_walk=0.0,
            accel_turn_on_bias=0.0,
            gyro_turn_on_bias=0.0,
        )
        return cls(zero, seed=0)

    @property
    def accel_bias_mps2(self) -> np.ndarray:
        """(3,) true accelerometer bias in B [m/s²] in the last sample (a copy)."""
        return self._accel_bias.copy()

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        """(3,) true gyro bias in B [rad/s] in the last sample (a copy)."""
        return self._gyro_bias.copy()

    def measure(self, t_s: float, f_B_true: np.ndarray, omega_B_true: np.ndarray, dt: float) -> ImuSample:
        """One sample of the step of length ``dt`` that ends at ``t_s``.

        Args:
            t_s: sample time [s].
            f_B_true: (3,) true specific force in B [m/s²] over the step.
            omega_B_true: (3,) true body rate in B [rad/s] over the step.
            dt: the sample period [s]; the biases walk over it.

        Returns:
            The noisy sample.

        Raises:
            SimError: ``dt`` is not a positive finite number.
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise SimError(f"IMU sample period must be a positive number of seconds, got {dt!r}")
        config, rng = self._config, self._rng
        sqrt_dt = math.sqrt(dt)
        self._accel_bias = self._accel_bias + config.accel_bias_walk * sqrt_dt * rng.standard_normal(3)
        self._gyro_bias = self._gyro_bias + config.gyro_bias_walk * sqrt_dt * rng.standard_normal(3)
        accel = np.asarray(f_B_true, dtype=float) + self._accel_bias
        accel = accel + config.accel_noise_density / sqrt_dt * rng.standard_normal(3)
        gyro = np.asarray(omega_B_true, dtype=float) + self._gyro_bias
        gyro = gyro + config.gyro_noise_density / sqrt_dt * rng.standard_normal(3)
        return ImuSample(t_s=t_s, accel_mps2=accel, gyro_rad_s=gyro)
