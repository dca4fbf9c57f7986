"""``gcs bench vision --json`` on the simulated corridor: every figure, and how they relate (no
absolute timing is asserted: the machine is shared; ratios are of baselines timed in the same loop)."""

from __future__ import annotations

import json

import pytest

from gcs.cli import main
from gcs.bench.vision import FRAMES, GOAL_MS, GOAL_RATIO, GOAL_TRACKER_RATIO


@pytest.mark.slow  # renders and times 60 frames
def test_bench_vision_json_has_consistent_figures(capsys):
    assert main(["bench", "vision", "--runs", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("vision_ms_median", "lk_ms_median", "flow_ms_median", "laser_ms_median", "overlay_ms_median",
                "tracker_ms_median", "vision_to_lk_ratio", "flow_to_tracker_ratio"):
        assert result[key] > 0, key
    assert result["source"] == "simulated corridor" and result["cpu"] and result["threads"] == 1
    assert (result["frames"], result["runs"], result["image_size"]) == (FRAMES, 1, [640, 360])
    # a frame's vision time is the sum of its flow, laser and overlay times: its median is at least each's
    assert result["vision_ms_median"] >= max(result[f"{k}_ms_median"] for k in ("flow", "laser", "overlay"))
    # the ratios are of the medians reported, and the goals' verdicts are of those ratios
    assert result["vision_to_lk_ratio"] == pytest.approx(result["vision_ms_median"] / result["lk_ms_median"])
    assert result["flow_to_tracker_ratio"] == pytest.approx(result["flow_ms_median"] / result["tracker_ms_median"])
    assert (result["goal_ms"], result["goal_ratio"], result["goal_flow_to_tracker_ratio"]) == (
        GOAL_MS, GOAL_RATIO, GOAL_TRACKER_RATIO) == (6.0, 1.5, 1.2)
    assert result["meets_ms_goal"] == (result["vision_ms_median"] <= GOAL_MS)
    assert result["meets_ratio_goal"] == (result["vision_to_lk_ratio"] <= GOAL_RATIO)
    assert result["meets_flow_to_tracker_goal"] == (result["flow_to_tracker_ratio"] <= GOAL_TRACKER_RATIO)
    # The whole vision step tracks the same features with the same LK as the bare call, and more
    # (de-rotation, laser, overlay), each frame timed beside it: more than the bare call (2.4× as
    # measured), and not by orders of magnitude.
    assert 1.0 < result["vision_to_lk_ratio"] < 20.0, result
    # The plain tracker does the flow step's tracking job (0.77× as measured): the same order of cost.
    assert 0.25 < result["flow_to_tracker_ratio"] < 4.0, result
    # the same job: about as many features as the flow step
    assert 0.8 < result["tracker_features_median"] / result["features_median"] < 1.25
    assert result["features_median"] > 50
    assert result["derotated_fraction"] == 1.0  # the simulated frames come with their gyro
    assert 0.3 < result["laser_valid_fraction"] <= 1.0  # the end wall comes into laser range
