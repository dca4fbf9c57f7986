"""``gcs laser calibrate SAMPLES.csv``: fit the laser range finder and write it to the config.

The CSV has the header ``delta_y_px,range_m`` and one measured sample per row: the dot's offset
below the focal centre and the true range to the surface. The fit (:func:`gcs.vision.laser.
fit_calibration`) minimises the relative range error; m, b and h go into the ``[laser]`` section of
the config file (``--config PATH``, else :func:`gcs.config.default_path`) unless ``--no-write``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np

from gcs.config import Config, default_path, load, save_section
from gcs.errors import ConfigError
from gcs.vision.laser import LaserFit, fit_calibration, range_from_delta_y

HEADER = ("delta_y_px", "range_m")
MAX_FILE_BYTES = 1 << 20  # a calibration has tens of rows; anything this large is not one


def read_samples(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The (δy [px], range [m]) columns of a calibration CSV.

    Raises:
        ConfigError: the file is missing, too large, not text, has another header, a row that is
            not two finite numbers, a range ≤ 0, or fewer than 2 rows.
    """
    file = Path(path)
    try:
        if file.stat().st_size > MAX_FILE_BYTES:
            raise ConfigError(f"{file}: {file.stat().st_size} bytes, more than a calibration CSV can be")
        text = file.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise ConfigError(f"{file}: cannot read the samples: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{file}: not a text file ({exc.reason})") from exc
    rows = [row for row in csv.reader(io.StringIO(text)) if any(cell.strip() for cell in row)]
    if not rows:
        raise ConfigError(f"{file}: empty; expected the header {','.join(HEADER)}")
    header = tuple(cell.strip() for cell in rows[0])
    if header != HEADER:
        raise ConfigError(f"{file}: header {','.join(header)!r}; expected {','.join(HEADER)!r}")
    delta_y, range_m = [], []
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != 2:
            raise ConfigError(f"{file}:{line}: expected 2 values (delta_y_px, range_m), got {len(row)}")
        try:
            dy, rng = (float(cell) for cell in row)
        except ValueError:
            raise ConfigError(f"{file}:{line}: expected two numbers, got {','.join(row)!r}") from None
        if not (math.isfinite(dy) and math.isfinite(rng)):
            raise ConfigError(f"{file}:{line}: values must be finite, got {','.join(row)!r}")
        if rng <= 0:
            raise ConfigError(f"{file}:{line}: range_m must be > 0, got {rng}")
        delta_y.append(dy)
        range_m.append(rng)
    if len(delta_y) < 2:
        raise ConfigError(f"{file}: {len(delta_y)} sample row(s); at least 2 are needed to fit m and b")
    return np.array(delta_y), np.array(range_m)


def report(fit: LaserFit, delta_y: np.ndarray, range_m: np.ndarray) -> dict:
    """The fit and its per-row errors, as printed by ``--json``."""
    predicted = range_from_delta_y(delta_y, fit.m_rad_per_px, fit.b_rad, fit.baseline_m)
    errors = 100.0 * fit.relative_errors
    return {
        "m": fit.m_rad_per_px,
        "b": fit.b_rad,
        "h": fit.baseline_m,
        "h_fitted": fit.baseline_fitted,
        "h_relative_std": fit.baseline_rel_std if math.isfinite(fit.baseline_rel_std) else None,
        "rows": [
            {"delta_y_px": float(dy), "range_m": float(r), "predicted_m": float(p), "error_percent": float(e)}
            for dy, r, p, e in zip(delta_y, range_m, predicted, errors, strict=True)
        ],
        "mean_abs_error_percent": float(np.mean(np.abs(errors))),
    }


def main(args: argparse.Namespace) -> int:
    """The ``gcs laser calibrate`` handler."""
    if args.baseline is not None and not (math.isfinite(args.baseline) and args.baseline > 0):
        raise ConfigError(f"--baseline must be a positive number of metres, got {args.baseline}")
    config_path = Path(args.config) if args.config else default_path()
    config = load(config_path) if config_path.exists() else Config()
    delta_y, range_m = read_samples(args.samples)
    fit = fit_calibration(delta_y, range_m, baseline_m=args.baseline, fallback_baseline_m=config.laser.baseline_m)
    result = report(fit, delta_y, range_m)
    if not args.no_write:
        laser = dataclasses.replace(config.laser, m_rad_per_px=fit.m_rad_per_px, b_rad=fit.b_rad, baseline_m=fit.baseline_m)
        result["written_to"] = str(save_section(config_path, "laser", laser))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    how = "fitted" if fit.baseline_fitted else ("given" if args.baseline is not None else "held (not determined by the samples)")
    print(f"m = {fit.m_rad_per_px:.6g} rad/px, b = {fit.b_rad:.6g} rad, h = {fit.baseline_m:.4g} m ({how})")
    print(f"{'delta_y_px':>11} {'range_m':>8} {'predicted_m':>11} {'error_%':>8}")
    for row in result["rows"]:
        print(f"{row['delta_y_px']:11.4f} {row['range_m']:8.3f} {row['predicted_m']:11.4f} {row['error_percent']:8.2f}")
    print(f"mean |error| = {result['mean_abs_error_percent']:.2f} %")
    if "written_to" in result:
        print(f"written to [laser] of {result['written_to']}")
    return 0
