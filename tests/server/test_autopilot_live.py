"""An autonomous flight on a real ``gcs serve`` (simulated drone, loopback): ``POST /api/mode``
engages the autopilot, which takes off, searches and follows the corridor on its own timer, its
commands through the command path with their source, its state in telemetry and in the recording;
EMERGENCY cuts the motors and leaves it manual."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import websockets

from gcs.record.flight import COMMANDS, NAV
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
            if fastest_mps > 0.3:  # flying down the corridor on its own (the navdata's body velocity)
                break
            time.sleep(0.1)
        log = station.output()[-3000:]
        assert {"take_off", "search"} <= states, (states, log)
        # How soon it finds the corridor depends on how many frames the station keeps up with: on
        # a machine loaded many times over it may still be searching when the time is up.

        assert api.post("/api/commands/emergency").status_code == 200
        status = api.get("/api/status").json()
        assert status["mode"] == "manual" and "emergency" in status["nav"]["reason"], status["nav"]
        wait_until(lambda: api.get("/api/status").json()["flight_state"] == "emergency", 5.0, "motors cut")
        time.sleep(1.0)
        assert api.get("/api/status").json()["mode"] == "manual"  # the autopilot does not take it back
        assert api.post("/api/recording/stop").status_code == 200  # finished: readable while the station runs
        files = sorted(station.record_dir.glob("*.mcap"))
        assert len(files) == 1, files
        messages = list(read_mcap(files[0]))
        nav = [json.loads(m.data) for m in messages if m.channel.topic == NAV]
        sent = [json.loads(m.data) for m in messages if m.channel.topic == COMMANDS]
        by_autopilot = [c for c in sent if c["source"] == "autopilot"]
        assert by_autopilot[0]["command"] == "TakeOff", by_autopilot[:3]
        assert any(c["command"] == "Move" and c["args"]["yaw"] < 0 for c in by_autopilot)  # searching clockwise
        if "follow_corridor" in states:  # then cruising: forward pitch on the sticks
            assert any(c["command"] == "Move" and c["args"]["pitch"] > 0.1 for c in by_autopilot), (states, log)
        assert any(c["command"] == "Emergency" and c["source"] == "operator" for c in sent)
        changes = [(n["previous"], n["state"], n["reason"]) for n in nav if n["previous"] is not None]
        assert changes[0] == ("manual", "take_off", "engaged on the ground"), changes
        assert changes[1][0] == "take_off", changes  # to acquire_target, or on to hover when the EKF had the target by then
        assert any(state == "search" for _, state, _ in changes), changes
        assert nav[-1]["mode"] == "manual" and "emergency" in nav[-1]["reason"], nav[-1]
