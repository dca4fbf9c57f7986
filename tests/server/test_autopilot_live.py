"""An autonomous flight on a real ``gcs serve`` (simulated drone, loopback): ``POST /api/mode``
engages the autopilot, which takes off, searches and follows the corridor on its own timer, its
state in telemetry and in the recording; EMERGENCY cuts the motors and leaves it manual."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import numpy as np
import websockets

from gcs.record.flight import NAV
from gcs.record.mcapfile import read_mcap
from tests.server.conftest import wait_until

FLIGHT_S = 40.0


def _telemetry(ws_url: str, count: int = 1) -> list[dict]:
    async def read() -> list[dict]:
        async with websockets.connect(f"{ws_url}/ws/telemetry") as ws:
            return [json.loads(await ws.recv()) for _ in range(count)]

    return asyncio.run(read())


def test_an_autonomous_flight_on_the_live_station(start_station):
    station = start_station()
    with httpx.Client(base_url=station.base_url, timeout=10.0) as api:
        wait_until(lambda: api.get("/api/status").json()["link"]["connected"], 15.0, "the link up")
        assert api.post("/api/mode", json={"mode": "autonomous"}).json() == {"mode": "autonomous"}
        states, start_p, farthest_m = set(), None, 0.0
        deadline = time.monotonic() + FLIGHT_S
        while time.monotonic() < deadline:
            message = _telemetry(station.ws_url)[0]
            assert message["mode"] == "autonomous", message["nav"]
            states.add(message["nav"]["state"])
            truth = message["pose"]["truth"]
            if truth is not None and message["flight_state"] in ("hovering", "flying"):
                p = np.array(truth["p_m"])
                start_p = p if start_p is None else start_p
                farthest_m = max(farthest_m, float(np.linalg.norm(p[:2] - start_p[:2])))
                assert not truth["collided"], message["nav"]
            if "follow_corridor" in states and farthest_m > 1.0:
                break
            time.sleep(0.2)
        assert {"take_off", "search"} <= states, states
        assert "follow_corridor" in states and farthest_m > 1.0, (states, farthest_m)

        assert api.post("/api/commands/emergency").status_code == 200
        status = api.get("/api/status").json()
        assert status["mode"] == "manual" and "emergency" in status["nav"]["reason"], status["nav"]
        wait_until(lambda: api.get("/api/status").json()["flight_state"] == "emergency", 5.0, "motors cut")
        time.sleep(1.0)
        assert api.get("/api/status").json()["mode"] == "manual"  # the autopilot does not take it back
        recording = api.get("/api/status").json()["recording"]
    station.stop()
    path = station.record_dir / recording["file"]
    nav = [json.loads(m.data) for m in read_mcap(path) if m.channel.topic == NAV]
    changes = [(n["previous"], n["state"], n["reason"]) for n in nav if n["previous"] is not None]
    assert ("take_off", "acquire_target", "airborne: facing the target") in changes, changes
    assert any(state == "follow_corridor" for _, state, _ in changes), changes
    assert nav[-1]["mode"] == "manual"
