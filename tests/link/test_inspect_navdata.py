"""``gcs inspect navdata FILE [--json]``, run as a real subprocess."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from gcs.link.ardrone.navdata import DemoOption, Navdata, TimeOption, encode_navdata


def _inspect(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "gcs.cli", "inspect", "navdata", *args],
        capture_output=True, text=True, timeout=60, check=False,
    )


def test_json_of_the_real_capture(ardrone_captures):
    result = _inspect(str(ardrone_captures["navdata.bin"]), "--json")
    assert result.returncode == 0, result.stderr
    (line,) = result.stdout.splitlines()
    packet = json.loads(line)
    assert packet["sequence"] == 300711 and packet["vision_flag"] == 1
    assert packet["checksum_ok"] is True and packet["checksum"] == 46179
    assert len(packet["state"]) == 32 and packet["state"]["command_ack"] and not packet["state"]["flying"]
    assert packet["options"][:3] == ["demo", "time", "raw_measures"] and packet["options"][-1] == "gps"
    demo = packet["demo"]
    assert demo["battery_percent"] == 50 and demo["ctrl_name"] == "landed"
    assert math.degrees(demo["pitch_rad"]) == pytest.approx(2.974)
    assert math.degrees(demo["roll_rad"]) == pytest.approx(0.55)
    assert math.degrees(demo["yaw_rad"]) == pytest.approx(1.933)
    assert demo["altitude_m"] == 0.0 and len(demo["velocity_mps"]) == 3
    assert packet["time"]["t_s"] == pytest.approx(362.979125)
    assert packet["altitude"]["vision_m"] == pytest.approx(0.243)
    assert packet["phys_measures"]["accs_mps2"][2] == pytest.approx(-942.5283 * 9.80665e-3, abs=1e-5)
    assert packet["gps"] == {"tag": 27, "size": 216}


def test_several_packets_and_garbage(ardrone_captures, tmp_path):
    capture = ardrone_captures["navdata.bin"].read_bytes()
    made = encode_navdata(Navdata(1, 300712, 0, (
        DemoOption(3 << 16, 49, 0.1, -0.2, 0.3, 1.5, (0.0, 0.0, 0.0)), TimeOption(363.0))))
    bad_checksum = bytearray(capture)
    bad_checksum[60] ^= 0x10
    path = tmp_path / "several.bin"
    path.write_bytes(b"\x00garbage" + capture + made + capture[:700] + bytes(bad_checksum) + b"tail")

    result = _inspect(str(path), "--json")
    assert result.returncode == 0, result.stderr
    records = [json.loads(line) for line in result.stdout.splitlines()]
    sequences = [r.get("sequence", "error") for r in records]
    assert sequences == ["error", 300711, 300712, "error", 300711, "error"]
    n = len(made)
    assert [r["offset"] for r in records] == [0, 8, 2128, 2128 + n, 2828 + n, 4948 + n]
    assert records[0]["error_type"] == "BadMagicError" and records[0]["skipped_bytes"] == 8
    assert records[2]["options"] == ["demo", "time"] and records[2]["demo"]["ctrl_name"] == "flying"
    assert records[2]["demo"]["pitch_rad"] == pytest.approx(0.1)
    assert records[3]["skipped_bytes"] == 700
    assert [r.get("checksum_ok") for r in records] == [None, True, True, None, False, None]

    text = _inspect(str(path))
    assert text.returncode == 0
    assert "3 packets (1 with a bad checksum), 3 corrupt pieces skipped" in text.stdout
    assert "demo: flying, battery 49 %" in text.stdout and "corrupt, skipped 700 bytes" in text.stdout


def test_file_without_packets_and_missing_file(tmp_path):
    path = tmp_path / "junk.bin"
    path.write_bytes(b"no navdata here, none at all")
    result = _inspect(str(path), "--json")
    assert result.returncode == 1
    assert json.loads(result.stdout)["error_type"] == "BadMagicError"
    missing = _inspect(str(tmp_path / "absent.bin"))
    assert missing.returncode == 2 and "cannot read" in missing.stderr
