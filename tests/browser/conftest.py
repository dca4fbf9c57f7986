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
- ``page_problems``: what went wrong in the pages of ``browser_page``'s context (the dashboard,
  the viser view, and the viser iframe inside the dashboard): every console message of type
  ``error`` and every uncaught exception. After a test that passed, ``browser_page`` fails it
  (an error at teardown) if any of them is neither in ``ALLOWED`` nor expected by the test
  (``page_problems.expect(pattern, why)``, for an error the test provokes on purpose).
  Warnings are not looked at: Chromium's software WebGL warns "GPU stall due to ReadPixels" at
  every screenshot of a canvas, and three.js warns of its deprecations.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from playwright.sync_api import Browser, ConsoleMessage, Page, WebError, sync_playwright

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

# Console errors that are not ours and cannot be fixed from here: (pattern searched in the
# message, why it is allowed). Empty: every error seen so far had a cause of ours.
ALLOWED: tuple[tuple[str, str], ...] = ()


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


@dataclass
class PageProblems:
    """Console errors and uncaught exceptions of a browser context's pages, as they arrive.

    Attributes:
        seen: every one, as ``"console error at URL:LINE: TEXT"`` or ``"uncaught exception in
            URL: MESSAGE"``.
        expected: ``(pattern, why)`` of the errors the test provokes (:meth:`expect`).
    """

    seen: list[str] = field(default_factory=list)
    expected: list[tuple[str, str]] = field(default_factory=list)

    def expect(self, pattern: str, why: str) -> None:
        """Allow errors matching the regular expression ``pattern`` in this test, for reason ``why``."""
        self.expected.append((pattern, why))

    def on_console(self, message: ConsoleMessage) -> None:
        if message.type == "error":
            url, line = message.location.get("url") or "(a script without URL)", message.location.get("lineNumber")
            self.seen.append(f"console error at {url}:{line}: {message.text}")

    def on_web_error(self, error: WebError) -> None:
        self.seen.append(f"uncaught exception in {error.page.url if error.page else '?'}: {error.error}")

    def unexpected(self) -> list[str]:
        """The problems neither ``ALLOWED`` nor expected."""
        allowed = [pattern for pattern, _ in (*ALLOWED, *self.expected)]
        return [problem for problem in self.seen if not any(re.search(p, problem) for p in allowed)]


@pytest.fixture
def page_problems() -> PageProblems:
    return PageProblems()


@pytest.fixture
def browser_page(chromium_browser: Browser, page_problems: PageProblems,
                 request: pytest.FixtureRequest) -> Iterator[Page]:
    context = chromium_browser.new_context(viewport=VIEWPORT)
    # On the context: its console and web-error events cover every page and frame in it.
    context.on("console", page_problems.on_console)
    context.on("weberror", page_problems.on_web_error)
    page = context.new_page()
    yield page
    failed = request.node.stash.get(_CALL_FAILED, False)
    if failed:
        page.screenshot(path=str(_artifact_path(f"{request.node.name}-failed")))
    context.close()  # delivers the events still on their way
    unexpected = page_problems.unexpected()
    if failed:
        for problem in unexpected:  # shown with the failure, for what it may explain
            print(problem)
    else:
        assert not unexpected, "errors in the browser:\n" + "\n".join(unexpected)
