"""A child ends with its parent whatever kills the parent: the parent-death signal, and the pipe.

Real processes: a parent that starts a child and is killed with SIGKILL, and a child whose only
hold on its parent is a pipe (the parent-death signal not asked for, as where prctl is absent).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

GONE_WITHIN_S = 2.0


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_gone(pid: int, timeout_s: float) -> float:
    """Seconds until ``pid`` is gone; fails the test past ``timeout_s``."""
    start = time.monotonic()
    while alive(pid):
        if time.monotonic() - start > timeout_s:
            os.kill(pid, signal.SIGKILL)
            pytest.fail(f"pid {pid} still runs {timeout_s} s after its parent's end")
        time.sleep(0.02)
    return time.monotonic() - start


CHILD = """
import sys, time
from gcs.lifeline import die_with_parent, watch_pipe
if sys.argv[1] == "signal":
    print(die_with_parent(int(sys.argv[2])), flush=True)
else:
    watch_pipe(sys.stdin.buffer)
    print("watching", flush=True)
time.sleep(60)
"""

PARENT = """
import os, subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2], str(os.getpid())],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
print(child.pid, child.stdout.readline().strip(), flush=True)
time.sleep(60)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
@pytest.mark.parametrize("hold", ["signal", "pipe"])
def test_a_child_ends_when_its_parent_is_killed(hold):
    parent = subprocess.Popen([sys.executable, "-c", PARENT, CHILD, hold], stdout=subprocess.PIPE, text=True)
    try:
        child_pid, said = parent.stdout.readline().split()
        assert said == ("True" if hold == "signal" else "watching")
        assert alive(int(child_pid))
        parent.kill()  # SIGKILL: the parent cannot stop its child
        parent.wait()
        wait_gone(int(child_pid), GONE_WITHIN_S)
    finally:
        parent.kill()
        parent.stdout.close()


def test_a_child_whose_parent_died_before_it_asked_ends_at_once():
    # The race: the parent is gone before the child's request; its parent is then another process.
    child = subprocess.run([sys.executable, "-c", CHILD, "signal", str(os.getpid() + 10_000_000)],
                           capture_output=True, text=True, timeout=30)
    assert child.returncode == -signal.SIGTERM, child.stderr
