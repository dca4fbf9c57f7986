"""The REST and WebSocket API against a real ``gcs serve`` (uvicorn, simulated drone) on loopback."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import time

import cv2
import httpx
import numpy as np
import pytest
import websockets

from gcs.server.telemetry import Telemetry
from gcs.vision.overlay import LAYERS
from tests.server.conftest import wait_until

ON_THE_GROUND = {"landed", "emergency"}
IN_THE_AIR = {"taking_off", "hovering", "flying"}


def flight_state(api: httpx.Client) -> str:
    return api.get("/api/status").json()["flight_state"]


def post(api: httpx.Client, path: str, body: object | None = None) -> httpx.Response:
    return api.post(path, json=body) if body is not None else api.post(path)


def field_errors(response: httpx.Response) -> list[tuple]:
    """The ``loc`` of every validation error in a 422 answer."""
    assert response.status_code == 422, response.text
    return [tuple(error["loc"]) for error in response.json()["detail"]]


# ------------------------------------------------------------------------------------------------
# Status


def test_status_reports_link_flight_and_counters(api, station):
    status = api.get("/api/status").json()
    assert status["source"] == "sim" and status["simulated"] is True
    assert status["mode"] == "manual"
    assert status["flight_state"] in ON_THE_GROUND | IN_THE_AIR | {"landing"}
    assert 0 <= status["battery_percent"] <= 100
    assert status["camera"] in ("front", "bottom")
    assert status["fps"] > 0
    assert status["uptime_s"] > 0
    assert status["viser_port"] == station.viser_port
    link = status["link"]
    assert link["connected"] is True
    for channel in ("navdata", "video", "commands"):
        assert link[channel]["packets"] > 0, channel
        assert link[channel]["age_s"] < 5.0, channel
    counters = status["counters"]
    assert counters["frames_in"] >= counters["frames_processed"] > 0
    assert counters["imu_samples"] > 0
    assert counters["processing_ms_median"] > 0
    assert set(status["viewers"]) == {"video", "telemetry", "pending"}
    resources = status["resources"]
    assert resources["tasks"] > 0 and resources["fds"] > 0 and resources["threads"] > 1
    assert resources["rss_bytes"] > 10e6  # a Python with numpy, OpenCV and FastAPI loaded
    assert resources["pipeline_backlog"] >= 0 and resources["scene_pending"] >= 0
    assert status["flight_state_received_s"] is not None  # navdata came, in some state


def _get_status(sock: socket.socket) -> bytes:
    """One ``GET /api/status`` on an open keep-alive connection; the answer's status line."""
    sock.sendall(b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    answer = b""
    while b"\r\n\r\n" not in answer:
        chunk = sock.recv(65536)
        assert chunk, "the station closed the connection"
        answer += chunk
    head, _, body = answer.partition(b"\r\n\r\n")
    length = int(next(line.split(b":")[1] for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")))
    while len(body) < length:
        body += sock.recv(65536)
    return head.split(b"\r\n")[0]


def test_an_idle_connection_outlives_a_clients_keep_alive(station):
    """HTTP clients keep an idle connection for 5 s (httpx) and reuse it; the station must still hold
    it then, or a request sent as it closes fails."""
    with socket.create_connection(("127.0.0.1", station.port), timeout=10.0) as sock:
        assert _get_status(sock) == b"HTTP/1.1 200 OK"
        time.sleep(6.0)
        assert _get_status(sock) == b"HTTP/1.1 200 OK"


# ------------------------------------------------------------------------------------------------
# Commands


def test_flight_take_off_move_hover_land(api):
    post(api, "/api/commands/land")
    wait_until(lambda: flight_state(api) in ON_THE_GROUND, 15.0, "the drone on the ground")

    refused = post(api, "/api/commands/move", {"pitch": 0.2})
    assert refused.status_code == 409
    assert "take off first" in refused.json()["detail"]
    assert flight_state(api) in refused.json()["detail"]  # names the state that forbids it

    assert post(api, "/api/commands/takeoff").json() == {"accepted": True, "command": "takeoff"}
    wait_until(lambda: flight_state(api) in IN_THE_AIR, 10.0, "taking off after take-off")
    if flight_state(api) == "taking_off":
        early = post(api, "/api/commands/move", {"roll": 0.1})
        if early.status_code == 409:  # sticks only once hovering
            assert "taking_off" in early.json()["detail"]
        else:  # it reached its hover between the two requests
            assert early.status_code == 200 and flight_state(api) in {"hovering", "flying"}
    wait_until(lambda: flight_state(api) in {"hovering", "flying"}, 10.0, "hovering after take-off")

    moved = post(api, "/api/commands/move", {"roll": 0.1, "pitch": -0.1, "gaz": 0.0, "yaw": 0.2, "duration_s": 0.3})
    assert moved.status_code == 200, moved.text
    assert moved.json()["command"] == "move"
    assert post(api, "/api/commands/move", {"yaw": -0.1}).status_code == 200  # duration optional
    assert post(api, "/api/commands/hover").status_code == 200
    assert post(api, "/api/commands/flat_trim").status_code == 409  # not in the air

    assert post(api, "/api/commands/land").status_code == 200
    wait_until(lambda: flight_state(api) in ON_THE_GROUND, 20.0, "landed after land")
    assert post(api, "/api/commands/flat_trim").status_code == 200


def test_emergency_is_always_accepted(api):
    for _ in range(3):
        response = post(api, "/api/commands/emergency")
        assert response.status_code == 200
        assert response.json() == {"accepted": True, "command": "emergency"}
    wait_until(lambda: flight_state(api) in ON_THE_GROUND, 10.0, "motors cut")


def test_mode_manual_and_autonomous(api):
    """Autonomous engages the autopilot (on the ground: it takes off); an operator command takes
    the drone back at once."""
    assert api.post("/api/mode", json={"mode": "manual"}).json() == {"mode": "manual"}
    post(api, "/api/commands/emergency")
    wait_until(lambda: flight_state(api) == "emergency", 10.0, "motors cut")
    refused = api.post("/api/mode", json={"mode": "autonomous"})  # the operator clears an emergency first
    assert refused.status_code == 409 and "emergency" in refused.json()["detail"]
    post(api, "/api/commands/takeoff")  # clears it
    wait_until(lambda: flight_state(api) in IN_THE_AIR, 10.0, "taking off after the emergency")
    post(api, "/api/commands/land")
    wait_until(lambda: flight_state(api) == "landed", 15.0, "the drone landed")
    assert api.post("/api/mode", json={"mode": "autonomous"}).json() == {"mode": "autonomous"}
    status = api.get("/api/status").json()
    assert status["mode"] == "autonomous" and status["nav"]["state"] != "manual", status["nav"]
    wait_until(lambda: flight_state(api) in IN_THE_AIR, 10.0, "the autopilot taking off")
    assert post(api, "/api/commands/land").status_code == 200  # the operator's: manual before it is sent
    status = api.get("/api/status").json()
    assert status["mode"] == "manual" and status["nav"]["reason"] == "the operator took over: land", status["nav"]
    wait_until(lambda: flight_state(api) in ON_THE_GROUND, 15.0, "landed by the operator")
    assert api.get("/api/status").json()["mode"] == "manual"  # the autopilot did not take it back


def test_camera_switches_and_comes_back(api):
    assert api.post("/api/camera", json={"camera": "bottom"}).json() == {"accepted": True, "command": "camera bottom"}
    wait_until(lambda: api.get("/api/status").json()["camera"] == "bottom", 10.0, "the bottom camera acknowledged")
    assert api.post("/api/camera", json={"camera": "front"}).status_code == 200
    wait_until(lambda: api.get("/api/status").json()["camera"] == "front", 10.0, "the front camera acknowledged")


def test_laser_config_round_trip(api):
    original = api.get("/api/config/laser").json()
    assert set(original) == {"baseline_m", "m_rad_per_px", "b_rad", "max_range_m"}
    changed = {"baseline_m": 0.07, "m_rad_per_px": 0.0021, "b_rad": -0.01, "max_range_m": 4.5}
    try:
        assert api.put("/api/config/laser", json=changed).json() == changed
        assert api.get("/api/config/laser").json() == changed
        bad = dict(changed, baseline_m=-1.0)
        assert field_errors(api.put("/api/config/laser", json=bad)) == [("body", "baseline_m")]
        missing = {k: v for k, v in changed.items() if k != "b_rad"}
        assert field_errors(api.put("/api/config/laser", json=missing)) == [("body", "b_rad")]
        assert api.get("/api/config/laser").json() == changed  # refused bodies change nothing
    finally:
        assert api.put("/api/config/laser", json=original).status_code == 200


# ------------------------------------------------------------------------------------------------
# Validation: 422 naming the field


@pytest.mark.parametrize(("path", "body", "loc"), [
    ("/api/commands/move", {"roll": 2}, ("body", "roll")),
    ("/api/commands/move", {"pitch": -1.5}, ("body", "pitch")),
    ("/api/commands/move", {"gaz": "up"}, ("body", "gaz")),
    ("/api/commands/move", {"yaw": [0.1]}, ("body", "yaw")),
    ("/api/commands/move", {"yaw": 0.1, "duration_s": 0}, ("body", "duration_s")),
    ("/api/commands/move", {"duration_s": 60}, ("body", "duration_s")),
    ("/api/commands/move", None, ("body",)),
    ("/api/mode", {"mode": "banana"}, ("body", "mode")),
    ("/api/mode", {}, ("body", "mode")),
    ("/api/mode", {"mode": 1}, ("body", "mode")),
    ("/api/camera", {"camera": "side"}, ("body", "camera")),
])
def test_validation_errors_name_the_field(api, path, body, loc):
    response = post(api, path, body)
    assert loc in field_errors(response)
    assert all(error["msg"] for error in response.json()["detail"])


# ------------------------------------------------------------------------------------------------
# Bad input: 4xx, never 5xx, and the station keeps running

JSON = {"content-type": "application/json"}
HOSTILE_BODIES = [
    b"",
    b"{",
    b'{"roll": 0.1',
    b'{"roll": 0.1,}',
    b"null",
    b"[]",
    b'"roll"',
    b"\x00\x01\x02",
    b"\xff\xfe\xfd",
    b'{"roll": NaN}',
    b'{"roll": Infinity}',
    b'{"pitch": -Infinity}',
    b'{"roll": 1e400}',
    b'{"roll": -1e400}',
    b'{"roll": 1e-400, "duration_s": NaN}',
    b'{"roll": ' + b"9" * 5000 + b"}",
    b'{"roll": ' + b"9" * 300 + b"}",
    b'{"roll": "\\ud800"}',
    b'{"roll": "\\u0000<script>alert(1)</script>"}',
    b'{"roll": "\'; DROP TABLE commands; --"}',
    b'{"roll": "../../../../etc/passwd"}',
    b'{"roll": {"$gt": 0}}',
    b"[" * 5000,
    b'{"a":' * 3000,
    '{"roll": "\u202e\U0001F4A9"}'.encode(),
]


@pytest.mark.parametrize("body", HOSTILE_BODIES, ids=lambda b: repr(b[:24]))
def test_hostile_move_bodies_get_4xx(api, body):
    response = api.post("/api/commands/move", content=body, headers=JSON)
    assert 400 <= response.status_code < 500, response.text[:300]
    json.loads(response.text)  # the error itself is valid JSON, whatever came in


@pytest.mark.parametrize("path", ["/api/mode", "/api/camera", "/api/config/laser"])
@pytest.mark.parametrize("body", [
    b'{"mode": "' + b"x" * 20000 + b'"}',
    b'{"camera": "\\udfff"}',
    b'{"baseline_m": NaN, "m_rad_per_px": Infinity, "b_rad": -Infinity, "max_range_m": 1e999}',
    b'{"baseline_m": 0.05, "m_rad_per_px": 0.003, "b_rad": 0.0, "max_range_m": 1e308}',
])
def test_hostile_settings_bodies_get_4xx(api, path, body):
    method = api.put if path == "/api/config/laser" else api.post
    response = method(path, content=body, headers=JSON)
    assert 400 <= response.status_code < 500, response.text[:300]


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded",
                                          "multipart/form-data; boundary=x", "application/xml", "garbage/!!"])
def test_wrong_content_types_get_422(api, content_type):
    response = api.post("/api/commands/move", content=b'{"roll": 0.1}', headers={"content-type": content_type})
    assert response.status_code == 422, response.text


def test_oversized_body_is_refused_unread(api):
    big = b'{"roll": 0.1, "padding": "' + b"x" * (2 * 1024 * 1024) + b'"}'
    response = api.post("/api/commands/move", content=big, headers=JSON)
    assert response.status_code == 413

    def chunks():
        yield b'{"roll": 0.1, "padding": "'
        for _ in range(64):
            yield b"x" * 32768
        yield b'"}'

    chunked = api.post("/api/commands/move", content=chunks(), headers=JSON)  # no Content-Length
    assert chunked.status_code == 413


@pytest.mark.parametrize(("method", "path"), [
    ("GET", "/api/commands/takeoff"),
    ("DELETE", "/api/status"),
    ("PATCH", "/api/config/laser"),
    ("POST", "/api/commands/self_destruct"),
    ("POST", "/api/commands/%00"),
    ("GET", "/api/status/../../etc/passwd"),
    ("GET", "/%2e%2e/%2e%2e/etc/passwd"),
    ("GET", "/" + "a" * 4000),
])
def test_wrong_methods_and_paths_get_4xx(api, method, path):
    response = api.request(method, path)
    assert 400 <= response.status_code < 500


def test_station_survives_the_bad_input(api, station):
    assert station.process.poll() is None
    status = api.get("/api/status").json()
    assert status["link"]["connected"] is True
    assert status["counters"]["errors"] == 0


# ------------------------------------------------------------------------------------------------
# Link down: commands 409, emergency still 200


def test_link_down_refuses_commands_but_not_emergency(start_station):
    own = start_station()
    assert own.sim_pid is not None
    os.kill(own.sim_pid, signal.SIGKILL)
    with httpx.Client(base_url=own.base_url, timeout=10.0) as api:
        wait_until(lambda: api.get("/api/status").json()["link"]["connected"] is False, 10.0, "link down")
        for path, body in (("/api/commands/takeoff", None), ("/api/commands/move", {"yaw": 0.1}),
                           ("/api/commands/hover", None), ("/api/commands/land", None),
                           ("/api/camera", {"camera": "bottom"})):
            refused = post(api, path, body)
            assert refused.status_code == 409, path
            assert refused.json()["detail"].startswith("link down"), refused.text
        assert post(api, "/api/commands/emergency").status_code == 200
        assert api.get("/api/status").status_code == 200
    assert own.process.poll() is None  # the station outlives its drone


# ------------------------------------------------------------------------------------------------
# WebSockets


async def _next_binary(ws) -> bytes:
    while isinstance(message := await asyncio.wait_for(ws.recv(), 10.0), str):
        pass
    return message


async def _next_text(ws) -> dict:
    while not isinstance(message := await asyncio.wait_for(ws.recv(), 10.0), str):
        pass
    return json.loads(message)


def test_video_delivers_jpegs_and_answers_layer_messages(station):
    async def run() -> None:
        async with websockets.connect(f"{station.ws_url}/ws/video", max_size=2**23) as ws:
            image = cv2.imdecode(np.frombuffer(await _next_binary(ws), np.uint8), cv2.IMREAD_COLOR)
            assert image is not None and image.shape == (360, 640, 3)

            await ws.send(json.dumps({"layers": ["flow", "laser"]}))
            assert await _next_text(ws) == {"layers": ["flow", "laser"]}
            await ws.send(json.dumps({"layers": []}))
            assert await _next_text(ws) == {"layers": []}

            for bad in ('{"layers": ["flow", "banana"]}', '{"layers": "flow"}', '{"layers": [1]}', "not json",
                        "[1, 2]", "x" * 10000, "[" * 4000, "\ufffd", b"\x00binary"):
                await ws.send(bad)
                error = await _next_text(ws)
                assert set(error) == {"error"} and error["error"], bad[:30]
            assert "banana" in (await _error_for(ws, '{"layers": ["banana"]}'))

            await ws.send(json.dumps({"layers": list(LAYERS)}))
            assert await _next_text(ws) == {"layers": sorted(LAYERS)}
            await _next_binary(ws)  # still streaming after all that
            await _next_binary(ws)

    asyncio.run(run())


async def _error_for(ws, message: str) -> str:
    await ws.send(message)
    return (await _next_text(ws))["error"]


def test_video_viewers_are_counted(station, api):
    async def run() -> None:
        viewers = [await websockets.connect(f"{station.ws_url}/ws/video", max_size=2**23) for _ in range(3)]
        try:
            for ws in viewers:
                await _next_binary(ws)
            assert (await asyncio.to_thread(api.get, "/api/status")).json()["viewers"]["video"] >= 3
        finally:
            for ws in viewers:
                await ws.close()

    asyncio.run(run())


def test_telemetry_arrives_at_20_hz_or_more(api, station):
    async def run() -> list[dict]:
        async with websockets.connect(f"{station.ws_url}/ws/telemetry") as ws:
            await asyncio.wait_for(ws.recv(), 10.0)
            messages, end = [], time.monotonic() + 2.0
            while time.monotonic() < end:
                messages.append(json.loads(await asyncio.wait_for(ws.recv(), 5.0)))
            await ws.send("ignored")  # a telemetry viewer's text does not end its stream
            await asyncio.wait_for(ws.recv(), 5.0)
            return messages

    messages = asyncio.run(run())
    assert len(messages) >= 40, f"{len(messages) / 2.0:.1f} Hz"
    for message in messages:  # the typed model, whose schema the station serves, is what goes out
        Telemetry.model_validate(message)
    assert api.get("/api/telemetry/schema").json() == Telemetry.model_json_schema()
    last = messages[-1]
    for key in ("t_s", "flight_state", "mode", "attitude", "altitude_m", "imu", "flow", "laser", "pose", "link",
                "fps", "latency_ms", "counters"):
        assert key in last, key
    assert set(last["attitude"]) == {"roll_rad", "pitch_rad", "yaw_rad"}
    assert len(last["imu"]["accel_mps2"]) == 3 and len(last["imu"]["gyro_rad_s"]) == 3
    assert last["link"]["connected"] is True
    assert last["pose"]["truth"] is not None  # the simulated drone tells its truth
    times = [m["t_s"] for m in messages]
    assert times == sorted(times) and times[-1] > times[0]
    ekf = last["pose"]["ekf"]  # the EKF runs in the pipeline: its pose, uncertainty and map state
    assert ekf is not None
    assert len(ekf["p_B_in_W_m"]) == 3 and len(ekf["position_sigma_m"]) == 3
    assert np.array(ekf["position_covariance"]).shape == (3, 3)
    assert ekf["status"] in {"ok", "lost", "waiting_for_target", "target_acquired", "bad_frame"}
    assert ekf["phase"] in {"on_ground", "acquiring", "tracking", "recovering"} and ekf["phase_reason"]
    assert np.array(ekf["pose_covariance"]).shape == (6, 6)
    assert isinstance(ekf["vision_ok"], bool)
    assert last["camera"] in ("front", "bottom")


def test_ekf_reset_in_flight_restarts_the_filter_and_says_so(api, station):
    async def ekf_phases(seconds: float) -> list[dict]:
        async with websockets.connect(f"{station.ws_url}/ws/telemetry") as ws:
            seen, end = [], time.monotonic() + seconds
            while time.monotonic() < end:
                message = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
                if message["pose"]["ekf"] is not None:
                    seen.append(message["pose"]["ekf"])
            return seen

    assert post(api, "/api/commands/takeoff").status_code == 200
    wait_until(lambda: flight_state(api) in {"hovering", "flying"}, 15.0, "hovering after take-off")
    before = asyncio.run(ekf_phases(1.0))
    assert before[-1]["phase"] == "tracking" and before[-1]["target_acquired"], before[-1]
    response = post(api, "/api/ekf/reset")
    assert response.status_code == 200 and response.json()["command"] == "ekf reset"
    seen = asyncio.run(ekf_phases(4.0))
    recovering = [e for e in seen if e["phase"] == "recovering"]
    assert recovering and "reset by the operator" in recovering[0]["phase_reason"], [e["phase"] for e in seen]
    assert seen[-1]["phase"] == "tracking", seen[-1]  # facing the target: re-initialised from it at once
    assert post(api, "/api/commands/land").status_code == 200
    wait_until(lambda: flight_state(api) in ON_THE_GROUND, 20.0, "landed after land")