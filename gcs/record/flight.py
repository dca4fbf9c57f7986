"""Flight recordings: what goes into a station's MCAP file, and the recorder that writes it.

A recording keeps what the drone sent, as it arrived, so that a replay runs the real decoders on
it, and beside it what the station made of it, in Foxglove's own schemas, so that Foxglove (or
Lichtblick) shows the flight without gcs. Channels (all times are the station's wall clock, in
ns since the Unix epoch, when the bytes arrived):

============================  =========================  ====================================================
topic                         encoding / schema          what
============================  =========================  ====================================================
``/ardrone/navdata``          ``ardrone-navdata``        every navdata datagram from the drone, as received
``/ardrone/video``            ``ardrone-pave``           the video TCP stream's bytes (PaVE + H.264), as read
``/gcs/link``                 JSON ``gcs.LinkEvent``     a new video connection, a navdata silence
``/gcs/commands``             JSON ``gcs.Command``       every command sent: its name, arguments and source
``/camera/front``             ``foxglove.CompressedVideo``  one H.264 frame per message, Annex B, SPS and PPS
                                                         before every IDR, PaVE headers stripped
``/ekf/pose``                 ``foxglove.PoseInFrame``   the EKF's pose of B in W (frame ``world``)
``/tf``                       ``foxglove.FrameTransform``  ``world`` → ``drone``, from the EKF
``/ekf/map``                  ``foxglove.SceneUpdate``   the EKF's map features as spheres
``/sim/truth``                ``foxglove.PoseInFrame``   the simulator's true pose (simulated drones only)
``/vision/flow``              JSON ``gcs.Flow``          the flow balance of a frame
``/vision/laser``             JSON ``gcs.Laser``         the laser range finder on a frame
``/gcs/state``                JSON ``gcs.State``         flight state, battery, attitude, the EKF's phase
============================  =========================  ====================================================

Foxglove's schemas go in as protobuf (``foxglove-schemas-protobuf``): their JSON form carries
bytes as base64, a third more for the video, and protobuf is what Foxglove decodes fastest. Our
own small messages are JSON with a JSON schema. Metadata records: ``gcs`` (version, source, start
time, format version), ``config`` (the config in force, as TOML), ``target`` (the known
target's corners in W, JSON), when there is one, and ``world`` (which world a simulated drone
flew: ideal, or a real-drone plant's seed and draws, JSON), when known.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import queue
import threading
import time
from pathlib import Path

import numpy as np
import tomli_w
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2

from gcs import __version__
from gcs.config import Config
from gcs.errors import RecordingError
from gcs.link.ardrone.pave import PaveSplitter
from gcs.link.video import NalType, annexb_nal_units
from gcs.messages import Command, Snapshot
from gcs.record.mcapfile import McapWriter

log = logging.getLogger(__name__)

FORMAT_VERSION = "1"
FLUSH_S = 0.5  # a chunk is closed at least this often: a killed station loses at most this much
QUEUE_WARN = 10_000  # items waiting for the writer before it says the disk does not keep up

RAW_NAVDATA, RAW_VIDEO, LINK_EVENTS, COMMANDS = "/ardrone/navdata", "/ardrone/video", "/gcs/link", "/gcs/commands"
VIDEO, EKF_POSE, TF, MAP, TRUTH = "/camera/front", "/ekf/pose", "/tf", "/ekf/map", "/sim/truth"
FLOW, LASER, STATE, NAV = "/vision/flow", "/vision/laser", "/gcs/state", "/nav/status"
RAW_ENCODINGS = {RAW_NAVDATA: "ardrone-navdata", RAW_VIDEO: "ardrone-pave"}
PROTOBUF = {VIDEO: CompressedVideo, EKF_POSE: PoseInFrame, TF: FrameTransform, MAP: SceneUpdate, TRUTH: PoseInFrame}
_NUMBER = {"type": ["number", "null"]}
JSON_SCHEMAS = {
    LINK_EVENTS: ("gcs.LinkEvent", {"type": "object", "properties": {"event": {"type": "string"}}}),
    COMMANDS: ("gcs.Command", {"type": "object", "properties": {
        "command": {"type": "string"}, "args": {"type": "object"}, "source": {"type": "string"}}}),
    FLOW: ("gcs.Flow", {"type": "object", "properties": {k: _NUMBER for k in (
        "t_s", "sum_left", "sum_right", "omega", "confidence", "ttc_s", "features")}}),
    LASER: ("gcs.Laser", {"type": "object", "properties": {
        "t_s": _NUMBER, "valid": {"type": "boolean"}, "range_m": _NUMBER, "ttc_s": _NUMBER,
        "reason": {"type": "string"}}}),
    STATE: ("gcs.State", {"type": "object", "properties": {
        "t_s": _NUMBER, "flight_state": {"type": "string"}, "battery_percent": _NUMBER, "roll_rad": _NUMBER,
        "pitch_rad": _NUMBER, "yaw_rad": _NUMBER, "altitude_m": _NUMBER, "ekf_phase": {"type": "string"},
        "ekf_status": {"type": "string"}, "ekf_phase_reason": {"type": "string"}}}),
    NAV: ("gcs.NavStatus", {"type": "object", "properties": {
        "t_s": _NUMBER, "mode": {"type": "string"}, "state": {"type": "string"}, "reason": {"type": "string"},
        "previous": {"type": ["string", "null"]}, "state_s": _NUMBER, "yaw_command": _NUMBER,
        "speed_set_mps": _NUMBER, "transitions": {"type": "integer"}}}),
}
SOURCES = ("operator", "autopilot", "failsafe", "timer", "station")


def descriptor_set(message_class) -> bytes:
    """The serialized ``FileDescriptorSet`` of a protobuf message and every file it imports: the
    schema data MCAP wants for ``protobuf``."""
    files: dict[str, descriptor_pb2.FileDescriptorProto] = {}

    def add(file_descriptor) -> None:
        if file_descriptor.name in files:
            return
        for dependency in file_descriptor.dependencies:
            add(dependency)
        proto = descriptor_pb2.FileDescriptorProto()
        file_descriptor.CopyToProto(proto)
        files[file_descriptor.name] = proto

    add(message_class.DESCRIPTOR.file)
    return descriptor_pb2.FileDescriptorSet(file=list(files.values())).SerializeToString()


def _finite(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _stamp(message, t_ns: int) -> None:
    message.timestamp.seconds, message.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)


# ------------------------------------------------------------------------------------------------
# What the station made of a frame (pure: snapshot in, messages out)


def pose_message(p_B_in_W_m: np.ndarray, q_WB: np.ndarray, t_ns: int) -> PoseInFrame:
    message = PoseInFrame(frame_id="world")
    _stamp(message, t_ns)
    message.pose.position.x, message.pose.position.y, message.pose.position.z = map(float, p_B_in_W_m)
    q = message.pose.orientation
    q.w, q.x, q.y, q.z = map(float, q_WB)
    return message


def transform_message(p_B_in_W_m: np.ndarray, q_WB: np.ndarray, t_ns: int) -> FrameTransform:
    message = FrameTransform(parent_frame_id="world", child_frame_id="drone")
    _stamp(message, t_ns)
    message.translation.x, message.translation.y, message.translation.z = map(float, p_B_in_W_m)
    message.rotation.w, message.rotation.x, message.rotation.y, message.rotation.z = map(float, q_WB)
    return message


def map_message(points_W: np.ndarray, confidence: np.ndarray, sigma_m: np.ndarray, t_ns: int) -> SceneUpdate:
    """The map as one entity of spheres, sized by σ (at least 3 cm), red (confidence 0) to green (1)."""
    update = SceneUpdate()
    entity = update.entities.add(frame_id="world", id="ekf-map")
    _stamp(entity, t_ns)
    for point, c, sigma in zip(points_W, confidence, sigma_m, strict=True):
        if not np.all(np.isfinite(point)):
            continue
        sphere = entity.spheres.add()
        sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z = map(float, point)
        sphere.pose.orientation.w = 1.0
        size = float(np.clip(sigma if math.isfinite(sigma) else 0.1, 0.03, 0.3))
        sphere.size.x = sphere.size.y = sphere.size.z = size
        c = float(np.clip(c, 0.0, 1.0))
        sphere.color.r, sphere.color.g, sphere.color.b, sphere.color.a = 1.0 - c, 0.3 + 0.7 * c, 0.15, 1.0
    return update


def snapshot_messages(snapshot: Snapshot, t_ns: int) -> list[tuple[str, object]]:
    """What a recording keeps of a frame's snapshot: (topic, protobuf message or JSON-able dict)."""
    out: list[tuple[str, object]] = []
    flow, laser, state, ekf = snapshot.flow, snapshot.laser, snapshot.state, snapshot.ekf
    out.append((FLOW, {"t_s": snapshot.t_s, "sum_left": flow.sum_left, "sum_right": flow.sum_right,
                       "omega": flow.omega, "confidence": flow.confidence,
                       "ttc_s": _finite(flow.ttc_s), "features": len(flow.points_left) + len(flow.points_right)}))
    out.append((LASER, {"t_s": snapshot.t_s, "valid": laser.valid, "range_m": _finite(laser.range_m),
                        "ttc_s": _finite(laser.ttc_s), "reason": laser.reason}))
    if state is not None:
        out.append((STATE, {
            "t_s": state.t_s, "flight_state": state.flight_state.value, "battery_percent": _finite(state.battery_percent),
            "roll_rad": _finite(state.roll_rad), "pitch_rad": _finite(state.pitch_rad), "yaw_rad": _finite(state.yaw_rad),
            "altitude_m": _finite(state.altitude_m), "ekf_phase": "" if ekf is None else ekf.phase.value,
            "ekf_status": "" if ekf is None else ekf.status, "ekf_phase_reason": "" if ekf is None else ekf.phase_reason}))
        if state.truth is not None:
            out.append((TRUTH, pose_message(state.truth.p_B_in_W_m, state.truth.q_WB, t_ns)))
    if ekf is not None and np.all(np.isfinite(ekf.p_B_in_W_m)) and np.all(np.isfinite(ekf.q_WB)):
        out.append((EKF_POSE, pose_message(ekf.p_B_in_W_m, ekf.q_WB, t_ns)))
        out.append((TF, transform_message(ekf.p_B_in_W_m, ekf.q_WB, t_ns)))
        out.append((MAP, map_message(ekf.features_W_m, ekf.feature_confidence, ekf.feature_sigma_m, t_ns)))
    return out


class VideoFrames:
    """Turns the raw video stream into ``foxglove.CompressedVideo`` frames: PaVE headers off, one
    frame per message, nothing before the first IDR, the last SPS and PPS put before any IDR that
    comes without them."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """A new connection: the stream restarts (on an IDR)."""
        self._splitter = PaveSplitter()
        self._parameter_sets: dict[int, bytes] = {}
        self._started = False

    def feed(self, data: bytes, t_ns: int) -> list[CompressedVideo]:
        frames = []
        for packet in self._splitter.feed(data):
            payload = packet.payload
            units = annexb_nal_units(payload)
            types = {nal_type for nal_type, _, _ in units}
            for nal_type, start, end in units:
                if nal_type in (NalType.SPS, NalType.PPS):
                    self._parameter_sets[nal_type] = payload[start:end]
            if NalType.IDR in types:
                missing = [self._parameter_sets.get(k, b"") for k in (NalType.SPS, NalType.PPS) if k not in types]
                payload = b"".join(missing) + payload
                self._started = True
            if not self._started or not types & {NalType.IDR, NalType.SLICE}:
                continue  # joined mid-GOP, or parameter sets alone
            frame = CompressedVideo(frame_id="camera_front", data=payload, format="h264")
            _stamp(frame, t_ns)
            frames.append(frame)
        return frames


# ------------------------------------------------------------------------------------------------
# The recorder


@dataclasses.dataclass
class RecorderStats:
    """Counters of a recording so far."""

    messages: int = 0
    bytes_in: int = 0  # raw bytes from the drone
    queued: int = 0  # waiting for the writer thread
    flushes: int = 0


class FlightRecorder:
    """Writes one flight recording (module docstring) from a thread of its own.

    Every ``record_*`` method is cheap and thread-safe (the event loop and the pipeline threads
    call them): it stamps the item and queues it; the writer thread converts, writes and closes a
    chunk at least every ``FLUSH_S``. Nothing is dropped: a queue that grows says so in the log.

    Args:
        path: the file to write (its folder is made; an existing file is an error).
        source: what is being recorded, for the metadata (``"sim"``, ``"ardrone://HOST"``).
        config: the config in force, kept as TOML.
        target_corners_W: (N, 3) the known target's corners in W, or ``None``.
        clock: the monotonic clock the link's receive times are on (mapped to wall time here).
        truth_in_W: ``(R, t)`` taking the simulator's frame into W, where they differ (an
            evaluation that placed the drone's start), kept as metadata ``truth`` for scoring.
        world: which world a simulated drone flew (``{"world": "ideal"}`` or a plant's seed and
            draws), kept as metadata ``world``; ``None``: not said.
    """

    def __init__(self, path: str | Path, *, source: str, config: Config, target_corners_W: np.ndarray | None,
                 clock=time.monotonic, truth_in_W: tuple[np.ndarray, np.ndarray] | None = None,
                 world: dict | None = None) -> None:
        self.path = Path(path)
        self._world = world
        self._source = source
        self._config = config
        self._target = target_corners_W
        self._truth_in_W = truth_in_W
        self._clock = clock
        self._wall_offset_ns = time.time_ns() - int(clock() * 1e9)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._file = None
        self._writer: McapWriter | None = None
        self._channels: dict[str, int] = {}
        self._video = VideoFrames()
        self.stats = RecorderStats()
        self.started_ns: int | None = None
        self.error: str | None = None

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    def start(self) -> None:
        """Create the file, write its metadata, start the writer thread.

        Raises:
            RecordingError: the file exists or cannot be created.
        """
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "xb")
        except OSError as exc:
            raise RecordingError(f"cannot record to {self.path}: {exc.strerror or exc}") from None
        self._writer = McapWriter(self._file, profile="", library=f"gcs {__version__}")
        self._register_channels()
        self.started_ns = time.time_ns()
        self._writer.add_metadata("gcs", {"version": __version__, "source": self._source, "format": FORMAT_VERSION,
                                          "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        self._writer.add_metadata("config", {"toml": tomli_w.dumps(dataclasses.asdict(self._config))})
        if self._target is not None:
            self._writer.add_metadata("target", {"corners_W_m": json.dumps(np.asarray(self._target).tolist())})
        if self._truth_in_W is not None:
            R, t = self._truth_in_W
            self._writer.add_metadata("truth", {"R_W_sim": json.dumps(np.asarray(R).tolist()),
                                                "t_W_sim_m": json.dumps(np.asarray(t).tolist())})
        if self._world is not None:
            self._writer.add_metadata("world", {"json": json.dumps(self._world)})
        self._writer.flush()
        self._thread = threading.Thread(target=self._run, name="gcs-recorder", daemon=True)
        self._thread.start()
        log.info("recording to %s", self.path)

    def stop(self, timeout_s: float | None = None) -> None:
        """Write what is queued, the summary and the footer; close the file.

        Args:
            timeout_s: wait at most this long for the queue to be written; past it the file is
                left as a crash leaves it (readable, ``gcs record repair`` completes it) and the
                writer thread, a daemon, goes on until the process ends. ``None``: no limit.
        """
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("recording %s: %d items still queued after %.1f s; left unfinished (gcs record repair "
                        "completes it)", self.path, self.stats.queued, timeout_s)
            self.error = f"not finished: {self.stats.queued} items were still queued when the station stopped"
            self._thread = None
            return
        self._thread = None
        try:
            self._writer.finish()
        except OSError as exc:
            self.error = f"finishing {self.path}: {exc}"
            log.error("recording: %s", self.error)
        self._file.close()
        log.info("recording %s closed: %d messages", self.path, self.stats.messages)

    @property
    def recording(self) -> bool:
        return self._thread is not None

    # ---------------------------------------------------------------------------------------
    # Inputs (any thread)

    def navdata(self, data: bytes, received_s: float) -> None:
        """A navdata datagram from the drone, received at ``received_s`` (the link's clock)."""
        self._put(RAW_NAVDATA, received_s, data)

    def video(self, data: bytes, received_s: float) -> None:
        """Bytes of the video stream, read at ``received_s``."""
        self._put(RAW_VIDEO, received_s, data)

    def link_event(self, event: str, received_s: float) -> None:
        """``"video_connected"`` (a new stream starts) or ``"navdata_silent"`` (the link heard nothing)."""
        self._put(LINK_EVENTS, received_s, {"event": event})

    def command_message(self, command: Command, source: str) -> None:
        """A command sent now, by ``source`` (one of :data:`SOURCES`)."""
        fields = dataclasses.asdict(command)
        self._put(COMMANDS, self._clock(), {"command": type(command).__name__, "args": fields, "source": source})

    def nav_status(self, status) -> None:
        """The autopilot's status (a :class:`gcs.nav.autopilot.NavStatus`): each change of state
        with its reason, and the control ticks between at the rate the caller chooses."""
        self._put(NAV, self._clock(), {
            "t_s": status.t_s, "mode": status.mode, "state": status.state.value, "reason": status.reason,
            "previous": None if status.previous is None else status.previous.value, "state_s": status.state_s,
            "yaw_command": _finite(status.yaw_command), "speed_set_mps": _finite(status.speed_set_mps),
            "transitions": status.transitions})

    def snapshot(self, snapshot: Snapshot) -> None:
        """A frame through the estimators (a pipeline sink): stamped with the frame's receive time."""
        self._put(None, snapshot.frame.received_s, snapshot)

    def _put(self, topic: str | None, received_s: float, item) -> None:
        if self._thread is None:
            return
        self.stats.queued += 1
        self._queue.put((topic, self._wall_offset_ns + int(received_s * 1e9), item))

    # ---------------------------------------------------------------------------------------
    # The writer thread

    def _register_channels(self) -> None:
        w = self._writer
        for topic, encoding in RAW_ENCODINGS.items():
            self._channels[topic] = w.add_channel(topic, encoding)
        schema_ids: dict[str, int] = {}  # one schema per message type, shared by its topics
        for topic, message_class in PROTOBUF.items():
            name = message_class.DESCRIPTOR.full_name
            if name not in schema_ids:
                schema_ids[name] = w.add_schema(name, "protobuf", descriptor_set(message_class))
            self._channels[topic] = w.add_channel(topic, "protobuf", schema_ids[name])
        for topic, (name, schema) in JSON_SCHEMAS.items():
            schema_id = w.add_schema(name, "jsonschema", json.dumps(schema).encode())
            self._channels[topic] = w.add_channel(topic, "json", schema_id)

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=FLUSH_S)
            except queue.Empty:
                item = ()
            if item is None:
                break
            if item:
                self.stats.queued -= 1
                try:
                    self._write(*item)
                except OSError as exc:
                    self.error = f"writing {self.path}: {exc}"
                    log.error("recording stopped: %s", self.error)
                    break
                except Exception:
                    log.exception("recording: an item could not be written")
            if time.monotonic() - last_flush >= FLUSH_S:
                try:
                    self._writer.flush()
                except OSError as exc:
                    self.error = f"writing {self.path}: {exc}"
                    log.error("recording stopped: %s", self.error)
                    break
                self.stats.flushes += 1
                last_flush = time.monotonic()
                if self.stats.queued > QUEUE_WARN:
                    log.warning("recording: %d items waiting, the disk does not keep up", self.stats.queued)

    def _write(self, topic: str | None, t_ns: int, item) -> None:
        if topic is None:
            for derived_topic, message in snapshot_messages(item, t_ns):
                self._emit(derived_topic, t_ns, message)
            return
        if topic in RAW_ENCODINGS:
            self.stats.bytes_in += len(item)
            self._emit(topic, t_ns, item)
            if topic == RAW_VIDEO:
                for frame in self._video.feed(item, t_ns):
                    self._emit(VIDEO, t_ns, frame)
            return
        if topic == LINK_EVENTS and item["event"] == "video_connected":
            self._video.reset()
        self._emit(topic, t_ns, item)

    def _emit(self, topic: str, t_ns: int, message) -> None:
        if isinstance(message, (bytes, bytearray)):
            data = bytes(message)
        elif isinstance(message, dict):
            data = json.dumps(message, allow_nan=False).encode()
        else:
            data = message.SerializeToString()
        self._writer.add_message(self._channels[topic], t_ns, data)
        self.stats.messages += 1
