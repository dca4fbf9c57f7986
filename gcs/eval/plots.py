"""The paper's Figs 6–11 from an evaluation run, as PNG files (matplotlib, Agg, no pyplot).

Figs 6–8: position along X, Y and Z over time, truth against IMU-only and EKF; Figs 9–11: roll,
pitch and yaw *errors* (estimate minus truth, ZYX Euler angles of ``q_WB``, wrapped) of IMU-only
and EKF. W is the take-off frame (x forward, y left, z up). IMU-only runs off the scale within
seconds, as it does in the paper; the position plots clip their y range to the truth's span plus a
margin so that the truth and the EKF stay readable, and say so in the legend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gcs.eval.metrics import attitude_errors_rad
from gcs.eval.scoring import EvalRun, Track

POSITION_FIGURES = (("fig06_x.png", 0, "X"), ("fig07_y.png", 1, "Y"), ("fig08_z.png", 2, "Z"))
ATTITUDE_FIGURES = (("fig09_roll_error.png", 0, "roll (φ)"), ("fig10_pitch_error.png", 1, "pitch (θ)"),
                    ("fig11_yaw_error.png", 2, "yaw (ψ)"))
CLIP_MARGIN_M = 2.0  # position plots show the truth's range ± this


def _estimates(run: EvalRun) -> list[tuple[str, Track, str]]:
    tracks = [("IMU only", run.imu, "tab:red")]
    if run.ekf is not None:
        tracks.append(("EKF", run.ekf, "tab:blue"))
    return tracks


def _save(figure: Figure, path: Path) -> Path:
    FigureCanvasAgg(figure)
    figure.savefig(path, dpi=100)
    return path


def _title(run: EvalRun, what: str) -> str:
    return f"{what} — {run.scenario}, seed {run.seed}"


def write_figures(run: EvalRun, directory: str | Path) -> list[Path]:
    """Write Figs 6–11 of the run into ``directory`` (created); returns the six paths."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    t = run.t_s
    for name, axis, label in POSITION_FIGURES:
        figure = Figure(figsize=(8, 4), layout="constrained")
        ax = figure.add_subplot()
        truth = run.truth.p_B_in_W_m[:, axis]
        ax.plot(t, truth, color="black", label="truth")
        low, high = truth.min() - CLIP_MARGIN_M, truth.max() + CLIP_MARGIN_M
        for legend, track, colour in _estimates(run):
            values = track.p_B_in_W_m[:, axis]
            clipped = bool(np.any((values < low) | (values > high)))
            ax.plot(t, values, color=colour, label=legend + (" (clipped)" if clipped else ""))
        ax.set_ylim(low, high)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{label} [m]")
        ax.set_title(_title(run, f"Vehicle position along {label}"))
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
        written.append(_save(figure, out / name))
    errors = {
        legend: np.degrees(attitude_errors_rad(track.q_WB, run.truth.q_WB)) for legend, track, _ in _estimates(run)
    }
    for name, axis, label in ATTITUDE_FIGURES:
        figure = Figure(figsize=(8, 4), layout="constrained")
        ax = figure.add_subplot()
        for legend, _, colour in _estimates(run):
            ax.plot(t, errors[legend][:, axis], color=colour, label=legend)
        ax.axhline(0.0, color="black", linewidth=0.8)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{label} error [deg]")
        ax.set_title(_title(run, f"Vehicle orientation error in {label}"))
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
        written.append(_save(figure, out / name))
    return written
