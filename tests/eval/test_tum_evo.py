"""TUM files of ``gcs eval --tum``: round trip, hostile input, and evo's ATE/RPE equal to ours."""

from __future__ import annotations

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.tools import file_interface

from gcs.errors import EvalError
from gcs.eval import metrics
from gcs.eval.run import tum_paths
from gcs.eval.tum import read_tum, write_tum
from gcs.geometry import euler_zyx_to_quat


def test_round_trip_keeps_wxyz_and_writes_xyzw(tmp_path):
    t = np.array([0.0, 0.5, 1.0])
    p = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 3.0], [0.1, 0.2, 0.3]])
    q = np.array([euler_zyx_to_quat(0.1 * k, -0.2 * k, 0.3 * k) for k in range(3)])
    path = write_tum(tmp_path / "a" / "t.tum", t, p, q, comment="test")
    t2, p2, q2 = read_tum(path)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    np.testing.assert_allclose(p2, p, atol=1e-9)
    np.testing.assert_allclose(q2, q, atol=1e-8)
    first_pose = path.read_text().splitlines()[1].split()
    assert [float(v) for v in first_pose[4:]] == pytest.approx([*q[0, 1:], q[0, 0]])  # qx qy qz qw


@pytest.mark.parametrize(
    "text, match",
    [
        ("0 1 2 3 0 0 0\n", "expected 8"),
        ("0 1 2 3 0 0 0 1 9\n", "expected 8"),
        ("0 1 two 3 0 0 0 1\n", "not a number"),
        ("0 1 nan 3 0 0 0 1\n", "finite"),
        ("0 1 2 3 0 0 0 0\n", "zero quaternion"),
        ("0 " * 2000 + "\n", "characters"),
    ],
)
def test_hostile_lines_are_named(tmp_path, text, match):
    path = tmp_path / "bad.tum"
    path.write_text("# header\n0 0 0 0 0 0 0 1\n" + text)
    with pytest.raises(EvalError, match=rf"bad.tum:3: .*{match}"):
        read_tum(path)


def test_missing_and_binary_files_are_eval_errors(tmp_path):
    with pytest.raises(EvalError):
        read_tum(tmp_path / "absent.tum")
    binary = tmp_path / "bin.tum"
    binary.write_bytes(b"\xff\xfe\x00\x81" * 10)
    with pytest.raises(EvalError):
        read_tum(binary)
    empty = tmp_path / "empty.tum"
    empty.write_text("# nothing\n")
    t, p, q = read_tum(empty)
    assert t.shape == (0,) and p.shape == (0, 3) and q.shape == (0, 4)


def test_sibling_names():
    paths = tum_paths("out/run.tum")
    assert paths["truth"].name == "run.truth.tum" and paths["imu"].name == "run.imu.tum"
    assert tum_paths("run")["truth"].name == "run.truth"


def _evo(ref_path, est_path):
    ref = file_interface.read_tum_trajectory_file(str(ref_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est)
    return ref, est


@pytest.mark.slow
def test_evo_reads_our_files_and_agrees_on_ate_and_rpe(eval_cli_run):
    report, tum, _ = eval_cli_run
    paths = tum_paths(tum)
    estimators = ["imu"] + (["ekf"] if report["ekf"] is not None else [])
    for name in estimators:
        ref, est = _evo(paths["truth"], paths[name])
        assert est.num_poses == report[name]["samples"]
        ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)  # no alignment, as ours
        ape.process_data((ref, est))
        evo_ate = ape.get_statistic(evo_metrics.StatisticsType.rmse)
        assert evo_ate == pytest.approx(report[name]["ate_rmse_m"], rel=0.01), name
        # 30 fps frames on the 5 ms tick grid: 1 s is exactly 30 frames
        rpe = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=30,
                              delta_unit=evo_metrics.Unit.frames, all_pairs=True)
        rpe.process_data((ref, est))
        assert rpe.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(report[name]["rpe_m"], rel=0.01)


@pytest.mark.slow
def test_our_metrics_on_the_files_equal_the_report(eval_cli_run):
    report, tum, _ = eval_cli_run
    paths = tum_paths(tum)
    _, p_ref, _ = read_tum(paths["truth"])
    _, p_imu, _ = read_tum(paths["imu"])
    assert metrics.ate_rmse_m(p_imu, p_ref) == pytest.approx(report["imu"]["ate_rmse_m"], rel=1e-6)
