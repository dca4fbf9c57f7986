"""``gcs bench replay --json``: a short recording's speed through the full pipeline."""

from __future__ import annotations

import json

import pytest

from gcs.cli import main


@pytest.mark.slow
def test_bench_replay_prints_its_factor(capsys):
    assert main(["bench", "replay", "--seconds", "3", "--runs", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["recording_s"] == pytest.approx(3.0, abs=0.05) and 85 <= result["frames"] <= 91
    # the factor is the recording's length over the wall time of its evaluation, as stated
    assert result["realtime_factor"] == pytest.approx(result["recording_s"] / result["wall_s_median"], rel=0.01)
    assert result["ms_per_frame"] == pytest.approx(1000 * result["wall_s_median"] / result["frames"], rel=0.01)
    assert result["cpu_realtime_factor"] == pytest.approx(result["recording_s"] / result["cpu_s_median"], rel=0.01)
    assert abs(result["frames"] - 30 * result["recording_s"]) <= 2  # every frame of the 30 fps recording
    assert (result["runs"], result["goal_factor"], result["aim_factor"]) == (1, 2.0, 5.0)
    assert 0 < result["recording_mb"] < 5 and result["cpu"]
