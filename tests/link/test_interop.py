"""Interop with third-party AR.Drone clients: pyardrone (PyPI) and ardrone-sdk (module ``ardrone``).

Navdata encoded by gcs must parse in their decoders, and the AT datagrams they send over real UDP
on loopback must decode in gcs to the same commands and re-encode byte for byte.
"""

from __future__ import annotations

import ctypes
import math
import socket
import time

import pytest

from gcs import messages
from gcs.link.ardrone.at import (
    REF_EMERGENCY,
    REF_LAND,
    REF_TAKEOFF,
    Comwdg,
    Config,
    NumberedCommand,
    Pcmd,
    Ref,
    decode_datagram,
    encode_at,
    to_at,
)
from gcs.link.ardrone.navdata import (
    DemoOption,
    Navdata,
    OpaqueOption,
    SimTruthOption,
    TimeOption,
    decode_navdata,
    encode_navdata,
    state_dict,
)

pyardrone = pytest.importorskip("pyardrone")
from pyardrone import at as pyardrone_at  # noqa: E402
from pyardrone.navdata import NavData as PyNavData  # noqa: E402
from pyardrone.navdata.states import DroneState as PyDroneState  # noqa: E402
from pyardrone.navdata.states import StateMask  # noqa: E402

MILLIDEG = math.pi / 180_000


def _f32(value: float) -> float:
    return ctypes.c_float(value).value


def _sdk_packet(capture: bytes) -> bytes:
    """The real capture re-encoded by gcs without the firmware-2.4 gps block (216 B where SDK 2.0
    and pyardrone have 12-byte zimmu_3000): every other option at its SDK 2.0 size."""
    navdata = decode_navdata(capture)
    options = tuple(o for o in navdata.options if not (isinstance(o, OpaqueOption) and o.tag == 27))
    return encode_navdata(Navdata(navdata.state, navdata.sequence, navdata.vision_flag, options))


# --------------------------------------------------------------------------------------------
# Navdata: gcs → pyardrone


def test_pyardrone_parses_gcs_navdata(ardrone_captures):
    packet = _sdk_packet(ardrone_captures["navdata.bin"].read_bytes())
    ours = decode_navdata(packet)
    theirs = PyNavData(packet)  # raises on a bad size, a bad checksum or an unknown tag
    assert theirs.checksum == ours.checksum
    assert (theirs.metadata.state, theirs.metadata.sequence_number, theirs.metadata.vision_flag) == (
        ours.state, ours.sequence, ours.vision_flag,
    )
    demo = ours.demo
    assert theirs.demo.ctrl_state == demo.ctrl_state
    assert theirs.demo.vbat_flying_percentage == demo.battery_percent
    assert theirs.demo.theta == _f32(demo.pitch_rad / MILLIDEG)
    assert theirs.demo.phi == _f32(demo.roll_rad / MILLIDEG)
    assert theirs.demo.psi == _f32(demo.yaw_rad / MILLIDEG)
    assert theirs.demo.altitude == round(demo.altitude_m * 1000)
    assert [theirs.demo.vx, theirs.demo.vy, theirs.demo.vz] == [_f32(v * 1000) for v in demo.velocity_mps]
    assert theirs.time.time >> 21 == int(ours.time.t_s)
    raw = ours.raw_measures
    assert list(theirs.raw_measures.raw_accs) == list(raw.accs_lsb)
    assert list(theirs.raw_measures.raw_gyros) == list(raw.gyros_lsb)
    assert theirs.raw_measures.vbat_raw == round(raw.vbat_v * 1000)
    assert theirs.raw_measures.alt_temp_raw == round(raw.alt_temp_m * 1000)
    phys = ours.phys_measures
    assert theirs.phys_measures.gyro_temp == phys.gyro_temp
    assert list(theirs.phys_measures.phys_accs) == pytest.approx([a / 9.80665e-3 for a in phys.accs_mps2])
    gyros_deg_s = [math.degrees(g) for g in phys.gyros_rad_s]
    assert list(theirs.phys_measures.phys_gyros) == pytest.approx(gyros_deg_s)
    assert theirs.eular_angles.theta_a == _f32(ours.euler_angles.theta_a_rad / MILLIDEG)
    assert theirs.altitude.altitude_vision == round(ours.altitude.vision_m * 1000) == 243
    assert theirs.watchdog.watchdog == 4822


def test_pyardrone_cannot_skip_the_sim_truth_option():
    """Why the simulator sends its truth option only to clients that opt in (SIM_TRUTH_CONFIG_KEY)."""
    truth = SimTruthOption(1.0, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2.0, False)
    packet = encode_navdata(Navdata(0, 1, 0, (TimeOption(1.0), truth)))
    assert decode_navdata(packet).sim_truth == truth
    with pytest.raises(KeyError):
        PyNavData(packet)


def test_state_bits_agree_with_pyardrone(ardrone_captures):
    state = decode_navdata(ardrone_captures["navdata.bin"].read_bytes()).state
    ours = list(state_dict(state).values())  # bit order
    for flags in (state, 0xFFFFFFFF ^ state, 1 << 31, 1):
        theirs = PyDroneState(flags)
        masks = {
            m.bit: getattr(theirs, name)
            for name, m in vars(PyDroneState).items()
            if isinstance(m, StateMask)
        }
        assert len(masks) == 32
        assert [masks[bit] for bit in range(32)] == list(state_dict(flags).values())
    assert ours == [bool(state >> bit & 1) for bit in range(32)]


# --------------------------------------------------------------------------------------------
# AT commands: library → loopback UDP → gcs


class _Peer:
    """A UDP socket on loopback that plays the drone's side of one port."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(5.0)
        self.port = self.sock.getsockname()[1]

    def receive(self) -> tuple[bytes, tuple[str, int]]:
        return self.sock.recvfrom(4096)

    def commands(self, count: int) -> list[tuple[bytes, NumberedCommand]]:
        """The next ``count`` datagrams that are not the watchdog, each with its one command."""
        got = []
        deadline = time.monotonic() + 10.0
        while len(got) < count and time.monotonic() < deadline:
            data, _ = self.receive()
            decoded = decode_datagram(data)
            assert decoded.errors == (), data
            (numbered,) = decoded.commands
            if numbered.command != Comwdg():
                got.append((data, numbered))
        return got

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def peers():
    at_peer, navdata_peer = _Peer(), _Peer()
    yield at_peer, navdata_peer
    at_peer.close()
    navdata_peer.close()


def _check(received: list[tuple[bytes, NumberedCommand]], expected: list) -> None:
    assert [numbered.command for _, numbered in received] == expected
    seqs = [numbered.seq for _, numbered in received]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    for data, numbered in received:  # gcs writes exactly what the library wrote
        assert encode_at(numbered.seq, numbered.command) == data


def test_pyardrone_commands_decode_in_gcs(peers, ardrone_captures):
    at_peer, navdata_peer = peers

    class Drone(pyardrone.HelperMixin, pyardrone.ARDroneBase):
        """pyardrone's ARDrone without its OpenCV video client (there is no video here)."""

    drone = Drone(host="127.0.0.1", at_port=at_peer.port, navdata_port=navdata_peer.port)
    try:
        # navdata: answer the wake-up from this very socket, as the drone does from 5554
        wake_up, client = navdata_peer.receive()
        assert wake_up == b"\x01\x00\x00\x00"
        packet = _sdk_packet(ardrone_captures["navdata.bin"].read_bytes())
        navdata_peer.sock.sendto(packet, client)
        assert drone.navdata_ready.wait(5.0)
        assert drone.navdata.demo.vbat_flying_percentage == 50
        assert drone.state.command_mask and not drone.state.fly_mask

        drone.takeoff()
        drone.land()
        drone.emergency()
        drone.move(forward=0.8)
        drone.hover()
        drone.send(pyardrone_at.CONFIG("general:navdata_demo", True))
        received = at_peer.commands(6)
    finally:
        drone.close()
    _check(received, [
        Ref(REF_TAKEOFF), Ref(REF_LAND), Ref(REF_EMERGENCY),
        to_at(messages.Move(pitch=0.8)), to_at(messages.Hover()),
        Config("general:navdata_demo", "TRUE"),
    ])
    assert received[0][0] == b"AT*REF=%d,290718208\r" % received[0][1].seq


def test_ardrone_sdk_commands_decode_in_gcs(peers, monkeypatch):
    ardrone = pytest.importorskip("ardrone")
    import ardrone.constant

    at_peer, navdata_peer = peers
    video = socket.create_server(("127.0.0.1", 0))  # the library connects TCP video first
    monkeypatch.setattr(ardrone.constant, "COMMAND_PORT", at_peer.port)
    monkeypatch.setattr(ardrone.constant, "NAVDATA_PORT", navdata_peer.port)
    monkeypatch.setattr(ardrone.constant, "VIDEO_PORT", video.getsockname()[1])
    drone = ardrone.ARDrone("127.0.0.1")  # sends two CONFIGs, starts its network process
    try:
        wake_up, client = navdata_peer.receive()
        assert wake_up == b"\x01\x00\x00\x00"
        demo = DemoOption(4 << 16, 73, 12_000 * MILLIDEG, -3_000 * MILLIDEG, 45_000 * MILLIDEG,
                          1.25, (100e-3, 0.0, 0.0))
        packet = encode_navdata(Navdata(0x0F800001, 1, 0, (demo, TimeOption(3.0))))
        deadline = time.monotonic() + 10.0
        while "demo" not in drone.navdata and time.monotonic() < deadline:
            navdata_peer.sock.sendto(packet, client)
            time.sleep(0.05)
        theirs = drone.navdata["demo"]  # ardrone-sdk truncates angles to whole degrees
        assert (theirs["battery"], theirs["theta"], theirs["phi"], theirs["psi"]) == (73, 12, -3, 45)
        assert theirs["altitude"] == 1250 and theirs["ctrl_state"] == 4 << 16
        assert drone.navdata["state"]["fly"] == 1

        drone.takeoff()
        drone.land()
        drone.reset()  # emergency toggle, then REF without it
        drone.set_speed(0.8)
        drone.move_forward()
        drone.hover()
        received = at_peer.commands(8)
    finally:
        drone.halt()
        video.close()
    _check(received, [
        Config("general:navdata_demo", "TRUE"), Config("control:altitude_max", "20000"),
        Ref(REF_TAKEOFF), Ref(REF_LAND), Ref(REF_EMERGENCY), Ref(REF_LAND),
        to_at(messages.Move(pitch=0.8)), Pcmd(0, 0.0, 0.0, 0.0, 0.0),
    ])
    assert [numbered.seq for _, numbered in received][:2] == [1, 2]
