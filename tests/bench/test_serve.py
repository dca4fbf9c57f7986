"""``gcs bench serve --json``: a short loaded flight prints its figures, consistent with each other
(no timing is asserted)."""

from __future__ import annotations

import json

import pytest

from gcs.bench.serve import VIEWERS
from gcs.cli import main


@pytest.mark.slow
def test_bench_serve_flies_and_prints_the_figures(capsys):
    assert main(["bench", "serve", "--runs", "1", "--seconds", "6", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    # a window's counter deltas: a frame that arrived before it opened (one waiting, one in each
    # stage: latest frame wins) can be processed inside it
    assert 0 < result["frames_processed"] <= result["frames_in"] + 2
    assert 0 < result["estimator_frames"] <= result["frames_processed"] + 2
    assert 0 < result["vision_fraction"] <= 1.1 and 0 < result["estimator_fraction"] <= 1.1
    assert result["estimator_fps"] > 0
    assert 0 < result["input_ratio"] <= 1.3
    assert result["latency_ms_median"] > 0  # frame receipt to JPEG out: viewers got frames
    assert result["vision_ms_median"] > 0 and result["estimator_ms_median"] > 0
    assert result["rest_ms_median"] > 0 and result["viewer_fps_median"] > 0
    assert set(result["cpu_percent"]) == {"station", "estimators", "simulator"}
    assert all(v is not None and v > 0 for v in result["cpu_percent"].values())
    assert result["ekf_final_error_m"] is not None  # it flew, and the EKF followed
    assert (result["viewers"], result["runs"], result["flight_s"], result["camera_fps"]) == (VIEWERS, 1, 6.0, 30.0)
    # one flight: the fractions are of its own counters (rounded to 4 digits, then to 3 by the median)
    frames_in = result["frames_in"]
    assert result["vision_fraction"] == pytest.approx(result["frames_processed"] / frames_in, abs=1e-3)
    assert result["estimator_fraction"] == pytest.approx(result["estimator_frames"] / frames_in, abs=1e-3)
    # every frame that arrived is processed or dropped (replaced while vision was busy), give or take
    # the few in the stages when the window opened and closed
    assert abs(frames_in - result["frames_processed"] - result["frames_dropped"]) <= 3, result
    assert result["cpu"]
