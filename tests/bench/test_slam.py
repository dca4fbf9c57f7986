"""``gcs bench slam`` reports its figures (no timing assertion: benches print numbers)."""

from __future__ import annotations

import math

import pytest

from gcs.bench.slam import CAP_TRIES, bench_slam, ekf_config_for, search_cap
from gcs.cli import build_parser
from gcs.config import Config


def test_feature_cap_and_seeding_grid_come_from_the_ekf_config():
    config = Config()
    for n in (10, 25, 50, 100):
        ekf = ekf_config_for(config, n).ekf
        assert ekf.max_features == n
        # re-seeds at the configured fraction of the cap (20 of 30 by default), as in operation
        assert ekf.min_matched_features == round(n * config.ekf.min_matched_features / config.ekf.max_features)
        assert ekf.grid_cols * ekf.grid_rows >= 2 * n  # room to seed n features
        assert ekf.grid_cols >= config.ekf.grid_cols and ekf.grid_rows >= config.ekf.grid_rows
        assert ekf.ncc_threshold == config.ekf.ncc_threshold  # nothing else changes


def test_cli_has_bench_slam():
    args = build_parser().parse_args(["bench", "slam", "--json", "--frames", "7", "--runs", "1"])
    assert (args.target, args.frames, args.runs, args.json) == ("slam", 7, 1, True)


@pytest.mark.slow
def test_bench_slam_reports_medians_per_feature_count():
    # a short lead-in: the target is acquired during the climb; three timed frames
    figures = bench_slam(Config(), frames=3, runs=1, lead_in_s=1.0, counts=(10, 25))
    goal = str(figures["goal_features"])
    assert set(figures["ms_per_frame"]) == set(figures["cpu_ms_per_frame"]) == set(figures["max_features"]) == {"10", "25", goal}
    for count, ms in figures["ms_per_frame"].items():
        assert ms > 0 and math.isfinite(ms), count
        assert figures["cpu_ms_per_frame"][count] > 0, count
        in_view, cap = figures["features_in_view_median"][count], figures["max_features"][count]
        assert cap >= 1 and 0 < in_view <= cap + 35  # + the target's corners (in view in this short flight)
    assert figures["vision_ms_median"] > 0 and figures["vision_cpu_ms_median"] > 0
    assert figures["frames"] == 3 and figures["runs"] == 1
    # the bare LK baseline, timed in the goal count's replays, and the ratio to it
    assert figures["lk_ms_median"] > 0 and figures["lk_cpu_ms_median"] > 0
    assert figures["ekf_to_lk_ratio"] == pytest.approx(figures["ms_per_frame"][goal] / figures["lk_ms_median"], rel=1e-2)
    assert figures["ekf_to_lk_cpu_ratio"] == pytest.approx(
        figures["cpu_ms_per_frame"][goal] / figures["lk_cpu_ms_median"], rel=1e-2)
    assert figures["meets_ratio_goal"] == (figures["ekf_to_lk_cpu_ratio"] <= figures["goal_ratio"] == 1.5)
    assert isinstance(figures["cpu_model"], str) and figures["cpu_model"]


def test_the_bare_lk_pairs_are_the_flow_steps_calls():
    """Each pair is the flow step's previous and current grey frame with the points it tracked
    from (what ``gcs bench vision`` times as bare LK)."""
    import cv2
    import numpy as np

    from gcs.bench.slam import lk_pairs, record_flight, time_bare_lk
    from gcs.vision.flow import FlowBalancer

    config = Config()
    recorded, _ = record_flight(config, frames=4, lead_in_s=0.3)
    pairs = lk_pairs(config, recorded)
    assert len(pairs) == len(recorded) and pairs[0] is None
    flow = FlowBalancer(config.camera, config.flow)
    for k, item in enumerate(recorded):
        points = flow.points
        flow.step(item.frame.image, item.frame.t_s, item.imu)
        if pairs[k] is None:
            continue
        np.testing.assert_array_equal(pairs[k].points.reshape(-1, 2), points)
        np.testing.assert_array_equal(pairs[k].grey, cv2.cvtColor(item.frame.image, cv2.COLOR_BGR2GRAY))
        np.testing.assert_array_equal(pairs[k].prev_grey, cv2.cvtColor(recorded[k - 1].frame.image, cv2.COLOR_BGR2GRAY))
    assert sum(p is not None for p in pairs) >= len(recorded) - 2
    wall, cpu = time_bare_lk(next(p for p in pairs if p is not None), flow.lk_params)
    assert wall > 0 and cpu >= 0


def test_search_cap_finds_the_cap_that_keeps_n_in_view_within_its_replays():
    calls = []

    def replay(cap):  # in view ≈ 80 % of the cap, as in operation
        calls.append(cap)
        return "timings", float(int(0.8 * cap))

    cap, (_, view) = search_cap(30, replay)
    assert abs(view - 30) <= 1.5 and len(calls) <= CAP_TRIES and calls[0] == 30
    calls.clear()
    cap, (_, view) = search_cap(10, lambda c: (calls.append(c), float(c + 4)))  # too many in view: lowered
    assert cap < 10 and view < 14 and len(calls) <= CAP_TRIES
    calls.clear()
    cap, (_, view) = search_cap(25, lambda c: (calls.append(c), 0.0))  # nothing in view: no search
    assert (cap, view, calls) == (25, 0.0, [25])
    cap, _ = search_cap(20, lambda c: ("t", 20.0))  # already there
    assert cap == 20
