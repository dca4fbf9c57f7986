"""``gcs bench serve --json``: a short run prints its figures (no timing is asserted)."""

from __future__ import annotations

import json

from gcs.cli import main
from gcs.eval.bench_serve import VIEWERS


def test_bench_serve_json_has_the_figures(capsys):
    assert main(["bench", "serve", "--runs", "1", "--seconds", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert 0 < result["fps_ratio"] <= result["input_ratio"] + 0.1 <= 1.3  # processed ≤ arrived
    assert result["latency_ms_median"] > 0  # frame receipt to JPEG out: viewers got frames
    assert result["pipeline_ms_median"] > 0
    assert result["rest_ms_median"] > 0
    assert result["viewer_fps_median"] > 0
    assert result["viewers"] == VIEWERS and result["viewers_seen"] == VIEWERS
    # a window's counter deltas: a frame that arrived before it opened (one pending, one in the
    # worker: latest frame wins) can be processed inside it
    assert 0 < result["frames_processed"] <= result["frames_in"] + 2
    assert 0 <= result["frames_dropped"] <= result["frames_in"]
    assert result["polls"] >= 10  # 10 Hz over 3 s, give or take a slow machine
    assert (result["runs"], result["window_s"], result["camera_fps"]) == (1, 3.0, 30.0)
