"""A child process that ends with its parent, however the parent ends (``kill -9`` included).

A process killed with SIGKILL cannot stop its children; left running, the simulated drone would
keep holding the drone's ports and the next station could not start its own. So each child of
the station holds on to it twice, and either way suffices:

- the kernel's parent-death signal (Linux, ``prctl(PR_SET_PDEATHSIG)``), asked for by the child
  itself as it starts; the parent may already have died before the call, so the child then
  checks that its parent is still the one that started it;
- a pipe from the parent that the child watches: the parent's end closes when the parent ends,
  whatever ends it, and the child sees the end of the pipe. This works where ``prctl`` does not.

The kernel sends the signal when the *thread* that started the child ends, so a parent starts
its children from a thread that lives as long as they should.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from typing import BinaryIO

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel for ``sig`` when the parent ends; end at once if ``parent_pid`` is no longer
    this process's parent (it died before the call, and the process was handed to another).

    Returns:
        Whether the kernel took the request (``False`` off Linux: watch a pipe instead, :func:`watch_pipe`).
    """
    asked = False
    if sys.platform.startswith("linux"):
        try:
            asked = ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
        except (OSError, AttributeError):
            asked = False
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), sig)
    return asked


def watch_pipe(stream: BinaryIO, sig: int = signal.SIGTERM) -> threading.Thread:
    """Send this process ``sig`` (from a daemon thread) once ``stream`` ends: its writer, the
    parent, is gone; the same end as the parent-death signal's. Whatever the parent writes into
    the pipe is read and ignored."""

    def watch() -> None:
        try:
            while stream.read(4096):
                pass
        except (OSError, ValueError):
            pass
        os.kill(os.getpid(), sig)

    thread = threading.Thread(target=watch, name="lifeline", daemon=True)
    thread.start()
    return thread
