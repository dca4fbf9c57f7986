"""The real-drone world: the plant's and the filter's configs apart, calibration drawn per seed."""

import dataclasses
import math

import numpy as np
import pytest

from gcs.config import CameraConfig, Config, ImuConfig, PlantConfig, from_dict
from gcs.errors import EvalError
from gcs.sim.perturb import ideal_world, parse_departures, perturbed_camera, real_world, with_departures
from gcs.geometry import camera_mount, quat_to_rotvec, rotation_to_quat
from gcs.sim.firmware import Lockstep, SimDrone, VideoEncoder
from gcs.sim.plant import CameraExposure


def test_the_plant_and_the_filters_model_are_separate_objects():
    config = Config()
    assert config.plant_camera is not config.camera and config.plant is not config.imu
    changed = dataclasses.replace(config, camera=dataclasses.replace(config.camera, fx_px=400.0),
                                  imu=dataclasses.replace(config.imu, accel_turn_on_bias=1.0))
    assert changed.plant_camera == config.plant_camera and changed.plant == config.plant
    other = dataclasses.replace(config, plant_camera=dataclasses.replace(config.plant_camera, cx_px=300.0),
                                plant=dataclasses.replace(config.plant, accel_scale_sigma=0.1))
    assert other.camera == config.camera and other.imu == config.imu and other.ekf == config.ekf
    # and from a TOML file alike: one section leaves the other
    loaded = from_dict({"plant_camera": {"fx_px": 350.0}, "imu": {"gyro_turn_on_bias": 0.01}})
    assert loaded.camera.fx_px == config.camera.fx_px and loaded.plant_camera.fx_px == 350.0
    assert loaded.plant == config.plant and loaded.imu.gyro_turn_on_bias == 0.01


def test_the_simulated_drone_is_built_from_the_plant_and_the_ideal_one_from_the_filters_model():
    config = dataclasses.replace(Config(), camera=CameraConfig(fx_px=300.0), imu=ImuConfig(accel_turn_on_bias=0.0))
    real = SimDrone(config, "corridor", 0, plant=True)
    assert real.renderer.camera == config.plant_camera and real.renderer.camera.fx_px != 300.0
    assert real.imu.unit.accel_bias_mps2[2] < -0.2  # the real drone's low z reading
    ideal = SimDrone(config, "corridor", 0)
    assert ideal.renderer.camera.fx_px == 300.0 and not np.any(ideal.imu.unit.accel_bias_mps2)
    # only the real drone's navdata crosses a lossy link
    assert Lockstep(real, video=False).navdata_loss is not None
    assert Lockstep(ideal, video=False).navdata_loss is None


def test_real_world_draws_stay_in_their_spread_and_repeat_for_a_seed():
    config = Config()
    spread = config.calibration_spread
    offsets, angles = [], []
    for seed in range(50):
        world = real_world(config, seed)
        assert world.real and world == real_world(config, seed)
        d = world.draws
        assert all(abs(f - 1.0) <= spread.intrinsics_ratio for f in d["intrinsics_factors"])
        assert all(abs(math.radians(a)) <= spread.rotation_rad for a in d["camera_rotation_deg"])
        assert 0.0 <= d["time_offset_error_s"] <= spread.time_offset_max_s
        f, p = world.filter_config, world.sim_config
        assert f.camera.fx_px == pytest.approx(config.plant_camera.fx_px * d["intrinsics_factors"][0], rel=1e-4)
        assert f.camera.p_C_in_B_m == config.plant_camera.p_C_in_B_m  # the lever is not drawn
        assert p.plant.camera_time_offset_s == pytest.approx(d["time_offset_error_s"], abs=1e-5)  # reported rounded
        assert p.camera == config.camera and p.plant_camera == config.plant_camera  # the plant's camera is the plant's
        # the filter is told the spreads, never the draws
        assert f.ekf.camera_time_offset_s == pytest.approx(spread.time_offset_max_s / 2)
        # and estimates the calibration from priors of theirs (uniform spreads: σ = half width / √3)
        assert f.ekf.camera_time_offset_sigma_s == pytest.approx(spread.time_offset_max_s / math.sqrt(12))
        assert f.ekf.camera_rotation_sigma_rad == pytest.approx(spread.rotation_rad / math.sqrt(3))
        assert f.ekf.intrinsics_sigma_px[0] == pytest.approx(spread.intrinsics_ratio / math.sqrt(3) * config.plant_camera.fx_px)
        # and covers what the states do not take
        assert f.ekf.calibration_pixel_sigma_px > 0 and f.ekf.mount_heading_sigma_rad > 0
        assert f.ekf.accel_bias_prior_mps2[2] > abs(config.plant.accel_bias_mean_mps2[2])
        offsets.append(d["time_offset_error_s"])
        angles.append(d["camera_rotation_deg"])
    assert np.std(offsets) > 0.005 and np.ptp(np.array(angles)) > 0.5  # they are draws
    assert real_world(config, 1).draws != real_world(config, 2).draws


def test_the_heading_the_filter_covers_is_the_mounts_pan_and_cxs_error_only():
    config = Config()
    spread, cam = config.calibration_spread, config.plant_camera
    pan = math.hypot(spread.rotation_rad, spread.intrinsics_ratio * cam.cx_px / cam.fx_px) / math.sqrt(3)
    assert real_world(config, 0).filter_config.ekf.mount_heading_sigma_rad == pytest.approx(pan)
    # no spread told, nothing covered; only the mount's: its pan alone
    assert real_world(with_departures(config, set()), 0).filter_config.ekf.mount_heading_sigma_rad == 0.0
    mount_only = real_world(with_departures(config, {"mount"}), 0).filter_config.ekf
    assert mount_only.mount_heading_sigma_rad == pytest.approx(spread.rotation_rad / math.sqrt(3))
    assert ideal_world(config).filter_config.ekf.mount_heading_sigma_rad == 0.0


def test_perturbed_camera_turns_the_mount_in_the_cameras_frame():
    camera = CameraConfig()
    turned = perturbed_camera(camera, np.ones(4), np.array([0.0, 0.0, 0.01]))
    R_BC, _ = camera_mount(camera)
    R_new, _ = camera_mount(turned)
    np.testing.assert_allclose(quat_to_rotvec(rotation_to_quat(R_BC.T @ R_new)), [0.0, 0.0, 0.01], atol=1e-12)
    assert turned.fx_px == camera.fx_px


def test_the_ideal_world_is_the_filters_model():
    config = Config()
    world = ideal_world(config)
    assert not world.real and world.filter_config is config and world.sim_config is config
    assert world.draws == {"world": "ideal"}
    e = world.filter_config.ekf  # the IMU taken as exact: its calibration states stay out of the filter
    assert e.accel_scale_sigma == e.gyro_scale_sigma == e.gyro_misalignment_sigma_rad == 0.0


def test_the_filter_estimates_the_imus_scale_and_axes_from_the_plants_spreads():
    config = Config()
    plant = config.plant
    e = real_world(config, 3).filter_config.ekf
    assert (e.accel_scale_sigma, e.gyro_scale_sigma, e.gyro_misalignment_sigma_rad) == (
        plant.accel_scale_sigma, plant.gyro_scale_sigma, plant.misalignment_sigma_rad)
    # the accelerometer's misalignment is in the bias prior: g·δ on x and y, nothing on z
    tilt = 9.80665 * plant.misalignment_sigma_rad
    assert e.accel_bias_prior_mps2[0] == pytest.approx(math.hypot(plant.accel_bias_sigma_mps2[0], tilt))
    assert e.accel_bias_prior_mps2[2] == pytest.approx(math.hypot(plant.accel_bias_mean_mps2[2], plant.accel_bias_sigma_mps2[2]))
    # a plant flown without them tells the filter so: nothing to estimate
    bare = real_world(with_departures(config, parse_departures("imu_bias,mount")), 3).filter_config.ekf
    assert bare.accel_scale_sigma == bare.gyro_scale_sigma == bare.gyro_misalignment_sigma_rad == 0.0


def test_a_plant_config_is_checked_like_any_section():
    from gcs.errors import ConfigError

    with pytest.raises(ConfigError, match="plant"):
        from_dict({"plant": {"accel_bias_mean_mps2": [0.0, 0.0]}})
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict({"plant": {"accel_bias": 1.0}})
    assert from_dict({"plant": {"navdata_loss_fraction": 0}}).plant.navdata_loss_fraction == 0.0
    assert PlantConfig().accel_bias_mean_mps2[2] < 0


def test_ideal_is_refused_where_there_is_no_plant_to_choose(capsys):
    from gcs.cli import main

    assert main(["eval", "--ideal", "--euroc", "/nonexistent"]) == 2
    assert "--ideal is for simulated flights" in capsys.readouterr().err
    assert main(["eval", "--ideal", "--live", "--departures", "mount"]) == 2
    assert "--departures is for flights of the real-drone plant" in capsys.readouterr().err
    assert main(["eval", "corridor", "--ideal"]) == 2
    assert "--ideal" in capsys.readouterr().err


def test_each_departure_can_fly_alone_and_the_others_are_the_filters_model():
    config = Config()
    none = with_departures(config, parse_departures("none"))
    assert none.plant.accel_bias_mean_mps2 == (0.0, 0.0, 0.0) and none.plant.accel_scale_sigma == 0.0
    assert none.plant.navdata_loss_fraction == 0.0 and none.plant.navdata_gap_rate_per_s == 0.0
    assert none.plant_camera.p_C_in_B_m == config.camera.p_C_in_B_m
    # the video as the ideal drone's: the same stream from the same pictures, nothing blurred, dimmed or lost
    image = np.random.default_rng(0).integers(0, 255, (360, 640, 3), dtype=np.uint8)
    assert (VideoEncoder(config, none.plant, 0).encode(0.0, 0, image)
            == VideoEncoder(config).encode(0.0, 0, image))
    exposed = CameraExposure(none.plant, config.camera, 0).expose(image, 0.0, np.array([0.0, 2.0, 0.0]))
    np.testing.assert_array_equal(exposed, image)
    world = real_world(none, 0)
    assert world.draws["intrinsics_factors"] == [1.0] * 4 and world.draws["time_offset_error_s"] == 0.0
    assert with_departures(config, parse_departures("all")) == config  # every departure: the real drone as it is
    # one departure alone draws what it draws with all the others (the seed's own random streams)
    alone = real_world(with_departures(config, parse_departures("time_offset")), 3).draws
    assert alone["time_offset_error_s"] == real_world(config, 3).draws["time_offset_error_s"] > 0
    assert alone["camera_rotation_deg"] == [0.0, 0.0, 0.0]
    with pytest.raises(EvalError, match="imu_bias"):
        parse_departures("time_offset,bias")
    assert parse_departures(" mount, lever ") == {"mount", "lever"}


@pytest.mark.slow
def test_the_filter_finds_the_cameras_late_clock_in_flight():
    """The camera–IMU time offset is a state: flown with only that departure (corridor seed 0, its
    clock 27.5 ms late; the filter's prior 15 ± 8.7 ms), the estimate ends near the truth and far
    more certain than its prior."""
    from gcs.eval.run import fly

    run = fly(with_departures(Config(), parse_departures("time_offset")), "corridor", 0, 15.0, ideal=False)
    d = run.draws
    truth, estimate, sigma = d["time_offset_error_s"], d["time_offset_estimate_s"], d["time_offset_estimate_sigma_s"]
    assert truth > 0.02
    assert sigma < 0.03 / math.sqrt(12.0) / 3.0
    assert abs(estimate - truth) < max(3.0 * sigma, 0.002)
