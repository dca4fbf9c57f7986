"""The simulated AR.Drone 2.0's MEMS IMU: truth in, noisy 200 Hz samples out.

Per axis and sample of period ``dt`` (the discretisation of the continuous-time densities in
:class:`gcs.config.ImuConfig` or :class:`gcs.config.PlantConfig`)::

    b_k = b_{k-1} + σ_walk · √dt · N(0, 1)          b_0 ~ N(μ_turn_on, σ_turn_on²), drawn once
    y_k = M x_k + b_k + (σ_density / √dt) · N(0, 1)

for the specific force (gravity included, ``(0, 0, +9.81)`` at rest and level) and the body rate,
both in B (FLU). ``M = diag(1 + s) · R(δ)`` is the unit's scale factors ``s`` and axis
misalignment ``δ`` (drawn once per seed from a plant's spreads; the identity for an
:class:`~gcs.config.ImuConfig`, the filter's own model). A sample stamped ``t_s`` measures the step
that ends at ``t_s``: propagate from ``t_s − dt`` to ``t_s`` with it. Deterministic for a seed.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gcs.config import ImuConfig, PlantConfig
from gcs.errors import SimError
from gcs.geometry import quat_from_rotvec, quat_to_rotation
from gcs.messages import ImuSample


@dataclasses.dataclass(frozen=True)
class ImuUnit:
    """One unit's per-unit errors as drawn (what a run's report names).

    Attributes:
        accel_bias_mps2, gyro_bias_rad_s: (3,) turn-on biases in B.
        accel_scale, gyro_scale: (3,) scale factors (1 is exact).
        accel_misalignment_rad, gyro_misalignment_rad: (3,) rotation vectors of the sensor axes against B.
    """

    accel_bias_mps2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    accel_scale: np.ndarray
    gyro_scale: np.ndarray
    accel_misalignment_rad: np.ndarray
    gyro_misalignment_rad: np.ndarray

    def as_dict(self) -> dict:
        """JSON-ready lists, rounded for a report."""
        return {f.name: [round(float(x), 6) for x in getattr(self, f.name)] for f in dataclasses.fields(self)}


class ImuModel:
    """A 6-axis MEMS IMU with white noise, bias random walk, a turn-on bias and, for a plant,
    scale factors and axis misalignment.

    Args:
        config: noise densities and bias magnitudes: the filter's model (:class:`ImuConfig`, an
            ideal unit: no scale error, no misalignment, zero-mean biases) or a plant's
            (:class:`PlantConfig`).
        seed: seeds every random draw (the unit's errors, walk, noise).
    """

    def __init__(self, config: ImuConfig | PlantConfig, seed: int) -> None:
        self._config = config
        self._rng = rng = np.random.default_rng(seed)
        if isinstance(config, PlantConfig):
            # Biases first, in the order an ImuConfig draws them; the unit's other errors after.
            accel_bias = np.asarray(config.accel_bias_mean_mps2) + rng.normal(0.0, 1.0, 3) * np.asarray(config.accel_bias_sigma_mps2)
            gyro_bias = rng.normal(0.0, config.gyro_bias_sigma_rad_s, 3)
            unit = ImuUnit(accel_bias, gyro_bias,
                           1.0 + rng.normal(0.0, config.accel_scale_sigma, 3), 1.0 + rng.normal(0.0, config.gyro_scale_sigma, 3),
                           rng.normal(0.0, config.misalignment_sigma_rad, 3), rng.normal(0.0, config.misalignment_sigma_rad, 3))
        else:
            unit = ImuUnit(rng.normal(0.0, config.accel_turn_on_bias, 3), rng.normal(0.0, config.gyro_turn_on_bias, 3),
                           np.ones(3), np.ones(3), np.zeros(3), np.zeros(3))
        self.unit = unit
        self._accel_bias = unit.accel_bias_mps2.copy()
        self._gyro_bias = unit.gyro_bias_rad_s.copy()
        self._M_accel = _sensor_matrix(unit.accel_scale, unit.accel_misalignment_rad)
        self._M_gyro = _sensor_matrix(unit.gyro_scale, unit.gyro_misalignment_rad)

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
        f_B, omega_B = np.asarray(f_B_true, dtype=float), np.asarray(omega_B_true, dtype=float)
        if self._M_accel is not None:
            f_B = self._M_accel @ f_B
        if self._M_gyro is not None:
            omega_B = self._M_gyro @ omega_B
        accel = f_B + self._accel_bias
        accel = accel + config.accel_noise_density / sqrt_dt * rng.standard_normal(3)
        gyro = omega_B + self._gyro_bias
        gyro = gyro + config.gyro_noise_density / sqrt_dt * rng.standard_normal(3)
        return ImuSample(t_s=t_s, accel_mps2=accel, gyro_rad_s=gyro)


def _sensor_matrix(scale: np.ndarray, misalignment_rad: np.ndarray) -> np.ndarray | None:
    """``diag(scale) · R(misalignment)``: B vectors to what the sensor's axes read; ``None`` for the
    identity (the filter's ideal unit stays bit for bit what it was)."""
    if np.all(scale == 1.0) and not np.any(misalignment_rad):
        return None
    return np.diag(scale) @ quat_to_rotation(quat_from_rotvec(misalignment_rad)).T
