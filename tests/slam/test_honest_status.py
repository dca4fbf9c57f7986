"""The EKF's status is honest: "ok" only while its own bound on the position error is within a metre."""

from __future__ import annotations

import numpy as np

from gcs.config import LifecycleConfig
from gcs.slam.lifecycle import honest_status


def test_ok_is_said_only_while_the_filters_own_bound_on_its_error_is_within_a_metre():
    life = LifecycleConfig()
    P = np.diag([0.01**2] * 3 + [0.01**2] * 3)
    assert honest_status("ok", P, life) == "ok"
    P[1, 1] = 0.34**2  # 3σ = 1.02 m on one axis
    assert honest_status("ok", P, life) == "uncertain"
    P[1, 1] = 0.33**2
    assert honest_status("ok", P, life) == "ok"
    for broken in (np.full((6, 6), np.nan), np.zeros((3, 3)), np.diag([np.inf] * 6)):
        assert honest_status("ok", broken, life) == "uncertain"
    assert honest_status("lost", np.diag([100.0] * 6), life) == "lost"  # only an ok is questioned
    assert honest_status("target_acquired", P, life) == "target_acquired"
