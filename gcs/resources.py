"""Files the package ships beside its code: the dashboard (``gcs/web``).

It is package data, found with :mod:`importlib.resources` wherever the package is installed
(a wheel, an editable checkout), never by a path relative to a source tree.
"""

from __future__ import annotations

import atexit
import contextlib
from importlib.resources import as_file, files
from pathlib import Path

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
