"""The live harness: ``gcs serve`` flown over REST in real time, as an operator flies it."""

from __future__ import annotations

import asyncio
import json
import math

import httpx
import numpy as np
import pytest

from gcs.cli import main
from gcs.config import Config
from gcs.eval.live import LiveOptions, beyond_walls, fly_live, live_report
from gcs.eval.station import ServeProcess
from gcs.geometry import R_BC, project, quat_to_rotation
from gcs.sim.world import make_world
from tests.eval.conftest import TelemetryLog


@pytest.mark.slow
def test_waiting_on_the_ground_then_flying_the_corridor_keeps_the_ekf():
    """Today's operator: 20 s landed, take off, hover at the target, fly down the corridor. The EKF
    must not have drifted on the ground, must track, and must stay inside the walls."""
    options = LiveOptions("corridor", 0, duration_s=14.0, wait_s=20.0)
    result = live_report(fly_live(options), options, make_world("corridor", 0))
    ekf = result["ekf"]
    assert result["distance_m"] > 2.0 and not result["collided"]
    assert ekf["target_acquired_s"] is not None
    assert ekf["final_error_m"] <= ekf["final_error_goal_m"], ekf
    assert ekf["ok_fraction_after_acquisition"] >= 0.9, ekf["timeline"]
    assert ekf["beyond_walls"] == 0
    station = result["station"]
    assert station["imu_dropped"] == 0 and station["estimator_errors"] == 0
    assert station["estimator_frames"] <= station["frames_processed"] + 2 <= station["frames_in"] + 4
    assert all(v > 0 for v in station["cpu_percent"].values()), station["cpu_percent"]


def _target_in_view(truth: dict, corners_W: np.ndarray) -> bool:
    camera = Config().camera
    R_CW = (quat_to_rotation(np.array(truth["q_WB"])) @ R_BC).T
    p_C = (corners_W - np.array(truth["p_B_in_W_m"])) @ R_CW.T
    if np.any(p_C[:, 2] <= 0):
        return False
    uv = project(p_C, camera)
    return bool(np.all((uv >= 0) & (uv < (camera.width_px, camera.height_px))))


@pytest.mark.slow
def test_a_reset_with_the_target_out_of_view_says_so_and_the_target_brings_it_back():
    world = make_world("corridor", 0)

    async def scenario(station: ServeProcess) -> tuple[list[dict], float]:
        async with TelemetryLog(station.ws_url) as telemetry, \
                httpx.AsyncClient(base_url=station.base_url, timeout=5.0) as api:
            await api.post("/api/commands/takeoff")
            await telemetry.until(lambda m: m["flight_state"] == "hovering" and m["ekf_phase"]["phase"] == "tracking",
                                  20.0, "hovering and tracking")
            for _ in range(18):  # turn right, away from the target, as keys held would
                await api.post("/api/commands/move", json={"yaw": -0.5, "duration_s": 0.3})
                await asyncio.sleep(0.1)
            await api.post("/api/commands/hover")
            await telemetry.until(lambda m: not _target_in_view(m["pose"]["truth"], world.target_corners_W), 5.0,
                                  "target out of view")
            await asyncio.sleep(0.5)
            reset_at = len(telemetry.seen)
            assert (await api.post("/api/ekf/reset")).json()["command"] == "ekf reset"
            await asyncio.sleep(1.5)
            for _ in range(18):  # and back
                await api.post("/api/commands/move", json={"yaw": 0.5, "duration_s": 0.3})
                await asyncio.sleep(0.1)
            await api.post("/api/commands/hover")
            await asyncio.sleep(3.0)
            await api.post("/api/commands/land")
        return telemetry.seen[reset_at:]

    with ServeProcess() as station:
        after = asyncio.run(scenario(station))
    phases = [m["ekf_phase"] for m in after]
    recovering = next(i for i, p in enumerate(phases) if p["phase"] == "recovering")
    assert "reset by the operator" in phases[recovering]["reason"]
    assert not _target_in_view(after[recovering]["pose"]["truth"], world.target_corners_W)
    in_view = next(m for m in after[recovering:] if _target_in_view(m["pose"]["truth"], world.target_corners_W))
    back = next(m for m in after[recovering:] if m["pose"]["ekf"]["target_acquired"])
    assert back["pose"]["t_s"] - in_view["pose"]["t_s"] <= 2.0
    assert back["ekf_phase"]["phase"] == "tracking" and "re-initialised" in back["ekf_phase"]["reason"]
    errors = [np.linalg.norm(np.subtract(m["pose"]["ekf"]["p_B_in_W_m"], m["pose"]["truth"]["p_B_in_W_m"])) for m in after]
    assert max(errors) < 0.2, max(errors)


def test_an_estimate_beyond_a_wall_is_counted():
    world = make_world("corridor", 0)
    truth = np.array([[0.0, 0.0, 1.0]] * 4)
    estimate = np.array([[0.2, 0.1, 1.0],  # same room
                         [2.5, 0.0, 1.0],  # through the target's wall (x = 1.6)
                         [0.0, 0.0, -0.5],  # under the floor
                         [math.nan] * 3])  # no estimate
    assert beyond_walls(world, truth, estimate).tolist() == [False, True, True, False]


def test_live_arguments_are_checked(capsys):
    assert main(["eval", "--live", "--plot", "/tmp/never"]) == 2
    assert "--live" in capsys.readouterr().err
    assert main(["eval", "--wait", "0,20", "--duration", "1"]) == 2
    assert "--wait" in capsys.readouterr().err
    assert main(["eval", "--live", "--wait", "soon"]) == 2
    assert "--wait" in capsys.readouterr().err
    assert main(["eval", "--wait", "-3", "--duration", "1"]) == 2
    assert "≥ 0" in capsys.readouterr().err
    assert main(["eval", "--autopilot", "--live", "--ray"]) == 2
    assert "--live" in capsys.readouterr().err
    assert main(["eval", "--autopilot", "--live", "--sensors", "radar"]) == 2
    assert "--sensors" in capsys.readouterr().err


@pytest.mark.slow
def test_the_live_harness_flies_the_autopilot_and_scores_it_as_lock_step_does(capsys):
    """``gcs eval --autopilot --live``: engaged on a real gcs serve, it takes off, finds the target,
    searches and follows the corridor on its own; the harness scores it from the telemetry (whether
    it collides is the lock-step table's to measure, over many flights)."""
    assert main(["eval", "--autopilot", "--live", "--ideal", "--scenario", "corridor", "--seed", "0", "--duration",
                 "25", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    flight = result["autopilot"]
    states = flight["time_in_state_s"]
    assert {"take_off", "hover", "search"} <= set(states), flight["transitions"]  # (acquiring can be < 40 ms)
    flown_s = flight["collision_s"] if flight["collision"] else 25.0  # a collision ends the watch
    assert abs(sum(states.values()) - flown_s) < 1.0, (states, flight["collision_s"])  # every moment in a state
    changes = [(t["from"], t["to"]) for t in flight["transitions"]]
    assert changes[0][0] in ("manual", "take_off") and ("hover", "search") in changes, changes
    assert flight["transitions_count"] >= len(changes)
    assert flight["min_clearance_m"] is not None and (flight["collision"] or flight["min_clearance_m"] > 0.1)
    assert flight["distance_m"] > 0.5 and flight["mean_speed_mps"] > 0.0  # it went somewhere
    assert result["laser"] is True and result["ekf"]["target_acquired_s"] is not None
    assert result["station"]["estimator_errors"] == 0
