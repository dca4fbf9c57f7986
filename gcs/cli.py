"""The ``gcs`` command line: the contract users and tests rely on (docs/architecture.md,
"Command line").

Parsers are built here, cheaply; each command's work lives in the module that owns it and is
imported only when that command runs, so ``gcs --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from gcs import __version__
from gcs.errors import GcsError
from gcs.resources import recording_argument, sample_names

# command path -> "module:function"; the function takes the parsed args and returns an exit code.
HANDLERS = {
    "inspect navdata": "gcs.link.inspect:inspect_navdata",
    "inspect video": "gcs.link.inspect:inspect_video",
    "serve": "gcs.server.app:main",
    "replay": "gcs.server.app:main",
    "record repair": "gcs.record.repair:main",
    "sim": "gcs.sim.firmware:main",
    "bench link": "gcs.bench.link:main",
    "bench sim": "gcs.bench.sim:main",
    "bench vision": "gcs.bench.vision:main",
    "bench slam": "gcs.bench.slam:main",
    "bench serve": "gcs.bench.serve:main",
    "bench replay": "gcs.bench.replay:main",
    "bench faults": "gcs.bench.faults:main",
    "eval": "gcs.eval.command:main",
    "export": "gcs.eval.euroc:export_main",
    "laser calibrate": "gcs.vision.calibrate:main",
}


def _add_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        metavar="PATH",
        help="TOML config file (default: $GCS_CONFIG or ~/.config/gcs/config.toml if present)",
    )


def _add_json(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--json", action="store_true", help=f"print {what} as JSON")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gcs",
        description="Ground control station for small indoor drones flown by one camera.",
    )
    parser.add_argument("--version", action="version", version=f"gcs {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    # gcs inspect navdata|video FILE
    inspect = commands.add_parser("inspect", help="decode a capture file and report what is in it")
    kinds = inspect.add_subparsers(dest="kind", metavar="KIND", required=True)
    nav = kinds.add_parser("navdata", help="AR.Drone navdata packets stored back to back")
    nav.add_argument("file", metavar="FILE")
    _add_json(nav, "one object per packet per line")
    vid = kinds.add_parser("video", help="a PaVE capture or raw Annex-B H.264")
    vid.add_argument("file", metavar="FILE")
    _add_json(vid, "one summary object")

    # gcs serve, and gcs replay FILE (the same station on a recording)
    serve = commands.add_parser(
        "serve",
        help="run the station: drone link, vision, dashboard and 3D view",
        description="Connect to the drone (the simulated one by default) or replay a recording, run the "
        "vision pipeline and serve the operator dashboard and the viser 3D view. Live flights are recorded.",
    )
    serve.add_argument("--source", default="sim", metavar="SOURCE",
                       help="sim (default: a simulated AR.Drone 2.0 in a child process), ardrone://HOST (its "
                       "profile ~/.config/gcs/drones/HOST.toml, written by gcs laser calibrate, applies over the "
                       "config), a recording FILE.mcap to replay, or euroc:DIR, a EuRoC MAV dataset folder to replay")
    replay = commands.add_parser(
        "replay",
        help="replay a flight recording or a EuRoC dataset through the station (serve --source FILE)",
        description="Replay a recorded flight (or a EuRoC MAV dataset folder) through the station's pipeline at "
        "its own pace (or faster), with the dashboard's play, pause, speed and seek controls. Drone commands "
        "answer 409.",
    )
    samples = ", ".join(sample_names())
    replay.add_argument("file", nargs="?", metavar="FILE", type=recording_argument,
                        help=f"the recording (.mcap), or the name of a sample recording: {samples}")
    replay.add_argument("--euroc", metavar="DIR", help="replay a EuRoC MAV dataset folder (DIR/mav0/...) instead")
    for station in (serve, replay):
        station.add_argument("--host", default="127.0.0.1",
                            help="address to serve the dashboard on (default 127.0.0.1; any other needs a token)")
        station.add_argument("--port", type=int, default=8000, help="dashboard and API port (default 8000)")
        station.add_argument("--viser-port", type=int, default=8080, help="3D view port (default 8080, loopback)")
        station.add_argument("--token", help="API token (generated and printed when --host is not loopback)")
        station.add_argument("--speed", type=float, default=1.0, metavar="X",
                            help="a recording's replay speed, 0.25 to 10 (default 1)")
        station.add_argument("--start", type=float, default=0.0, metavar="S",
                            help="start a recording's replay S seconds in (default 0)")
        _add_config(station)
    serve.add_argument("--sim-port-base", type=int, metavar="B",
                       help="move the simulated drone's ports: navdata B, video B+1, AT B+2, control B+5")
    serve.add_argument("--record", metavar="DIR",
                       help="keep the recordings in DIR (default: the config's, else ~/.local/share/gcs/recordings)")
    serve.add_argument("--no-record", action="store_true", help="do not record this session")
    serve.add_argument("--link-faults", metavar="SPEC",
                       help="fly through a fault-injecting relay: comma-separated loss=P, burst=D/E (D s of no "
                       "navdata every E s), reorder=P, dup=P, delay=S, at_loss=P, video_cut=T[/D], video_stall=T/D, "
                       "reboot=T[/D] (sim only), seed=N; times in s from the start, e.g. "
                       "loss=0.1,burst=0.1/3,video_cut=20,reboot=40")
    serve.add_argument("--plant", type=int, metavar="SEED",
                       help="--source sim: fly seed SEED's real-drone plant (its IMU unit's biases, scale factors and "
                       "misalignment, its camera, mount and late clock, its lossy navdata link; [plant], "
                       "[plant_camera] of the config) with the EKF on the calibration drawn round it "
                       "([calibration_spread]), as gcs eval --seed SEED does; SEED is the simulator's seed too "
                       "(default: the ideal drone, exactly the filter's model)")
    replay.set_defaults(sim_port_base=None, record=None, no_record=True, link_faults=None, plant=None)

    # gcs record repair FILE
    record = commands.add_parser("record", help="flight recordings")
    record_cmds = record.add_subparsers(dest="action", metavar="ACTION", required=True)
    repair = record_cmds.add_parser(
        "repair", help="write a complete, indexed copy of a recording cut short or damaged",
        description="Read a recording as far as its damage allows (a crash leaves no summary or footer; a "
        "damaged chunk is skipped) and write a complete, indexed MCAP copy of what is there.")
    repair.add_argument("file", metavar="FILE")
    repair.add_argument("-o", "--output", metavar="OUT", help="the copy (default: FILE's name + .repaired.mcap)")
    _add_json(repair, "what was read and written")

    # gcs sim
    sim = commands.add_parser(
        "sim",
        help="run the simulated AR.Drone 2.0 on loopback",
        description="Serve the AR.Drone 2.0 protocol (navdata, video, AT commands) for a "
        "simulated drone flying an indoor scenario.",
    )
    sim.add_argument("--scenario", help="scenario name (default from config: corridor)")
    sim.add_argument("--seed", type=int, help="random seed (default from config: 0)")
    sim.add_argument("--host", help="address to bind (default 127.0.0.1)")
    sim.add_argument(
        "--port-base",
        type=int,
        metavar="B",
        help="move every port: navdata B, video B+1, AT B+2, control B+5 "
        "(default: the standard 5554, 5555, 5556, 5559)",
    )
    sim.add_argument("--plant", type=int, metavar="SEED",
                     help="be seed SEED's real-drone plant ([plant], [plant_camera] of the config, the camera's "
                     "clock late by the seed's draw, navdata lost as on WiFi), as gcs eval --seed SEED flies it; "
                     "SEED is the seed too (default: the ideal drone, exactly the filter's model)")
    sim.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    sim.add_argument("--exit-with", type=int, metavar="PID",
                     help="end when process PID, the parent, ends (however it ends): on its parent-death signal, "
                     "and at the end of stdin, the parent's pipe (how gcs serve runs its simulated drone)")
    _add_config(sim)

    # gcs bench link|sim|vision
    bench = commands.add_parser("bench", help="measure speed; prints medians")
    targets = bench.add_subparsers(dest="target", metavar="TARGET", required=True)
    for name, text in (
        ("link", "navdata and video decode rates"),
        ("sim", "simulator render + encode time per frame"),
        ("vision", "flow, laser and overlay time per frame against bare OpenCV LK"),
        ("slam", "EKF time per frame for 10, 25, 50 and 100 features, beside the vision steps"),
        ("serve", "the station in flight: frames per stage, latency and CPU with 20 video viewers and REST polling"),
        ("replay", "how much faster than real time a recording goes through the full pipeline"),
    ):
        target = targets.add_parser(name, help=text)
        # one EKF replay per feature count already takes minutes; a serve run is a whole flight
        runs = {"slam": 1, "serve": 3, "replay": 3}.get(name, 5)
        target.add_argument("--runs", type=int, default=runs, help=f"repetitions (default {runs})")
        _add_json(target, "the figures")
        _add_config(target)
        if name == "vision":
            target.add_argument("--video", metavar="FILE",
                                help="time on the frames of a PaVE capture or raw Annex-B H.264 file instead of "
                                "the simulated corridor (no IMU there: the flow is not de-rotated)")
        if name == "slam":
            target.add_argument("--frames", type=int, default=60, metavar="N",
                                help="frames timed per feature count, after a 4.5 s lead-in (default 60)")
        if name == "serve":
            target.add_argument("--seconds", type=float, default=15.0, metavar="S",
                                help="flight per run, from the take-off command to the landing (default 15)")
        if name == "replay":
            target.add_argument("--seconds", type=float, default=60.0, metavar="S",
                                help="the recorded flight's length (default 60)")
    faults = targets.add_parser(
        "faults", help="the station when things go wrong: EMERGENCY under load, a viewer storm, a long flight",
        description="Three parts, each on a gcs serve of its own: EMERGENCY's latency with video viewers, REST "
        "commands and CPU load; WebSocket clients connecting and leaving in a loop (what is left behind, the "
        "frame rate of a viewer that stays, a viewer that stops reading); a long flight's memory and queues.")
    for flag, kind, default, text in (
        ("--tries", int, 20, "EMERGENCY: take-offs, each ended by an EMERGENCY"),
        ("--viewers", int, 20, "EMERGENCY: video viewers connected"),
        ("--rest-hz", float, 100.0, "EMERGENCY: REST commands a second from other clients"),
        ("--cpu-load", int, os.cpu_count() or 2, "EMERGENCY: processes spinning on the CPU beside the station"),
        ("--storm-clients", int, 100, "storm: clients connecting and leaving at once"),
        ("--storm-seconds", float, 60.0, "storm: how long"),
        ("--flight-seconds", float, 1800.0, "long flight: how long (0 leaves it out)"),
        ("--memory-at", float, 300.0, "long flight: the time of the memory compared with the end's"),
        ("--sample", float, 10.0, "long flight: seconds between samples of the station's status"),
    ):
        faults.add_argument(flag, type=kind, default=default, metavar="N" if kind is int else "X",
                            help=f"{text} (default {default})")
    faults.add_argument("--parts", default="emergency,storm,flight", metavar="LIST",
                        help="the parts to run, comma-separated (default emergency,storm,flight)")
    _add_json(faults, "the figures")

    # gcs eval
    evaluate = commands.add_parser(
        "eval",
        help="fly a scenario in lock-step and score the EKF and IMU-only against the truth",
        description="Run the simulated drone in lock-step through the station's pipeline and a "
        "scenario (wait on the ground, take off facing the target, hover, follow the free path out "
        "and back) and report ATE, RPE, drift and NEES of the EKF and of IMU-only dead reckoning, "
        "and the EKF's lifecycle. Several scenarios or seeds: one run each, the table of them and "
        "its summary (median drift, IMU-only ratio, NEES, Monte Carlo NEES).",
    )
    evaluate.add_argument("file", nargs="?", metavar="FILE", type=recording_argument,
                          help="a flight recording (.mcap) or a sample's name (" + samples + "): run the pipeline "
                          "over it again, every frame, and score it when it has the truth (a simulated drone's)")
    evaluate.add_argument("--scenario", help="scenario name, or a comma list: one run per scenario and seed "
                          "(default from config: corridor)")
    evaluate.add_argument("--seed", help="random seed, a range 0-4 or a comma list (default from config: 0)")
    evaluate.add_argument("--jobs", type=int, metavar="N", help="several runs: how many fly at once, in worker "
                          "processes (default: one per CPU)")
    evaluate.add_argument("--duration", type=float, metavar="S",
                          help="seconds from the take-off command (default 60 in lock-step, 15 live)")
    evaluate.add_argument("--wait", default="0", metavar="S",
                          help="seconds on the ground before the take-off, as an operator waits (default 0); "
                          "with --live a comma list gives one flight each")
    evaluate.add_argument("--exact-start", action="store_true",
                          help="start the simulated drone exactly at W's origin, as gcs serve's does, instead of "
                          "drawing its start from the filter's start prior (to compare with --live)")
    evaluate.add_argument("--ideal", action="store_true",
                          help="fly the ideal drone, exactly the filter's model (its IMU noise, its "
                          "camera, no clock offset, no lost navdata), instead of the real-drone plant with the "
                          "filter's calibration drawn round it per seed ([plant], [plant_camera], "
                          "[calibration_spread] of the config); lock-step or --live (gcs serve without --plant)")
    evaluate.add_argument("--departures", metavar="LIST",
                          help="real-drone plant (lock-step or --live): which of its departures from the filter's model to fly "
                          "(default all; none, or a comma list of imu_bias, imu_scale, imu_misalignment, intrinsics, "
                          "mount, lever, time_offset, navdata): the others are taken back to the filter's model")
    evaluate.add_argument("--frame-rate", type=float, metavar="HZ",
                          help="lock-step: the station takes frames at this rate at most and drops the others, as "
                          "a station short of CPU does (default: all of the camera's 30 fps)")
    evaluate.add_argument("--live", action="store_true",
                          help="fly a real gcs serve in real time over REST instead of lock-step (gcs serve --plant "
                          "SEED: the seed's real-drone plant, unless --ideal), and add the "
                          "station's figures: frames per stage, latency, CPU per process")
    evaluate.add_argument("--viewers", type=int, default=1, metavar="N",
                          help="--live: video viewers connected during the flight (default 1)")
    evaluate.add_argument("--link-faults", metavar="SPEC",
                          help="--live: fly through a fault-injecting relay (gcs serve --link-faults SPEC)")
    evaluate.add_argument("--plot", metavar="DIR", help="write the paper's Figs 6-11 as PNG files into DIR")
    evaluate.add_argument("--record", metavar="FILE", help="record the lock-step flight to FILE (.mcap) as the "
                          "station records its flights")
    evaluate.add_argument("--tum", metavar="FILE", help="write the EKF trajectory to FILE in TUM format, "
                          "the truth and IMU-only beside it (FILE's stem + .truth / .imu)")
    evaluate.add_argument("--no-target", action="store_true",
                          help="do not give the EKF the known target: monocular VIO from take-off, scored also "
                          "after a Sim(3) alignment (the board stays on the wall as texture)")
    evaluate.add_argument("--euroc", metavar="DIR",
                          help="replay a EuRoC MAV dataset folder (DIR/mav0/...) through the station's pipeline "
                          "instead of flying the simulator: monocular VIO, scored against its ground truth "
                          "unaligned and after a Sim(3) alignment (--duration S: its first S seconds)")
    evaluate.add_argument("--autopilot", action="store_true",
                          help="fly the autopilot (the paper's navigation strategy) in lock-step instead, and report "
                          "collision, distance, mean speed, minimum clearance, time per state and the EKF's drift; "
                          "several scenarios, seeds or sensor sets: the table of flights and its summary; with "
                          "--live, engage it on a real gcs serve and score the flight the same way")
    evaluate.add_argument("--laser", action="store_true",
                          help="score the laser range finder against the simulator's true dot on every decoded frame "
                          "of the autopilot's lock-step flights (flown on that true dot, so that any finder sees the "
                          "same frames): false dots on frames without one, dots detected, range error; per scenario")
    evaluate.add_argument("--sensors", default="flow+laser", metavar="SET",
                          help="--autopilot: flow+laser (default), flow (the laser disabled) or both")
    evaluate.add_argument("--no-estimators", action="store_true",
                          help="--autopilot, --laser: fly without the EKF and dead reckoning (quick tuning runs; no target "
                          "acquisition, no drift figures)")
    evaluate.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                          help="--autopilot, --laser: run the flights as Ray tasks, on a local Ray or the cluster at ADDRESS "
                          "(needs pip install 'gcs[ray]'); without it they run in worker processes")
    _add_json(evaluate, "the metrics")
    _add_config(evaluate)

    # gcs export --euroc DIR [FILE]
    export = commands.add_parser(
        "export",
        help="write a flight (flown now in lock-step, or a recording) as a EuRoC MAV dataset folder",
        description="Write what the station received, from the first state in the air on, in the EuRoC MAV "
        "dataset's layout: grey PNG frames, the IMU, the simulator's truth as ground truth and sensor.yaml files "
        "with the camera's calibration and mount. Without FILE, fly a scenario in lock-step first, as gcs eval "
        "--no-target --exact-start does.",
    )
    export.add_argument("file", nargs="?", metavar="FILE", type=recording_argument,
                        help=f"a recording (.mcap) or a sample's name ({samples}) to export instead of flying")
    export.add_argument("--euroc", metavar="DIR", required=True, help="the folder to write (DIR/mav0/...); "
                        "it must not exist or be empty")
    export.add_argument("--scenario", help="scenario name (default from config: corridor)")
    export.add_argument("--seed", type=int, help="random seed (default from config: 0)")
    export.add_argument("--duration", type=float, default=60.0, metavar="S",
                        help="seconds from the take-off command (default 60)")
    export.add_argument("--wait", type=float, default=0.0, metavar="S",
                        help="seconds on the ground before the take-off, not written (default 0)")
    _add_json(export, "what was written")
    _add_config(export)

    # gcs laser calibrate SAMPLES.csv
    laser = commands.add_parser("laser", help="the laser range finder")
    laser_cmds = laser.add_subparsers(dest="action", metavar="ACTION", required=True)
    cal = laser_cmds.add_parser(
        "calibrate",
        help="fit m and b (and h) of D = h / tan(m·δy + b) to samples measured on a drone",
        description="Fit the laser range finder's calibration by least squares and write it to the [laser] "
        "section of the drone it was measured on: its profile, ~/.config/gcs/drones/HOST.toml (under "
        "$XDG_CONFIG_HOME if set), which gcs serve --source ardrone://HOST applies over the config; or of the "
        "file --output names. The config itself is read (the baseline held when the samples cannot tell it), "
        "never written: the simulated drone's laser model lives there, and gcs serve --source sim reads no "
        "profile. Prints what it wrote where and the values it replaced. SAMPLES.csv has the header "
        "delta_y_px,range_m.",
    )
    cal.add_argument("samples", metavar="SAMPLES.csv")
    where = cal.add_mutually_exclusive_group()
    where.add_argument("--source", metavar="ardrone://HOST",
                       help="the drone the samples were measured on: write its profile (drones/HOST.toml)")
    where.add_argument("--output", metavar="FILE",
                       help="write the [laser] section of FILE instead (other sections kept)")
    cal.add_argument("--baseline", type=float, metavar="H", help="known baseline h [m]; fitted if absent")
    cal.add_argument("--no-write", action="store_true", help="report the fit, write nothing")
    _add_json(cal, "the fit and per-row errors (and what was written where, and the values replaced)")
    _add_config(cal)
    return parser


def _handler(args: argparse.Namespace):
    for key in (f"{args.command} {getattr(args, sub, '')}" for sub in ("kind", "target", "action")):
        if key in HANDLERS:
            break
    else:
        key = args.command
    module, _, function = HANDLERS[key].partition(":")
    return getattr(importlib.import_module(module), function)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(_handler(args)(args) or 0)
    except GcsError as exc:
        print(f"gcs: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
