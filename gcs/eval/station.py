"""``gcs serve`` in a subprocess on free loopback ports, as the live evaluation, the benchmarks and
the tests drive it: the program an operator runs, started as an operator starts it.

The station gets a config file of its own (``--config``: the sections given, on top of the
defaults) and a home of its own, so that nothing a user keeps in ``~/.config/gcs`` changes what is
measured.
"""

from __future__ import annotations

import dataclasses
import http.client
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import tomli_w

from gcs.errors import GcsError
from gcs.server.security import is_loopback

START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0
SIM_PORT_SPAN = 6  # navdata B, video B+1, AT B+2, control B+5


def _is_free(port: int) -> bool:
    """Whether ``port`` can be bound on loopback, over TCP and over UDP."""
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        with socket.socket(socket.AF_INET, kind) as sock:
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


LOWEST_PORT = 10000


def _ephemeral_low() -> int:
    """The first port the kernel hands out to outgoing connections (Linux: 32768 unless set)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_ports(count: int, rng: random.Random | None = None) -> int:
    """The first of ``count`` consecutive ports free on loopback (TCP and UDP), below the ephemeral
    range: a port in it can be taken by any outgoing connection before the station binds it, and a
    connection to it while nothing listens can connect to itself (the client then reads its own
    request back as the answer).

    Raises:
        GcsError: no such block was found after many tries.
    """
    rng = rng or random.Random()
    top = max(LOWEST_PORT + 1000, _ephemeral_low()) - count
    for _ in range(200):
        base = rng.randrange(LOWEST_PORT, top)
        if all(_is_free(base + k) for k in range(count)):
            return base
    raise GcsError(f"no {count} consecutive free ports on loopback")


@dataclasses.dataclass
class ServeProcess:
    """``gcs serve`` on free ports in a subprocess, started by :meth:`start`, ended by :meth:`stop`.

    The station lives in a temporary home of its own (``HOME`` and the XDG folders point there): its
    config file, its log and its recordings go there, and nothing of the user's is read or written.

    Attributes:
        host: the address the station binds (``--host``); requests go to 127.0.0.1 anyway.
        token: ``--token``; ``None`` lets the station generate one when ``host`` is not loopback,
            which :meth:`start` then reads from its stderr.
        config: TOML sections for the station's own config file (``{"sim": {"scenario": ...}}``);
            ``None``: no ``--config``, the station reads its home's ``~/.config/gcs`` as a user's does.
        source: ``--source``: the simulated drone (default) or a recording to replay.
        program: the ``gcs`` to run, as a command line (another installation's console script);
            empty: this interpreter's ``python -m gcs``. Another program runs with ``PYTHONPATH``
            unset and its home as the working folder, so that it sees its own installation only.
        record: record the session (into :attr:`record_dir`), as ``gcs serve`` does by default.
        process_group: start the station in a process group of its own, which its children join,
            so that a test can signal the group as a terminal's Ctrl-C does.
        start_timeout_s: how long :meth:`start` waits for the station to be ready (a machine
            oversubscribed many times over takes minutes to start one).
        port, viser_port, sim_port_base: chosen free by :meth:`start`; a ``port`` given before
            it keeps the station on ``port``, the 3D view on ``port + 1``, the drone on ``port + 2``
            on (a station started again where a crashed one was).
        home: the station's home: a new temporary folder unless given before :meth:`start` (a
            test's, prepared with a drone profile); removed by :meth:`stop` either way.
        link_faults: ``--link-faults`` (:mod:`gcs.link.faults`), or ``None``.
        plant: ``--plant SEED``: the simulated drone is that seed's real-drone plant and the EKF
            starts from its drawn calibration; ``None``: the ideal drone.
    """

    host: str = "127.0.0.1"
    token: str | None = None
    config: dict[str, Any] | None = dataclasses.field(default_factory=dict)
    source: str = "sim"
    program: tuple[str, ...] = ()
    record: bool = True
    process_group: bool = False
    start_timeout_s: float = START_TIMEOUT_S
    port: int = 0
    viser_port: int = 0
    sim_port_base: int = 0
    process: subprocess.Popen | None = None
    sim_pid: int | None = None
    home: Path | None = None
    link_faults: str | None = None
    plant: int | None = None

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def record_dir(self) -> Path | None:
        return None if self.home is None else self.home / "recordings"

    @property
    def log_path(self) -> Path | None:
        return None if self.home is None else self.home / "serve.log"

    def start(self, wait: bool = True) -> None:
        """Start the station and return once it serves status with the link up and frames processed
        (``wait`` false: at once, the station still starting).

        Raises:
            GcsError: the station exited or was not ready within ``START_TIMEOUT_S``.
        """
        base = self.port or free_ports(SIM_PORT_SPAN + 2)
        self.port, self.viser_port, self.sim_port_base = base, base + 1, base + 2
        if self.home is None:
            self.home = Path(tempfile.mkdtemp(prefix="gcs-serve-"))
        program = self.program or (sys.executable, "-m", "gcs")
        args = [*program, "serve", "--host", self.host, "--port", str(self.port),
                "--viser-port", str(self.viser_port), "--sim-port-base", str(self.sim_port_base),
                "--source", self.source]
        if self.config is not None:
            config_path = self.home / "config.toml"
            config_path.write_text(tomli_w.dumps(self.config))
            args += ["--config", str(config_path)]
        args += ["--record", str(self.record_dir)] if self.record else ["--no-record"]
        if self.token is not None:
            args += ["--token", self.token]
        if self.link_faults is not None:
            args += ["--link-faults", self.link_faults]
        if self.plant is not None:
            args += ["--plant", str(self.plant)]
        env = {**os.environ, "HOME": str(self.home), "XDG_CONFIG_HOME": str(self.home / ".config"),
               "XDG_DATA_HOME": str(self.home / ".local" / "share")}
        env.pop("GCS_CONFIG", None)
        if self.program:
            env.pop("PYTHONPATH", None)
        with open(self.log_path, "w") as log_file:
            self.process = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=log_file,
                                            stderr=subprocess.STDOUT, env=env,
                                            cwd=self.home if self.program else None,
                                            process_group=0 if self.process_group else None)
        if not wait:
            return
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                code, output = self.process.returncode, self.output()
                self.stop()
                raise GcsError(f"gcs serve exited with {code}: {output}")
            if self.token is None and not is_loopback(self.host):
                self.token = self._printed_token()
            status = self._try_status()
            if status is not None and status["link"]["connected"] and status["counters"]["frames_processed"] > 0:
                self.sim_pid = status["processes"]["simulator"]
                return
            time.sleep(0.2)
        output = self.output()
        self.stop()
        raise GcsError(f"gcs serve was not ready in {self.start_timeout_s:.0f} s: {output}")

    def stop(self) -> None:
        """Stop the station as Ctrl-C does (its lifespan stops the simulated drone), kill if stuck;
        remove its home."""
        if self.process is not None:
            if self.process.poll() is None:
                self.process.send_signal(signal.SIGINT)
                try:
                    self.process.wait(STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    self.process.kill()
                    self.process.wait()
            if self._sim_alive():
                os.kill(self.sim_pid, signal.SIGKILL)  # the station could not end it
            self.process = None
        if self.home is not None:
            shutil.rmtree(self.home, ignore_errors=True)
            self.home = None

    def output(self) -> str:
        """What the station printed so far (stdout and stderr)."""
        path = self.log_path
        return "" if path is None or not path.exists() else path.read_text(errors="replace")

    def headers(self) -> dict[str, str]:
        return {} if self.token is None else {"Authorization": f"Bearer {self.token}"}

    def status(self) -> dict:
        """``GET /api/status`` (with the token if there is one)."""
        request = urllib.request.Request(self.base_url + "/api/status", headers=self.headers())
        with urllib.request.urlopen(request, timeout=5) as response:
            return json.loads(response.read())

    def _try_status(self) -> dict | None:
        try:
            return self.status()
        except (urllib.error.URLError, http.client.HTTPException, ConnectionError, TimeoutError, json.JSONDecodeError):
            return None  # not listening yet (HTTPException: a socket connected to itself, as above)

    def _printed_token(self) -> str | None:
        marker = "needs the token "
        for line in self.output().splitlines():
            if marker in line:
                return line.split(marker, 1)[1].split()[0]
        return None

    def _sim_alive(self) -> bool:
        """Whether our simulated drone still runs (checked by its command line: pids are reused)."""
        if self.sim_pid is None:
            return False
        try:
            cmdline = Path(f"/proc/{self.sim_pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            return False
        return b"sim" in cmdline and str(self.sim_port_base).encode() in cmdline

    def __enter__(self) -> ServeProcess:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
