"""Headless Chromium for the browser tests: Debian's ``/usr/bin/chromium`` driven by Playwright.

``playwright install`` cannot download browsers here, so the tests drive the system Chromium
(``apt-get install chromium``). Fixtures:

- ``chromium_browser`` (package): the launched browser. Package-scoped, not session-scoped:
  Playwright's sync API keeps an asyncio loop running in the main thread while it is started,
  and every later test that calls ``asyncio.run`` would fail. Playwright gives each launch a fresh
  temporary profile (``--user-data-dir=/tmp/playwright_chromiumdev_profile-*``) and deletes it on
  close; pages get software WebGL (SwiftShader), slow but complete.
- ``browser_page``: a page in a new context (own cookies and storage) at 1280×800; when the test
  fails, a screenshot of it is kept as ``test-artifacts/<test name>-failed.png``.
- ``save_screenshot``: ``save_screenshot(page, name)`` writes ``test-artifacts/<name>.png`` (the
  folder at the repository root, gitignored) and returns its path.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Page, sync_playwright

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = (
    "--headless",
    "--no-sandbox",  # tests run as root in a container: Chromium's sandbox refuses to start
    "--disable-gpu",
    "--disable-background-networking",  # no calls home: the tests run offline
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
)
ARTIFACTS_DIR = Path(__file__).resolve().parents[2] / "test-artifacts"
VIEWPORT = {"width": 1280, "height": 800}
_CALL_FAILED = pytest.StashKey[bool]()  # set by the report hook, read by browser_page


@pytest.fixture(scope="package")
def chromium_browser() -> Iterator[Browser]:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS),
                                             headless=True)
        yield browser
        browser.close()


def _artifact_path(name: str) -> Path:
    ARTIFACTS_DIR.mkdir(exist_ok=True)
    return ARTIFACTS_DIR / f"{re.sub(r'[^A-Za-z0-9_.-]+', '_', name)}.png"


@pytest.fixture
def save_screenshot() -> Callable[[Page, str], Path]:
    def save(page: Page, name: str) -> Path:
        path = _artifact_path(name)
        page.screenshot(path=str(path))
        return path

    return save


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    report = yield
    if report.when == "call":
        item.stash[_CALL_FAILED] = report.failed
    return report


@pytest.fixture
def browser_page(chromium_browser: Browser, request: pytest.FixtureRequest) -> Iterator[Page]:
    context = chromium_browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    yield page
    if request.node.stash.get(_CALL_FAILED, False):
        page.screenshot(path=str(_artifact_path(f"{request.node.name}-failed")))
    context.close()
