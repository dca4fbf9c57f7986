"""The plant outside its IMU: the camera's late clock and exposure, the navdata and video links' losses."""

import numpy as np
import pytest

from gcs.config import Config, PlantConfig
from gcs.geometry import euler_zyx_to_quat, quat_to_euler_zyx
from gcs.sim.firmware import TICK_S, Lockstep, SimDrone
from gcs.sim.plant import CameraExposure, NavdataLoss, PoseHistory, VideoLoss, motion_blur_kernel


def test_pose_history_interpolates_between_ticks_and_clamps():
    history = PoseHistory(0.02, TICK_S)
    for k in range(10):
        history.add(k * TICK_S, np.array([k * 0.01, 0.0, 1.0]), euler_zyx_to_quat(0.0, 0.0, k * 0.01))
    p, q = history.at(7.5 * TICK_S)
    np.testing.assert_allclose(p, [0.075, 0.0, 1.0], atol=1e-12)
    assert quat_to_euler_zyx(q)[2] == pytest.approx(0.075, abs=1e-6)
    oldest, _ = history.at(0.0)  # older than what is kept: the oldest kept pose
    assert oldest[0] == pytest.approx(0.01 * (10 - (int(np.ceil(0.02 / TICK_S)) + 2)))
    newest, _ = history.at(1.0)
    assert newest[0] == pytest.approx(0.09)
    with pytest.raises(IndexError):
        PoseHistory(0.02, TICK_S).at(0.0)


def test_navdata_losses_match_the_real_links_statistics():
    """73 s of navdata through the loss model against the real AR.Drone 2.0's WiFi capture: 198 Hz
    effective, inter-arrival median 5.2 ms (here 5.0: the grid, the jitter is not modelled), p99
    11.8 ms, max 39 ms, 10 gaps over 20 ms."""
    plant = PlantConfig()
    figures = []
    for seed in range(5):
        loss = NavdataLoss(plant, seed)
        times = np.array([k * TICK_S for k in range(1, int(73.0 / TICK_S) + 1) if not loss.loses(k * TICK_S, TICK_S)])
        gaps = np.diff(times)
        figures.append((len(times) / 73.0, np.percentile(gaps, 99), gaps.max(), int(np.sum(gaps > 0.0201)), loss.gaps))
    rates, p99s, maxes, long_gaps, bursts = map(np.array, zip(*figures))
    assert np.all((rates > 196.0) & (rates < 199.5))
    assert np.all((p99s >= 0.0099) & (p99s <= 0.0151))
    assert np.all(maxes <= 0.041) and maxes.max() > 0.03
    assert 4 <= np.median(long_gaps) <= 16  # ~10 in 73 s (Poisson)
    np.testing.assert_array_equal(long_gaps, bursts)  # every burst is a gap over 20 ms, nothing else is


def test_navdata_losses_are_deterministic_for_a_seed():
    def lost(seed):
        loss = NavdataLoss(PlantConfig(), seed)
        return [loss.loses(k * TICK_S, TICK_S) for k in range(4000)]

    assert lost(3) == lost(3) and lost(3) != lost(4)


def test_a_late_camera_clock_shows_the_pose_of_that_long_ago():
    """The plant's frame stamped t shows the body at t − offset, not the pose at t."""
    late = Config(plant=PlantConfig(camera_time_offset_s=0.025, exposure_s=0.0, exposure_gain_sigma=0.0))
    drone = SimDrone(late, "corridor", 0, plant=True)
    drone.dynamics.takeoff()
    poses = []
    for _ in range(300):  # take off, then turn: the pose changes from tick to tick
        if drone.ticks == 200:
            drone.dynamics.set_sticks(0.0, 0.0, 0.0, 1.0)
        drone.tick()
        poses.append((drone.t_s, drone.dynamics.p_B_in_W_m.copy(), drone.dynamics.q_WB.copy()))
    image = drone.render()[2].image
    t_s, p, q = poses[-6]
    assert t_s == pytest.approx(drone.t_s - 0.025)
    np.testing.assert_array_equal(image, drone.renderer.render(p, q, 0).image)
    now = drone.renderer.render(poses[-1][1], poses[-1][2], 0).image
    assert np.abs(image.astype(int) - now.astype(int)).mean() > 1.0


# --------------------------------------------------------------------------------------------
# The camera's exposure and the video link


def test_the_blur_is_a_line_along_the_image_motion_as_long_as_the_turn_during_the_exposure():
    assert motion_blur_kernel(np.zeros(3), 560.0, 560.0, 0.010) is None
    assert motion_blur_kernel(np.array([0.0, 0.05, 0.0]), 560.0, 560.0, 0.010) is None  # 0.28 px
    # A yaw of the front camera is a turn about its y axis: the image moves along x, 5.6 px in 10 ms.
    kernel = motion_blur_kernel(np.array([0.0, 1.0, 0.0]), 560.0, 560.0, 0.010)
    assert kernel.sum() == pytest.approx(1.0)
    rows, cols = np.nonzero(kernel > 1e-6)
    assert set(rows) == {kernel.shape[0] // 2}
    assert cols.max() - cols.min() == pytest.approx(5.6, abs=1.0)
    np.testing.assert_allclose(kernel, kernel[::-1, ::-1], atol=1e-6)  # the exposure is centred on the stamp
    pitch = motion_blur_kernel(np.array([2.0, 0.0, 0.0]), 560.0, 560.0, 0.010)
    rows, cols = np.nonzero(pitch > 1e-6)
    assert set(cols) == {pitch.shape[1] // 2} and rows.max() - rows.min() == pytest.approx(11.2, abs=1.0)


def _stripes() -> np.ndarray:
    image = np.zeros((360, 640, 3), np.uint8)
    image[:, ::16] = 255
    image[:, 1::16] = 255
    return image


def test_a_turning_camera_smears_its_frame_and_a_still_one_does_not():
    plant = PlantConfig(exposure_gain_sigma=0.0)
    exposure = CameraExposure(plant, Config().camera, seed=0)
    still = exposure.expose(_stripes(), 0.0, np.zeros(3))
    np.testing.assert_array_equal(still, _stripes())
    turning = exposure.expose(_stripes(), 1 / 30, np.array([0.0, 1.5, 0.0]))
    sharpness = np.abs(np.diff(turning[:, :, 1].astype(int), axis=1)).mean()
    assert sharpness < 0.5 * np.abs(np.diff(_stripes()[:, :, 1].astype(int), axis=1)).mean()
    np.testing.assert_array_equal(turning[1:], np.broadcast_to(turning[:1], turning[1:].shape))  # along x only


def test_the_auto_exposure_gain_wanders_by_its_sigma_and_is_the_seeds():
    plant = PlantConfig(exposure_s=0.0, exposure_gain_sigma=0.05, exposure_gain_tau_s=2.0)
    grey = np.full((8, 8, 3), 200, np.uint8)

    def gains(seed: int) -> np.ndarray:
        exposure = CameraExposure(plant, Config().camera, seed)
        return np.array([exposure.expose(grey, k / 30, np.zeros(3)).mean() / 200 for k in range(30 * 600)])

    g = gains(1)
    assert np.std(np.log(g)) == pytest.approx(0.05, rel=0.3)
    assert np.abs(np.diff(g)).max() < 0.05  # slow: a frame's step has σ 0.9 %
    np.testing.assert_array_equal(g[:100], gains(1)[:100])
    assert not np.array_equal(g[:100], gains(2)[:100])


def test_video_losses_take_p_frames_at_the_fraction_and_never_an_idr():
    loss = VideoLoss(PlantConfig(video_frame_loss_fraction=0.05), seed=0)
    lost = [loss.loses(keyframe=k % 15 == 0) for k in range(30_000)]
    assert not any(lost[::15])
    assert sum(lost) / (30_000 * 14 / 15) == pytest.approx(0.05, rel=0.1) and loss.lost == sum(lost)
    assert not any(VideoLoss(PlantConfig(video_frame_loss_fraction=0.0), 0).loses(False) for _ in range(1000))


@pytest.mark.slow
def test_a_plant_flight_loses_frames_the_station_skips_to_the_next_idr():
    """Lock-step through the real encoder and the station's decoder: the plant's lost P-frames are
    counted by the station, which skips to the next IDR and goes on decoding."""
    config = Config(plant=PlantConfig(video_frame_loss_fraction=0.05))
    lockstep = Lockstep(SimDrone(config, "corridor", 0, plant=True))
    frames = [step.frame for step in lockstep.run(6.0) if step.frame is not None]
    lost = lockstep.video_loss.lost
    health = lockstep.decoder.video_health(lockstep.drone.t_s)
    assert lost >= 3
    assert lost <= health.drops <= 14 * lost  # each loss costs the frames up to its GOP's end
    assert len(frames) + health.drops + lost == pytest.approx(6.0 * 30, abs=3)  # every frame accounted for
