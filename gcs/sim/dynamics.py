"""The simulated AR.Drone 2.0's flight: its onboard controller and its rigid-body motion.

The drone follows the real firmware's states (:class:`gcs.messages.FlightState`): LANDED →
``takeoff()`` → TAKING_OFF (climbs to ``takeoff_altitude_m``) → HOVERING ⇄ FLYING (sticks) →
``land()`` → LANDING → LANDED; ``emergency()`` cuts the motors from any state (EMERGENCY: it falls
and stays down) and, called again, resets EMERGENCY to LANDED (the REF emergency toggle).

The onboard controller, as the real drone behaves to a pilot:

- roll/pitch follow the commanded tilt ``stick × euler_angle_max_rad`` with a first-order lag;
  thrust balances gravity, so the tilt gives a horizontal acceleration ≈ ``g·tan(tilt)``, minus
  linear drag;
- gaz sets the vertical speed ``gaz × vz_max_mps``; at gaz 0 the altitude is held, and the climb
  stops at ``altitude_max_m``. The altitude the loops fly on is the firmware's estimate
  (:attr:`DroneDynamics.altitude_estimate_m`): each altimeter reading
  (:meth:`DroneDynamics.sense_altitude`, the ultrasound's, fed by the firmware) sets it, and between
  readings, or with no echo, it moves with the vertical velocity, as the real firmware carries it
  on with its accelerometers and pressure sensor. So over a box the drone climbs to keep its height
  above the box, as the real one does, and it keeps its altitude where the ultrasound hears
  nothing. Until a first reading after the motors start, the estimate is the true height above
  the floor;
- the yaw stick sets the yaw rate ``yaw × yaw_rate_max_rad_s`` (first-order);
- hovering (and taking off, and landing) brakes the horizontal velocity to zero, as the real drone
  does with its bottom camera.

Motion is exact strapdown integration: each step decides one world acceleration ``a_W`` and one
body rate ``ω_B``, held constant over the step, and advances the truth with
:func:`gcs.inertial.strapdown_step` from the specific force ``f_B = R(q_WB)ᵀ (a_W − g_W)`` at the
step's starting attitude. ``step`` returns that ``(f_B, ω_B)``: a noise-free IMU that reads it
re-integrates to the truth to floating-point precision, contacts and crashes included.

Contacts: the floor (z = 0) is always solid; the body origin rests on it when landed. Other
surfaces come from ``distance_fn(point_W_m) -> float`` (distance to the nearest surface [m]); the drone
touches one when ``distance_fn(p) < min(radius_m, z)``, i.e. a surface nearer than the rotor
radius and nearer than the floor, so the callable may count the floor or not. Touching a surface
with the motors on, or meeting the floor powered faster than ``crash_speed_mps``, is a crash:
``collided`` becomes True, the state EMERGENCY and the motors stop. The floor stops a falling drone
within two steps (a deadbeat contact, which may dip a few millimetres below z = 0 for one step);
walls take the velocity into them away. No randomness: the same commands give the same flight.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from gcs.config import DroneLimitsConfig, DynamicsConfig
from gcs.errors import SimError
from gcs.geometry import euler_zyx_to_quat, quat_to_euler_zyx, quat_to_rotation
from gcs.inertial import GRAVITY_MPS2, GRAVITY_W_MPS2, specific_force_B, strapdown_step
from gcs.messages import FlightState, SimTruth

logger = logging.getLogger(__name__)

DistanceFn = Callable[[np.ndarray], float]
"""Distance [m] from a point in W to the nearest surface of the world (walls, obstacles); the
surfaces stand still (a true distance, so it changes no faster than the point moves)."""

_POWERED = frozenset(
    {FlightState.TAKING_OFF, FlightState.HOVERING, FlightState.FLYING, FlightState.LANDING}
)
_HOVER_ENTRY_ERROR_M = 0.05  # take-off is done once this close to its altitude...
_HOVER_ENTRY_SPEED_MPS = 0.1  # ...and this slow vertically
_NORMAL_PROBE_M = 1e-3  # finite-difference step of the surface normal


def body_rate_from_euler_rates(
    roll_rad: float, pitch_rad: float, roll_rate: float, pitch_rate: float, yaw_rate: float
) -> np.ndarray:
    """Body rate ``ω_B`` of ZYX Euler-angle rates.

    ``ω_B = [φ̇ − ψ̇ sin θ,  θ̇ cos φ + ψ̇ sin φ cos θ,  −θ̇ sin φ + ψ̇ cos φ cos θ]`` for roll φ,
    pitch θ, yaw ψ of ``q_WB = R_z(ψ) R_y(θ) R_x(φ)``.

    Returns:
        (3,) angular rate of B relative to W, in B [rad/s].
    """
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    sp, cp = math.sin(pitch_rad), math.cos(pitch_rad)
    return np.array(
        [
            roll_rate - yaw_rate * sp,
            pitch_rate * cr + yaw_rate * sr * cp,
            -pitch_rate * sr + yaw_rate * cr * cp,
        ]
    )


def _clamp(x: float, low: float, high: float) -> float:
    return min(max(x, low), high)


def _lag_gain(dt: float, tau_s: float) -> float:
    """Fraction of the error a first-order lag of time constant ``tau_s`` removes in ``dt``."""
    return 1.0 - math.exp(-dt / tau_s)


class DroneDynamics:
    """An AR.Drone 2.0 in flight: commands in, truth and the step's IMU truth out.

    Drive it with the command methods (any time, any order) and :meth:`step` at a fixed rate
    (200 Hz in the firmware). Nothing here reads a clock: time advances only by ``step(dt)``.

    Args:
        limits: the firmware's control limits (the stick scales, ceiling, take-off altitude).
        config: the airframe and controller parameters.
        distance_fn: distance to the world's surfaces, or ``None`` for free space (the floor
            z = 0 is solid either way).
        p_B_in_W_m: (3,) start position in W [m]; landed means z = 0.
        yaw_rad: start heading (0: the drone faces W's x axis).
        battery_percent: start charge [%].
        battery_drain_percent_per_min: drain while the motors run [%/min].
    """

    def __init__(
        self,
        limits: DroneLimitsConfig,
        config: DynamicsConfig,
        *,
        distance_fn: DistanceFn | None = None,
        p_B_in_W_m: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        battery_percent: float = 100.0,
        battery_drain_percent_per_min: float = 0.5,
    ) -> None:
        self._limits = limits
        self._config = config
        self._distance_fn = distance_fn
        self._drain_percent_per_s = battery_drain_percent_per_min / 60.0
        self._p = np.array(p_B_in_W_m, dtype=float).reshape(3)
        self._v = np.zeros(3)
        self._q = euler_zyx_to_quat(0.0, 0.0, yaw_rad)
        self._omega_B = np.zeros(3)
        self._yaw_rate = 0.0  # ZYX yaw rate the yaw loop has reached [rad/s]
        self._sticks = np.zeros(4)  # roll, pitch, gaz, yaw fractions
        self._z_hold_m = 0.0
        self._altitude_est_m: float | None = None  # the firmware's altitude once an altimeter fed it
        self._state = FlightState.LANDED
        self._on_floor = self._p[2] <= 0.0
        self._collided = False
        self._battery_percent = float(battery_percent)
        # Where distance_fn was last asked and what it said: the distance changes no faster than
        # the position (it is 1-Lipschitz), so until the drone has moved that far, less the radius,
        # no surface can be within the radius, and it need not be asked again (it is most of a step).
        self._clear_p = np.full(3, np.nan)
        self._clear_m = -math.inf

    # ---------------------------------------------------------------------------------------
    # Commands

    def takeoff(self) -> None:
        """Start a take-off; only when landed on the floor with charge left."""
        if self._state == FlightState.LANDED and self._on_floor and self._battery_percent > 0.0:
            self._sticks[:] = 0.0
            self._z_hold_m = min(self._limits.takeoff_altitude_m, self._limits.altitude_max_m)
            self._set_state(FlightState.TAKING_OFF)

    def land(self) -> None:
        """Descend and land where the drone is; ignored unless the motors are running."""
        if self._state in (FlightState.TAKING_OFF, FlightState.HOVERING, FlightState.FLYING):
            self._set_state(FlightState.LANDING)

    def emergency(self) -> None:
        """Cut the motors; when already in emergency, reset to landed (and clear ``collided``)."""
        if self._state == FlightState.EMERGENCY:
            self._collided = False
            self._set_state(FlightState.LANDED)
        else:
            self._set_state(FlightState.EMERGENCY)

    def hover(self) -> None:
        """Centre the sticks and brake to a standstill at the current altitude."""
        self._sticks[:] = 0.0
        if self._state == FlightState.FLYING:
            self._set_state(FlightState.HOVERING)

    def set_sticks(self, roll: float, pitch: float, gaz: float, yaw: float) -> None:
        """Fly with stick fractions (signs as :class:`gcs.messages.Move`), clipped to [-1, 1].

        Only a hovering or flying drone obeys (the real one ignores sticks while taking off or
        landing). A non-finite value (NaN, inf) means hover.
        """
        sticks = np.array([roll, pitch, gaz, yaw], dtype=float)
        if not np.all(np.isfinite(sticks)):
            self.hover()
            return
        if self._state in (FlightState.HOVERING, FlightState.FLYING):
            self._sticks = np.clip(sticks, -1.0, 1.0)
            self._set_state(FlightState.FLYING)

    def flat_trim(self) -> bool:
        """Re-level the attitude reference; accepted only when landed (the floor is level)."""
        return self._state == FlightState.LANDED

    def sense_altitude(self, altitude_m: float) -> None:
        """The altimeter's newest height above the surface below [m]: the altitude estimate the
        altitude hold, the take-off and the landing fly on starts again from it. Ignored with the
        motors off (the estimate is reset then) and when not a finite number."""
        if self._state in _POWERED and math.isfinite(altitude_m):
            self._altitude_est_m = float(altitude_m)

    def set_limits(self, limits: DroneLimitsConfig) -> None:
        """Apply new control limits (the firmware's ``control:*`` configuration keys)."""
        self._limits = limits

    # ---------------------------------------------------------------------------------------
    # Physics

    def step(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance the flight by ``dt`` seconds.

        Returns:
            ``(f_B, omega_B)``: the (3,) specific force [m/s²] and (3,) body rate [rad/s], in B
            (FLU), held constant over this step — what a perfect IMU reads over it.

        Raises:
            SimError: ``dt`` is not a positive finite number.
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise SimError(f"step dt must be a positive number of seconds, got {dt!r}")
        if self._state in _POWERED and self._touching_surface():
            self._crash("touched a surface")
        if self._state in _POWERED:
            a_W, omega_B = self._powered_motion(dt)
        else:
            a_W, omega_B = self._unpowered_motion(dt)
        a_W = self._floor_contact(a_W, dt)
        f_B = specific_force_B(self._q, a_W)
        z_before_m = self._p[2]
        self._p, self._v, self._q = strapdown_step(self._p, self._v, self._q, f_B, omega_B, dt)
        if self._altitude_est_m is not None:  # carried on with the climb between readings
            self._altitude_est_m += self._p[2] - z_before_m
        self._omega_B = omega_B
        self._drain_battery(dt)
        return f_B, omega_B

    def _powered_motion(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The onboard controller's ``(a_W, ω_B)`` for this step, motors running."""
        limits, config = self._limits, self._config
        z, vz = self.altitude_estimate_m, self._v[2]
        if self._state == FlightState.FLYING:
            roll_s, pitch_s, gaz_s, yaw_s = self._sticks
            roll_cmd = roll_s * limits.euler_angle_max_rad
            pitch_cmd = pitch_s * limits.euler_angle_max_rad
            yaw_rate_cmd = yaw_s * limits.yaw_rate_max_rad_s
            if gaz_s != 0.0:
                vz_cmd = gaz_s * limits.vz_max_mps
                self._z_hold_m = min(z, limits.altitude_max_m)
            else:
                vz_cmd = self._altitude_hold_vz(self._z_hold_m, z)
        else:
            roll_cmd, pitch_cmd = self._braking_tilt()
            yaw_rate_cmd = 0.0
            if self._state == FlightState.LANDING:
                vz_cmd = -_clamp(
                    config.altitude_gain_per_s * z, config.touchdown_speed_mps, config.landing_speed_mps
                )
            else:
                vz_cmd = self._altitude_hold_vz(self._z_hold_m, z)
        vz_cmd = min(vz_cmd, config.altitude_gain_per_s * (limits.altitude_max_m - z))
        a_z = (vz_cmd - vz) * _lag_gain(dt, config.vz_time_constant_s) / dt
        omega_B = self._attitude_rate(roll_cmd, pitch_cmd, yaw_rate_cmd, dt)
        # Thrust along body z, scaled so that its vertical part gives exactly a_z.
        thrust_dir_W = quat_to_rotation(self._q)[:, 2]
        thrust_mps2 = (GRAVITY_MPS2 + a_z) / thrust_dir_W[2]
        a_W = np.empty(3)
        a_W[:2] = thrust_mps2 * thrust_dir_W[:2] - config.drag_per_s * self._v[:2]
        a_W[2] = a_z
        if (
            self._state == FlightState.TAKING_OFF
            and abs(z - self._z_hold_m) < _HOVER_ENTRY_ERROR_M
            and abs(vz) < _HOVER_ENTRY_SPEED_MPS
        ):
            self._set_state(FlightState.HOVERING)
        return a_W, omega_B

    def _unpowered_motion(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(a_W, ω_B)`` with the motors stopped: free fall, or lying level on the floor."""
        if self._on_floor:
            omega_B = self._attitude_rate(0.0, 0.0, 0.0, dt)
        else:
            self._yaw_rate = 0.0
            omega_B = np.zeros(3)
        a_W = GRAVITY_W_MPS2.copy()
        if self._touching_surface():
            normal = self._surface_normal()
            v_into = float((self._v + a_W * dt) @ normal)
            if v_into < 0.0:  # an inelastic wall: the step ends with no velocity into it
                a_W -= v_into / dt * normal
        return a_W, omega_B

    def _floor_contact(self, a_W: np.ndarray, dt: float) -> np.ndarray:
        """``a_W`` with the floor's reaction when the step would end on or below z = 0.

        The reaction is deadbeat: ``a_z = −(z/dt² + 1.5 v_z/dt)`` brings z and v_z to exactly
        0 in two steps of constant acceleration; friction stops horizontal motion in one.
        """
        z, vz = self._p[2], self._v[2]
        resting = self._on_floor and self._state not in _POWERED
        if not resting and z + vz * dt + 0.5 * a_W[2] * dt * dt > 0.0:
            self._on_floor = False
            return a_W
        if self._state in _POWERED:
            if -vz > self._config.crash_speed_mps:
                self._crash(f"hit the floor at {-vz:.2f} m/s")
            else:
                self._set_state(FlightState.LANDED)
        self._on_floor = True
        a_floor = np.empty(3)
        a_floor[:2] = -self._v[:2] / dt
        a_floor[2] = -(z / (dt * dt) + 1.5 * vz / dt)
        return a_floor

    def _altitude_hold_vz(self, z_target_m: float, z_m: float) -> float:
        """Vertical speed command [m/s] of the altitude hold from altitude ``z_m`` towards ``z_target_m``."""
        vz_max = self._limits.vz_max_mps
        return _clamp(self._config.altitude_gain_per_s * (z_target_m - z_m), -vz_max, vz_max)

    def _braking_tilt(self) -> tuple[float, float]:
        """(roll, pitch) command [rad] that decelerates the horizontal velocity as dv/dt = −k·v."""
        config, tilt_max = self._config, self._limits.euler_angle_max_rad
        # Thrust supplies the braking minus what the drag already does.
        a_thrust_W = (config.drag_per_s - config.hover_brake_per_s) * self._v[:2]
        _, _, yaw = quat_to_euler_zyx(self._q)
        c, s = math.cos(yaw), math.sin(yaw)
        a_forward = c * a_thrust_W[0] + s * a_thrust_W[1]
        a_left = -s * a_thrust_W[0] + c * a_thrust_W[1]
        pitch_cmd = _clamp(math.atan2(a_forward, GRAVITY_MPS2), -tilt_max, tilt_max)
        roll_cmd = _clamp(-math.atan2(a_left, GRAVITY_MPS2), -tilt_max, tilt_max)
        return roll_cmd, pitch_cmd

    def _attitude_rate(self, roll_cmd: float, pitch_cmd: float, yaw_rate_cmd: float, dt: float) -> np.ndarray:
        """Body rate that moves roll/pitch and the yaw rate a first-order lag towards their commands."""
        config = self._config
        roll, pitch, _ = quat_to_euler_zyx(self._q)
        tilt_gain = _lag_gain(dt, config.tilt_time_constant_s) / dt
        self._yaw_rate += (yaw_rate_cmd - self._yaw_rate) * _lag_gain(dt, config.yaw_rate_time_constant_s)
        return body_rate_from_euler_rates(
            roll, pitch, (roll_cmd - roll) * tilt_gain, (pitch_cmd - pitch) * tilt_gain, self._yaw_rate
        )

    def _distance_m(self, point_W_m: np.ndarray) -> float:
        """``distance_fn`` at a point; ``inf`` without one or when it answers nonsense."""
        if self._distance_fn is None:
            return math.inf
        d = float(self._distance_fn(point_W_m.copy()))
        return d if math.isfinite(d) else math.inf

    def _touching_surface(self) -> bool:
        """A surface other than the floor is nearer than the rotor radius (module docstring)."""
        radius_m = self._config.radius_m
        moved_m = float(np.linalg.norm(self._p - self._clear_p))  # nan before the first ask
        if moved_m + 1e-9 < self._clear_m - radius_m:
            return False  # distance ≥ clear − moved > radius ≥ min(radius, z)
        distance_m = self._distance_m(self._p)
        if self._distance_fn is None or math.isfinite(distance_m):  # a nonsense answer holds for one step only
            self._clear_p, self._clear_m = self._p.copy(), distance_m
        return distance_m < min(radius_m, self._p[2])

    def _surface_normal(self) -> np.ndarray:
        """(3,) unit normal of the touched surface, pointing away from it (distance gradient)."""
        steps = np.eye(3) * _NORMAL_PROBE_M
        gradient = np.array([self._distance_m(self._p + e) - self._distance_m(self._p - e) for e in steps])
        if abs(self._distance_m(self._p) - self._p[2]) < 2.0 * _NORMAL_PROBE_M:
            gradient[2] = 0.0  # a distance_fn that counts the floor kinks here: trust x, y only
        norm = float(np.linalg.norm(gradient))
        if math.isfinite(norm) and norm > 1e-9:
            return gradient / norm
        speed = float(np.linalg.norm(self._v))  # no usable gradient: oppose the motion
        return -self._v / speed if speed > 0.0 else np.zeros(3)

    def _crash(self, why: str) -> None:
        logger.warning("crash at p_B_in_W_m=%s: %s; motors cut", np.round(self._p, 3), why)
        self._collided = True
        self._set_state(FlightState.EMERGENCY)

    def _set_state(self, state: FlightState) -> None:
        if state != self._state:
            logger.debug("flight state %s -> %s", self._state, state)
            self._state = state
            if state not in (FlightState.HOVERING, FlightState.FLYING):
                self._sticks[:] = 0.0
            if state not in _POWERED:
                self._altitude_est_m = None  # a reading from before the motors stopped is stale

    def _drain_battery(self, dt: float) -> None:
        if self._state not in _POWERED:
            return
        self._battery_percent = max(0.0, self._battery_percent - self._drain_percent_per_s * dt)
        if self._battery_percent == 0.0:
            self.land()

    # ---------------------------------------------------------------------------------------
    # Truth

    @property
    def flight_state(self) -> FlightState:
        """The controller's state."""
        return self._state

    @property
    def p_B_in_W_m(self) -> np.ndarray:
        """(3,) position of B in W [m] (a copy)."""
        return self._p.copy()

    @property
    def v_W_mps(self) -> np.ndarray:
        """(3,) velocity of B in W [m/s] (a copy)."""
        return self._v.copy()

    @property
    def v_B_mps(self) -> np.ndarray:
        """(3,) velocity of B expressed in B (FLU) [m/s], as navdata reports it."""
        return quat_to_rotation(self._q).T @ self._v

    @property
    def q_WB(self) -> np.ndarray:
        """(4,) wxyz attitude, body to world (a copy)."""
        return self._q.copy()

    @property
    def euler_zyx_rad(self) -> np.ndarray:
        """(3,) roll, pitch, yaw [rad] of ``q_WB`` (FLU signs, ``gcs.messages``)."""
        return quat_to_euler_zyx(self._q)

    @property
    def omega_B_rad_s(self) -> np.ndarray:
        """(3,) body rate of the last step, in B [rad/s] (a copy)."""
        return self._omega_B.copy()

    @property
    def altitude_m(self) -> float:
        """Height of the body origin above the floor [m] (never negative)."""
        return max(0.0, float(self._p[2]))

    @property
    def altitude_estimate_m(self) -> float:
        """The firmware's altitude [m], what its loops fly on (module docstring): the last
        altimeter reading carried on with the climb since; the true height before any reading."""
        return float(self._p[2]) if self._altitude_est_m is None else self._altitude_est_m

    @property
    def battery_percent(self) -> float:
        """Remaining charge [%]."""
        return self._battery_percent

    @property
    def collided(self) -> bool:
        """The drone crashed into a surface or the floor since the last emergency reset."""
        return self._collided

    def truth(self, t_s: float) -> SimTruth:
        """The truth now, stamped ``t_s``; ``laser_range_m`` is ``nan`` (the renderer knows it)."""
        return SimTruth(
            t_s=t_s,
            p_B_in_W_m=self._p.copy(),
            q_WB=self._q.copy(),
            v_B_in_W_mps=self._v.copy(),
            laser_range_m=math.nan,
            collided=self._collided,
        )
