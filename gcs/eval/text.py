"""Evaluation reports as text: one run's few lines, and a table of runs as Markdown."""

from __future__ import annotations


def print_report(result: dict, title: str) -> None:
    """One run's :func:`report` as a few lines of text."""
    print(f"{title}: {result['duration_s']:g} s, {result['frames']} frames, {result['distance_m']:.2f} m travelled")
    for name in ("ekf", "imu"):
        m = result[name]
        nees = "" if m["nees_mean"] is None else (f", NEES {text(m['nees_mean'], 2)} "
                                                  f"(95 % bounds {m['nees_bounds95']})")
        sim3 = "" if "sim3_scale" not in m else (f", Sim(3) ATE {text(m['ate_rmse_sim3_m'], 3)} m "
                                                 f"at scale {text(m['sim3_scale'], 3)}")
        print(f"  {name}: ATE {text(m['ate_rmse_m'], 3)} m{sim3}, RPE({result['rpe_delta_s']:g} s) "
              f"{text(m['rpe_m'], 3)} m, drift {text(m['drift_percent'], 2)} %{nees}")
    e = result["ekf"]
    if "sim3_scale" in e:  # no known target: nothing to acquire
        ok = f"  ekf vision updates in {text(_percent(e['vision_ok_fraction']), 0)} % of the frames"
    else:
        ok = (f"  ekf status ok in {text(_percent(e['ok_fraction_after_acquisition']), 0)} % of the frames after "
              f"the target's acquisition at {text(e['target_acquired_s'], 1)} s")
    print(f"{ok}; {e['restarts']} restarts; "
          f"phases {', '.join(f'{k} {100 * v:.0f} %' for k, v in e['phase_fraction'].items())}")
    if result.get("world") == "real":
        print(f"  real-drone plant: {draws_text(result['draws'])}")
    elif result.get("world") == "ideal":
        print("  ideal drone: the plant is the filter's model")


def print_table(result: dict) -> None:
    """The README's table (one row per run) and the summary, as Markdown."""
    print("| scenario | seed | distance [m] | EKF ATE [m] | EKF RPE [m] | EKF drift [%] | EKF NEES "
          "| IMU-only ATE [m] | IMU-only drift [%] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in result["runs"]:
        e, i = r["ekf"], r["imu"]
        print(f"| {r['scenario']} | {r['seed']} | {r['distance_m']:.1f} | {text(e['ate_rmse_m'], 3)} "
              f"| {text(e['rpe_m'], 3)} | {text(e['drift_percent'], 2)} | {text(e['nees_mean'], 1)} "
              f"| {text(i['ate_rmse_m'], _digits(i['ate_rmse_m']))} | {text(i['drift_percent'], 0)} |")
    real = [r for r in result["runs"] if r.get("world") == "real"]
    if real:
        print("\nThe real-drone plant: each run's draws (the filter's calibration error, the IMU unit's errors)\n")
        print("| scenario | seed | fx, fy, cx, cy × | camera rotation [°] | time offset [ms] | accel bias [m/s²] "
              "| accel scale − 1 [%] | navdata lost (gaps) | video frames lost |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in real:
            d = r["draws"]
            u = d["imu_unit"]
            print(f"| {r['scenario']} | {r['seed']} | {_vector(d['intrinsics_factors'], 4)} "
                  f"| {_vector(d['camera_rotation_deg'], 2)} | {1000 * d['time_offset_error_s']:.1f} "
                  f"| {_vector(u['accel_bias_mps2'], 2)} | {_vector([100 * (x - 1) for x in u['accel_scale']], 1)} "
                  f"| {d['navdata_lost']} ({d['navdata_gaps']}) | {d['video_frames_lost']} |")
    elif result["runs"] and result["runs"][0].get("world") == "ideal":
        print("\nThe ideal drone: the plant is the filter's model.")
    s = result["summary"]
    d, n, mc = s["ekf_drift_percent"], s["ekf_nees_mean"], s["ekf_monte_carlo_nees"]
    print(f"\n{s['runs']} runs. EKF drift median {text(d['median'], 2)} % ({text(d['min'], 2)}–"
          f"{text(d['max'], 2)} %, mean {text(d['mean'], 2)} %, {d['at_most_1_percent']} runs ≤ 1 %); "
          f"IMU-only median {text(s['imu_drift_percent_median'], 0)} %, "
          f"{text(s['imu_to_ekf_drift_ratio'], 0)}× the EKF's.")
    print(f"EKF NEES, runs' means: median {text(n['median'], 2)} ({text(n['min'], 2)}–{text(n['max'], 2)}), "
          f"mean {text(n['mean'], 2)}. Monte Carlo (mean across runs per frame, {mc['frames']} frames): "
          f"median {text(mc['anees_median'], 2)}, inside [{mc['bounds95'][0]:.2f}, {mc['bounds95'][1]:.2f}] "
          f"in {text(100 * mc['inside_fraction'], 0)} % of frames ({text(100 * mc['above_fraction'], 0)} % "
          f"above, {text(100 * mc['below_fraction'], 0)} % below). EKF CPU median "
          f"{text(s['ekf_cpu_ms_per_frame_median'], 1)} ms/frame.")


def draws_text(draws: dict) -> str:
    """A real-drone run's draws (:func:`gcs.sim.perturb.real_world`) on one line, with what the
    filter made of the clock offset when the run says."""
    u = draws["imu_unit"]
    estimate = ""
    if "time_offset_estimate_s" in draws:
        estimate = (f" (estimated {1000 * draws['time_offset_estimate_s']:.1f} ± "
                    f"{1000 * draws['time_offset_estimate_sigma_s']:.1f} ms)")
    return (f"intrinsics × {_vector(draws['intrinsics_factors'], 4)}, camera rotation "
            f"{_vector(draws['camera_rotation_deg'], 2)}°, time offset {1000 * draws['time_offset_error_s']:.1f} ms{estimate}, "
            f"accel bias {_vector(u['accel_bias_mps2'], 2)} m/s², accel scale {_vector(u['accel_scale'], 3)}, "
            f"navdata lost {draws['navdata_lost']} in {draws['navdata_gaps']} gaps and singles, "
            f"{draws['video_frames_lost']} video frames lost")


def _vector(values: list[float], digits: int) -> str:
    return "(" + ", ".join(f"{x:.{digits}f}" for x in values) + ")"


def _percent(fraction: float | None) -> float | None:
    return None if fraction is None else 100.0 * fraction


def text(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _digits(value: float | None) -> int:
    """Decimals for a length that may be millimetres or kilometres."""
    return 0 if value is not None and abs(value) >= 10 else 3


__all__ = ["draws_text", "print_report", "print_table", "text"]
