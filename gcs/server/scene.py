"""The station's 3D view (viser): the world grid, the drone and its camera, trajectories, the target.

The pipeline thread calls :meth:`Scene.update` on every frame. It only records the snapshot and the
trajectory positions it gives (a deque append: no viser call, no lock held, no wait). A publisher
thread drains them at most ``max_rate_hz`` times a second and pushes *changes* through the handles
it keeps: the drone's pose, the camera thumbnail, and the last chunk of each trajectory. The scene
is never rebuilt, so a push stays small however long the flight. Viser sends the pushes from its
own thread, and a newer update of a property replaces an older one still queued.

Frames: W is x forward, y left, z up (viser's default up); the drone's frame is B (FLU)
at ``q_WB``; the frustum is the camera C (OpenCV, as viser's frustums are) at ``R_BC`` in B.

Scene tree::

    /grid                          the floor, 1 m sections of 0.5 m cells
    /target/corners, /outline      the known target: inner corners and their outline
    /drone                         body frame B at the drone's pose
    /drone/camera                  camera frustum with the live image
    /<name>/line/<k>               chunk k of trajectory <name> (``TRAJECTORIES``)
    /ekf/map/{precise,rough,vague} the EKF's map features, binned by σ, coloured by confidence
                                   (a bin without features has no node)
    /ekf/covariance                ±3σ principal axes of the EKF's position covariance
    /drone/nav                     the autopilot's state, over the drone

The GUI has the layers' checkboxes and an "Autopilot" panel: the mode, the state, how long it has
been in it and why (:func:`nav_texts`), as the dashboard's status bar says it.

Each of ``/grid``, ``/target``, ``/drone/camera`` and ``/<name>`` is one layer with a checkbox;
the map and covariance sit under ``/ekf``, so the EKF toggle hides them with its trajectory.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar

import cv2
import numpy as np
import viser
from scipy.spatial import ConvexHull

from gcs.config import CameraConfig
from gcs.geometry import R_BC, euler_zyx_to_quat, rotation_to_quat
from gcs.messages import EkfSnapshot, Snapshot
from gcs.nav.autopilot import NavStatus
from gcs.server.security import is_loopback

log = logging.getLogger(__name__)

THUMBNAIL_WIDTH_PX = 160  # the frustum's image; height keeps the camera's aspect (90 for 640×360)
TRAJECTORY_MIN_STEP_M = 0.03  # a point closer than this to the previous one is not drawn
TRAJECTORY_MAX_POINTS = 5000  # past this, every other point is dropped
TRAJECTORY_CHUNK_SEGMENTS = 250  # segments per line node: a push resends one chunk, not the path
STOP_TIMEOUT_S = 1.0  # for the publisher to finish a push when the scene stops (a daemon thread)
PENDING_MAX = 1024  # updates held for the publisher (34 s at 30 fps) before the oldest drop
# EKF map features by positional σ [m]: (node name, upper bound, point size [m]).
MAP_SIGMA_BINS = (("map/precise", 0.05, 0.03), ("map/rough", 0.5, 0.06), ("map/vague", math.inf, 0.12))


# --------------------------------------------------------------------------------------------
# What is drawn, from a snapshot (pure)


@dataclass(frozen=True)
class TrajectorySpec:
    """One trajectory of the scene and the layer it makes.

    Attributes:
        label: the layer's checkbox label.
        color_rgb: the line's colour, 0–255 per channel.
        p_B_in_W_m: the body position (3,) [m] in W that a snapshot gives for this trajectory,
            or ``None`` when it gives none (no truth off the simulator, no dead reckoning while
            landed).
    """

    label: str
    color_rgb: tuple[int, int, int]
    p_B_in_W_m: Callable[[Snapshot], np.ndarray | None]


def truth_p_B_in_W_m(snapshot: Snapshot) -> np.ndarray | None:
    """The simulator's true body position (3,) [m] in W, ``None`` off the simulator."""
    state = snapshot.state
    return None if state is None or state.truth is None else state.truth.p_B_in_W_m


def dead_reckoning_p_B_in_W_m(snapshot: Snapshot) -> np.ndarray | None:
    """The IMU-only dead-reckoned body position (3,) [m] in W, ``None`` while landed."""
    estimate = snapshot.dead_reckoning
    return None if estimate is None else estimate.p_B_in_W_m


def ekf_p_B_in_W_m(snapshot: Snapshot) -> np.ndarray | None:
    """The EKF's body position (3,) [m] in W, ``None`` when the EKF is off."""
    return None if snapshot.ekf is None else snapshot.ekf.p_B_in_W_m


def map_point_clouds(ekf: EkfSnapshot) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """The EKF's map as point clouds binned by uncertainty: ``(name, points, colours, size)``.

    Viser draws one point size per cloud, so features are split into ``MAP_SIGMA_BINS`` by their
    positional σ (the vaguer, the bigger); colours go from red (confidence 0) to green (1).
    """
    points = np.asarray(ekf.features_W_m, dtype=np.float32).reshape(-1, 3)
    finite = np.all(np.isfinite(points), axis=1)
    confidence = np.clip(np.nan_to_num(np.asarray(ekf.feature_confidence, dtype=float)), 0.0, 1.0)
    colours = np.column_stack([255 * (1 - confidence), 60 + 170 * confidence, np.full(len(points), 40)])
    sigma = np.nan_to_num(np.asarray(ekf.feature_sigma_m, dtype=float), nan=np.inf)
    clouds = []
    lower = 0.0
    for name, upper, size in MAP_SIGMA_BINS:
        chosen = finite & (sigma >= lower) & (sigma < upper)
        clouds.append((name, points[chosen], colours[chosen].astype(np.uint8), size))
        lower = upper
    return clouds


def covariance_axes_W(p_B_in_W_m: np.ndarray, P_position: np.ndarray, n_sigma: float = 3.0) -> np.ndarray:
    """(3, 2, 3) line segments: the ±n σ principal axes of a position covariance at ``p_B_in_W_m``."""
    P = 0.5 * (np.asarray(P_position, dtype=float) + np.asarray(P_position, dtype=float).T)
    values, vectors = np.linalg.eigh(P)
    half = vectors * (n_sigma * np.sqrt(np.clip(values, 0.0, None)))  # columns: scaled axes
    p = np.asarray(p_B_in_W_m, dtype=float)
    return np.stack([np.stack([p - half[:, k], p + half[:, k]]) for k in range(3)]).astype(np.float32)


TRAJECTORIES: Mapping[str, TrajectorySpec] = MappingProxyType(
    {
        "truth": TrajectorySpec("truth", (30, 170, 60), truth_p_B_in_W_m),
        "imu": TrajectorySpec("IMU only", (235, 110, 20), dead_reckoning_p_B_in_W_m),
        "ekf": TrajectorySpec("EKF", (40, 90, 230), ekf_p_B_in_W_m),
    }
)


def drone_pose_W(snapshot: Snapshot) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The pose to draw the drone at: the truth, else the EKF, else dead reckoning, else the
    navdata attitude.

    Returns:
        ``(p_B_in_W_m, q_WB)``: (3,) position [m] or ``None`` when no source gives one (keep the
        drone where it was drawn), and (4,) wxyz orientation or ``None`` before any navdata.
    """
    state = snapshot.state
    if state is not None and state.truth is not None:
        return state.truth.p_B_in_W_m, state.truth.q_WB
    if snapshot.ekf is not None:
        return snapshot.ekf.p_B_in_W_m, snapshot.ekf.q_WB
    if snapshot.dead_reckoning is not None:
        return snapshot.dead_reckoning.p_B_in_W_m, snapshot.dead_reckoning.q_WB
    if state is not None:
        return None, euler_zyx_to_quat(state.roll_rad, state.pitch_rad, state.yaw_rad)
    return None, None


def camera_thumbnail_rgb(image_bgr: np.ndarray, width_px: int = THUMBNAIL_WIDTH_PX) -> np.ndarray:
    """The frame shrunk for the frustum.

    Args:
        image_bgr: (H, W, 3) uint8 BGR frame.
        width_px: thumbnail width; the height keeps the frame's aspect.

    Returns:
        (round(width_px·H/W), width_px, 3) uint8 RGB image (viser's channel order).
    """
    height_px = max(1, round(width_px * image_bgr.shape[0] / image_bgr.shape[1]))
    small = cv2.resize(image_bgr, (width_px, height_px), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(small, cv2.COLOR_BGR2RGB)


def camera_vertical_fov_rad(camera: CameraConfig) -> float:
    """Vertical field of view of the pinhole ``2·atan(h / 2fy)`` [rad] (viser's frustum fov)."""
    return 2.0 * math.atan(camera.height_px / (2.0 * camera.fy_px))


def target_outline_W(corners_W: np.ndarray) -> np.ndarray:
    """The outline of a planar target: the convex hull of its corners in their best-fit plane.

    Args:
        corners_W: (N, 3) corner positions [m] in W, N ≥ 3, not all on one line.

    Returns:
        (M, 2, 3) line segments [m] in W joining the hull's corners in turn.
    """
    centre_W = corners_W.mean(axis=0)
    _, _, vt = np.linalg.svd(corners_W - centre_W)
    in_plane = (corners_W - centre_W) @ vt[:2].T  # (N, 2) along the plane's two main directions
    ring = ConvexHull(in_plane).vertices  # counter-clockwise indices into corners_W
    return np.stack([corners_W[ring], corners_W[np.roll(ring, -1)]], axis=1)


class TrajectoryBuffer:
    """Positions of one trajectory, thinned and capped, and where they changed since last taken.

    A position is kept only when it lies ``min_step_m`` or more from the last kept one. Past
    ``max_points``, every other point is dropped before the new one is kept, so a long flight
    keeps its whole shape at half the density instead of losing its start.
    """

    def __init__(self, *, min_step_m: float = TRAJECTORY_MIN_STEP_M,
                 max_points: int = TRAJECTORY_MAX_POINTS) -> None:
        if max_points < 2:
            raise ValueError(f"a trajectory needs max_points >= 2, got {max_points}")
        self._min_step_m = min_step_m
        self._points_W_m = np.empty((max_points, 3))
        self._n = 0
        self._changed_from: int | None = None

    def __len__(self) -> int:
        return self._n

    def append(self, p_B_in_W_m: np.ndarray) -> None:
        """Keep ``p_B_in_W_m`` (3,) [m] if it moved far enough; a non-finite position is ignored."""
        p_B_in_W_m = np.asarray(p_B_in_W_m, dtype=float)
        if p_B_in_W_m.shape != (3,) or not np.all(np.isfinite(p_B_in_W_m)):
            return
        n = self._n
        if n and np.sum((p_B_in_W_m - self._points_W_m[n - 1]) ** 2) < self._min_step_m**2:
            return
        if n == len(self._points_W_m):
            kept = self._points_W_m[:n:2].copy()
            n = len(kept)
            self._points_W_m[:n] = kept
            self._changed_from = 0
        self._points_W_m[n] = p_B_in_W_m
        self._n = n + 1
        self._changed_from = n if self._changed_from is None else min(self._changed_from, n)

    def clear(self) -> None:
        """Forget every point."""
        self._n = 0
        self._changed_from = 0

    def points_W_m(self) -> np.ndarray:
        """(N, 3) the kept positions [m] in W, oldest first (a copy)."""
        return self._points_W_m[: self._n].copy()

    def take_changed_from(self) -> int | None:
        """Index of the first point changed since the last call, ``None`` when none did."""
        changed_from, self._changed_from = self._changed_from, None
        return changed_from


def segment_chunks(points_W_m: np.ndarray, changed_from: int,
                   chunk_segments: int = TRAJECTORY_CHUNK_SEGMENTS) -> tuple[int, list[np.ndarray]]:
    """The polyline's segments, in chunks, from the first chunk that point ``changed_from`` touches.

    Chunk k holds segments ``k·chunk_segments ...`` (segment i joins points i and i+1), so
    consecutive chunks share an end point.

    Args:
        points_W_m: (N, 3) polyline [m].
        changed_from: index of the first point that changed.
        chunk_segments: segments per chunk.

    Returns:
        ``(first, chunks)``: the index of the first chunk returned and the chunks from there to the
        end, each (S, 2, 3) float32 with 1 ≤ S ≤ chunk_segments. No chunk when N < 2.
    """
    first = max(changed_from - 1, 0) // chunk_segments
    tail = points_W_m[first * chunk_segments :]
    segments = np.stack([tail[:-1], tail[1:]], axis=1).astype(np.float32)
    return first, [segments[s : s + chunk_segments] for s in range(0, len(segments), chunk_segments)]


def nav_texts(status: NavStatus) -> tuple[str, str]:
    """The autopilot's status as the 3D view shows it: ``(label over the drone, panel markdown)``.

    Manual, the label says so and the panel gives the reason it is (the operator took over, the
    drone in emergency); autonomous, the state, its time and its reason, and what it commands."""
    if status.mode != "autonomous":
        return "manual", f"**manual**  \n{status.reason}"
    label = f"{status.state.value} ({status.state_s:.0f} s)"
    lines = [f"**autonomous** · {status.state.value} ({status.state_s:.0f} s)", status.reason]
    if math.isfinite(status.speed_set_mps):
        lines.append(f"speed set-point {status.speed_set_mps:.2f} m/s, yaw stick {status.yaw_command:+.2f}")
    return label, "  \n".join(lines)


# --------------------------------------------------------------------------------------------
# The viser side


class _LocalViserServer(viser.ViserServer):
    """A viser server that never opens viser's public share tunnel.

    Any page the operator's browser visits may open a WebSocket to localhost (WebSockets have no
    same-origin rule) and ask for a share URL, which would publish the view, camera images
    included, through viser's relay on the internet.
    """

    def request_share_url(self, verbose: bool = True) -> str | None:
        log.warning("3D view: a share URL was requested and refused; the view stays local")
        return None


class _TrajectoryLayer:
    """One trajectory's buffer and the line nodes that draw it, under its layer node ``/<name>``."""

    def __init__(self, api: viser.SceneApi, name: str, spec: TrajectorySpec) -> None:
        self.name = name
        self.spec = spec
        self.root = api.add_frame(f"/{name}", show_axes=False)
        self.buffer = TrajectoryBuffer()
        self._api = api
        self._chunks: list[viser.LineSegmentsHandle] = []

    def publish(self) -> None:
        """Push the chunks that changed since the last publish; drop the ones no longer needed."""
        changed_from = self.buffer.take_changed_from()
        if changed_from is None:
            return
        first, chunks = segment_chunks(self.buffer.points_W_m(), changed_from)
        for k, segments in enumerate(chunks, start=first):
            if k < len(self._chunks):
                self._chunks[k].points = segments
            else:
                self._chunks.append(self._api.add_line_segments(
                    f"/{self.name}/line/{k}", segments, self.spec.color_rgb,
                    thickness=3.0, thickness_units="screen"))
        for handle in self._chunks[first + len(chunks):]:
            handle.remove()
        del self._chunks[first + len(chunks):]

    def drawn_points_W_m(self) -> np.ndarray:
        """(N, 3) the polyline viser holds now [m] (read from the nodes' points)."""
        chunks = [handle.points for handle in list(self._chunks)]
        if not chunks:
            return np.empty((0, 3))
        segments = np.concatenate(chunks)
        return np.vstack([segments[:, 0], segments[-1:, 1]]).astype(float)


class Scene:
    """The 3D view: a viser server and the thread that keeps it up to date.

    Args:
        camera: the camera's intrinsics (the frustum's field of view and aspect).
        host: address to bind; loopback unless told otherwise (viser has no authentication).
        port: port to bind; 0 picks a free one. Viser moves to the next free port when this one
            is taken (a warning says so); :attr:`port` is the one bound.
        target_corners_W: (N, 3) the known target's corners [m] in W, or ``None`` for no target.
        max_rate_hz: most pushes to viser per second.
    """

    TRAJECTORIES: ClassVar[Mapping[str, TrajectorySpec]] = TRAJECTORIES

    def __init__(self, camera: CameraConfig, *, host: str = "127.0.0.1", port: int = 8080,
                 target_corners_W: np.ndarray | None = None, max_rate_hz: float = 10.0) -> None:
        if not max_rate_hz > 0:
            raise ValueError(f"max_rate_hz must be > 0, got {max_rate_hz}")
        if target_corners_W is not None:
            target_corners_W = np.asarray(target_corners_W, dtype=float)
            if target_corners_W.ndim != 2 or target_corners_W.shape[1] != 3 or len(target_corners_W) < 3:
                raise ValueError(f"target_corners_W must be (N >= 3, 3), got {target_corners_W.shape}")
        self._camera = camera
        self._host = host
        self._requested_port = port
        self._target_corners_W = target_corners_W
        self._period_s = 1.0 / max_rate_hz
        self._positions_of = tuple(spec.p_B_in_W_m for spec in self.TRAJECTORIES.values())
        # (position per trajectory) per update, or None for a reset; appended by update() and
        # reset(), drained by the publisher: a deque's append and popleft are thread-safe.
        self._pending: collections.deque[tuple[np.ndarray | None, ...] | None] = collections.deque(
            maxlen=PENDING_MAX)
        self._latest: Snapshot | None = None
        self._published: Snapshot | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: viser.ViserServer | None = None
        self._layers: dict[str, viser.GuiCheckboxHandle] = {}
        self._trajectories: dict[str, _TrajectoryLayer] = {}
        self._map_clouds: dict[str, viser.PointCloudHandle] = {}  # the map's bins that hold features
        self._nav: NavStatus | None = None  # the newest autopilot status (show_nav)
        self._nav_shown: tuple[str, str] | None = None  # the texts last pushed
        self.updates = 0
        self.publishes = 0
        self.last_publish_ms = math.nan

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    def start(self) -> None:
        """Start the viser server on host:port, build the scene and start the publisher."""
        if self._server is not None:
            raise RuntimeError("the scene is already started")
        if not is_loopback(self._host):
            log.warning("3D view bound to %s: viser has no authentication, whoever reaches it sees "
                        "the camera and the trajectories", self._host)
        self._server = _LocalViserServer(host=self._host, port=self._requested_port,
                                         label="gcs 3D view", verbose=False)
        if self._requested_port not in (0, self.port):
            log.warning("3D view: port %d is taken, bound %d instead", self._requested_port, self.port)
        self._build(self._server)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="scene-publisher", daemon=True)
        self._thread.start()
        log.info("3D view on http://%s:%d (≤ %.0f updates/s)", self._host, self.port, 1 / self._period_s)

    def stop(self) -> None:
        """Stop the publisher and the viser server; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=STOP_TIMEOUT_S)
            if self._thread.is_alive():
                log.warning("3D view: the publisher did not end within %.1f s", STOP_TIMEOUT_S)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    # ---------------------------------------------------------------------------------------
    # Called from the pipeline thread

    def update(self, snapshot: Snapshot) -> None:
        """Take the newest snapshot; cheap and never blocking (the publisher pushes it later)."""
        self._pending.append(tuple(position_of(snapshot) for position_of in self._positions_of))
        self._latest = snapshot
        self.updates += 1

    def reset(self) -> None:
        """Clear every trajectory (EKF reset, new flight), in order with the updates around it."""
        self._pending.append(None)

    def show_nav(self, status: NavStatus) -> None:
        """Take the autopilot's newest status (from the station's control timer; cheap, never
        blocking): the publisher shows it when its text changes, frames or not."""
        self._nav = status

    # ---------------------------------------------------------------------------------------
    # For the app, the tests and the layers added later

    def held(self) -> tuple[int, int]:
        """``(pending, points)``: updates waiting for the publisher, trajectory points kept (both
        bounded: ``PENDING_MAX``, ``TRAJECTORY_MAX_POINTS`` per trajectory)."""
        return len(self._pending), sum(len(layer.buffer) for layer in list(self._trajectories.values()))

    @property
    def port(self) -> int:
        """The port bound (the one requested before :meth:`start`)."""
        return self._requested_port if self._server is None else self._server.get_port()

    @property
    def server(self) -> viser.ViserServer | None:
        """The viser server while started (to add nodes under a layer, e.g. ``/ekf/map``)."""
        return self._server

    @property
    def layers(self) -> Mapping[str, viser.GuiCheckboxHandle]:
        """The layer checkboxes: ``grid``, ``camera``, ``target`` (with a target) and one per
        trajectory name; setting ``.value`` shows or hides the layer for every viewer."""
        return MappingProxyType(self._layers)

    def trajectory_points_W_m(self, name: str) -> np.ndarray:
        """(N, 3) the trajectory ``name`` as viser holds it now [m] in W."""
        return self._trajectories[name].drawn_points_W_m()

    # ---------------------------------------------------------------------------------------
    # Publisher thread

    def _build(self, server: viser.ViserServer) -> None:
        api = server.scene
        server.gui.configure_theme(show_share_button=False)
        server.initial_camera.position = (-2.5, 2.5, 2.5)
        server.initial_camera.look_at = (1.0, 0.0, 0.8)
        grid = api.add_grid("/grid", width=20.0, height=20.0, plane="xy", cell_size=0.5,
                            section_size=1.0)
        self._drone = api.add_frame("/drone", axes_length=0.25, axes_radius=0.012)
        self._frustum = api.add_camera_frustum(
            "/drone/camera", fov=camera_vertical_fov_rad(self._camera),
            aspect=self._camera.width_px / self._camera.height_px, scale=0.15, color=(60, 60, 60),
            format="jpeg", wxyz=rotation_to_quat(R_BC))
        self._trajectories = {name: _TrajectoryLayer(api, name, spec)
                              for name, spec in self.TRAJECTORIES.items()}
        self._map_clouds = {}
        layers: list[tuple[str, str, viser.SceneNodeHandle]] = [("grid", "grid", grid)]
        layers += [(name, layer.spec.label, layer.root) for name, layer in self._trajectories.items()]
        layers.append(("camera", "camera image", self._frustum))
        if self._target_corners_W is not None:
            layers.append(("target", "target", self._add_target(api, self._target_corners_W)))
        with server.gui.add_folder("Layers"):
            for key, label, node in layers:
                checkbox = server.gui.add_checkbox(label, initial_value=True)
                checkbox.on_update(lambda event, node=node: setattr(node, "visible", event.target.value))
                self._layers[key] = checkbox
        self._nav_shown = None
        self._add_nav_label(api, "manual")
        with server.gui.add_folder("Autopilot"):
            self._nav_panel = server.gui.add_markdown("**manual**")

    def _add_nav_label(self, api: viser.SceneApi, text: str) -> None:
        # A label's text is fixed once added: the same name added again replaces it.
        self._nav_label = api.add_label("/drone/nav", text, position=(0.0, 0.0, 0.3), anchor="bottom-center")

    @staticmethod
    def _add_target(api: viser.SceneApi, corners_W: np.ndarray) -> viser.SceneNodeHandle:
        root = api.add_frame("/target", show_axes=False)
        api.add_point_cloud("/target/corners", corners_W.astype(np.float32), (220, 30, 30),
                            point_size=0.02, point_shape="circle", precision="float32")
        api.add_line_segments("/target/outline", target_outline_W(corners_W), (220, 30, 30),
                              thickness=2.0, thickness_units="screen")
        return root

    def _run(self) -> None:
        # Waiting a full period between publishes keeps the rate ≤ max_rate_hz whatever a publish
        # costs; a failed publish is logged and the next one tries again.
        while not self._stop.wait(self._period_s):
            try:
                self._publish()
            except Exception:
                log.exception("3D view: publish failed")

    def _publish(self) -> None:
        started_s = time.perf_counter()
        drained = self._drain()
        snapshot = self._latest
        fresh = snapshot is not None and snapshot is not self._published
        nav = None if self._nav is None else nav_texts(self._nav)
        nav_changed = nav is not None and nav != self._nav_shown
        if not drained and not fresh and not nav_changed:
            return
        assert self._server is not None
        with self._server.atomic():
            for layer in self._trajectories.values():
                layer.publish()
            if fresh:
                self._publish_drone(snapshot)
                if snapshot.ekf is not None:
                    self._publish_ekf(snapshot.ekf)
            if nav_changed:
                label, self._nav_panel.content = nav
                self._add_nav_label(self._server.scene, label)
                self._nav_shown = nav
        self._published = snapshot
        self.publishes += 1
        self.last_publish_ms = (time.perf_counter() - started_s) * 1e3

    def _drain(self) -> bool:
        drained = False
        while True:
            try:
                positions = self._pending.popleft()
            except IndexError:
                return drained
            drained = True
            if positions is None:
                for layer in self._trajectories.values():
                    layer.buffer.clear()
                continue
            for layer, p_B_in_W_m in zip(self._trajectories.values(), positions):
                if p_B_in_W_m is not None:
                    layer.buffer.append(p_B_in_W_m)

    def _publish_ekf(self, ekf: EkfSnapshot) -> None:
        """The map and the pose covariance under ``/ekf`` (re-added: a few dozen points).

        A bin with no feature is not sent: its node is removed until features fall in it again
        (viser's client rejects a point cloud without points, "Invalid color buffer length, got 0").
        """
        api = self._server.scene
        for name, points, colours, size in map_point_clouds(ekf):
            if len(points):
                self._map_clouds[name] = api.add_point_cloud(
                    f"/ekf/{name}", points, colours, point_size=size, point_shape="circle", precision="float32")
            elif (cloud := self._map_clouds.pop(name, None)) is not None:
                cloud.remove()
        p = np.asarray(ekf.p_B_in_W_m, dtype=float)
        P = np.asarray(ekf.pose_covariance, dtype=float)[:3, :3]
        if np.all(np.isfinite(p)) and np.all(np.isfinite(P)):
            api.add_line_segments("/ekf/covariance", covariance_axes_W(p, P), (40, 90, 230),
                                  thickness=2.0, thickness_units="screen")

    def _publish_drone(self, snapshot: Snapshot) -> None:
        p_B_in_W_m, q_WB = drone_pose_W(snapshot)
        if p_B_in_W_m is not None and np.all(np.isfinite(p_B_in_W_m)):
            self._drone.position = np.asarray(p_B_in_W_m, dtype=float)
        if q_WB is not None and np.all(np.isfinite(q_WB)):
            self._drone.wxyz = np.asarray(q_WB, dtype=float)
        # The frustum is the front camera's (R_BC); a bottom-camera frame would be drawn wrong.
        if self._frustum.visible and snapshot.frame.camera == "front":
            self._frustum.image = camera_thumbnail_rgb(snapshot.frame.image)
