"""``gcs eval FILE`` and ``gcs record repair FILE`` through the command line, good files and bad."""

from __future__ import annotations

import io
import json

import pytest
from mcap.reader import make_reader

from gcs.cli import main
from gcs.config import Config
from gcs.eval.run import fly
from gcs.record.mcapfile import McapWriter

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("offline") / "t_junction-0.mcap"
    fly(Config(), "t_junction", 0, 3.0, record=path)
    return path


def test_eval_of_a_recording_prints_the_report(recording, capsys):
    assert main(["eval", str(recording), "--json"]) == 0
    out = capsys.readouterr()
    result = json.loads(out.out)
    assert result["source"] == "sim" and result["damage"] == "intact" and result["frames"] >= 85
    assert result["report"]["ekf"]["target_acquired_s"] is not None and result["realtime_factor"] > 0
    assert "100 %" in out.err  # progress


def test_a_recording_cut_short_evaluates_what_it_holds_and_repairs(recording, tmp_path, capsys):
    data = recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) * 2 // 3])  # as a killed station leaves it: no summary
    assert main(["eval", str(cut), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert "cut short" in result["damage"] and result["frames"] >= 30  # less the chunk it was cut in
    assert main(["record", "repair", str(cut), "--json"]) == 0
    repaired = json.loads(capsys.readouterr().out)
    with open(repaired["output"], "rb") as file:
        summary = make_reader(file).get_summary()  # indexed: what Foxglove opens fastest
    assert summary.statistics.message_count == repaired["messages"] > 0
    assert repaired["output"].endswith("cut.repaired.mcap") and repaired["truncated"]
    assert main(["eval", repaired["output"], "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["damage"] == "intact"


def _no_drone(path) -> None:
    buffer = io.BytesIO()
    writer = McapWriter(buffer)
    writer.add_message(writer.add_channel("/chat", "json"), 1, b"{}")
    writer.finish()
    path.write_bytes(buffer.getvalue())


@pytest.mark.parametrize(("make", "message", "repairable"), [
    (lambda p: p.write_bytes(b""), "empty", False),
    (lambda p: p.write_bytes(b"GIF89a" + bytes(500)), "not an MCAP file", False),
    (lambda p: None, "No such file", False),
    (lambda p: p.mkdir(), "directory", False),
    (_no_drone, "no drone data", True),  # an MCAP file, only not a flight
])
def test_bad_files_are_one_line_errors(tmp_path, capsys, make, message, repairable):
    path = tmp_path / "bad.mcap"
    make(path)
    assert main(["eval", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") <= 2
    assert main(["record", "repair", str(path)]) == (0 if repairable else 2)
    assert "Traceback" not in capsys.readouterr().err


def test_repair_does_not_overwrite_the_recording_nor_write_where_it_cannot(recording, tmp_path, capsys):
    assert main(["record", "repair", str(recording), "--output", str(recording)]) == 2
    assert "must not overwrite" in capsys.readouterr().err
    assert main(["record", "repair", str(recording), "--output", str(tmp_path / "no" / "such" / "x.mcap")]) == 2
    assert "cannot write" in capsys.readouterr().err
    assert not list(tmp_path.glob("**/*.partial"))


def test_a_recording_is_evaluated_alone(recording, capsys):
    assert main(["eval", str(recording), "--scenario", "office"]) == 2
    assert "alone" in capsys.readouterr().err
