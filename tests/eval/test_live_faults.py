"""A live flight through a faulty link: ``gcs serve --link-faults`` with 10 % of the navdata lost and
100 ms bursts of none every 3 s, flown over REST as an operator flies it (take off, hover, turn
with the keys, hover), watched on the telemetry WebSocket and the status API."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import numpy as np
import pytest
import websockets

from gcs.config import Config
from gcs.eval.station import ServeProcess

LOSSY = "loss=0.1,burst=0.1/3,seed=1"
FLIGHT_S = 12.0


async def _fly(station: ServeProcess) -> tuple[list[dict], dict, dict]:
    seen: list[dict] = []

    async def telemetry() -> None:
        async with websockets.connect(f"{station.ws_url}/ws/telemetry") as ws:
            async for text in ws:
                seen.append(json.loads(text))

    async def until(predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not (seen and predicate(seen[-1])):
            assert time.monotonic() < deadline, f"no {what} within {timeout_s} s"
            await asyncio.sleep(0.05)

    task = asyncio.create_task(telemetry())
    try:
        async with httpx.AsyncClient(base_url=station.base_url, timeout=10.0) as api:
            before = (await api.get("/api/status")).json()
            (await api.post("/api/commands/takeoff")).raise_for_status()
            await until(lambda m: m["flight_state"] == "hovering", 30.0, "hovering")
            started = time.monotonic()
            while time.monotonic() - started < FLIGHT_S:
                phase = int((time.monotonic() - started) / 2.0) % 3
                if phase == 1:  # turn a little each way, as keys held would, then hover
                    await api.post("/api/commands/move", json={"yaw": 0.3 if int(started) % 2 else -0.3,
                                                                "duration_s": 0.3})
                await asyncio.sleep(0.1)
            (await api.post("/api/commands/hover")).raise_for_status()
            await asyncio.sleep(1.0)
            after = (await api.get("/api/status")).json()
            assert station.process.poll() is None, "the station died"
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    return seen, before, after


@pytest.mark.slow
def test_ten_percent_navdata_loss_and_bursts_are_flown_safely_counted_and_the_ekf_stays_honest():
    with ServeProcess(record=False, link_faults=LOSSY) as station:
        seen, before, after = asyncio.run(_fly(station))
    flying = [m for m in seen if m["flight_state"] in ("hovering", "flying") and m["pose"]["ekf"] is not None
              and m["pose"]["truth"] is not None]
    assert len(flying) > 10 * FLIGHT_S  # telemetry all along (25 Hz)
    assert not any(m["pose"]["truth"]["collided"] for m in seen)
    ok_errors = [float(np.linalg.norm(np.subtract(m["pose"]["ekf"]["p_B_in_W_m"], m["pose"]["truth"]["p_B_in_W_m"])))
                 for m in flying if m["pose"]["ekf"]["status"] == "ok"]
    link, injected = after["link"], after["link"]["injected"]
    dropped, relayed = injected["navdata_dropped"], injected["navdata_relayed"]
    print(f"navdata: the relay dropped {dropped} of {dropped + relayed} ({dropped / (dropped + relayed):.3f}); the "
          f"station counted {link['navdata_lost']} lost in {link['navdata_gaps']} gaps (longest "
          f"{link['navdata_longest_gap_s']:.3f} s); EKF ok in {len(ok_errors)} of {len(flying)} messages in the air, "
          f"largest error while ok {max(ok_errors, default=float('nan')):.3f} m; failsafe hovers "
          f"{link['failsafe_hovers']}, navdata wakes {link['navdata_wakes']}")
    # The EKF's status is honest: never "ok" with the position more than 1 m off; and it tracked.
    assert len(ok_errors) > 0.5 * len(flying)
    assert max(ok_errors) <= 1.0
    # What was lost is counted: every datagram the relay dropped is a gap in the drone's count (and
    # so is one a loaded station's socket overflowed with, lost for real).
    assert 0.1 < dropped / (dropped + relayed) < 0.2
    assert 0.95 * dropped <= link["navdata_lost"] <= 1.1 * dropped
    assert link["navdata_gaps"] >= 4 and link["navdata_longest_gap_s"] >= 0.1
    # The hover failsafe as configured: 100 ms without navdata is not the 0.5 s that stops a move,
    # nor the silence that wakes the drone again; only a station stalled that long (a loaded
    # machine's) sees one.
    config = Config().ardrone
    if link["navdata_longest_gap_s"] < config.hover_when_silent_s:
        assert link["failsafe_hovers"] == 0
    if link["navdata_longest_gap_s"] < config.navdata_timeout_s:
        assert link["navdata_wakes"] == 0
    # Lost samples are gaps to the estimators, never samples out of order; nothing failed.
    counters = after["counters"]
    assert counters["imu_dropped"] == before["counters"]["imu_dropped"] == 0
    assert counters["estimator_errors"] == 0
    assert after["flight_state"] == "hovering"
