"""gcs.slam is math: numpy, scipy, OpenCV and gcs's shared pieces, no I/O."""

from __future__ import annotations

import ast
from pathlib import Path

import gcs.slam

FORBIDDEN = {"socket", "asyncio", "fastapi", "uvicorn", "viser", "websockets", "gcs.link", "gcs.server", "pathlib",
             "gcs.record"}


def test_slam_imports_no_io():
    for path in Path(gcs.slam.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                assert not any(name == f or name.startswith(f + ".") for f in FORBIDDEN), f"{path.name}: {name}"
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                assert node.func.id not in ("open", "print"), f"{path.name}: {node.func.id}()"
