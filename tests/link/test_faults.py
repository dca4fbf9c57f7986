"""The fault-injecting relay: its SPEC grammar (hostile strings refused, each with its reason), and the
relay between a real ArDroneLink and the simulated drone on loopback (real sockets, real H.264):
what it drops is what the link counts lost, a cut video stream comes back, a rebooted drone is
configured again."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time

import pytest

from gcs.config import ArDroneLinkConfig, Config
from gcs.errors import ConfigError
from gcs.link.ardrone.client import ArDroneLink
from gcs.link.faults import FaultSpec, parse_fault_spec
from gcs.messages import FlightState, Move, TakeOff
from gcs.sim.firmware import SimDrone, SimServer

# ------------------------------------------------------------------------------------------------
# The SPEC


def test_the_documented_example_parses_to_what_it_says():
    spec = parse_fault_spec("loss=0.1,burst=0.1/3,reorder=0.01,dup=0.01,delay=0.02,video_cut=20,reboot=40")
    assert spec == FaultSpec(loss=0.1, burst_s=0.1, burst_every_s=3.0, reorder=0.01, dup=0.01, delay_s=0.02,
                             video_cut_at_s=20.0, reboot_at_s=40.0)
    assert spec.video_cut_s == 0.5 and spec.reboot_s == 1.0


def test_every_key_with_spaces_and_optional_parts():
    spec = parse_fault_spec(" at_loss = 0.5 , video_cut=3/2, video_stall=4/1.5 , reboot=9/0.25, seed=7 ")
    assert (spec.at_loss, spec.video_cut_at_s, spec.video_cut_s) == (0.5, 3.0, 2.0)
    assert (spec.video_stall_at_s, spec.video_stall_s, spec.reboot_at_s, spec.reboot_s, spec.seed) == (4.0, 1.5, 9.0,
                                                                                                      0.25, 7)


def test_bursts_fall_every_period_from_the_first_period_on():
    spec = parse_fault_spec("burst=0.1/3")
    assert not spec.in_burst(0.05)  # not at the start: the link is made first
    assert spec.in_burst(3.0) and spec.in_burst(3.09) and not spec.in_burst(3.1)
    assert spec.in_burst(6.05) and not spec.in_burst(5.99)


@pytest.mark.parametrize(("spec", "says"), [
    ("", "empty SPEC"),
    ("   ", "empty SPEC"),
    ("loss", "expected key=value"),
    ("loss=", "expected key=value"),
    ("=0.1", "expected key=value"),
    ("loss=0.1,", "expected key=value"),
    ("loss=0.1,,dup=0.1", "expected key=value"),
    ("los=0.1", "unknown key 'los'"),
    ("LOSS=0.1", "unknown key"),
    ("loss=0.1,loss=0.2", "given twice"),
    ("loss=1.5", "outside [0, 1]"),
    ("loss=-0.1", "outside [0, 1]"),
    ("loss=nan", "not a finite number"),
    ("loss=inf", "not a finite number"),
    ("loss=1e999", "not a finite number"),
    ("loss=0x10", "not a number"),
    ("loss=ten", "not a number"),
    ("loss=0.1/2", "expected X, got 2 parts"),
    ("burst=3", "expected X/Y, got 1 parts"),
    ("burst=0.1/3/4", "expected X/Y, got 3 parts"),
    ("burst=0/3", "outside (0"),
    ("burst=3/3", "leaves no link at all"),
    ("burst=4/3", "outside (0, 3]"),
    ("burst=0.1/0", "outside (0"),
    ("delay=3", "outside [0, 2]"),
    ("delay=-0.01", "outside [0, 2]"),
    ("video_cut=-1", "outside [0"),
    ("video_cut=5/0", "outside (0, 60]"),
    ("video_cut=1e300", "outside [0, 1e+06]"),
    ("video_stall=5", "expected X/Y"),
    ("reboot=5/100", "outside (0, 60]"),
    ("seed=-1", "whole number"),
    ("seed=1.5", "whole number"),
    ("seed=" + "9" * 30, "whole number"),
    ("loss=0.1;dup=0.1", "not a number"),
    ("loss=0.1\x00", "not printable ASCII"),
    ("loss=0.1\n", "not printable ASCII"),
    ("loss=０.1", "not printable ASCII"),  # a full-width digit
    ("loss=0.1," * 100, "at most 500"),
])
def test_a_hostile_spec_is_refused_saying_why(spec, says):
    with pytest.raises(ConfigError) as refused:
        parse_fault_spec(spec)
    assert says in str(refused.value), str(refused.value)
    assert str(refused.value).startswith("link faults:")


def test_a_reboot_needs_something_that_can_reboot_the_drone():
    with pytest.raises(ConfigError, match="reboot= needs the simulated drone"):
        ArDroneLink(ArDroneLinkConfig(host="127.0.0.1"), faults=parse_fault_spec("reboot=5"))


# ------------------------------------------------------------------------------------------------
# The relay, between the station's link and the simulated drone


def _link(server: SimServer, spec: str) -> ArDroneLink:
    config = ArDroneLinkConfig(host="127.0.0.1", navdata_port=server.ports["navdata"],
                               video_port=server.ports["video"], at_port=server.ports["at"],
                               control_port=server.ports["control"])
    return ArDroneLink(config, sim_truth=True, faults=parse_fault_spec(spec), reboot=server.reboot)


async def _wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.01)


class _Frames:
    """Takes the link's frames and notes when each came (monotonic s)."""

    def __init__(self, link: ArDroneLink) -> None:
        self.times: list[float] = []
        self.frame_t_s: list[float] = []
        self.imu = 0
        self.imu_t_s: list[float] = []
        self._tasks = [asyncio.create_task(self._frames(link)), asyncio.create_task(self._imu(link))]

    async def _frames(self, link: ArDroneLink) -> None:
        async for frame in link.frames():
            self.times.append(time.monotonic())
            self.frame_t_s.append(frame.t_s)

    async def _imu(self, link: ArDroneLink) -> None:
        async for sample in link.imu():
            self.imu += 1
            self.imu_t_s.append(sample.t_s)

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)


def _run(scenario) -> None:
    asyncio.run(asyncio.wait_for(scenario(), timeout=90))


@contextlib.asynccontextmanager
async def _flying(server: SimServer, spec: str):
    """``(server, link, frames)``: the simulated drone, the station's link to it through a relay doing
    ``spec``, and the frames and IMU samples read off the link; all stopped at the end."""
    await server.start()
    link = _link(server, spec)
    await link.start()
    frames = _Frames(link)
    try:
        yield server, link, frames
    finally:
        await frames.close()
        await link.stop()
        await server.stop()


def _server() -> SimServer:
    return SimServer(SimDrone(Config()), "127.0.0.1", 0, 0, 0, 0)


@pytest.mark.slow
def test_navdata_loss_and_bursts_are_counted_as_the_relay_did_them():
    async def scenario():
        async with _flying(_server(), "loss=0.1,burst=0.15/1.2,dup=0.02,reorder=0.02,delay=0.01,at_loss=0.05,seed=3") as (server, link, frames):
            await _wait_for(lambda: link.state is not None and link.state.truth is not None, 10, "full navdata")
            await asyncio.sleep(4.0)  # three bursts at least
            health = link.health()
            injected = health.injected
            assert health.connected
            assert injected.navdata_dropped > 0.06 * (injected.navdata_dropped + injected.navdata_relayed)  # 10 % and bursts
            # Every datagram the relay dropped after the handshake is a gap in the drone's count, and
            # so is one it held back behind a newer one (then dropped as late, as duplicates are).
            assert 0.8 * injected.navdata_dropped <= health.navdata_lost
            assert health.navdata_lost <= injected.navdata_dropped + injected.navdata_reordered
            # Each copy and each datagram sent after a newer one is dropped as late; within 10 %: one
            # held back and then lost for real on the way (a loaded machine's socket buffers) is
            # neither late nor a drop (a CI run at load 20 saw 30 drops of 31).
            assert health.navdata.drops >= 0.9 * (injected.navdata_duplicated + injected.navdata_reordered)
            # A burst is a gap unless a loaded drone sent its datagrams of that time late, in a clump.
            assert health.navdata_gaps >= 1 and 0.15 <= health.navdata_longest_gap_s < 1.0
            assert injected.at_dropped > 0
            assert health.navdata_wakes == 0  # bursts of 0.1 s are under the 0.5 s timeout
            assert len(frames.times) > 30
            print(f"relayed {injected.navdata_relayed}, dropped {injected.navdata_dropped}; link lost "
                  f"{health.navdata_lost} in {health.navdata_gaps} gaps, longest {health.navdata_longest_gap_s:.3f} s")

    _run(scenario)


@pytest.mark.slow
def test_a_video_cut_in_flight_gives_frames_again_within_a_second_of_the_drone_accepting():
    async def scenario():
        async with _flying(_server(), "video_cut=1000/1.5") as (server, link, frames):  # cut by hand below, once flying
            await _wait_for(lambda: len(frames.times) > 10, 15, "video")
            link.send(TakeOff())
            await _wait_for(lambda: link.state.flight_state is FlightState.HOVERING, 15, "hovering")
            link._relay.cut_video(1.5)
            cut_s = time.monotonic()
            await _wait_for(lambda: link.health().injected.video_accepting_s is not None, 5, "accepting again")
            accepting_s = link._relay._video_accepting_s
            assert accepting_s - cut_s >= 1.5
            await _wait_for(lambda: frames.times[-1] > accepting_s, 3, "frames after the cut")
            again_s = next(t for t in frames.times if t > accepting_s) - accepting_s
            print(f"frames again {again_s:.3f} s after the drone accepted connections")
            assert again_s < 1.0
            assert not any(cut_s + 0.05 < t < accepting_s for t in frames.times)  # it was cut
            assert link.health().video_reconnects == 1

    _run(scenario)


@pytest.mark.slow
def test_a_drone_rebooted_in_flight_is_found_again_and_configured_again():
    async def scenario():
        async with _flying(_server(), "reboot=1000/1") as (server, link, frames):
            await _wait_for(lambda: link.state is not None and link.state.truth is not None, 10, "full navdata")
            link.send(TakeOff())
            await _wait_for(lambda: link.state.flight_state is FlightState.HOVERING, 15, "hovering")
            link._relay.reboot_drone(1.0)
            rebooted_s = time.monotonic()
            assert server.drone.counters.reboots == 1
            await _wait_for(lambda: not link.health().connected, 3, "link down")
            # Found again, and configured again: full navdata (IMU samples) with the truth option.
            imu = frames.imu
            await _wait_for(lambda: link.health().connected and frames.imu > imu + 100, 10, "IMU again")
            await _wait_for(lambda: link.state.truth is not None, 5, "the truth option again")
            frames_before = len(frames.times)
            await _wait_for(lambda: len(frames.times) > frames_before + 5, 10, "video again")
            health = link.health()
            assert health.navdata_wakes >= 1 and health.video_reconnects >= 1
            assert health.injected.drone_reboots == 1
            # Its clock started again, but time goes on for whatever integrates the samples, and
            # the frames after the reboot are on the IMU's clock still.
            assert link._decoder.clock_restarts == 1
            assert all(b > a for a, b in zip(frames.imu_t_s, frames.imu_t_s[1:]))
            steps = [b - a for a, b in zip(frames.imu_t_s, frames.imu_t_s[1:])]
            assert 1.0 < max(steps) < 4.0  # the reboot's silence, as long as it was
            assert abs(frames.frame_t_s[-1] - frames.imu_t_s[-1]) < 0.5
            print(f"after a reboot of 1 s: IMU and video again {time.monotonic() - rebooted_s:.2f} s after it")

    _run(scenario)


@pytest.mark.slow
def test_a_move_without_navdata_for_longer_than_configured_becomes_a_hover_and_a_short_burst_does_not():
    async def scenario():
        async with _flying(_server(), "burst=0.2/1000") as (server, link, frames):  # 0.2 s bursts: under hover_when_silent_s (0.5)
            await _wait_for(lambda: link.state is not None and link.state.truth is not None, 10, "full navdata")
            link.send(TakeOff())
            await _wait_for(lambda: link.state.flight_state is FlightState.HOVERING, 15, "hovering")
            link.send(Move(pitch=0.0, yaw=0.3))
            await asyncio.sleep(0.3)
            assert server.drone.dynamics.flight_state is FlightState.FLYING
            link._relay.spec = dataclasses.replace(link._relay.spec, burst_every_s=link._relay._now() + 0.05)
            await asyncio.sleep(0.6)  # the burst came and went
            assert link.health().failsafe_hovers == 0 and link._commander.moving
            link._relay.spec = dataclasses.replace(link._relay.spec, burst_s=0.9,
                                                   burst_every_s=link._relay._now() + 0.05)
            await _wait_for(lambda: link.health().failsafe_hovers == 1, 2, "the failsafe")
            assert not link._commander.moving
            await _wait_for(lambda: link.health().connected, 3, "navdata again")
            await _wait_for(lambda: link.state.flight_state is FlightState.HOVERING, 3, "hovering again")

    _run(scenario)


@pytest.mark.slow
def test_a_stalled_video_stream_comes_back_on_its_connection_and_a_long_stall_is_reconnected():
    async def scenario():
        async with _flying(_server(), "video_stall=1000/1") as (server, link, frames):
            await _wait_for(lambda: len(frames.times) > 10, 15, "video")
            link._relay.stall_video(1.0)  # under VIDEO_SILENCE_S: the connection is kept
            await asyncio.sleep(1.0)
            count = len(frames.times)
            await _wait_for(lambda: len(frames.times) > count + 3, 10, "frames after a short stall")
            assert link.health().video_reconnects == 0
            link._relay.stall_video(3.0)  # over it: the link gives up on the connection and makes another
            await _wait_for(lambda: link.health().video_reconnects == 1, 6, "a reconnection")
            count = len(frames.times)
            await _wait_for(lambda: len(frames.times) > count + 3, 10, "frames after a long stall")
            assert link.health().injected.video_stalls == 2

    _run(scenario)


@pytest.mark.parametrize(("argv", "says"), [
    (["serve", "--link-faults", "loss=2", "--no-record"], "link faults: 'loss=2': 2 is outside [0, 1]"),
    (["serve", "--link-faults", "burst=1/1", "--no-record"], "leaves no link at all"),
    (["serve", "--link-faults", "reboot=5", "--source", "ardrone://192.168.1.1", "--no-record"],
     "reboot= needs the simulated drone"),
    (["serve", "--link-faults", "loss=0.1", "--source", "corridor.mcap", "--no-record"],
     "link faults are for a live drone"),
    (["eval", "--link-faults", "loss=0.1", "--duration", "1"], "--link-faults is for --live flights"),
])
def test_a_bad_link_faults_option_exits_2_with_one_line_before_anything_starts(argv, says, capsys):
    from gcs.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err, err
    assert err.count("\n") == 1, err
