"""The covariance helpers: update against the textbook Kalman filter, augment, remove, reparametrise."""

from __future__ import annotations

import copy

import numpy as np

from gcs.config import ImuConfig
from gcs.slam.features import inverse_depth_to_xyz
from gcs.slam.propagate import propagate
from gcs.slam.state import (
    IMU_DIM, INVERSE_DEPTH, XYZ, Feature, State, augment, ekf_update, remove_features, remove_prior, reparametrize,
)


def random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T / n + 0.1 * np.eye(n)


def state_with_features(rng: np.random.Generator) -> State:
    state = State(0.0, random_spd(rng, IMU_DIM))
    for i, kind in enumerate([XYZ, INVERSE_DEPTH, XYZ]):
        value = rng.normal(size=3) if kind == XYZ else np.array([0.0, 0.0, 1.0, 0.2, 0.1, 0.5])
        J = rng.normal(size=(3 if kind == XYZ else 6, IMU_DIM)) * 0.1
        cov = random_spd(rng, 3 if kind == XYZ else 6)
        augment(state, Feature(i, kind, value, np.zeros((15, 15), np.uint8), 0.5), J, cov)
    return state


def test_linear_update_matches_the_textbook_kalman_filter():
    rng = np.random.default_rng(0)
    state = state_with_features(rng)
    P0 = state.P.copy()
    n = state.dim
    H = rng.normal(size=(4, n))
    z = rng.normal(size=4)
    R = np.array([0.5, 1.0, 2.0, 0.3])

    assert ekf_update(state, lambda s: (np.zeros(4), H), z, R)
    S = H @ P0 @ H.T + np.diag(R)
    K = P0 @ H.T @ np.linalg.inv(S)
    np.testing.assert_allclose(state.P, (np.eye(n) - K @ H) @ P0, atol=1e-12)
    dx = K @ z
    np.testing.assert_allclose(state.p_B_in_W_m, dx[0:3], atol=1e-12)
    np.testing.assert_allclose(state.P, state.P.T, atol=0)


def test_a_given_linearization_updates_as_the_measurement_function_would():
    rng = np.random.default_rng(3)
    a, b = state_with_features(rng), state_with_features(np.random.default_rng(3))
    H = rng.normal(size=(4, a.dim))
    h, z, R = rng.normal(size=4), rng.normal(size=4), np.array([0.5, 1.0, 2.0, 0.3])
    assert ekf_update(a, lambda s: (h, H), z, R)
    assert ekf_update(b, lambda s: (h * np.nan, H), z, R, linearization=(h, H, b.P @ H.T))  # not called
    np.testing.assert_allclose(b.P, a.P, atol=1e-12)
    np.testing.assert_allclose(b.p_B_in_W_m, a.p_B_in_W_m, atol=1e-12)


def ranges_from(landmarks: np.ndarray):
    """A measurement function of ranges from the position to ``landmarks`` (N, 3), nonlinear
    enough that a far prior's single linearisation lands off the answer; it counts its calls."""
    calls = {"with_jacobian": 0, "h_only": 0}

    def measure(state: State, jacobian: bool = True):
        d = state.p_B_in_W_m - landmarks
        h = np.linalg.norm(d, axis=1)
        calls["with_jacobian" if jacobian else "h_only"] += 1
        H = np.zeros((len(landmarks), state.dim))
        H[:, 0:3] = d / h[:, None]
        return h, H

    return measure, calls


def test_the_iterated_update_finds_what_one_linearisation_misses():
    landmarks = np.array([[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]])
    p_true = np.array([0.8, -0.6, 0.5])
    z = np.linalg.norm(p_true - landmarks, axis=1)
    R = np.full(3, 1e-6)

    def far_prior() -> State:  # the prior 1.1 m off and nothing known of where: the ranges decide
        state = State(0.0, np.eye(IMU_DIM) * 100.0)
        state.p_B_in_W_m = np.zeros(3)
        return state

    once, iterated = far_prior(), far_prior()
    assert ekf_update(once, ranges_from(landmarks)[0], z, R)
    assert ekf_update(iterated, ranges_from(landmarks)[0], z, R, iterations=8)
    assert np.linalg.norm(once.p_B_in_W_m - p_true) > 0.1
    np.testing.assert_allclose(iterated.p_B_in_W_m, p_true, atol=1e-3)

    stopped = far_prior()
    measure, calls = ranges_from(landmarks)
    assert ekf_update(stopped, measure, z, R, iterations=8, tolerance=1e-4)
    np.testing.assert_allclose(stopped.p_B_in_W_m, p_true, atol=1e-3)
    assert 2 <= calls["with_jacobian"] < 8 and calls["h_only"] == calls["with_jacobian"]  # stopped once it held


def test_a_linearisation_that_holds_is_not_iterated():
    rng = np.random.default_rng(4)
    a, b = state_with_features(rng), state_with_features(np.random.default_rng(4))
    H = np.zeros((4, a.dim))
    H[:, 0:3] = rng.normal(size=(4, 3))  # linear in the position: h = H (p − p₀)
    z, R = rng.normal(size=4), np.array([0.5, 1.0, 2.0, 0.3])
    calls = []

    def linear(state: State, jacobian: bool = True):
        calls.append(jacobian)
        return H[:, 0:3] @ (state.p_B_in_W_m - b_p0), H

    b_p0 = b.p_B_in_W_m.copy()
    assert ekf_update(a, lambda s: (np.zeros(4), H), z, R)
    assert ekf_update(b, linear, z, R, iterations=3, tolerance=1e-9)
    assert calls == [True, False]  # one linearisation, one check of it
    np.testing.assert_allclose(b.P, a.P, atol=1e-12)
    np.testing.assert_allclose(b.p_B_in_W_m, a.p_B_in_W_m, atol=1e-12)


def test_update_refuses_non_finite_measurements_and_changes_nothing():
    rng = np.random.default_rng(1)
    state = state_with_features(rng)
    P0, p0 = state.P.copy(), state.p_B_in_W_m.copy()
    H = rng.normal(size=(2, state.dim))
    assert not ekf_update(state, lambda s: (np.zeros(2), H), np.array([np.nan, 1.0]), np.ones(2))
    assert not ekf_update(state, lambda s: (np.zeros(2), H * np.inf), np.ones(2), np.ones(2))
    np.testing.assert_array_equal(state.P, P0)
    np.testing.assert_array_equal(state.p_B_in_W_m, p0)


def test_augment_then_remove_restores_the_covariance():
    rng = np.random.default_rng(2)
    state = state_with_features(rng)
    P0 = state.P.copy()
    J = rng.normal(size=(6, IMU_DIM))
    augment(state, Feature(99, INVERSE_DEPTH, np.ones(6), np.zeros((15, 15), np.uint8), 0.5), J, np.eye(6))
    assert state.dim == P0.shape[0] + 6
    np.testing.assert_allclose(state.P[-6:, :IMU_DIM], J @ P0[:IMU_DIM, :IMU_DIM])
    assert np.all(np.linalg.eigvalsh(state.P) > 0)
    remove_features(state, {99})
    np.testing.assert_array_equal(state.P, P0)
    remove_features(state, {0})  # the first XYZ: the others move down
    assert [f.offset for f in state.features] == [IMU_DIM, IMU_DIM + 6]
    np.testing.assert_array_equal(state.P[IMU_DIM:IMU_DIM + 6, IMU_DIM:IMU_DIM + 6], P0[18:24, 18:24])


def test_reparametrize_is_the_dense_transform():
    rng = np.random.default_rng(3)
    state = state_with_features(rng)
    P0 = state.P.copy()
    f = state.features[1]
    xyz, J = inverse_depth_to_xyz(f.value)
    old = f.slice
    T = np.zeros((P0.shape[0] - 3, P0.shape[0]))
    T[: old.start, : old.start] = np.eye(old.start)
    T[old.start : old.start + 3, old] = J
    T[old.start + 3 :, old.stop :] = np.eye(P0.shape[0] - old.stop)
    reparametrize(state, f, XYZ, xyz, J)
    np.testing.assert_allclose(state.P, T @ P0 @ T.T, atol=1e-12)
    assert f.kind == XYZ and state.features[2].offset == old.start + 3


def test_propagation_keeps_a_unit_quaternion_and_a_symmetric_growing_covariance():
    state = State(0.0, np.eye(IMU_DIM) * 1e-4)
    rng = np.random.default_rng(4)
    augment(state, Feature(1, XYZ, np.ones(3), np.zeros((15, 15), np.uint8), 0.5), rng.normal(size=(3, IMU_DIM)),
            np.eye(3))
    trace0 = np.trace(state.P[:IMU_DIM, :IMU_DIM])
    for _ in range(2000):
        propagate(state, np.array([0.1, 0.0, 9.8]) + rng.normal(size=3), rng.normal(size=3) * 3, 0.005, ImuConfig())
    assert abs(np.linalg.norm(state.q_WB) - 1.0) < 1e-12
    np.testing.assert_array_equal(state.P, state.P.T)
    assert np.trace(state.P[:IMU_DIM, :IMU_DIM]) > trace0
    assert np.all(np.linalg.eigvalsh(state.P) > -1e-12)


def test_remove_prior_leaves_what_the_measurements_alone_say():
    """A feature with an independent prior on ρ, measured linearly: taking the prior out gives the
    measurement-only estimate and variance for ρ (the linear-Gaussian case is exact)."""
    rng = np.random.default_rng(4)
    state = State(0.0, np.eye(IMU_DIM) * 1e-4)
    rho0, var0 = 1.0, 0.25
    J = np.zeros((6, IMU_DIM))
    cov = np.diag([1e-4, 1e-4, 1e-4, 1e-3, 1e-3, var0])
    feature = Feature(1, INVERSE_DEPTH, np.array([0.0, 0.0, 0.0, 0.1, 0.0, rho0]), np.zeros((15, 15), np.uint8), 0.5)
    augment(state, feature, J, cov, prior_component=5)
    i = feature.offset + 5
    H = np.zeros((1, state.dim))
    H[0, i] = 1.0
    rho_true, var_z = 0.2, 0.1
    z = rho_true + rng.normal(0.0, np.sqrt(var_z), 4)
    for zk in z:
        assert ekf_update(state, lambda s: (np.array([s.features[0].value[5]]), H), np.array([zk]), np.array([var_z]))
    biased = state.features[0].value[5]
    assert biased > z.mean() + 0.03  # the prior (9 % of the information) pulls ρ towards 1
    cross_before = state.P[:feature.offset, feature.offset:].copy()
    assert remove_prior(state, state.features[0], 5, rho0, var0)
    np.testing.assert_allclose(state.features[0].value[5], z.mean(), atol=1e-9)
    np.testing.assert_allclose(state.P[i, i], var_z / len(z), rtol=1e-9)
    np.testing.assert_array_equal(state.P[:feature.offset, feature.offset:], cross_before)  # the body is not touched
    assert np.all(np.linalg.eigvalsh(state.P) > -1e-12)


def test_remove_prior_refuses_when_the_measurements_know_less_than_the_prior():
    state = State(0.0, np.eye(IMU_DIM))
    feature = Feature(1, INVERSE_DEPTH, np.array([0.0, 0.0, 0.0, 0.1, 0.0, 1.0]), np.zeros((15, 15), np.uint8), 0.5)
    augment(state, feature, np.zeros((6, IMU_DIM)), np.eye(6) * 0.25, prior_component=5)
    before = state.P.copy()
    assert not remove_prior(state, state.features[0], 5, 1.0, 0.25)
    np.testing.assert_array_equal(state.P, before)
    assert state.features[0].value[5] == 1.0


def _flight_with_a_depth_prior(rho0: float, var0: float, z: np.ndarray) -> State:
    """Body + one inverse-depth feature with a prior on ρ; IMU steps, then linear measurements that
    see the body's position and the depth together, then a second feature seeded from the body."""
    state = State(0.0, np.diag(np.r_[np.full(9, 1e-2), np.full(6, 1e-4)]))
    J = np.zeros((6, IMU_DIM))
    J[0:3, 0:3] = np.eye(3)  # anchored at the body: correlated with it
    feature = Feature(1, INVERSE_DEPTH, np.array([0.0, 0.0, 0.0, 0.1, 0.0, rho0]), np.zeros((15, 15), np.uint8), 0.5)
    augment(state, feature, J, np.diag([0.0, 0.0, 0.0, 1e-3, 1e-3, var0]), prior_component=5)
    for _ in range(20):
        propagate(state, np.array([0.3, -0.1, 9.81]), np.array([0.0, 0.0, 0.2]), 0.005, ImuConfig())
    i = state.features[0].offset + 5
    for k, zk in enumerate(z):
        H = np.zeros((2, state.dim))
        H[0, 0], H[0, i] = 1.0, 2.0 + k  # position and depth seen together (parallax grows)
        H[1, 6] = 1.0  # and the velocity alone
        base = np.array([state.p_B_in_W_m[0] + (2.0 + k) * state.features[0].value[5], state.v_B_in_W_mps[0]])
        assert ekf_update(state, lambda s, H=H, base=base: (base, H), zk, np.array([0.05, 0.01]))
    augment(state, Feature(2, XYZ, state.p_B_in_W_m + 1.0, np.zeros((15, 15), np.uint8), 0.5),
            np.hstack([np.eye(3), np.zeros((3, IMU_DIM - 3))]), np.eye(3) * 1e-2)
    return state


def test_prior_sensitivities_are_the_derivatives_of_the_estimate():
    """``S`` (∂x̂/∂m through augment, propagation and updates) against finite differences of the
    whole estimate with respect to the prior's mean."""
    z = np.random.default_rng(5).normal(size=(4, 2)) * 0.1
    a, b, step = _flight_with_a_depth_prior(1.0, 0.25, z), _flight_with_a_depth_prior(1.0 + 1e-6, 0.25, z), 1e-6
    numeric = np.concatenate([b.p_B_in_W_m - a.p_B_in_W_m, b.v_B_in_W_mps - a.v_B_in_W_mps, b.features[0].value - a.features[0].value,
                              b.features[1].value - a.features[1].value]) / step
    S = a.S[:, 0]
    analytic = np.concatenate([S[0:3], S[6:9], S[a.features[0].slice], S[a.features[1].slice]])
    np.testing.assert_allclose(analytic, numeric, atol=1e-5)
    assert abs(S[a.features[0].offset + 5]) > 1e-3 and abs(S[0]) > 1e-3  # the prior reached the body


def test_remove_prior_is_the_filter_that_never_had_the_prior():
    """Linear case where the prior has spread into the body: after the removal, estimate and
    covariance are those of the same flight with a prior too weak to matter."""
    z = np.random.default_rng(6).normal(size=(6, 2)) * 0.1
    state = _flight_with_a_depth_prior(1.0, 0.25, z)
    assert remove_prior(state, state.features[0], 5, 1.0, 0.25)
    flat = _flight_with_a_depth_prior(1.0, 1e8, z)
    np.testing.assert_allclose(state.p_B_in_W_m, flat.p_B_in_W_m, atol=1e-6)
    np.testing.assert_allclose(state.v_B_in_W_mps, flat.v_B_in_W_mps, atol=1e-6)
    np.testing.assert_allclose(state.features[0].value, flat.features[0].value, atol=1e-6)
    np.testing.assert_allclose(state.P, flat.P, atol=1e-6, rtol=1e-5)
    assert state.S.shape == (state.dim, 0) and state.S_ids == []


def _propagate_per_sample(state: State, Phi: np.ndarray, Q: np.ndarray) -> None:
    """The reference: every IMU step applied to the whole of ``P`` and ``S`` at once."""
    P, S = state.P.copy(), state.S.copy()
    P[:IMU_DIM, :IMU_DIM] = Phi @ P[:IMU_DIM, :IMU_DIM] @ Phi.T + Q
    P[:IMU_DIM, :IMU_DIM] = 0.5 * (P[:IMU_DIM, :IMU_DIM] + P[:IMU_DIM, :IMU_DIM].T)
    P[:IMU_DIM, IMU_DIM:] = Phi @ P[:IMU_DIM, IMU_DIM:]
    P[IMU_DIM:, :IMU_DIM] = P[:IMU_DIM, IMU_DIM:].T
    S[:IMU_DIM] = Phi @ S[:IMU_DIM]
    state.P, state.S = P, S


def test_the_cross_covariances_propagated_once_per_frame_equal_the_per_sample_propagation():
    """``P_IF`` and ``S_I`` moved by the product of a frame's transitions, applied when read, are
    the per-sample ``Φ P Φᵀ + Q`` and ``Φ S`` (to rounding), across frames and map changes."""
    from gcs.slam.propagate import imu_process_noise, imu_transition
    from gcs.slam.state import propagate_covariance

    rng = np.random.default_rng(7)
    batched = State(0.0, random_spd(rng, IMU_DIM) * 1e-2)
    for i in range(3):
        J = rng.normal(size=(6, IMU_DIM)) * 0.1
        augment(batched, Feature(i, INVERSE_DEPTH, np.array([0.0, 0.0, 1.0, 0.2, 0.1, 0.5]),
                                 np.zeros((15, 15), np.uint8), 0.5), J, random_spd(rng, 6), prior_component=5)
    batched.S = rng.normal(size=batched.S.shape)  # as after updates: the priors have reached the body
    reference = copy.deepcopy(batched)
    q = np.array([0.9, 0.1, -0.2, 0.3]) / np.linalg.norm([0.9, 0.1, -0.2, 0.3])
    for frame in range(4):
        for _ in range(7):
            f_B, omega_B = np.array([0.3, -0.2, 9.8]) + rng.normal(size=3), rng.normal(size=3)
            Phi, Q = imu_transition(q, f_B, omega_B, 0.005), imu_process_noise(ImuConfig(), 0.005)
            propagate_covariance(batched, Phi, Q)
            _propagate_per_sample(reference, Phi, Q)
        np.testing.assert_allclose(batched.P, reference.P, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(batched.S, reference.S, rtol=1e-9, atol=1e-12)
        if frame == 1:  # the map changes between frames: the pending steps are applied first
            remove_features(batched, {1})
            remove_features(reference, {1})
    assert batched.dim == reference.dim == IMU_DIM + 12 and np.abs(batched.S[:IMU_DIM]).max() > 1e-3


def test_remove_prior_covariance_is_the_expanded_formula_and_exactly_symmetric():
    """``P + g P_iᵀ + P_i gᵀ − (v − P_ii) g gᵀ`` (the docstring's form) to rounding, evaluated as
    ``P + Y + Yᵀ``."""
    z = np.random.default_rng(8).normal(size=(6, 2)) * 0.1
    state = _flight_with_a_depth_prior(1.0, 0.25, z)
    P, f = state.P.copy(), state.features[0]
    i = f.offset + 5
    g = state.S[:, 0] / (1.0 - state.S[i, 0])
    expected = P + np.outer(g, P[i]) + np.outer(P[:, i], g) - (0.25 - P[i, i]) * np.outer(g, g)
    assert remove_prior(state, f, 5, 1.0, 0.25)
    np.testing.assert_allclose(state.P, expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(state.P, state.P.T)


def test_every_writer_of_p_leaves_it_c_ordered():
    """The compiled kernels are specialised per memory layout: P stays in one."""
    rng = np.random.default_rng(9)
    state = state_with_features(rng)
    assert state.P.flags.c_contiguous
    remove_features(state, {0})
    assert state.P.flags.c_contiguous
    H = rng.normal(size=(2, state.dim))
    assert ekf_update(state, lambda s: (np.zeros(2), H), np.ones(2), np.ones(2))
    assert state.P.flags.c_contiguous
    f = state.features[0]
    reparametrize(state, f, XYZ, *inverse_depth_to_xyz(f.value))
    assert state.P.flags.c_contiguous
