"""The 3D view: a real viser server on a free loopback port, fed synthetic snapshots."""

from __future__ import annotations

import math
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from gcs.config import CameraConfig
from gcs.geometry import euler_zyx_to_quat, quat_to_rotation
from gcs.messages import Snapshot
from gcs.nav.autopilot import NavState, NavStatus
from gcs.server.scene import (
    PENDING_MAX,
    Scene,
    TrajectoryBuffer,
    camera_thumbnail_rgb,
    camera_vertical_fov_rad,
    drone_pose_W,
    nav_texts,
    segment_chunks,
    target_outline_W,
)
from tests.server.snapshots import circle_pose, flight, make_snapshot, target_grid_W

RATE_HZ = 10.0


def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
    """Poll until ``predicate()`` holds; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"not true after {timeout_s} s: {predicate.__doc__ or predicate}")
        time.sleep(0.02)


def wait_drawn(scene: Scene, snapshot: Snapshot) -> None:
    """Wait until the drone is drawn at ``snapshot``'s position.

    One publish takes every update queued before the latest snapshot and then draws that
    snapshot, so the trajectories hold all of them too.
    """
    p_B_in_W_m, _ = drone_pose_W(snapshot)

    def drawn() -> bool:
        """the drone drawn at the last snapshot's position"""
        return bool(np.allclose(handle(scene, "/drone").position, p_B_in_W_m, atol=1e-9))

    wait_for(drawn)


def node_count(scene: Scene) -> int:
    # viser has no public count of scene nodes; its node registry is the truth.
    assert scene.server is not None
    return len(scene.server.scene._handle_from_node_name)


@pytest.fixture
def scene() -> Iterator[Scene]:
    scene = Scene(CameraConfig(), port=0, target_corners_W=target_grid_W(), max_rate_hz=RATE_HZ)
    scene.start()
    yield scene
    scene.stop()


def handle(scene: Scene, name: str):
    assert scene.server is not None
    node = scene.server.scene.get_handle_by_name(name)
    assert node is not None, name
    return node


# --------------------------------------------------------------------------------------------
# The server


def test_http_root_serves_the_viser_client(scene: Scene) -> None:
    assert scene.port != 0
    with urllib.request.urlopen(f"http://127.0.0.1:{scene.port}/", timeout=5) as response:
        assert response.status == 200
        assert response.headers["Content-Type"].startswith("text/html")
        assert b"<html" in response.read().lower()


def test_binds_loopback_by_default() -> None:
    scene = Scene(CameraConfig(), port=0)
    scene.start()
    try:
        assert scene.server is not None and scene.server.get_host() == "127.0.0.1"
    finally:
        scene.stop()


def test_share_tunnel_is_refused(scene: Scene, caplog: pytest.LogCaptureFixture) -> None:
    assert scene.server is not None
    assert scene.server.request_share_url() is None  # what a client's share request calls
    assert "refused" in caplog.text


def test_stop_leaves_no_thread_and_is_idempotent() -> None:
    before = set(threading.enumerate())
    scene = Scene(CameraConfig(), port=0)
    scene.start()
    port = scene.port
    for snapshot in flight(5):
        scene.update(snapshot)
    wait_for(lambda: scene.publishes >= 1)
    scene.stop()
    scene.stop()
    left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    assert left == []
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="max_rate_hz"):
        Scene(CameraConfig(), max_rate_hz=0.0)
    with pytest.raises(ValueError, match="target_corners_W"):
        Scene(CameraConfig(), target_corners_W=np.zeros((35, 2)))


# --------------------------------------------------------------------------------------------
# Feeding it snapshots


def test_trajectories_grow_and_the_drone_follows_the_last_pose(scene: Scene) -> None:
    snapshots = flight(50)
    lengths = []
    started_s = time.monotonic()
    for k, snapshot in enumerate(snapshots):
        scene.update(snapshot)
        time.sleep(0.01)
        if k % 10 == 9:
            lengths.append(len(scene.trajectory_points_W_m("truth")))
    wait_drawn(scene, snapshots[-1])
    elapsed_s = time.monotonic() - started_s

    truth_W = np.array([s.state.truth.p_B_in_W_m for s in snapshots])
    dead_reckoning_W = np.array([s.dead_reckoning.p_B_in_W_m for s in snapshots])
    np.testing.assert_allclose(scene.trajectory_points_W_m("truth"), truth_W, atol=1e-6)
    np.testing.assert_allclose(scene.trajectory_points_W_m("imu"), dead_reckoning_W, atol=1e-6)
    assert len(scene.trajectory_points_W_m("ekf")) == 0
    assert lengths == sorted(lengths) and lengths[-1] > lengths[0], lengths  # grew while flying

    drone = handle(scene, "/drone")
    p_last, q_last = circle_pose(49, 50)
    np.testing.assert_allclose(drone.position, p_last, atol=1e-9)
    np.testing.assert_allclose(drone.wxyz, q_last, atol=1e-9)

    # Rate-limited: a publish waits a full period after the last, whatever the updates do.
    assert scene.updates == 50
    assert 1 <= scene.publishes <= elapsed_s * RATE_HZ + 1
    assert scene.publishes < scene.updates / 3


def test_node_count_does_not_grow_per_update(scene: Scene) -> None:
    snapshots = flight(50)
    for snapshot in snapshots[:10]:
        scene.update(snapshot)
    wait_drawn(scene, snapshots[9])
    nodes = node_count(scene)
    publishes = scene.publishes
    for snapshot in snapshots[10:]:
        scene.update(snapshot)
        time.sleep(0.01)
    wait_drawn(scene, snapshots[-1])
    assert scene.publishes > publishes
    assert len(scene.trajectory_points_W_m("truth")) == 50
    assert node_count(scene) == nodes


def test_small_moves_are_not_drawn_and_reset_clears(scene: Scene) -> None:
    q_WB = np.array([1.0, 0.0, 0.0, 0.0])
    for k in range(10):  # 1 cm of jitter, under the 3 cm step: one point, nothing to draw
        p_B_in_W_m = np.array([0.01 * (k % 2), 0.0, 1.0])
        snapshot = make_snapshot(k, p_B_in_W_m, q_WB, p_dead_reckoning_W_m=p_B_in_W_m)
        scene.update(snapshot)
    wait_drawn(scene, snapshot)
    assert len(scene.trajectory_points_W_m("truth")) == 0
    for k in range(10, 14):  # 10 cm steps from the first point
        p_B_in_W_m = np.array([0.1 * (k - 9), 0.0, 1.0])
        snapshot = make_snapshot(k, p_B_in_W_m, q_WB, p_dead_reckoning_W_m=p_B_in_W_m)
        scene.update(snapshot)
    wait_drawn(scene, snapshot)
    np.testing.assert_allclose(scene.trajectory_points_W_m("truth")[:, 0], [0.0, 0.1, 0.2, 0.3, 0.4],
                               atol=1e-6)
    nodes = node_count(scene)

    scene.reset()
    wait_for(lambda: len(scene.trajectory_points_W_m("truth")) == 0)
    wait_for(lambda: len(scene.trajectory_points_W_m("imu")) == 0)
    assert node_count(scene) < nodes  # the line nodes went with the points
    snapshots = flight(5)
    for snapshot in snapshots:
        scene.update(snapshot)
    wait_drawn(scene, snapshots[-1])
    assert len(scene.trajectory_points_W_m("truth")) == 5  # a fresh line, not joined to the old


def test_non_finite_or_missing_poses_are_skipped(scene: Scene, caplog: pytest.LogCaptureFixture) -> None:
    nan3 = np.full(3, np.nan)
    q_WB = np.array([1.0, 0.0, 0.0, 0.0])
    first_W_m, last_W_m = np.array([0.5, 0.0, 1.0]), np.array([1.0, 0.0, 1.0])
    scene.update(make_snapshot(0, first_W_m, q_WB, p_dead_reckoning_W_m=None))
    scene.update(make_snapshot(1, nan3, np.full(4, np.nan), p_dead_reckoning_W_m=nan3))
    last = make_snapshot(2, last_W_m, q_WB, p_dead_reckoning_W_m=last_W_m)
    scene.update(last)
    wait_drawn(scene, last)
    np.testing.assert_allclose(scene.trajectory_points_W_m("truth"), [first_W_m, last_W_m], atol=1e-6)
    assert len(scene.trajectory_points_W_m("imu")) == 0  # one point: nothing to draw
    assert np.all(np.isfinite(handle(scene, "/drone").wxyz))
    assert not [r for r in caplog.records if r.levelname == "ERROR"]


def test_camera_frustum_shows_the_frame_thumbnail(scene: Scene) -> None:
    image_bgr = np.zeros((360, 640, 3), np.uint8)
    image_bgr[..., 0] = 255  # blue in BGR
    scene.update(make_snapshot(0, np.ones(3), np.array([1.0, 0, 0, 0]), image=image_bgr))
    frustum = handle(scene, "/drone/camera")
    wait_for(lambda: frustum.image is not None)
    assert frustum.image.shape == (90, 160, 3)
    np.testing.assert_array_equal(frustum.image[45, 80], [0, 0, 255])  # sent as RGB
    assert frustum.fov == pytest.approx(camera_vertical_fov_rad(CameraConfig()))
    assert frustum.aspect == pytest.approx(640 / 360)
    # C in B: the optical axis (C's z) is the body's x (forward), C's y (down) is the body's -z.
    R_BC = quat_to_rotation(frustum.wxyz)
    np.testing.assert_allclose(R_BC @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R_BC @ [0, 1, 0], [0, 0, -1], atol=1e-12)


def test_layer_toggles_hide_their_nodes_and_stop_the_images(scene: Scene) -> None:
    assert set(scene.layers) == {"grid", "truth", "imu", "ekf", "camera", "target"}
    for key, name in [("grid", "/grid"), ("imu", "/imu"), ("target", "/target")]:
        scene.layers[key].value = False
        assert handle(scene, name).visible is False
        scene.layers[key].value = True
        assert handle(scene, name).visible is True

    snapshots = flight(2)
    scene.update(snapshots[0])
    wait_drawn(scene, snapshots[0])
    frustum = handle(scene, "/drone/camera")
    wait_for(lambda: frustum.image is not None)  # set just after the pose, in the same publish
    shown = frustum.image
    scene.layers["camera"].value = False
    assert frustum.visible is False
    scene.update(snapshots[1])
    wait_drawn(scene, snapshots[1])
    assert frustum.image is shown  # no image encoded or sent while the layer is off


def test_target_is_drawn_as_corners_and_outline(scene: Scene) -> None:
    corners = handle(scene, "/target/corners")
    np.testing.assert_allclose(corners.points, target_grid_W(), atol=1e-6)
    outline = handle(scene, "/target/outline").points
    assert outline.shape == (4, 2, 3)


def test_updates_wait_bounded_before_start() -> None:
    scene = Scene(CameraConfig(), port=0)
    image = np.zeros((360, 640, 3), np.uint8)
    q_WB = np.array([1.0, 0.0, 0.0, 0.0])
    n = PENDING_MAX + 100
    for k in range(n):  # the first 100 (x < 0) fall out of the bounded queue
        p_B_in_W_m = np.array([0.1 * (k - 100), 0.0, 1.0])
        last = make_snapshot(k, p_B_in_W_m, q_WB, p_dead_reckoning_W_m=p_B_in_W_m, image=image)
        scene.update(last)
    assert scene.updates == n
    scene.start()
    try:
        wait_drawn(scene, last)
        truth_W = scene.trajectory_points_W_m("truth")
        assert len(truth_W) == PENDING_MAX
        assert truth_W[0, 0] == pytest.approx(0.0)
    finally:
        scene.stop()


# --------------------------------------------------------------------------------------------
# The pure parts


def test_drone_pose_prefers_truth_then_dead_reckoning_then_navdata_attitude() -> None:
    p_truth, q_truth = circle_pose(10, 50)
    p_dr = np.array([5.0, 6.0, 7.0])
    snapshot = make_snapshot(0, p_truth, q_truth, p_dead_reckoning_W_m=p_dr)
    p, q = drone_pose_W(snapshot)
    np.testing.assert_array_equal(p, p_truth)
    np.testing.assert_array_equal(q, q_truth)

    snapshot = make_snapshot(0, p_truth, q_truth, p_dead_reckoning_W_m=p_dr, truth=False)
    p, q = drone_pose_W(snapshot)
    np.testing.assert_array_equal(p, p_dr)

    snapshot = make_snapshot(0, p_truth, q_truth, p_dead_reckoning_W_m=None, truth=False)
    p, q = drone_pose_W(snapshot)
    assert p is None
    np.testing.assert_allclose(q, euler_zyx_to_quat(0.0, 0.0, np.pi * 10 / 50), atol=1e-12)


def test_trajectory_buffer_decimates_keeping_the_start_and_the_newest() -> None:
    buffer = TrajectoryBuffer(min_step_m=0.5, max_points=10)
    for x in range(25):
        buffer.append(np.array([float(x), 0.0, 0.0]))
    points = buffer.points_W_m()
    assert 5 <= len(points) <= 10
    assert points[0, 0] == 0.0 and points[-1, 0] == 24.0
    assert np.all(np.diff(points[:, 0]) > 0)
    assert buffer.take_changed_from() == 0  # decimation changed everything after the start
    assert buffer.take_changed_from() is None


def test_trajectory_buffer_reports_where_it_changed() -> None:
    buffer = TrajectoryBuffer(min_step_m=0.5, max_points=10)
    for x in range(3):
        buffer.append(np.array([float(x), 0.0, 0.0]))
    assert buffer.take_changed_from() == 0
    buffer.append(np.array([3.0, 0.0, 0.0]))
    assert buffer.take_changed_from() == 3
    buffer.append(np.array([3.2, 0.0, 0.0]))  # closer than the step: not kept
    assert buffer.take_changed_from() is None and len(buffer) == 4
    buffer.clear()
    assert len(buffer) == 0 and buffer.take_changed_from() == 0


def test_trajectory_buffer_ignores_bad_positions() -> None:
    buffer = TrajectoryBuffer()
    for bad in (np.full(3, np.nan), np.array([np.inf, 0, 0]), np.zeros(2), np.zeros((3, 3))):
        buffer.append(bad)
    assert len(buffer) == 0 and buffer.take_changed_from() is None


def test_segment_chunks_rebuild_the_polyline_from_the_changed_point() -> None:
    points = np.cumsum(np.ones((11, 3)), axis=0)  # 11 points, 10 segments
    first, chunks = segment_chunks(points, 0, chunk_segments=4)
    assert first == 0 and [len(c) for c in chunks] == [4, 4, 2]
    segments = np.concatenate(chunks)
    np.testing.assert_allclose(np.vstack([segments[:, 0], segments[-1:, 1]]), points)

    first, chunks = segment_chunks(points, 10, chunk_segments=4)  # only the last point is new
    assert first == 2 and len(chunks) == 1
    np.testing.assert_allclose(chunks[0][-1], [points[9], points[10]])
    first, chunks = segment_chunks(points, 9, chunk_segments=4)  # point 9 ends segment 8: chunk 2
    assert first == 2
    assert segment_chunks(points[:1], 0) == (0, [])


def test_target_outline_is_the_boards_rectangle() -> None:
    corners_W = target_grid_W()
    outline = target_outline_W(corners_W)
    ends = outline[:, 0]
    expected = corners_W[[0, 6, 28, 34]]  # the four extreme inner corners
    assert sorted(map(tuple, ends.round(9))) == sorted(map(tuple, expected.round(9)))
    np.testing.assert_allclose(outline[:, 1], np.roll(outline[:, 0], -1, axis=0))  # a closed ring


def test_camera_thumbnail_keeps_aspect_and_converts_to_rgb() -> None:
    image = np.zeros((360, 640, 3), np.uint8)
    image[..., 2] = 200  # red in BGR
    thumbnail = camera_thumbnail_rgb(image)
    assert thumbnail.shape == (90, 160, 3) and thumbnail.dtype == np.uint8
    np.testing.assert_array_equal(thumbnail[0, 0], [200, 0, 0])


# --------------------------------------------------------------------------------------------
# The EKF's trajectory, map and covariance


def test_ekf_trajectory_map_and_covariance_are_drawn(scene: Scene) -> None:
    import dataclasses

    from gcs.server.scene import covariance_axes_W, map_point_clouds
    from tests.server.snapshots import ekf_snapshot

    features = np.array([[3.0, 1.0, 1.0], [3.0, -1.0, 1.5], [4.0, 0.0, 0.5], [5.0, 0.5, 2.0]])
    confidence = np.array([1.0, 0.5, 0.0, 0.8])
    sigma = np.array([0.01, 0.2, 2.0, 0.02])
    snapshots = []
    for k, snapshot in enumerate(flight(20)):
        p = snapshot.state.truth.p_B_in_W_m + np.array([0.0, 0.0, 0.02])  # 2 cm off the truth
        ekf = ekf_snapshot(snapshot.t_s, p, snapshot.state.truth.q_WB, features, confidence, sigma)
        snapshots.append(dataclasses.replace(snapshot, ekf=ekf))
    for snapshot in snapshots:
        scene.update(snapshot)
        time.sleep(0.01)
    wait_drawn(scene, snapshots[-1])
    expected = np.array([s.ekf.p_B_in_W_m for s in snapshots])
    np.testing.assert_allclose(scene.trajectory_points_W_m("ekf"), expected, atol=1e-6)

    precise, rough, vague = (handle(scene, f"/ekf/map/{name}") for name in ("precise", "rough", "vague"))
    np.testing.assert_allclose(precise.points, features[[0, 3]], atol=1e-6)
    np.testing.assert_allclose(rough.points, features[[1]], atol=1e-6)
    np.testing.assert_allclose(vague.points, features[[2]], atol=1e-6)
    assert precise.point_size < rough.point_size < vague.point_size  # vaguer features drawn bigger
    assert vague.colors[0][0] > vague.colors[0][1]  # confidence 0: red
    assert precise.colors[0][1] > precise.colors[0][0]  # confidence 1: green
    axes = handle(scene, "/ekf/covariance").points
    np.testing.assert_allclose(np.linalg.norm(axes[:, 1] - axes[:, 0], axis=1), 2 * 3 * 0.05, rtol=1e-5)

    # Hiding the EKF layer hides the map with it (one checkbox for everything under /ekf).
    scene.layers["ekf"].value = False
    assert handle(scene, "/ekf").visible is False
    # Pure helpers: every feature lands in exactly one bin; NaN positions in none.
    bad = ekf_snapshot(0.0, np.zeros(3), np.array([1.0, 0, 0, 0]), np.array([[np.nan, 0, 0], [1, 1, 1]]),
                       np.array([0.5, 0.5]), np.array([np.nan, 0.01]))
    assert sum(len(points) for _, points, _, _ in map_point_clouds(bad)) == 1
    assert covariance_axes_W(np.zeros(3), np.diag([4.0, 1.0, 0.0])).shape == (3, 2, 3)


def test_an_empty_map_bin_is_not_sent(scene: Scene) -> None:
    """A σ bin without features has no node (viser's client rejects a cloud of no points); it
    comes back when features fall in it again, and goes when they leave."""
    import dataclasses

    from tests.server.snapshots import ekf_snapshot

    features = np.array([[3.0, 1.0, 1.0], [3.0, -1.0, 1.5], [4.0, 0.0, 0.5]])

    def bins() -> dict[str, int]:
        assert scene.server is not None
        nodes = {name: scene.server.scene.get_handle_by_name(f"/ekf/map/{name}")
                 for name in ("precise", "rough", "vague")}
        return {name: len(node.points) for name, node in nodes.items() if node is not None}

    steps = [
        (np.array([0.01, 0.02]), {"precise": 2}),  # only precise features: no other bin is sent
        (np.array([0.01, 0.2, 2.0]), {"precise": 1, "rough": 1, "vague": 1}),  # one in each
        (np.array([2.0]), {"vague": 1}),  # the bins that emptied are removed
    ]
    for snapshot, (sigma, expected) in zip(flight(len(steps)), steps, strict=True):
        n = len(sigma)
        ekf = ekf_snapshot(snapshot.t_s, snapshot.state.truth.p_B_in_W_m, snapshot.state.truth.q_WB, features[:n],
                           np.full(n, 0.5), sigma)
        scene.update(dataclasses.replace(snapshot, ekf=ekf))

        def published() -> bool:
            """the map's bins as expected"""
            return bins() == expected

        wait_for(published)


def _nav_status(mode: str, state: NavState, reason: str, state_s: float = 3.2, speed: float = math.nan) -> NavStatus:
    return NavStatus(t_s=10.0, mode=mode, state=state, reason=reason, state_s=state_s, yaw_command=-0.12,
                     speed_set_mps=speed, previous=None, transitions=4)


def test_the_autopilot_state_is_shown_over_the_drone_and_in_its_panel(scene: Scene) -> None:
    def label_text() -> str:
        # viser has no public getter of a label's text; its node registry holds the props sent.
        return scene.server.scene._handle_from_node_name["/drone/nav"]._impl.props.text

    assert label_text() == "manual"
    scene.show_nav(_nav_status("autonomous", NavState.FOLLOW_CORRIDOR, "path clear for 6 frames", speed=0.9))
    wait_for(lambda: label_text() == "follow_corridor (3 s)")  # no frame needed
    assert "path clear for 6 frames" in scene._nav_panel.content
    assert "speed set-point 0.90 m/s, yaw stick -0.12" in scene._nav_panel.content
    scene.show_nav(_nav_status("manual", NavState.MANUAL, "the operator took over: move"))
    wait_for(lambda: label_text() == "manual")
    assert "the operator took over: move" in scene._nav_panel.content
    count = node_count(scene)
    for k in range(5):  # a new text replaces the label: no node per change
        scene.show_nav(_nav_status("autonomous", NavState.AVOID, "laser range 1.10 m", state_s=float(k)))
        wait_for(lambda k=k: label_text() == f"avoid ({k} s)")
    assert node_count(scene) == count


def test_nav_texts_say_mode_state_time_reason_and_command() -> None:
    label, panel = nav_texts(_nav_status("autonomous", NavState.SEARCH, "hovered: turning clockwise for a path"))
    assert label == "search (3 s)" and "hovered: turning clockwise" in panel and "speed" not in panel
    label, panel = nav_texts(_nav_status("manual", NavState.MANUAL, "the drone is in emergency"))
    assert label == "manual" and panel.endswith("the drone is in emergency")
