"""Real stations for the API tests: ``gcs serve`` subprocesses on free loopback ports.

``station`` is one loopback station shared by this package's tests (API, schema and security tests;
ended with the package's last test, so that it does not take the CPU from the rest of the suite);
tests that break their station (killing its simulated drone) start their own with
``start_station``. ``network_station`` is bound to ``0.0.0.0`` without ``--token``: it must
generate a token, print it, and require it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import httpx
import pytest

from gcs.eval.station import ServeProcess


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``predicate`` every 50 ms; fail the test saying ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout_s} s: {what}")
        time.sleep(0.05)


@pytest.fixture
def start_station() -> Iterator[Callable[..., ServeProcess]]:
    """A factory for stations of this test's own, stopped at its end."""
    started: list[ServeProcess] = []

    def start(**options) -> ServeProcess:
        process = ServeProcess(**options)
        started.append(process)
        process.start()
        return process

    yield start
    for process in started:
        process.stop()


@pytest.fixture(scope="package")
def station() -> Iterator[ServeProcess]:
    """One loopback station (simulated drone, no token) for the package's tests."""
    with ServeProcess() as process:
        yield process
        assert process.process.poll() is None, f"the station died: {process.output()[-3000:]}"


@pytest.fixture(scope="package")
def network_station() -> Iterator[ServeProcess]:
    """A station bound to 0.0.0.0 without ``--token``, reached on 127.0.0.1 (its token read from stderr)."""
    with ServeProcess(host="0.0.0.0") as process:
        yield process


@pytest.fixture(scope="package")
def api(station: ServeProcess) -> Iterator[httpx.Client]:
    """An HTTP client on the shared station (one: making a client costs a good part of a second)."""
    with httpx.Client(base_url=station.base_url, timeout=10.0) as client:
        yield client
