"""``gcs eval`` end to end on short lock-step runs: sane figures, written plots, the pilot flies."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gcs.cli import main
from gcs.config import Config
from gcs.errors import EvalError, SimError
from gcs.eval import metrics
from gcs.eval.pilot import PilotConfig, cruise_speed_mps, start_placement
from gcs.eval.plots import ATTITUDE_FIGURES, POSITION_FIGURES
from gcs.eval.run import fly, parse_scenarios, parse_seeds
from gcs.eval.scoring import report
from gcs.geometry import quat_to_euler_zyx

from .conftest import EVAL_DEPARTURES, EVAL_SECONDS

KEYS = ("ate_rmse_m", "rpe_m", "drift_percent", "nees_mean")


@pytest.mark.slow
def test_json_has_the_issue_keys_and_sane_values(eval_cli_run):
    result, _, _ = eval_cli_run
    assert result["scenario"] == "corridor" and result["seed"] == 1
    assert result["duration_s"] == EVAL_SECONDS
    assert result["frames"] == pytest.approx(30 * EVAL_SECONDS, abs=2)
    # take-off to 1 m and a hover: about a metre travelled, all of it up
    assert 0.8 < result["distance_m"] < 1.5
    assert not result["collided"]
    imu = result["imu"]
    for key in KEYS:
        assert key in imu
    assert result["frames"] - 3 <= imu["samples"] <= result["frames"]  # from take-off on
    assert imu["ate_rmse_m"] > 0 and imu["rpe_m"] > 0 and imu["drift_percent"] > 0
    # IMU-only integrates a biased accelerometer: wrong by decimetres within seconds, not kilometres
    assert 0.05 < imu["final_error_m"] < 10.0
    assert imu["ate_rmse_se3_m"] <= imu["ate_rmse_m"] + 1e-9
    ekf = result["ekf"]
    for key in KEYS:
        assert ekf[key] is not None, key
    assert result["frames"] - 3 <= ekf["samples"] <= result["frames"]
    assert result["frames_in"] == result["frames_processed"] == result["frames_estimated"] >= result["frames"]
    assert ekf["ok_fraction_after_acquisition"] == 1.0 and ekf["restarts"] == 0
    assert set(ekf["phase_fraction"]) <= {"on_ground", "acquiring", "tracking"}
    assert ekf["target_acquired_s"] is not None and ekf["target_acquired_s"] < EVAL_SECONDS
    assert ekf["features_in_view_median"] > 0 and ekf["ms_per_frame_median"] > 0 and ekf["cpu_ms_per_frame_median"] > 0
    # the known target fixes the pose: the EKF must beat integrating the IMU alone
    assert ekf["ate_rmse_m"] < imu["ate_rmse_m"]
    assert ekf["final_error_m"] < imu["final_error_m"]
    assert ekf["nees_mean"] > 0 and len(ekf["nees_bounds95"]) == 2
    assert imu["nees_mean"] is None  # dead reckoning has no covariance


@pytest.mark.slow
def test_plots_are_written(eval_cli_run):
    result, _, plots = eval_cli_run
    names = [name for name, _, _ in POSITION_FIGURES + ATTITUDE_FIGURES]
    assert sorted(p.rsplit("/", 1)[-1] for p in result["plots"]) == sorted(names)
    for name in names:
        data = (plots / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert len(data) > 10_000, name  # axes, three curves and a legend, not an empty canvas


@pytest.mark.slow
def test_the_pilot_follows_the_free_path_out_of_the_start():
    run = fly(Config(), "l_turn", 0, 6.0, PilotConfig(hover_s=0.0))
    p = run.truth.p_B_in_W_m
    assert not run.collided
    assert p[-1, 1] < -0.6  # it turned right (clockwise) and went down the corridor towards −y
    assert abs(p[-1, 2] - 1.0) < 0.1  # at the take-off altitude
    yaw = math.degrees(quat_to_euler_zyx(run.truth.q_WB[-1])[2])
    assert -120 < yaw < -45  # facing down the corridor
    result = report(run)
    assert result["distance_m"] > 1.8
    assert np.all(run.imu.valid)


def test_the_true_start_is_drawn_from_the_filters_prior():
    """Across seeds the start's offset and yaw have the prior's spread, and nothing else: no tilt,
    no bias, a rotation about the vertical only. The same seed gives the same start."""
    e = Config().ekf
    draws = [start_placement(Config(), seed) for seed in range(2000)]
    t = np.array([d[1] for d in draws])
    yaw = np.array([quat_to_euler_zyx(d[2])[2] for d in draws])
    # 2000 draws: the sample std is within ±5 % of σ at ~3 standard errors, the mean within 0.1 σ
    np.testing.assert_allclose(t.std(axis=0), e.init_position_sigma_m, rtol=0.05)
    np.testing.assert_allclose(t.mean(axis=0), 0.0, atol=0.1 * e.init_position_sigma_m)
    assert yaw.std() == pytest.approx(e.init_yaw_sigma_rad, rel=0.05)
    assert abs(yaw.mean()) < 0.1 * e.init_yaw_sigma_rad
    for R, _, q in draws[:20]:
        np.testing.assert_allclose(R[2], [0.0, 0.0, 1.0], atol=1e-15)  # gravity stays along −z
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    R0, t0, q0 = start_placement(Config(), 7)
    R1, t1, q1 = start_placement(Config(), 7)
    assert np.array_equal(t0, t1) and np.array_equal(q0, q1)
    assert not np.array_equal(t0, start_placement(Config(), 8)[1])


@pytest.mark.slow
def test_the_truth_is_expressed_where_the_drone_was_put():
    """The simulator's drone starts at its origin, level, facing x: in W that is the drawn start."""
    R, t, q = start_placement(Config(), 3)
    run = fly(Config(), "corridor", 3, 0.3)
    np.testing.assert_allclose(run.truth.p_B_in_W_m[0, :2], t[:2], atol=1e-3)
    assert 0.0 <= run.truth.p_B_in_W_m[0, 2] - t[2] < 0.03  # the first frame with truth: just lifting off
    np.testing.assert_allclose(run.truth.q_WB[0], q, atol=1e-6)
    first = np.flatnonzero(run.imu.valid)[0]
    np.testing.assert_allclose(run.imu.p_B_in_W_m[first, :2], 0.0, atol=2e-3)  # the estimators start at W's origin


def test_cruise_speed_flies_the_path_once_within_limits():
    pilot = PilotConfig()
    # 60 s minus the 6 s lead-in for 18 m: 1/3 m/s, one way
    assert cruise_speed_mps(18.0, 60.0, pilot) == pytest.approx(1.0 / 3.0)
    assert cruise_speed_mps(100.0, 60.0, pilot) == pilot.max_cruise_mps
    assert cruise_speed_mps(3.0, 60.0, pilot) == pilot.min_cruise_mps  # short path: out and back
    assert cruise_speed_mps(18.0, 3.0, pilot) == pilot.max_cruise_mps  # all lead-in


def test_bad_arguments_are_specific():
    with pytest.raises(EvalError, match="positive"):
        fly(Config(), "corridor", 0, 0.0)
    with pytest.raises(SimError, match="unknown scenario"):
        fly(Config(), "moon", 0, 1.0)
    with pytest.raises(EvalError, match="wait"):
        fly(Config(), "corridor", 0, 1.0, wait_s=-1.0)
    for rate in (0.0, -5.0, math.nan):
        with pytest.raises(EvalError, match="frame rate"):
            fly(Config(), "corridor", 0, 1.0, frame_rate_hz=rate)


@pytest.mark.slow
def test_a_station_that_keeps_one_frame_in_five_still_knows_where_it_is():
    """6 fps of the camera's 30 (a station short of CPU keeps the latest frame): every frame lands
    five times as far from its prediction. One linearisation per update let this flight's estimate
    run away at twice the drone's speed while it said ok (drift 67 %, 12 m off); the iterated
    update keeps it."""
    run = fly(Config(), "l_turn", 0, 18.0, frame_rate_hz=6.0)
    r = report(run)
    assert abs(r["frames_in"] - 18.0 * 6.0) <= 2
    assert r["ekf"]["drift_percent"] < 5.0
    assert r["ekf"]["ok_over_1m"] == 0 and r["ekf"]["ok_fraction_after_acquisition"] > 0.9


@pytest.mark.slow
def test_a_table_of_runs_is_the_single_runs_and_their_summary(eval_cli_run, capsys):
    single, _, _ = eval_cli_run  # corridor seed 1, the same seconds
    code = main(["eval", "--scenario", "corridor,office", "--seed", "1", "--duration", str(EVAL_SECONDS),
                 "--departures", EVAL_DEPARTURES, "--json", "--jobs", "2"])
    assert code == 0
    out = capsys.readouterr()
    table = json.loads(out.out)
    assert "[2/2]" in out.err  # progress, one line per finished run
    assert [(r["scenario"], r["seed"]) for r in table["runs"]] == [("corridor", 1), ("office", 1)]
    corridor = table["runs"][0]
    for key in ("drift_percent", "ate_rmse_m", "nees_mean", "nees_position_mean"):
        assert corridor["ekf"][key] == single["ekf"][key]  # the flights are deterministic
        assert corridor["imu"][key] == single["imu"][key]
    summary = table["summary"]
    drifts = [r["ekf"]["drift_percent"] for r in table["runs"]]
    assert summary["runs"] == 2
    assert summary["ekf_drift_percent"]["median"] == pytest.approx(np.median(drifts), abs=1e-6)
    assert summary["ekf_drift_percent"]["at_most_1_percent"] == sum(d <= 1.0 for d in drifts)
    mc = summary["ekf_monte_carlo_nees"]
    assert mc["runs"] == 2 and abs(mc["frames"] - single["frames"]) <= 2
    assert mc["bounds95"] == pytest.approx(list(metrics.nees_bounds(2, 6)), abs=1e-6)
    # the mean across runs of their per-frame NEES averages to the mean of the runs' means
    assert mc["anees_mean"] == pytest.approx(np.mean([r["ekf"]["nees_mean"] for r in table["runs"]]), rel=0.05)


def test_seed_lists_and_bad_table_arguments(capsys):
    assert parse_seeds("0-2,7") == [0, 1, 2, 7]
    assert parse_seeds(" 4 ") == [4]
    assert parse_scenarios("corridor, office") == ["corridor", "office"]
    for bad in ("x", "1-", "3-1", "1,,2"):
        with pytest.raises(EvalError, match="--seed"):
            parse_seeds(bad)
    with pytest.raises(EvalError, match="--scenario"):
        parse_scenarios("corridor,")
    with pytest.raises(EvalError, match="unknown 'moon'"):
        parse_scenarios("corridor,moon")
    assert main(["eval", "--seed", "0-1", "--duration", "1", "--plot", "/tmp/never"]) == 2
    assert "one scenario and one seed" in capsys.readouterr().err
    assert main(["eval", "--seed", "0-1", "--duration", "1", "--jobs", "0"]) == 2
    assert "--jobs" in capsys.readouterr().err
    assert main(["eval", "--live", "--frame-rate", "6"]) == 2
    assert "--frame-rate is for lock-step" in capsys.readouterr().err
