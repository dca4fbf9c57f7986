"""The evaluation harness's pilot: where the simulated drone truly starts, and how it flies the
scenario's path on the simulator's truth.

The pilot (:class:`PathPilot`) flies on the simulator's *truth*: it is the evaluation harness, not
an estimator, and flying the same path whatever the estimators do keeps runs comparable. It is a
pure-pursuit controller: aim at the point ``look_ahead_m`` further along the path, yaw towards it,
fly forward at the cruise speed when facing it (slower the larger the heading error, turning on the
spot at the ends of the path) and damp sideways drift with roll. The cruise speed is paced so that
the path is flown once, one way, in the run's duration (:func:`cruise_speed_mps`, between
``min_cruise_mps`` and ``max_cruise_mps``): an out-and-back flight would let a scale error cancel
in the final drift (back at the start, a 20 % scale error leaves no final error). Paths too short
for that (the office) are flown out and back; ``legs`` in the report says so, and ``max_error_m``
is there for that case.

Both estimators start at W's origin, heading along x, and the EKF believes that to within its prior
(``EkfConfig.init_position_sigma_m`` and ``init_yaw_sigma_rad``); the operator who puts a real drone
on its mark before take-off gets that right only to within the same error. So a run draws where the
drone truly sits from that prior (:func:`start_placement`): a filter started exactly at the truth
would be judged more certain than it is (a NEES too low) at the start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gcs.config import Config
from gcs.errors import EvalError
from gcs.geometry import euler_zyx_to_quat, quat_to_euler_zyx, quat_to_rotation
from gcs.inertial import GRAVITY_MPS2
from gcs.messages import Move, SimTruth


@dataclass(frozen=True)
class PilotConfig:
    """The evaluation flight: how long to hover at the target, and how to follow the path."""

    hover_s: float = 2.0  # hover facing the target after take-off before leaving [s]...
    hover_max_s: float = 8.0  # ...and until the EKF has the target, but never longer than this [s]
    max_cruise_mps: float = 0.7  # forward speed along the path: paced to fly it once (module doc)...
    min_cruise_mps: float = 0.3  # ...but not slower than this
    lead_in_s: float = 6.0  # take-off, hover and the first turn take about this long [s]
    look_ahead_m: float = 1.0  # pure pursuit: aim this far along the path
    end_tolerance_m: float = 0.4  # this close to an end of the path: turn round
    yaw_gain: float = 1.0  # yaw stick per rad of heading error
    yaw_stick_max: float = 0.5
    full_speed_heading_rad: float = 0.1  # heading error below this: cruise speed
    stop_heading_rad: float = 0.6  # heading error above this: turn on the spot
    speed_gain: float = 0.6  # pitch stick per m/s of forward speed error
    lateral_gain: float = 0.6  # roll stick per m/s of sideways speed
    stick_max: float = 0.4


def start_placement(config: Config, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the drone truly sits in W before take-off, drawn from the filters' own prior (module
    doc): a translation and a yaw (the tilt is the floor's and gravity's, and the sensors already
    draw their biases from the priors' values). Deterministic for a seed.

    Returns:
        ``(R, t, q)``: the start pose's rotation (3, 3), position (3,) [m] and quaternion (4,) in
        W; a point ``x`` in the simulator's frame is ``R x + t`` in W.
    """
    rng = np.random.default_rng((seed, 0x57A27))  # its own stream: the simulator's draws stay as they were
    e = config.ekf
    t = rng.normal(0.0, e.init_position_sigma_m, 3)
    yaw = float(rng.normal(0.0, e.init_yaw_sigma_rad))
    q = euler_zyx_to_quat(0.0, 0.0, yaw)
    return quat_to_rotation(q), t, q


def cruise_speed_mps(path_length_m: float, duration_s: float, pilot: PilotConfig) -> float:
    """The speed that flies the path once in what is left of the run after the lead-in."""
    available_s = duration_s - pilot.lead_in_s
    if available_s <= 0:
        return pilot.max_cruise_mps
    return float(np.clip(path_length_m / available_s, pilot.min_cruise_mps, pilot.max_cruise_mps))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class PathPilot:
    """Pure pursuit along a polyline, out and back, on the simulator's truth (module doc).

    Args:
        path_W: (K, 3) path centre line in W [m]; only x and y are used (altitude is held).
        pilot: gains and speeds.
        euler_angle_max_rad: the tilt of a full stick (for the speed feed-forward).
        drag_per_s: the airframe's linear drag: steady speed ``v`` needs a tilt ``atan(v·drag/g)``.
        cruise_mps: forward speed [m/s]; ``pilot.max_cruise_mps`` when ``None``.
    """

    def __init__(self, path_W: np.ndarray, pilot: PilotConfig, euler_angle_max_rad: float, drag_per_s: float,
                 cruise_mps: float | None = None) -> None:
        xy = np.asarray(path_W, dtype=float)[:, :2]
        if len(xy) < 2:
            raise EvalError(f"the path needs at least two points, got {len(xy)}")
        self._xy = xy
        self._s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        self._pilot = pilot
        self._tilt_max = euler_angle_max_rad
        self._drag = drag_per_s
        self.cruise_mps = pilot.max_cruise_mps if cruise_mps is None else float(cruise_mps)
        self.direction = +1  # +1 out along the path, −1 back
        self.legs = 0  # turn-rounds so far

    @property
    def length_m(self) -> float:
        return float(self._s[-1])

    def _point(self, s: float) -> np.ndarray:
        s = float(np.clip(s, 0.0, self._s[-1]))
        return np.array([np.interp(s, self._s, self._xy[:, 0]), np.interp(s, self._s, self._xy[:, 1])])

    def _progress(self, p_xy: np.ndarray) -> float:
        """Arc length of the path point nearest ``p_xy``."""
        a, b = self._xy[:-1], self._xy[1:]
        ab = b - a
        u = np.clip(np.einsum("ij,ij->i", p_xy - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        d = np.linalg.norm(a + u[:, None] * ab - p_xy, axis=1)
        k = int(np.argmin(d))
        return float(self._s[k] + u[k] * (self._s[k + 1] - self._s[k]))

    def command(self, truth: SimTruth) -> Move:
        """The stick command for the drone at ``truth``."""
        pilot = self._pilot
        p_xy = truth.p_B_in_W_m[:2]
        s = self._progress(p_xy)
        if self.direction > 0 and s >= self.length_m - pilot.end_tolerance_m:
            self.direction, self.legs = -1, self.legs + 1
        elif self.direction < 0 and s <= pilot.end_tolerance_m:
            self.direction, self.legs = +1, self.legs + 1
        goal = self._point(s + self.direction * pilot.look_ahead_m)
        yaw = float(quat_to_euler_zyx(truth.q_WB)[2])
        to_goal = goal - p_xy
        error = _wrap(math.atan2(to_goal[1], to_goal[0]) - yaw) if np.linalg.norm(to_goal) > 1e-6 else 0.0
        full, stop = pilot.full_speed_heading_rad, pilot.stop_heading_rad
        speed_fraction = float(np.clip((stop - abs(error)) / (stop - full), 0.0, 1.0))
        end_s = self.length_m if self.direction > 0 else 0.0
        speed_fraction *= float(np.clip(abs(end_s - s) / pilot.look_ahead_m, 0.3, 1.0))
        v_target = self.cruise_mps * speed_fraction
        v_B = quat_to_rotation(truth.q_WB).T @ truth.v_B_in_W_mps
        feed_forward = math.atan(v_target * self._drag / GRAVITY_MPS2) / self._tilt_max
        pitch = feed_forward + pilot.speed_gain * (v_target - v_B[0])
        roll = pilot.lateral_gain * v_B[1]  # moving left (v_y > 0): tilt right (roll > 0)
        yaw_stick = pilot.yaw_gain * error
        clip = pilot.stick_max
        return Move(
            roll=float(np.clip(roll, -clip, clip)),
            pitch=float(np.clip(pitch, -clip, clip)),
            gaz=0.0,
            yaw=float(np.clip(yaw_stick, -pilot.yaw_stick_max, pilot.yaw_stick_max)),
        )


__all__ = ["PathPilot", "PilotConfig", "cruise_speed_mps", "start_placement"]
