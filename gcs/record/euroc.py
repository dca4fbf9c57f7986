"""The EuRoC MAV dataset's ASL folder layout, read and written.

A dataset folder holds ``mav0/`` with one folder per sensor, each with a ``sensor.yaml`` and a
``data.csv`` whose first column is a timestamp in nanoseconds:

- ``cam0/``: ``#timestamp [ns],filename``, the images in ``cam0/data/``; its ``sensor.yaml`` has
  ``T_BS`` (4 × 4, row-major: the camera in the body frame), ``intrinsics`` (fu fv cu cv),
  ``distortion_model: radial-tangential`` with ``distortion_coefficients`` (k1 k2 p1 p2),
  ``resolution`` (width height) and ``rate_hz``;
- ``imu0/``: the timestamp, then the gyro x y z [rad/s], then the accelerometer x y z [m/s²], in
  the IMU's own frame; its ``sensor.yaml`` has ``T_BS`` and the noise densities and random walks;
- ``state_groundtruth_estimate0/`` (optional): the timestamp, the position [m], the quaternion
  w x y z of the body in the world, the velocity [m/s], the gyro's and the accelerometer's biases.

The real ``sensor.yaml`` files begin with OpenCV's ``%YAML:1.0`` line, which PyYAML refuses; it is
skipped. B here is the IMU's frame (EuRoC's body), so the camera's mount in the station's config
is the IMU's ``T_BS`` inverted times the camera's.

A dataset plays as the station's inputs (:meth:`EurocDataset.timeline`): at every IMU row a
:class:`DroneState` that says the drone flies (with the ground truth as its truth, where there is
one) and an :class:`ImuSample`; at every image a :class:`Frame`. A folder written by
``gcs export --euroc`` adds ``cam0/received.csv``, the drone-clock time of the last navdata the
station had when each frame arrived, so that a replay hands each frame over when the station did;
other readers ignore it.

Damaged rows (too few or unparsable columns, time going backwards) and missing images are
skipped and counted (:class:`EurocStats`), never fatal; a folder without the layout is a
:class:`~gcs.errors.RecordingError` naming what is missing.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gcs.config import CameraConfig, Config, ImuConfig
from gcs.errors import RecordingError
from gcs.messages import Camera, ChannelHealth, DroneState, FlightState, Frame, ImuSample, LinkHealth, SimTruth

CAM, IMU, TRUTH = "cam0", "imu0", "state_groundtruth_estimate0"
RECEIVED = "received.csv"  # our addition (module docstring)
MAX_YAML_BYTES = 1 << 20
STATE, SAMPLE, IMAGE = 0, 1, 2  # the order of items at one time: a state before its IMU sample, frames last


@dataclass
class EurocStats:
    """What reading a dataset skipped."""

    bad_rows: int = 0
    backwards_rows: int = 0
    missing_images: int = 0
    unreadable_images: int = 0

    def describe(self) -> str:
        parts = [f"{n} {what}" for n, what in ((self.bad_rows, "bad rows"), (self.backwards_rows, "rows back in time"),
                                             (self.missing_images, "missing images"),
                                             (self.unreadable_images, "unreadable images")) if n]
        return "intact" if not parts else "skipped " + ", ".join(parts)


@dataclass(frozen=True)
class Entry:
    """One step of a dataset's timeline: ``kind`` (:data:`STATE` and :data:`SAMPLE` come in pairs
    as one IMU row, :data:`IMAGE`) and its row."""

    t_s: float
    kind: int
    row: int


@dataclass
class EurocDataset:
    """A dataset folder, its calibration and its rows (times in seconds since the whole second
    before its first row).

    Attributes:
        root: the folder that holds ``mav0/``.
        camera: cam0 as the station's :class:`CameraConfig` (its mount relative to the IMU).
        imu_noise: the IMU's noise densities and random walks from its ``sensor.yaml`` (those it has).
        imu: (N, 7) rows: t [s], gyro x y z [rad/s], accel x y z [m/s²], in B (the IMU's frame).
        images: (M,) times [s] and their files.
        received_s: (M,) when the station handed each frame on (``received.csv``), else the times.
        truth: (K, 11) rows t, p xyz, q wxyz, v xyz, or ``None`` without ground truth.
        epoch_ns: the whole second [ns] before the first row; times are seconds after it.
    """

    root: Path
    camera: CameraConfig
    imu_noise: dict[str, float]
    imu: np.ndarray
    image_s: np.ndarray
    image_files: list[Path]
    received_s: np.ndarray
    truth: np.ndarray | None
    epoch_ns: int
    stats: EurocStats = field(default_factory=EurocStats)

    @property
    def duration_s(self) -> float:
        ends = [a[-1] for a in (self.imu[:, 0], self.image_s) if len(a)]
        return float(max(ends)) if ends else 0.0

    def config(self, base: Config) -> Config:
        """``base`` with this dataset's camera and IMU noise: what the filter must believe here."""
        return dataclasses.replace(base, camera=self.camera, imu=dataclasses.replace(base.imu, **self.imu_noise))

    def timeline(self, from_s: float = 0.0, until_s: float = math.inf) -> list[Entry]:
        """Every IMU row and image between the two times, in the order the station takes them."""
        entries = [Entry(float(t), SAMPLE, i) for i, t in enumerate(self.imu[:, 0]) if from_s <= t <= until_s]
        entries += [Entry(float(max(r, t)), IMAGE, i) for i, (t, r) in enumerate(zip(self.image_s, self.received_s))
                    if from_s <= t <= until_s]
        entries.sort(key=lambda e: (e.t_s, e.kind))
        return entries

    def items(self, entry: Entry) -> list[DroneState | ImuSample | Frame]:
        """The station's inputs of one entry; an image that cannot be read gives none (counted)."""
        if entry.kind == IMAGE:
            frame = self._frame(entry.row)
            return [] if frame is None else [frame]
        row = self.imu[entry.row]
        t = float(row[0])
        state = DroneState(t, FlightState.FLYING, math.nan, math.nan, math.nan, math.nan, math.nan,
                           np.full(3, math.nan), truth=self._truth_at(t))
        return [state, ImuSample(t, row[4:7].copy(), row[1:4].copy())]

    def _frame(self, row: int) -> Frame | None:
        path = self.image_files[row]
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            self.stats.unreadable_images += 1
            return None
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        elif image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        return Frame(float(self.image_s[row]), image, row)

    def _truth_at(self, t_s: float) -> SimTruth | None:
        """The ground-truth row at ``t_s`` (within 1 ms), as the station's truth."""
        if self.truth is None or not len(self.truth):
            return None
        i = int(np.searchsorted(self.truth[:, 0], t_s))
        best = min((j for j in (i - 1, i) if 0 <= j < len(self.truth)), key=lambda j: abs(self.truth[j, 0] - t_s))
        row = self.truth[best]
        if abs(row[0] - t_s) > 1e-3:
            return None
        return SimTruth(t_s, row[1:4].copy(), row[4:8].copy(), row[8:11].copy(), math.nan, False)


class EurocTape:
    """A dataset as a replay's tape (:class:`gcs.record.replay.Tape`): its timeline's entries,
    an image read off the event loop. No known target; the ground truth, where there is one,
    rides in the states as the simulator's does."""

    simulated = False
    target_corners_W = None
    world = None  # a dataset is a real drone's
    camera: Camera = "front"

    def __init__(self, dataset: EurocDataset) -> None:
        self.dataset = dataset
        self.name = str(dataset.root)
        self.duration_s = dataset.duration_s
        self._played = {"imu": 0, "frames": 0, "imu_t": -math.inf, "frame_t": -math.inf}
        self._state: DroneState | None = None

    @property
    def damage(self) -> str:
        return self.dataset.stats.describe()

    @property
    def state(self) -> DroneState | None:
        return self._state

    def config(self, base: Config) -> Config:
        return self.dataset.config(base)

    def steps(self, from_s: float) -> Iterator[tuple[float, bool, Callable[[], list]]]:
        for entry in self.dataset.timeline(from_s):
            yield entry.t_s, entry.kind == IMAGE, functools.partial(self._items, entry)

    def _items(self, entry: Entry) -> list:
        items = self.dataset.items(entry)
        played = self._played
        for item in items:
            if isinstance(item, DroneState):
                self._state = item
            elif isinstance(item, ImuSample):
                played["imu"] += 1
                played["imu_t"] = item.t_s
            else:
                played["frames"] += 1
                played["frame_t"] = item.t_s
        return items

    def health(self, position_s: float, frames_dropped: int) -> LinkHealth:
        played, stats = self._played, self.dataset.stats
        imu = ChannelHealth(max(0.0, position_s - played["imu_t"]), played["imu"], 0, stats.bad_rows)
        video = ChannelHealth(max(0.0, position_s - played["frame_t"]), played["frames"], 0,
                              stats.missing_images + stats.unreadable_images + frames_dropped)
        return LinkHealth(connected=imu.age_s < 1.0, navdata=imu, video=video, commands=ChannelHealth(),
                          checksum_failures=0)


# -------------------------------------------------------------------------------------------------
# Reading


def open_euroc(directory: str | Path) -> EurocDataset:
    """Read a dataset folder (``DIR`` or ``DIR/mav0``).

    Raises:
        RecordingError: no ``mav0``, no cam0 or imu0 with its ``sensor.yaml`` and ``data.csv``,
            a ``sensor.yaml`` without what it must say, or no IMU row at all.
    """
    root = Path(directory)
    mav0 = root if root.name == "mav0" else root / "mav0"
    if not mav0.is_dir():
        raise RecordingError(f"{root}: not a EuRoC dataset folder (no mav0/ in it)")
    stats = EurocStats()
    cam_yaml = read_sensor_yaml(mav0 / CAM / "sensor.yaml")
    imu_yaml = read_sensor_yaml(mav0 / IMU / "sensor.yaml")
    T_imu, T_cam = _matrix(imu_yaml, "T_BS", mav0 / IMU), _matrix(cam_yaml, "T_BS", mav0 / CAM)
    imu_ns, imu_values = _read_rows(mav0 / IMU / "data.csv", 6, stats)
    if not len(imu_ns):
        raise RecordingError(f"{mav0 / IMU / 'data.csv'}: no IMU rows")
    image_ns, names = _read_images(mav0 / CAM / "data.csv", stats)
    truth_ns, truth_values = (_read_rows(mav0 / TRUTH / "data.csv", 10, stats) if (mav0 / TRUTH / "data.csv").is_file()
                              else (np.zeros(0, dtype=np.int64), np.zeros((0, 10))))
    epoch = int(min(a[0] for a in (imu_ns, image_ns) if len(a))) // 1_000_000_000 * 1_000_000_000
    present = [(t, name) for t, name in zip(image_ns, names) if (mav0 / CAM / "data" / name).is_file()]
    stats.missing_images += len(image_ns) - len(present)
    image_s = np.array([(t - epoch) / 1e9 for t, _ in present])
    files = [mav0 / CAM / "data" / name for _, name in present]
    received = _read_received(mav0 / CAM / RECEIVED, {t: i for i, (t, _) in enumerate(present)}, epoch, image_s)
    imu = np.column_stack([(imu_ns - epoch) / 1e9, imu_values])  # B is the IMU's frame: as measured
    truth = None
    if len(truth_ns):
        q = truth_values[:, 3:7] / np.linalg.norm(truth_values[:, 3:7], axis=1, keepdims=True)
        truth = np.column_stack([(truth_ns - epoch) / 1e9, truth_values[:, 0:3], q, truth_values[:, 7:10]])
    return EurocDataset(root, _camera(cam_yaml, T_imu, T_cam, mav0 / CAM), _imu_noise(imu_yaml), imu, image_s, files,
                        received, truth, epoch, stats)


def read_sensor_yaml(path: Path) -> dict:
    """A ``sensor.yaml`` as a dict (OpenCV's ``%YAML`` directive line skipped)."""
    import yaml

    if not path.is_file():
        raise RecordingError(f"{path}: missing (every EuRoC sensor folder has a sensor.yaml)")
    if path.stat().st_size > MAX_YAML_BYTES:
        raise RecordingError(f"{path}: {path.stat().st_size} bytes, too big for a sensor.yaml")
    text = path.read_text(errors="replace")
    lines = [line for line in text.splitlines() if not line.startswith("%")]
    try:
        data = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as exc:
        raise RecordingError(f"{path}: not YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise RecordingError(f"{path}: expected a mapping of the sensor's fields")
    return data


def _matrix(data: dict, key: str, where: Path) -> np.ndarray:
    value = data.get(key)
    numbers = value.get("data") if isinstance(value, dict) else value
    try:
        T = np.array(numbers, dtype=float).reshape(4, 4)
    except (TypeError, ValueError):
        raise RecordingError(f"{where}/sensor.yaml: {key} must be a 4 × 4 matrix (16 numbers, row-major)") from None
    R = T[:3, :3]
    if not np.all(np.isfinite(T)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
        raise RecordingError(f"{where}/sensor.yaml: {key}'s rotation is not a rotation")
    return T


def _numbers(data: dict, key: str, n: int, where: Path) -> list[float]:
    try:
        values = [float(v) for v in data[key]]
    except (KeyError, TypeError, ValueError):
        raise RecordingError(f"{where}/sensor.yaml: {key} must be a list of {n} numbers") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise RecordingError(f"{where}/sensor.yaml: {key} must be a list of {n} numbers, got {data[key]!r}")
    return values


def _camera(data: dict, T_imu: np.ndarray, T_cam: np.ndarray, where: Path) -> CameraConfig:
    fx, fy, cx, cy = _numbers(data, "intrinsics", 4, where)
    width, height = (int(v) for v in _numbers(data, "resolution", 2, where))
    model = data.get("distortion_model", "radial-tangential")
    if model != "radial-tangential":
        raise RecordingError(f"{where}/sensor.yaml: distortion model {model!r}: only radial-tangential is supported")
    k1, k2, p1, p2 = _numbers(data, "distortion_coefficients", 4, where)
    rate = float(data.get("rate_hz", 20.0))
    T_BC = np.linalg.inv(T_imu) @ T_cam  # the camera in the IMU's frame, which is B
    R_BC = tuple(tuple(float(v) for v in row) for row in T_BC[:3, :3])
    return CameraConfig(width_px=width, height_px=height, fx_px=fx, fy_px=fy, cx_px=cx, cy_px=cy, k1=k1, k2=k2,
                        fps=rate, p1=p1, p2=p2, R_BC=R_BC, p_C_in_B_m=tuple(float(v) for v in T_BC[:3, 3]))


IMU_NOISE_KEYS = {"accelerometer_noise_density": "accel_noise_density", "gyroscope_noise_density": "gyro_noise_density",
                  "accelerometer_random_walk": "accel_bias_walk", "gyroscope_random_walk": "gyro_bias_walk",
                  "rate_hz": "rate_hz"}


def _imu_noise(data: dict) -> dict[str, float]:
    noise = {}
    for key, name in IMU_NOISE_KEYS.items():
        value = data.get(key)
        if isinstance(value, (int, float)) and math.isfinite(value) and value > 0:
            noise[name] = float(value)
    return noise


def _csv_rows(path: Path) -> Iterator[list[str]]:
    if not path.is_file():
        raise RecordingError(f"{path}: missing")
    with open(path, newline="", errors="replace") as f:
        for row in csv.reader(f):
            if row and not row[0].lstrip().startswith("#"):
                yield row


def _read_rows(path: Path, n: int, stats: EurocStats) -> tuple[np.ndarray, np.ndarray]:
    """A sensor's ``data.csv``: the timestamps [ns] and the first ``n`` numbers after each."""
    times: list[int] = []
    values: list[list[float]] = []
    for row in _csv_rows(path):
        try:
            t = int(row[0])
            numbers = [float(v) for v in row[1:n + 1]]
        except (ValueError, IndexError):
            stats.bad_rows += 1
            continue
        if len(numbers) < n or not all(math.isfinite(v) for v in numbers):
            stats.bad_rows += 1
        elif times and t <= times[-1]:
            stats.backwards_rows += 1
        else:
            times.append(t)
            values.append(numbers)
    return np.array(times, dtype=np.int64), np.array(values, dtype=float).reshape(-1, n)


def _read_images(path: Path, stats: EurocStats) -> tuple[list[int], list[str]]:
    times: list[int] = []
    names: list[str] = []
    for row in _csv_rows(path):
        name = row[1].strip() if len(row) > 1 else ""
        try:
            t = int(row[0])
        except ValueError:
            t = None
        if t is None or not name or os.path.basename(name) != name:  # a file in data/, nothing else
            stats.bad_rows += 1
        elif times and t <= times[-1]:
            stats.backwards_rows += 1
        else:
            times.append(t)
            names.append(name)
    return times, names


def _read_received(path: Path, rows: dict[int, int], epoch: int, image_s: np.ndarray) -> np.ndarray:
    received = image_s.copy()
    if not path.is_file():
        return received
    for row in _csv_rows(path):
        try:
            t, after = int(row[0]), int(row[1])
        except (ValueError, IndexError):
            continue  # an extra of ours: a bad row only means that frame plays at its capture time
        if t in rows:
            received[rows[t]] = (after - epoch) / 1e9
    return received


# -------------------------------------------------------------------------------------------------
# Writing


class EurocWriter:
    """Write the station's inputs as a dataset folder (``DIR/mav0/...``): grey PNG frames, the IMU
    in B (the IMU's ``T_BS`` is the identity), the truth as ground truth (no biases: zeros).

    Args:
        directory: the folder to write; it must not exist, or be empty.
        camera: the camera's calibration and mount, for cam0's ``sensor.yaml``.
        imu: the IMU's noise, for imu0's ``sensor.yaml``.

    Raises:
        RecordingError: the folder exists and is not empty, or cannot be written.
    """

    def __init__(self, directory: str | Path, camera: CameraConfig, imu: ImuConfig) -> None:
        self.root = Path(directory)
        if self.root.exists() and (not self.root.is_dir() or any(self.root.iterdir())):
            raise RecordingError(f"{self.root}: exists and is not an empty folder; name a new one")
        self._mav0 = self.root / "mav0"
        try:
            for sub in (CAM + "/data", IMU, TRUTH):
                (self._mav0 / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordingError(f"{self.root}: cannot write ({exc.strerror})") from None
        self._camera, self._imu_config = camera, imu
        self._files = {name: open(self._mav0 / name / "data.csv", "w", newline="") for name in (CAM, IMU, TRUTH)}
        self._received = open(self._mav0 / CAM / RECEIVED, "w", newline="")
        self._files[CAM].write("#timestamp [ns],filename\n")
        self._received.write("#timestamp [ns],after [ns]\n")
        self._files[IMU].write("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                               "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n")
        self._files[TRUTH].write("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                                 "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
                                 "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
                                 "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n")
        self.counts = {"frames": 0, "imu": 0, "truth": 0}
        self._last_imu_ns: int | None = None
        self._last_truth_ns: int | None = None

    def add(self, item: DroneState | ImuSample | Frame) -> None:
        """One input, in the order the station took it."""
        if isinstance(item, ImuSample):
            ns = _ns(item.t_s)
            if self._last_imu_ns is not None and ns <= self._last_imu_ns:
                return  # the dataset's rows go forward in time; the filter drops such a sample too
            self._last_imu_ns = ns
            self._files[IMU].write(_row(ns, [*item.gyro_rad_s, *item.accel_mps2]))
            self.counts["imu"] += 1
        elif isinstance(item, Frame):
            ns = _ns(item.t_s)
            name = f"{ns}.png"
            grey = item.image if item.image.ndim == 2 else cv2.cvtColor(item.image, cv2.COLOR_BGR2GRAY)
            if not cv2.imwrite(str(self._mav0 / CAM / "data" / name), grey):
                raise RecordingError(f"{self.root}: cannot write {name}")
            self._files[CAM].write(f"{ns},{name}\n")
            self._received.write(f"{ns},{self._last_imu_ns if self._last_imu_ns is not None else ns}\n")
            self.counts["frames"] += 1
        elif item.truth is not None:
            ns = _ns(item.t_s)
            if self._last_truth_ns is not None and ns <= self._last_truth_ns:
                return
            self._last_truth_ns = ns
            truth = item.truth
            self._files[TRUTH].write(_row(ns, [*truth.p_B_in_W_m, *truth.q_WB, *truth.v_B_in_W_mps, *[0.0] * 6]))
            self.counts["truth"] += 1

    def close(self) -> dict:
        """Write the ``sensor.yaml`` files and close; returns what was written."""
        for f in (*self._files.values(), self._received):
            f.close()
        cam = self._camera
        T_BC = np.eye(4)
        T_BC[:3, :3], T_BC[:3, 3] = np.array(cam.R_BC), np.array(cam.p_C_in_B_m)
        (self._mav0 / CAM / "sensor.yaml").write_text(
            "%YAML:1.0\n---\nsensor_type: camera\ncomment: gcs simulated AR.Drone 2.0 front camera (grey)\n"
            f"T_BS:\n  cols: 4\n  rows: 4\n  data: {_list(T_BC.ravel())}\n"
            f"rate_hz: {cam.fps!r}\nresolution: [{cam.width_px}, {cam.height_px}]\ncamera_model: pinhole\n"
            f"intrinsics: {_list([cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px])}\n"
            f"distortion_model: radial-tangential\ndistortion_coefficients: {_list([cam.k1, cam.k2, cam.p1, cam.p2])}\n")
        imu = self._imu_config
        (self._mav0 / IMU / "sensor.yaml").write_text(
            "%YAML:1.0\n---\nsensor_type: imu\ncomment: gcs simulated AR.Drone 2.0 IMU\n"
            f"T_BS:\n  cols: 4\n  rows: 4\n  data: {_list(np.eye(4).ravel())}\nrate_hz: {imu.rate_hz!r}\n"
            f"gyroscope_noise_density: {imu.gyro_noise_density!r}\ngyroscope_random_walk: {imu.gyro_bias_walk!r}\n"
            f"accelerometer_noise_density: {imu.accel_noise_density!r}\n"
            f"accelerometer_random_walk: {imu.accel_bias_walk!r}\n")
        (self._mav0 / TRUTH / "sensor.yaml").write_text(
            "%YAML:1.0\n---\nsensor_type: visual-inertial\ncomment: gcs simulator truth of the body (the IMU)\n"
            f"T_BS:\n  cols: 4\n  rows: 4\n  data: {_list(np.eye(4).ravel())}\n")
        return {"directory": str(self.root), **self.counts}


def _ns(t_s: float) -> int:
    return round(t_s * 1e9)


def _row(ns: int, values) -> str:
    return f"{ns}," + ",".join(repr(float(v)) for v in values) + "\n"


def _list(values) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


__all__ = ["Entry", "EurocDataset", "EurocStats", "EurocTape", "EurocWriter", "open_euroc", "read_sensor_yaml"]
