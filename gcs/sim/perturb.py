"""The real-drone world: a plant the filter does not know exactly, as ``gcs eval`` flies it in
lock-step and ``gcs serve --plant SEED`` (``gcs sim --plant SEED``) flies it live.

OpenVINS evaluates its filter in simulation against perturbed calibration
(``sim_do_perturbation``); so does this. Per seed, :func:`real_world` draws how far the filter's
calibration is from the plant's (:class:`gcs.config.CalibrationSpreadConfig`): its camera
intrinsics, its camera mount's rotation and the camera–IMU time offset. The plant itself draws
its IMU's per-unit errors (:mod:`gcs.sim.imu`). The filter is told the spreads (what a
calibration's datasheet states), never the draws: it estimates the time offset, the mount's
rotation and the intrinsics as states from priors of those spreads (``EkfConfig.camera_time_offset_sigma_s``,
``camera_rotation_sigma_rad``, ``intrinsics_sigma_px``), the biases from the real spread
(``accel_bias_prior_mps2``), the IMU's scale factors and gyro misalignment from the plant's spreads
(``accel_scale_sigma``, ``gyro_scale_sigma``, ``gyro_misalignment_sigma_rad``), and covers the rest in its noise model (``calibration_pixel_sigma_px``,
``mount_heading_sigma_rad``).

A world is a pure draw from the config and the seed, so the station and its simulated drone, in
two processes, each draw the same one from the same config file and seed.

:func:`ideal_world` is the other table's: the plant is exactly the filter's model.
:func:`with_departures` keeps only some of the plant's departures from that model (``gcs eval
--departures``), to see what each one costs.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gcs.config import CameraConfig, Config
from gcs.errors import EvalError, SimError
from gcs.inertial import GRAVITY_MPS2
from gcs.geometry import camera_mount, quat_from_rotvec, quat_to_rotation
from gcs.link.video import DEFAULT_BIT_RATE

# A feature's typical distance from the principal point [px]: the calibration's intrinsics
# error is taken as white noise at this radius (the AR.Drone image is 640 × 360).
TYPICAL_RADIUS_PX = 160.0


@dataclasses.dataclass(frozen=True)
class World:
    """One run's world.

    Attributes:
        filter_config: what the station (vision and the EKF) runs with.
        sim_config: what the simulated drone is built from (its ``plant`` and ``plant_camera``
            when ``real``).
        real: the plant is ``sim_config.plant`` (else the ideal drone: the filter's model).
        draws: the run's calibration errors and the plant's, for its report (JSON-ready).
    """

    filter_config: Config
    sim_config: Config
    real: bool
    draws: dict


# The plant's departures from the filter's model, each of which ``gcs eval --departures`` can fly
# alone: what each one is, in the plant or in the calibration the filter is drawn with.
DEPARTURES: dict[str, str] = {
    "imu_bias": "accelerometer and gyro turn-on biases of a real unit (the z reading at rest is low)",
    "imu_scale": "accelerometer and gyro scale factors",
    "imu_misalignment": "the sensor axes' misalignment against the body",
    "intrinsics": "the filter's fx, fy, cx, cy drawn round the plant's",
    "mount": "the filter's camera rotation R_BC drawn round the plant's",
    "lever": "the camera ahead of the IMU (the filter knows the lever)",
    "time_offset": "the camera's clock late against the IMU's by a drawn offset",
    "navdata": "navdata datagrams lost on the WiFi, singly and in bursts",
    "video": "the real stream's bit rate, motion blur, the auto-exposure's drift and P-frames lost before the next IDR",
}


def parse_departures(text: str) -> frozenset[str]:
    """Departure names from a comma list (``"imu_bias,time_offset"``); ``"all"`` is every one and
    ``"none"`` none of them.

    Raises:
        EvalError: an unknown name.
    """
    names = [name.strip() for name in str(text).split(",") if name.strip()]
    if names == ["all"]:
        return frozenset(DEPARTURES)
    if names == ["none"]:
        return frozenset()
    unknown = [name for name in names if name not in DEPARTURES]
    if unknown or not names:
        raise EvalError(f"--departures: unknown {', '.join(map(repr, unknown)) or repr(text)}; expected all, none or "
                        f"a comma list of {', '.join(DEPARTURES)}")
    return frozenset(names)


def with_departures(config: Config, kept: frozenset[str] | set[str]) -> Config:
    """``config`` with the plant's departures (:data:`DEPARTURES`) not in ``kept`` taken back to the
    filter's model: the plant's IMU biases to the filter's turn-on spread, its scale factors and
    misalignment to none, the camera's lever to the filter's camera's, the calibration spreads to
    zero, no navdata lost, the video as the ideal drone's. The random streams stay the seed's, so a departure draws the same
    values whichever others fly with it."""
    plant, spread, imu = config.plant, config.calibration_spread, config.imu
    changes: dict = {}
    if "imu_bias" not in kept:
        changes.update(accel_bias_mean_mps2=(0.0, 0.0, 0.0), accel_bias_sigma_mps2=(imu.accel_turn_on_bias,) * 3,
                       gyro_bias_sigma_rad_s=imu.gyro_turn_on_bias)
    if "imu_scale" not in kept:
        changes.update(accel_scale_sigma=0.0, gyro_scale_sigma=0.0)
    if "imu_misalignment" not in kept:
        changes.update(misalignment_sigma_rad=0.0)
    if "navdata" not in kept:
        changes.update(navdata_loss_fraction=0.0, navdata_gap_rate_per_s=0.0)
    if "video" not in kept:
        changes.update(video_bit_rate_bps=DEFAULT_BIT_RATE, exposure_s=0.0, exposure_gain_sigma=0.0,
                       video_frame_loss_fraction=0.0)
    spread = dataclasses.replace(
        spread,
        intrinsics_ratio=spread.intrinsics_ratio if "intrinsics" in kept else 0.0,
        rotation_rad=spread.rotation_rad if "mount" in kept else 0.0,
        time_offset_max_s=spread.time_offset_max_s if "time_offset" in kept else 0.0,
    )
    plant_camera = config.plant_camera
    if "lever" not in kept:
        plant_camera = dataclasses.replace(plant_camera, p_C_in_B_m=config.camera.p_C_in_B_m)
    return dataclasses.replace(config, plant=dataclasses.replace(plant, **changes), plant_camera=plant_camera,
                               calibration_spread=spread)


def ideal_world(config: Config) -> World:
    """Today's world: the simulated drone is the filter's model (``config.imu``, ``config.camera``),
    with no clock offset and no lost navdata."""
    return World(config, config, False, {"world": "ideal"})


def perturbed_camera(camera: CameraConfig, intrinsic_factors: np.ndarray, rotation_rad: np.ndarray) -> CameraConfig:
    """``camera`` with fx, fy, cx, cy multiplied by ``intrinsic_factors`` (4,) and its mount turned by
    the rotation vector ``rotation_rad`` (3,), in the camera's own frame: ``R_BC' = R_BC Exp(δ)``."""
    R_BC, _ = camera_mount(camera)
    R = R_BC @ quat_to_rotation(quat_from_rotvec(np.asarray(rotation_rad, dtype=float)))
    fx, fy, cx, cy = np.array([camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px]) * intrinsic_factors
    return dataclasses.replace(camera, fx_px=float(fx), fy_px=float(fy), cx_px=float(cx), cy_px=float(cy),
                               R_BC=tuple(tuple(float(x) for x in row) for row in R))


def calibration_pixel_sigma_px(config: Config) -> float:
    """The pixel σ that covers the focal lengths' error as white noise: U(−r, r) (σ r/√3) at
    :data:`TYPICAL_RADIUS_PX`. (A principal point or a mount that is off turns every ray alike:
    an attitude error, whose tilt the mount's state takes and whose pan is covered as a heading
    error, :func:`mount_heading_sigma_rad`.)"""
    return config.calibration_spread.intrinsics_ratio / math.sqrt(3.0) * TYPICAL_RADIUS_PX


def mount_heading_sigma_rad(config: Config) -> float:
    """The heading's σ from what pans every ray alike, which no flight without turns about another
    axis observes: the mount's U(−a, a) about the camera's vertical axis and the principal point's
    U(−r, r) × cx, over the focal length, in quadrature (σ s/√3 each). (Their tilt and roll the
    accelerometer measures against gravity: the mount's state takes them.)"""
    spread, cam = config.calibration_spread, config.plant_camera
    return math.hypot(spread.rotation_rad, spread.intrinsics_ratio * cam.cx_px / cam.fx_px) / math.sqrt(3.0)


def real_world(config: Config, seed: int) -> World:
    """The real-drone world of one seed: the plant as ``config.plant`` and ``config.plant_camera``
    say, its camera clock late by a drawn offset, and the filter's camera drawn round the plant's
    (module doc). Deterministic for a seed; the draws have their own random stream.
    """
    spread = config.calibration_spread
    rng = np.random.default_rng((seed, 0xCA11B))
    factors = 1.0 + rng.uniform(-spread.intrinsics_ratio, spread.intrinsics_ratio, 4)
    rotation = rng.uniform(-spread.rotation_rad, spread.rotation_rad, 3)
    offset_error_s = float(rng.uniform(0.0, spread.time_offset_max_s))
    camera = perturbed_camera(config.plant_camera, factors, rotation)
    # The filter assumes the plant's nominal offset; the drone's clock is later by the draw.
    plant = dataclasses.replace(config.plant, camera_time_offset_s=config.plant.camera_time_offset_s + offset_error_s)
    p = config.plant
    # The accelerometer's misalignment δ is not a state: near level it reads as a bias of g·δ on x
    # and y (a tilt of 0.2 rad changes that by 0.2·g·δ, 0.01 m/s² at δ = 0.005 rad), in the bias prior.
    tilt_bias = (GRAVITY_MPS2 * p.misalignment_sigma_rad,) * 2 + (0.0,)
    bias_prior = tuple(float(math.hypot(m, s, t)) for m, s, t in zip(p.accel_bias_mean_mps2, p.accel_bias_sigma_mps2, tilt_bias))
    cam = config.plant_camera
    ekf = dataclasses.replace(
        config.ekf,
        # The calibration is estimated (states of the filter) from priors with the spreads' σ:
        # U(−a, a) has σ a/√3. The offset is known to be late by 0–t: the filter takes the middle,
        # with U(−t/2, t/2)'s σ.
        camera_time_offset_s=config.plant.camera_time_offset_s + spread.time_offset_max_s / 2.0,
        camera_time_offset_sigma_s=spread.time_offset_max_s / math.sqrt(12.0),
        camera_rotation_sigma_rad=spread.rotation_rad / math.sqrt(3.0),
        intrinsics_sigma_px=tuple(float(spread.intrinsics_ratio / math.sqrt(3.0) * x)
                                  for x in (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px)),
        # What the states do not take: the focal lengths' error as white pixel noise while their
        # estimates converge, and the camera's pan against the body, which no flight without turns
        # about another axis observes, on the reported heading.
        calibration_pixel_sigma_px=calibration_pixel_sigma_px(config),
        mount_heading_sigma_rad=mount_heading_sigma_rad(config),
        accel_bias_prior_mps2=bias_prior,
        # The unit's scale factors and gyro misalignment are states, from the plant's spreads.
        accel_scale_sigma=p.accel_scale_sigma,
        gyro_scale_sigma=p.gyro_scale_sigma,
        gyro_misalignment_sigma_rad=p.misalignment_sigma_rad,
    )
    filter_config = dataclasses.replace(config, camera=camera, ekf=ekf)
    sim_config = dataclasses.replace(config, plant=plant)
    draws = {
        "world": "real",
        "intrinsics_factors": [round(float(x), 5) for x in factors],  # fx, fy, cx, cy: filter / plant
        "camera_rotation_deg": [round(math.degrees(float(x)), 4) for x in rotation],
        "time_offset_error_s": round(offset_error_s, 5),
    }
    return World(filter_config, sim_config, True, draws)


SEED_MAX = 2**32 - 1  # the random streams take a seed of 32 bits (the navdata losses' is masked to them)


def check_plant_seed(seed: int) -> int:
    """``seed`` as a plant's seed (``--plant SEED``): an integer from 0 to :data:`SEED_MAX`.

    Raises:
        SimError: anything else.
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise SimError(f"--plant: expected a seed from 0 to {SEED_MAX}, got {seed!r}")
    return seed


def plant_world(config: Config, seed: int) -> World:
    """The world ``gcs serve --plant SEED`` flies: :func:`real_world` of ``seed`` with the
    simulator's seed (its scenario's textures, its IMU unit, its navdata losses) set to ``seed``
    too, as one ``gcs eval --seed SEED`` run has them. The station runs
    ``filter_config``; its simulated drone, ``sim_config`` with ``SimDrone(plant=True)``.

    Raises:
        SimError: a seed :func:`check_plant_seed` refuses.
    """
    seed = check_plant_seed(seed)
    config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, seed=seed))
    world = real_world(config, seed)
    return dataclasses.replace(world, draws={**world.draws, "seed": seed})


__all__ = ["DEPARTURES", "SEED_MAX", "World", "check_plant_seed", "plant_world", "calibration_pixel_sigma_px", "ideal_world", "mount_heading_sigma_rad", "parse_departures",
           "perturbed_camera", "real_world", "with_departures"]
