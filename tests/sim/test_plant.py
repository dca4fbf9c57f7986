"""The plant outside its IMU: the camera's late clock and the navdata link's losses."""

import numpy as np
import pytest

from gcs.config import Config, PlantConfig
from gcs.geometry import euler_zyx_to_quat, quat_to_euler_zyx
from gcs.sim.firmware import TICK_S, SimDrone
from gcs.sim.plant import NavdataLoss, PoseHistory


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
    late = Config(plant=PlantConfig(camera_time_offset_s=0.025))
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
