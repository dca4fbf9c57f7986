"""``gcs bench faults``' parts, short, each on a real ``gcs serve``: a viewer that stops reading is
dropped, a storm of viewers leaves nothing behind, EMERGENCY gets through under load in time."""

from __future__ import annotations

import asyncio
import time

import httpx
import pytest

from gcs.bench.faults import (
    GOAL_EMERGENCY_MAX_MS,
    GOAL_EMERGENCY_MEDIAN_MS,
    START_TIMEOUT_S,
    FaultOptions,
    _cut_by_peer,
    _stalled_socket,
    _Viewer,
    emergency_under_load,
    viewer_storm,
)
from gcs.cli import main
from gcs.eval.station import ServeProcess
from gcs.server.app import WS_CLOSE_GRACE_S
from gcs.server.hub import STALL_S

# How long the station may take to notice a stalled viewer: the kernel's socket buffers fill first
# (loopback's send buffer holds a few MB of JPEGs), then one send waits STALL_S, then the close
# gets WS_CLOSE_GRACE_S.
STALL_NOTICED_S = 30.0


def _options(**overrides) -> FaultOptions:
    sizes = dict(tries=5, viewers=20, rest_hz=100.0, cpu_load=2, storm_clients=20, storm_s=10.0,
                 flight_s=0.0, memory_at_s=0.0, sample_s=1.0)
    return FaultOptions(**{**sizes, **overrides})


@pytest.fixture
def station():
    with ServeProcess(start_timeout_s=START_TIMEOUT_S, record=False) as process:
        yield process


def test_bad_sizes_are_refused_before_any_station_starts(capsys):
    assert main(["bench", "faults", "--parts", "emergency,memory"]) == 2
    assert "--parts takes" in capsys.readouterr().err
    assert main(["bench", "faults", "--tries", "0"]) == 2
    assert "--tries must be at least 1" in capsys.readouterr().err
    assert main(["bench", "faults", "--storm-seconds", "nan"]) == 2
    assert "--storm-seconds must be > 0" in capsys.readouterr().err


@pytest.mark.slow
def test_a_viewer_that_stops_reading_is_dropped(station):
    async def run() -> tuple[float, dict, float]:
        steady = _Viewer(f"{station.ws_url}/ws/video")
        task = asyncio.create_task(steady.run())
        try:
            stalled = await asyncio.to_thread(_stalled_socket, station)
            t0 = time.monotonic()
            while not _cut_by_peer(stalled):
                if time.monotonic() - t0 > STALL_NOTICED_S or task.done():
                    break
                await asyncio.sleep(0.2)
            cut_s = time.monotonic() - t0
            async with httpx.AsyncClient(base_url=station.base_url) as api:
                status = (await api.get("/api/status")).json()
            got = steady.rate(t0, t0 + cut_s)
            stalled.close()
            return cut_s, status, got
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    cut_s, status, steady_fps = asyncio.run(run())
    assert cut_s < STALL_NOTICED_S, f"the stalled viewer's connection was still open after {cut_s:.0f} s"
    assert cut_s > STALL_S  # dropped for stalling, not refused at once
    assert status["viewers"]["video"] == 1  # the steady one only
    assert steady_fps > 0  # which kept getting video meanwhile


@pytest.mark.slow
def test_a_viewer_storm_leaves_nothing_behind(station):
    result = asyncio.run(viewer_storm(station, _options()))
    assert result["connects"] > 2 * result["clients"] and result["left_without_close"] > 0
    assert result["client_errors"] == 0, result["last_client_error"]
    assert result["peak"]["video_viewers"] + result["peak"]["telemetry_viewers"] > 10  # it was a storm
    left = result["left_behind"]
    assert left["tasks"] <= 0 and left["fds"] <= 0, result
    assert left["video_viewers"] <= 0 and left["telemetry_viewers"] <= 0 and left["filled_slots"] <= 0, result
    assert result["stalled_viewer_cut_after_s"] is not None
    # The staying viewer's share: a floor, far below the bench's goal of 0.9, against a viewer
    # starved or dropped by the storm. On the shared machine this storm gave 0.49-1.13 from run to
    # run (the station's own frame rate moves with the machine's load), so no tighter bound holds.
    assert result["steady_fps_during"] > 0 and result["steady_ratio"] >= 0.25, result


# EMERGENCY's bounds here: the goal's (100 ms median, 250 ms max; gcs bench faults reports against
# those) leave no room on a shared 2-core machine whose load runs at 15-40 (medians of 120-510 ms
# measured there). These are ten times the goal, and still below what the command path did when it
# waited behind CPU work: a simulator catching up on its clock took the emergency 2-4 s late, and
# once a whole minute.
TEST_MEDIAN_MS = 10 * GOAL_EMERGENCY_MEDIAN_MS
TEST_MAX_MS = 10 * GOAL_EMERGENCY_MAX_MS


@pytest.mark.slow
def test_emergency_gets_through_under_load(station):
    result = asyncio.run(emergency_under_load(station, _options()))
    assert len(result["latencies_ms"]) == 5 and result["viewer_fps_median"] > 0
    assert all(v > 0 for v in result["latencies_ms"])  # the POST comes before the navdata showing it
    assert result["latency_ms_median"] <= TEST_MEDIAN_MS, result
    assert result["latency_ms_max"] <= TEST_MAX_MS, result
