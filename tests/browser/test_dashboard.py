"""The operator dashboard in headless Chromium against a real ``gcs serve`` with the simulated drone.

One station for the module, started with a token on free ports, so every test also goes through
the token path (the page is opened as ``/?token=T``). The tests run in file order and share the
drone: look, toggle layers, take off, fly with the keyboard, EMERGENCY with the space bar, and
last, kill the simulated drone and see the lost-link banner. The viser iframe is blocked except in
the test that checks it: software WebGL would take the CPU the video needs on a 2-core machine.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from playwright.sync_api import Page
from websockets.sync.client import connect

from gcs.eval.station import ServeProcess
from tests.browser.conftest import PageProblems

WAIT_MS = 8000  # any state the page should reach
TOKEN = "browser-test-token"

# The page's own pixel statistic for the overlay: pixels much bluer than they are red or green.
# The corner circles are drawn blue (BGR 255, 80, 0); the corridor has little of that colour.
BLUE_PIXELS_JS = """() => {
  const c = document.getElementById("video");
  const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
  let n = 0;
  for (let i = 0; i < d.length; i += 4) if (d[i + 2] - Math.max(d[i], d[i + 1]) > 40) n++;
  return n;
}"""


@dataclass(frozen=True)
class Station:
    port: int
    viser_port: int
    process: subprocess.Popen
    sim_pid: int

    @property
    def url(self) -> str:
        """The dashboard, opened with the token."""
        return f"http://127.0.0.1:{self.port}/?token={TOKEN}"


def _get_json(url: str) -> dict:
    request = urllib.request.Request(url, headers={"Authorization": f"Bearer {TOKEN}"})
    with urllib.request.urlopen(request, timeout=2.0) as response:
        return json.load(response)


@pytest.fixture(scope="module")
def station() -> Iterator[Station]:
    with ServeProcess(token=TOKEN) as serve:
        assert serve.sim_pid is not None, "expected the simulated drone as the child of gcs serve"
        yield Station(serve.port, serve.viser_port, serve.process, serve.sim_pid)


@dataclass
class Dashboard:
    page: Page
    urls: list[str]  # every URL the page requested

    def frames(self) -> int:
        return int(self.page.get_attribute("#video", "data-frames"))

    def wait_frames(self, more: int) -> None:
        """Until ``more`` frames are drawn after now."""
        target = self.frames() + more
        self.page.wait_for_function(f"() => Number(document.getElementById('video').dataset.frames) >= {target}",
                                    timeout=WAIT_MS)

    def wait_flight_state(self, *states: str) -> None:
        self.page.wait_for_function(f"() => {json.dumps(states)}.includes(document.body.dataset.flightState)",
                                    timeout=WAIT_MS)


def _open(page: Page, station: Station, url: str | None = None, *, block_viser: bool = True) -> Dashboard:
    dashboard = Dashboard(page, [])
    page.on("request", lambda request: dashboard.urls.append(request.url))
    if block_viser:
        page.route(f"http://127.0.0.1:{station.viser_port}/**", lambda route: route.abort())
    response = page.goto(url or station.url, timeout=WAIT_MS)
    assert response is not None and response.ok
    return dashboard


@pytest.fixture
def dashboard(browser_page: Page, station: Station) -> Dashboard:
    """The dashboard with a live link (telemetry flowing, drone connected)."""
    dashboard = _open(browser_page, station)
    browser_page.wait_for_function("() => document.body.dataset.link === 'ok'", timeout=WAIT_MS)
    return dashboard


def _wait_truth_y_m(station: Station, below_m: float | None = None) -> float:
    """The simulated drone's true y in W [m] from the telemetry; with ``below_m``, the first one
    below it (the sim's attitude lags the stick, so the drift shows after the key is up)."""
    deadline = time.monotonic() + WAIT_MS / 1000
    with connect(f"ws://127.0.0.1:{station.port}/ws/telemetry?token={TOKEN}", open_timeout=5, close_timeout=1) as ws:
        while True:
            y_m = json.loads(ws.recv(timeout=5))["pose"]["truth"]["p_B_in_W_m"][1]
            if below_m is None or y_m < below_m or time.monotonic() > deadline:
                return y_m


def test_dashboard_loads_offline_and_video_keeps_arriving(dashboard: Dashboard, station: Station) -> None:
    page = dashboard.page
    counts = [dashboard.frames()]
    for _ in range(2):
        page.wait_for_timeout(1000)
        counts.append(dashboard.frames())
    assert counts[1] > counts[0] and counts[2] > counts[1], f"frames drawn at 0, 1, 2 s: {counts}"
    assert page.get_attribute("#video-box", "class") != "stale"
    assert page.is_hidden("#lost-link")
    assert page.is_hidden("#replay")  # a live session has no replay bar
    # every telemetry field the page reads is in the station's schema of the message
    page.wait_for_function("() => document.body.dataset.telemetrySchema === 'ok'", timeout=WAIT_MS)
    assert page.inner_text("#st-link").startswith("connected")
    # what the link lost, from the status (nothing is injected here)
    page.wait_for_function("() => document.getElementById('st-lost').textContent.startsWith('nav ')", timeout=WAIT_MS)
    assert page.get_attribute("#st-lost", "data-injected") == "no"
    assert page.inner_text("#st-battery").endswith("%")
    assert page.inner_text("#st-flight") == "landed"
    assert page.inner_text("#ro-alt").endswith(" m")
    assert page.inner_text("#ro-features").isdigit()
    # the EKF's phase is shown, and why: landed, it waits for the take-off
    assert page.get_attribute("body", "data-ekf") == "on_ground"
    assert page.inner_text("#ro-ekf") == "on the ground"
    assert "take-off" in page.inner_text("#ro-ekf-reason")
    # the session is being recorded, and says so
    page.wait_for_function("() => document.getElementById('st-rec').textContent.startsWith('●')", timeout=WAIT_MS)
    assert page.inner_text("#btn-record") == "Stop recording"
    # no CDN, no fonts from elsewhere: every request went to the station (or its 3D view)
    hosts = {url.split("/")[2].split(":")[0] for url in dashboard.urls if not url.startswith("data:")}
    assert hosts == {"127.0.0.1"}, dashboard.urls


def test_page_without_the_token_shows_the_link_lost(browser_page: Page, station: Station,
                                                     page_problems: PageProblems) -> None:
    # Chromium logs the station's refusals of the page's requests without the token
    page_problems.expect(r"/api/(status|telemetry/schema):0: Failed to load resource: .* status of 401 "
                         r"\(Unauthorized\)$", "the status and the telemetry schema are refused without the token")
    page_problems.expect(r"WebSocket connection to 'ws://[^']*/ws/(video|telemetry)' failed: "
                         r"Error during WebSocket handshake: Unexpected response code: 403$",
                         "the streams are refused without the token")
    page = _open(browser_page, station, station.url.split("?")[0]).page
    page.wait_for_function("() => document.getElementById('lost-link-reason').textContent.includes('token')",
                           timeout=WAIT_MS)
    assert page.is_visible("#lost-link")
    assert "refused" in page.inner_text("#lost-link")
    assert page.get_attribute("#video", "data-frames") == "0"


def test_layer_toggle_changes_what_is_drawn(dashboard: Dashboard) -> None:
    page = dashboard.page

    def blue_pixels_with(layers: set[str]) -> int:
        for box in page.locator('input[name="layer"]').all():
            box.set_checked(box.get_attribute("value") in layers)
        acked = ",".join(sorted(layers))
        page.wait_for_function(f"() => document.getElementById('video').dataset.layers === '{acked}'", timeout=WAIT_MS)
        dashboard.wait_frames(3)  # frames encoded after the station took the new layers
        return page.evaluate(BLUE_PIXELS_JS)

    off = blue_pixels_with(set())
    on = blue_pixels_with({"corners", "flow"})
    off_again = blue_pixels_with(set())
    assert on > 2 * max(off, off_again) + 300, f"blue pixels: off {off}, corners+flow {on}, off {off_again}"


def test_refused_command_is_shown(dashboard: Dashboard, page_problems: PageProblems) -> None:
    page_problems.expect(r"/api/commands/move:0: Failed to load resource: .* status of 409 \(Conflict\)$",
                         "the station refuses the move with 409; Chromium logs every 4xx response")
    page = dashboard.page
    page.keyboard.down("w")  # flying forward while landed: the station answers 409
    page.wait_for_selector("#toast", state="visible", timeout=WAIT_MS)
    page.keyboard.up("w")
    assert "take off first" in page.inner_text("#toast")
    page.wait_for_selector("#toast", state="hidden", timeout=WAIT_MS)  # briefly, then gone


def test_takeoff_changes_the_flight_state_and_the_keyboard_flies(dashboard: Dashboard, station: Station) -> None:
    page = dashboard.page
    page.click("#btn-takeoff")
    dashboard.wait_flight_state("taking_off", "hovering", "flying")
    dashboard.wait_flight_state("hovering")
    page.wait_for_function("() => parseFloat(document.getElementById('ro-alt').textContent) > 0.5", timeout=WAIT_MS)

    # hold D (roll right): the drone moves right, i.e. towards −y in the FLU world frame
    y0_m = _wait_truth_y_m(station)
    page.keyboard.down("d")
    assert "down" in page.get_attribute('kbd[data-key="d"]', "class")
    page.wait_for_timeout(1300)  # longer than the station's 1 s move timeout: the page re-sends
    page.keyboard.up("d")
    assert "down" not in page.get_attribute('kbd[data-key="d"]', "class")
    y1_m = _wait_truth_y_m(station, below_m=y0_m - 0.05)
    assert y1_m < y0_m - 0.05, f"y went from {y0_m:.2f} m to {y1_m:.2f} m after holding D"
    assert page.is_hidden("#toast"), page.inner_text("#toast")
    dashboard.wait_flight_state("hovering")
    # flying in front of the known target, the EKF tracks with its scale
    page.wait_for_function("() => document.body.dataset.ekf === 'tracking'", timeout=WAIT_MS)
    assert page.inner_text("#ro-ekf").startswith("tracking")
    assert "target" in page.inner_text("#ro-ekf-reason")


def test_autonomous_switch_shows_why_it_is_refused(dashboard: Dashboard, page_problems: PageProblems) -> None:
    page_problems.expect(r"/api/mode:0: Failed to load resource: .* status of 409 \(Conflict\)$",
                         "the station refuses the autonomous mode with 409; Chromium logs every 4xx response")
    page = dashboard.page
    page.click("#autonomous")
    page.wait_for_function("() => document.getElementById('mode-reason').textContent.length > 0", timeout=WAIT_MS)
    assert "autopilot" in page.inner_text("#mode-reason")
    assert page.is_visible("#toast")
    assert not page.is_checked("#autonomous")
    assert page.inner_text("#st-mode") == "manual"


def test_3d_view_is_embedded(browser_page: Page, station: Station) -> None:
    page = _open(browser_page, station, block_viser=False).page
    src = f"http://127.0.0.1:{station.viser_port}/"
    page.wait_for_function(f"() => document.getElementById('scene').src === '{src}'", timeout=WAIT_MS)
    frame = page.frame_locator("#scene")
    frame.locator("canvas").first.wait_for(state="attached", timeout=20000)  # raises when it never comes
    assert frame.locator("canvas").count() >= 1


def test_space_bar_is_emergency(dashboard: Dashboard, save_screenshot: Callable[[Page, str], Path]) -> None:
    page = dashboard.page
    dashboard.wait_flight_state("hovering", "flying")
    dashboard.wait_frames(3)
    save_screenshot(page, "dashboard")
    page.focus("#btn-takeoff")  # space on a focused button would click it: the page must not let it
    page.keyboard.press(" ")
    dashboard.wait_flight_state("emergency")
    page.wait_for_timeout(1000)
    assert page.get_attribute("body", "data-flight-state") == "emergency"


def test_lost_link_banner_when_the_drone_dies(dashboard: Dashboard, station: Station,
                                               save_screenshot: Callable[[Page, str], Path]) -> None:
    page = dashboard.page
    assert page.is_hidden("#lost-link")
    os.kill(station.sim_pid, signal.SIGKILL)
    page.wait_for_selector("#lost-link", state="visible", timeout=WAIT_MS)
    assert "navdata" in page.inner_text("#lost-link")
    assert "stale" in page.get_attribute("#video-box", "class")
    assert page.inner_text("#st-link") == "LOST"
    save_screenshot(page, "dashboard-link-lost")
