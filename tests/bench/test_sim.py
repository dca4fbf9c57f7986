"""``gcs bench sim`` runs and reports its figures (no timing assertion: benches print numbers)."""

import argparse
import json

from gcs.bench.sim import main


def test_bench_sim_reports_positive_medians(capsys, tmp_path):
    config = tmp_path / "config.toml"
    config.write_text("[sim]\nseed = 2\n")
    assert main(argparse.Namespace(runs=1, json=True, config=str(config))) == 0
    figures = json.loads(capsys.readouterr().out)
    for key in ("render_encode_ms_median", "render_ms_median", "encode_ms_median"):
        assert figures[key] > 0
    assert figures["render_encode_ms_median"] >= figures["render_ms_median"]
    assert figures["frames"] == 60 and figures["runs"] == 1
    assert (figures["width_px"], figures["height_px"]) == (640, 360)
