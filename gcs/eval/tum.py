"""Trajectories in the TUM RGB-D format, which evo and most SLAM tools read.

One pose per line, ``t x y z qx qy qz qw``: time [s], position of B in W [m], and the orientation
``q_WB`` with the scalar **last** (gcs keeps quaternions wxyz everywhere else; the reorder happens
here and nowhere else). Lines starting with ``#`` are comments.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gcs.errors import EvalError

MAX_LINE_CHARS = 1024  # a longer line is not a pose


def write_tum(path: str | Path, t_s: np.ndarray, p_B_in_W_m: np.ndarray, q_WB: np.ndarray, comment: str = "") -> Path:
    """Write a trajectory as TUM text.

    Args:
        path: the file to write (parents are created).
        t_s: (N,) times [s].
        p_B_in_W_m: (N, 3) positions [m].
        q_WB: (N, 4) wxyz orientations.
        comment: an optional first line, written after ``# ``.

    Returns:
        The path written.
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    p = np.asarray(p_B_in_W_m, dtype=float).reshape(-1, 3)
    q = np.asarray(q_WB, dtype=float).reshape(-1, 4)
    if not len(t) == len(p) == len(q):
        raise EvalError(
            f"TUM: expected equal numbers of times, positions and quaternions, got {len(t)}, {len(p)}, {len(q)}"
        )
    rows = np.column_stack([t, p, q[:, 1:], q[:, :1]])
    file = Path(path)
    file.parent.mkdir(parents=True, exist_ok=True)
    header = f"# {comment}\n" if comment else ""
    file.write_text(header + "".join(" ".join(f"{v:.9f}" for v in row) + "\n" for row in rows))
    return file


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a TUM trajectory.

    Returns:
        ``(t_s, p_B_in_W_m, q_WB)``: (N,), (N, 3) and (N, 4) wxyz arrays, the quaternions
        normalised.

    Raises:
        EvalError: the file is missing, not text, or a line is not eight finite numbers with a
            non-zero quaternion (the message names the line).
    """
    file = Path(path)
    try:
        text = file.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise EvalError(f"{file}: cannot read a TUM trajectory: {exc}") from exc
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if len(line) > MAX_LINE_CHARS:
            raise EvalError(f"{file}:{number}: line of {len(line)} characters is not a TUM pose")
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise EvalError(f"{file}:{number}: expected 8 numbers 't x y z qx qy qz qw', got {len(fields)}")
        try:
            values = [float(f) for f in fields]
        except ValueError as exc:
            raise EvalError(f"{file}:{number}: not a number: {exc}") from exc
        if not np.all(np.isfinite(values)):
            raise EvalError(f"{file}:{number}: values must be finite")
        if np.linalg.norm(values[4:]) < 1e-9:
            raise EvalError(f"{file}:{number}: zero quaternion")
        rows.append(values)
    data = np.array(rows, dtype=float).reshape(-1, 8)
    q = np.column_stack([data[:, 7], data[:, 4:7]])
    if len(q):
        q /= np.linalg.norm(q, axis=1, keepdims=True)
    return data[:, 0], data[:, 1:4], q
