"""A real gcs serve records its session, survives being killed with its recording, and replays one."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from websockets.sync.client import connect

from gcs.config import Config
from gcs.eval.offline import evaluate_recording
from gcs.eval.run import fly
from gcs.eval.station import ServeProcess
from gcs.record.flight import RAW_NAVDATA, VIDEO
from gcs.record.mcapfile import McapContents, read_mcap
from gcs.record.repair import repair
from tests.server.conftest import wait_until

pytestmark = pytest.mark.slow


def _status(api: httpx.Client) -> dict:
    return api.get("/api/status").json()


def test_the_station_records_its_session_and_starts_and_stops_on_request():
    with ServeProcess() as station, httpx.Client(base_url=station.base_url, timeout=5) as api:
        wait_until(lambda: (_status(api)["recording"] or {}).get("messages", 0) > 100, 10.0, "messages recorded")
        first = api.get("/api/recordings").json()
        assert first["directory"] == str(station.record_dir)
        assert first["recording"]["file"].endswith("-sim.mcap")
        assert [f["name"] for f in first["files"]] == [first["recording"]["file"]]
        assert api.post("/api/recording/start").status_code == 409  # already recording
        stopped = api.post("/api/recording/stop")
        assert stopped.status_code == 200 and first["recording"]["file"] in stopped.json()["command"]
        assert api.post("/api/recording/stop").status_code == 409
        contents = McapContents()
        messages = sum(1 for _ in read_mcap(station.record_dir / first["recording"]["file"], contents))
        assert contents.stats.complete and messages > 100  # finished: summary and footer
        second = api.post("/api/recording/start")
        assert second.status_code == 200 and second.json()["file"] != first["recording"]["file"]
        assert len(api.get("/api/recordings").json()["files"]) == 2


def test_a_station_killed_mid_flight_leaves_a_recording_that_replays():
    with ServeProcess() as station, httpx.Client(base_url=station.base_url, timeout=5) as api:
        api.post("/api/commands/takeoff")
        wait_until(lambda: _status(api)["flight_state"] == "hovering", 15.0, "hovering")
        for _ in range(15):
            api.post("/api/commands/move", json={"yaw": -0.3, "duration_s": 0.3})
            time.sleep(0.1)
        name = _status(api)["recording"]["file"]
        station.process.kill()  # SIGKILL: no shutdown, no footer
        killed_ns = time.time_ns()
        station.process.wait()
        path = station.record_dir / name
        contents = McapContents()
        messages = [m for m in read_mcap(path, contents) if m.channel.topic in (RAW_NAVDATA, VIDEO)]
        navdata = [m.log_time_ns for m in messages if m.channel.topic == RAW_NAVDATA]
        shown = sum(m.channel.topic == VIDEO for m in messages)  # frames the station decoded live
        assert not contents.stats.complete
        assert killed_ns - max(navdata) <= 1.0e9, (killed_ns - max(navdata)) / 1e9  # ≤ 1 s lost
        run, figures, info = evaluate_recording(path)
        # The raw bytes give every frame the station saw (how many depends on the machine's load).
        assert run is not None and shown >= 10 and figures["frames"] >= shown and figures["errors"] == 0
        assert run.target_acquired_s is not None  # the flight's EKF, again from the file
        repaired = repair(path)
        assert repaired["messages"] > 0 and not repaired["complete"]


@pytest.fixture(scope="module")
def replaying(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "corridor-0.mcap"
    fly(Config(), "corridor", 0, 6.0, record=path)
    with ServeProcess(source=str(path)) as station, httpx.Client(base_url=station.base_url, timeout=5) as api:
        yield station, api


def test_a_replay_shows_the_recorded_flight_and_refuses_commands(replaying):
    station, api = replaying
    status = _status(api)
    assert status["replay"]["duration_s"] == pytest.approx(6.0, abs=0.1) and status["recording"] is None
    assert status["simulated"] is True
    refused = api.post("/api/commands/takeoff")
    assert refused.status_code == 409 and "replaying" in refused.json()["detail"]
    assert api.post("/api/commands/emergency").status_code == 409  # there is no drone to cut
    assert api.post("/api/recording/start").status_code == 409
    wait_until(lambda: _status(api)["counters"]["estimator_frames"] > 60, 20.0, "the flight through the pipeline")
    with connect(f"{station.ws_url}/ws/video") as viewer:
        for _ in range(5):
            viewer.recv()
        assert 0 < _status(api)["latency_ms"] < 1000  # frame handed over to JPEG out, on the station's clock


def test_a_replay_at_its_pace_processes_every_frame_and_ends_where_offline_does(replaying):
    station, api = replaying
    wait_until(lambda: api.get("/api/replay").json()["finished"], 20.0, "the end of the recording")
    # the last frame may still be with the estimators when the tape ends
    wait_until(lambda: (c := _status(api)["counters"])["estimator_frames"] == c["frames_in"], 5.0, "the last frame")
    counters = _status(api)["counters"]
    _, offline, _ = evaluate_recording(station.source)
    assert counters["frames_in"] == counters["estimator_frames"] == offline["frames"]  # nothing lost, nothing skipped
    assert counters["imu_samples"] == offline["imu_samples"]
    with connect(f"{station.ws_url}/ws/telemetry") as ws:
        p_B_in_W_m = json.loads(ws.recv())["pose"]["ekf"]["p_B_in_W_m"]
    assert p_B_in_W_m == pytest.approx(offline["final_ekf"]["p_B_in_W_m"], abs=1e-6)  # the same inputs in the same order


def test_a_replay_pauses_changes_speed_and_seeks(replaying):
    station, api = replaying
    paused = api.post("/api/replay/pause").json()
    assert not paused["playing"]
    time.sleep(0.5)
    assert api.get("/api/replay").json()["position_s"] == pytest.approx(paused["position_s"], abs=0.1)
    assert api.post("/api/replay/speed", json={"speed": 2.0}).json()["speed"] == 2.0
    assert api.post("/api/replay/speed", json={"speed": 20}).status_code == 422
    assert api.post("/api/replay/seek", json={"t_s": 99.0}).status_code == 422
    assert api.post("/api/replay/seek", json={"t_s": -1}).status_code == 422
    sought = api.post("/api/replay/seek", json={"t_s": 1.0}).json()
    assert sought["position_s"] == pytest.approx(1.0, abs=0.05)
    assert api.post("/api/replay/play").json()["playing"]
    wait_until(lambda: api.get("/api/replay").json()["finished"], 20.0, "the end of the recording")
    assert _status(api)["counters"]["estimator_frames"] > 60
