"""``gcs eval``: what to evaluate, from the command line's arguments: a lock-step flight or a table
of them (:mod:`gcs.eval.run`), a live station (:mod:`gcs.eval.live`), a recording
(:mod:`gcs.eval.offline`) or a EuRoC dataset (:mod:`gcs.eval.euroc`)."""

from __future__ import annotations

import argparse
import json
import os
import sys

from gcs import config as gcs_config
from gcs.errors import EvalError
from gcs.sim.perturb import parse_departures, with_departures
from gcs.eval.run import DEFAULT_DURATION_S, fly, fly_table, parse_scenarios, parse_seeds, parse_waits, write_tum_files
from gcs.eval.scoring import report
from gcs.eval.text import print_report, print_table, text


def main(args: argparse.Namespace) -> int:
    """``gcs eval``: fly, score, and print (one JSON object with ``--json``); several scenarios or
    seeds: the table of runs and its summary (:func:`fly_table`)."""
    if args.file is not None:
        if (args.live or args.scenario or args.seed is not None or args.plot or args.tum or args.record or args.ideal
                or getattr(args, "departures", None) is not None or getattr(args, "frame_rate", None) is not None):
            raise EvalError("a recording is evaluated alone: FILE takes no --live, --scenario, --seed, --plot, "
                            "--tum, --record, --ideal, --departures or --frame-rate")
        from gcs.eval.offline import main as offline_main

        # The recording's own config unless another is named: it is what was in force in flight.
        return offline_main(args, gcs_config.load(args.config) if args.config else None)
    if getattr(args, "link_faults", None) is not None and not args.live:
        raise EvalError("--link-faults is for --live flights: lock-step runs have no sockets to fault")
    config = gcs_config.load(getattr(args, "config", None))
    frame_rate = getattr(args, "frame_rate", None)
    if frame_rate is not None and (args.euroc is not None or args.live or getattr(args, "autopilot", False)
                                   or getattr(args, "laser", False)):
        raise EvalError("--frame-rate is for lock-step runs of the estimators, not --euroc, --live, --autopilot or "
                        "--laser (a live station keeps what its CPU allows)")
    if args.ideal and args.euroc is not None:
        raise EvalError("--ideal is for simulated flights, lock-step or --live: a dataset is what it is")
    if getattr(args, "departures", None) is not None:
        if args.ideal or args.euroc is not None:
            raise EvalError("--departures is for flights of the real-drone plant (lock-step or --live), not --ideal "
                            "or --euroc")
        config = with_departures(config, parse_departures(args.departures))
    if args.euroc is not None:
        from gcs.eval.euroc import main as euroc_main  # a dataset replayed: no simulator, no known target

        return euroc_main(args, config)
    if getattr(args, "laser", False) and (args.live or args.euroc is not None):
        raise EvalError("--laser is scored in lock-step flights: no --live or --euroc")
    if (getattr(args, "autopilot", False) or getattr(args, "laser", False)) and not args.live:
        from gcs.eval.autopilot import main as autopilot_main

        return autopilot_main(args, config)
    if args.live:
        if args.plot or args.tum or args.jobs is not None or args.record or args.no_target:
            raise EvalError("--plot, --tum, --record, --jobs and --no-target are for lock-step runs, not --live "
                            "(the live station records its flights itself)")
        from gcs.eval.live import main as live_main

        return live_main(args, config)
    waits = parse_waits(args.wait)
    if len(waits) != 1:
        raise EvalError("--wait: a list of waits is for --live; a lock-step run takes one")
    wait = waits[0]
    duration = DEFAULT_DURATION_S if args.duration is None else args.duration
    scenarios = parse_scenarios(args.scenario) if args.scenario else [config.sim.scenario]
    seeds = parse_seeds(args.seed) if args.seed is not None else [config.sim.seed]
    if len(scenarios) * len(seeds) > 1:
        if args.plot or args.tum or args.record:
            raise EvalError("--plot, --tum and --record write one run: give one scenario and one seed")
        jobs = args.jobs if args.jobs is not None else min(len(scenarios) * len(seeds), os.cpu_count() or 1)
        if jobs < 1:
            raise EvalError(f"--jobs: expected at least 1, got {jobs}")

        def progress(done: int, total: int, r: dict) -> None:
            e = r["ekf"]
            print(f"[{done}/{total}] {r['scenario']} seed {r['seed']}: EKF drift {text(e['drift_percent'], 2)} %, "
                  f"NEES {text(e['nees_mean'], 1)} ({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)

        result = fly_table(config, scenarios, seeds, duration, jobs, progress, wait, not args.exact_start,
                           not args.no_target, ideal=args.ideal, frame_rate_hz=frame_rate)
        if args.json:
            print(json.dumps(result))
        else:
            print_table(result)
        return 0
    scenario, seed = scenarios[0], seeds[0]
    run = fly(config, scenario, seed, duration, wait_s=wait, place_start=not args.exact_start,
              target=not args.no_target, record=args.record, ideal=args.ideal, frame_rate_hz=frame_rate)
    result = report(run)
    if args.plot:
        from gcs.eval.plots import write_figures  # matplotlib only when plotting

        result["plots"] = [str(p) for p in write_figures(run, args.plot)]
    if args.tum:
        result["tum"] = {name: str(p) for name, p in write_tum_files(run, args.tum).items()}
    if args.json:
        print(json.dumps(result))
    else:
        print_report(result, f"{scenario} seed {seed}")
    return 0


__all__ = ["main"]
