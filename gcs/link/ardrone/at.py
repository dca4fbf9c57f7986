"""AR.Drone 2.0 AT commands (UDP 5556): encode and decode, both directions.

A command is ``AT*NAME=<seq>[,arg…]`` and a terminator (CR; LF is accepted too). Arguments
are decimal integers, ``"quoted"`` strings, or floats sent as the signed decimal of their IEEE-754
float32 bit pattern (−0.8 → ``-1085485875``). Several commands share one datagram, none spans two,
and a datagram over 1024 bytes is rejected whole.

This module encodes with CR (what the SDK and the libraries send) and decodes CR, LF or CRLF. A
zero-argument command (FTRIM, COMWDG) is accepted with a trailing comma (``AT*FTRIM=5,``, the
guide's spelling) and encoded without it (the libraries' spelling).

Commands are frozen dataclasses without their sequence number; :class:`NumberedCommand` pairs one
with its number, and :class:`AtSequencer` hands the numbers out (first 1, then +1).
:func:`to_at` maps the station's commands (``gcs.messages``, FLU signs) to AT commands.

Decoding a datagram never raises: :func:`decode_datagram` returns the good commands and one
``ProtocolError`` per bad one, so that a receiver counts the bad ones and still acts on the rest.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Iterable
from dataclasses import dataclass, fields
from typing import ClassVar

from gcs import messages
from gcs.errors import ProtocolError

MAX_DATAGRAM_BYTES = 1024

# REF input bits: 18, 20, 22, 24 and 28 are always set; bit 9 take off (0 = land); bit 8 toggles
# emergency (cut the motors, or leave the emergency state).
REF_BASE = 0x11540000
REF_TAKEOFF_BIT = 1 << 9
REF_EMERGENCY_BIT = 1 << 8
REF_LAND = REF_BASE  # 290717696
REF_TAKEOFF = REF_BASE | REF_TAKEOFF_BIT  # 290718208
REF_EMERGENCY = REF_BASE | REF_EMERGENCY_BIT  # 290717952

# PCMD flag bits.
PCMD_PROGRESSIVE = 1 << 0  # 0: hover, the other arguments are ignored
PCMD_COMBINED_YAW = 1 << 1
PCMD_ABSOLUTE_CONTROL = 1 << 2

# CTRL modes.
CTRL_GET_CONFIG = 4  # send the configuration file on TCP 5559
CTRL_ACK = 5  # acknowledge a CONFIG: clears state bit 6
CTRL_GET_CUSTOM_IDS = 6

_INT_MIN, _INT_LIMIT = -(1 << 31), 1 << 32  # ints: signed or unsigned 32-bit
_F32 = struct.Struct("<f")
_I32 = struct.Struct("<i")


class AtError(ProtocolError):
    """An AT command or datagram does not follow the protocol."""


class AtSyntaxError(AtError):
    """A command is not ``AT*NAME=<seq>[,arg…]`` followed by CR, LF or CRLF."""


class UnknownAtCommandError(AtError):
    """A well-formed command with a name this codec does not know (ZAP, LED, ANIM, ...)."""


class AtArgumentError(AtError):
    """Wrong number, kind or range of arguments (or a value that cannot be encoded)."""


class DatagramTooLongError(AtError):
    """A datagram over 1024 bytes; the drone rejects it whole."""


# --------------------------------------------------------------------------------------------
# Commands. ``_ARGS`` is the kind of each field on the wire: i int, f float, s string.


@dataclass(frozen=True, slots=True)
class Ref:
    """``AT*REF``: take off, land, emergency (:data:`REF_TAKEOFF`, :data:`REF_LAND`, ...)."""

    NAME: ClassVar[str] = "REF"
    _ARGS: ClassVar[str] = "i"
    input: int = REF_LAND

    @property
    def takeoff(self) -> bool:
        """Bit 9: take off (``False``: land)."""
        return bool(self.input & REF_TAKEOFF_BIT)

    @property
    def emergency(self) -> bool:
        """Bit 8: the emergency toggle."""
        return bool(self.input & REF_EMERGENCY_BIT)


@dataclass(frozen=True, slots=True)
class Pcmd:
    """``AT*PCMD``: progressive move, the drone's signs (fractions in [−1, 1]).

    Attributes:
        flag: :data:`PCMD_PROGRESSIVE` etc.; 0 hovers.
        roll: < 0 tilts left. pitch: < 0 tilts nose down (forward). gaz: > 0 climbs.
        yaw: > 0 turns clockwise seen from above.
    """

    NAME: ClassVar[str] = "PCMD"
    _ARGS: ClassVar[str] = "iffff"
    flag: int = 0
    roll: float = 0.0
    pitch: float = 0.0
    gaz: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True, slots=True)
class PcmdMag:
    """``AT*PCMD_MAG``: :class:`Pcmd` plus magnetometer heading ``psi`` (0 = north) and accuracy."""

    NAME: ClassVar[str] = "PCMD_MAG"
    _ARGS: ClassVar[str] = "iffffff"
    flag: int = 0
    roll: float = 0.0
    pitch: float = 0.0
    gaz: float = 0.0
    yaw: float = 0.0
    psi: float = 0.0
    psi_accuracy: float = 0.0


@dataclass(frozen=True, slots=True)
class Ftrim:
    """``AT*FTRIM``: flat trim, on the ground."""

    NAME: ClassVar[str] = "FTRIM"
    _ARGS: ClassVar[str] = ""


@dataclass(frozen=True, slots=True)
class Calib:
    """``AT*CALIB``: calibrate a device in flight (0 = magnetometer)."""

    NAME: ClassVar[str] = "CALIB"
    _ARGS: ClassVar[str] = "i"
    device: int = 0


@dataclass(frozen=True, slots=True)
class Config:
    """``AT*CONFIG``: set a configuration key; the drone acknowledges through state bit 6."""

    NAME: ClassVar[str] = "CONFIG"
    _ARGS: ClassVar[str] = "ss"
    key: str
    value: str


@dataclass(frozen=True, slots=True)
class ConfigIds:
    """``AT*CONFIG_IDS``: the multiconfig ids (8 hex digits each) the next CONFIG belongs to."""

    NAME: ClassVar[str] = "CONFIG_IDS"
    _ARGS: ClassVar[str] = "sss"
    session: str
    user: str
    application: str


@dataclass(frozen=True, slots=True)
class Comwdg:
    """``AT*COMWDG``: reset the communication watchdog."""

    NAME: ClassVar[str] = "COMWDG"
    _ARGS: ClassVar[str] = ""


@dataclass(frozen=True, slots=True)
class Ctrl:
    """``AT*CTRL``: control mode (:data:`CTRL_GET_CONFIG`, :data:`CTRL_ACK`, ...) and an argument."""

    NAME: ClassVar[str] = "CTRL"
    _ARGS: ClassVar[str] = "ii"
    mode: int
    arg: int = 0


AtCommand = Ref | Pcmd | PcmdMag | Ftrim | Calib | Config | ConfigIds | Comwdg | Ctrl
_COMMANDS: dict[str, type] = {
    cls.NAME: cls for cls in (Ref, Pcmd, PcmdMag, Ftrim, Calib, Config, ConfigIds, Comwdg, Ctrl)
}
_FIELDS: dict[type, tuple[str, ...]] = {
    cls: tuple(f.name for f in fields(cls)) for cls in _COMMANDS.values()
}


@dataclass(frozen=True, slots=True)
class NumberedCommand:
    """A command with its sequence number (the drone ignores numbers below the last one)."""

    seq: int
    command: AtCommand


# --------------------------------------------------------------------------------------------
# Encoding


def float_to_bits(value: float) -> int:
    """The signed int32 that has the IEEE-754 float32 bits of ``value`` (rounded to float32)."""
    return _I32.unpack(_F32.pack(value))[0]


def bits_to_float(bits: int) -> float:
    """The float32 whose bit pattern is the signed int32 ``bits``."""
    return _F32.unpack(_I32.pack(bits))[0]


def _encode_arg(kind: str, value: object, name: str) -> str:
    if kind == "f":
        try:
            return str(float_to_bits(value))  # type: ignore[arg-type]
        except (struct.error, OverflowError, TypeError) as exc:
            raise AtArgumentError(f"{name}={value!r} is not a float32: {exc}") from exc
    if kind == "i":
        if not isinstance(value, int) or not _INT_MIN <= value < _INT_LIMIT:
            raise AtArgumentError(f"{name}={value!r} is not a 32-bit integer")
        return str(value)
    if not isinstance(value, str) or not value.isascii() or any(c in value for c in '"\r\n'):
        raise AtArgumentError(f'{name}={value!r}: strings are ASCII without ", CR or LF')
    return f'"{value}"'


def encode_at(seq: int, command: AtCommand) -> bytes:
    """One command with its terminating CR, e.g. ``b'AT*REF=1,290718208\\r'``.

    Raises:
        AtArgumentError: the sequence number is not a u32 or an argument cannot be encoded.
    """
    if not isinstance(seq, int) or not 0 <= seq < _INT_LIMIT:
        raise AtArgumentError(f"sequence number {seq!r} is not a u32")
    kinds = command._ARGS
    args = "".join(
        "," + _encode_arg(kind, getattr(command, name), name)
        for kind, name in zip(kinds, _FIELDS[type(command)], strict=True)
    )
    return f"AT*{command.NAME}={seq}{args}\r".encode("ascii")


def pack_datagrams(
    commands: Iterable[NumberedCommand], limit: int = MAX_DATAGRAM_BYTES
) -> list[bytes]:
    """Encode commands in order, as few datagrams of at most ``limit`` bytes as possible.

    Raises:
        AtArgumentError: a command cannot be encoded or alone exceeds ``limit``.
    """
    datagrams: list[bytes] = []
    current = b""
    for numbered in commands:
        line = encode_at(numbered.seq, numbered.command)
        if len(line) > limit:
            raise AtArgumentError(f"{numbered.command.NAME}: {len(line)} bytes > {limit}")
        if len(current) + len(line) > limit:
            datagrams.append(current)
            current = b""
        current += line
    if current:
        datagrams.append(current)
    return datagrams


class AtSequencer:
    """Hands out sequence numbers: the first command gets 1, each next one +1.

    The drone restarts its count when it sees 1 again or after 2 s without commands; call
    :meth:`reset` when the link is re-established.
    """

    def __init__(self) -> None:
        self._next = 1

    @property
    def next_seq(self) -> int:
        return self._next

    def reset(self) -> None:
        self._next = 1

    def stamp(self, commands: Iterable[AtCommand]) -> list[NumberedCommand]:
        """Number ``commands`` in order."""
        numbered = []
        for command in commands:
            numbered.append(NumberedCommand(self._next, command))
            self._next = self._next + 1 if self._next < _INT_LIMIT - 1 else 1
        return numbered


# --------------------------------------------------------------------------------------------
# Decoding

_LINE = re.compile(r"AT\*([A-Z0-9_]+)=(\d{1,10})(.*)", re.DOTALL)
_ARG = re.compile(r',(?:(-?\d{1,11})|"([^"]*)")')
_TERMINATOR = re.compile(rb"\r\n|\r|\n")


def _decode_arg(kind: str, number: str | None, text: str | None, name: str) -> object:
    if kind == "s":
        if text is None:
            raise AtArgumentError(f"{name}: expected a quoted string, got {number}")
        return text
    if number is None:
        raise AtArgumentError(f'{name}: expected a number, got "{text}"')
    value = int(number)
    if kind == "f":
        if not _INT_MIN <= value < -_INT_MIN:
            raise AtArgumentError(f"{name}: {value} is not a signed int32 float pattern")
        return bits_to_float(value)
    if not _INT_MIN <= value < _INT_LIMIT:
        raise AtArgumentError(f"{name}: {value} is not a 32-bit integer")
    return value


def decode_at(line: bytes) -> NumberedCommand:
    """Decode one command without its terminator, e.g. ``b'AT*FTRIM=5,'``.

    Raises:
        AtSyntaxError: not ``AT*NAME=<seq>[,arg…]`` (or not ASCII).
        UnknownAtCommandError: a name this codec does not know.
        AtArgumentError: wrong number, kind or range of arguments.
    """
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise AtSyntaxError(f"not ASCII: {line[:60]!r}") from None
    match = _LINE.fullmatch(text)
    if match is None:
        raise AtSyntaxError(f"not AT*NAME=<seq>[,arg…]: {text[:60]!r}")
    name, seq, rest = match.groups()
    cls = _COMMANDS.get(name)
    if cls is None:
        raise UnknownAtCommandError(f"unknown command AT*{name}")
    kinds = cls._ARGS
    if rest == "," and not kinds:
        rest = ""  # AT*FTRIM=n, as the guide writes it
    tokens = []
    position = 0
    while position < len(rest):
        arg = _ARG.match(rest, position)
        if arg is None:
            raise AtSyntaxError(f"AT*{name}: bad argument at {rest[position:position + 20]!r}")
        tokens.append(arg.groups())
        position = arg.end()
    if len(tokens) != len(kinds):
        raise AtArgumentError(f"AT*{name}: {len(tokens)} arguments, expected {len(kinds)}")
    values = [
        _decode_arg(kind, number, string, field_name)
        for kind, (number, string), field_name in zip(kinds, tokens, _FIELDS[cls], strict=True)
    ]
    seq_value = int(seq)
    if seq_value >= _INT_LIMIT:
        raise AtArgumentError(f"AT*{name}: sequence number {seq_value} is not a u32")
    return NumberedCommand(seq_value, cls(*values))


@dataclass(frozen=True, slots=True)
class DecodedDatagram:
    """What one datagram held: the good commands in order, and an error per bad one."""

    commands: tuple[NumberedCommand, ...]
    errors: tuple[AtError, ...]


def decode_datagram(data: bytes) -> DecodedDatagram:
    """Decode every command of a datagram; never raises.

    Each command must end with CR, LF or CRLF; empty lines are skipped; text after the last
    terminator is an error. A datagram over 1024 bytes is rejected whole, as the drone does.
    """
    if len(data) > MAX_DATAGRAM_BYTES:
        return DecodedDatagram((), (DatagramTooLongError(f"{len(data)} bytes > 1024"),))
    *lines, tail = _TERMINATOR.split(bytes(data))
    commands, errors = [], []
    for line in lines:
        if not line:
            continue
        try:
            commands.append(decode_at(line))
        except AtError as exc:
            errors.append(exc)
    if tail:
        errors.append(AtSyntaxError(f"not terminated by CR: {tail[:60]!r}"))
    return DecodedDatagram(tuple(commands), tuple(errors))


# --------------------------------------------------------------------------------------------
# From the station's commands


_VIDEO_CHANNELS = {"front": "0", "bottom": "1"}


def _stick(value: float, name: str, sign: float = 1.0) -> float:
    """``sign · value`` clamped to [−1, 1] and rounded to the float32 the drone receives.

    ``+ 0.0`` turns −0.0 (bits 0x80000000, which no client sends) into 0.0.
    """
    if not math.isfinite(value):
        raise AtArgumentError(f"Move.{name}={value} is not finite")
    return bits_to_float(float_to_bits(sign * min(1.0, max(-1.0, float(value))) + 0.0))


def to_at(command: messages.Command) -> AtCommand:
    """The AT command that carries a station command.

    ``Move`` is FLU (roll > 0 right, pitch > 0 nose down, yaw > 0 counter-clockwise) and PCMD is
    the drone's (roll > 0 right, pitch < 0 nose down, yaw > 0 clockwise), so roll and gaz pass,
    pitch and yaw flip; values are clamped to [−1, 1] (a NaN is refused) and rounded to float32,
    so that the result equals what a decoder of the datagram gets. ``Emergency`` maps to
    the REF emergency *toggle*: keeping it idempotent (not sending it while navdata shows the
    emergency bit) is the link's job.

    Raises:
        AtArgumentError: a ``Move`` value is NaN or infinite, or the camera is unknown.
        TypeError: not a ``gcs.messages`` command.
    """
    match command:
        case messages.Move(roll=roll, pitch=pitch, gaz=gaz, yaw=yaw):
            return Pcmd(
                PCMD_PROGRESSIVE, _stick(roll, "roll"), _stick(pitch, "pitch", -1.0),
                _stick(gaz, "gaz"), _stick(yaw, "yaw", -1.0),
            )
        case messages.Hover():
            return Pcmd(0)
        case messages.TakeOff():
            return Ref(REF_TAKEOFF)
        case messages.Land():
            return Ref(REF_LAND)
        case messages.Emergency():
            return Ref(REF_EMERGENCY)
        case messages.FlatTrim():
            return Ftrim()
        case messages.SelectCamera(camera=camera):
            if camera not in _VIDEO_CHANNELS:
                raise AtArgumentError(f"SelectCamera: camera {camera!r} is not front or bottom")
            return Config("video:video_channel", _VIDEO_CHANNELS[camera])
        case messages.SetConfig(key=key, value=value):
            return Config(key, value)
    raise TypeError(f"not a gcs.messages command: {command!r}")
