"""AT command codec: known encodings, the mapping from station commands, hostile input."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import messages
from gcs.errors import ProtocolError
from gcs.link.ardrone.at import (
    MAX_DATAGRAM_BYTES,
    PCMD_PROGRESSIVE,
    REF_EMERGENCY,
    REF_LAND,
    REF_TAKEOFF,
    AtArgumentError,
    AtSequencer,
    AtSyntaxError,
    Calib,
    Comwdg,
    Config,
    ConfigIds,
    Ctrl,
    DatagramTooLongError,
    Ftrim,
    NumberedCommand,
    Pcmd,
    PcmdMag,
    Ref,
    UnknownAtCommandError,
    bits_to_float,
    decode_at,
    decode_datagram,
    encode_at,
    float_to_bits,
    pack_datagrams,
    to_at,
)


def test_ref_values_from_the_guide():
    assert (REF_LAND, REF_TAKEOFF, REF_EMERGENCY) == (290717696, 290718208, 290717952)
    assert Ref(REF_TAKEOFF).takeoff and not Ref(REF_LAND).takeoff
    assert Ref(REF_EMERGENCY).emergency and not Ref(REF_TAKEOFF).emergency


@pytest.mark.parametrize(
    ("value", "bits"), [(-0.8, -1085485875), (0.3, 1050253722), (1.0, 1065353216), (0.0, 0)]
)
def test_floats_travel_as_their_int32_bits(value, bits):
    assert float_to_bits(value) == bits
    assert bits_to_float(bits) == pytest.approx(value, rel=1e-7)


@pytest.mark.parametrize(
    ("seq", "command", "wire"),
    [
        (1, Ref(REF_TAKEOFF), b"AT*REF=1,290718208\r"),
        (4, Pcmd(PCMD_PROGRESSIVE, 0.0, -0.8, 0.0, 0.0), b"AT*PCMD=4,1,0,-1085485875,0,0\r"),
        (5, PcmdMag(1, 0.0, 0.0, 0.0, 0.0, 1.0, 0.3), b"AT*PCMD_MAG=5,1,0,0,0,0,1065353216,1050253722\r"),
        (6, Ftrim(), b"AT*FTRIM=6\r"),
        (7, Config("general:navdata_demo", "TRUE"), b'AT*CONFIG=7,"general:navdata_demo","TRUE"\r'),
        (8, ConfigIds("ad1efdac", "992f7f4f", "510acf97"),
         b'AT*CONFIG_IDS=8,"ad1efdac","992f7f4f","510acf97"\r'),
        (9, Comwdg(), b"AT*COMWDG=9\r"),
        (10, Ctrl(5), b"AT*CTRL=10,5,0\r"),
        (11, Calib(0), b"AT*CALIB=11,0\r"),
    ],
)
def test_known_encodings_decode_back(seq, command, wire):
    assert encode_at(seq, command) == wire
    back = decode_at(wire[:-1])
    assert back.seq == seq and type(back.command) is type(command)
    assert encode_at(back.seq, back.command) == wire


def test_decoded_floats_are_float32_values():
    back = decode_at(b"AT*PCMD=4,1,0,-1085485875,0,0").command
    assert back.pitch == pytest.approx(-0.8, rel=1e-7) and back.pitch != -0.8  # float32 -0.8
    assert decode_at(b"AT*CTRL=10,5,0") == NumberedCommand(10, Ctrl(5, 0))


def test_terminators_and_the_ftrim_comma():
    datagram = b'AT*FTRIM=1,\rAT*FTRIM=2\nAT*COMWDG=3,\r\nAT*CONFIG=4,"video:video_channel","1"\r'
    decoded = decode_datagram(datagram)
    assert decoded.errors == ()
    assert [n.seq for n in decoded.commands] == [1, 2, 3, 4]
    assert [n.command for n in decoded.commands] == [
        Ftrim(), Ftrim(), Comwdg(), Config("video:video_channel", "1"),
    ]


def test_strings_may_hold_commas():
    (numbered,) = decode_datagram(b'AT*CONFIG=3,"control:flight_anim","3,2"\r').commands
    assert numbered.command == Config("control:flight_anim", "3,2")


def test_good_commands_survive_bad_neighbours():
    datagram = (
        b"AT*REF=1,290718208\r"
        b"AT*ZAP=2,1\r"  # a real command this codec does not know
        b"AT*PCMD=3,1,0\r"  # too few arguments
        b'AT*REF=4,"x"\r'  # a string where a number goes
        b"AT*REF=5,99999999999\r"  # out of range
        b"at*ref=6,1\r"  # lower case
        b"AT*PCMD=7,1,0,0,0,0,\r"  # trailing comma after arguments
        b"\xffAT*COMWDG=8\r"  # not ASCII
        b"\r\r"  # empty lines are fine
        b"AT*COMWDG=9\r"
        b"AT*COMWDG=10"  # no terminator
    )
    decoded = decode_datagram(datagram)
    assert [n.seq for n in decoded.commands] == [1, 9]
    assert [type(e) for e in decoded.errors] == [
        UnknownAtCommandError, AtArgumentError, AtArgumentError, AtArgumentError, AtSyntaxError,
        AtSyntaxError, AtSyntaxError, AtSyntaxError,
    ]


def test_oversized_datagram_is_rejected_whole():
    datagram = b"AT*COMWDG=1\r" * 100
    assert len(datagram) > MAX_DATAGRAM_BYTES
    decoded = decode_datagram(datagram)
    assert decoded.commands == () and isinstance(decoded.errors[0], DatagramTooLongError)


@pytest.mark.parametrize(
    "command",
    [Config('a"b', "c"), Config("a", "b\rc"), Config("é", "x"), Ref(1 << 32), Ref(-(1 << 31) - 1),
     Pcmd(1, 1e39), Calib("0")],
)
def test_unencodable_commands(command):
    with pytest.raises(AtArgumentError):
        encode_at(1, command)


def test_sequencer_numbers_from_one():
    sequencer = AtSequencer()
    numbered = sequencer.stamp([Comwdg(), Ftrim(), Comwdg()])
    assert [n.seq for n in numbered] == [1, 2, 3] and sequencer.next_seq == 4
    sequencer.reset()
    assert sequencer.stamp([Comwdg()])[0].seq == 1


def test_pack_datagrams_respects_the_limit():
    commands = AtSequencer().stamp([Config("general:navdata_demo", "FALSE")] * 200)
    datagrams = pack_datagrams(commands)
    assert len(datagrams) > 1 and all(len(d) <= MAX_DATAGRAM_BYTES for d in datagrams)
    decoded = [n for d in datagrams for n in decode_datagram(d).commands]
    assert decoded == commands
    with pytest.raises(AtArgumentError):
        pack_datagrams([NumberedCommand(1, Config("k", "v" * 2000))])


# --------------------------------------------------------------------------------------------
# From the station's commands


def test_move_flips_pitch_and_yaw_to_the_drones_signs():
    pcmd = to_at(messages.Move(roll=0.25, pitch=0.5, gaz=-0.75, yaw=1.0))
    assert pcmd == Pcmd(PCMD_PROGRESSIVE, 0.25, -0.5, -0.75, -1.0)
    # forward (FLU pitch > 0, nose down) is PCMD pitch < 0, what pyardrone sends for forward=0.8
    assert encode_at(4, to_at(messages.Move(pitch=0.8))) == b"AT*PCMD=4,1,0,-1085485875,0,0\r"


def test_move_clamps_and_refuses_nan():
    assert to_at(messages.Move(roll=3.0, yaw=-2.0)) == Pcmd(PCMD_PROGRESSIVE, 1.0, 0.0, 0.0, 1.0)
    with pytest.raises(AtArgumentError):
        to_at(messages.Move(gaz=float("nan")))


@pytest.mark.parametrize(
    ("command", "expected"),
    [
        (messages.Hover(), Pcmd(0, 0.0, 0.0, 0.0, 0.0)),
        (messages.TakeOff(), Ref(REF_TAKEOFF)),
        (messages.Land(), Ref(REF_LAND)),
        (messages.Emergency(), Ref(REF_EMERGENCY)),
        (messages.FlatTrim(), Ftrim()),
        (messages.SelectCamera("bottom"), Config("video:video_channel", "1")),
        (messages.SelectCamera("front"), Config("video:video_channel", "0")),
        (messages.SetConfig("control:altitude_max", "3000"), Config("control:altitude_max", "3000")),
    ],
)
def test_station_commands_map_to_at(command, expected):
    assert to_at(command) == expected


def test_zero_is_never_sent_as_negative_zero():
    wire = encode_at(1, to_at(messages.Move(roll=0.5)))
    assert wire == b"AT*PCMD=1,1,1056964608,0,0,0\r"


# --------------------------------------------------------------------------------------------
# Round trips (hypothesis)

f32 = st.floats(width=32)
i32 = st.integers(-(1 << 31), (1 << 32) - 1)
text = st.text(st.characters(min_codepoint=32, max_codepoint=126, blacklist_characters='"'), max_size=40)
commands = st.one_of(
    st.builds(Ref, i32),
    st.builds(Pcmd, i32, f32, f32, f32, f32),
    st.builds(PcmdMag, i32, f32, f32, f32, f32, f32, f32),
    st.builds(Ftrim),
    st.builds(Calib, i32),
    st.builds(Config, text, text),
    st.builds(ConfigIds, text, text, text),
    st.builds(Comwdg),
    st.builds(Ctrl, i32, i32),
)
numbered = st.builds(NumberedCommand, st.integers(0, (1 << 32) - 1), commands)


def _same(a: NumberedCommand, b: NumberedCommand) -> bool:
    """Equal, with NaN floats compared by their bits."""
    return encode_at(a.seq, a.command) == encode_at(b.seq, b.command) and type(a.command) is type(b.command)


@given(numbered)
@settings(max_examples=300, deadline=None)
def test_command_round_trips(item):
    wire = encode_at(item.seq, item.command)
    back = decode_at(wire[:-1])
    assert _same(back, item)
    assert encode_at(back.seq, back.command) == wire
    if "nan" not in repr(item):
        assert back == item


@given(st.lists(numbered, max_size=60), st.integers(40, 2048))
@settings(max_examples=150, deadline=None)
def test_datagram_packing_round_trips(items, limit):
    try:
        datagrams = pack_datagrams(items, limit=min(limit, MAX_DATAGRAM_BYTES))
    except AtArgumentError:  # one command alone longer than a small limit
        assert any(len(encode_at(i.seq, i.command)) > min(limit, MAX_DATAGRAM_BYTES) for i in items)
        return
    decoded = [decode_datagram(d) for d in datagrams]
    assert all(d.errors == () for d in decoded)
    back = [n for d in decoded for n in d.commands]
    assert len(back) == len(items) and all(_same(a, b) for a, b in zip(back, items, strict=True))
    assert b"".join(datagrams) == b"".join(encode_at(i.seq, i.command) for i in items)


def test_fuzz_only_protocol_errors_escape():
    rng = random.Random(5556)
    seeds = pack_datagrams(AtSequencer().stamp([
        Ref(REF_TAKEOFF), Pcmd(1, 0.1, -0.2, 0.3, -0.4), Config("general:navdata_demo", "FALSE"),
        ConfigIds("ad1efdac", "992f7f4f", "510acf97"), Ftrim(), Comwdg(), Ctrl(5), Calib(0),
        PcmdMag(1, 0.0, 0.0, 0.0, 0.0, 0.5, 0.1),
    ]))
    alphabet = b'AT*=,"\r\n-0123456789REFPCMDCONFIG_\xff\x00'
    good = bad = 0
    for _ in range(12_000):
        data = bytearray(rng.choice(seeds))
        for _ in range(rng.randint(1, 4)):
            at = rng.randrange(len(data) + 1)
            kind = rng.randrange(4)
            if kind == 0 and data:
                data[at % len(data)] ^= 1 << rng.randrange(8)
            elif kind == 1:
                data[at:at] = bytes(rng.choice(alphabet) for _ in range(rng.randint(1, 8)))
            elif kind == 2:
                del data[at : at + rng.randint(1, 8)]
            else:
                data = data * rng.randint(1, 12)  # sometimes past 1024 bytes
        try:
            decoded = decode_datagram(bytes(data))
        except ProtocolError:
            pytest.fail("decode_datagram reports errors, it does not raise them")
        good += len(decoded.commands)
        bad += len(decoded.errors)
        for item in decoded.commands:  # whatever decodes re-encodes
            encode_at(item.seq, item.command)
    assert good > 10_000 and bad > 10_000
