"""The EuRoC MAV dataset layout: a simulated flight written by ``gcs export --euroc`` and read
back gives the station the same inputs and the flight's own figures; damaged folders give clear
errors or counted skips; ``gcs replay --euroc`` plays one through a real station."""

from __future__ import annotations

import json
import shutil

import cv2
import httpx
import numpy as np
import pytest

from gcs.cli import main
from gcs.config import Config
from gcs.errors import RecordingError
from gcs.eval.euroc import evaluate_euroc, export_recording
from gcs.eval.offline import evaluate_recording
from gcs.eval.run import fly
from gcs.eval.scoring import report
from gcs.eval.station import ServeProcess
from gcs.messages import DroneState, Frame, ImuSample
from gcs.record.euroc import open_euroc, read_sensor_yaml
from gcs.record.recording import RecordedDrone, raw_events
from gcs.slam.lifecycle import AIRBORNE
from tests.server.conftest import wait_until

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A 6 s corridor flight without the known target, recorded, and its export."""
    root = tmp_path_factory.mktemp("euroc")
    recording = root / "corridor.mcap"
    fly(Config(), "corridor", 0, 6.0, place_start=False, target=False, record=recording)
    written = export_recording(recording, root / "dataset")
    return recording, root / "dataset", written


def _recorded_inputs(recording) -> list:
    drone, airborne, items = RecordedDrone(), False, []
    for event in raw_events(recording):
        for item in drone.feed(event):
            airborne = airborne or (isinstance(item, DroneState) and item.flight_state in AIRBORNE)
            if airborne:
                items.append(item)
    return items


def test_the_export_gives_back_the_inputs_the_station_had(flight):
    recording, directory, written = flight
    dataset = open_euroc(directory)
    played = [item for entry in dataset.timeline() for item in dataset.items(entry)]
    recorded = _recorded_inputs(recording)
    assert written["frames"] > 150 and written["imu"] > 1000 and dataset.stats.describe() == "intact"
    assert [type(i) for i in played] == [type(i) for i in recorded]  # the same order, state before sample
    for a, b in zip(played, recorded):
        assert a.t_s == pytest.approx(b.t_s, abs=1e-9)
        if isinstance(a, ImuSample):
            assert np.array_equal(a.accel_mps2, b.accel_mps2) and np.array_equal(a.gyro_rad_s, b.gyro_rad_s)
        elif isinstance(a, Frame):
            assert np.array_equal(a.image, cv2.cvtColor(cv2.cvtColor(b.image, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR))
        elif b.truth is not None:
            assert np.array_equal(a.truth.p_B_in_W_m, b.truth.p_B_in_W_m)
    assert dataset.config(Config()) == Config()  # the sensor.yaml files say what the config said


def test_the_round_trip_gives_the_flights_figures(flight):
    recording, directory, _ = flight
    original, _, _ = evaluate_recording(recording)
    replayed, figures, _ = evaluate_euroc(directory, Config())
    assert figures["errors"] == 0 and len(replayed.t_s) == len(original.t_s)
    np.testing.assert_allclose(replayed.t_s, original.t_s, atol=1e-9)
    # Times differ in the last bit (nanoseconds in the files), which may flip a feature's fate:
    # sub-millimetre, not more.
    np.testing.assert_allclose(replayed.ekf.p_B_in_W_m, original.ekf.p_B_in_W_m, atol=2e-3)
    a, b = report(original)["ekf"], report(replayed)["ekf"]
    assert b["ate_rmse_sim3_m"] == pytest.approx(a["ate_rmse_sim3_m"], abs=5e-4)
    assert b["sim3_scale"] == pytest.approx(a["sim3_scale"], abs=2e-3)
    assert b["ate_rmse_m"] == pytest.approx(a["ate_rmse_m"], abs=3e-3)  # aligned at the first frame, not at W's
    assert b["restarts"] == a["restarts"] and replayed.start == "aligned at the first frame"


def test_eval_and_export_on_the_command_line(flight, tmp_path, capsys):
    recording, directory, _ = flight
    assert main(["eval", "--euroc", str(directory), "--duration", "3", "--json"]) == 0
    out = capsys.readouterr()
    result = json.loads(out.out)
    assert result["evaluated_s"] == 3.0 and result["report"]["ekf"]["sim3_scale"] is not None
    assert "100 %" in out.err
    assert main(["export", "--euroc", str(directory), str(recording)]) == 2  # never over a dataset
    assert "not an empty folder" in capsys.readouterr().err
    assert main(["eval", "--euroc", str(tmp_path)]) == 2
    assert "no mav0/" in capsys.readouterr().err


def test_a_real_datasets_sensor_yaml_with_its_opencv_directive(tmp_path):
    # EuRoC's own imu0/sensor.yaml, as the dataset ships it.
    path = tmp_path / "sensor.yaml"
    path.write_text(
        "%YAML:1.0\n---\n# General sensor definitions.\nsensor_type: imu\ncomment: VI-Sensor IMU (ADIS16448)\n\n"
        "# Sensor extrinsics wrt. the body-frame.\nT_BS:\n  cols: 4\n  rows: 4\n"
        "  data: [1.0, 0.0, 0.0, 0.0,\n         0.0, 1.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,\n"
        "         0.0, 0.0, 0.0, 1.0]\nrate_hz: 200\n\n# inertial sensor noise model parameters (static)\n"
        "gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro \"white noise\" )\n"
        "gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )\n"
        "accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]   ( accel \"white noise\" )\n"
        "accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )\n")
    data = read_sensor_yaml(path)
    assert data["T_BS"]["data"][0] == 1.0 and data["gyroscope_noise_density"] == pytest.approx(1.6968e-4)


def _damaged(flight, tmp_path):
    directory = tmp_path / "copy"
    shutil.copytree(flight[1], directory)
    return directory, directory / "mav0"


@pytest.mark.parametrize(("damage", "message"), [
    (lambda m: (m / "imu0" / "sensor.yaml").unlink(), "imu0/sensor.yaml: missing"),
    (lambda m: (m / "cam0" / "data.csv").unlink(), "cam0/data.csv: missing"),
    (lambda m: (m / "cam0" / "sensor.yaml").write_text("%YAML:1.0\nT_BS: [1, 2, 3]\n"), "T_BS must be a 4 × 4 matrix"),
    (lambda m: (m / "cam0" / "sensor.yaml").write_text("T_BS: {data: [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}\n"
                                                       "intrinsics: [1, 2]\n"), "intrinsics must be a list of 4"),
    (lambda m: (m / "cam0" / "sensor.yaml").write_text("T_BS: {data: [2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}\n"),
     "rotation is not a rotation"),
    (lambda m: (m / "imu0" / "sensor.yaml").write_text("a: [unclosed\n"), "not YAML"),
    (lambda m: (m / "imu0" / "sensor.yaml").write_bytes(b"x" * (2 << 20)), "too big"),
    (lambda m: (m / "imu0" / "data.csv").write_text("#timestamp\n"), "no IMU rows"),
])
def test_a_broken_dataset_says_what_is_wrong(flight, tmp_path, damage, message):
    directory, mav0 = _damaged(flight, tmp_path)
    damage(mav0)
    with pytest.raises(RecordingError, match=message):
        open_euroc(directory)


def test_damaged_rows_and_images_are_skipped_and_counted(flight, tmp_path):
    directory, mav0 = _damaged(flight, tmp_path)
    imu = (mav0 / "imu0" / "data.csv").read_text().splitlines()
    imu[5] = "garbage,1,2"  # unparsable
    imu[6] = imu[6].rsplit(",", 2)[0]  # two columns short
    imu.insert(8, imu[3])  # back in time
    (mav0 / "imu0" / "data.csv").write_text("\n".join(imu) + "\n")
    images = sorted((mav0 / "cam0" / "data").iterdir())
    images[3].unlink()
    images[4].write_bytes(b"\x89PNG not really")
    with open(mav0 / "cam0" / "data.csv", "a") as f:
        f.write("99999999999,../../etc/passwd\n")  # a file outside data/
    dataset = open_euroc(directory)
    assert (dataset.stats.bad_rows, dataset.stats.backwards_rows, dataset.stats.missing_images) == (3, 1, 1)
    run, figures, _ = evaluate_euroc(directory, Config(), duration_s=2.0)
    assert dataset.stats.unreadable_images == 0 and "1 unreadable images" in figures["damage"]
    assert run is not None and figures["errors"] == 0


def test_a_dataset_replays_through_a_real_station(flight):
    with ServeProcess(source=f"euroc:{flight[1]}") as station, \
            httpx.Client(base_url=station.base_url, timeout=5) as api:
        wait_until(lambda: api.get("/api/status").json()["replay"]["position_s"] > 2.0, 15.0, "2 s replayed")
        status = api.get("/api/status").json()
        assert status["simulated"] is False and status["replay"]["duration_s"] == pytest.approx(6.0, abs=0.1)
        assert api.post("/api/commands/takeoff").status_code == 409
        assert api.post("/api/replay/seek", json={"t_s": 1.0}).json()["note"].startswith("moved to 1.0 s")
        wait_until(lambda: api.get("/api/status").json()["counters"]["frames_processed"] > 30, 15.0, "frames")
