"""Trajectory accuracy: alignment, ATE, RPE, drift, NEES. Pure functions on numpy arrays.

An estimated trajectory and its truth are compared sample by sample: both are sampled at the same
times (the evaluation run records them together, one row per camera frame), so there is no time
association here. Positions are ``(N, 3)`` [m] in W, orientations ``(N, 4)`` wxyz ``q_WB``.

Choices, and why:

- **No alignment for the headline numbers.** W is fixed at take-off and the EKF's
  scale comes from the known target (paper §4.2), so an estimate has no freedom that an alignment should
  remove: any offset, rotation or scale error *is* the estimator's error (drift is exactly what
  the paper's Figs 6–8 show). evo's ``evo_ape`` also aligns nothing unless asked, so its ATE of
  our TUM files is ours. :func:`align_umeyama` (Umeyama 1991; SE(3) when ``with_scale`` is False,
  Sim(3) when True) is here for the complementary question "how good is the shape?"; the
  evaluation reports the SE(3)-aligned ATE beside the unaligned one.
- **RPE over a fixed time delta** (``delta_s``, 1 s by default): the relative pose error of every
  pair of samples ``delta_s`` apart, ``E = (T_ref,i⁻¹ T_ref,j)⁻¹ (T_est,i⁻¹ T_est,j)``, as evo
  defines it; its translation RMSE [m] is the drift per second, independent of the flight's speed
  profile and of hovers (a distance delta would have no pairs while hovering).
- **Final drift** is ``‖p_est(T) − p_ref(T)‖`` over the distance the truth travelled, in %.
- **NEES** ``eᵀ P⁻¹ e`` per sample (Bar-Shalom); for a consistent estimator its mean is the
  error's dimension and ``N·mean`` is χ²(N·d). Successive samples of a filter are correlated, so
  the χ² bounds of :func:`nees_bounds` are tighter than the truth would deserve: read them as the
  usual sanity band, not as a test at exactly 95 %. The test that does not need independent
  samples is across independent runs (:func:`monte_carlo_nees`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from gcs.geometry import quat_conjugate, quat_multiply, quat_to_euler_zyx, quat_to_rotation, quat_to_rotvec


def _positions(p: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of positions, got shape {p.shape}")
    return p


def _pair(p_est: np.ndarray, p_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p_est, p_ref = _positions(p_est, "p_est"), _positions(p_ref, "p_ref")
    if len(p_est) != len(p_ref) or len(p_est) == 0:
        raise ValueError(f"expected two non-empty trajectories of equal length, got {len(p_est)} and {len(p_ref)}")
    return p_est, p_ref


def path_length_m(p_B_in_W_m: np.ndarray) -> float:
    """Distance travelled along a sampled path: the sum of its segment lengths [m].

    Args:
        p_B_in_W_m: (N, 3) positions [m].
    """
    p = _positions(p_B_in_W_m, "p_B_in_W_m")
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def align_umeyama(
    p_est: np.ndarray, p_ref: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """The least-squares similarity ``p_ref ≈ s R p_est + t`` (Umeyama 1991, eq. 40–42).

    With ``with_scale`` False, ``s = 1``: the rigid SE(3) alignment (Kabsch), right for a metric
    estimator; True gives Sim(3), right for a monocular one without scale.

    Args:
        p_est: (N, 3) estimated positions [m], N ≥ 3 not all collinear for a unique rotation.
        p_ref: (N, 3) true positions [m] at the same times.
        with_scale: also fit the scale.

    Returns:
        ``(R, t, s)``: (3, 3) rotation, (3,) translation [m], scale.
    """
    p_est, p_ref = _pair(p_est, p_ref)
    mu_est, mu_ref = p_est.mean(axis=0), p_ref.mean(axis=0)
    x, y = p_est - mu_est, p_ref - mu_ref
    sigma = y.T @ x / len(x)
    U, d, Vt = np.linalg.svd(sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0  # a reflection is not a rotation
    R = U @ S @ Vt
    variance = float((x * x).sum() / len(x))
    s = float(np.trace(np.diag(d) @ S) / variance) if with_scale and variance > 0 else 1.0
    t = mu_ref - s * R @ mu_est
    return R, t, s


def apply_alignment(p: np.ndarray, R: np.ndarray, t: np.ndarray, s: float = 1.0) -> np.ndarray:
    """``s R p + t`` for every row of ``p`` (N, 3)."""
    return s * _positions(p, "p") @ np.asarray(R).T + np.asarray(t)


def position_errors_m(p_est: np.ndarray, p_ref: np.ndarray) -> np.ndarray:
    """(N, 3) error vectors ``p_est − p_ref`` [m]."""
    p_est, p_ref = _pair(p_est, p_ref)
    return p_est - p_ref


def ate_rmse_m(p_est: np.ndarray, p_ref: np.ndarray) -> float:
    """Absolute trajectory error: RMSE of the position errors [m], no alignment (module doc)."""
    e = position_errors_m(p_est, p_ref)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def final_drift_percent(p_est: np.ndarray, p_ref: np.ndarray, distance_m: float | None = None) -> float:
    """Final position error over the distance travelled, in %.

    Args:
        p_est, p_ref: (N, 3) positions [m].
        distance_m: the distance travelled [m]; the truth's path length when ``None``.

    Returns:
        ``100 ‖p_est[-1] − p_ref[-1]‖ / distance``; ``nan`` when nothing was travelled.
    """
    e = position_errors_m(p_est, p_ref)
    distance = path_length_m(p_ref) if distance_m is None else float(distance_m)
    return 100.0 * float(np.linalg.norm(e[-1])) / distance if distance > 0 else float("nan")


def _pose_matrices(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3] = [quat_to_rotation(qi / np.linalg.norm(qi)) for qi in np.asarray(q, dtype=float)]
    T[:, :3, 3] = p
    return T


@dataclass(frozen=True)
class RelativePoseError:
    """RPE over a fixed time delta.

    Attributes:
        delta_s: the delta actually used: the pairs are ``delta_s`` apart to within half a sample.
        pairs: how many pairs were compared.
        translation_rmse_m: RMSE of the relative translation errors [m] (nan without pairs).
        rotation_rmse_deg: RMSE of the relative rotation angles [deg] (nan without pairs).
    """

    delta_s: float
    pairs: int
    translation_rmse_m: float
    rotation_rmse_deg: float


def relative_pose_error(
    t_s: np.ndarray,
    p_est: np.ndarray,
    q_est: np.ndarray,
    p_ref: np.ndarray,
    q_ref: np.ndarray,
    delta_s: float = 1.0,
) -> RelativePoseError:
    """Relative pose error of all sample pairs ``delta_s`` apart (module doc).

    For each sample i, j is the first sample with ``t_j ≥ t_i + delta_s``; pairs whose actual
    delta misses ``delta_s`` by more than half the median sample interval are skipped (a gap).

    Args:
        t_s: (N,) increasing sample times [s].
        p_est, q_est: (N, 3) positions [m] and (N, 4) wxyz ``q_WB`` of the estimate.
        p_ref, q_ref: the same for the truth.
        delta_s: the time delta [s], > 0.
    """
    p_est, p_ref = _pair(p_est, p_ref)
    t = np.asarray(t_s, dtype=float)
    if t.shape != (len(p_est),) or np.any(np.diff(t) <= 0):
        raise ValueError(f"t_s: expected ({len(p_est)},) increasing times, got shape {t.shape}")
    if not delta_s > 0:
        raise ValueError(f"delta_s must be > 0, got {delta_s}")
    half_step = 0.5 * float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    i = np.arange(len(t))
    j = np.searchsorted(t, t + delta_s - 1e-9)
    keep = j < len(t)
    i, j = i[keep], j[keep]
    keep = np.abs(t[j] - t[i] - delta_s) <= half_step + 1e-9
    i, j = i[keep], j[keep]
    if len(i) == 0:
        return RelativePoseError(float(delta_s), 0, float("nan"), float("nan"))
    T_est, T_ref = _pose_matrices(p_est, q_est), _pose_matrices(p_ref, q_ref)
    rel_est = np.linalg.inv(T_est[i]) @ T_est[j]
    rel_ref = np.linalg.inv(T_ref[i]) @ T_ref[j]
    E = np.linalg.inv(rel_ref) @ rel_est
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    cos_angle = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angles_deg = np.degrees(np.arccos(cos_angle))
    return RelativePoseError(
        float(delta_s),
        int(len(i)),
        float(np.sqrt(np.mean(trans**2))),
        float(np.sqrt(np.mean(angles_deg**2))),
    )


def attitude_errors_rad(q_est: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Roll, pitch and yaw errors: ZYX Euler angles of the estimate minus the truth's, wrapped.

    What the paper's Figs 9–11 plot. Each angle difference is wrapped to [-π, π).

    Args:
        q_est, q_ref: (N, 4) wxyz ``q_WB``.

    Returns:
        (N, 3) ``(roll, pitch, yaw)`` errors [rad].
    """
    est = np.array([quat_to_euler_zyx(q) for q in np.asarray(q_est, dtype=float)]).reshape(-1, 3)
    ref = np.array([quat_to_euler_zyx(q) for q in np.asarray(q_ref, dtype=float)]).reshape(-1, 3)
    if est.shape != ref.shape:
        raise ValueError(f"expected equal numbers of quaternions, got {len(est)} and {len(ref)}")
    return (est - ref + np.pi) % (2.0 * np.pi) - np.pi


def pose_errors(p_est: np.ndarray, q_est: np.ndarray, p_ref: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Pose errors ``[δp, δθ]`` in the convention of the EKF's covariance (truth minus estimate).

    ``δp = p_ref − p_est`` [m] and ``δθ = rotvec(q_ref ⊗ q_est⁻¹)`` [rad], the world-frame rotation
    that takes the estimate to the truth (``q_true = exp(δθ) ⊗ q_est``), as
    :class:`gcs.messages.EkfSnapshot` documents ``pose_covariance``. The sign matters for NEES
    only through the position–attitude cross-covariance, so both parts use the same one.

    Args:
        p_est, p_ref: (N, 3) positions [m].
        q_est, q_ref: (N, 4) wxyz ``q_WB``.

    Returns:
        (N, 6) ``[δp, δθ]``.
    """
    p_est, p_ref = _pair(p_est, p_ref)
    q_est, q_ref = np.asarray(q_est, dtype=float), np.asarray(q_ref, dtype=float)
    if q_est.shape != (len(p_est), 4) or q_ref.shape != q_est.shape:
        raise ValueError(f"expected ({len(p_est)}, 4) quaternions, got {q_est.shape} and {q_ref.shape}")
    dtheta = [quat_to_rotvec(quat_multiply(r, quat_conjugate(e))) for e, r in zip(q_est, q_ref)]
    return np.column_stack([p_ref - p_est, np.reshape(dtheta, (-1, 3))])


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``eᵀ P⁻¹ e`` of every sample.

    Args:
        errors: (N, d) estimate minus truth.
        covariances: (N, d, d) the estimator's covariance of that error.

    Returns:
        (N,) NEES values; ``nan`` where the covariance is singular or not finite.
    """
    e = np.asarray(errors, dtype=float)
    P = np.asarray(covariances, dtype=float)
    if e.ndim != 2 or P.shape != (*e.shape, e.shape[1]):
        raise ValueError(f"expected (N, d) errors and (N, d, d) covariances, got {e.shape} and {P.shape}")
    out = np.full(len(e), np.nan)
    for k in range(len(e)):
        if not (np.all(np.isfinite(P[k])) and np.all(np.isfinite(e[k]))):
            continue
        try:
            out[k] = float(e[k] @ np.linalg.solve(P[k], e[k]))
        except np.linalg.LinAlgError:
            continue
    return out


def nees_bounds(samples: int, dim: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided χ² bounds on the mean NEES of ``samples`` independent d-dimensional errors.

    ``samples · mean`` is χ²(samples · dim) for a consistent estimator (module doc on correlation).
    """
    if samples <= 0 or dim <= 0:
        return float("nan"), float("nan")
    dof = samples * dim
    tail = 0.5 * (1.0 - confidence)
    return float(chi2.ppf(tail, dof) / samples), float(chi2.ppf(1.0 - tail, dof) / samples)


def monte_carlo_nees(per_run: list[np.ndarray], dim: int, confidence: float = 0.95) -> dict[str, float | int | list]:
    """Bar-Shalom's Monte Carlo consistency test: the mean NEES across independent runs, frame by frame.

    ``ANEES(k)`` is the mean over the M runs of their NEES at frame ``k``; for a consistent
    estimator ``M · ANEES(k)`` is χ²(M · dim) at every frame (the runs are independent even though
    a run's frames are not), so ANEES should lie inside :func:`nees_bounds` ``(M, dim)`` in about
    ``confidence`` of the frames. Runs are compared frame by frame, so they should share the frame
    times (same rate and duration); frames beyond the shortest run, or where any run has no NEES,
    are left out.

    Args:
        per_run: M arrays (N_r,) of per-frame NEES (NaN where there is none).
        dim: the error's dimension (6 for the pose).

    Returns:
        ``runs``, ``frames`` (used), ``anees_mean``, ``anees_median``, ``bounds95`` (the band),
        ``inside_fraction``, ``above_fraction`` (over-confident), ``below_fraction`` (conservative).
    """
    if not per_run:
        raise ValueError("no runs")
    length = min(len(r) for r in per_run)
    A = np.array([np.asarray(r, dtype=float)[:length] for r in per_run])
    A = A[:, np.all(np.isfinite(A), axis=0)]
    lo, hi = nees_bounds(len(per_run), dim, confidence)
    if A.shape[1] == 0:
        nan = float("nan")
        return {"runs": len(per_run), "frames": 0, "anees_mean": nan, "anees_median": nan, "bounds95": [lo, hi],
                "inside_fraction": nan, "above_fraction": nan, "below_fraction": nan}
    anees = A.mean(axis=0)
    return {
        "runs": len(per_run),
        "frames": int(A.shape[1]),
        "anees_mean": float(anees.mean()),
        "anees_median": float(np.median(anees)),
        "bounds95": [lo, hi],
        "inside_fraction": float(np.mean((anees >= lo) & (anees <= hi))),
        "above_fraction": float(np.mean(anees > hi)),
        "below_fraction": float(np.mean(anees < lo)),
    }
