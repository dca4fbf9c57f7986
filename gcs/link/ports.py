"""Binding a drone's ports with an error that says which port is held, and by whom.

A port in use is the usual reason a simulated drone or a relay cannot start (another station,
or a process left over from one). :func:`port_in_use` turns the bind's ``OSError`` into a
:class:`~gcs.errors.LinkError` naming the port and, when ``/proc`` tells (Linux, a process of the
same user), the process that holds it.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from gcs.errors import LinkError

PROC = Path("/proc")


def _socket_inodes(port: int, kind: str) -> set[str]:
    """The inodes of the sockets of ``kind`` (``tcp``/``udp``) bound to ``port``, from ``/proc/net``."""
    inodes = set()
    for table in (f"{kind}", f"{kind}6"):
        try:
            lines = (PROC / "net" / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 9 and int(fields[1].rsplit(":", 1)[1], 16) == port and fields[9] != "0":
                inodes.add(fields[9])
    return inodes


def port_holder(port: int, kind: str) -> tuple[int, str] | None:
    """The process holding ``port`` over ``kind`` (``tcp``/``udp``): ``(pid, command line)``, or
    ``None`` when ``/proc`` does not say (another user's process, no ``/proc``)."""
    links = {f"socket:[{inode}]" for inode in _socket_inodes(port, kind)}
    if not links:
        return None
    for proc in PROC.glob("[0-9]*"):
        try:
            fds = list((proc / "fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(fd) in links:
                    cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
                    return int(proc.name), cmdline
            except OSError:
                continue
    return None


def port_in_use(exc: OSError, what: str, host: str, port: int, kind: str) -> LinkError | OSError:
    """The error to raise for a failed bind of ``what`` (``"navdata"``...) on ``host:port``: a
    :class:`LinkError` that names the port and its holder when the port is in use, else ``exc``."""
    if exc.errno != errno.EADDRINUSE:
        return exc
    holder = port_holder(port, kind)
    by = "" if holder is None else f" by pid {holder[0]} ({holder[1]})"
    return LinkError(f"the {what} port {host}:{port}/{kind} is held{by}: end that process or move the ports")
