"""The vision steps on rendered flights with known truth (poses scripted, no dynamics)."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.config import CameraConfig, Config, LaserConfig
from gcs.geometry import euler_zyx_to_quat
from gcs.link.ardrone.pave import PaveSplitter, decode_pave_frames
from gcs.link.video import H264Decoder
from gcs.messages import ImuSample
from gcs.sim.firmware import VideoEncoder
from gcs.sim.render import Renderer
from gcs.sim.world import make_world
from gcs.vision.flow import FlowBalancer
from gcs.vision.laser import RangeFinder

DT = 1.0 / 30.0
HEADING = -np.pi / 2  # the corridor runs along −y: its left wall is x = 1.6, its right wall x = −0.6
CENTRE_X = 0.5
HEIGHT = 1.0
LOOK_AHEAD_M = 3.0


def gyro(t0: float, t1: float, rate_rad_s) -> list[ImuSample]:
    times = np.arange(t1, t0, -1.0 / 200.0)[::-1]
    return [ImuSample(float(t), np.array([0.0, 0.0, 9.81]), np.asarray(rate_rad_s, float)) for t in times]


def solid_stretches(world, spacing_m: float = 0.25) -> list[float]:
    """Start positions (y) where both walls stand within reach over the next few metres.

    Side openings (alcoves) are free space, and flow balancing rightly turns towards them; the
    off-centre test wants walls only, so it flies where the ray casts find both walls close.
    """
    starts, previous_ok = [], False
    for y in np.arange(-0.5, -17.0, -spacing_m):
        along = np.array([[CENTRE_X, yy, HEIGHT] for yy in np.arange(y, y - LOOK_AHEAD_M, -spacing_m)])
        left = world.ray_cast(along, np.tile([1.0, 0.0, 0.0], (len(along), 1)))
        right = world.ray_cast(along, np.tile([-1.0, 0.0, 0.0], (len(along), 1)))
        ok = bool(np.all(left < 1.2) and np.all(right < 1.2))
        if ok and not previous_ok:
            starts.append(float(y))
        previous_ok = ok
    return starts


@pytest.fixture(scope="module", params=[0, 1], ids=["seed0", "seed1"])
def corridor(request):
    world = make_world("corridor", request.param)
    return world, Renderer(world, CameraConfig(), LaserConfig(), seed=request.param)


@pytest.mark.slow
@pytest.mark.parametrize("offset_m, turn", [(+0.35, -1), (-0.35, +1)], ids=["left-of-centre", "right-of-centre"])
def test_off_centre_flight_turns_towards_the_centre(corridor, offset_m, turn):
    """Left of centre the left wall is nearer: more flow on the left, Ω > 0 (the autopilot turns right)."""
    world, renderer = corridor
    starts = solid_stretches(world)
    assert len(starts) >= 2
    speed = 0.9
    q_WB = euler_zyx_to_quat(0.0, 0.0, HEADING)
    for y0 in starts[:2]:
        balancer = FlowBalancer()
        for k in range(10):
            p = np.array([CENTRE_X + offset_m, y0 - speed * k * DT, HEIGHT])
            image = renderer.render(p, q_WB, k).image
            result = balancer.step(image, k * DT, gyro((k - 1) * DT, k * DT, [0.0, 0.0, 0.0]) if k else [])
            if k == 0:
                continue
            assert np.sign(result.omega) == -turn, (y0, k, result.omega)
            assert result.confidence > 0.5


@pytest.mark.slow
def test_pure_yaw_in_the_middle_is_balanced_after_derotation(corridor):
    world, renderer = corridor
    rate = np.array([0.0, 0.0, 0.6])
    balancer = FlowBalancer()
    y0 = solid_stretches(world)[0]
    for k in range(12):
        q_WB = euler_zyx_to_quat(0.0, 0.0, HEADING + rate[2] * k * DT)
        image = renderer.render(np.array([CENTRE_X, y0, HEIGHT]), q_WB, k).image
        result = balancer.step(image, k * DT, gyro((k - 1) * DT, k * DT, rate) if k else [])
        if k:
            assert result.derotated
            assert abs(result.omega) < 0.1, (k, result.omega)
            assert result.confidence < 0.3  # nothing but noise is left to steer by


@pytest.fixture(scope="module")
def end_wall():
    """Facing the corridor's end wall (y = −18) from its centre line."""
    world = make_world("corridor", 0)
    return Renderer(world, CameraConfig(), LaserConfig(), seed=3)


@pytest.mark.slow
def test_laser_range_facing_a_wall_within_5_percent(end_wall):
    q_WB = euler_zyx_to_quat(0.0, 0.0, HEADING)
    for k, range_m in enumerate(np.linspace(0.25, 2.5, 10)):
        render = end_wall.render(np.array([CENTRE_X, -18.0 + range_m, HEIGHT]), q_WB, k)
        assert render.laser_range_m == pytest.approx(range_m, abs=1e-6)
        reading = RangeFinder().step(render.image, 0.0)
        assert reading.valid, (range_m, reading.reason)
        assert reading.range_m == pytest.approx(render.laser_range_m, rel=0.05)


@pytest.mark.slow
def test_laser_ttc_approaching_at_constant_speed_within_15_percent(end_wall):
    speed = 0.8
    q_WB = euler_zyx_to_quat(0.0, 0.0, HEADING)
    finder = RangeFinder()
    checked = 0
    for k in range(72):
        range_m = 2.5 - speed * k * DT
        render = end_wall.render(np.array([CENTRE_X, -18.0 + range_m, HEIGHT]), q_WB, k)
        reading = finder.step(render.image, k * DT)
        assert reading.valid
        if k >= 15:  # the α-β filter has settled
            assert reading.ttc_s == pytest.approx(render.laser_range_m / speed, rel=0.15), k
            checked += 1
    assert checked > 50


@pytest.mark.slow
def test_flow_expansion_ttc_approaching_the_end_wall(end_wall):
    """The second TTC cue: divergence of the central flow, without the laser."""
    speed = 0.8
    q_WB = euler_zyx_to_quat(0.0, 0.0, HEADING)
    balancer = FlowBalancer()
    for k in range(45):
        range_m = 3.0 - speed * k * DT
        image = end_wall.render(np.array([CENTRE_X, -18.0 + range_m, HEIGHT]), q_WB, k).image
        result = balancer.step(image, k * DT, gyro((k - 1) * DT, k * DT, [0.0, 0.0, 0.0]) if k else [])
        if k >= 20:
            assert result.ttc_s == pytest.approx(range_m / speed, rel=0.2), k


class WireVideo:
    """Frames through the simulated drone's H.264 encoder and PaVE framing, then the station's
    splitter and decoder, as they travel on the wire."""

    def __init__(self) -> None:
        self._encoder = VideoEncoder(Config())
        self._splitter = PaveSplitter()
        self._decoder = H264Decoder()

    def __call__(self, k: int, image: np.ndarray) -> np.ndarray:
        frames = []
        for data, _ in self._encoder.encode(k * DT, k, image):
            for packet in self._splitter.feed(data):
                frames.extend(decode_pave_frames(self._decoder, packet))
        assert len(frames) == 1
        return frames[0].image


@pytest.mark.slow
def test_laser_through_h264_on_a_fast_approach_with_the_drone_swaying(end_wall):
    """2.5 m to 0.3 m at 0.9 m/s, yawing ±0.25 rad and pitched forward, every frame through H.264:
    the dot is read in nearly every frame, and nearly always within 0.2 m."""
    finder, video = RangeFinder(), WireVideo()
    read = within = 0
    frames = int((2.5 - 0.3) / 0.9 / DT)
    for k in range(frames):
        range_m = 2.5 - 0.9 * k * DT
        yaw = 0.25 * np.sin(2.0 * k * DT)
        q_WB = euler_zyx_to_quat(0.0, 0.08, HEADING + yaw)
        render = end_wall.render(np.array([CENTRE_X, -18.0 + range_m, HEIGHT]), q_WB, k)
        assert render.laser_pixel is not None
        reading = finder.step(video(k, render.image), k * DT)
        read += reading.valid
        within += reading.valid and abs(reading.range_m - render.laser_range_m) <= 0.2
    assert read >= 0.95 * frames and within >= 0.95 * frames, (read, within, frames)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_laser_through_h264_sees_no_dot_down_the_corridor(seed):
    """Flying down the corridor (its end far beyond the laser's 3 m), pitched forward as in
    flight and yawing a little, through H.264: the far floor's green patches in the dot's band
    are not read as a dot (the finder that took a dot's green level for it read one in half of
    such frames; this one reads 2-3 %, small round green pieces of the floor's patterns)."""
    world = make_world("corridor", seed)
    renderer, finder, video = Renderer(world, CameraConfig(), LaserConfig(), seed=seed), RangeFinder(), WireVideo()
    false_dots = frames = 0
    for k, y in enumerate(np.arange(-0.5, -12.0, -0.9 * DT)):
        q_WB = euler_zyx_to_quat(0.0, 0.1, HEADING + 0.1 * np.sin(1.5 * k * DT))
        render = renderer.render(np.array([CENTRE_X, y, HEIGHT]), q_WB, k)
        if render.laser_pixel is not None:
            continue
        frames += 1
        false_dots += finder.step(video(k, render.image), k * DT).valid
    assert frames > 300 and false_dots <= 0.05 * frames, (false_dots, frames)
