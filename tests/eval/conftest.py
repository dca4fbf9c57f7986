"""Shared by the evaluation tests: one short ``gcs eval`` run through the CLI (it costs seconds), and
a live station's telemetry kept as it arrives."""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import time

import pytest
import websockets

from gcs.cli import main
from gcs.sim.perturb import DEPARTURES

EVAL_SECONDS = 3.0
# Every departure of the plant but the video's, whose lost frames would leave some of the camera's
# frames unscored and 30 frames not always 1 s (evo's RPE counts frames).
EVAL_DEPARTURES = ",".join(d for d in DEPARTURES if d != "video")


@pytest.fixture(scope="session")
def eval_cli_run(tmp_path_factory):
    """``gcs eval --json --plot DIR --tum FILE`` on a 3 s corridor run of the real-drone plant with
    :data:`EVAL_DEPARTURES`: (report, tum path, plot dir)."""
    out = tmp_path_factory.mktemp("eval")
    tum, plots = out / "traj.tum", out / "plots"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(["eval", "--scenario", "corridor", "--seed", "1", "--duration", str(EVAL_SECONDS),
                     "--departures", EVAL_DEPARTURES, "--json",
                     "--plot", str(plots), "--tum", str(tum)])
    assert code == 0
    return json.loads(stdout.getvalue()), tum, plots


class TelemetryLog:
    """A station's telemetry WebSocket read in a task of its own, every message kept in :attr:`seen`.

    Use as ``async with TelemetryLog(station.ws_url) as telemetry:``, inside a running event loop.
    """

    def __init__(self, ws_url: str) -> None:
        self.seen: list[dict] = []
        self._url = f"{ws_url}/ws/telemetry"
        self._task: asyncio.Task | None = None

    async def __aenter__(self) -> TelemetryLog:
        self._task = asyncio.create_task(self._read())
        return self

    async def __aexit__(self, *exc) -> None:
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)

    async def _read(self) -> None:
        async with websockets.connect(self._url) as ws:
            async for text in ws:
                self.seen.append(json.loads(text))

    async def until(self, predicate, timeout_s: float, what: str) -> None:
        """Wait for the newest message to satisfy ``predicate``; fail naming ``what`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not (self.seen and predicate(self.seen[-1])):
            assert time.monotonic() < deadline, f"no {what} within {timeout_s} s"
            await asyncio.sleep(0.05)
