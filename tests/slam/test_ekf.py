"""The EKF manager under hostile input, and on a short simulated flight against dead reckoning."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs.config import Config
from gcs.errors import SlamError
from gcs.geometry import quat_conjugate, quat_multiply, quat_to_rotvec
from gcs.inertial import GRAVITY_MPS2, DeadReckoning
from gcs.messages import EkfSnapshot, Frame, Hover, ImuSample, Move, TakeOff
from gcs.slam import Ekf

AT_REST = np.array([0.0, 0.0, GRAVITY_MPS2])
IMU_DT = 0.005


def textured_image(seed: int = 0) -> np.ndarray:
    """(360, 640, 3) uint8: random blocks, plenty of Shi–Tomasi corners."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, size=(18, 32), dtype=np.uint8)
    grey = np.kron(blocks, np.ones((20, 20), dtype=np.uint8))
    return np.repeat(grey[:, :, None], 3, axis=2)


def assert_finite(snapshot: EkfSnapshot) -> None:
    for field in dataclasses.fields(snapshot):
        value = getattr(snapshot, field.name)
        if isinstance(value, np.ndarray) and value.dtype.kind == "f":
            assert np.all(np.isfinite(value)), field.name
    assert abs(np.linalg.norm(snapshot.q_WB) - 1.0) < 1e-9
    np.testing.assert_allclose(snapshot.pose_covariance, snapshot.pose_covariance.T, atol=1e-15)


def run_static(ekf: Ekf, image: np.ndarray, seconds: float, gyro=np.zeros(3), t0: float = 0.0,
               frame_every: int = 7) -> list[EkfSnapshot]:
    """IMU at 200 Hz at rest (with ``gyro``), a frame of ``image`` every ``frame_every`` samples."""
    snapshots = []
    for k in range(1, int(round(seconds / IMU_DT)) + 1):
        t = t0 + k * IMU_DT
        ekf.feed_imu(ImuSample(t, AT_REST.copy(), np.asarray(gyro, dtype=float)))
        if k % frame_every == 0:
            snapshots.append(ekf.feed_frame(Frame(t, image, k)))
    return snapshots


def test_a_static_textured_view_is_tracked_and_holds_the_pose():
    ekf = Ekf(Config())
    snapshots = run_static(ekf, textured_image(), 2.0)
    last = snapshots[-1]
    assert last.vision_ok and last.status == "ok"
    assert last.n_matched >= 10 and len(last.feature_ids) <= Config().ekf.max_features
    assert np.linalg.norm(last.p_B_in_W_m) < 0.05
    for snapshot in snapshots:
        assert_finite(snapshot)


def test_a_featureless_wall_degrades_to_propagation_and_the_covariance_grows():
    ekf = Ekf(Config())
    grey = np.full((360, 640, 3), 128, dtype=np.uint8)
    snapshots = run_static(ekf, grey, 3.0)
    assert all(not s.vision_ok and s.status == "lost" for s in snapshots)
    assert all(len(s.feature_ids) == 0 for s in snapshots)
    traces = [np.trace(s.pose_covariance[:3, :3]) for s in snapshots]
    assert np.all(np.diff(traces) > 0)
    for snapshot in snapshots:
        assert_finite(snapshot)


def test_features_are_lost_then_the_wall_goes_blank():
    ekf = Ekf(Config())
    before = run_static(ekf, textured_image(), 1.0)[-1]
    after = run_static(ekf, np.zeros((360, 640, 3), np.uint8), 1.0, t0=1.0)
    assert after[-1].status == "lost" and len(after[-1].feature_ids) == 0
    assert sum(s.n_deleted for s in after) == len(before.feature_ids) > 0
    confidence = [s.feature_confidence.max() for s in after if len(s.feature_ids)]
    assert np.all(np.diff(confidence) < 0)  # down on every miss until deleted
    for snapshot in after:
        assert_finite(snapshot)


def test_fast_rotation_stays_finite():
    ekf = Ekf(Config())
    snapshots = run_static(ekf, textured_image(), 0.5)
    snapshots += run_static(ekf, textured_image(1), 1.0, gyro=[3.0, -20.0, 30.0], t0=0.5)
    for snapshot in snapshots:
        assert_finite(snapshot)


def test_imu_gaps_lost_frames_and_corrupt_samples_are_survived_and_counted():
    ekf = Ekf(Config())
    run_static(ekf, textured_image(), 0.5)
    sigma_before = np.trace(ekf.snapshot().pose_covariance)
    bad = [
        ImuSample(0.6, np.array([np.nan, 0.0, 9.8]), np.zeros(3)),
        ImuSample(0.6, AT_REST, np.array([0.0, np.inf, 0.0])),
        ImuSample(0.6, np.array([1e6, 0.0, 0.0]), np.zeros(3)),
        ImuSample(0.1, AT_REST, np.zeros(3)),  # out of order
        ImuSample(float("nan"), AT_REST, np.zeros(3)),
        ImuSample(0.6, np.zeros(2), np.zeros(3)),
    ]
    for sample in bad:
        ekf.feed_imu(sample)
    # a 3 s gap in the IMU and no frames either, then a frame far in the future
    snapshots = run_static(ekf, textured_image(), 0.5, t0=3.5)
    late = ekf.feed_frame(Frame(60.0, textured_image(), 9999))
    assert late.imu_dropped == len(bad)
    assert np.trace(snapshots[0].pose_covariance) > sigma_before
    for snapshot in [*snapshots, late]:
        assert_finite(snapshot)


def test_unusable_frames_are_reported_not_raised():
    ekf = Ekf(Config())
    run_static(ekf, textured_image(), 0.2)
    for image in (np.zeros((10, 10, 3), np.uint8), np.zeros((360, 640, 3), np.float32), np.zeros((360, 640, 4), np.uint8)):
        snapshot = ekf.feed_frame(Frame(0.3, image, 1))
        assert snapshot.status == "bad_frame" and not snapshot.vision_ok
        assert_finite(snapshot)
    ekf.feed_frame(Frame(float("nan"), textured_image(), 2))
    assert_finite(ekf.snapshot())


def test_reset_starts_again_and_bad_targets_are_refused():
    ekf = Ekf(Config())
    run_static(ekf, textured_image(), 0.5)
    ekf.reset()
    assert ekf.snapshot() is None and ekf.state is None
    with pytest.raises(SlamError):
        ekf.init_target(np.zeros((4, 3)))
    with pytest.raises(SlamError):
        ekf.init_target(np.full((35, 3), np.nan))
    ekf.init_target(np.zeros((35, 3)))
    snapshot = run_static(ekf, textured_image(), 0.1)[-1]
    assert snapshot.status == "waiting_for_target" and not snapshot.target_acquired


def test_max_features_caps_the_map():
    config = Config()
    config = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, max_features=10, min_matched_features=7))
    snapshots = run_static(Ekf(config), textured_image(), 1.0)
    assert max(len(s.feature_ids) for s in snapshots) <= 10


@pytest.mark.slow
def test_natural_features_are_seeded_while_the_target_is_in_view():
    """The target's corners leave the view together: matured natural ones must be there by then."""
    from gcs.sim.firmware import Lockstep, SimDrone

    config = Config()
    drone = SimDrone(config, "corridor", 0)
    lockstep = Lockstep(drone)
    ekf = Ekf(config)
    ekf.init_target(drone.world.target_corners_W)
    lockstep.send(TakeOff())
    snapshot = None
    for step in lockstep.run(3.0):
        if step.imu is not None:
            ekf.feed_imu(step.imu)
        if step.frame is not None:
            snapshot = ekf.feed_frame(step.frame)
    n_target = int(snapshot.feature_is_target.sum())
    assert n_target == len(drone.world.target_corners_W)
    assert len(snapshot.feature_is_target) - n_target >= config.ekf.min_matched_features
    # Matured: inverse depths whose depth prior is taken out (converting to XYZ drops it too), with
    # the camera's calibration taken as known: its states' zero variances must not stop that.
    assert config.ekf.camera_time_offset_sigma_s == 0.0 and not any(config.ekf.intrinsics_sigma_px)
    inverse_depth = {int(i) for i, idp in zip(snapshot.feature_ids, snapshot.feature_inverse_depth) if idp}
    assert len(inverse_depth - set(ekf._state.S_ids)) >= 3  # 6 of 6 here; 0 if the zeros stopped it


@pytest.mark.slow
def test_short_flight_beats_dead_reckoning_with_a_plausible_nees():
    """Take off facing the target, turn right to the corridor, fly down it ~2 m."""
    from gcs.sim.firmware import Lockstep, SimDrone

    config = Config()
    drone = SimDrone(config, "corridor", 0)
    lockstep = Lockstep(drone)
    ekf, dead = Ekf(config), DeadReckoning()
    ekf.init_target(drone.world.target_corners_W)
    lockstep.send(TakeOff())
    errors, nees, dead_errors, statuses = [], [], [], []
    for seconds, command in [(3.0, None), (1.8, Move(yaw=-0.5)), (0.7, Hover()), (3.0, Move(pitch=0.4))]:
        if command is not None:
            lockstep.send(command)
        for step in lockstep.run(seconds):
            if step.imu is not None:
                if not dead.started:
                    dead.start(step.imu.t_s)
                dead.feed(step.imu)
                ekf.feed_imu(step.imu)
            if step.frame is None:
                continue
            snapshot = ekf.feed_frame(step.frame)
            assert_finite(snapshot)
            if step.state is None or step.state.truth is None:
                continue  # the link's CONFIG handshake has not asked for the truth yet
            truth = step.state.truth
            error = np.r_[truth.p_B_in_W_m - snapshot.p_B_in_W_m,
                          quat_to_rotvec(quat_multiply(truth.q_WB, quat_conjugate(snapshot.q_WB)))]
            errors.append(np.linalg.norm(error[:3]))
            nees.append(error @ np.linalg.solve(snapshot.pose_covariance, error))
            dead_errors.append(np.linalg.norm(truth.p_B_in_W_m - dead.estimate().p_B_in_W_m))
            statuses.append(snapshot.status)
    travelled = np.linalg.norm(drone.truth().p_B_in_W_m[:2])
    assert travelled > 1.5
    summary = (f"final {errors[-1]:.3f} m (dead reckoning {dead_errors[-1]:.2f} m), "
               f"rms {np.sqrt(np.mean(np.square(errors))):.3f} m, mean NEES {np.mean(nees):.1f}")
    assert "target_acquired" in statuses
    tracking = statuses[statuses.index("target_acquired"):]
    assert sum(s == "ok" for s in tracking) >= 0.95 * len(tracking)
    assert errors[-1] < 0.1 and errors[-1] < dead_errors[-1] / 20, summary
    assert np.sqrt(np.mean(np.square(errors))) < 0.05, summary
    # 6 dof: 6 is consistent; 0.5 and 20 are σ off by 3.5× and 1.8×. The filter is conservative
    # on purpose (EkfConfig.pixel_sigma_px also covers match errors that persist from frame to
    # frame); gcs eval's 20 runs measure how much.
    assert 0.5 < np.mean(nees) < 20.0, summary


def test_a_frame_far_ahead_of_the_imu_does_not_move_the_filter_clock():
    """A frame on another clock (or after the IMU stopped) must not make later samples look old."""
    from gcs.config import Config
    from gcs.messages import Frame, ImuSample
    from gcs.slam import Ekf

    ekf = Ekf(Config())
    at_rest = (np.array([0.0, 0.0, 9.80665]), np.zeros(3))
    for k in range(1, 41):
        ekf.feed_imu(ImuSample(k * 0.005, *at_rest))
    image = np.full((360, 640, 3), 128, np.uint8)
    assert ekf.feed_frame(Frame(1000.0, image, 0)).status == "bad_frame"
    for k in range(41, 81):
        ekf.feed_imu(ImuSample(k * 0.005, *at_rest))
    assert ekf.state.t_s == pytest.approx(0.4)
    after = ekf.feed_frame(Frame(0.4, image, 1))
    assert after.status != "bad_frame" and after.imu_dropped == 0


def track_with_a_moving_square(max_mean_residual_px: float, speed_px: float = 0.15,
                               seconds: float = 2.5) -> tuple[set[int], set[int], Ekf]:
    """A static camera over a static texture, with a textured square sliding right across it.

    Returns the ids of the features first seen on the square, those alive at the end, the filter.
    """
    import cv2

    config = Config()
    config = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, max_mean_residual_px=max_mean_residual_px))
    ekf = Ekf(config)
    background, square = textured_image(1), textured_image(2)[60:220, 60:220]
    on_square: set[int] = set()
    known: set[int] = set()
    for k in range(1, int(round(seconds / IMU_DT)) + 1):
        t = k * IMU_DT
        ekf.feed_imu(ImuSample(t, AT_REST.copy(), np.zeros(3)))
        if k % 7:
            continue
        x0 = 200.0 + speed_px * (k // 7)
        M = np.float32([[1, 0, x0], [0, 1, 100]])
        image = background.copy()
        inside = cv2.warpAffine(np.full(square.shape[:2], 255, np.uint8), M, (640, 360)) == 255
        image[inside] = cv2.warpAffine(square, M, (640, 360), flags=cv2.INTER_LINEAR)[inside]
        snapshot = ekf.feed_frame(Frame(t, image, k))
        assert_finite(snapshot)
        for f in ekf.state.features:
            if f.id not in known and f.view is not None:
                known.add(f.id)
                if x0 + 8 < f.view.uv[0] < x0 + 152 and 108 < f.view.uv[1] < 252:
                    on_square.add(f.id)
    return on_square, {f.id for f in ekf.state.features}, ekf


@pytest.mark.slow  # two EKF runs over seconds of frames
def test_a_feature_that_disagrees_with_the_map_is_deleted():
    """Features on a moving object match well (NCC) but keep a residual the static map cannot
    explain: their running mean residual deletes them; without that rule they stay and pull."""
    on_square, alive, ekf = track_with_a_moving_square(Config().ekf.max_mean_residual_px)
    assert len(on_square) >= 2
    assert not on_square & alive
    assert len(alive) >= 15 and np.linalg.norm(ekf.state.p_B_in_W_m) < 0.01
    on_square, alive, _ = track_with_a_moving_square(float("inf"))
    assert on_square & alive  # the rule is what deleted them


def _imu_only(ekf: Ekf, t0: float, seconds: float, accel=AT_REST) -> None:
    for k in range(1, int(round(seconds / IMU_DT)) + 1):
        ekf.feed_imu(ImuSample(t0 + k * IMU_DT, np.asarray(accel, dtype=float).copy(), np.zeros(3)))


def _position_sigma_m(ekf: Ekf) -> float:
    return float(np.sqrt(np.trace(ekf.state.P[:3, :3])))


def test_an_imu_gap_is_propagated_honestly_its_covariance_grown_not_a_manoeuvre_extrapolated():
    """One lost sample costs almost nothing; a gap of seconds grows σ to metres, and the last
    sample (here: 1 m/s² forward) is not integrated for the whole gap as if it had gone on.
    Each against the same span with every sample there."""
    pushing = AT_REST + np.array([1.0, 0.0, 0.0])
    results = {}
    for gap_s in (0.005, 0.3, 3.0):
        runs = []
        for lost in (False, True):
            ekf = Ekf(Config())
            _imu_only(ekf, 0.0, 0.5)  # at rest: the filter starts level
            _imu_only(ekf, 0.5, 0.2, pushing)
            p0, v0, t0 = ekf.state.p_B_in_W_m.copy(), ekf.state.v_B_in_W_mps.copy(), ekf.state.t_s
            if lost:  # only the first sample after the gap
                ekf.feed_imu(ImuSample(t0 + gap_s + IMU_DT, pushing.copy(), np.zeros(3)))
            else:
                _imu_only(ekf, t0, gap_s + IMU_DT, pushing)
            assert ekf.state.t_s == pytest.approx(t0 + gap_s + IMU_DT)
            runs.append((ekf.state.p_B_in_W_m - p0, ekf.state.v_B_in_W_mps - v0, _position_sigma_m(ekf)))
        results[gap_s] = runs
    (_, dv_all, sigma_all), (_, dv, sigma) = results[0.005]
    assert dv[0] == pytest.approx(dv_all[0], abs=1e-6) and sigma == pytest.approx(sigma_all, rel=1e-3)
    (_, dv_all, sigma_all), (_, dv, sigma) = results[0.3]
    assert dv[0] == pytest.approx(dv_all[0], abs=1e-3)  # a short gap: the held sample is the best guess
    assert sigma > sigma_all
    (dp_all, dv_all, sigma_all), (dp, dv, sigma) = results[3.0]
    # 0.5 s held (+0.5 m/s), then coasting: not the +3 m/s of holding 1 m/s² for 3 s.
    assert dv_all[0] == pytest.approx(3.005, abs=0.01)
    assert dv[0] == pytest.approx(0.505, abs=0.01)
    assert dp[0] < 0.5 * dp_all[0]
    assert 0.5 < sigma - sigma_all < 5.0, (sigma, sigma_all)
