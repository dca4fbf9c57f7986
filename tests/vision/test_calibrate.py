"""``gcs laser calibrate``: the paper's Table 1, where a calibration is written (a drone's profile,
a named file, never the config), bad CSVs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gcs.errors import ConfigError

from gcs.cli import main
from gcs.config import Config, LaserConfig, drone_profile_path, load, load_drone_profile

# The paper's Table 1 (§3.1): δy [px], actual range [m], and the paper's own error [%] per row.
TABLE_1_DELTA_Y = [42.1337, 32.8504, 30.2158, 28.4795, 27.9755, 27.5344, 27.1918]
TABLE_1_RANGE_M = [0.25, 0.55, 0.85, 1.15, 1.45, 1.75, 2.0]
TABLE_1_PAPER_ERROR_PERCENT = [-1.7, -0.18, 3.14, -6.16, 2.08, 5.37, 4.91]
PAPER_MEAN_ABS_ERROR_PERCENT = 3.36


def write_csv(path, rows, header="delta_y_px,range_m"):
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


@pytest.fixture(autouse=True)
def home(tmp_path, monkeypatch):
    """A home of the test's own: the user's config folder and drone profiles are never touched."""
    home = tmp_path / "home"
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(home / ".config"))
    monkeypatch.delenv("GCS_CONFIG", raising=False)
    return home


@pytest.fixture
def table_1_csv(tmp_path):
    return write_csv(tmp_path / "table1.csv", [f"{d},{r}" for d, r in zip(TABLE_1_DELTA_Y, TABLE_1_RANGE_M)])


def calibrate(capsys, *argv) -> tuple[int, str, str]:
    code = main(["laser", "calibrate", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_table_1_beats_the_papers_error(capsys, table_1_csv, tmp_path):
    config = tmp_path / "laser.toml"
    code, out, _ = calibrate(capsys, table_1_csv, "--json", "--output", config)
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
    code, out, _ = calibrate(capsys, table_1_csv, "--baseline", "0.08", "--json", "--output", config)
    assert code == 0
    result = json.loads(out)
    assert result["h"] == 0.08 and result["mean_abs_error_percent"] < PAPER_MEAN_ABS_ERROR_PERCENT
    loaded = load(config)
    assert loaded.sim.scenario == "office" and loaded.laser.max_range_m == 4.0
    assert loaded.laser.baseline_m == 0.08 and loaded.laser.m_rad_per_px == result["m"]


def test_no_write_leaves_the_config_alone_and_text_output_has_the_rows(capsys, table_1_csv, tmp_path, home):
    config = tmp_path / "laser.toml"
    for where in ([], ["--output", config], ["--source", "ardrone://192.168.1.1"]):
        code, out, _ = calibrate(capsys, table_1_csv, "--no-write", *where)
        assert code == 0 and not config.exists() and not (home / ".config").exists()
        assert "mean |error|" in out and out.count("\n") >= 9
        assert "written" not in out


def test_a_drones_calibration_goes_to_its_profile_and_says_what_it_replaced(capsys, table_1_csv, home):
    profile = home / ".config" / "gcs" / "drones" / "192.168.1.1.toml"
    assert drone_profile_path("192.168.1.1") == profile
    code, out, _ = calibrate(capsys, table_1_csv, "--source", "ardrone://192.168.1.1")
    assert code == 0
    laser = load_drone_profile(Config(), "192.168.1.1")[0].laser
    assert f"written to [laser] of {profile} (gcs serve --source ardrone://192.168.1.1 loads it)" in out
    assert f"m_rad_per_px: (not set there; {LaserConfig().m_rad_per_px:.6g} from the config) -> " \
           f"{laser.m_rad_per_px:.6g}" in out
    assert laser.m_rad_per_px == pytest.approx(0.0116168, rel=1e-4)
    assert laser.b_rad == pytest.approx(-0.290502, rel=1e-4)
    assert "max_range_m" not in profile.read_text()  # not measured: the config's still applies
    # The config is neither written nor created: the simulated drone's laser is still the default.
    assert not (home / ".config" / "gcs" / "config.toml").exists() and load().laser == LaserConfig()
    # Again, with the baseline given: the values it replaces are the profile's.
    code, out, _ = calibrate(capsys, table_1_csv, "--source", "ardrone://192.168.1.1", "--baseline", "0.06",
                             "--json")
    result = json.loads(out)
    assert result["written_to"] == str(profile)
    assert result["previous"] == {"m_rad_per_px": laser.m_rad_per_px, "b_rad": laser.b_rad, "baseline_m": 0.05}
    assert load_drone_profile(Config(), "192.168.1.1")[0].laser.baseline_m == 0.06
    # Another drone's profile is another file.
    assert load_drone_profile(Config(), "10.0.0.7") == (Config(), None)


def test_a_profile_applies_over_the_config(tmp_path, home):
    config = tmp_path / "config.toml"
    config.write_text("[laser]\nmax_range_m = 4.0\nb_rad = 0.01\n\n[flow]\nmax_features_per_side = 90\n")
    profile = drone_profile_path("drone-7.local")
    profile.parent.mkdir(parents=True)
    profile.write_text("[laser]\nb_rad = -0.2\n")
    applied, path = load_drone_profile(load(config), "drone-7.local")
    assert path == profile
    assert (applied.laser.b_rad, applied.laser.max_range_m, applied.flow.max_features_per_side) == (-0.2, 4.0, 90)
    profile.write_text("[laser]\nb_radians = -0.2\n")
    with pytest.raises(ConfigError, match="b_radians"):
        load_drone_profile(Config(), "drone-7.local")


@pytest.mark.parametrize(
    "where, message",
    [
        ([], "which drone was this measured on?"),
        (["--source", "sim"], "belongs to a real drone"),
        (["--source", "recordings/corridor.mcap"], "belongs to a real drone"),
        (["--source", "ardrone://"], "needs a host"),
        (["--source", "ardrone://../../etc"], "cannot name a profile"),
        (["--source", "ardrone://a/b"], "cannot name a profile"),
    ],
    ids=["nowhere", "sim", "recording", "no-host", "dot-dot", "slash"],
)
def test_a_calibration_without_a_real_drone_or_a_file_is_refused(capsys, table_1_csv, home, where, message):
    code, out, err = calibrate(capsys, table_1_csv, *where)
    assert code == 2 and out == "" and message in err, err
    assert not home.exists()  # nothing written anywhere in the home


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
    config = tmp_path / "laser.toml"
    code, out, err = calibrate(capsys, path, "--output", config)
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
    for option in ("--config", "--output"):
        code, _, err = calibrate(capsys, table_1_csv, option, broken, *(["--no-write"] if option == "--config" else []))
        assert code == 2 and "not valid TOML" in err
        assert broken.read_text() == "[laser\n"
    code, _, err = calibrate(capsys, table_1_csv, "--output", table_1_csv / "laser.toml")  # a file as the folder
    assert code == 2 and "cannot write it" in err
