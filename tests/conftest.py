"""Fixtures shared by the whole suite."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tarfile
import tempfile
from pathlib import Path

import pytest
from hypothesis import settings

# No per-example deadline: on a shared 2-core machine one example of a property test can take
# 250 ms when it takes 0.4 ms alone, and hypothesis fails the test as "flaky" for it.
settings.register_profile("gcs", deadline=None)
settings.load_profile("gcs")

# A test that uses one of these fixtures is marked slow (``pytest -m "not slow"`` leaves it out):
# each starts a real ``gcs serve`` with its simulated drone (``station``, ``network_station``,
# ``start_station``, the browser tests' ``replay_station``) or headless Chromium, which take
# seconds to start, and a station keeps its simulator rendering and encoding video on the other
# core for as long as it runs, slowing every test after it.
SLOW_FIXTURES = frozenset({"station", "network_station", "start_station", "replay_station", "chromium_browser"})


@pytest.hookimpl(tryfirst=True)  # before pytest's own -m deselection looks at the marks
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


# Captures from a real AR.Drone 2.0, shipped by the npm package ar-drone@0.3.3 (never committed).
ARDRONE_NPM = "ar-drone@0.3.3"
ARDRONE_CAPTURES = {
    "navdata.bin": "b4e0ad084b4498c6",
    "pave.bin": "c1e213323eaedbaf",
}


def _cache_root() -> Path:
    """Where the tests keep what they fetch: ``$GCS_TEST_CACHE``, else the checkout's own ``.cache``
    (ignored by git); never the user's home."""
    return Path(os.environ.get("GCS_TEST_CACHE") or Path(__file__).resolve().parents[1] / ".cache" / "gcs-tests")


def _npm_env() -> dict[str, str]:
    """npm with its download cache in the tests' cache, not in ``~/.npm``."""
    return {**os.environ, "npm_config_cache": str(_cache_root() / "npm-cache"), "npm_config_update_notifier": "false"}


def _cache_dir() -> Path:
    return _cache_root() / ARDRONE_NPM.replace("@", "-")


def _fetch_captures(target: Path) -> None:
    npm = shutil.which("npm")
    if npm is None:
        pytest.fail("npm is needed to fetch the real AR.Drone captures (apt-get install npm)")
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([npm, "pack", ARDRONE_NPM, "--silent"], cwd=tmp, check=True, env=_npm_env(),
                       capture_output=True, timeout=300)
        (tarball,) = Path(tmp).glob("ar-drone-*.tgz")
        with tarfile.open(tarball) as tar:
            for name in ARDRONE_CAPTURES:
                member = tar.extractfile(f"package/test/fixtures/{name}")
                assert member is not None, f"{name} missing from {tarball.name}"
                (Path(tmp) / name).write_bytes(member.read())
        target.mkdir(parents=True, exist_ok=True)
        for name in ARDRONE_CAPTURES:
            shutil.move(str(Path(tmp) / name), target / name)


@pytest.fixture(scope="session")
def ardrone_captures() -> dict[str, Path]:
    """Paths of the real AR.Drone 2.0 captures ``navdata.bin`` and ``pave.bin``, checked by hash."""
    target = _cache_dir()
    if not all((target / name).exists() for name in ARDRONE_CAPTURES):
        _fetch_captures(target)
    paths = {}
    for name, prefix in ARDRONE_CAPTURES.items():
        path = target / name
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        assert digest.startswith(prefix), f"{path}: sha256 {digest[:16]}, expected {prefix}…"
        paths[name] = path
    return paths


def npm_packages(*specs: str) -> Path:
    """The ``node_modules`` folder of the npm packages ``specs`` (``"@mcap/core@2"``, ...),
    installed once into the test cache and reused."""
    npm = shutil.which("npm")
    if npm is None:
        pytest.fail("npm is needed for the tests that read recordings with Foxglove's reader (apt-get install npm)")
    folder = _cache_root() / ("npm-" + hashlib.sha256(" ".join(sorted(specs)).encode()).hexdigest()[:12])
    modules = folder / "node_modules"
    if not all((modules / spec.rsplit("@", 1)[0]).is_dir() for spec in specs):
        folder.mkdir(parents=True, exist_ok=True)
        subprocess.run([npm, "install", "--prefix", str(folder), "--no-audit", "--no-fund", "--silent", *specs],
                       check=True, capture_output=True, timeout=600, env=_npm_env())
    return modules
