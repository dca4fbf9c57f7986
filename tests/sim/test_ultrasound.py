"""The simulated ultrasound altimeter (``gcs.sim.ultrasound``): range to what is below, its rate,
its noise, tilt, no echo, a bad rate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs.config import UltrasoundConfig
from gcs.errors import SimError
from gcs.geometry import euler_zyx_to_quat
from gcs.sim.ultrasound import Ultrasound
from gcs.sim.world import make_world

LEVEL = euler_zyx_to_quat(0.0, 0.0, 0.0)


def _readings(sensor: Ultrasound, p_B_in_W_m, q_WB, n: int = 200) -> np.ndarray:
    """Heights of ``n`` readings at the sensor's rate; ``nan`` for those without an echo."""
    period_s = 1.0 / UltrasoundConfig().rate_hz
    readings = [sensor.measure(k * period_s, np.asarray(p_B_in_W_m, float), q_WB) for k in range(n)]
    assert all(r is not None and r.echo == np.isfinite(r.height_m) for r in readings)
    return np.array([r.height_m for r in readings])


def test_level_over_the_floor_reads_the_height_with_its_noise():
    config = UltrasoundConfig()
    readings = _readings(Ultrasound(make_world("corridor", 0), config, seed=1), (0.5, -3.0, 1.2), LEVEL)
    assert np.mean(readings) == pytest.approx(1.2, abs=3 * config.noise_m / np.sqrt(len(readings)))
    assert np.std(readings) == pytest.approx(config.noise_m, rel=0.2)


def test_tilt_is_taken_out_over_a_flat_floor():
    exact = dataclasses.replace(UltrasoundConfig(), noise_m=0.0)
    tilted = euler_zyx_to_quat(0.21, -0.21, 1.0)
    readings = _readings(Ultrasound(make_world("corridor", 0), exact, seed=1), (0.5, -3.0, 1.0), tilted, n=5)
    np.testing.assert_allclose(readings, 1.0, atol=1e-9)


def test_over_a_box_it_reads_the_height_above_the_box():
    world = make_world("office", 0)
    top = next(s for s in world.surfaces if s.name == "box" and s.normal_W[2] != 0.0)
    centre_W = top.p0_W + 0.5 * (top.u_W + top.v_W)
    exact = dataclasses.replace(UltrasoundConfig(), noise_m=0.0)
    reading = _readings(Ultrasound(world, exact, seed=1), centre_W + [0, 0, 1.0], LEVEL, n=1)[0]
    assert reading == pytest.approx(1.0, abs=1e-9)
    assert centre_W[2] > 0.2  # a real box: the floor is that much farther


def test_one_reading_per_period_and_none_in_between():
    sensor = Ultrasound(make_world("corridor", 0), UltrasoundConfig(), seed=1)
    due = [sensor.measure(k * 0.005, np.array([0.5, -3.0, 1.0]), LEVEL) is not None for k in range(200)]
    assert sum(due) == 25  # 1 s at 25 Hz on the firmware's 5 ms ticks


def test_no_echo_beyond_its_range_or_with_nothing_below():
    world = make_world("corridor", 0)
    short = dataclasses.replace(UltrasoundConfig(), range_max_m=0.5)
    assert np.isnan(_readings(Ultrasound(world, short, seed=1), (0.5, -3.0, 1.0), LEVEL, n=1)[0])
    outside = _readings(Ultrasound(world, UltrasoundConfig(), seed=1), (50.0, 50.0, 1.0), LEVEL, n=1)
    assert np.isnan(outside[0])
    upside_down = euler_zyx_to_quat(np.pi, 0.0, 0.0)  # the sensor faces the ceiling
    assert np.isnan(_readings(Ultrasound(world, UltrasoundConfig(), seed=1), (0.5, -3.0, 1.0), upside_down, n=1)[0])


def test_the_noise_is_deterministic_for_a_seed():
    world = make_world("corridor", 0)
    a, b, c = (_readings(Ultrasound(world, UltrasoundConfig(), seed=s), (0.5, -3.0, 1.0), LEVEL, n=20)
               for s in (4, 4, 5))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("rate_hz", [0.0, -25.0, float("nan"), float("inf")])
def test_a_rate_that_is_not_a_positive_number_is_refused(rate_hz: float):
    with pytest.raises(SimError, match="ultrasound rate"):
        Ultrasound(make_world("corridor", 0), dataclasses.replace(UltrasoundConfig(), rate_hz=rate_hz), seed=1)
