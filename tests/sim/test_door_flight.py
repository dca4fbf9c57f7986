"""The door scenario flown: the simulated drone, flown along the scenario's free path on its truth
(the evaluation's pilot), passes the open door leaf through the passage beside it without touching
it, over the real protocol in lock-step (no video: the camera plays no part in this)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.config import Config
from gcs.eval.pilot import PathPilot, PilotConfig
from gcs.messages import FlightState, TakeOff
from gcs.sim.firmware import Lockstep, SimDrone
from gcs.sim.world import World

COMMAND_EVERY_TICKS = 6  # the evaluation commands once a frame: 30 Hz on the 5 ms ticks


@pytest.mark.slow  # 5 s a seed; the fast suite has the leaf's geometry (tests/sim/test_world.py)
@pytest.mark.parametrize("seed", range(5))
def test_the_drone_passes_the_open_door_leaf_beside_it(seed: int):
    config = Config()
    drone = SimDrone(config, "door", seed)
    leaf = World("leaf", seed, tuple(s for s in drone.world.surfaces if s.name == "door"),
                 np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 3)))
    leaf_y_m = min(float(c[1]) for s in leaf.surfaces for c in s.corners_W)  # its end farthest along
    pilot = PathPilot(drone.world.path_W, PilotConfig(), config.drone.euler_angle_max_rad, config.dynamics.drag_per_s)
    lockstep = Lockstep(drone, video=False)
    lockstep.send(TakeOff())
    hover_since_s, clearance_m, passed_s = None, math.inf, None
    for k, step in enumerate(lockstep.run(45.0)):
        truth = None if step.state is None else step.state.truth
        if truth is None:
            continue
        assert not truth.collided, f"crashed at {truth.p_B_in_W_m}"
        clearance_m = min(clearance_m, leaf.distance_to_surfaces(truth.p_B_in_W_m))
        if hover_since_s is None and step.state.flight_state == FlightState.HOVERING:
            hover_since_s = step.t_s
        if hover_since_s is not None and step.t_s - hover_since_s > 2.0 and k % COMMAND_EVERY_TICKS == 0:
            lockstep.send(pilot.command(truth))
        if truth.p_B_in_W_m[1] < leaf_y_m - 1.0:
            passed_s = step.t_s
            break
    assert passed_s is not None, "never got past the leaf"
    assert clearance_m > 0.45  # the rotors (0.3 m) well clear of the leaf all the way
