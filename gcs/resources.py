"""Files the package ships beside its code: the dashboard (``gcs/web``) and the sample recordings
(``gcs/recordings``), which a command names by their stem: ``gcs replay corridor``.

They are package data, found with :mod:`importlib.resources` wherever the package is installed
(a wheel, an editable checkout), never by a path relative to a source tree.
"""

from __future__ import annotations

import atexit
import contextlib
from importlib.resources import as_file, files
from pathlib import Path

from gcs.errors import RecordingError

SAMPLE_SUFFIX = ".mcap"

# as_file gives a real path for the life of its context: a file or folder on disk is itself; one
# inside an archive is extracted (a folder needs Python 3.12 for that) and removed when the process ends.
_extracted = contextlib.ExitStack()
atexit.register(_extracted.close)


def package_path(*parts: str) -> Path:
    """A real file-system path to ``gcs/<parts...>``, for code that needs one (StaticFiles)."""
    return _extracted.enter_context(as_file(files("gcs").joinpath(*parts)))


def web_dir() -> Path:
    """The dashboard's folder: plain HTML, CSS and ES modules."""
    return package_path("web")


def sample_names() -> list[str]:
    """The names of the sample recordings (``corridor``, ``office``), sorted; none when the
    installation lacks them (every command still works)."""
    folder = files("gcs").joinpath("recordings")
    if not folder.is_dir():
        return []
    return sorted(entry.name.removesuffix(SAMPLE_SUFFIX) for entry in folder.iterdir()
                  if entry.name.endswith(SAMPLE_SUFFIX))


def sample_path(name: str) -> Path:
    """The sample recording called ``name``.

    Raises:
        RecordingError: there is no sample of that name (the message lists the ones there are).
    """
    if name not in sample_names():
        raise RecordingError(f"no sample recording {name!r}; the samples are: {', '.join(sample_names())}")
    return package_path("recordings", name + SAMPLE_SUFFIX)


def recording_argument(text: str) -> str:
    """A recording named on the command line: a path as it is, or a sample's name
    (``gcs replay corridor``) when no file of that name exists."""
    if text in sample_names() and not Path(text).exists():
        return str(sample_path(text))
    return text
