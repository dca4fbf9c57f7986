"""The package as a user installs it: a wheel built from the checkout, installed into a fresh
virtual environment outside it, serves the dashboard and finds the sample recordings.

Everything runs offline: the wheel is built without build isolation (the test environment's
setuptools), and the fresh environment installs it without dependencies, reading this one's
through a ``.pth`` file.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

from gcs.eval.station import ServeProcess

ROOT = Path(__file__).resolve().parents[1]
WEB = ROOT / "gcs" / "web"
SAMPLES = ROOT / "gcs" / "recordings"

# What the installed package is asked, by its own interpreter.
PROBE = """
import json, gcs
from gcs.cli import build_parser
from gcs.resources import sample_names
print(json.dumps({"package": gcs.__file__,
                  "samples": {name: build_parser().parse_args(["replay", name]).file for name in sample_names()}}))
"""


def _run(args: list, cwd: Path, env: dict, timeout_s: float = 300) -> str:
    done = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)
    assert done.returncode == 0, f"{args[:3]}: {done.stdout}{done.stderr}"
    return done.stdout


@pytest.fixture(scope="module")
def venv(tmp_path_factory) -> Path:
    """A fresh virtual environment outside the checkout with the checkout's wheel installed."""
    scratch = tmp_path_factory.mktemp("wheel")
    assert not scratch.is_relative_to(ROOT)
    env = {**os.environ, "HOME": str(scratch)}
    env.pop("PYTHONPATH", None)  # only what is installed counts
    # Build from a copy: a build in the checkout would leave build/ and gcs.egg-info there.
    source = scratch / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, source / name)
    shutil.copytree(ROOT / "gcs", source / "gcs", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
          "-w", scratch / "dist", source], scratch, env)
    (wheel,) = (scratch / "dist").glob("gcs-*.whl")
    venv = scratch / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], scratch, env)
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "-q", wheel],
         scratch, env)
    # Only now this environment's dependencies: pip saw none of them (nor this checkout's gcs) when installing.
    purelib = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], scratch, env).strip())
    (purelib / "dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    # The first run after an install compiles the EKF's kernels (~15 s, minutes on a loaded machine):
    # done here, so that the station's start is timed as any other start.
    _run([python, "-c", "from gcs.config import Config; from gcs.pipeline import warm_up; warm_up(Config())"],
         scratch, env, timeout_s=900)
    return venv


@pytest.mark.slow
@pytest.mark.timeout(900)  # the first of these builds, installs and compiles (the fixture)
def test_the_installed_package_serves_the_dashboard(venv):
    with ServeProcess(record=False, program=(str(venv / "bin" / "gcs"),)) as station:
        with urllib.request.urlopen(station.base_url + "/", timeout=10) as response:
            assert response.headers["content-type"].startswith("text/html")
            assert response.read() == (WEB / "index.html").read_bytes()
        for path in sorted(WEB.iterdir()):
            with urllib.request.urlopen(f"{station.base_url}/{path.name}", timeout=10) as response:
                assert response.read() == path.read_bytes(), path.name
                if path.suffix == ".js":
                    assert "javascript" in response.headers["content-type"]
    assert len(list(WEB.glob("*.js"))) >= 2


@pytest.mark.slow
@pytest.mark.timeout(900)  # the first of these builds, installs and compiles (the fixture)
def test_the_installed_package_names_its_sample_recordings(venv, tmp_path):
    env = {**os.environ, "HOME": str(tmp_path)}
    env.pop("PYTHONPATH", None)
    found = json.loads(_run([venv / "bin" / "python", "-c", PROBE], tmp_path, env))
    assert Path(found["package"]).is_relative_to(venv)
    assert set(found["samples"]) == {path.stem for path in SAMPLES.glob("*.mcap")} >= {"corridor", "office"}
    for name, file in found["samples"].items():
        assert Path(file).is_relative_to(venv), file
        assert Path(file).read_bytes() == (SAMPLES / f"{name}.mcap").read_bytes()
