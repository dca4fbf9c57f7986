"""The station's folder of recordings: where a new one goes, what is there, and the size cap."""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import time
from pathlib import Path

log = logging.getLogger(__name__)

SUFFIX = ".mcap"


def default_directory() -> Path:
    """``$XDG_DATA_HOME/gcs/recordings``, or ``~/.local/share/gcs/recordings``."""
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "gcs" / "recordings"


def file_name(source: str, started: float) -> str:
    """``YYYYmmdd-HHMMSS-<source>.mcap``, the source made file-safe (``ardrone://192.168.1.1`` →
    ``ardrone-192.168.1.1``)."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "-", source.replace("://", "-")).strip("-") or "source"
    return time.strftime("%Y%m%d-%H%M%S", time.localtime(started)) + f"-{safe}{SUFFIX}"


@dataclasses.dataclass(frozen=True)
class RecordingFile:
    """One recording on disk."""

    name: str
    bytes: int
    modified: float


class RecordingLibrary:
    """A folder of recordings with a size cap, oldest removed first.

    Args:
        directory: the folder (made when the first recording starts).
        max_total_bytes: the cap on the recordings' total size.
    """

    def __init__(self, directory: str | Path, max_total_bytes: int) -> None:
        self.directory = Path(directory)
        self.max_total_bytes = max_total_bytes

    def new_path(self, source: str) -> Path:
        """A path for a recording starting now, not taken yet."""
        started = time.time()
        path = self.directory / file_name(source, started)
        k = 1
        while path.exists():
            k += 1
            path = self.directory / file_name(source, started).replace(SUFFIX, f"-{k}{SUFFIX}")
        return path

    def files(self) -> list[RecordingFile]:
        """The recordings, newest first."""
        if not self.directory.is_dir():
            return []
        found = []
        for path in self.directory.glob(f"*{SUFFIX}"):
            try:
                stat = path.stat()
            except OSError:
                continue
            found.append(RecordingFile(path.name, stat.st_size, stat.st_mtime))
        return sorted(found, key=lambda f: f.modified, reverse=True)

    def enforce_cap(self, keep: Path | None = None) -> list[str]:
        """Remove the oldest recordings until the total is within the cap; never ``keep``. The
        names removed."""
        files = self.files()
        total = sum(f.bytes for f in files)
        removed = []
        for old in reversed(files):
            if total <= self.max_total_bytes:
                break
            path = self.directory / old.name
            if keep is not None and path == keep:
                continue
            try:
                path.unlink()
            except OSError as exc:
                log.warning("recordings: cannot remove %s: %s", path, exc)
                continue
            total -= old.bytes
            removed.append(old.name)
            log.info("recordings: removed %s (over the %.0f MB cap)", old.name, self.max_total_bytes / 1e6)
        return removed
