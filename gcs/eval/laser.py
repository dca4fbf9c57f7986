"""The laser range finder scored against the simulator's truth, frame by frame (``gcs eval --laser``).

The simulator knows, for each frame it renders, whether it drew the laser dot and the true range
along the ray. :class:`LaserScore` compares the station's reading of the *decoded* frame (the
render went through the H.264 encoder and decoder, as on the wire) with that truth:

- on frames **without a dot** (the ray hits nothing within range, or the hit is hidden or outside
  the image): the share where the finder still reports a range (``false_dot_percent``), and how
  many of those are near (below ``NEAR_M``: a false near dot stops or turns the drone);
- on frames **with a dot**: the share where it reports a range (``detected_percent``), the median
  absolute range error of those, and the share of *all* dot frames whose range is within 0.2 m and
  within 10 % (a missed dot counts as not within), also per band of true range;
- why the dot frames it missed were missed (the reading's reason).

Counts add up over runs (:func:`summarize`), so a table's figures are over all its frames.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from gcs.messages import LaserReading

NEAR_M = 1.2  # a false dot nearer than this is one the autopilot acts on
WITHIN_M = 0.2
WITHIN_FRACTION = 0.10
RANGE_BANDS_M = ((0.0, 1.2), (1.2, 2.5), (2.5, math.inf))  # the true range's bands on dot frames


def _band_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g} m" if math.isfinite(hi) else f"{lo:g} m+"


class LaserScore:
    """The finder's readings against the truth's dot, accumulated frame by frame (module doc)."""

    def __init__(self) -> None:
        self.no_dot_frames = 0
        self.false_dots = 0
        self.false_dots_near = 0
        self.dot_frames = 0
        self.detected = 0
        self.within_m = 0
        self.within_fraction = 0
        self.errors_m: list[float] = []
        self.missed: Counter[str] = Counter()
        self.bands = [[0, 0, 0] for _ in RANGE_BANDS_M]  # per band: dot frames, detected, within 0.2 m

    def add(self, true_pixel: tuple[float, float] | None, true_range_m: float, reading: LaserReading) -> None:
        """One frame: the dot the simulator drew (``None``: none) at ``true_range_m``, and the reading."""
        found = reading.valid and math.isfinite(reading.range_m)
        if true_pixel is None or not math.isfinite(true_range_m):
            self.no_dot_frames += 1
            if found:
                self.false_dots += 1
                self.false_dots_near += reading.range_m < NEAR_M
            return
        self.dot_frames += 1
        band = next(i for i, (lo, hi) in enumerate(RANGE_BANDS_M) if lo <= true_range_m < hi)
        self.bands[band][0] += 1
        if not found:
            self.missed[reading.reason or "invalid"] += 1
            return
        error = abs(reading.range_m - true_range_m)
        self.detected += 1
        self.bands[band][1] += 1
        self.errors_m.append(round(error, 4))
        if error <= WITHIN_M:
            self.within_m += 1
            self.bands[band][2] += 1
        self.within_fraction += error <= WITHIN_FRACTION * true_range_m

    def counts(self) -> dict:
        """The raw counts (JSON-ready), which :func:`summarize` adds up over runs."""
        return {"no_dot_frames": self.no_dot_frames, "false_dots": self.false_dots,
                "false_dots_near": self.false_dots_near, "dot_frames": self.dot_frames, "detected": self.detected,
                "within_0_2_m": self.within_m, "within_10_percent": self.within_fraction,
                "errors_m": sorted(self.errors_m), "missed": dict(self.missed),
                "bands": {_band_name(*b): dict(zip(("dot_frames", "detected", "within_0_2_m"), n))
                          for b, n in zip(RANGE_BANDS_M, self.bands)}}


def _percent(part: int, whole: int) -> float | None:
    return round(100.0 * part / whole, 1) if whole else None


def figures(counts: dict) -> dict:
    """Rates from :meth:`LaserScore.counts` (or their sum): the module doc's figures."""
    errors = counts["errors_m"]
    return {
        "no_dot_frames": counts["no_dot_frames"],
        "false_dot_percent": _percent(counts["false_dots"], counts["no_dot_frames"]),
        "false_dot_near_percent": _percent(counts["false_dots_near"], counts["no_dot_frames"]),
        "dot_frames": counts["dot_frames"],
        "detected_percent": _percent(counts["detected"], counts["dot_frames"]),
        "median_error_m": round(float(np.median(errors)), 4) if errors else None,
        "within_0_2_m_percent": _percent(counts["within_0_2_m"], counts["dot_frames"]),
        "within_10_percent_percent": _percent(counts["within_10_percent"], counts["dot_frames"]),
        "missed": dict(sorted(counts["missed"].items(), key=lambda kv: -kv[1])),
        "bands": {name: {"dot_frames": b["dot_frames"], "detected_percent": _percent(b["detected"], b["dot_frames"]),
                         "within_0_2_m_percent": _percent(b["within_0_2_m"], b["dot_frames"])}
                  for name, b in counts["bands"].items()},
    }


_FRAME_COUNTS = ("no_dot_frames", "false_dots", "false_dots_near", "dot_frames", "detected", "within_0_2_m",
                 "within_10_percent")  # the plain counts of LaserScore.counts, summed as they are


def add_counts(many: list[dict]) -> dict:
    """The sum of several runs' :meth:`LaserScore.counts`."""
    total = {**dict.fromkeys(_FRAME_COUNTS, 0), "errors_m": [], "missed": Counter(), "bands": {}}
    for counts in many:
        for key in _FRAME_COUNTS:
            total[key] += counts[key]
        total["errors_m"].extend(counts["errors_m"])
        total["missed"].update(counts["missed"])
        for name, band in counts["bands"].items():
            into = total["bands"].setdefault(name, {"dot_frames": 0, "detected": 0, "within_0_2_m": 0})
            for key in into:
                into[key] += band[key]
    total["missed"] = dict(total["missed"])
    return total


def summarize(runs: list[dict]) -> dict:
    """The finder's figures over all the runs and per scenario (each run's ``laser_counts``)."""
    scored = [r for r in runs if r.get("laser_counts") is not None]
    per_scenario = {name: figures(add_counts([r["laser_counts"] for r in scored if r["scenario"] == name]))
                    for name in dict.fromkeys(r["scenario"] for r in scored)}
    return {"all": figures(add_counts([r["laser_counts"] for r in scored])), "per_scenario": per_scenario}


def _text(value, unit: str = "") -> str:
    return "–" if value is None else f"{value}{unit}"


def print_laser(summary: dict) -> None:
    """The finder's table (one row per scenario and the whole), as Markdown."""
    print("| scenario | no-dot frames | false dot [%] | of them near [%] | dot frames | detected [%] "
          "| median error [m] | within 0.2 m [%] | within 10 % [%] |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = [*summary["per_scenario"].items(), ("**all**", summary["all"])]
    for name, f in rows:
        print(f"| {name} | {f['no_dot_frames']} | {_text(f['false_dot_percent'])} | "
              f"{_text(f['false_dot_near_percent'])} | {f['dot_frames']} | {_text(f['detected_percent'])} | "
              f"{_text(f['median_error_m'])} | {_text(f['within_0_2_m_percent'])} | "
              f"{_text(f['within_10_percent_percent'])} |")
    print()
    print("| true range | dot frames | detected [%] | within 0.2 m [%] |")
    print("|---|---|---|---|")
    for name, b in summary["all"]["bands"].items():
        print(f"| {name} | {b['dot_frames']} | {_text(b['detected_percent'])} | {_text(b['within_0_2_m_percent'])} |")
    missed = summary["all"]["missed"]
    if missed:
        print()
        print("dot frames missed: " + ", ".join(f"{reason} {n}" for reason, n in missed.items()))


__all__ = ["NEAR_M", "LaserScore", "add_counts", "figures", "print_laser", "summarize"]
