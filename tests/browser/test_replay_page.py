"""The dashboard on a replay: the recording is shown, its controls move it, commands are refused."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from playwright.sync_api import Page

from gcs.config import Config
from gcs.eval.euroc import export_recording
from gcs.eval.run import fly
from gcs.eval.station import ServeProcess
from tests.browser.conftest import PageProblems

WAIT_MS = 10000


@pytest.fixture(scope="module")
def replay_station(tmp_path_factory) -> Iterator[ServeProcess]:
    path = tmp_path_factory.mktemp("replay") / "office-1.mcap"
    fly(Config(), "office", 1, 8.0, record=path)
    with ServeProcess(source=str(path)) as station:
        yield station


@pytest.fixture
def page(browser_page: Page, replay_station: ServeProcess) -> Page:
    browser_page.route(f"http://127.0.0.1:{replay_station.viser_port}/**", lambda route: route.abort())
    browser_page.goto(replay_station.base_url + "/", timeout=WAIT_MS)
    browser_page.wait_for_function("() => document.body.dataset.replay === 'playing'", timeout=WAIT_MS)
    return browser_page


def test_the_replay_bar_shows_the_flight_and_the_station_says_replay(page: Page) -> None:
    assert page.is_visible("#replay") and page.inner_text("#st-rec") == "replay"
    assert page.inner_text("#st-source").startswith("replay of office-1.mcap")
    assert page.is_hidden("#btn-record")
    assert float(page.get_attribute("#replay-seek", "max")) == pytest.approx(8.0, abs=0.1)
    page.wait_for_function("() => Number(document.getElementById('video').dataset.frames) > 10", timeout=WAIT_MS)


def test_pause_speed_and_seek_move_the_replay(page: Page) -> None:
    page.click("#btn-replay-play")  # pause
    page.wait_for_function("() => document.body.dataset.replay === 'paused'", timeout=WAIT_MS)
    assert page.inner_text("#btn-replay-play") == "play"
    page.select_option("#replay-speed", "2")
    page.eval_on_selector("#replay-seek", "el => { el.value = '2.5'; el.dispatchEvent(new Event('input')); "
                                          "el.dispatchEvent(new Event('change')); }")
    page.wait_for_function("() => document.getElementById('replay-time').textContent.startsWith('2.5')",
                           timeout=WAIT_MS)
    page.click("#btn-replay-play")  # play, at 2×
    page.wait_for_function("() => document.body.dataset.replay === 'playing'", timeout=WAIT_MS)
    assert page.input_value("#replay-speed") == "2"


def test_commands_are_refused_while_replaying(page: Page, page_problems: PageProblems) -> None:
    page_problems.expect(r"/api/commands/takeoff:0: Failed to load resource: .* status of 409 \(Conflict\)$",
                         "the station refuses commands during a replay with 409; Chromium logs every 4xx response")
    page.keyboard.press("t")  # take off
    page.wait_for_selector("#toast", state="visible", timeout=WAIT_MS)
    assert "replaying" in page.inner_text("#toast")


def test_a_euroc_dataset_replays_with_what_it_does_not_say_left_blank(browser_page: Page, tmp_path) -> None:
    recording = tmp_path / "corridor.mcap"
    fly(Config(), "corridor", 0, 4.0, place_start=False, target=False, record=recording)
    export_recording(recording, tmp_path / "dataset")
    with ServeProcess(source=f"euroc:{tmp_path / 'dataset'}") as station:
        browser_page.route(f"http://127.0.0.1:{station.viser_port}/**", lambda route: route.abort())
        browser_page.goto(station.base_url + "/", timeout=WAIT_MS)
        browser_page.wait_for_function("() => document.body.dataset.replay === 'playing'", timeout=WAIT_MS)
        browser_page.wait_for_function("() => document.getElementById('ro-ekf').textContent.includes('no target')",
                                       timeout=WAIT_MS)
        # a dataset has no attitude, altitude or battery of the drone's own: shown as unknown, not as zero
        assert [browser_page.inner_text(f"#ro-{name}") for name in ("roll", "pitch", "yaw", "alt")] == ["—"] * 4
        assert browser_page.inner_text("#st-battery") == "—"
        browser_page.goto("about:blank")  # leave before the station stops: the page would poll a closed port
