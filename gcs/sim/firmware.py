"""The simulated AR.Drone 2.0's firmware, and ``gcs sim`` which serves it on loopback.

:class:`SimDrone` is the drone without I/O: AT datagrams in, navdata datagrams and video frames
out, time advanced only by :meth:`SimDrone.tick` (5 ms). :class:`SimServer` runs it in real time
on the AR.Drone's ports (navdata UDP 5554, video TCP 5555, AT UDP 5556, control TCP 5559);
:class:`Lockstep` runs it as fast as the CPU allows and hands over exactly what the link would
deliver, for evaluation.

What the firmware does, as the real one does:

- navdata starts in *bootstrap* (header + checksum only) after a client's wake-up datagram, to
  the sender's address:port, from the navdata port; ``general:navdata_demo`` TRUE gives the demo
  option at ~15 Hz, FALSE the full set at 200 Hz. A CONFIG sets state bit 6 (command ack) until
  ``CTRL 5``.
- the simulator truth option (:data:`gcs.link.ardrone.navdata.SIM_TRUTH_TAG`) is added only once a
  client sends ``AT*CONFIG=n,"gcs:sim_truth","TRUE"``: strict clients (pyardrone) stop on an
  unknown tag, so nobody gets it unasked. Like every CONFIG it applies to the drone, not to one
  client.
- AT commands: sequence numbers up to the last accepted one are ignored, 1 restarts the count,
  as does 2 s of silence; malformed or unknown commands and CONFIG values a key cannot take
  (``control:altitude_max`` outside 500–100000 mm, a boolean that is not TRUE/FALSE) are
  ignored and counted; an absurd PCMD (NaN, infinite, outside [−1, 1]) is not obeyed: the drone
  hovers, and it is counted.
- the configuration is bounded, whatever a client sends: the keys the firmware acts on
  (:data:`MODELLED_CONFIG_KEYS`) are always stored, other keys up to ``OTHER_CONFIG_KEYS_MAX``
  of them (a real drone has a few hundred, which clients may set; more new ones are refused),
  and a key or value longer than ``CONFIG_KEY_MAX_BYTES`` / ``CONFIG_VALUE_MAX_BYTES`` never;
  a refused CONFIG is not acknowledged and is counted (``config_refused``).
- watchdog: 50 ms without a command sets the com-watchdog bit; ``watchdog_s`` without a command
  (or wake-up) is a lost link: the drone hovers, navdata stops and the AT count restarts. A
  wake-up restarts navdata, with bit 13 (com lost) set until the next command.
- REF bit 9 takes off / lands; bit 8 toggles emergency on its rising edge (clients repeat REF, the
  drone must not flip on every copy); emergency cuts the motors.
- reboot (:meth:`SimDrone.reboot`; SIGUSR1 to ``gcs sim``): the configuration is forgotten and
  navdata is silent until a client wakes it, in bootstrap with its count from 1.
- video: each TCP client starts on an IDR, PaVE with 64-byte headers, H.264 640×368 coded with a
  640×360 display crop, an IDR every 15 frames.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import functools
import json
import logging
import math
import signal
import sys
import time
from collections.abc import Iterator

import numpy as np

from gcs import config as gcs_config
from gcs.config import Config, PlantConfig
from gcs.geometry import camera_mount, euler_zyx_to_quat, quat_multiply, quat_to_euler_zyx, quat_to_rotation
from gcs.inertial import GRAVITY_MPS2
from gcs.link.ardrone import at
from gcs.link.ardrone.commander import ArDroneCommander, session_configs
from gcs.link.ardrone.decoder import ArDroneDecoder
from gcs.link.ardrone.navdata import (
    SIM_TRUTH_CONFIG_KEY,
    AltitudeOption,
    CtrlState,
    DemoOption,
    DroneFlags,
    EulerAnglesOption,
    Navdata,
    PhysMeasuresOption,
    RawMeasuresOption,
    SimTruthOption,
    TimeOption,
    encode_navdata,
)
from gcs.errors import LinkError, SimError
from gcs.lifeline import die_with_parent, watch_pipe
from gcs.link.ardrone.pave import PaveFrameType, encode_pave, h264_pave_header
from gcs.link.ports import port_in_use
from gcs.link.tap import RawTap
from gcs.link.video import H264Encoder
from gcs.messages import DroneState, FlightState, Frame, ImuSample, SimTruth
from gcs.sim.dynamics import DroneDynamics
from gcs.sim.imu import ImuModel
from gcs.sim.perturb import plant_world
from gcs.sim.plant import CameraExposure, NavdataLoss, PoseHistory, VideoLoss
from gcs.sim.render import Render, Renderer
from gcs.sim.ultrasound import Ultrasound
from gcs.sim.world import make_world

log = logging.getLogger(__name__)

TICK_S = 0.005  # navdata and physics at 200 Hz
DEMO_EVERY_TICKS = 13  # demo navdata at ~15 Hz
COM_WATCHDOG_S = 0.05
GOP = 15
MAX_ENCODES_PENDING = 2  # rendered frames waiting for the encoder, at most (past it a frame is dropped)
FIRMWARE_VERSION = "2.4.8"
ALTITUDE_MAX_MM = (500, 100_000)  # control:altitude_max values the firmware takes [mm]
_BOOLEAN_KEYS = frozenset({"general:navdata_demo", SIM_TRUTH_CONFIG_KEY})
# The CONFIG keys the firmware acts on (SimDrone._config): the station sends the first three
# (navdata mode, truth option, camera), third-party clients the altitude limit too.
MODELLED_CONFIG_KEYS = frozenset({"general:navdata_demo", SIM_TRUTH_CONFIG_KEY, "video:video_channel",
                                  "control:altitude_max"})
OTHER_CONFIG_KEYS_MAX = 32  # keys it stores without acting on them; new ones past this are refused
CONFIG_KEY_MAX_BYTES = 64  # the SDK's keys (section:name, ASCII) are under 40 bytes
CONFIG_VALUE_MAX_BYTES = 256  # and its values (numbers, names, descriptions, ids) far shorter
# The bottom camera looks down: the front camera's pose pitched 90° nose down.
Q_FRONT_TO_BOTTOM = euler_zyx_to_quat(0.0, math.pi / 2, 0.0)

_CTRL_STATES = {
    FlightState.LANDED: CtrlState.LANDED,
    FlightState.TAKING_OFF: CtrlState.TAKING_OFF,
    FlightState.HOVERING: CtrlState.HOVERING,
    FlightState.FLYING: CtrlState.FLYING,
    FlightState.LANDING: CtrlState.LANDING,
    FlightState.EMERGENCY: CtrlState.DEFAULT,
}
_MOTORS_ON = frozenset({FlightState.TAKING_OFF, FlightState.HOVERING, FlightState.FLYING, FlightState.LANDING})
_ALWAYS_ON = (
    DroneFlags.VIDEO_ON
    | DroneFlags.CAMERA_READY
    | DroneFlags.PIC_VERSION_OK
    | DroneFlags.AT_CODEC_THREAD
    | DroneFlags.NAVDATA_THREAD
    | DroneFlags.VIDEO_THREAD
    | DroneFlags.ACQUISITION_THREAD
)


def _config_value_ok(key: str, value: str) -> bool:
    """Whether a CONFIG value is one the key can take (an unknown key takes anything)."""
    if key in _BOOLEAN_KEYS:
        return value.strip().upper() in ("TRUE", "FALSE")
    if key == "control:altitude_max":
        try:
            altitude_mm = int(value)
        except ValueError:
            return False
        return ALTITUDE_MAX_MM[0] <= altitude_mm <= ALTITUDE_MAX_MM[1]
    return True


@dataclasses.dataclass
class FirmwareCounters:
    """What the firmware accepted and ignored."""

    datagrams: int = 0
    commands: int = 0
    malformed: int = 0  # syntax errors, unknown commands, bad arguments, oversized or empty datagrams
    out_of_order: int = 0  # sequence number below the last accepted one
    absurd: int = 0  # PCMD values that are not finite or outside [-1, 1]
    config_refused: int = 0  # CONFIGs not stored: a key or value too long, a new key past the cap
    navdata_sent: int = 0
    frames_rendered: int = 0
    reboots: int = 0


@dataclasses.dataclass(frozen=True)
class VideoFrame:
    """One rendered and encoded frame, ready for PaVE framing."""

    t_s: float
    frame_number: int
    payload: bytes
    keyframe: bool
    render: Render


@dataclasses.dataclass(frozen=True)
class FrameShot:
    """A frame due: its stamp on the drone's clock [s], number, camera and the pose it shows."""

    t_s: float
    frame_number: int
    camera: str
    p_B_in_W_m: np.ndarray
    q_WB: np.ndarray
    omega_C_rad_s: np.ndarray  # the camera's turn rate, in C (its exposure blurs by it)


class SimDrone:
    """The simulated AR.Drone 2.0 without I/O.

    Args:
        config: every option; the scenario, seed, camera, laser, IMU and limits come from here.
        scenario, seed: override ``config.sim``'s.
        plant: the drone as built (``config.plant`` and ``config.plant_camera``: its IMU's
            per-unit errors, its camera's mount and late clock; :class:`Lockstep` adds the
            navdata losses). ``False`` (the default) is the ideal drone: exactly the filter's
            model, ``config.imu`` and ``config.camera``.
    """

    def __init__(self, config: Config, scenario: str | None = None, seed: int | None = None,
                 plant: bool = False) -> None:
        self.config = config
        self.scenario = scenario or config.sim.scenario
        self.seed = config.sim.seed if seed is None else seed
        self.plant = config.plant if plant else None
        self.camera_config = config.plant_camera if plant else config.camera
        self.world = make_world(self.scenario, self.seed)
        self.renderer = Renderer(self.world, self.camera_config, config.laser, self.seed)
        self.dynamics = DroneDynamics(
            config.drone,
            config.dynamics,
            distance_fn=self.world.distance_to_surfaces,
            battery_drain_percent_per_min=config.sim.battery_drain_percent_per_min,
        )
        self.imu = ImuModel(self.plant or config.imu, self.seed)
        offset_s = 0.0 if self.plant is None else self.plant.camera_time_offset_s
        self._camera_offset_s = offset_s
        self._poses = PoseHistory(offset_s, TICK_S) if offset_s > 0.0 else None
        self.exposure = None if self.plant is None else CameraExposure(self.plant, self.camera_config, self.seed)
        self._R_BC = camera_mount(self.camera_config)[0]
        self.ultrasound = Ultrasound(self.world, config.ultrasound, self.seed)
        self._raw_altitude_m = 0.0  # the ultrasound's last height while the motors run, else 0
        self._echo = False  # its last measurement heard an echo
        self.counters = FirmwareCounters()
        self.t_s = 0.0
        self.ticks = 0
        self.last_imu: ImuSample | None = None
        self.camera = "front"
        self._sequence = 0
        self._frame_number = 0
        self._next_frame_t = 0.0
        self._mode = "bootstrap"  # then "demo" or "full"
        self._truth_on = False
        self._ack = False
        self._configs: dict[str, str] = {"general:navdata_demo": "TRUE", "video:video_channel": "0"}
        self._other_configs = 0  # keys stored outside MODELLED_CONFIG_KEYS
        self._last_seq = 0
        self._last_command_t: float | None = None  # last accepted command
        self._link_t: float | None = None  # last accepted command or wake-up: the watchdog's start
        self._navdata_on = False  # a client woke navdata and the link has not been lost since
        self._com_lost = False  # state bit 13: the link was lost, no command since
        self._emergency_bit = False
        self._laser_range_m = math.nan
        self._boot_t_s = 0.0  # the clock it reports (navdata time, PaVE) starts at its last boot

    # ---------------------------------------------------------------------------------------
    # AT commands

    def handle_datagram(self, data: bytes) -> None:
        """Apply one AT datagram; whatever is malformed, out of order or absurd is ignored."""
        decoded = at.decode_datagram(data)
        self.counters.datagrams += 1
        self.counters.malformed += len(decoded.errors)
        if not decoded.commands and not decoded.errors:
            self.counters.malformed += 1  # empty, or bare terminators
        for numbered in decoded.commands:
            self._handle(numbered)

    def _handle(self, numbered: at.NumberedCommand) -> None:
        silent = self._last_command_t is None or self.t_s - self._last_command_t > self.config.sim.watchdog_s
        if numbered.seq != 1 and not silent and numbered.seq <= self._last_seq:
            self.counters.out_of_order += 1
            return
        self._last_seq = numbered.seq
        self._last_command_t = self._link_t = self.t_s
        self._com_lost = False
        self.counters.commands += 1
        match numbered.command:
            case at.Ref() as ref:
                self._ref(ref)
            case at.Pcmd() | at.PcmdMag() as pcmd:
                self._pcmd(pcmd)
            case at.Ftrim():
                self.dynamics.flat_trim()
            case at.Config(key=key, value=value):
                self._config(key, value)
            case at.Ctrl(mode=mode):
                if mode == at.CTRL_ACK:
                    self._ack = False
            case at.Comwdg() | at.Calib() | at.ConfigIds():
                pass

    def _ref(self, ref: at.Ref) -> None:
        if ref.emergency and not self._emergency_bit:
            self.dynamics.emergency()
        self._emergency_bit = ref.emergency
        if ref.emergency:
            return
        if ref.takeoff:
            self.dynamics.takeoff()
        else:
            self.dynamics.land()

    def _pcmd(self, pcmd: at.Pcmd | at.PcmdMag) -> None:
        if not pcmd.flag & at.PCMD_PROGRESSIVE:
            self.dynamics.hover()
            return
        sticks = np.array([pcmd.roll, pcmd.pitch, pcmd.gaz, pcmd.yaw])
        if not np.all(np.isfinite(sticks)) or np.any(np.abs(sticks) > 1.0):
            self.counters.absurd += 1
            self.dynamics.hover()
            return
        # PCMD has the drone's signs (pitch < 0 forward, yaw > 0 clockwise); the dynamics FLU's.
        self.dynamics.set_sticks(pcmd.roll, -pcmd.pitch, pcmd.gaz, -pcmd.yaw)

    def _config(self, key: str, value: str) -> None:
        if len(key) > CONFIG_KEY_MAX_BYTES or len(value) > CONFIG_VALUE_MAX_BYTES:  # AT text is ASCII
            self.counters.config_refused += 1
            return
        if not _config_value_ok(key, value):
            self.counters.malformed += 1
            return
        if key not in MODELLED_CONFIG_KEYS and key not in self._configs:
            if self._other_configs >= OTHER_CONFIG_KEYS_MAX:
                self.counters.config_refused += 1
                return
            self._other_configs += 1
        self._configs[key] = value
        self._ack = True
        truthy = value.strip().upper() == "TRUE"
        if key == "general:navdata_demo":
            self._mode = "demo" if truthy else "full"
        elif key == SIM_TRUTH_CONFIG_KEY:
            self._truth_on = truthy
        elif key == "video:video_channel":
            self.camera = "bottom" if value.strip() == "1" else "front"
        elif key == "control:altitude_max":
            limits = dataclasses.replace(self.config.drone, altitude_max_m=int(value) / 1000.0)
            self.dynamics.set_limits(limits)

    def reboot(self) -> None:
        """The firmware restarts: everything a client set up is forgotten (navdata back to
        bootstrap and silent until woken, its count from 1, the configuration and the truth option
        reset, the AT count and the watchdog afresh), as a real reboot does.

        The vehicle is kept hovering where it is, which a real drone rebooting in the air would not
        do (it falls): the simulation is of what the link sees, so that the station's reconnection
        and reconfiguration can be tested in flight. The clock it reports (navdata time option,
        PaVE timestamps) starts again from 0, as a rebooted drone's does; the truth keeps the
        simulation's time."""
        self._boot_t_s = self.t_s
        self.counters.reboots += 1
        self._sequence = 0
        self._mode = "bootstrap"
        self._truth_on = False
        self._ack = False
        self._configs = {"general:navdata_demo": "TRUE", "video:video_channel": "0"}
        self._other_configs = 0
        self._last_seq = 0
        self._last_command_t = self._link_t = None
        self._navdata_on = False
        self._com_lost = False
        self.camera = "front"
        self.dynamics.hover()
        log.info("rebooted: configuration forgotten, navdata silent until woken")

    def config_file(self) -> str:
        """The configuration as ``CTRL 4`` returns it on the control port: ``key = value`` lines."""
        return "".join(f"{key} = {value}\n" for key, value in sorted(self._configs.items()))

    def wake(self) -> None:
        """A client's wake-up datagram on the navdata port: navdata (re)starts."""
        if not self._navdata_on:
            self._navdata_on = True
            self._link_t = self.t_s  # the client gets ``watchdog_s`` to send its first command

    # ---------------------------------------------------------------------------------------
    # Time

    def tick(self) -> bytes | None:
        """Advance 5 ms: physics, IMU, watchdog. Returns the navdata datagram to send, if any."""
        f_B, omega_B = self.dynamics.step(TICK_S)
        self.ticks += 1
        self.t_s = self.ticks * TICK_S
        if self._poses is not None:
            self._poses.add(self.t_s, self.dynamics.p_B_in_W_m, self.dynamics.q_WB)
        self.last_imu = self.imu.measure(self.t_s, f_B, omega_B, TICK_S)
        self._sense_altitude()
        if self._link_t is not None and self.t_s - self._link_t > self.config.sim.watchdog_s:
            log.info("no AT command for %.1f s: link lost, hovering", self.t_s - self._link_t)
            self._link_t = None
            self._navdata_on = False
            self._com_lost = True
            self.dynamics.hover()
        if not self._navdata_on:
            return None
        silence = math.inf if self._last_command_t is None else self.t_s - self._last_command_t
        if self._mode == "demo" and self.ticks % DEMO_EVERY_TICKS:
            return None
        self.counters.navdata_sent += 1
        return encode_navdata(self._navdata(silence))

    def _sense_altitude(self) -> None:
        """The altitude hold's ultrasound: a new reading goes to the controller and to navdata."""
        d = self.dynamics
        reading = self.ultrasound.measure(self.t_s, d.p_B_in_W_m, d.q_WB)
        if d.flight_state not in _MOTORS_ON:
            self._raw_altitude_m, self._echo = 0.0, False
        elif reading is not None:
            self._echo = reading.echo
            if reading.echo:
                self._raw_altitude_m = reading.height_m
                d.sense_altitude(reading.height_m)

    def _altitude_m(self) -> float:
        """Navdata's altitude [m]: the firmware's estimate with the motors on, else 0."""
        d = self.dynamics
        return round(max(d.altitude_estimate_m, 0.0), 3) if d.flight_state in _MOTORS_ON else 0.0

    def frame_due(self) -> bool:
        """Whether a camera frame is due at the current tick (30 fps on the 5 ms grid)."""
        if self.t_s + 1e-9 < self._next_frame_t:
            return False
        self._next_frame_t += 1.0 / self.config.camera.fps
        return True

    def render(self) -> tuple[float, int, Render]:
        """Render the camera at the current pose: ``(t_s, frame_number, render)``, ``t_s`` on the
        clock the drone reports (since its last boot); a plant's camera with a time offset shows the
        pose of that long ago (its stamp is late)."""
        shot = self.frame_shot()
        render = self.shoot(shot)
        self.frame_rendered(shot, render)
        return shot.t_s, shot.frame_number, render

    def shoot(self, shot: FrameShot) -> Render:
        """The frame of ``shot`` as the camera takes it: rendered at its pose and, for a plant,
        exposed (:class:`~gcs.sim.plant.CameraExposure`: motion blur, the auto-exposure's gain).
        Frames must be shot in order (the exposure's gain is a process in time); any thread."""
        render = self.renderer.render(shot.p_B_in_W_m, shot.q_WB, shot.frame_number)
        if self.exposure is None:
            return render
        return dataclasses.replace(render, image=self.exposure.expose(render.image, shot.t_s, shot.omega_C_rad_s))

    def frame_shot(self) -> FrameShot:
        """The next frame's stamp, number and camera pose (:meth:`render`'s first half: what a
        renderer elsewhere needs, taken at the tick the frame is due)."""
        p_B_in_W_m, q_WB = self.dynamics.p_B_in_W_m, self.dynamics.q_WB
        omega_B = self.dynamics.omega_B_rad_s
        if self._poses is not None:
            p_B_in_W_m, q_WB = self._poses.at(self.t_s - self._camera_offset_s)
        if self.camera == "bottom":
            q_WB = quat_multiply(q_WB, Q_FRONT_TO_BOTTOM)
            omega_B = quat_to_rotation(Q_FRONT_TO_BOTTOM).T @ omega_B
        shot = FrameShot(self.t_s - self._boot_t_s, self._frame_number, self.camera, p_B_in_W_m, q_WB,
                         self._R_BC.T @ omega_B)
        self._frame_number += 1
        return shot

    def frame_rendered(self, shot: FrameShot, render: Render) -> None:
        """Count a frame of :meth:`frame_shot` rendered; a front frame's laser range is the truth's."""
        self.counters.frames_rendered += 1
        if shot.camera == "front":
            self._laser_range_m = render.laser_range_m

    def truth(self) -> SimTruth:
        """Ground truth now; the laser range is the last front frame's."""
        return dataclasses.replace(self.dynamics.truth(self.t_s), laser_range_m=self._laser_range_m)

    # ---------------------------------------------------------------------------------------
    # Navdata

    def _flags(self, silence_s: float) -> int:
        state = self.dynamics.flight_state
        flags = _ALWAYS_ON
        if state in _MOTORS_ON:
            flags |= DroneFlags.FLYING | DroneFlags.ALTITUDE_CONTROL
        if self._ack:
            flags |= DroneFlags.COMMAND_ACK
        if self._mode == "demo":
            flags |= DroneFlags.NAVDATA_DEMO
        if self._mode == "bootstrap":
            flags |= DroneFlags.BOOTSTRAP
        if self.dynamics.battery_percent < 20.0:
            flags |= DroneFlags.BATTERY_LOW
        if state == FlightState.EMERGENCY:
            flags |= DroneFlags.EMERGENCY
            if self.dynamics.collided:
                flags |= DroneFlags.CUTOUT
            else:
                flags |= DroneFlags.USER_EMERGENCY
        if silence_s > COM_WATCHDOG_S:
            flags |= DroneFlags.COM_WATCHDOG
        if self._com_lost:
            flags |= DroneFlags.COM_LOST
        return int(flags)

    def _navdata(self, silence_s: float) -> Navdata:
        self._sequence += 1
        options: list = []
        if self._mode != "bootstrap":
            options.append(self._demo())
        if self._mode == "full":
            options += self._full_options()
        if self._truth_on:
            options.append(SimTruthOption.from_message(self.truth()))
        return Navdata(self._flags(silence_s), self._sequence, 1, tuple(options))

    def _demo(self) -> DemoOption:
        d = self.dynamics
        roll, pitch, yaw = quat_to_euler_zyx(d.q_WB)
        vx, vy, vz = d.v_B_mps
        return DemoOption(
            ctrl_state=int(_CTRL_STATES.get(d.flight_state, CtrlState.DEFAULT)) << 16,
            battery_percent=int(round(d.battery_percent)),
            # The drone's axes are FRD: θ > 0 nose up, ψ > 0 clockwise; FLU flips y and z.
            pitch_rad=-pitch,
            roll_rad=roll,
            yaw_rad=-yaw,
            altitude_m=self._altitude_m(),
            velocity_mps=(vx, -vy, -vz),
            num_frames=self._frame_number,
        )

    def _full_options(self) -> list:
        d, sample = self.dynamics, self.last_imu
        assert sample is not None
        f, w = sample.accel_mps2, sample.gyro_rad_s
        accs_frd = (float(f[0]), float(-f[1]), float(-f[2]))
        gyros_frd = (float(w[0]), float(-w[1]), float(-w[2]))
        altitude_m, raw_m = self._altitude_m(), round(self._raw_altitude_m, 3)
        # Accelerometer tilt angles, as the drone computes them from gravity alone.
        theta_a = math.atan2(-accs_frd[0], -accs_frd[2])
        phi_a = math.atan2(accs_frd[1], -accs_frd[2])
        # Raw counts: ≈2048 at 0 g and ≈512 LSB per g (inverted), ~16.4 LSB per °/s.
        # (min/max, not np.clip: the same numbers, and six scalar np.clip calls were ~8 % of a tick)
        accs_lsb = tuple(int(min(max(2048 - a / GRAVITY_MPS2 * 512, 0), 4095)) for a in accs_frd)
        gyros_lsb = tuple(int(min(max(math.degrees(g) * 16.4, -32768), 32767)) for g in gyros_frd)
        return [
            TimeOption((self.t_s - self._boot_t_s) % 2048.0),
            RawMeasuresOption(accs_lsb, gyros_lsb, (0, 0), 12.0 * d.battery_percent / 100 + 0.6,
                              nb_echo=int(self._echo), alt_temp_m=raw_m),
            PhysMeasuresOption(35.0, 0, accs_frd, gyros_frd),
            EulerAnglesOption(theta_a, phi_a),
            AltitudeOption(altitude_m, -float(d.v_W_mps[2]), altitude_m, raw_m),
        ]


class VideoEncoder:
    """Encodes rendered frames and frames them as PaVE, as the drone's video thread does.

    Args:
        config: the camera's size and rate.
        plant: the drone as built: its stream's bit rate, and the encoded frames it loses
            (:class:`~gcs.sim.plant.VideoLoss`); ``None`` is the ideal drone.
        seed: the losses' draws.
    """

    def __init__(self, config: Config, plant: PlantConfig | None = None, seed: int = 0) -> None:
        cam = config.camera
        bit_rate = {} if plant is None else {"bit_rate": plant.video_bit_rate_bps}
        self._encoder = H264Encoder(cam.width_px, cam.height_px, cam.fps, gop=GOP, **bit_rate)
        self._width, self._height = cam.width_px, cam.height_px
        self._keyframe_wanted = True
        self._position = 0
        self.loss = None if plant is None else VideoLoss(plant, seed)

    def request_keyframe(self) -> None:
        """The next frame is an IDR (a new client must start on one)."""
        self._keyframe_wanted = True

    def encode(self, t_s: float, frame_number: int, image: np.ndarray) -> list[tuple[bytes, bool]]:
        """PaVE packets (bytes, is_keyframe) for one image."""
        packets = []
        for payload in self._encoder.encode(image, keyframe=self._keyframe_wanted):
            header = h264_pave_header(
                payload, frame_number=frame_number, timestamp_ms=int(round(t_s * 1000)),
                display_size=(self._width, self._height), stream_position=self._position,
            )
            # The drone's count, as in a real stream: the parameter sets are not counted.
            self._position += header.payload_size - header.header1_size - header.header2_size
            keyframe = header.frame_type == PaveFrameType.IDR
            if self.loss is not None and self.loss.loses(keyframe):
                continue  # encoded and counted in the stream's position, never sent
            packets.append((encode_pave(header, payload), keyframe))
        self._keyframe_wanted = False
        return packets


# ---------------------------------------------------------------------------------------------
# Real time on sockets


class _Navdata(asyncio.DatagramProtocol):
    def __init__(self, server: SimServer) -> None:
        self._server = server

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        # Any datagram wakes navdata, sent back to exactly that address:port.
        self._server.navdata_client = addr
        self._server.drone.wake()


class _At(asyncio.DatagramProtocol):
    def __init__(self, server: SimServer) -> None:
        self._server = server

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self._server.drone.handle_datagram(data)


@dataclasses.dataclass
class _VideoClient:
    writer: asyncio.StreamWriter
    started: bool = False  # has had its first IDR


class SimServer:
    """Serves a :class:`SimDrone` in real time on the AR.Drone 2.0's ports.

    Args:
        drone: the simulated drone.
        host: address to bind (127.0.0.1 by default: the simulator is not for the network).
        ports: navdata, video, AT and control port; 0 picks a free one (see :attr:`ports`).
    """

    def __init__(self, drone: SimDrone, host: str, navdata_port: int, video_port: int, at_port: int,
                 control_port: int) -> None:
        self.drone = drone
        self.host = host
        self._wanted = {"navdata": navdata_port, "video": video_port, "at": at_port, "control": control_port}
        self.ports: dict[str, int] = {}
        self.navdata_client: tuple | None = None
        self._navdata: asyncio.DatagramTransport | None = None
        self._closers: list = []
        self._video_clients: list[_VideoClient] = []
        self._control_writers: list[asyncio.StreamWriter] = []
        self._handlers: set[asyncio.Task] = set()  # one per connected TCP client
        self._encoder = VideoEncoder(drone.config, drone.plant, drone.seed)
        # A plant's navdata crosses a lossy WiFi, as in lock-step: the datagrams it loses are never sent.
        self.navdata_loss = None if drone.plant is None else NavdataLoss(drone.plant, drone.seed)
        self._render_thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="sim-render")
        self._encode_thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="sim-encode")
        self._render_busy = False
        self._encodes_pending = 0
        self.frames_skipped = 0
        self._tasks: list[asyncio.Task] = []

    async def start(self) -> None:
        """Bind the ports and start the clock.

        Raises:
            LinkError: a port is in use (the error names it and, where it can, its holder).
        """
        loop = asyncio.get_running_loop()
        self._navdata, _ = await self._bind("navdata", "udp", loop.create_datagram_endpoint(
            lambda: _Navdata(self), local_addr=(self.host, self._wanted["navdata"])))
        self._closers = [self._navdata]
        at_transport, _ = await self._bind("at", "udp", loop.create_datagram_endpoint(
            lambda: _At(self), local_addr=(self.host, self._wanted["at"])))
        self._closers.append(at_transport)
        video = await self._bind("video", "tcp", asyncio.start_server(
            self._on_video_client, self.host, self._wanted["video"]))
        self._closers.append(video)
        control = await self._bind("control", "tcp", asyncio.start_server(
            self._on_control_client, self.host, self._wanted["control"]))
        self._closers.append(control)
        self.ports = {
            "navdata": self._navdata.get_extra_info("sockname")[1],
            "at": at_transport.get_extra_info("sockname")[1],
            "video": video.sockets[0].getsockname()[1],
            "control": control.sockets[0].getsockname()[1],
        }
        self._tasks = [asyncio.create_task(self._run(), name="sim-clock")]
        log.info("simulated AR.Drone 2.0 (%s, seed %d) on %s ports %s",
                 self.drone.scenario, self.drone.seed, self.host, self.ports)

    async def _bind(self, name: str, kind: str, binding):
        try:
            return await binding
        except OSError as exc:
            for closer in self._closers:  # what was bound before
                closer.close()
            self._closers = []
            raise port_in_use(exc, name, self.host, self._wanted[name], kind) from None

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        # gather, not ``await task`` under suppress(CancelledError): that would also swallow a
        # cancel of stop() itself, and a caller bounding the stop with a timeout would wait on.
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for closer in self._closers:
            closer.close()
        for client in self._video_clients:
            client.writer.close()
        for writer in self._control_writers:
            writer.close()
        if self._handlers:
            # Each handler ends on its closed socket. Left pending, the loop's shutdown would
            # cancel them, and Python 3.11's asyncio logs a CancelledError traceback for each.
            await asyncio.wait(self._handlers, timeout=1.0)
        self._render_thread.shutdown(wait=True, cancel_futures=True)
        self._encode_thread.shutdown(wait=True, cancel_futures=True)

    async def _run(self) -> None:
        """The drone's clock: tick every 5 ms of wall time, catching up after a stall.

        The loop is given back after every tick, so that an AT command (an EMERGENCY) is obeyed
        within one tick's work even while the clock catches up: a starved simulator once ran
        seconds of ticks in one go and took the emergency only after them. (Skipping the frames
        that fell due behind the wall clock, tried too, starved the station of video for seconds
        on a loaded machine: the render thread's own busy-skip is the throttle.)"""
        start = time.monotonic()
        while True:
            due = int((time.monotonic() - start) / TICK_S)
            while self.drone.ticks < due:
                datagram = self.drone.tick()
                if datagram is not None and self.navdata_loss is not None and self.navdata_loss.loses(
                        self.drone.t_s, TICK_S):
                    datagram = None
                if datagram is not None and self.navdata_client is not None and self._navdata is not None:
                    self._navdata.sendto(datagram, self.navdata_client)
                if self.drone.frame_due():
                    self._start_frame()
                await asyncio.sleep(0)
            await asyncio.sleep(max(0.0, start + (self.drone.ticks + 1) * TICK_S - time.monotonic()))

    def _start_frame(self) -> None:
        """Take the frame's pose now; render it on the render thread, then encode it on the encode
        thread (one after the other, as the frames come), so that the clock's loop goes on ticking
        and obeying AT commands meanwhile (a render on the loop held an EMERGENCY up to half a second
        on a loaded machine, where a real drone's firmware takes it at once), and a frame renders
        while the one before encodes."""
        if self._render_busy:
            self.frames_skipped += 1  # the renderer is behind: drop this frame, like a busy camera
            return
        if not self._video_clients:
            return
        self._render_busy = True
        shot = self.drone.frame_shot()
        future = asyncio.get_running_loop().run_in_executor(
            self._render_thread, self.drone.shoot, shot)
        future.add_done_callback(functools.partial(self._rendered, shot))

    def _rendered(self, shot: FrameShot, future: asyncio.Future) -> None:
        self._render_busy = False
        if future.cancelled():
            return
        if future.exception() is not None:
            log.warning("video render failed: %s", future.exception())
            return
        render = future.result()
        self.drone.frame_rendered(shot, render)
        if self._encodes_pending >= MAX_ENCODES_PENDING:
            self.frames_skipped += 1  # the encoder is behind: this frame is never encoded (the stream stays whole)
            return
        self._encodes_pending += 1
        encoded = asyncio.get_running_loop().run_in_executor(
            self._encode_thread, self._encoder.encode, shot.t_s, shot.frame_number, render.image)
        encoded.add_done_callback(self._frame_done)

    def _frame_done(self, future: asyncio.Future) -> None:
        self._encodes_pending -= 1
        if future.cancelled():
            return
        if future.exception() is not None:
            log.warning("video encode failed: %s", future.exception())
            return
        for data, keyframe in future.result():
            for client in list(self._video_clients):
                if not client.started and not keyframe:
                    continue
                client.started = True
                if client.writer.transport.get_write_buffer_size() > 1 << 20:
                    # A client that does not read: drop its frames until the next IDR.
                    client.started = False
                    continue
                client.writer.write(data)

    def reboot(self) -> None:
        """Reboot the drone (:meth:`SimDrone.reboot`): its clients' video and control connections
        close and navdata goes silent until a client wakes it."""
        self.drone.reboot()
        self.navdata_client = None
        for client in self._video_clients:
            client.writer.close()
        for writer in self._control_writers:
            writer.close()

    async def _on_video_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        client = _VideoClient(writer)
        self._handlers.add(asyncio.current_task())
        self._video_clients.append(client)
        self._encoder.request_keyframe()
        try:
            while await reader.read(4096):
                pass  # clients send nothing useful here; read to notice the close
        except OSError:
            pass
        finally:
            self._video_clients.remove(client)
            self._handlers.discard(asyncio.current_task())
            writer.close()

    async def _on_control_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._handlers.add(asyncio.current_task())
        self._control_writers.append(writer)
        writer.write(self.drone.config_file().encode())
        try:
            while await reader.read(4096):
                pass
        except OSError:
            pass
        finally:
            self._control_writers.remove(writer)
            self._handlers.discard(asyncio.current_task())
            writer.close()


# ---------------------------------------------------------------------------------------------
# Lock-step, in process


@dataclasses.dataclass(frozen=True)
class LockstepStep:
    """What one 5 ms tick delivered, decoded as the link decodes it.

    Attributes:
        t_s: simulator time at the end of the tick [s].
        imu: the tick's IMU sample (from navdata, in B FLU).
        state: the drone state from navdata (with ``truth``).
        frame: a decoded camera frame when one was due, else ``None``.
        render: the renderer's output for that frame (image before compression, depth truth).
    """

    t_s: float
    imu: ImuSample | None
    state: DroneState | None
    frame: Frame | None = None
    render: Render | None = None


class Lockstep:
    """Runs a :class:`SimDrone` as fast as the CPU allows, through the station's own protocol code.

    The drone is flown as the socket link flies it: a
    :class:`~gcs.link.ardrone.commander.ArDroneCommander` turns commands into the AT datagrams
    of each keep-alive tick (``ArDroneLinkConfig.keepalive_s``; emergency and land at once),
    including the CONFIG handshake that asks for full navdata and the simulator truth; an
    :class:`~gcs.link.ardrone.decoder.ArDroneDecoder` decodes the navdata datagrams and the
    H.264-encoded, PaVE-framed video with the simulator's clock as the receive clock. So the
    sensor stream is the one ``gcs serve`` would see for the same commands at the same ticks,
    without waiting for the wall clock and without network delay.

    Args:
        drone: a fresh simulated drone.
        video: encode and decode frames (``False`` skips the camera entirely: IMU-only runs).
        tap: sees the bytes the drone sends, as a socket link's tap does (a recorder), on the
            simulator's clock.
    """

    def __init__(self, drone: SimDrone, video: bool = True, tap: RawTap | None = None) -> None:
        self.drone = drone
        self._video = video
        self._tap = tap
        self._tapped_camera: str | None = None
        self._encoder = VideoEncoder(drone.config, drone.plant, drone.seed)
        self.decoder = ArDroneDecoder(full_navdata=True)
        self._commander = ArDroneCommander(session_configs(full_navdata=True, sim_truth=True))
        self._ticks_per_keepalive = max(1, round(drone.config.ardrone.keepalive_s / TICK_S))
        self.navdata_loss = None if drone.plant is None else NavdataLoss(drone.plant, drone.seed)
        self.video_loss = self._encoder.loss  # the plant's encoded frames never sent (None: the ideal drone)
        drone.wake()
        self._transmit(urgent=False)
        if tap is not None and video:
            tap.link_event("video_connected", drone.t_s)

    def send(self, command) -> None:
        """Hand a station command (``gcs.messages``) to the commander; urgent ones go at once."""
        if self._commander.send(command, self.decoder.flags):
            self._transmit(urgent=True)

    def _transmit(self, urgent: bool) -> None:
        for datagram in self._commander.tick(self.drone.t_s, self.decoder.flags, listening=True, urgent=urgent):
            self.drone.handle_datagram(datagram)

    def step(self) -> LockstepStep:
        """Advance one tick: the commander's datagrams when due, then the drone's 5 ms."""
        if self.drone.ticks % self._ticks_per_keepalive == 0:
            self._transmit(urgent=False)
        datagram = self.drone.tick()
        if datagram is not None and self.navdata_loss is not None and self.navdata_loss.loses(self.drone.t_s, TICK_S):
            datagram = None  # lost on the WiFi: neither the tap nor the decoder sees it
        imu = state = None
        if datagram is not None:
            if self._tap is not None:
                self._tap.navdata(datagram, self.drone.t_s)
            decoded = self.decoder.navdata(datagram, self.drone.t_s)
            if decoded is not None:
                state, imu = decoded.state, decoded.imu
        frame = render = None
        if self._video and self.drone.frame_due():
            t_s, frame_number, render = self.drone.render()
            if self._tap is not None and self._commander.camera != self._tapped_camera:
                self._tapped_camera = self._commander.camera
                self._tap.link_event(f"camera:{self._tapped_camera}", self.drone.t_s)
            for data, _ in self._encoder.encode(t_s, frame_number, render.image):
                if self._tap is not None:
                    self._tap.video(data, self.drone.t_s)
                for decoded_frame in self.decoder.video(data, self.drone.t_s, self._commander.camera):
                    frame = decoded_frame
        return LockstepStep(self.drone.t_s, imu, state, frame, render)

    def run(self, duration_s: float) -> Iterator[LockstepStep]:
        """Step for ``duration_s`` seconds of simulated time."""
        end_tick = self.drone.ticks + int(round(duration_s / TICK_S))
        while self.drone.ticks < end_tick:
            yield self.step()


# ---------------------------------------------------------------------------------------------
# gcs sim


def server_from_config(config: Config, *, scenario: str | None = None, seed: int | None = None,
                       host: str | None = None, port_base: int | None = None, plant: bool = False) -> SimServer:
    """A :class:`SimServer` on the configured (or moved) ports; ``plant``: the drone as built
    (:class:`SimDrone`), with its navdata losses."""
    sim = config.sim
    if port_base is not None:
        ports = (port_base, port_base + 1, port_base + 2, port_base + 5)
    else:
        ports = (sim.navdata_port, sim.video_port, sim.at_port, sim.control_port)
    return SimServer(SimDrone(config, scenario, seed, plant=plant), host or sim.host, *ports)


async def serve(server: SimServer, duration_s: float | None = None, ready=None) -> None:
    """Run ``server`` until cancelled or ``duration_s`` passes; ``ready(server)`` once bound."""
    await server.start()
    try:
        if ready is not None:
            ready(server)
        if duration_s is None:
            await asyncio.Event().wait()
        else:
            await asyncio.sleep(duration_s)
    finally:
        await server.stop()


def main(args) -> int:
    """``gcs sim``: serve the simulated drone until interrupted (or until the process
    ``--exit-with`` names ends: it is the parent, and stdin is its pipe)."""
    if args.exit_with is not None:
        die_with_parent(args.exit_with)
        watch_pipe(sys.stdin.buffer)
    config = gcs_config.load(args.config)
    plant_seed = getattr(args, "plant", None)
    world = {"world": "ideal"}
    if plant_seed is not None:
        if args.seed is not None and args.seed != plant_seed:
            raise SimError(f"--plant {plant_seed} is the drone's seed too: --seed {args.seed} contradicts it "
                           "(leave --seed out)")
        drawn = plant_world(config, plant_seed)
        config, world = drawn.sim_config, drawn.draws
    server = server_from_config(config, scenario=args.scenario, seed=args.seed if plant_seed is None else plant_seed,
                                host=args.host, port_base=args.port_base, plant=plant_seed is not None)
    if plant_seed is not None:
        world = {**world, "imu_unit": server.drone.imu.unit.as_dict()}

    def ready(srv: SimServer) -> None:
        # One JSON line on stdout: what a parent process (gcs.link.sim) needs to fly it.
        print(json.dumps({"scenario": srv.drone.scenario, "seed": srv.drone.seed, "host": srv.host,
                          "ports": srv.ports, "target_corners_W": srv.drone.world.target_corners_W.tolist(),
                          "world": world}),
              flush=True)
        print(f"simulated AR.Drone 2.0 ready on {srv.host}: navdata {srv.ports['navdata']}, "
              f"video {srv.ports['video']}, AT {srv.ports['at']}, control {srv.ports['control']}",
              file=sys.stderr, flush=True)
        # SIGUSR1 reboots the drone (gcs.link.faults' reboot=; or kill -USR1 by hand).
        asyncio.get_running_loop().add_signal_handler(signal.SIGUSR1, srv.reboot)

    try:
        asyncio.run(serve(server, args.duration, ready))
    except LinkError as exc:  # a port in use: said on stdout, where a parent waits for the ready line
        print(json.dumps({"error": str(exc)}), flush=True)
        if args.exit_with is not None:
            return 2  # the parent says it
        raise
    return 0
