"""Reading a flight recording back: what it holds, and the drone's bytes decoded again.

A recording's raw channels are what the link received (:mod:`gcs.record.flight`); feeding them,
at their receive times, through the same :class:`~gcs.link.ardrone.decoder.ArDroneDecoder` that
decoded them in flight (:class:`RecordedDrone`) gives the very states, IMU samples and frames the
station had. Replays (:class:`gcs.record.replay.ReplayLink`) and the offline evaluation
(``gcs eval FILE``) both read recordings this way.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from gcs import config as gcs_config
from gcs.config import Config
from gcs.errors import ConfigError, RecordingError
from gcs.link.ardrone.decoder import ArDroneDecoder
from gcs.messages import Camera, DroneState, Frame, ImuSample
from gcs.record.flight import COMMANDS, LINK_EVENTS, RAW_NAVDATA, RAW_VIDEO
from gcs.record.mcapfile import McapContents, ReadStats, read_mcap

log = logging.getLogger(__name__)

RAW_TOPICS = (RAW_NAVDATA, RAW_VIDEO, LINK_EVENTS, COMMANDS)


@dataclasses.dataclass(frozen=True)
class RawEvent:
    """One thing the link saw, as recorded.

    Attributes:
        t_s: when it arrived: the station's wall clock [s since the Unix epoch].
        topic: one of :data:`RAW_TOPICS`.
        data: the bytes (navdata, video) or the JSON object (link events, commands).
    """

    t_s: float
    topic: str
    data: bytes | dict


@dataclasses.dataclass(frozen=True)
class RecordingInfo:
    """What a recording says about itself (a first pass over the file).

    Attributes:
        path: the file.
        source: what was recorded (``"sim"``, ``"ardrone://HOST"``).
        version: the station that recorded it.
        config: the config in force then, or ``None`` when it was not readable.
        target_corners_W: (N, 3) the known target's corners in W, or ``None``.
        truth_in_W: ``(R (3, 3), t (3,))`` taking the simulator's truth into W where the two
            differ (an evaluation that placed the drone's start), else ``None``.
        start_s, end_s: the first and last raw message's times [s, wall clock].
        counts: messages per topic.
        stats: the damage found (:class:`gcs.record.mcapfile.ReadStats`).
    """

    path: Path
    source: str
    version: str
    config: Config | None
    target_corners_W: np.ndarray | None
    truth_in_W: tuple[np.ndarray, np.ndarray] | None
    start_s: float
    end_s: float
    counts: dict[str, int]
    stats: ReadStats
    world: dict | None = None

    @property
    def duration_s(self) -> float:
        return max(0.0, self.end_s - self.start_s)

    @property
    def simulated(self) -> bool:
        return self.source == "sim"


def raw_events(path: str | Path, contents: McapContents | None = None) -> Iterator[RawEvent]:
    """The raw channels' messages in file order (receive order); the rest is passed over.

    Raises:
        RecordingError: not an MCAP file (damage inside one is counted in ``contents.stats``).
    """
    for message in read_mcap(path, contents):
        topic = message.channel.topic
        if topic not in RAW_TOPICS:
            continue
        t_s = message.log_time_ns * 1e-9
        if topic in (RAW_NAVDATA, RAW_VIDEO):
            yield RawEvent(t_s, topic, message.data)
            continue
        try:
            data = json.loads(message.data)
        except ValueError:
            contents.stats.skipped_bytes += len(message.data) if contents is not None else 0
            continue
        if isinstance(data, dict):
            yield RawEvent(t_s, topic, data)


def inspect_recording(path: str | Path) -> RecordingInfo:
    """Read the whole file once: its metadata, its time span, its counts and its damage.

    Raises:
        RecordingError: not an MCAP file, or one without a single drone message.
    """
    contents = McapContents()
    counts: dict[str, int] = {}
    start = end = None
    for event in raw_events(path, contents):
        counts[event.topic] = counts.get(event.topic, 0) + 1
        start = event.t_s if start is None else min(start, event.t_s)
        end = event.t_s if end is None else max(end, event.t_s)
    path = Path(path)
    if start is None:
        raise RecordingError(f"{path}: no drone data in it ({contents.stats.describe()})")
    meta = contents.metadata
    gcs_meta = meta.get("gcs", {})
    return RecordingInfo(
        path=path, source=gcs_meta.get("source", "unknown"), version=gcs_meta.get("version", "unknown"),
        config=_config(meta.get("config", {}).get("toml"), path), target_corners_W=_target(meta.get("target"), path),
        truth_in_W=_truth_in_W(meta.get("truth"), path), start_s=start, end_s=end, counts=counts,
        stats=contents.stats, world=_world(meta.get("world"), path))


def _world(meta: dict | None, path: Path) -> dict | None:
    if not meta or "json" not in meta:
        return None
    try:
        world = json.loads(meta["json"])
    except ValueError:
        world = None
    if not isinstance(world, dict) or not isinstance(world.get("world"), str):
        log.warning("%s: its 'world' metadata is not readable; the replay does not say which world it flew", path)
        return None
    return world


def _config(toml: str | None, path: Path) -> Config | None:
    if toml is None:
        return None
    try:
        return gcs_config.from_dict(tomllib.loads(toml), where=f"{path} (its config)")
    except (tomllib.TOMLDecodeError, ConfigError) as exc:
        log.warning("%s: its config is not readable (%s); using the current one", path, exc)
        return None


def _target(meta: dict | None, path: Path) -> np.ndarray | None:
    if not meta or "corners_W_m" not in meta:
        return None
    try:
        corners = np.array(json.loads(meta["corners_W_m"]), dtype=float)
    except (ValueError, TypeError):
        corners = None
    if corners is None or corners.ndim != 2 or corners.shape[1] != 3 or not np.all(np.isfinite(corners)):
        log.warning("%s: its target's corners are not readable; replaying without the target", path)
        return None
    return corners


def _truth_in_W(meta: dict | None, path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    if not meta:
        return None
    try:
        R = np.array(json.loads(meta["R_W_sim"]), dtype=float)
        t = np.array(json.loads(meta["t_W_sim_m"]), dtype=float)
    except (KeyError, ValueError, TypeError):
        R = t = None
    if R is None or R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise RecordingError(f"{path}: its 'truth' metadata is not a rotation and a translation")
    return R, t


class RecordedDrone:
    """The drone of a recording: raw events in, the decoded messages out, as the link had them.

    Args:
        full_navdata: how the link had configured the drone (the decoder holds frames back until
            the navdata clock is known with full navdata).
    """

    def __init__(self, full_navdata: bool = True) -> None:
        self.decoder = ArDroneDecoder(full_navdata=full_navdata)
        self.camera: Camera = "front"

    def feed(self, event: RawEvent) -> list[DroneState | ImuSample | Frame]:
        """The messages one raw event gives, in order."""
        if event.topic == RAW_NAVDATA:
            decoded = self.decoder.navdata(event.data, event.t_s)
            if decoded is None:
                return []
            return [decoded.state] if decoded.imu is None else [decoded.state, decoded.imu]
        if event.topic == RAW_VIDEO:
            return list(self.decoder.video(event.data, event.t_s, self.camera))
        if event.topic == LINK_EVENTS:
            name = str(event.data.get("event", ""))
            if name == "video_connected":
                self.decoder.new_video_stream()
            elif name == "navdata_silent":
                self.decoder.navdata_silent()
            elif name in ("camera:front", "camera:bottom"):
                self.camera = name.split(":", 1)[1]  # type: ignore[assignment]
        return []
