"""The autopilot in closed loop, in lock-step through the station's pipeline: the failsafes
(navdata cut, the operator taking over, EMERGENCY) and ``gcs eval --autopilot`` itself."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json

import pytest

from gcs.cli import main
from gcs.config import Config
from gcs.errors import EvalError
from gcs.eval.autopilot import fly_autopilot, fly_track, parse_sensors, summarize_flights
from gcs.messages import Emergency, FlightState, Hover, Land, Move
from gcs.nav.autopilot import NavState

# searching from ~4 s on: the acquisition's wait cut short (no EKF in these runs, so no target)
QUICK = dataclasses.replace(Config(), nav=dataclasses.replace(Config().nav, acquire_max_s=1.0))
CUT_S = 6.0


@pytest.mark.slow
def test_navdata_cut_in_flight_hovers_within_half_a_second_and_lands_by_three():
    result, ticks = fly_track(QUICK, "corridor", 0, CUT_S + 6.0, estimate=False, cut_navdata_s=CUT_S)
    before = [status.state for t, _, status, *_ in ticks if t < CUT_S]
    assert before[-1] in (NavState.SEARCH, NavState.FOLLOW_CORRIDOR, NavState.AVOID), before[-1]
    sent = [(t, command) for t, command, *_ in ticks if command is not None and t >= CUT_S]
    hover_s = next(t for t, command in sent if isinstance(command, Hover))
    land_s = next(t for t, command in sent if isinstance(command, Land))
    assert hover_s - CUT_S <= 0.5 + QUICK.nav.control_period_s, hover_s - CUT_S
    assert land_s - CUT_S <= 3.0 + QUICK.nav.control_period_s, land_s - CUT_S
    between = [command for t, command in sent if hover_s < t < land_s]
    assert between == [], between  # hovering: no sticks on stale navdata
    assert [c for t, c in sent if t > land_s] == []
    assert not result["collision"]
    final = ticks[-1][3]  # the truth: the drone came down
    assert final.p_B_in_W_m[2] < 0.2, final.p_B_in_W_m
    assert any(t["to"] == "failsafe" and "navdata silent" in t["reason"] for t in result["transitions"])


@pytest.mark.slow
def test_the_operator_takes_over_at_once_and_emergency_cuts_the_motors():
    move_s, emergency_s = 7.0, 9.0
    result, ticks = fly_track(QUICK, "corridor", 0, 12.0, estimate=False,
                              operator=[(move_s, Move(yaw=0.2)), (emergency_s, Emergency())])
    assert any(command is not None for t, command, *_ in ticks if 4.0 < t < move_s)  # it was flying
    after = [(t, command, status) for t, command, status, *_ in ticks if t >= move_s]
    assert after[0][0] - move_s <= QUICK.nav.control_period_s  # the next tick is within one period...
    assert after[0][2].mode == "manual" and after[0][2].state == NavState.MANUAL  # ...and already manual
    assert all(command is None for _, command, _ in after)  # the autopilot sends nothing more
    assert "the operator took over" in after[0][2].reason
    late = [(truth, state) for t, _, _, truth, _, state in ticks if t > emergency_s + 1.0]
    assert all(state.flight_state == FlightState.EMERGENCY for _, state in late)
    assert late[-1][0].p_B_in_W_m[2] < 0.1  # motors cut: on the floor


@pytest.mark.slow
def test_gcs_eval_autopilot_reports_a_flight_as_json():
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(["eval", "--autopilot", "--scenario", "corridor", "--seed", "1", "--duration", "6", "--json"])
    assert code == 0
    report = json.loads(stdout.getvalue())
    for key in ("collision", "distance_m", "mean_speed_mps", "min_clearance_m", "time_in_state_s", "transitions", "ekf"):
        assert key in report, key
    first = report["transitions"][0]
    assert (first["from"], first["to"], first["reason"]) == ("manual", "take_off", "engaged on the ground")
    assert report["time_in_state_s"]["take_off"] > 0 and report["transitions"][1]["from"] == "take_off"
    assert report["ekf"] is not None and "drift_percent" in report["ekf"]


def test_bad_arguments_are_refused_before_anything_flies():
    with pytest.raises(EvalError, match="duration"):
        fly_autopilot(Config(), "corridor", 0, 0.0)
    with pytest.raises(EvalError, match="--sensors"):
        parse_sensors("sonar")
    assert parse_sensors("both") == [True, False] and parse_sensors("flow") == [False]
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(["eval", "--autopilot", "--scenario", "nowhere"]) == 2
    assert "unknown" in err.getvalue()


def test_ray_is_asked_for_by_name_only():
    """Without Ray installed, --ray says how to get it; the default path never imports it."""
    import importlib.util  # noqa: PLC0415

    if importlib.util.find_spec("ray") is not None:
        pytest.skip("Ray is installed here")
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(["eval", "--autopilot", "--ray", "--scenario", "corridor", "--seed", "0-1", "--duration", "1"]) == 2
    assert "pip install 'gcs[ray]'" in err.getvalue()


def test_the_summary_counts_collisions_and_speed_per_sensor_set_and_scenario():
    runs = [{"scenario": "corridor", "laser": True, "collision": False, "mean_speed_mps": 0.6, "distance_m": 60.0},
            {"scenario": "dead_end", "laser": True, "collision": True, "mean_speed_mps": 0.4, "distance_m": 20.0},
            {"scenario": "corridor", "laser": False, "collision": False, "mean_speed_mps": 0.5, "distance_m": 50.0}]
    summary = summarize_flights(runs)
    assert summary["flow+laser"]["no_collision_percent"] == 50.0
    assert summary["flow+laser"]["mean_speed_mps"] == pytest.approx(0.5)
    assert summary["flow+laser"]["per_scenario"]["dead_end"]["collisions"] == 1
    assert summary["flow"]["flights"] == 1 and summary["flow"]["no_collision_percent"] == 100.0
