"""The station's folder of recordings: names, uniqueness, the size cap."""

from __future__ import annotations

import os
import time

import pytest

from gcs.cli import main
from gcs.record.library import RecordingLibrary, default_directory, file_name


def test_names_carry_the_time_and_a_file_safe_source():
    started = time.mktime((2026, 12, 17, 21, 5, 9, 0, 0, -1))
    assert file_name("sim", started) == "20261217-210509-sim.mcap"
    assert file_name("ardrone://192.168.1.1", started) == "20261217-210509-ardrone-192.168.1.1.mcap"
    assert file_name("../../etc/passwd", started) == "20261217-210509-..-..-etc-passwd.mcap"
    assert "/" not in file_name("a/b\\c:d", started)


def test_a_new_path_is_never_one_taken(tmp_path):
    library = RecordingLibrary(tmp_path, 10**9)
    first = library.new_path("sim")
    first.write_bytes(b"x")
    second = library.new_path("sim")
    assert second != first and second.parent == tmp_path and second.name.endswith("-sim-2.mcap")


def test_the_cap_removes_the_oldest_first_never_the_current(tmp_path):
    library = RecordingLibrary(tmp_path, 2500)
    for k in range(4):
        path = tmp_path / f"2026121{k}-000000-sim.mcap"
        path.write_bytes(bytes(1000))
        os.utime(path, (1_000_000 + k, 1_000_000 + k))
    current = tmp_path / "20261210-000000-sim.mcap"  # the oldest, but the one being written
    removed = library.enforce_cap(keep=current)
    assert removed == ["20261211-000000-sim.mcap", "20261212-000000-sim.mcap"]
    assert sorted(f.name for f in library.files()) == ["20261210-000000-sim.mcap", "20261213-000000-sim.mcap"]
    (tmp_path / "notes.txt").write_text("not a recording" * 1000)  # not ours: neither counted nor removed
    assert RecordingLibrary(tmp_path, 1500).enforce_cap() == ["20261210-000000-sim.mcap"]
    assert (tmp_path / "notes.txt").exists()


def test_the_default_folder_is_the_users_data_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    assert default_directory() == tmp_path / "gcs" / "recordings"
    monkeypatch.delenv("XDG_DATA_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert default_directory() == tmp_path / ".local" / "share" / "gcs" / "recordings"


@pytest.mark.parametrize(("content", "message"), [(b"", "empty"), (b"hello" * 10, "not an MCAP file")])
def test_replaying_a_bad_file_is_a_one_line_error(tmp_path, capsys, content, message):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    assert main(["replay", str(path), "--port", "1"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2
    assert "No such file" in capsys.readouterr().err
