"""The sample recordings shipped in gcs/recordings replay with the code as it is."""

from __future__ import annotations

import pytest

from gcs.eval.offline import evaluate_recording
from gcs.eval.scoring import report
from gcs.resources import sample_names, sample_path

SAMPLES = [sample_path(name) for name in sample_names()]


@pytest.mark.slow
@pytest.mark.parametrize("path", SAMPLES, ids=[p.name for p in SAMPLES])
def test_a_sample_recording_evaluates_intact(path):
    assert path.stat().st_size < 6_000_000  # small enough to keep in git
    run, figures, info = evaluate_recording(path)
    assert info.simulated and figures["damage"] == "intact" and figures["errors"] == 0
    ekf = report(run)["ekf"]
    assert ekf["target_acquired_s"] is not None and ekf["ok_fraction_after_acquisition"] >= 0.9
    assert ekf["final_error_m"] < 0.1


def test_there_are_samples():
    assert len(SAMPLES) >= 2
