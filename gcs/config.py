"""Typed defaults for every component, with an optional TOML override.

One frozen options dataclass per component, composed in :class:`Config`. A TOML file overrides any
of them by section and field name::

    [laser]
    m_rad_per_px = 0.00287
    b_rad = 0.0

The file is ``--config PATH``, else ``$GCS_CONFIG``, else ``~/.config/gcs/config.toml`` when it
exists. Load once at start-up, pass the pieces explicitly, log them (:func:`describe`).

What belongs to one real drone (its laser calibration) lives in that drone's *profile*,
``~/.config/gcs/drones/HOST.toml`` in the same format (:func:`drone_profile_path`), applied over the
config when the station flies ``ardrone://HOST`` (:func:`load_drone_profile`). The simulated drone
never reads profiles: its laser model is the config itself.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from gcs.errors import ConfigError


def _focal_for_diagonal_fov(width: int, height: int, fov_deg: float) -> float:
    """Pinhole focal length [px] whose image diagonal spans ``fov_deg``."""
    return math.hypot(width, height) / 2.0 / math.tan(math.radians(fov_deg) / 2.0)


@dataclass(frozen=True)
class CameraConfig:
    """The camera and where it sits on the body; by default the AR.Drone 2.0 front camera: 640×360
    at 30 fps, 93° diagonal field of view, at the body origin looking along the body's x.

    Projection is pinhole plus OpenCV's radial-tangential distortion on normalised coordinates:
    ``(x, y) (1 + k1 r² + k2 r⁴) + (2 p1 x y + p2 (r² + 2 x²), p1 (r² + 2 y²) + 2 p2 x y)``
    (EuRoC's ``radial-tangential`` model; the AR.Drone's lens has no tangential term).

    The mount: ``R_BC`` (rows of the 3 × 3 rotation; its columns are the camera's axes, OpenCV
    x right, y down, z forward, in the body frame B) and ``p_C_in_B_m``, the camera centre in B
    [m]. A dataset's ``T_BS`` of its camera is exactly these two. B is the IMU's frame: FLU on
    the AR.Drone, whatever the IMU's axes are elsewhere (EuRoC's x points up).
    """

    width_px: int = 640
    height_px: int = 360
    fx_px: float = _focal_for_diagonal_fov(640, 360, 93.0)
    fy_px: float = _focal_for_diagonal_fov(640, 360, 93.0)
    cx_px: float = 320.0
    cy_px: float = 180.0
    k1: float = -0.03
    k2: float = 0.0
    fps: float = 30.0
    p1: float = 0.0
    p2: float = 0.0
    R_BC: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0))
    p_C_in_B_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class LaserConfig:
    """The green laser pointer beside the camera and its calibration (paper §3.1, eq. 1–3).

    The laser ray is parallel to the optical axis, ``baseline_m`` below the camera centre, so its
    dot sits ``δy`` pixels below the focal centre; ``D = h / tan(m·δy + b)``.
    """

    baseline_m: float = 0.05
    # m, b: least-squares fit of θ = atan(h / D) = m·δy + b for the simulated laser (gcs.sim.render:
    # h = 0.05 m, the default camera with its k1 = −0.03 distortion), δy = project((0, h, D))_y − cy
    # for 1000 ranges D evenly spaced over 0.25–3 m. Range error of the fit ≤ 0.63 % there (plain
    # pinhole m = 1/fy, b = 0 would give 1.2 %). Refit (gcs laser calibrate --output) if h or the lens change.
    m_rad_per_px: float = 2.84866e-3
    b_rad: float = 2.2953e-4
    max_range_m: float = 3.0


@dataclass(frozen=True)
class FlowConfig:
    """Optical-flow balancing (paper §3.2) and what gcs adds to it; every addition switchable.

    The image is split at ``cx`` into left and right hemifields with up to
    ``max_features_per_side`` Shi–Tomasi corners each, tracked by pyramidal Lucas–Kanade.
    """

    max_features_per_side: int = 200
    reseed_below_fraction: float = 0.8  # re-detect a hemifield when it keeps fewer tracks than this
    reseed_interval_frames: int = 3  # and at most every this many frames (detection is costly)
    corner_quality: float = 0.01  # Shi–Tomasi quality level, relative to the strongest corner
    corner_min_distance_px: int = 10
    corner_block_size_px: int = 7
    lk_window_px: int = 15
    lk_levels: int = 3  # pyramid levels above the full-resolution image
    lk_iterations: int = 20
    # What Ω balances: "flow" is the paper's Σ‖OF‖ per hemifield (eq. 4); "nearness" is the
    # median per hemifield of each feature's lateral nearness fx·|Δx|/x² (x: undistorted
    # normalised column), which for forward flight is fx·v·Δt / (lateral distance), wherever on
    # the wall the feature is, so that texture layout does not bias the balance.
    balance_cue: str = "nearness"
    min_lateral_norm: float = 0.2  # nearness: features closer to the centre column are skipped
    nearness_floor_px: float = 4.0  # nearness: the balance's floor, a few times the cue's noise
    fb_check: bool = True  # forward–backward consistency check
    fb_max_error_px: float = 0.5
    fb_window_px: int = 9  # the backward pass only confirms: a smaller window will do
    fb_levels: int = 1  # pyramid levels of the backward pass, which starts from the old position
    derotate: bool = True  # subtract the flow the gyro predicts
    max_rotation_rad: float = 0.5  # larger rotations between two frames are treated as bad gyro data
    min_features_per_side: int = 15  # fewer tracks in a hemifield: confidence falls to 0
    flow_noise_px: float = 0.75  # tracking noise of one feature: "flow" balance floor; no motion
    min_flow_px: float = 1.0  # mean |flow| this far above the noise: full confidence
    expansion: bool = True  # flow divergence in the central region, the flow TTC cue
    central_fraction: float = 0.5  # central region: this fraction of the width and of the height
    min_central_features: int = 8
    expansion_alpha: float = 0.3  # low-pass weight of the newest expansion estimate
    min_frame_px: int = 48  # frames with a side shorter than this are not tracked


@dataclass(frozen=True)
class NavConfig:
    """The autopilot (``gcs.nav``): the paper's §7 strategy, its control loops and failsafes.

    Stick values are fractions of the drone's limits (``DroneLimitsConfig``), as in a ``Move``.
    """

    control_period_s: float = 0.03  # one command per this while autonomous (the AT keep-alive's)
    # the flow-balancing law: yaw = -gain · Ω, low-passed and saturated
    yaw_gain: float = 1.0
    smoothing: bool = True  # first-order low pass of the yaw command, once per frame
    smoothing_alpha: float = 0.3  # weight of the newest frame, in (0, 1]
    saturation: bool = True
    yaw_limit: float = 0.6  # |yaw stick| bound when saturation is on (it never exceeds 1)
    min_confidence: float = 0.3  # below it the command decays to 0 instead of following Ω
    # forward speed: pitch = feed_forward · v + gain · (v − v_navdata)
    cruise_mps: float = 0.9
    # ...but at most this far per frame the station keeps: a station short of CPU sees a wall in
    # fewer frames, and its counts (near_frames, clear_frames) take longer, so it flies slower
    max_step_per_frame_m: float = 0.1
    frame_period_alpha: float = 0.2  # weight of the newest interval in the frame period's running mean
    speed_feed_forward_per_mps: float = 0.39  # steady tilt per m/s, as a stick fraction (drag / g / tilt max)
    speed_gain: float = 0.5  # pitch stick per m/s of forward speed error
    lateral_gain: float = 0.5  # roll stick per m/s of sideways speed (damps side-slip)
    stick_max: float = 0.4  # |pitch|, |roll| bound
    altitude_m: float = 1.0  # altitude hold on the navdata's altitude
    altitude_gain_per_m: float = 1.0  # gaz stick per m of altitude error
    gaz_max: float = 0.5
    # the strategy
    acquire_max_s: float = 8.0  # hover at the target until the EKF has it, at most this long
    hover_s: float = 1.0  # hover before searching
    search_yaw: float = 0.3  # yaw stick while searching (clockwise) and avoiding
    clear_range_m: float = 2.5  # a laser range beyond this (or no dot in range)...
    clear_frames: int = 6  # ...for this many frames in a row: a traversable path
    stop_range_m: float = 1.2  # following: a laser range below this...
    near_frames: int = 4  # ...for this many frames in a row stops, as a short TTC does...
    lost_dot_s: float = 0.5  # "no dot" this soon after a dot within clear_range_m: the dot missed, not gone
    ttc_stop_s: float = 1.5  # ...a time to collision below this (the laser's within clear_range_m; the flow's without it)
    # A dot nearer than this is not a wall ahead: the drone stops at stop_range_m long before, and
    # the band's lowest rows see the far floor, whose green patches pass for a dot there.
    min_trusted_range_m: float = 0.45
    flow_ttc_stop_s: float = 0.8  # with the laser: the flow's TTC below this stops too (a wall the laser missed)
    use_laser: bool = True  # False: flow only (the flow's TTC stops; turns are by angle)
    turn_rad: float = 1.57  # flow only: search and avoidance turn this far
    stopped_mps: float = 0.15  # avoiding: brake until the speed is below this, then turn
    search_max_s: float = 30.0  # searching or avoiding longer than this finds no way: land
    min_features: int = 20  # fewer flow tracks than this for vision_lost_s: vision lost...
    vision_lost_s: float = 0.5  # ...(or the EKF losing its way): hover, then search
    # failsafes
    navdata_hover_s: float = 0.5  # navdata silent this long: hover
    navdata_land_s: float = 3.0  # ...this long: land
    battery_land_percent: float = 15.0  # below this: land


@dataclass(frozen=True)
class LaserFinderConfig:
    """Finding the green dot and filtering its range (paper §3.1)."""

    min_dominance: int = 40  # G − max(R, B) (3 × 3 averaged) the dot's peak needs: green, not white
    min_contrast: float = 40.0  # 2G − max(R, B) above its maximum on the ring round the peak
    noise_contrast_factor: float = 4.0  # ...and this × the response's median roughness (noisy images)
    ring_inner_px: int = 4  # the ring the dot is compared with: a spot of σ ≈ 1.6 px has faded there
    ring_outer_px: int = 5
    max_dot_size_px: int = 8  # the dot's pixels above half its contrast fit in this, each way...
    max_dot_aspect: float = 1.5  # ...and are no longer one way than this times the other (+1 px)
    candidate_peak_fraction: float = 0.7  # a second spot with this × the dot's contrast: "ambiguous"
    # Tracking: where the previous frame's dot was (within these px), this fraction of min_contrast will do
    track_contrast_fraction: float = 0.5
    track_dx_px: float = 2.0
    track_dy_px: float = 4.0
    search_half_width_px: int = 4  # search this many px either side of the dot's column (0: all)
    min_range_m: float = 0.2  # the nearest the dot is looked for (with max_range_m: the band's rows)
    range_alpha: float = 0.4  # α-β filter on range: position gain
    range_beta: float = 0.1  # α-β filter on range: rate gain (settles in ~15 frames)
    max_gap_s: float = 0.5  # no valid reading for this long: the range filter restarts
    min_closing_speed_mps: float = 0.02  # slower approach: TTC is inf


@dataclass(frozen=True)
class OverlayConfig:
    """What the video overlay draws (paper Fig. 5 and more); each layer switchable."""

    corners: bool = True
    flow: bool = True
    bars: bool = True
    laser: bool = True
    ttc: bool = True
    warnings: bool = True
    flow_scale: float = 3.0  # drawn vector length per pixel of flow
    wall_close_m: float = 0.6  # laser range below this: "WALL CLOSE"
    ttc_warning_s: float = 2.0  # TTC below this: drawn as a warning
    low_confidence: float = 0.3  # flow confidence below this: "LOW FLOW CONFIDENCE"


@dataclass(frozen=True)
class ImuConfig:
    """A MEMS IMU like the AR.Drone 2.0's (6-axis, 200 Hz), as continuous-time noise densities.

    White noise is ``density / sqrt(dt)`` per sample; biases random-walk with ``*_bias_walk`` and
    start at a turn-on value drawn with ``*_turn_on_bias`` standard deviation per axis.

    Magnitudes: consumer MEMS parts of the navboard's class have datasheet noise of
    400–500 µg/√Hz (accelerometer) and 0.005–0.01 °/s/√Hz (gyro; in flight, motor vibration
    raises it, hence the value below). Parrot specifies the accelerometer at ±50 mg; a real
    AR.Drone 2.0 at rest (the ar-drone capture) reads |a| = 946 mg, tens of mg off, and gyro
    rates of ≈ 0.1 °/s after the firmware's own offset calibration.
    """

    rate_hz: float = 200.0
    accel_noise_density: float = 4.0e-3  # m/s²/√Hz (≈ 400 µg/√Hz)
    gyro_noise_density: float = 3.0e-4  # rad/s/√Hz (≈ 0.017 °/s/√Hz)
    accel_bias_walk: float = 3.0e-4  # m/s³/√Hz
    gyro_bias_walk: float = 2.0e-5  # rad/s²/√Hz
    accel_turn_on_bias: float = 0.2  # m/s² (≈ 20 mg, residual after flat trim)
    gyro_turn_on_bias: float = 5.0e-3  # rad/s (≈ 0.3 °/s)


@dataclass(frozen=True)
class PlantConfig:
    """What the simulated drone *is* (the plant), apart from its camera (``[plant_camera]``):
    its IMU as built, its clocks and its navdata link. The filter never reads it; what the filter
    believes is :class:`ImuConfig`, :class:`CameraConfig` and :class:`EkfConfig`.

    Per-unit values (turn-on biases, scale factors, misalignment) are drawn once per seed from
    the spreads below, as one drone off the production line differs from the next. The defaults
    are a real AR.Drone 2.0 as far as measurements of one and the datasheets of its parts go;
    each number says where it comes from.
    """

    rate_hz: float = 200.0  # navdata full mode: 200 Hz (the SDK's navdata_demo FALSE rate)
    # Noise densities: datasheet class of the navboard's MEMS parts (accelerometer 400–500 µg/√Hz;
    # gyro 0.005–0.01 °/s/√Hz, raised for motor vibration in flight), as ImuConfig's.
    accel_noise_density: float = 4.0e-3  # m/s²/√Hz
    gyro_noise_density: float = 3.0e-4  # rad/s/√Hz
    accel_bias_walk: float = 3.0e-4  # m/s³/√Hz (consumer MEMS in-run stability class)
    gyro_bias_walk: float = 2.0e-5  # rad/s²/√Hz
    # Accelerometer turn-on bias: mean and σ per axis (B, FLU). z: real AR.Drone 2.0s at rest read
    # |a| = 0.920 g (a 2020 OptiTrack-lab flight through ardrone_autonomy) and 0.946 g (the navdata
    # capture in npm ar-drone), i.e. −0.78 and −0.53 m/s²: mean −0.65, σ 0.15 (their half spread,
    # rounded up). x, y: Parrot's ±50 mg accelerometer spec taken as 2σ (0.25 m/s²).
    accel_bias_mean_mps2: tuple[float, float, float] = (0.0, 0.0, -0.65)
    accel_bias_sigma_mps2: tuple[float, float, float] = (0.25, 0.25, 0.15)
    # Gyro turn-on bias σ: the ar-drone capture reads ≈ 0.1 °/s at rest after the firmware's own
    # offset calibration; 0.3 °/s leaves room for temperature drift since that calibration.
    gyro_bias_sigma_rad_s: float = 5.0e-3
    # Scale factors (1 + N(0, σ²) per axis) and axis misalignment (a small rotation, σ per axis):
    # consumer MEMS sensitivity tolerance is ±2–3 % (accelerometer) and ±1–6 % (gyro, before any
    # factory trim); board mounting to within ~0.3°.
    accel_scale_sigma: float = 0.02
    gyro_scale_sigma: float = 0.01
    misalignment_sigma_rad: float = 0.005
    # The camera's clock against the IMU's: a frame stamped t (PaVE time on the navdata clock) was
    # exposed at t − offset. Not measured on a real drone (PaVE and navdata run on different drone
    # clocks); 0 is the nominal, the evaluation draws the filter's error of it.
    camera_time_offset_s: float = 0.0
    # Navdata over the drone's WiFi (a real AR.Drone 2.0's capture: 198 Hz effective, inter-arrival
    # median 5.2 ms, p99 11.8 ms, max 39 ms, 10 gaps over 20 ms in 73 s): single datagrams lost at
    # 1 % (200 → 198 Hz) and bursts at 10 per 73 s, each a silence of U(20 ms, max) (the largest
    # inter-arrival seen: 39 ms). The receive-time jitter itself is not modelled: in lock-step the
    # decoder's clock is the simulator's, and the IMU's time is the drone's own.
    navdata_loss_fraction: float = 0.01
    navdata_gap_rate_per_s: float = 10.0 / 73.0
    navdata_gap_max_s: float = 0.039
    # Video. H.264 at the real drone's rate: the ar-drone capture's 19 consecutive frames (an IDR
    # every 15, as here) are 98,835 bytes, 1.25 Mbit/s at 30 fps. The rest is not measured on an
    # AR.Drone and is said as such: an indoor exposure of 10 ms (a small CMOS camera's
    # auto-exposure under room light at 30 fps takes 5-20 ms), the auto-exposure's gain wandering
    # by σ 5 % with a 2 s time constant, and one P-frame in 200 lost before it leaves the drone
    # (its send buffer full on a busy WiFi): what follows it up to the next IDR is broken.
    video_bit_rate_bps: int = 1_250_000
    exposure_s: float = 0.010
    exposure_gain_sigma: float = 0.05
    exposure_gain_tau_s: float = 2.0
    video_frame_loss_fraction: float = 0.005


@dataclass(frozen=True)
class CalibrationSpreadConfig:
    """How far the filter's calibration is from the plant's in a ``gcs eval`` run (drawn per seed,
    as OpenVINS's simulator perturbs its estimator's calibration), and what the filter is told of it.

    The filter starts from the plant's camera with each intrinsic (fx, fy, cx, cy) scaled by
    1 + U(−r, r), its mount rotated by U(−a, a) about each axis, and a camera–IMU time offset wrong
    by U(0, t_max). It knows these spreads (a calibration's stated accuracy), not the draws.
    """

    intrinsics_ratio: float = 0.01
    rotation_rad: float = math.radians(0.5)
    time_offset_max_s: float = 0.030


@dataclass(frozen=True)
class EkfConfig:
    """The EKF visual-inertial odometry (paper §4–§5, ``gcs.slam``).

    The IMU process noise is :class:`ImuConfig`'s densities times ``imu_noise_scale``; the bias
    priors are its turn-on biases.
    """

    max_features: int = 30  # map size cap (natural features in view; the known target's corners come on top)
    min_matched_features: int = 20  # fewer natural features matched in a frame: seed new ones in empty cells
    min_vision_matches: int = 3  # fewer accepted matches: the snapshot says vision is lost
    grid_cols: int = 8  # seeding grid: at most one new feature per empty cell
    grid_rows: int = 5
    seed_border_px: int = 8  # no seeds this close to the border (beyond the patch's half size)
    corner_quality: float = 0.01  # Shi–Tomasi quality level
    corner_min_distance_px: int = 12
    corner_block_size_px: int = 5
    min_patch_std: float = 12.0  # grey-level std a patch needs to be kept (flat ones match anything)
    ncc_threshold: float = 0.80  # paper §5
    chi2_gate: float = 9.21  # χ²(2 dof) at 99 %: the search ellipse and the rescue gate
    max_search_half_px: int = 40  # search box cap round each prediction
    pixel_sigma_px: float = 2.0  # per axis: H.264 blocks and unwarped patches, not just NCC's sub-pixel noise
    rho_init_per_m: float = 1.0  # new inverse depth: ρ ± 2σ = [0, 2] covers 0.5 m to infinity
    rho_sigma_per_m: float = 0.5
    linearity_threshold: float = 0.1  # Civera 2008: switch inverse depth to XYZ below this
    mature_depth_ratio: float = 0.5  # σ_ρ ≤ this × ρ and...
    mature_prior_ratio: float = 0.5  # ...σ_ρ ≤ this × rho_sigma_per_m: the depth prior is taken back out of every estimate
    confidence_init: float = 0.5
    confidence_up: float = 0.1
    confidence_down: float = 0.2
    confidence_delete: float = 0.15  # a feature whose confidence falls below this is deleted
    residual_weight: float = 0.2  # weight of the newest residual in a feature's running mean
    max_mean_residual_px: float = 1.0  # a feature whose mean residual exceeds this is deleted (it disagrees with the map)
    ransac_hypotheses: int = 30  # 1-point RANSAC hypotheses per frame (at most one per match)
    ransac_threshold_px: float = 2.0
    ransac_seed: int = 0
    # Gauss–Newton iterations of a frame's update (iterated EKF): one linearisation is biased when
    # the frame lands far from its prediction, as when frames come seldom (a station short of CPU
    # keeping one in five: drift 67 % with one, 2 % with three, on the same flight)...
    vision_iterations: int = 3
    vision_linearity_px: float = 0.1  # ...stopped once the last linearisation predicted every pixel within this
    target_cols: int = 7  # the known target's inner corners (checkerboard)
    target_rows: int = 5
    target_sigma_m: float = 0.0005  # each corner on the board (a flat print); the board's place in W: init_*
    target_seed_margin: float = 2.0  # × corner spacing: no seeds this near the target (its outline is a depth edge)
    target_search_every_frames: int = 3  # while waiting for the target, look for it this seldom
    target_iterations: int = 5  # Gauss–Newton iterations of the update that acquires the target
    init_position_sigma_m: float = 0.01  # how well the drone is put on its mark, relative to the target
    init_velocity_sigma_mps: float = 0.02
    init_tilt_sigma_rad: float = 0.02  # roll and pitch at start
    init_yaw_sigma_rad: float = 0.005  # W's heading is the start heading, as well as the drone is aimed
    # What the filter is told of its calibration's accuracy and of the IMU's spread (0: nothing
    # beyond the matching noise and ImuConfig's turn-on biases). gcs eval's real-drone runs set
    # them from CalibrationSpreadConfig.
    calibration_pixel_sigma_px: float = 0.0  # intrinsics and mount errors, as white pixel noise
    mount_heading_sigma_rad: float = 0.0  # the mount's pan (and cx's error) about body z, in the reported attitude
    camera_time_offset_s: float = 0.0  # a frame stamped t was exposed at t − this: vision measures that pose
    camera_time_offset_sigma_s: float = 0.0  # the offset's prior σ: > 0 estimates it (a state)
    camera_rotation_sigma_rad: float = 0.0  # R_BC's prior σ per axis: > 0 estimates the mount's rotation
    intrinsics_sigma_px: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # fx, fy, cx, cy: > 0 estimates each
    accel_bias_prior_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)  # σ per axis of B; 0: ImuConfig's turn-on
    # The IMU unit's scale factors and gyro axis misalignment, estimated as states from priors of
    # these σ (per axis; 0: taken as exact, not estimated). gcs eval's real-drone runs set them from
    # the plant's spreads (PlantConfig.accel_scale_sigma, gyro_scale_sigma, misalignment_sigma_rad).
    accel_scale_sigma: float = 0.0
    gyro_scale_sigma: float = 0.0
    gyro_misalignment_sigma_rad: float = 0.0
    imu_noise_scale: float = 1.0  # × ImuConfig densities (> 1: an IMU noisier in flight than its ImuConfig says)
    max_imu_gap_s: float = 0.5  # an IMU gap is bridged with the last sample held up to this, then coasted blind
    gap_noise_scale: float = 10.0  # process noise std × this while the last sample is held
    blind_accel_density: float = 0.5  # m/s²/√Hz: how unknown the motion is when coasting without IMU
    blind_gyro_density: float = 0.05  # rad/s/√Hz: how unknown the turn is when coasting without IMU
    blind_step_s: float = 0.05  # coasting is propagated in steps this long
    max_accel_mps2: float = 160.0  # samples beyond these (16 g, 2000 °/s) are dropped as corrupt
    max_gyro_rad_s: float = 35.0


@dataclass(frozen=True)
class LifecycleConfig:
    """When the EKF starts, when it is lost and how it recovers (``gcs.slam.lifecycle``)."""

    acquire_timeout_s: float = 5.0  # flying this long without the known target: VIO without its scale
    lost_after_s: float = 1.0  # no vision update this long: lost, restart at the current estimate
    max_position_sigma_m: float = 1.0  # position σ beyond this (what a room allows): lost too
    ok_error_bound_m: float = 1.0  # status "ok" only while the filter's own bound on its position error...
    ok_error_sigmas: float = 3.0  # ...(this many σ on the worst axis) is within this; else "uncertain"
    recovered_after_frames: int = 15  # vision updates in a row after a restart: tracking again
    restart_velocity_sigma_mps: float = 0.3  # a restart takes the drone's own velocity, this well known
    min_restart_position_sigma_m: float = 0.05  # a restart's position and attitude σ are at least these
    min_restart_attitude_sigma_rad: float = 0.02
    target_position_sigma_m: float = 0.05  # re-initialised from the target's PnP pose: its prior
    target_attitude_sigma_rad: float = 0.03  # (the target's own update then fixes the pose)
    target_search_every_frames: int = 3  # without the target's scale, look for it this seldom...
    target_search_margin: float = 1.0  # ...where it is predicted, in a box grown by this × its size


@dataclass(frozen=True)
class DroneLimitsConfig:
    """The AR.Drone's control limits that scale the stick fractions of a ``Move``."""

    euler_angle_max_rad: float = 0.21  # control:euler_angle_max
    vz_max_mps: float = 0.7  # control:control_vz_max
    yaw_rate_max_rad_s: float = 1.75  # control:control_yaw
    altitude_max_m: float = 3.0  # control:altitude_max
    takeoff_altitude_m: float = 1.0


@dataclass(frozen=True)
class DynamicsConfig:
    """The simulated AR.Drone 2.0's airframe and onboard controller (``gcs.sim.dynamics``).

    Time constants are first-order lags of the onboard loops; the drag makes full tilt
    (``DroneLimitsConfig.euler_angle_max_rad`` = 0.21 rad) settle at ``g·tan(0.21) / 0.8`` ≈ 2.6 m/s.
    """

    radius_m: float = 0.3  # rotor tips with the indoor hull (517 × 451 mm): closer is a crash
    tilt_time_constant_s: float = 0.15  # roll/pitch follow the commanded tilt
    yaw_rate_time_constant_s: float = 0.15
    vz_time_constant_s: float = 0.2  # vertical speed follows its command
    altitude_gain_per_s: float = 1.25  # altitude hold: vz = k·error; 1/(4·τ_vz) is critically damped
    drag_per_s: float = 0.8  # linear horizontal drag [1/s]
    hover_brake_per_s: float = 2.0  # hover decelerates as dv/dt = −k·v
    landing_speed_mps: float = 0.5  # descent speed when landing, far from the floor
    touchdown_speed_mps: float = 0.15  # descent speed when landing, at the floor
    crash_speed_mps: float = 1.0  # powered floor contact faster than this is a crash


@dataclass(frozen=True)
class UltrasoundConfig:
    """The AR.Drone 2.0's downward ultrasound range finder (``gcs.sim.ultrasound``), which its
    altitude hold flies on: 40 kHz, a reading every 40 ms, echoes up to about 6 m."""

    rate_hz: float = 25.0
    noise_m: float = 0.01  # standard deviation of one reading
    range_max_m: float = 6.0  # no echo from farther: the firmware keeps its last altitude


@dataclass(frozen=True)
class ArDroneLinkConfig:
    """Where the AR.Drone is and how the link keeps it talking."""

    host: str = "192.168.1.1"
    navdata_port: int = 5554
    video_port: int = 5555
    at_port: int = 5556
    control_port: int = 5559
    keepalive_s: float = 0.03  # REF/PCMD/COMWDG cadence: well under the 50 ms com watchdog
    navdata_timeout_s: float = 0.5  # silence after which navdata is woken again
    hover_when_silent_s: float = 0.5  # no navdata this long during a move: hover (nobody sees where it goes)
    video_reconnect_s: float = 0.25  # between video connection attempts: frames again within ~0.3 s of the drone taking one
    full_navdata: bool = True  # navdata_demo FALSE: all options at ~200 Hz


@dataclass(frozen=True)
class SimConfig:
    """The simulated AR.Drone 2.0 (``gcs sim``)."""

    host: str = "127.0.0.1"
    navdata_port: int = 5554
    video_port: int = 5555
    at_port: int = 5556
    control_port: int = 5559
    scenario: str = "corridor"
    seed: int = 0
    navdata_hz: float = 200.0
    watchdog_s: float = 2.0  # no command for this long: hover (the real firmware's behaviour)
    battery_drain_percent_per_min: float = 0.5


@dataclass(frozen=True)
class RecordingConfig:
    """Where ``gcs serve`` keeps its flight recordings (``gcs.record``)."""

    enabled: bool = True  # record every session (``--no-record`` turns it off)
    directory: str = ""  # "" is the user's data directory: $XDG_DATA_HOME/gcs/recordings (~/.local/share/...)
    max_total_mb: int = 4000  # beyond this, the oldest recordings are removed (never the one being written)


# The AR.Drone 2.0's front camera as the plant: the intrinsics are CameraConfig's (Parrot's 93°
# diagonal lens at 640×360); the camera sits in the hull's nose, ahead of the navboard's IMU under
# the hull's centre: 9 cm forward is an estimate from the hull's drawings, not a measurement.
PLANT_CAMERA = CameraConfig(p_C_in_B_m=(0.09, 0.0, 0.0))


@dataclass(frozen=True)
class Config:
    """Every component's options."""

    camera: CameraConfig = field(default_factory=CameraConfig)  # the filter's (and vision's) camera model
    laser: LaserConfig = field(default_factory=LaserConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    nav: NavConfig = field(default_factory=NavConfig)
    laser_finder: LaserFinderConfig = field(default_factory=LaserFinderConfig)
    overlay: OverlayConfig = field(default_factory=OverlayConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)  # the filter's IMU model
    ekf: EkfConfig = field(default_factory=EkfConfig)
    lifecycle: LifecycleConfig = field(default_factory=LifecycleConfig)
    drone: DroneLimitsConfig = field(default_factory=DroneLimitsConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    ultrasound: UltrasoundConfig = field(default_factory=UltrasoundConfig)
    ardrone: ArDroneLinkConfig = field(default_factory=ArDroneLinkConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    # The simulated drone as it is; the filter's model of it is camera, imu and ekf above.
    plant: PlantConfig = field(default_factory=PlantConfig)
    plant_camera: CameraConfig = field(default_factory=lambda: PLANT_CAMERA)
    calibration_spread: CalibrationSpreadConfig = field(default_factory=CalibrationSpreadConfig)


def config_dir() -> Path:
    """The user's gcs config folder: ``$XDG_CONFIG_HOME/gcs``, else ``~/.config/gcs``."""
    return Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config") / "gcs"


def default_path() -> Path:
    """The config file used when none is named: ``$GCS_CONFIG`` or the user's config dir."""
    env = os.environ.get("GCS_CONFIG")
    if env:
        return Path(env)
    return config_dir() / "config.toml"


ARDRONE = "ardrone://"  # the source of a real AR.Drone 2.0 at a host


def ardrone_host(source: str) -> str | None:
    """The HOST of an ``ardrone://HOST`` source (whose profile applies); ``None`` for any other source.

    Raises:
        ConfigError: ``ardrone://`` without a host.
    """
    if not source.startswith(ARDRONE):
        return None
    host = source.removeprefix(ARDRONE).strip("/")
    if not host:
        raise ConfigError("--source ardrone://HOST needs a host, e.g. ardrone://192.168.1.1")
    return host


_PROFILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,252}")


def drone_profile_path(host: str) -> Path:
    """The profile of the real drone at ``host`` (``ardrone://HOST``): ``<config dir>/drones/HOST.toml``.

    Raises:
        ConfigError: a host that cannot name a file (only letters, digits, ``.``, ``-``, ``_``).
    """
    if not _PROFILE_NAME.fullmatch(host):
        raise ConfigError(f"drone host {host!r} cannot name a profile: expected a host name or an IPv4 address")
    return config_dir() / "drones" / f"{host}.toml"


def load_drone_profile(config: Config, host: str) -> tuple[Config, Path | None]:
    """``config`` with the profile of the drone at ``host`` applied over it, and the profile's path
    (``None`` when the drone has none: ``config`` as it was).

    Raises:
        ConfigError: the profile is not valid TOML, or has unknown keys or wrong types.
    """
    path = drone_profile_path(host)
    if not path.exists():
        return config, None
    return from_dict(_read_toml(path), where=str(path), base=config), path


def _apply(section: Any, values: dict[str, Any], where: str) -> Any:
    """Return ``section`` with ``values`` replaced, checking names and types."""
    fields = {f.name: f for f in dataclasses.fields(section)}
    changes = {}
    for name, value in values.items():
        if name not in fields:
            raise ConfigError(f"{where}: unknown key {name!r}; expected one of {sorted(fields)}")
        current = getattr(section, name)
        if isinstance(current, bool) != isinstance(value, bool):
            raise ConfigError(f"{where}.{name}: expected {type(current).__name__}, got {value!r}")
        if isinstance(current, float) and isinstance(value, int):
            value = float(value)
        if isinstance(current, tuple):
            value = _numbers_like(current, value, f"{where}.{name}")
        if type(value) is not type(current):
            raise ConfigError(f"{where}.{name}: expected {type(current).__name__}, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{where}.{name}: expected a finite number, got {value!r}")
        changes[name] = value
    return dataclasses.replace(section, **changes)


def _numbers_like(current: tuple, value: Any, where: str) -> tuple:
    """A TOML array as a tuple of finite numbers shaped like ``current`` (a vector or a matrix's rows)."""
    if not isinstance(value, (list, tuple)) or len(value) != len(current):
        raise ConfigError(f"{where}: expected {len(current)} entries, got {value!r}")
    out = []
    for old, new in zip(current, value):
        if isinstance(old, tuple):
            out.append(_numbers_like(old, new, where))
        elif isinstance(new, bool) or not isinstance(new, (int, float)) or not math.isfinite(new):
            raise ConfigError(f"{where}: expected finite numbers, got {value!r}")
        else:
            out.append(float(new))
    return tuple(out)


def from_dict(data: dict[str, Any], where: str = "config", base: Config | None = None) -> Config:
    """Build a :class:`Config` from ``base`` (the defaults) overridden by a nested dict (a parsed TOML)."""
    config = Config() if base is None else base
    sections = {f.name for f in dataclasses.fields(Config)}
    changes = {}
    for name, values in data.items():
        if name not in sections:
            raise ConfigError(f"{where}: unknown section [{name}]; expected one of {sorted(sections)}")
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: [{name}] must be a table, got {values!r}")
        changes[name] = _apply(getattr(config, name), values, f"{where}[{name}]")
    return dataclasses.replace(config, **changes)


def load(path: str | Path | None = None) -> Config:
    """Load the config: defaults, overridden by the TOML file when there is one.

    Args:
        path: the file; ``None`` means :func:`default_path`, which may be absent (defaults then).
            A path given explicitly must exist.
    """
    explicit = path is not None
    file = Path(path) if explicit else default_path()
    if not file.exists():
        if explicit:
            raise ConfigError(f"config file {file} does not exist")
        return Config()
    return from_dict(_read_toml(file), where=str(file))


def _read_toml(file: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(file.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{file}: not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"{file}: cannot read it: {exc.strerror or exc}") from exc


def save_section(path: str | Path, name: str, section: Any, fields: tuple[str, ...] | None = None) -> Path:
    """Write one section into the TOML file at ``path``, keeping the file's other sections;
    ``fields``: only these of the section, merged into what the file's table has."""
    file = Path(path)
    data: dict[str, Any] = {}
    if file.exists():
        try:
            data = tomllib.loads(file.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{file}: not valid TOML, not overwriting it: {exc}") from exc
    values = dataclasses.asdict(section)
    if fields is not None:
        table = data.get(name)
        values = {**(table if isinstance(table, dict) else {}), **{key: values[key] for key in fields}}
    data[name] = values
    from_dict(data, where=str(file))  # never write a file that would not load
    tmp = file.with_suffix(file.suffix + ".tmp")
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(tomli_w.dumps(data))
        tmp.replace(file)
    except OSError as exc:
        raise ConfigError(f"{file}: cannot write it: {exc.strerror or exc}") from exc
    return file


def describe(config: Config) -> str:
    """One line per section, for the start-up log."""
    return "\n".join(f"{f.name}: {getattr(config, f.name)}" for f in dataclasses.fields(config))
