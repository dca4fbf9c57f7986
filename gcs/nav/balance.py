"""The flow-balancing law (paper §3.2, eq. 4): turn away from the side that flows more.

Vision measures the cue (:class:`gcs.messages.FlowResult`: the balance ``Ω`` in [-1, 1], > 0 when
the left side is nearer, and how far it can be trusted); this decides the yaw stick: ``-gain · Ω``
(a nearer left wall turns the drone right), low-passed once per frame, saturated, and decaying to
0 while the cue is not trusted. Pure: the previous command in, the next out.
"""

from __future__ import annotations

import numpy as np

from gcs.config import NavConfig


def balance_yaw(previous: float, omega: float, confidence: float, config: NavConfig) -> float:
    """The yaw stick after one more frame's cue.

    Args:
        previous: the yaw stick after the previous frame (0 at the start), FLU (> 0 turns left).
        omega: the frame's balance ``Ω`` in [-1, 1].
        confidence: the cue's confidence in [0, 1]; below ``config.min_confidence`` the command
            decays towards 0 instead of following ``Ω``.

    Returns:
        The yaw stick in [-1, 1] (within ``±config.yaw_limit`` when saturation is on).
    """
    target = -config.yaw_gain * omega if confidence >= config.min_confidence else 0.0
    alpha = config.smoothing_alpha if config.smoothing else 1.0
    command = previous + alpha * (target - previous)
    limit = min(config.yaw_limit, 1.0) if config.saturation else 1.0
    return float(np.clip(command, -limit, limit))


__all__ = ["balance_yaw"]
