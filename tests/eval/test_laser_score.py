"""``gcs eval --laser``: the range finder scored against the simulator's true dot, on the decoded
frames of autopilot flights flown on that true dot."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math

import pytest

from gcs.cli import main
from gcs.config import Config
from gcs.errors import EvalError
from gcs.eval.autopilot import fly_autopilot
from gcs.eval.laser import LaserScore, add_counts, figures, summarize
from gcs.messages import LaserReading

QUICK = dataclasses.replace(Config(), nav=dataclasses.replace(Config().nav, acquire_max_s=1.0))


def reading(range_m: float | None, reason: str = "no dot") -> LaserReading:
    if range_m is None:
        return LaserReading(0.0, valid=False, reason=reason)
    return LaserReading(0.0, valid=True, range_m=range_m, pixel=(320.0, 200.0))


def test_the_score_counts_false_dots_misses_and_range_errors():
    score = LaserScore()
    score.add(None, math.nan, reading(None))  # no dot, none found
    score.add(None, math.nan, reading(0.5))  # a false near dot
    score.add(None, 2.0, reading(2.8))  # drawn nowhere (hidden): a false far dot
    score.add((320.0, 200.0), 1.0, reading(1.05))  # within 0.2 m and 10 %
    score.add((320.0, 200.0), 2.0, reading(2.15))  # within 0.2 m and 10 % (7.5 %)
    score.add((320.0, 200.0), 1.0, reading(1.15))  # within 0.2 m, not within 10 %
    score.add((320.0, 200.0), 2.9, reading(None, "out of range"))  # missed
    score.add((320.0, 200.0), 0.5, reading(1.5))  # the wrong dot
    f = figures(score.counts())
    assert f["no_dot_frames"] == 3 and f["false_dot_percent"] == pytest.approx(66.7)
    assert f["false_dot_near_percent"] == pytest.approx(33.3)
    assert f["dot_frames"] == 5 and f["detected_percent"] == 80.0
    assert f["within_0_2_m_percent"] == 60.0 and f["within_10_percent_percent"] == 40.0
    assert f["median_error_m"] == pytest.approx(0.15)  # of 0.05, 0.15, 0.15, 1.0
    assert f["missed"] == {"out of range": 1}
    assert f["bands"]["0-1.2 m"] == {"dot_frames": 3, "detected_percent": 100.0, "within_0_2_m_percent": 66.7}
    assert f["bands"]["2.5 m+"]["detected_percent"] == 0.0


def test_counts_add_up_over_runs_and_scenarios():
    one, two = LaserScore(), LaserScore()
    one.add((1.0, 1.0), 1.0, reading(1.0))
    two.add(None, math.nan, reading(0.3))
    two.add((1.0, 1.0), 1.0, reading(None, "ambiguous"))
    total = add_counts([one.counts(), two.counts()])
    assert total["dot_frames"] == 2 and total["detected"] == 1 and total["false_dots"] == 1
    summary = summarize([{"scenario": "a", "laser_counts": one.counts()},
                         {"scenario": "b", "laser_counts": two.counts()}])
    assert summary["per_scenario"]["a"]["detected_percent"] == 100.0
    assert summary["per_scenario"]["b"]["false_dot_percent"] == 100.0
    assert summary["all"]["missed"] == {"ambiguous": 1}
    empty = figures(LaserScore().counts())
    assert empty["false_dot_percent"] is None and empty["median_error_m"] is None


@pytest.mark.slow
def test_a_flight_on_the_true_dot_is_the_same_whatever_the_finder_and_the_finder_is_scored():
    """The truth pairs with the decoded frame it was drawn in (the finder's range agrees with it
    to centimetres at the hover), and flown on the true dot, a finder that never finds anything
    changes the scores but not the flight."""
    blind = dataclasses.replace(QUICK, laser_finder=dataclasses.replace(QUICK.laser_finder, min_dominance=256))
    seen = fly_autopilot(QUICK, "corridor", 0, 14.0, estimate=False, laser_truth=True)
    unseen = fly_autopilot(blind, "corridor", 0, 14.0, estimate=False, laser_truth=True)
    assert seen["transitions"] == unseen["transitions"] and seen["distance_m"] == unseen["distance_m"]
    assert any(t["to"] == "follow_corridor" for t in seen["transitions"])  # the laser was acted on
    good, none = figures(seen["laser_counts"]), figures(unseen["laser_counts"])
    assert good["dot_frames"] == none["dot_frames"] > 100
    assert good["detected_percent"] > 80 and good["median_error_m"] < 0.05
    assert none["detected_percent"] == 0.0 and none["false_dot_percent"] == 0.0
    assert set(none["missed"]) == {"no dot"}


@pytest.mark.slow
def test_gcs_eval_laser_prints_the_finders_figures_per_scenario():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["eval", "--laser", "--scenario", "corridor", "--seed", "0", "--duration", "4",
                     "--no-estimators", "--json"]) == 0
    run = json.loads(out.getvalue())
    assert run["laser_truth"] is True and run["laser"] is True  # flown with the laser on
    assert run["laser_finder"]["dot_frames"] > 0 and run["laser_finder"]["detected_percent"] > 90
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        assert main(["eval", "--laser", "--scenario", "corridor", "--seed", "0", "--duration", "4",
                     "--no-estimators"]) == 0
    assert "| corridor |" in text.getvalue() and "false dot [%]" in text.getvalue()
    with pytest.raises(EvalError, match="--sensors"):
        from gcs.eval.autopilot import main as autopilot_main  # noqa: PLC0415

        autopilot_main(_args(sensors="flow"), Config())


def _args(**changes):
    import argparse  # noqa: PLC0415

    base = dict(plot=None, tum=None, record=None, no_target=False, laser=True, duration=4.0, scenario="corridor",
                seed="0", sensors="flow+laser", ray=None, no_estimators=True, json=True, jobs=None)
    base.update(changes)
    return argparse.Namespace(**base)
