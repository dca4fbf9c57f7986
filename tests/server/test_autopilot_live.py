"""An autonomous flight on a real ``gcs serve`` (simulated drone, loopback): ``POST /api/mode``
engages the autopilot, which takes off, searches and follows the corridor on its own timer, its
state in telemetry and in the recording; EMERGENCY cuts the motors and leaves it manual."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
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
        states, fastest_mps = set(), 0.0
        deadline = time.monotonic() + FLIGHT_S
        while time.monotonic() < deadline:
            message = _telemetry(station.ws_url)[0]
            assert message["mode"] == "autonomous", message["nav"]
            states.add(message["nav"]["state"])
            truth = message["pose"]["truth"]  # when the simulator's truth option is on (the drone may miss it)
            assert truth is None or not truth["collided"], message["nav"]
            if message["nav"]["state"] == "follow_corridor" and message["velocity_mps"] is not None:
                fastest_mps = max(fastest_mps, message["velocity_mps"][0])
            if fastest_mps > 0.3:
                break
            time.sleep(0.1)
        log = station.output()[-3000:]
        assert {"take_off", "search"} <= states, (states, log)
        # the autopilot flew forward along the corridor on its own (the navdata's body velocity)
        assert "follow_corridor" in states and fastest_mps > 0.3, (states, fastest_mps, log)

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
    assert changes[0] == ("manual", "take_off", "engaged on the ground"), changes
    assert changes[1][0] == "take_off", changes  # to acquire_target, or on to hover when the EKF had the target by then
    assert any(state == "follow_corridor" for _, state, _ in changes), changes
    assert nav[-1]["mode"] == "manual"
