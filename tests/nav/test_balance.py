"""The flow-balancing law: sign, smoothing, saturation, and the decay of an untrusted cue."""

import dataclasses

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gcs.config import NavConfig
from gcs.nav.balance import balance_yaw

FREE = dataclasses.replace(NavConfig(), smoothing=False, saturation=False)


@pytest.mark.parametrize("omega", [0.8, 0.2, -0.2, -0.8])
def test_a_nearer_left_side_turns_right(omega):
    """Ω > 0 (more flow on the left) gives a yaw stick < 0 (FLU: clockwise, to the right)."""
    assert balance_yaw(0.0, omega, 1.0, FREE) == pytest.approx(-omega)


def test_smoothing_weighs_the_newest_frame_by_alpha():
    config = dataclasses.replace(FREE, smoothing=True)
    first = balance_yaw(0.0, 0.5, 1.0, config)
    assert first == pytest.approx(-config.smoothing_alpha * 0.5)
    second = balance_yaw(first, 0.5, 1.0, config)
    assert first > second > -0.5  # converging on −Ω, from above


def test_saturation_bounds_a_strong_gain():
    config = dataclasses.replace(NavConfig(), yaw_gain=5.0, smoothing=False)
    assert balance_yaw(0.0, 0.9, 1.0, config) == pytest.approx(-config.yaw_limit)
    assert abs(balance_yaw(0.0, 0.9, 1.0, dataclasses.replace(config, saturation=False))) == 1.0


def test_an_untrusted_cue_decays_the_command_to_zero():
    config = NavConfig()
    command = -0.5
    for _ in range(40):
        command = balance_yaw(command, 0.9, config.min_confidence / 2, config)
    assert abs(command) < 1e-3


@given(st.floats(-1, 1), st.floats(-1e6, 1e6), st.floats(0, 1))
def test_the_command_stays_within_its_limit(previous, omega, confidence):
    command = balance_yaw(previous, omega, confidence, NavConfig())
    assert abs(command) <= NavConfig().yaw_limit + 1e-12
