"""``gcs laser calibrate``: the paper's Table 1, config writing, bad CSVs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gcs.cli import main
from gcs.config import load

# The paper's Table 1 (§3.1): δy [px], actual range [m], and the paper's own error [%] per row.
TABLE_1_DELTA_Y = [42.1337, 32.8504, 30.2158, 28.4795, 27.9755, 27.5344, 27.1918]
TABLE_1_RANGE_M = [0.25, 0.55, 0.85, 1.15, 1.45, 1.75, 2.0]
TABLE_1_PAPER_ERROR_PERCENT = [-1.7, -0.18, 3.14, -6.16, 2.08, 5.37, 4.91]
PAPER_MEAN_ABS_ERROR_PERCENT = 3.36


def write_csv(path, rows, header="delta_y_px,range_m"):
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


@pytest.fixture
def table_1_csv(tmp_path):
    return write_csv(tmp_path / "table1.csv", [f"{d},{r}" for d, r in zip(TABLE_1_DELTA_Y, TABLE_1_RANGE_M)])


def calibrate(capsys, *argv) -> tuple[int, str, str]:
    code = main(["laser", "calibrate", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_table_1_beats_the_papers_error(capsys, table_1_csv, tmp_path):
    config = tmp_path / "config.toml"
    code, out, _ = calibrate(capsys, table_1_csv, "--json", "--config", config)
    assert code == 0
    result = json.loads(out)
    rows = result["rows"]
    assert [r["delta_y_px"] for r in rows] == TABLE_1_DELTA_Y
    assert [r["range_m"] for r in rows] == TABLE_1_RANGE_M
    for r in rows:
        assert r["error_percent"] == pytest.approx(100 * (r["predicted_m"] - r["range_m"]) / r["range_m"])
    mean_abs = np.mean([abs(r["error_percent"]) for r in rows])
    assert result["mean_abs_error_percent"] == pytest.approx(mean_abs)
    # The paper's sign is (actual − measured) / actual; ours (predicted − actual) / actual.
    with capsys.disabled():
        print("\n  δy [px]  range [m]  predicted [m]  ours [%]  paper [%]")
        for r, paper in zip(rows, TABLE_1_PAPER_ERROR_PERCENT, strict=True):
            print(f"  {r['delta_y_px']:7.4f}  {r['range_m']:9.2f}  {r['predicted_m']:13.4f}  {r['error_percent']:8.2f}  {paper:9.2f}")
        print(f"  mean |error|: ours {mean_abs:.2f} %, paper {PAPER_MEAN_ABS_ERROR_PERCENT} %; "
              f"m = {result['m']:.6g}, b = {result['b']:.6g}, h = {result['h']} (fitted: {result['h_fitted']})")
    assert np.mean(np.abs(TABLE_1_PAPER_ERROR_PERCENT)) == pytest.approx(PAPER_MEAN_ABS_ERROR_PERCENT, abs=0.01)
    assert mean_abs < PAPER_MEAN_ABS_ERROR_PERCENT
    # h cannot be told from m and b by these small angles: it is held at the config's baseline
    assert result["h_fitted"] is False and result["h"] == pytest.approx(0.05)
    laser = load(config).laser
    assert (laser.m_rad_per_px, laser.b_rad, laser.baseline_m) == (result["m"], result["b"], result["h"])


def test_a_given_baseline_is_used_and_other_sections_are_kept(capsys, table_1_csv, tmp_path):
    config = tmp_path / "config.toml"
    config.write_text("[sim]\nscenario = \"office\"\n\n[laser]\nmax_range_m = 4.0\n")
    code, out, _ = calibrate(capsys, table_1_csv, "--baseline", "0.08", "--json", "--config", config)
    assert code == 0
    result = json.loads(out)
    assert result["h"] == 0.08 and result["mean_abs_error_percent"] < PAPER_MEAN_ABS_ERROR_PERCENT
    loaded = load(config)
    assert loaded.sim.scenario == "office" and loaded.laser.max_range_m == 4.0
    assert loaded.laser.baseline_m == 0.08 and loaded.laser.m_rad_per_px == result["m"]


def test_no_write_leaves_the_config_alone_and_text_output_has_the_rows(capsys, table_1_csv, tmp_path):
    config = tmp_path / "config.toml"
    code, out, _ = calibrate(capsys, table_1_csv, "--no-write", "--config", config)
    assert code == 0 and not config.exists()
    assert "mean |error|" in out and out.count("\n") >= 9
    assert "written" not in out


@pytest.mark.parametrize(
    "content, message",
    [
        ("", "empty"),
        ("42.1,0.25\n32.8,0.55\n", "header"),
        ("range_m,delta_y_px\n0.25,42.1\n0.55,32.8\n", "header"),
        ("delta_y_px,range_m\n42.1,0.25\n", "at least 2"),
        ("delta_y_px,range_m\n", "at least 2"),
        ("delta_y_px,range_m\n42.1,0.25\n32.8,far\n", ":3: expected two numbers"),
        ("delta_y_px,range_m\n42.1,0.25\n32.8,-0.55\n", "> 0"),
        ("delta_y_px,range_m\n42.1,0.25\n32.8,0\n", "> 0"),
        ("delta_y_px,range_m\n42.1,0.25\nnan,0.55\n", "finite"),
        ("delta_y_px,range_m\n42.1,0.25\n32.8,inf\n", "finite"),
        ("delta_y_px,range_m\n42.1,0.25,9\n32.8,0.55\n", "expected 2 values"),
        ("delta_y_px,range_m\n42.1,0.25\n42.1,0.55\n", "same"),
    ],
    ids=["empty", "no-header", "swapped-header", "one-row", "no-rows", "not-a-number", "negative", "zero",
         "nan", "inf", "three-columns", "same-delta-y"],
)
def test_bad_csv_exits_2_with_a_clear_error(capsys, tmp_path, content, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    config = tmp_path / "config.toml"
    code, out, err = calibrate(capsys, path, "--config", config)
    assert code == 2 and out == ""
    assert err.startswith("gcs: error:") and message in err
    assert not config.exists()


def test_missing_binary_and_huge_files_are_clear_errors(capsys, tmp_path):
    code, _, err = calibrate(capsys, tmp_path / "absent.csv", "--no-write")
    assert code == 2 and "cannot read" in err
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81" * 100)
    code, _, err = calibrate(capsys, binary, "--no-write")
    assert code == 2 and "not a text file" in err
    huge = tmp_path / "huge.csv"
    huge.write_text("delta_y_px,range_m\n" + "30.0,1.0\n" * 200_000)
    code, _, err = calibrate(capsys, huge, "--no-write")
    assert code == 2 and "bytes" in err


def test_bad_baseline_and_bad_config_are_clear_errors(capsys, table_1_csv, tmp_path):
    code, _, err = calibrate(capsys, table_1_csv, "--baseline", "-1", "--no-write")
    assert code == 2 and "--baseline" in err
    broken = tmp_path / "broken.toml"
    broken.write_text("[laser\n")
    code, _, err = calibrate(capsys, table_1_csv, "--config", broken)
    assert code == 2 and "not valid TOML" in err
    assert broken.read_text() == "[laser\n"
