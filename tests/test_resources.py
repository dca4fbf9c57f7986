"""The files the package ships: the dashboard and the sample recordings, and how a command names a sample."""

from __future__ import annotations

import pytest

from gcs.cli import build_parser
from gcs.errors import RecordingError
from gcs.resources import recording_argument, sample_names, sample_path, web_dir


def test_the_dashboard_is_in_the_package():
    assert (web_dir() / "index.html").is_file() and (web_dir() / "app.js").is_file()


def test_the_samples_are_named_by_their_stem():
    assert {"corridor", "office"} <= set(sample_names())
    assert sample_path("corridor").name == "corridor.mcap" and sample_path("corridor").is_file()
    with pytest.raises(RecordingError, match="the samples are: .*corridor"):
        sample_path("nowhere")


@pytest.mark.parametrize("argv", [["replay", "corridor"], ["eval", "corridor"], ["export", "--euroc", "d", "corridor"]])
def test_a_command_that_reads_a_recording_takes_a_samples_name(argv):
    assert build_parser().parse_args(argv).file == str(sample_path("corridor"))


def test_a_path_stays_a_path(tmp_path, monkeypatch):
    assert recording_argument("flights/a.mcap") == "flights/a.mcap"
    assert recording_argument("corridr") == "corridr"  # not a sample: the command says what is wrong
    monkeypatch.chdir(tmp_path)
    (tmp_path / "corridor").write_bytes(b"")
    assert recording_argument("corridor") == "corridor"  # a file of that name wins
