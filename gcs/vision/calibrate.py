"""``gcs laser calibrate SAMPLES.csv``: fit the laser range finder and write it to the drone it belongs to.

The CSV has the header ``delta_y_px,range_m`` and one measured sample per row: the dot's offset
below the focal centre and the true range to the surface. The fit (:func:`gcs.vision.laser.
fit_calibration`) minimises the relative range error. A calibration is measured on one drone, so
m, b and h go into the ``[laser]`` section of that drone's profile (``--source ardrone://HOST``:
:func:`gcs.config.drone_profile_path`, which ``gcs serve --source ardrone://HOST`` loads over the
config), or of a file named on the command line (``--output FILE``); never into the config by
default, where the simulated drone's laser model lives. ``--no-write`` only reports the fit.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import tomllib
from pathlib import Path

import numpy as np

from gcs.config import ardrone_host, drone_profile_path, from_dict, load, save_section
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


WRITTEN = ("m_rad_per_px", "b_rad", "baseline_m")  # what a calibration measures; the rest of [laser] is left


def destination(args: argparse.Namespace) -> Path | None:
    """The file the calibration goes to (unless ``--no-write``): the drone's profile or
    ``--output``; ``None`` when neither is named, with ``--no-write``.

    Raises:
        ConfigError: neither named, or a source that is not a real drone (the simulated drone's
            laser model is the config itself, not a calibration to overwrite).
    """
    if args.source is not None:
        host = ardrone_host(args.source)
        if host is None:
            raise ConfigError(f"--source {args.source}: a calibration belongs to a real drone, --source ardrone://HOST "
                              "(the simulated drone's laser model is the config's [laser], not measured); "
                              "or name a file with --output FILE")
        path = drone_profile_path(host)
    elif args.output is not None:
        path = Path(args.output)
    elif args.no_write:
        return None
    else:
        raise ConfigError("which drone was this measured on? --source ardrone://HOST writes its profile "
                          f"({drone_profile_path('HOST')}, which gcs serve --source ardrone://HOST loads); "
                          "--output FILE writes FILE; --no-write only reports the fit")
    return path


def _laser_section(path: Path) -> dict:
    """The ``[laser]`` table the file has now (empty when the file or the table does not exist)."""
    if not path.exists():
        return {}
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError) as exc:
        raise ConfigError(f"{path}: not valid TOML, not overwriting it: {exc}") from exc
    laser = data.get("laser", {})
    return laser if isinstance(laser, dict) else {}


def main(args: argparse.Namespace) -> int:
    """The ``gcs laser calibrate`` handler."""
    if args.baseline is not None and not (math.isfinite(args.baseline) and args.baseline > 0):
        raise ConfigError(f"--baseline must be a positive number of metres, got {args.baseline}")
    target = destination(args)
    config = load(args.config)
    before = {} if target is None else _laser_section(target)
    if before:  # what the file holds is the starting point: its baseline, its max_range_m
        config = from_dict({"laser": before}, where=str(target), base=config)
    in_force = config.laser
    delta_y, range_m = read_samples(args.samples)
    fit = fit_calibration(delta_y, range_m, baseline_m=args.baseline, fallback_baseline_m=config.laser.baseline_m)
    result = report(fit, delta_y, range_m)
    writing = target is not None and not args.no_write
    if writing:
        laser = dataclasses.replace(config.laser, m_rad_per_px=fit.m_rad_per_px, b_rad=fit.b_rad, baseline_m=fit.baseline_m)
        result["written_to"] = str(save_section(target, "laser", laser, fields=WRITTEN))
        result["previous"] = {name: before.get(name) for name in WRITTEN}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    how = "fitted" if fit.baseline_fitted else ("given" if args.baseline is not None else "held (not determined by the samples)")
    print(f"m = {fit.m_rad_per_px:.6g} rad/px, b = {fit.b_rad:.6g} rad, h = {fit.baseline_m:.4g} m ({how})")
    print(f"{'delta_y_px':>11} {'range_m':>8} {'predicted_m':>11} {'error_%':>8}")
    for row in result["rows"]:
        print(f"{row['delta_y_px']:11.4f} {row['range_m']:8.3f} {row['predicted_m']:11.4f} {row['error_percent']:8.2f}")
    print(f"mean |error| = {result['mean_abs_error_percent']:.2f} %")
    if writing:
        loaded_by = f" (gcs serve --source {args.source} loads it)" if args.source is not None else ""
        print(f"written to [laser] of {result['written_to']}{loaded_by}:")
        for name in WRITTEN:
            old = before.get(name)
            was = f"{old:.6g}" if old is not None else f"(not set there; {getattr(in_force, name):.6g} from the config)"
            print(f"  {name:>12}: {was} -> {getattr(laser, name):.6g}")
    return 0
