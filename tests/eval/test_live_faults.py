"""A live flight through a faulty link: ``gcs serve --link-faults`` with 10 % of the navdata lost and
100 ms bursts of none every 3 s, flown over REST as an operator flies it (take off, hover, turn
with the keys, hover), watched on the telemetry WebSocket and the status API."""

from __future__ import annotations

import asyncio
import time

import httpx
import numpy as np
import pytest

from gcs.config import Config
from gcs.eval.station import ServeProcess
from tests.eval.conftest import TelemetryLog

LOSSY = "loss=0.1,burst=0.1/3,seed=1"
FLIGHT_S = 12.0


async def _fly(station: ServeProcess) -> tuple[list[dict], dict, dict]:
    async with TelemetryLog(station.ws_url) as telemetry, \
            httpx.AsyncClient(base_url=station.base_url, timeout=10.0) as api:
        before = (await api.get("/api/status")).json()
        (await api.post("/api/commands/takeoff")).raise_for_status()
        await telemetry.until(lambda m: m["flight_state"] == "hovering", 30.0, "hovering")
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
    return telemetry.seen, before, after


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


CUT_AT_S, REBOOT_AT_S = 35.0, 45.0  # from the station's start: it is flying by then (ready in 10-25 s)


def _fly_through_a_cut_and_a_reboot() -> tuple[list[dict], list[dict]]:
    spec = f"video_cut={CUT_AT_S:g}/1,reboot={REBOOT_AT_S:g}/1"

    async def fly(station: ServeProcess) -> tuple[list[dict], list[dict]]:
        polls: list[dict] = []
        async with TelemetryLog(station.ws_url) as telemetry, \
                httpx.AsyncClient(base_url=station.base_url, timeout=10.0) as api:
            (await api.post("/api/commands/takeoff")).raise_for_status()
            while True:
                status = (await api.get("/api/status")).json()
                polls.append(status)
                if status["uptime_s"] > REBOOT_AT_S + 12.0:
                    break
                await asyncio.sleep(0.2)
            assert station.process.poll() is None, "the station died"
        return telemetry.seen, polls

    with ServeProcess(record=False, link_faults=spec) as station:
        return asyncio.run(fly(station))


@pytest.fixture(scope="module")
def cut_and_reboot() -> tuple[list[dict], list[dict]]:
    """One flight for the tests below (a minute of a station's time)."""
    return _fly_through_a_cut_and_a_reboot()


@pytest.mark.slow
def test_a_video_cut_and_a_drone_reboot_in_flight_are_ridden_out_and_the_drone_reconfigured(cut_and_reboot):
    seen, polls = cut_and_reboot
    assert polls[0]["uptime_s"] < CUT_AT_S - 5.0, "the station took too long to start for this test's timeline"
    last = polls[-1]
    link = last["link"]
    changes = []
    for m in seen:
        ekf = m["pose"]["ekf"]
        step = None if ekf is None else (ekf["phase"], ekf["status"])
        if step is not None and (not changes or changes[-1][1:] != step):
            changes.append((round(m["t_s"] or 0.0, 2), *step))
    print(f"after a video cut and a reboot: {link['video_reconnects']} video reconnections, {link['navdata_wakes']} "
          f"navdata wakes, longest navdata gap {link['navdata_longest_gap_s']:.2f} s, failsafe hovers "
          f"{link['failsafe_hovers']}; IMU samples dropped {last['counters']['imu_dropped']}")
    print("EKF phase and status as they changed:", changes)
    assert link["injected"]["video_cuts"] == 1 and link["injected"]["drone_reboots"] == 1
    assert link["video_reconnects"] >= 2 and link["navdata_wakes"] >= 1
    # Found again and configured again: full navdata with the simulator's truth, and video.
    end = [m for m in seen if m["pose"]["truth"] is not None][-25:]
    assert len(end) == 25 and all(m["link"]["connected"] for m in end)
    assert last["link"]["video"]["age_s"] < 1.0 and last["counters"]["imu_dropped"] == 0
    assert last["flight_state"] == "hovering"  # the drone kept hovering
    # The EKF rode out the IMU gap: coasting through it on a grown covariance (a quiet machine), or
    # losing its way and finding the target again (a loaded one, whose frames stall too), it ends
    # tracking. Whether an "ok" on the way was honest is the next test's.
    assert changes and changes[-1][1] == "tracking", changes


def _wrong_oks(seen: list[dict]) -> list[tuple]:
    """The telemetry messages whose EKF said ok more than 1 m from the truth."""
    wrong = []
    for m in seen:
        ekf, truth = m["pose"]["ekf"], m["pose"]["truth"]
        if ekf is not None and truth is not None and ekf["status"] == "ok":
            error_m = float(np.linalg.norm(np.subtract(ekf["p_B_in_W_m"], truth["p_B_in_W_m"])))
            if error_m > 1.0:
                wrong.append((m["pose"]["t_s"], round(error_m, 3), ekf["p_B_in_W_m"], truth["p_B_in_W_m"],
                              ekf["position_sigma_m"], ekf["phase"]))
    return wrong


@pytest.mark.slow
def test_after_a_drone_reboot_the_ekf_never_says_ok_more_than_a_metre_off(cut_and_reboot):
    """Also on a loaded machine, whose station keeps fewer frames: a frame far from its prediction
    once made the filter confidently wrong (the iterated vision update is what holds it)."""
    seen, _ = cut_and_reboot
    wrong = _wrong_oks(seen)
    assert not wrong, wrong[:3]
