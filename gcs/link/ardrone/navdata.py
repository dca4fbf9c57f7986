"""AR.Drone 2.0 navdata (UDP 5554): decode and encode, both directions.

A navdata packet (SDK 2.0) is a 16-byte header (magic, 32 state bits,
sequence, vision flag) followed by option blocks ``u16 tag, u16 size, payload`` (``size`` counts
the 4 header bytes) and ends with the checksum option (tag 0xFFFF, size 8, u32 sum of every
preceding byte). All fields are little-endian and packed.

Decoded options are frozen dataclasses in SI units (m, s, rad, m/s², rad/s, V) but in the
**drone's own axes**: x forward, y right, z down (FRD), Euler angles θ (pitch, > 0 nose up),
φ (roll, > 0 right side down), ψ (yaw, > 0 clockwise from above). :func:`to_drone_state` and
:func:`to_imu_sample` convert to the station's FLU body frame (``gcs.messages``).

Options this module decodes: demo, time, raw_measures, phys_measures, euler_angles, altitude and
the simulator-truth option (:data:`SIM_TRUTH_TAG`). Every other option, known or not, is kept as
an :class:`OpaqueOption` (tag + payload bytes), skipped by its size and re-encoded verbatim.

Exactness: ``encode_navdata(decode_navdata(b)) == b`` for every valid packet ``b`` (a correct
checksum, no trailing bytes), including the real capture. Scaled values are float64, and
converting back and rounding to the wire's float32 or integer recovers the same bits. Two
exceptions, neither seen from a real drone: float32 NaN payload bits may not be kept, and a time
option whose microsecond field is ≥ 10⁶ comes back normalised (carry into the seconds).

Speed: :func:`decode_navdata` checks the whole packet (framing, sizes, checksum) at once but
unpacks each option only when it is read (:class:`OptionBlocks`): a full 2120-byte packet
decodes at > 20,000 packets/s, and a consumer pays only for the options it reads.

Wrong sizes: an option this module decodes (a *typed* option) must have exactly its layout's
size, else :class:`OptionSizeError`; a typed layout is never guessed at. Options kept opaque may
have any size ≥ 4: firmware 2.4.1 sends tag 27 (``gps``) with 216 bytes where SDK 2.0 has 12
(``zimmu_3000``), and that is not an error.

Errors: :func:`decode_navdata` raises only :class:`NavdataError` subclasses (all
``ProtocolError``); a bad checksum is *not* an error: the packet decodes with
``checksum_ok=False`` so that the caller counts the failure and decides.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import ClassVar, TypeVar, overload

import numpy as np

from gcs.errors import ProtocolError
from gcs.messages import DroneState, FlightState, ImuSample, SimTruth

NAVDATA_MAGIC = 0x55667788
NAVDATA_MAGIC_ALT = 0x55667789
"""Also accepted on decode (node ``ar-drone`` accepts it); kept on re-encode."""
NAVDATA_MAGICS = frozenset({NAVDATA_MAGIC, NAVDATA_MAGIC_ALT})
CHECKSUM_TAG = 0xFFFF
HEADER_SIZE = 16
CHECKSUM_SIZE = 8

SIM_TRUTH_TAG = 0x5347
"""Option tag of the simulator's ground truth (an :class:`SimTruthOption`).

The official tags stop at 27; 0x5347 reads ``GS`` ("gcs sim") in a little-endian hex dump. Real
clients do not skip unknown tags (pyardrone raises ``KeyError``), so the simulated drone sends
this option only to a client that sent ``AT*CONFIG=n,"gcs:sim_truth","TRUE"``
(:data:`SIM_TRUTH_CONFIG_KEY`).
"""
SIM_TRUTH_CONFIG_KEY = "gcs:sim_truth"
"""CONFIG key a client sets to ``"TRUE"`` to receive the :data:`SIM_TRUTH_TAG` option."""

G_MPS2 = 9.80665  # standard gravity: the accelerometers report mg
MILLIDEG_TO_RAD = math.pi / 180_000.0
DEG_TO_RAD = math.pi / 180.0
MG_TO_MPS2 = G_MPS2 / 1000.0

OPTION_NAMES: dict[int, str] = {
    0: "demo", 1: "time", 2: "raw_measures", 3: "phys_measures", 4: "gyros_offsets",
    5: "euler_angles", 6: "references", 7: "trims", 8: "rc_references", 9: "pwm",
    10: "altitude", 11: "vision_raw", 12: "vision_of", 13: "vision", 14: "vision_perf",
    15: "trackers_send", 16: "vision_detect", 17: "watchdog", 18: "adc_data_frame",
    19: "video_stream", 20: "games", 21: "pressure_raw", 22: "magneto", 23: "wind_speed",
    24: "kalman_pressure", 25: "hdvideo_stream", 26: "wifi",
    27: "gps",  # zimmu_3000 (12 B) in SDK 2.0; gps (216 B) from firmware 2.4.1 on
    SIM_TRUTH_TAG: "sim_truth",
}


def option_name(tag: int) -> str:
    """The option's name from the SDK (``"demo"``, ...), or ``"tag_<n>"`` for an unknown tag."""
    return OPTION_NAMES.get(tag, f"tag_{tag}")


# --------------------------------------------------------------------------------------------
# Errors


class NavdataError(ProtocolError):
    """A navdata packet does not follow the protocol."""


class TruncatedNavdataError(NavdataError):
    """The packet ends inside its header, inside an option header or before the checksum option."""


class BadMagicError(NavdataError):
    """The packet does not start with the navdata magic."""


class OptionSizeError(NavdataError):
    """An option's size field is < 4, or a typed option's size differs from its layout."""


class OptionOverrunError(NavdataError):
    """An option's size field reaches past the end of the packet."""


class TrailingDataError(NavdataError):
    """Bytes follow the checksum option, which must be the last."""


# --------------------------------------------------------------------------------------------
# State bits


class DroneFlags(enum.IntFlag):
    """The 32 bits of the navdata state word."""

    FLYING = 1 << 0
    VIDEO_ON = 1 << 1
    VISION_ON = 1 << 2
    ANGULAR_SPEED_CONTROL = 1 << 3  # 0: euler angles control
    ALTITUDE_CONTROL = 1 << 4
    START_BUTTON = 1 << 5
    COMMAND_ACK = 1 << 6  # a CONFIG was received; cleared by AT*CTRL=n,5,0
    CAMERA_READY = 1 << 7
    TRAVELLING = 1 << 8
    USB_READY = 1 << 9
    NAVDATA_DEMO = 1 << 10  # 1: demo option only; 0: all options
    BOOTSTRAP = 1 << 11  # no options until navdata_demo is configured
    MOTORS_PROBLEM = 1 << 12
    COM_LOST = 1 << 13
    SOFTWARE_FAULT = 1 << 14
    BATTERY_LOW = 1 << 15
    USER_EMERGENCY = 1 << 16
    TIMER_ELAPSED = 1 << 17
    MAGNETO_NEEDS_CALIB = 1 << 18
    ANGLES_OUT_OF_RANGE = 1 << 19
    TOO_MUCH_WIND = 1 << 20
    ULTRASOUND_DEAF = 1 << 21
    CUTOUT = 1 << 22
    PIC_VERSION_OK = 1 << 23
    AT_CODEC_THREAD = 1 << 24
    NAVDATA_THREAD = 1 << 25
    VIDEO_THREAD = 1 << 26
    ACQUISITION_THREAD = 1 << 27
    CTRL_WATCHDOG = 1 << 28  # control loop late (> 5 ms)
    ADC_WATCHDOG = 1 << 29
    COM_WATCHDOG = 1 << 30  # no command for > 50 ms; any command clears it
    EMERGENCY = 1 << 31


_FLAG_NAMES: tuple[tuple[str, int], ...] = tuple(
    (flag.name.lower(), flag.value) for flag in DroneFlags  # type: ignore[union-attr]
)


def state_dict(flags: int) -> dict[str, bool]:
    """Every state bit by its snake_case name (``"flying"``, ..., ``"emergency"``), bit order."""
    return {name: bool(flags & bit) for name, bit in _FLAG_NAMES}


class CtrlState(enum.IntEnum):
    """Major control state of the demo option's ``ctrl_state`` (``major << 16 | minor``)."""

    DEFAULT = 0
    INIT = 1
    LANDED = 2
    FLYING = 3
    HOVERING = 4
    TEST = 5
    TAKING_OFF = 6
    GOTO_FIX = 7
    LANDING = 8
    LOOPING = 9


_FLIGHT_STATES = {
    CtrlState.INIT: FlightState.INIT,
    CtrlState.LANDED: FlightState.LANDED,
    CtrlState.FLYING: FlightState.FLYING,
    CtrlState.HOVERING: FlightState.HOVERING,
    CtrlState.TAKING_OFF: FlightState.TAKING_OFF,
    CtrlState.GOTO_FIX: FlightState.FLYING,
    CtrlState.LANDING: FlightState.LANDING,
    CtrlState.LOOPING: FlightState.FLYING,
}


# --------------------------------------------------------------------------------------------
# Options

_OPTION_HEADER = struct.Struct("<HH")
_U32 = struct.Struct("<I")
_NAVDATA_HEADER = struct.Struct("<IIII")
_CHECKSUM = struct.Struct("<HHI")


def _mm(value_m: float) -> int:
    return round(value_m * 1000.0)


@dataclass(frozen=True, slots=True)
class DemoOption:
    """Tag 0, 148 B: the controller's summary, sent in demo and full mode.

    Attributes:
        ctrl_state: raw ``major << 16 | minor`` (see :attr:`ctrl_major`, :attr:`ctrl_name`).
        battery_percent: remaining battery [%] (the SDK header says mV; it is %).
        pitch_rad: θ, > 0 nose up [rad] (wire: float32 millidegrees).
        roll_rad: φ, > 0 right side down [rad].
        yaw_rad: ψ, > 0 clockwise from above [rad].
        altitude_m: height [m] (wire: int32 mm; the SDK header says cm, the drone sends mm).
        velocity_mps: (3,) estimated velocity in the drone's axes (FRD) [m/s] (wire: mm/s).
        num_frames: streamed frame index.
        legacy: the 104 deprecated detection/camera bytes at offset 44, kept verbatim
            (not all zeros on a real drone: ``drone_camera_trans`` z carries −altitude).
    """

    TAG: ClassVar[int] = 0
    SIZE: ClassVar[int] = 148
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IIfffifffI104s")

    ctrl_state: int
    battery_percent: int
    pitch_rad: float
    roll_rad: float
    yaw_rad: float
    altitude_m: float
    velocity_mps: tuple[float, float, float]
    num_frames: int = 0
    legacy: bytes = bytes(104)

    @property
    def ctrl_major(self) -> int:
        """Major control state (:class:`CtrlState` value when known)."""
        return self.ctrl_state >> 16

    @property
    def ctrl_minor(self) -> int:
        """Minor control state; 0 = ok."""
        return self.ctrl_state & 0xFFFF

    @property
    def ctrl_name(self) -> str:
        """``"landed"``, ``"hovering"``, ... or ``"major_<n>"`` for an unknown major state."""
        try:
            return CtrlState(self.ctrl_major).name.lower()
        except ValueError:
            return f"major_{self.ctrl_major}"

    @classmethod
    def _decode(cls, data: bytes, offset: int) -> DemoOption:
        ctrl, battery, theta, phi, psi, alt, vx, vy, vz, frames, legacy = cls._STRUCT.unpack_from(
            data, offset + 4
        )
        return cls(
            ctrl, battery, theta * MILLIDEG_TO_RAD, phi * MILLIDEG_TO_RAD, psi * MILLIDEG_TO_RAD,
            alt / 1000.0, (vx / 1000.0, vy / 1000.0, vz / 1000.0), frames, legacy,
        )

    def _payload(self) -> bytes:
        if len(self.legacy) != 104:
            raise ProtocolError(f"demo option: legacy must be 104 bytes, got {len(self.legacy)}")
        vx, vy, vz = self.velocity_mps
        return self._STRUCT.pack(
            self.ctrl_state, self.battery_percent, self.pitch_rad / MILLIDEG_TO_RAD,
            self.roll_rad / MILLIDEG_TO_RAD, self.yaw_rad / MILLIDEG_TO_RAD, _mm(self.altitude_m),
            vx * 1000.0, vy * 1000.0, vz * 1000.0, self.num_frames, self.legacy,
        )


@dataclass(frozen=True, slots=True)
class TimeOption:
    """Tag 1, 8 B: the drone's clock.

    Attributes:
        t_s: seconds since boot [s] (wire: u32, bits 31–21 seconds, bits 20–0 microseconds).
    """

    TAG: ClassVar[int] = 1
    SIZE: ClassVar[int] = 8
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<I")

    t_s: float

    @classmethod
    def _decode(cls, data: bytes, offset: int) -> TimeOption:
        (raw,) = cls._STRUCT.unpack_from(data, offset + 4)
        return cls((raw >> 21) + (raw & 0x1FFFFF) * 1e-6)

    def _payload(self) -> bytes:
        seconds = math.floor(self.t_s)
        micros = round((self.t_s - seconds) * 1e6)
        if micros >= 1_000_000:
            seconds, micros = seconds + 1, micros - 1_000_000
        if not 0 <= seconds < 2048:
            raise ProtocolError(f"time option: t_s={self.t_s} outside [0, 2048) s (11-bit seconds)")
        return self._STRUCT.pack(seconds << 21 | micros)


@dataclass(frozen=True, slots=True)
class RawMeasuresOption:
    """Tag 2, 52 B: raw sensor readings, drone axes (FRD), in sensor LSB unless noted.

    Attributes:
        accs_lsb: (3,) accelerometers [LSB, ≈2048 at 0 g].
        gyros_lsb: (3,) gyros [LSB].
        gyros_110_lsb: (2,) x/y gyros, 110 °/s range [LSB].
        vbat_v: battery voltage [V] (wire: u32 mV).
        us_debut_echo, us_fin_echo, us_association_echo, us_distance_echo, us_courbe_temps,
            us_courbe_valeur, us_courbe_ref, flag_echo_ini, nb_echo, sum_echo: ultrasound
            echo processing, as the firmware names them.
        alt_temp_m: raw ultrasound altitude [m] (wire: i32 mm).
        gradient: ultrasound gradient [LSB].
    """

    TAG: ClassVar[int] = 2
    SIZE: ClassVar[int] = 52
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<3H3h2hI8HHIih")

    accs_lsb: tuple[int, int, int]
    gyros_lsb: tuple[int, int, int]
    gyros_110_lsb: tuple[int, int]
    vbat_v: float
    us_debut_echo: int = 0
    us_fin_echo: int = 0
    us_association_echo: int = 0
    us_distance_echo: int = 0
    us_courbe_temps: int = 0
    us_courbe_valeur: int = 0
    us_courbe_ref: int = 0
    flag_echo_ini: int = 0
    nb_echo: int = 0
    sum_echo: int = 0
    alt_temp_m: float = 0.0
    gradient: int = 0

    @classmethod
    def _decode(cls, data: bytes, offset: int) -> RawMeasuresOption:
        v = cls._STRUCT.unpack_from(data, offset + 4)
        return cls(v[0:3], v[3:6], v[6:8], v[8] / 1000.0, *v[9:19], v[19] / 1000.0, v[20])

    def _payload(self) -> bytes:
        return self._STRUCT.pack(
            *self.accs_lsb, *self.gyros_lsb, *self.gyros_110_lsb, _mm(self.vbat_v),
            self.us_debut_echo, self.us_fin_echo, self.us_association_echo,
            self.us_distance_echo, self.us_courbe_temps, self.us_courbe_valeur,
            self.us_courbe_ref, self.flag_echo_ini, self.nb_echo, self.sum_echo,
            _mm(self.alt_temp_m), self.gradient,
        )


@dataclass(frozen=True, slots=True)
class PhysMeasuresOption:
    """Tag 3, 46 B: calibrated IMU, drone axes (FRD); the source of :func:`to_imu_sample`.

    Attributes:
        accs_temp: accelerometer temperature (float, looks like °C).
        gyro_temp: gyro temperature [LSB].
        accs_mps2: (3,) specific force [m/s²] (wire: mg; at rest z ≈ −9.81 in FRD).
        gyros_rad_s: (3,) angular rate [rad/s] (wire: °/s).
        alim3v3, vref_epson, vref_idg: supply and reference voltages [LSB].
    """

    TAG: ClassVar[int] = 3
    SIZE: ClassVar[int] = 46
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<fH3f3f3I")

    accs_temp: float
    gyro_temp: int
    accs_mps2: tuple[float, float, float]
    gyros_rad_s: tuple[float, float, float]
    alim3v3: int = 0
    vref_epson: int = 0
    vref_idg: int = 0

    @classmethod
    def _decode(cls, data: bytes, offset: int) -> PhysMeasuresOption:
        temp, gyro_temp, ax, ay, az, gx, gy, gz, alim, epson, idg = cls._STRUCT.unpack_from(
            data, offset + 4
        )
        return cls(
            temp, gyro_temp, (ax * MG_TO_MPS2, ay * MG_TO_MPS2, az * MG_TO_MPS2),
            (gx * DEG_TO_RAD, gy * DEG_TO_RAD, gz * DEG_TO_RAD), alim, epson, idg,
        )

    def _payload(self) -> bytes:
        return self._STRUCT.pack(
            self.accs_temp, self.gyro_temp, *(a / MG_TO_MPS2 for a in self.accs_mps2),
            *(g / DEG_TO_RAD for g in self.gyros_rad_s), self.alim3v3, self.vref_epson,
            self.vref_idg,
        )


@dataclass(frozen=True, slots=True)
class EulerAnglesOption:
    """Tag 5, 12 B: attitude from the accelerometers alone, drone convention.

    Attributes:
        theta_a_rad: pitch, > 0 nose up [rad] (wire: float32, millidegrees by every check).
        phi_a_rad: roll, > 0 right side down [rad].
    """

    TAG: ClassVar[int] = 5
    SIZE: ClassVar[int] = 12
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<ff")

    theta_a_rad: float
    phi_a_rad: float

    @classmethod
    def _decode(cls, data: bytes, offset: int) -> EulerAnglesOption:
        theta, phi = cls._STRUCT.unpack_from(data, offset + 4)
        return cls(theta * MILLIDEG_TO_RAD, phi * MILLIDEG_TO_RAD)

    def _payload(self) -> bytes:
        return self._STRUCT.pack(self.theta_a_rad / MILLIDEG_TO_RAD, self.phi_a_rad / MILLIDEG_TO_RAD)


@dataclass(frozen=True, slots=True)
class AltitudeOption:
    """Tag 10, 56 B: the altitude estimator, z up.

    Attributes:
        vision_m: fused altitude [m] (wire: i32 mm).
        vz_mps: vertical speed [m/s] (wire: f32 mm/s).
        ref_m: altitude reference [m] (wire: i32 mm).
        raw_m: raw ultrasound altitude [m] (wire: i32 mm).
        obs_acc_z, obs_alt, obs_x, obs_state, est_vb, est_state: observer internals, unscaled
            (the firmware does not document their units).
    """

    TAG: ClassVar[int] = 10
    SIZE: ClassVar[int] = 56
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<ifiiff3fI2fI")

    vision_m: float
    vz_mps: float
    ref_m: float
    raw_m: float
    obs_acc_z: float = 0.0
    obs_alt: float = 0.0
    obs_x: tuple[float, float, float] = (0.0, 0.0, 0.0)
    obs_state: int = 0
    est_vb: tuple[float, float] = (0.0, 0.0)
    est_state: int = 0

    @classmethod
    def _decode(cls, data: bytes, offset: int) -> AltitudeOption:
        v = cls._STRUCT.unpack_from(data, offset + 4)
        return cls(
            v[0] / 1000.0, v[1] / 1000.0, v[2] / 1000.0, v[3] / 1000.0, v[4], v[5], v[6:9], v[9],
            v[10:12], v[12],
        )

    def _payload(self) -> bytes:
        return self._STRUCT.pack(
            _mm(self.vision_m), self.vz_mps * 1000.0, _mm(self.ref_m), _mm(self.raw_m),
            self.obs_acc_z, self.obs_alt, *self.obs_x, self.obs_state, *self.est_vb,
            self.est_state,
        )


@dataclass(frozen=True, slots=True)
class SimTruthOption:
    """Tag :data:`SIM_TRUTH_TAG`, 104 B: the simulator's ground truth (gcs's own option).

    Layout after the option header, little-endian float64 unless noted: t_s, p_B_in_W_m (3),
    q_WB (4, wxyz), v_B_in_W_mps (3), laser_range_m (NaN when nothing in range), u32 collided.
    Values are already in the station's world frame W (FLU at take-off): no axis conversion.
    Sent only to clients that opted in with :data:`SIM_TRUTH_CONFIG_KEY`.
    """

    TAG: ClassVar[int] = SIM_TRUTH_TAG
    SIZE: ClassVar[int] = 104
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<d3d4d3ddI")

    t_s: float
    p_B_in_W_m: tuple[float, float, float]
    q_WB: tuple[float, float, float, float]
    v_B_in_W_mps: tuple[float, float, float]
    laser_range_m: float
    collided: bool

    @classmethod
    def from_message(cls, truth: SimTruth) -> SimTruthOption:
        """The option carrying ``truth``."""
        return cls(
            float(truth.t_s), tuple(map(float, truth.p_B_in_W_m)), tuple(map(float, truth.q_WB)),
            tuple(map(float, truth.v_B_in_W_mps)), float(truth.laser_range_m), bool(truth.collided),
        )  # type: ignore[arg-type]

    def to_message(self) -> SimTruth:
        """The :class:`~gcs.messages.SimTruth` message (numpy arrays)."""
        return SimTruth(
            self.t_s, np.array(self.p_B_in_W_m), np.array(self.q_WB), np.array(self.v_B_in_W_mps),
            self.laser_range_m, self.collided,
        )

    @classmethod
    def _decode(cls, data: bytes, offset: int) -> SimTruthOption:
        v = cls._STRUCT.unpack_from(data, offset + 4)
        return cls(v[0], v[1:4], v[4:8], v[8:11], v[11], bool(v[12]))

    def _payload(self) -> bytes:
        return self._STRUCT.pack(
            self.t_s, *self.p_B_in_W_m, *self.q_WB, *self.v_B_in_W_mps, self.laser_range_m,
            int(self.collided),
        )


@dataclass(frozen=True, slots=True)
class OpaqueOption:
    """Any option this module does not decode, kept as its payload bytes.

    Attributes:
        tag: the option tag (0..0xFFFE).
        payload: the bytes after the 4-byte option header.
    """

    tag: int
    payload: bytes

    @property
    def name(self) -> str:
        return option_name(self.tag)


TypedOption = (
    DemoOption | TimeOption | RawMeasuresOption | PhysMeasuresOption | EulerAnglesOption
    | AltitudeOption | SimTruthOption
)
NavdataOption = TypedOption | OpaqueOption
_TYPED: dict[int, type] = {
    cls.TAG: cls
    for cls in (
        DemoOption, TimeOption, RawMeasuresOption, PhysMeasuresOption, EulerAnglesOption,
        AltitudeOption, SimTruthOption,
    )
}
_TYPED_SIZES: dict[int, int] = {tag: cls.SIZE for tag, cls in _TYPED.items()}
_T = TypeVar("_T")


def encode_option(option: NavdataOption) -> bytes:
    """One option block: tag, size, payload.

    Raises:
        ProtocolError: a value does not fit its wire field, or an opaque option has the
            checksum tag or more than 65531 payload bytes.
    """
    if isinstance(option, OpaqueOption):
        if not 0 <= option.tag < CHECKSUM_TAG or len(option.payload) > 0xFFFF - 4:
            raise ProtocolError(
                f"opaque option: tag {option.tag:#x} must be < 0xffff and the payload "
                f"≤ 65531 bytes, got {len(option.payload)}"
            )
        return _OPTION_HEADER.pack(option.tag, 4 + len(option.payload)) + option.payload
    try:
        return _OPTION_HEADER.pack(option.TAG, option.SIZE) + option._payload()
    except (struct.error, OverflowError, ValueError, TypeError) as exc:
        raise ProtocolError(f"{option_name(option.TAG)} option: cannot encode {option}: {exc}") from exc


# --------------------------------------------------------------------------------------------
# Packets


def _decode_option(data: bytes, tag: int, offset: int, size: int) -> NavdataOption:
    kind = _TYPED.get(tag)
    if kind is None:
        return OpaqueOption(tag, data[offset + 4 : offset + size])
    return kind._decode(data, offset)


def _tag(option: NavdataOption) -> int:
    return option.tag if isinstance(option, OpaqueOption) else option.TAG


class OptionBlocks(Sequence[NavdataOption]):
    """The options of a received packet, each decoded when it is read.

    Building the ~29 option objects of a full packet costs more than framing and checking it, and
    a consumer reads only a few of them (demo, time, phys_measures), so
    :func:`decode_navdata` checks every block eagerly (sizes, typed layouts) and leaves the
    unpacking to the first read of each item. Reading cannot fail. Nothing is cached: each read
    unpacks again (a few µs). Compares equal to a tuple of the same options.
    """

    __slots__ = ("_data", "_spans")

    def __init__(self, data: bytes, spans: tuple[tuple[int, int, int], ...]) -> None:
        self._data = data
        self._spans = spans  # (tag, offset, size) per block, checked by _walk

    def __len__(self) -> int:
        return len(self._spans)

    @overload
    def __getitem__(self, index: int) -> NavdataOption: ...
    @overload
    def __getitem__(self, index: slice) -> tuple[NavdataOption, ...]: ...
    def __getitem__(self, index):
        if isinstance(index, slice):
            return tuple(_decode_option(self._data, *span) for span in self._spans[index])
        return _decode_option(self._data, *self._spans[index])

    def __iter__(self) -> Iterator[NavdataOption]:
        for span in self._spans:
            yield _decode_option(self._data, *span)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, (tuple, OptionBlocks)):
            return tuple(self) == tuple(other)
        return NotImplemented

    def __hash__(self) -> int:
        return hash(tuple(self))

    def __repr__(self) -> str:
        return f"OptionBlocks({[option_name(tag) for tag in self.tags]})"

    @property
    def tags(self) -> tuple[int, ...]:
        """Tags in packet order, without decoding anything."""
        return tuple(span[0] for span in self._spans)

    def first(self, kind: type[_T]) -> _T | None:
        """The first typed option of class ``kind``, or ``None``."""
        tag = kind.TAG  # type: ignore[attr-defined]
        for span in self._spans:
            if span[0] == tag:
                return kind._decode(self._data, span[1])  # type: ignore[attr-defined]
        return None


@dataclass(frozen=True, slots=True)
class Navdata:
    """One navdata packet.

    Build one with a tuple of options to encode it; :func:`decode_navdata` returns one whose
    ``options`` are :class:`OptionBlocks` (decoded on read). Equality ignores the checksum fields.

    Attributes:
        state: the 32 state bits (:class:`DroneFlags`, :func:`state_dict`).
        sequence: packet counter, +1 per packet.
        vision_flag: the header's vision flag.
        options: the option blocks in packet order, without the checksum option.
        magic: 0x55667788 (or the tolerated 0x55667789), kept for exact re-encoding.
        checksum: the checksum the packet carried (``None`` for a packet built to be encoded;
            the encoder always computes it).
        checksum_ok: the carried checksum matches the bytes.
    """

    state: int
    sequence: int
    vision_flag: int = 0
    options: Sequence[NavdataOption] = ()
    magic: int = NAVDATA_MAGIC
    checksum: int | None = field(default=None, compare=False)
    checksum_ok: bool = field(default=True, compare=False)

    @property
    def flags(self) -> DroneFlags:
        return DroneFlags(self.state)

    def option(self, kind: type[_T]) -> _T | None:
        """The first option of class ``kind`` (e.g. :class:`DemoOption`), or ``None``."""
        if isinstance(self.options, OptionBlocks):
            return self.options.first(kind)
        for option in self.options:
            if type(option) is kind:
                return option  # type: ignore[return-value]
        return None

    @property
    def demo(self) -> DemoOption | None:
        return self.option(DemoOption)

    @property
    def time(self) -> TimeOption | None:
        return self.option(TimeOption)

    @property
    def raw_measures(self) -> RawMeasuresOption | None:
        return self.option(RawMeasuresOption)

    @property
    def phys_measures(self) -> PhysMeasuresOption | None:
        return self.option(PhysMeasuresOption)

    @property
    def euler_angles(self) -> EulerAnglesOption | None:
        return self.option(EulerAnglesOption)

    @property
    def altitude(self) -> AltitudeOption | None:
        return self.option(AltitudeOption)

    @property
    def sim_truth(self) -> SimTruthOption | None:
        return self.option(SimTruthOption)

    @property
    def option_names(self) -> list[str]:
        """Names of the options in packet order (``"tag_<n>"`` for unknown ones)."""
        if isinstance(self.options, OptionBlocks):
            return [option_name(tag) for tag in self.options.tags]
        return [option_name(_tag(option)) for option in self.options]


def _byte_sum(data: bytes, end: int) -> int:
    """Sum of ``data[:end]`` as unsigned bytes, mod 2³² (numpy: ~3× faster than ``sum``)."""
    return int(np.frombuffer(data, np.uint8, end).sum(dtype=np.uint64)) & 0xFFFFFFFF


def _walk(data: bytes, start: int) -> tuple[tuple[tuple[int, int, int], ...], int]:
    """Check the packet at ``start`` block by block, by the sizes, up to the checksum option.

    Returns:
        ``(spans, end)``: ``(tag, offset, size)`` of every option before the checksum option,
        and the offset just past the checksum option.

    Raises:
        NavdataError: the packet cannot be framed, or a typed option has the wrong size.
    """
    length = len(data)
    if length - start < HEADER_SIZE:
        raise TruncatedNavdataError(f"navdata: {length - start} bytes, a header needs {HEADER_SIZE}")
    (magic,) = _U32.unpack_from(data, start)
    if magic not in NAVDATA_MAGICS:
        raise BadMagicError(f"navdata: magic {magic:#010x}, expected {NAVDATA_MAGIC:#010x}")
    spans = []
    offset = start + HEADER_SIZE
    unpack_header = _OPTION_HEADER.unpack_from
    typed_size = _TYPED_SIZES.get
    while True:
        if length - offset < 4:
            raise TruncatedNavdataError(
                f"navdata: ends at byte {length - start} without a checksum option"
            )
        tag, size = unpack_header(data, offset)
        if size < 4:
            raise OptionSizeError(
                f"navdata: option {option_name(tag)} at byte {offset - start} has size {size} < 4"
            )
        if offset + size > length:
            raise OptionOverrunError(
                f"navdata: option {option_name(tag)} at byte {offset - start} has size {size}, "
                f"only {length - offset} bytes left"
            )
        if tag == CHECKSUM_TAG:
            if size != CHECKSUM_SIZE:
                raise OptionSizeError(f"navdata: checksum option has size {size}, expected 8")
            return tuple(spans), offset + CHECKSUM_SIZE
        expected = typed_size(tag)
        if expected is not None and size != expected:
            raise OptionSizeError(
                f"navdata: option {option_name(tag)} has size {size}, its layout has {expected}"
            )
        spans.append((tag, offset, size))
        offset += size


def decode_navdata(data: bytes) -> Navdata:
    """Decode one navdata datagram.

    The header, the framing of every option and the checksum are checked here; the options
    themselves are unpacked when read (:class:`OptionBlocks`).

    Args:
        data: the whole datagram, header to checksum option.

    Returns:
        The packet; ``checksum_ok`` is ``False`` when the checksum does not match (not an error).

    Raises:
        NavdataError: truncated, wrong magic, an option size < 4, past the end or (for a typed
            option) not its layout's size, or bytes after the checksum option.
    """
    data = bytes(data)
    spans, end = _walk(data, 0)
    if end != len(data):
        raise TrailingDataError(f"navdata: {len(data) - end} bytes after the checksum option")
    magic, state, sequence, vision_flag = _NAVDATA_HEADER.unpack_from(data, 0)
    (checksum,) = _U32.unpack_from(data, end - 4)
    return Navdata(
        state, sequence, vision_flag, OptionBlocks(data, spans), magic, checksum,
        checksum == _byte_sum(data, end - CHECKSUM_SIZE),
    )


def encode_navdata(navdata: Navdata) -> bytes:
    """Encode a packet: header, options in order, and a freshly computed checksum option.

    Raises:
        ProtocolError: a header or option value does not fit its wire field.
    """
    try:
        header = _NAVDATA_HEADER.pack(
            navdata.magic, navdata.state, navdata.sequence, navdata.vision_flag
        )
    except struct.error as exc:
        raise ProtocolError(f"navdata header: cannot encode {navdata}: {exc}") from exc
    body = header + b"".join(encode_option(option) for option in navdata.options)
    return body + _CHECKSUM.pack(CHECKSUM_TAG, CHECKSUM_SIZE, _byte_sum(body, len(body)))


@dataclass(frozen=True, slots=True)
class NavdataChunk:
    """A piece of a file of navdata packets stored back to back (:func:`split_navdata`).

    Attributes:
        offset: where the piece starts in the file [bytes].
        data: a framed packet, or the bytes skipped as corrupt.
        error: why the bytes were skipped; ``None`` for a framed packet.
    """

    offset: int
    data: bytes
    error: NavdataError | None = None


def split_navdata(stream: bytes) -> Iterator[NavdataChunk]:
    """Split packets stored back to back by walking their option sizes to the checksum option.

    A piece that fails the checks of :func:`decode_navdata` other than the checksum (no magic, a
    size < 4, a size past the end, a typed option of the wrong size) is yielded as one chunk with
    its error, and framing resumes at the next magic after its start. Framed packets are yielded
    as bytes for :func:`decode_navdata`, which also verifies the checksum.
    """
    stream = bytes(stream)
    magics = [struct.pack("<I", magic) for magic in NAVDATA_MAGICS]
    offset = 0
    while offset < len(stream):
        try:
            _, end = _walk(stream, offset)
        except NavdataError as exc:
            found = [i for i in (stream.find(m, offset + 1) for m in magics) if i >= 0]
            resume = min(found, default=len(stream))
            yield NavdataChunk(offset, stream[offset:resume], exc)
            offset = resume
        else:
            yield NavdataChunk(offset, stream[offset:end])
            offset = end


# --------------------------------------------------------------------------------------------
# To the station's messages (FLU body frame)


def flight_state(navdata: Navdata) -> FlightState:
    """The controller's state: the emergency bit wins, else the demo option's major state.

    Major states without an equivalent (default, test) and packets without a demo option give
    ``UNKNOWN``; go-to-fix and looping count as ``FLYING``.
    """
    return _flight_state(navdata.state, navdata.demo)


_EMERGENCY_BIT = DroneFlags.EMERGENCY.value  # a plain int: IntFlag arithmetic costs µs


def _flight_state(state: int, demo: DemoOption | None) -> FlightState:
    if state & _EMERGENCY_BIT:
        return FlightState.EMERGENCY
    if demo is None:
        return FlightState.UNKNOWN
    return _FLIGHT_STATES.get(demo.ctrl_major, FlightState.UNKNOWN)  # type: ignore[call-overload]


def _frd_to_flu(v: tuple[float, float, float]) -> np.ndarray:
    """A vector in the drone's axes (x fwd, y right, z down) in FLU: ``(x, −y, −z)``."""
    return np.array((v[0], -v[1], -v[2]))


def to_drone_state(navdata: Navdata, t_s: float) -> DroneState:
    """The packet as a :class:`~gcs.messages.DroneState` in the station's FLU conventions.

    The drone's Euler angles are aerospace FRD ones (θ > 0 nose up, φ > 0 right side down,
    ψ > 0 clockwise from above): the real capture's accelerometer reads +x and −y specific force
    with θ, φ > 0, which only a nose-up, right-down attitude gives. FLU (``gcs.messages``: roll > 0
    right side down, pitch > 0 nose down, yaw > 0 counter-clockwise) flips y and z, so
    ``roll = φ``, ``pitch = −θ``, ``yaw = −ψ`` and velocities become ``(vx, −vy, −vz)``.

    Args:
        navdata: a decoded packet.
        t_s: the message time [s] (the time option's when present; the caller decides).

    Returns:
        The state; without a demo option (bootstrap packets) battery, angles, altitude and
        velocity are NaN, and the flags are still there.
    """
    demo = navdata.demo
    truth = navdata.sim_truth
    nan = math.nan
    if demo is None:
        battery, roll, pitch, yaw, altitude = nan, nan, nan, nan, nan
        velocity = np.full(3, nan)
    else:
        battery, roll, pitch, yaw = demo.battery_percent, demo.roll_rad, -demo.pitch_rad, -demo.yaw_rad
        altitude, velocity = demo.altitude_m, _frd_to_flu(demo.velocity_mps)
    return DroneState(
        t_s=t_s, flight_state=_flight_state(navdata.state, demo), battery_percent=float(battery),
        roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, altitude_m=altitude, velocity_mps=velocity,
        flags=navdata.state, truth=None if truth is None else truth.to_message(),
    )


def to_imu_sample(navdata: Navdata, t_s: float) -> ImuSample | None:
    """The phys_measures option as an FLU :class:`~gcs.messages.ImuSample`, or ``None``.

    The drone's axes are FRD, so both vectors become ``(x, −y, −z)``: at rest the drone reads
    z ≈ −1000 mg, which becomes the +9.81 m/s² specific force that ``ImuSample`` expects. The
    sign of a rate follows the same rule (a rotation about −y is a rotation about +y negated).
    """
    phys = navdata.phys_measures
    if phys is None:
        return None
    return ImuSample(t_s, _frd_to_flu(phys.accs_mps2), _frd_to_flu(phys.gyros_rad_s))
