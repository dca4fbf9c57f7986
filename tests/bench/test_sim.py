"""``gcs bench sim`` runs and reports figures that agree with each other (no absolute timing is
asserted: the machine is shared)."""

import argparse
import json

import pytest

from gcs.bench.sim import FRAMES_PER_RUN, GOAL_MS, main


@pytest.mark.slow  # renders and encodes 60 frames
def test_bench_sim_reports_consistent_medians(capsys, tmp_path):
    config = tmp_path / "config.toml"
    config.write_text("[sim]\nseed = 2\n")
    assert main(argparse.Namespace(runs=1, json=True, config=str(config))) == 0
    figures = json.loads(capsys.readouterr().out)
    for key in ("render_encode_ms_median", "render_ms_median", "encode_ms_median"):
        assert figures[key] > 0
    # every frame's total is its render plus its encode, so the total's median is at least either's
    assert figures["render_encode_ms_median"] >= max(figures["render_ms_median"], figures["encode_ms_median"])
    assert figures["frames"] == figures["runs"] * FRAMES_PER_RUN and figures["runs"] == 1
    assert (figures["width_px"], figures["height_px"]) == (640, 360)
    assert figures["goal_ms"] == GOAL_MS == 15.0
