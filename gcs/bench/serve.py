"""``gcs bench serve``: the station in flight under load, 20 video viewers and REST polling at 10 Hz.

Each run is one live flight (:func:`gcs.eval.live.fly_live`): a real ``gcs serve`` on its simulated
drone, waiting briefly on the ground, then taking off, acquiring the known target and flying the
corridor's free path with the live evaluation's pilot over REST, while ``VIEWERS`` WebSocket
viewers drain the video and ``/api/status`` is polled at ``POLL_HZ``. The figures are those of the
flight window, from the station's own counters (:func:`gcs.eval.live._station_figures`):

- ``vision_fraction``: frames through vision / frames that arrived (goal ≥ 0.95);
- ``estimator_fraction``, ``estimator_fps``: frames through the estimators (dead reckoning and
  the EKF), which take the newest frame when they are free;
- ``input_ratio``: frames that arrived / the camera's rate: below 1 the simulated drone (or the
  link) did not keep up, whatever the station did;
- ``latency_ms_median``: frame receipt (decoded) to JPEG out of the server (goal ≤ 15 ms);
- ``vision_ms_median``, ``estimator_ms_median``: each stage's own time per frame;
- ``cpu_percent``: per process (station, simulator, estimators) over the window;
- ``rest_ms_median``, ``viewer_fps_median``, and the EKF's final error of the flight.

Every figure is the median over ``--runs`` flights, each with a station of its own. The machine is
shared: the numbers are what was measured, load included; ``cpu`` names the processor.
"""

from __future__ import annotations

import argparse
import json

from gcs.bench.common import cpu_name
from gcs.config import load
from gcs.eval.live import LiveOptions, finite_median, fly_live, live_report
from gcs.sim.world import make_world

VIEWERS = 20
POLL_HZ = 10.0
WAIT_S = 2.0
GOAL_VISION_FRACTION = 0.95
GOAL_LATENCY_MS = 15.0
FIGURES = ("vision_fraction", "estimator_fraction", "estimator_fps", "input_ratio", "latency_ms_median",
           "vision_ms_median", "estimator_ms_median", "rest_ms_median", "viewer_fps_median", "frames_in",
           "frames_processed", "frames_dropped", "estimator_frames")


def bench_serve(runs: int, seconds: float, config) -> dict:
    """``runs`` loaded flights of ``seconds``; the medians of their station figures."""
    options = LiveOptions("corridor", 0, seconds, WAIT_S, viewers=VIEWERS, poll_hz=POLL_HZ)
    reports = []
    for _ in range(runs):
        reports.append(live_report(fly_live(options, config), options, make_world(options.scenario, options.seed)))
    result = {key: finite_median(r["station"][key] for r in reports) for key in FIGURES}
    result["cpu_percent"] = {name: finite_median(r["station"]["cpu_percent"][name] for r in reports)
                             for name in reports[0]["station"]["cpu_percent"]}
    result["ekf_final_error_m"] = finite_median(r["ekf"]["final_error_m"] for r in reports)
    result["ekf_ok_fraction_after_acquisition"] = finite_median(r["ekf"]["ok_fraction_after_acquisition"] for r in reports)
    result.update(viewers=VIEWERS, poll_hz=POLL_HZ, flight_s=seconds, runs=runs, camera_fps=config.camera.fps,
                  cpu=cpu_name(), goal_vision_fraction=GOAL_VISION_FRACTION, goal_latency_ms=GOAL_LATENCY_MS)
    return result


def main(args: argparse.Namespace) -> int:
    """Run the bench and print its figures (one JSON object with ``--json``)."""
    config = load(args.config)
    result = bench_serve(max(1, args.runs), args.seconds, config)
    if args.json:
        print(json.dumps(result))
        return 0
    cpu = result["cpu_percent"]
    print(
        f"in flight, {result['viewers']} video viewers, /api/status at {result['poll_hz']:.0f} Hz "
        f"(median of {result['runs']} flights of {result['flight_s']:.0f} s, {result['cpu']}):\n"
        f"  frames through vision {result['vision_fraction']:.3f} of those that arrived "
        f"(goal ≥ {GOAL_VISION_FRACTION}); through the estimators {result['estimator_fraction']:.3f} "
        f"({result['estimator_fps']:.1f} fps); {result['input_ratio']:.3f} of the camera's "
        f"{result['camera_fps']:.0f} fps arrived\n"
        f"  frame to JPEG out {result['latency_ms_median']} ms median (goal ≤ {GOAL_LATENCY_MS:.0f}); "
        f"vision {result['vision_ms_median']} ms, estimators {result['estimator_ms_median']} ms per frame\n"
        f"  CPU: station {cpu.get('station')} %, simulator {cpu.get('simulator')} %, estimators "
        f"{cpu.get('estimators')} %; viewers got {result['viewer_fps_median']} fps each; REST answered in "
        f"{result['rest_ms_median']} ms; EKF final error {result['ekf_final_error_m']} m"
    )
    return 0
