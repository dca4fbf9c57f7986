"""The messages that flow between the parts of the station.

Every message is a frozen dataclass carrying ``t_s`` (seconds on the drone's clock where the drone
gives one, else the receive clock) and SI units, in these frames:

- world ``W``: fixed at take-off, x forward (initial heading), y left, z up;
- body ``B``: FLU (x forward, y left, z up);
- camera ``C``: OpenCV (x right, y down, z forward).

Quaternions are ``[w, x, y, z]`` (Hamilton); ``q_WB`` rotates body vectors into the world frame.
Euler angles are the ZYX (yaw, pitch, roll) angles of ``q_WB`` in FLU: roll > 0 puts the right side
down, pitch > 0 puts the nose down, yaw > 0 turns left (counter-clockwise seen from above).

Drone-specific units and axes (millidegrees, mm, FRD body axes, ...) never appear here: the link
converts them at the boundary.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Camera = Literal["front", "bottom"]


# --------------------------------------------------------------------------------------------
# Sensor data from the drone


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded video frame.

    Attributes:
        t_s: capture time on the drone's clock [s].
        image: (H, W, 3) uint8 BGR image, already cropped to the display size.
        frame_number: the drone's frame counter.
        camera: which camera the frame comes from.
        received_s: ``time.monotonic()`` when the frame's last byte arrived, for latency.
    """

    t_s: float
    image: np.ndarray
    frame_number: int
    camera: Camera = "front"
    received_s: float = 0.0


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU sample in the body frame (FLU).

    Attributes:
        t_s: sample time on the drone's clock [s].
        accel_mps2: (3,) specific force [m/s²]; at rest and level it is ``(0, 0, +9.81)``.
        gyro_rad_s: (3,) angular rate of B relative to W, in B [rad/s].
    """

    t_s: float
    accel_mps2: np.ndarray
    gyro_rad_s: np.ndarray


class FlightState(enum.StrEnum):
    """What the drone's own controller says it is doing."""

    UNKNOWN = "unknown"
    INIT = "init"
    LANDED = "landed"
    TAKING_OFF = "taking_off"
    HOVERING = "hovering"
    FLYING = "flying"
    LANDING = "landing"
    EMERGENCY = "emergency"


@dataclass(frozen=True, slots=True)
class SimTruth:
    """Ground truth that only the simulated drone knows.

    Attributes:
        t_s: simulator time [s].
        p_B_in_W_m: (3,) body position in W [m].
        q_WB: (4,) wxyz body orientation.
        v_B_in_W_mps: (3,) body velocity in W [m/s].
        laser_range_m: true range along the laser ray [m]; ``nan`` when nothing is in range.
        collided: the drone has touched a surface (a crash).
    """

    t_s: float
    p_B_in_W_m: np.ndarray
    q_WB: np.ndarray
    v_B_in_W_mps: np.ndarray
    laser_range_m: float
    collided: bool


@dataclass(frozen=True, slots=True)
class DroneState:
    """The drone's state as its navdata reports it.

    Attributes:
        t_s: navdata time on the drone's clock [s].
        flight_state: the controller's state.
        battery_percent: remaining battery [%].
        roll_rad, pitch_rad, yaw_rad: FLU Euler angles (module docstring) [rad].
        altitude_m: height above the floor [m].
        velocity_mps: (3,) velocity in B (FLU) [m/s].
        flags: the raw 32-bit state word; decode with the protocol's own names.
        truth: simulator truth, present only when flying the simulated drone.
    """

    t_s: float
    flight_state: FlightState
    battery_percent: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    altitude_m: float
    velocity_mps: np.ndarray
    flags: int = 0
    truth: SimTruth | None = None


# --------------------------------------------------------------------------------------------
# Commands to the drone. Whoever sends them (operator, autopilot), they go through the link's
# one command queue; ``URGENT_COMMANDS`` jump it.


@dataclass(frozen=True, slots=True)
class TakeOff:
    """Take off and hover."""


@dataclass(frozen=True, slots=True)
class Land:
    """Land where the drone is."""


@dataclass(frozen=True, slots=True)
class Emergency:
    """Cut the motors now. Idempotent: a drone already in emergency stays there.

    A later ``TakeOff`` first clears the emergency state, then takes off.
    """


@dataclass(frozen=True, slots=True)
class Hover:
    """Stop moving and hold position."""


@dataclass(frozen=True, slots=True)
class FlatTrim:
    """Re-level the attitude reference; only on the ground."""


@dataclass(frozen=True, slots=True)
class Move:
    """Fly with the given stick fractions, each in [-1, 1], signs as the FLU angles.

    Attributes:
        roll: > 0 tilts right (moves right); fraction of the maximum tilt.
        pitch: > 0 tilts nose down (moves forward); fraction of the maximum tilt.
        gaz: > 0 climbs; fraction of the maximum vertical speed.
        yaw: > 0 turns left (counter-clockwise from above); fraction of the maximum yaw rate.
    """

    roll: float = 0.0
    pitch: float = 0.0
    gaz: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True, slots=True)
class SelectCamera:
    """Switch the video stream to the front or the bottom camera."""

    camera: Camera = "front"


@dataclass(frozen=True, slots=True)
class SetConfig:
    """Set one of the drone's configuration keys (protocol-specific names)."""

    key: str
    value: str


Command = TakeOff | Land | Emergency | Hover | FlatTrim | Move | SelectCamera | SetConfig
URGENT_COMMANDS: tuple[type, ...] = (Emergency, Land)


# --------------------------------------------------------------------------------------------
# Link health


@dataclass(frozen=True, slots=True)
class ChannelHealth:
    """Counters of one channel of a link (navdata, video, commands).

    Attributes:
        age_s: time since the last packet [s]; ``inf`` before the first.
        packets: packets received (or sent, for commands).
        bytes: bytes received (or sent).
        drops: packets dropped as malformed, out of order or undecodable.
    """

    age_s: float = float("inf")
    packets: int = 0
    bytes: int = 0
    drops: int = 0


@dataclass(frozen=True, slots=True)
class LinkHealth:
    """How the link to the drone is doing.

    Attributes:
        connected: navdata is recent.
        navdata, video, commands: each channel's counters.
        checksum_failures: navdata packets with a wrong checksum.
        navdata_lost: navdata packets that never came (the drone's sequence numbers skipped).
        navdata_gaps: silences of over 0.1 s between navdata packets.
        navdata_longest_gap_s: the longest silence between two navdata packets [s].
        navdata_wakes: times navdata went silent and the drone was woken again.
        video_reconnects: times the video connection was made again after it failed or went quiet.
        failsafe_hovers: moves turned into a hover because no navdata came for a while.
        injected: what a fault-injecting relay in the path did (``gcs serve --link-faults``), else
            ``None``.
    """

    connected: bool
    navdata: ChannelHealth = field(default_factory=ChannelHealth)
    video: ChannelHealth = field(default_factory=ChannelHealth)
    commands: ChannelHealth = field(default_factory=ChannelHealth)
    checksum_failures: int = 0
    navdata_lost: int = 0
    navdata_gaps: int = 0
    navdata_longest_gap_s: float = 0.0
    navdata_wakes: int = 0
    video_reconnects: int = 0
    failsafe_hovers: int = 0
    injected: InjectedFaults | None = None


@dataclass(frozen=True, slots=True)
class InjectedFaults:
    """What a fault-injecting relay (:mod:`gcs.link.faults`) did to the link so far.

    Attributes:
        navdata_relayed: navdata datagrams passed on to the station (duplicates included).
        navdata_dropped: navdata datagrams from the drone it did not pass on (loss, bursts, reboots).
        navdata_duplicated, navdata_reordered: datagrams sent twice, and sent after a newer one.
        at_dropped: AT datagrams from the station it did not pass on.
        video_cuts: times it cut the video connection.
        video_stalls: times it held the video bytes back.
        drone_reboots: times it rebooted the drone.
        video_accepting_s: when (relay clock, [s] since it started) it last began accepting video
            connections again after a cut; ``None`` before any cut ended.
    """

    navdata_relayed: int = 0
    navdata_dropped: int = 0
    navdata_duplicated: int = 0
    navdata_reordered: int = 0
    at_dropped: int = 0
    video_cuts: int = 0
    video_stalls: int = 0
    drone_reboots: int = 0
    video_accepting_s: float | None = None


# --------------------------------------------------------------------------------------------
# Vision results (one per frame)


@dataclass(frozen=True, slots=True)
class FlowResult:
    """Optical-flow balancing on one frame pair (paper §3.2).

    Attributes:
        t_s: time of the newer frame [s].
        points_left, points_right: (N, 2) float32 pixel positions of the tracked features in the
            newer frame, per hemifield.
        flow_left, flow_right: (N, 2) float32 flow vectors [px] of those features (after
            de-rotation when it is on).
        sum_left, sum_right: Σ‖OF‖ per hemifield [px].
        omega: the balance ``(L − R) / (L + R)`` in [-1, 1] of the configured cue per hemifield
            (``FlowConfig.balance_cue``: the paper's Σ‖OF‖, or by default the median nearness
            that Σ‖OF‖ stands for); > 0 means the left side is nearer (the autopilot turns right:
            ``gcs.nav``).
        confidence: in [0, 1]; 0 when the view is blank or nothing moves.
        expansion_rate_per_s: divergence of the flow in the central region [1/s], the flow cue
            for time to collision.
        ttc_s: time to collision from the expansion [s]; ``inf`` when not approaching.
        derotated: the gyro's rotation was subtracted from this frame pair's flow (False when
            de-rotation is off or the gyro samples were missing or unusable).
    """

    t_s: float
    points_left: np.ndarray
    flow_left: np.ndarray
    points_right: np.ndarray
    flow_right: np.ndarray
    sum_left: float
    sum_right: float
    omega: float
    confidence: float
    expansion_rate_per_s: float = 0.0
    ttc_s: float = float("inf")
    derotated: bool = False


@dataclass(frozen=True, slots=True)
class LaserReading:
    """The laser range finder on one frame (paper §3.1).

    Attributes:
        t_s: frame time [s].
        valid: a single dot was found and its range computed.
        range_m: ``D = h / tan(m·δy + b)`` [m]; ``nan`` when not valid.
        pixel: (x, y) sub-pixel dot centroid, or ``None``.
        delta_y_px: the dot's offset from the focal centre along the baseline [px]; ``nan`` when
            not valid.
        reason: why the reading is invalid (``"no dot"``, ``"ambiguous"``, ...); empty when valid.
        range_rate_mps: filtered d(range)/dt [m/s]; < 0 when approaching.
        ttc_s: time to collision from range and range rate [s]; ``inf`` when not approaching.
    """

    t_s: float
    valid: bool
    range_m: float = float("nan")
    pixel: tuple[float, float] | None = None
    delta_y_px: float = float("nan")
    reason: str = ""
    range_rate_mps: float = 0.0
    ttc_s: float = float("inf")


# --------------------------------------------------------------------------------------------
# What the pipeline makes of each frame


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """A body pose estimate in W.

    Attributes:
        t_s: time of the estimate [s].
        p_B_in_W_m: (3,) position [m].
        q_WB: (4,) wxyz orientation.
        v_B_in_W_mps: (3,) velocity [m/s].
    """

    t_s: float
    p_B_in_W_m: np.ndarray
    q_WB: np.ndarray
    v_B_in_W_mps: np.ndarray


@dataclass(frozen=True, slots=True)
class Snapshot:
    """Everything the station knows after processing one frame.

    Attributes:
        t_s: the frame's time [s].
        frame: the frame (without overlays).
        state: the latest drone state at the frame, ``None`` before navdata arrives.
        flow: the optical-flow balance on this frame.
        laser: the laser range finder on this frame.
        dead_reckoning: IMU-only integration since take-off (``None`` while landed).
        ekf: the EKF visual-inertial odometry after this frame (``None`` when it is off).
        vision_ms: the vision steps' time for this frame [ms].
        estimator_ms: the estimators' time for this frame (IMU propagation included) [ms], and
            ``estimator_cpu_ms`` the CPU time of their thread (meaningful on a loaded machine).
    """

    t_s: float
    frame: Frame
    state: DroneState | None
    flow: FlowResult
    laser: LaserReading
    dead_reckoning: PoseEstimate | None = None
    ekf: EkfSnapshot | None = None
    vision_ms: float = 0.0
    estimator_ms: float = 0.0
    estimator_cpu_ms: float = 0.0


# --------------------------------------------------------------------------------------------
# The EKF visual-inertial odometry (gcs.slam), one per frame


class EkfPhase(enum.StrEnum):
    """The EKF's lifecycle (``gcs.slam.lifecycle``).

    - ``on_ground``: not running; W and the filter start at take-off.
    - ``acquiring``: flying, integrating the IMU, looking for the known target to start with scale.
    - ``tracking``: vision updates the filter (with the target's scale when ``target_acquired``).
    - ``recovering``: it lost its way (or the operator reset it) and restarted at its last good
      estimate; looking for the target to re-initialise from it.
    """

    ON_GROUND = "on_ground"
    ACQUIRING = "acquiring"
    TRACKING = "tracking"
    RECOVERING = "recovering"


@dataclass(frozen=True, slots=True)
class EkfSnapshot:
    """The EKF's estimate and map after one frame (paper §4–§5).

    Covariances are of the error state: position error ``δp`` [m] additive, attitude error ``δθ``
    [rad] a rotation vector in W with ``q_true = exp(δθ) ⊗ q_WB`` (so for NEES use
    ``δθ = rotvec(q_true ⊗ q_WB⁻¹)``).

    Attributes:
        t_s: time of the estimate (the frame's) [s].
        p_B_in_W_m: (3,) body position in W [m].
        q_WB: (4,) wxyz body orientation.
        v_B_in_W_mps: (3,) body velocity in W [m/s].
        omega_B_rad_s: (3,) bias-corrected body rate in B [rad/s].
        accel_bias_mps2: (3,) accelerometer bias estimate in B [m/s²].
        gyro_bias_rad_s: (3,) gyro bias estimate in B [rad/s].
        pose_covariance: (6, 6) covariance of ``[δp, δθ]``.
        velocity_covariance: (3, 3) covariance of the velocity [m²/s²].
        bias_sigma: (6,) standard deviations of ``[b_a (m/s²), b_g (rad/s)]``.
        feature_ids: (N,) int64 ids of the map features (stable while a feature lives).
        features_W_m: (N, 3) feature positions in W [m] (inverse-depth features at very low ρ
            are placed at ``1/ρ_min``: finite, far).
        feature_confidence: (N,) in [0, 1] (up on a match, down on a miss).
        feature_sigma_m: (N,) positional uncertainty (square root of the largest eigenvalue of the
            position covariance) [m], capped at 100 m.
        feature_inverse_depth: (N,) bool: still in inverse depth (else converted to XYZ).
        feature_is_target: (N,) bool: a corner of the known target.
        feature_matched: (N,) bool: matched and used in this frame's update.
        n_in_view: features predicted in the image this frame.
        n_matched: features matched (NCC ≥ threshold) and accepted by RANSAC / the gate.
        n_new: features seeded this frame.
        n_deleted: features deleted this frame (out of view or low confidence).
        vision_ok: enough matches updated the state; False means IMU-only propagation.
        status: ``"ok"``, ``"lost"`` (too few matches), ``"waiting_for_target"``,
            ``"target_acquired"`` (this frame), ``"bad_frame"`` (unusable image).
        target_acquired: the known target has fixed the scale.
        imu_samples: IMU samples integrated since the previous snapshot.
        imu_dropped: IMU samples dropped so far (non-finite, absurd, out of order).
        processing_ms: the filter's time for this frame (propagation not included) [ms].
        phase: where the filter is in its lifecycle (:class:`EkfPhase`).
        phase_reason: why it is there, for the operator (``"lost: no match for 1.0 s; ..."``).
        camera_time_offset_s: the estimated camera–IMU time offset (a frame stamped t was exposed
            at t − this) [s]; ``camera_time_offset_sigma_s`` its standard deviation (0: taken as known).
        imu_calibration: (9,) the IMU's estimated calibration ``[s_a (3), s_g (3), m_g (3)]``: the
            accelerometer's and the gyro's scale corrections and the gyro's misalignment [rad]
            (:mod:`gcs.slam.state`); ``imu_calibration_sigma`` (9,) their standard deviations
            (0: taken as exact).
    """

    t_s: float
    p_B_in_W_m: np.ndarray
    q_WB: np.ndarray
    v_B_in_W_mps: np.ndarray
    omega_B_rad_s: np.ndarray
    accel_bias_mps2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    pose_covariance: np.ndarray
    velocity_covariance: np.ndarray
    bias_sigma: np.ndarray
    feature_ids: np.ndarray
    features_W_m: np.ndarray
    feature_confidence: np.ndarray
    feature_sigma_m: np.ndarray
    feature_inverse_depth: np.ndarray
    feature_is_target: np.ndarray
    feature_matched: np.ndarray
    n_in_view: int
    n_matched: int
    n_new: int
    n_deleted: int
    vision_ok: bool
    status: str
    target_acquired: bool
    imu_samples: int = 0
    imu_dropped: int = 0
    processing_ms: float = 0.0
    phase: EkfPhase = EkfPhase.TRACKING
    phase_reason: str = ""
    camera_time_offset_s: float = 0.0
    camera_time_offset_sigma_s: float = 0.0
    imu_calibration: np.ndarray = field(default_factory=lambda: np.zeros(9))
    imu_calibration_sigma: np.ndarray = field(default_factory=lambda: np.zeros(9))
