"""One short ``gcs eval`` run through the CLI, shared by the evaluation tests (it costs seconds)."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

from gcs.cli import main

EVAL_SECONDS = 3.0


@pytest.fixture(scope="session")
def eval_cli_run(tmp_path_factory):
    """``gcs eval --json --plot DIR --tum FILE`` on a 3 s corridor run: (report, tum path, plot dir)."""
    out = tmp_path_factory.mktemp("eval")
    tum, plots = out / "traj.tum", out / "plots"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(["eval", "--scenario", "corridor", "--seed", "1", "--duration", str(EVAL_SECONDS),
                     "--json", "--plot", str(plots), "--tum", str(tum)])
    assert code == 0
    return json.loads(stdout.getvalue()), tum, plots
