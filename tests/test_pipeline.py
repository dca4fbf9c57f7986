"""The pipeline on the simulated drone's real sensor stream: lock-step, and real time with its workers."""

from __future__ import annotations

import dataclasses
import os
import signal
import time

import numpy as np
import pytest

from gcs.config import Config
from gcs.messages import EkfPhase, TakeOff
from gcs.pipeline import Pipeline
from gcs.sim.firmware import Lockstep, SimDrone


def _events(wait_s: float, flight_s: float) -> tuple[SimDrone, list[tuple[str, object]]]:
    """``wait_s`` on the ground, then a take-off and ``flight_s`` of hovering, as (kind, item) in
    arrival order."""
    drone = SimDrone(Config(), "corridor", 0)
    lockstep = Lockstep(drone)
    events: list[tuple[str, object]] = []
    for seconds, command in ((wait_s, None), (flight_s, TakeOff())):
        if command is not None:
            lockstep.send(command)
        for step in lockstep.run(seconds):
            if step.state is not None:
                events.append(("state", step.state))
            if step.imu is not None:
                events.append(("imu", step.imu))
            if step.frame is not None:
                events.append(("frame", step.frame))
    return drone, events


def _feed(pipeline: Pipeline, events) -> list:
    snapshots = []
    for kind, item in events:
        if kind == "state":
            pipeline.feed_state(item)
        elif kind == "imu":
            pipeline.feed_imu(item)
        else:
            snapshots.append(pipeline.feed_frame(item))
    return snapshots


@pytest.fixture(scope="module")
def flight():
    """1 s on the ground, then 3 s of a take-off (seconds of simulation, for the slow tests)."""
    return _events(1.0, 3.0)


@pytest.fixture(scope="module")
def landed():
    """0.2 s on the ground: a few frames."""
    return _events(0.2, 0.0)


@pytest.mark.slow
def test_lock_step_every_frame_gives_vision_dead_reckoning_and_ekf(flight):
    drone, events = flight
    pipeline = Pipeline(Config(), target_corners_W=drone.world.target_corners_W)
    snapshots = _feed(pipeline, events)
    assert all(s is not None for s in snapshots) and len(snapshots) >= 115
    grounded = [s for s in snapshots if s.state.flight_state.value == "landed"]
    assert grounded and all(s.ekf is None and s.dead_reckoning is None for s in grounded)
    last = snapshots[-1]
    assert len(last.flow.points_left) + len(last.flow.points_right) > 50
    assert last.laser.valid and last.laser.range_m == pytest.approx(1.59, rel=0.05)  # the wall ahead
    assert last.dead_reckoning is not None  # started at take-off
    assert last.ekf.target_acquired and last.ekf.phase == EkfPhase.TRACKING
    np.testing.assert_allclose(last.ekf.p_B_in_W_m, last.state.truth.p_B_in_W_m, atol=0.05)
    assert last.state.t_s <= last.t_s  # the drone state at the frame, not after it
    counters = pipeline.counters()
    assert counters.frames_processed == counters.estimator_frames == len(snapshots)
    assert last.vision_ms > 0 and last.estimator_ms > 0 and last.estimator_cpu_ms > 0


@pytest.mark.slow
def test_waiting_on_the_ground_does_not_lose_the_ekf():
    """20 s landed, then a take-off: the filter has not run on the ground, so it has not drifted."""
    drone, events = _events(20.0, 3.0)
    pipeline = Pipeline(Config(), target_corners_W=drone.world.target_corners_W)
    last = _feed(pipeline, events)[-1]
    assert last.ekf.target_acquired and last.ekf.status == "ok"
    np.testing.assert_allclose(last.ekf.p_B_in_W_m, last.state.truth.p_B_in_W_m, atol=0.05)
    assert np.sqrt(np.max(np.diag(last.ekf.pose_covariance)[:3])) < 0.05


@pytest.mark.slow
def test_real_time_drops_frames_but_integrates_every_imu_sample_in_order(flight):
    """Fed as fast as possible, the workers cannot keep up: waiting frames are replaced, yet dead
    reckoning ends where lock-step's does on the same last frame, so no IMU sample was lost."""
    drone, events = flight
    reference = _feed(Pipeline(Config(), target_corners_W=drone.world.target_corners_W), events)[-1]
    order, done = [], []
    pipeline = Pipeline(
        Config(), target_corners_W=drone.world.target_corners_W, realtime=True,
        video_sinks=[lambda s: order.append(("video", s.frame.frame_number, s.ekf))],
        sinks=[lambda s: (order.append(("final", s.frame.frame_number, s.ekf)), done.append(s))],
    )
    pipeline.start()
    try:
        assert pipeline.estimator_pid not in (None, os.getpid())
        for snapshot in _feed(pipeline, events):
            assert snapshot is None  # queued, not processed in the caller's thread
        frames = sum(1 for kind, _ in events if kind == "frame")
        deadline = time.monotonic() + 60
        while not done or done[-1].frame.frame_number != reference.frame.frame_number:
            assert time.monotonic() < deadline, pipeline.counters()
            time.sleep(0.05)
    finally:
        pipeline.stop()
    counters = pipeline.counters()
    assert counters.frames_in == frames
    assert counters.frames_dropped > 0  # fed faster than it runs: waiting frames were replaced
    assert counters.frames_processed + counters.frames_dropped == frames
    assert counters.estimator_frames + counters.estimator_skipped == counters.frames_processed
    assert counters.imu_samples == sum(1 for kind, _ in events if kind == "imu") and counters.imu_dropped == 0
    last = done[-1]
    np.testing.assert_allclose(last.dead_reckoning.p_B_in_W_m, reference.dead_reckoning.p_B_in_W_m, atol=1e-9)
    np.testing.assert_allclose(last.dead_reckoning.q_WB, reference.dead_reckoning.q_WB, atol=1e-12)
    numbers = [s.frame.frame_number for s in done]
    assert numbers == sorted(numbers)
    # The video of each frame went out before its estimate; the final snapshot has the estimators'.
    seen = {number for kind, number, _ in order if kind == "video"}
    assert all(kind == "video" or number in seen for kind, number, _ in order)
    assert all(ekf is None for kind, _, ekf in order if kind == "video")


@pytest.mark.slow
def test_a_killed_estimator_process_is_started_again(flight):
    drone, events = flight
    frames = [item for kind, item in events if kind == "frame"]
    done = []
    pipeline = Pipeline(Config(), sinks=[done.append], realtime=True)
    pipeline.start()
    try:
        pipeline.feed_frame(frames[0])
        deadline = time.monotonic() + 30
        while not done:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        first = pipeline.estimator_pid
        os.kill(first, signal.SIGKILL)
        time.sleep(0.5)
        for frame in frames[1:6]:
            pipeline.feed_frame(frame)
            time.sleep(0.3)
        deadline = time.monotonic() + 60
        while len(done) < 3:
            assert time.monotonic() < deadline, pipeline.counters()
            pipeline.feed_frame(frames[7])
            time.sleep(0.2)
    finally:
        pipeline.stop()
    counters = pipeline.counters()
    assert counters.estimator_restarts == 1 and counters.estimator_errors >= 1
    assert pipeline.estimator_pid is None  # stopped with the pipeline


def test_a_sink_that_raises_does_not_stop_the_pipeline(landed):
    _, events = landed
    good = []

    def broken(snapshot):
        raise RuntimeError("a broken viewer")

    pipeline = Pipeline(Config(), sinks=[broken, good.append], video_sinks=[broken])
    for frame in [item for kind, item in events if kind == "frame"][:3]:
        pipeline.feed_frame(frame)
    assert len(good) == 3 and pipeline.counters().errors == 0


@pytest.mark.slow
def test_bottom_camera_frames_do_not_reach_the_ekf(flight):
    drone, events = flight
    pipeline = Pipeline(Config(), target_corners_W=drone.world.target_corners_W)
    snapshots = _feed(pipeline, events[:-1])
    frame = next(item for kind, item in reversed(events) if kind == "frame")
    bottom = pipeline.feed_frame(dataclasses.replace(frame, camera="bottom"))
    assert bottom.ekf.t_s == snapshots[-1].ekf.t_s  # the filter kept its estimate: its model is the front camera's


def test_a_realtime_pipeline_is_started_and_a_lock_step_one_is_not():
    with pytest.raises(RuntimeError, match="lock-step"):
        Pipeline(Config()).start()
