"""The pipeline on the simulated drone's real sensor stream (lock-step, through the codecs)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from gcs.config import Config
from gcs.messages import TakeOff
from gcs.pipeline import Pipeline
from gcs.sim.firmware import Lockstep, SimDrone


@pytest.fixture(scope="module")
def flight():
    """3 s of a take-off, as (frames, imu samples, states) in arrival order."""
    drone = SimDrone(Config(), "corridor", 0)
    lockstep = Lockstep(drone)
    lockstep.send(TakeOff())
    events = []
    for step in lockstep.run(3.0):
        if step.imu is not None:
            events.append(("imu", step.imu))
            events.append(("state", step.state))
        if step.frame is not None:
            events.append(("frame", step.frame))
    return drone, events


def test_every_frame_gives_vision_dead_reckoning_and_ekf(flight):
    drone, events = flight
    pipeline = Pipeline(Config(), target_corners_W=drone.world.target_corners_W)
    samples, state, snapshots = [], None, []
    for kind, item in events:
        if kind == "imu":
            samples.append(item)
        elif kind == "state":
            state = item
        else:
            snapshots.append(pipeline.process(item, samples, state))
            samples = []
    last = snapshots[-1]
    assert len(snapshots) >= 85
    assert last.flow.confidence >= 0 and len(last.flow.points_left) + len(last.flow.points_right) > 50
    assert last.laser.valid and last.laser.range_m == pytest.approx(1.59, rel=0.05)  # the wall ahead
    assert last.dead_reckoning is not None  # started at take-off
    assert last.ekf is not None and last.ekf.target_acquired
    np.testing.assert_allclose(last.ekf.p_B_in_W_m, last.state.truth.p_B_in_W_m, atol=0.1)
    assert pipeline.counters().frames_processed == len(snapshots)


def test_worker_thread_latest_frame_wins_and_uses_every_imu_sample(flight):
    _, events = flight
    done = []
    order = []
    pipeline = Pipeline(
        Config(),
        video_sinks=[lambda s: order.append(("video", s.frame.frame_number, s.ekf))],
        sinks=[lambda s: (order.append(("final", s.frame.frame_number, s.ekf)), done.append(s))],
    )
    pipeline.start()
    try:
        for kind, item in events:  # as fast as possible: the worker cannot keep up
            if kind == "imu":
                pipeline.feed_imu(item)
            elif kind == "state":
                pipeline.feed_state(item)
            else:
                pipeline.feed_frame(item)
        deadline = time.monotonic() + 30
        while pipeline.counters().frames_processed + pipeline.counters().frames_dropped < pipeline.counters().frames_in:
            assert time.monotonic() < deadline, pipeline.counters()
            time.sleep(0.05)
    finally:
        pipeline.stop()
    counters = pipeline.counters()
    frames = sum(1 for kind, _ in events if kind == "frame")
    assert counters.frames_in == frames
    assert counters.frames_dropped > 0  # fed faster than it runs: waiting frames were replaced
    assert counters.frames_processed + counters.frames_dropped == frames
    assert counters.imu_samples == sum(1 for kind, _ in events if kind == "imu") and counters.imu_dropped == 0
    numbers = [s.frame.frame_number for s in done]
    assert numbers == sorted(numbers)  # in order, never queued without bound
    # The video went out before the EKF ran on each frame; the final snapshot has the EKF.
    for k in range(0, len(order) - 1, 2):
        assert order[k][0] == "video" and order[k][2] is None
        assert order[k + 1][0] == "final" and order[k + 1][1] == order[k][1] and order[k + 1][2] is not None


def test_a_sink_that_raises_does_not_stop_the_pipeline(flight):
    _, events = flight
    good = []

    def broken(snapshot):
        raise RuntimeError("a broken viewer")

    pipeline = Pipeline(Config(), sinks=[broken, good.append])
    pipeline.start()
    try:
        frames = [item for kind, item in events if kind == "frame"][:5]
        for frame in frames:
            pipeline.feed_frame(frame)
            time.sleep(0.2)
        deadline = time.monotonic() + 10
        while len(good) < 2:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        pipeline.stop()
    assert pipeline.counters().errors == 0


def test_bottom_camera_frames_do_not_reach_the_ekf(flight):
    import dataclasses

    drone, events = flight
    pipeline = Pipeline(Config(), target_corners_W=drone.world.target_corners_W)
    frames = [item for kind, item in events if kind == "frame"][:3]
    front = pipeline.process(frames[0], [], None)
    bottom = pipeline.process(dataclasses.replace(frames[1], camera="bottom"), [], None)
    assert bottom.ekf is front.ekf  # the filter kept its last estimate: its model is the front camera's
    assert pipeline.process(frames[2], [], None).ekf is not front.ekf
