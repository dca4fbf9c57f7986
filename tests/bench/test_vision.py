"""``gcs bench vision --json`` prints its figures (no timing is asserted)."""

from __future__ import annotations

import json

from gcs.cli import main


def test_bench_vision_json_has_the_figures(capsys):
    assert main(["bench", "vision", "--runs", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("vision_ms_median", "lk_ms_median", "flow_ms_median", "laser_ms_median", "overlay_ms_median",
                "vision_to_lk_ratio"):
        assert result[key] > 0, key
    assert result["vision_ms_median"] >= result["flow_ms_median"]
    assert result["features_median"] > 50
    assert result["laser_valid_fraction"] > 0.3  # the end wall comes into laser range
    assert result["image_size"] == [640, 360]
