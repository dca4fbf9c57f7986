"""The EKF's lifecycle on one scripted lock-step flight: ground, take-off, reset, blind, back, land, again."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs.config import Config
from gcs.geometry import R_BC, project, quat_to_rotation
from gcs.messages import EkfPhase, Hover, Land, Move, TakeOff
from gcs.sim.firmware import Lockstep, SimDrone
from gcs.slam.lifecycle import EkfLifecycle

pytestmark = pytest.mark.slow

# (name, seconds, command at the start, frames blanked, operator reset at the start)
SCRIPT = (
    ("ground", 2.0, None, False, True),
    ("take-off", 4.0, TakeOff(), False, False),
    ("turn away", 1.8, Move(yaw=-0.5), False, False),
    ("hover away", 0.5, Hover(), False, False),
    ("after reset", 1.5, None, False, True),
    ("blind", 1.5, None, True, False),
    ("after blind", 1.5, None, False, False),
    ("turn back", 1.8, Move(yaw=0.5), False, False),
    ("hover back", 1.5, Hover(), False, False),
    ("land", 5.0, Land(), False, False),
    ("again", 3.0, TakeOff(), False, False),
)


@dataclasses.dataclass
class Row:
    segment: str
    t_s: float
    snapshot: object
    truth_p: np.ndarray
    target_in_view: bool
    flight_state: str


def _target_in_view(config, truth, corners_W) -> bool:
    R_CW = (quat_to_rotation(truth.q_WB) @ R_BC).T
    p_C = (corners_W - truth.p_B_in_W_m) @ R_CW.T
    if np.any(p_C[:, 2] <= 0):
        return False
    uv = project(p_C, config.camera)
    return bool(np.all((uv >= 0) & (uv < (config.camera.width_px, config.camera.height_px))))


@pytest.fixture(scope="module")
def flight() -> list[Row]:
    config = Config()
    drone = SimDrone(config, "corridor", 0)
    lockstep = Lockstep(drone)
    life = EkfLifecycle(config, drone.world.target_corners_W)
    rows: list[Row] = []
    state = None
    for name, seconds, command, blind, reset in SCRIPT:
        if command is not None:
            lockstep.send(command)
        if reset:
            life.reset()
        for step in lockstep.run(seconds):
            if step.state is not None:
                state = step.state
                life.feed_state(step.state)
            if step.imu is not None:
                life.feed_imu(step.imu)
            if step.frame is None or state is None or state.truth is None:
                continue
            frame = dataclasses.replace(step.frame, image=np.full_like(step.frame.image, 128)) if blind else step.frame
            snapshot = life.feed_frame(frame)
            rows.append(Row(name, step.frame.t_s, snapshot, state.truth.p_B_in_W_m,
                            _target_in_view(config, state.truth, drone.world.target_corners_W), state.flight_state.value))
    return rows


def _segment(rows: list[Row], name: str) -> list[Row]:
    return [row for row in rows if row.segment == name]


def _error_m(row: Row) -> float:
    return float(np.linalg.norm(row.snapshot.p_B_in_W_m - row.truth_p))


def test_on_the_ground_the_filter_does_not_run(flight):
    assert all(row.snapshot is None for row in _segment(flight, "ground"))  # a reset there does nothing either


def test_take_off_acquires_the_target_and_tracks(flight):
    rows = _segment(flight, "take-off")
    assert rows[0].snapshot.phase == EkfPhase.ACQUIRING
    acquired = next(row for row in rows if row.snapshot.target_acquired)
    assert acquired.t_s - rows[0].t_s < 1.5
    assert acquired.snapshot.phase == EkfPhase.TRACKING
    assert max(_error_m(row) for row in rows) < 0.05


def test_a_reset_restarts_where_the_drone_is_and_tracks_again_without_the_target(flight):
    rows = _segment(flight, "after reset")
    assert not rows[0].target_in_view
    first = rows[0].snapshot
    assert first.phase == EkfPhase.RECOVERING and "reset by the operator" in first.phase_reason
    assert not first.target_acquired
    tracking = [row for row in rows if row.snapshot.phase == EkfPhase.TRACKING]
    assert tracking and tracking[0].t_s - rows[0].t_s < 1.0
    assert "without the target's scale" in tracking[0].snapshot.phase_reason
    assert max(_error_m(row) for row in rows) < 0.05


def test_a_blind_second_is_lost_and_recovered_without_wandering_off(flight):
    blind, after = _segment(flight, "blind"), _segment(flight, "after blind")
    lost = [row for row in blind + after if row.snapshot.phase == EkfPhase.RECOVERING]
    assert lost and "lost (no vision update" in lost[0].snapshot.phase_reason
    assert lost[0].t_s - blind[0].t_s == pytest.approx(Config().lifecycle.lost_after_s, abs=0.1)
    assert after[-1].snapshot.phase == EkfPhase.TRACKING
    assert max(_error_m(row) for row in blind + after) < 0.1


def test_the_target_back_in_view_re_initialises_within_two_seconds(flight):
    rows = _segment(flight, "turn back") + _segment(flight, "hover back")
    seen = next(row for row in rows if row.target_in_view)
    acquired = next(row for row in rows if row.snapshot.target_acquired)
    assert acquired.t_s - seen.t_s < 2.0
    assert "re-initialised from the known target" in acquired.snapshot.phase_reason
    assert max(_error_m(row) for row in rows if row.t_s >= acquired.t_s) < 0.05


def test_landing_stops_the_filter_and_the_next_take_off_starts_it_anew(flight):
    landed = [row for row in _segment(flight, "land") if row.flight_state == "landed"]
    assert landed and all(row.snapshot.phase == EkfPhase.ON_GROUND for row in landed)
    assert len({row.snapshot.t_s for row in landed}) == 1  # the last estimate, held: nothing runs
    again = _segment(flight, "again")
    assert again[0].snapshot.phase == EkfPhase.ACQUIRING
    assert again[-1].snapshot.target_acquired and again[-1].snapshot.phase == EkfPhase.TRACKING
    assert _error_m(again[-1]) < 0.05


def test_without_a_target_it_is_plain_vio_from_take_off():
    config = Config()
    drone = SimDrone(config, "corridor", 0)
    lockstep = Lockstep(drone)
    life = EkfLifecycle(config, None)
    lockstep.send(TakeOff())
    phases = []
    for step in lockstep.run(2.0):
        if step.state is not None:
            life.feed_state(step.state)
        if step.imu is not None:
            life.feed_imu(step.imu)
        if step.frame is not None:
            snapshot = life.feed_frame(step.frame)
            if snapshot is not None:
                phases.append((snapshot.phase, snapshot.phase_reason))
    assert phases[-1][0] == EkfPhase.TRACKING and "no known target" in phases[-1][1]
