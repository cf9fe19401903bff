"""The lecture's PID, step by step against its pseudocode, and each drive option on its own."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lagrax.control import PID, GravityCompensation, ReferenceValue, apply_limit, make_pid
from lagrax.dynamics import gravity, planar_two_link

DT = 0.01
N = 2


def _readings(steps=12, seed=0):
    rng = np.random.default_rng(seed)
    q = np.cumsum(rng.normal(scale=0.05, size=(steps, N)), axis=0)
    qd = rng.normal(size=(steps, N))
    q_ref = rng.normal(size=(steps, N))
    qd_ref = rng.normal(size=(steps, N))
    return q, qd, q_ref, qd_ref


def _lecture_pid(kp, ki, kd, dt, q, q_ref, qd_ref):
    """The lecture's pseudocode, literally (numpy, float64)."""
    time, eint, q_prev = 0.0, np.zeros(N), q[0]  # q_prev = the first reading
    taus, times = [], []
    for k in range(len(q)):
        qk = q[k]
        qdot = (qk - q_prev) / dt
        q_prev = qk
        e = q_ref[k] - qk
        edot = qd_ref[k] - qdot
        eint = eint + e * dt
        tau = kp * e + ki * eint + kd * edot
        taus.append(tau)
        time = time + dt
        times.append(time)
    return np.array(taus), np.array(times)


@jax.jit
def _cycles(pid, q, qd, q_ref, qd_ref, qdd_ref, key):
    state = pid.init(q[0], qd[0], key=key)

    def step(state, x):
        k, qk, qdk, r, rd, rdd = x
        tau, state = pid(k * pid.dt, qk, qdk, ReferenceValue(r, rd, rdd), state)
        return state, (tau, state.eint)

    ks = jnp.arange(q.shape[0], dtype=q.dtype)
    return jax.lax.scan(step, state, (ks, q, qd, q_ref, qd_ref, qdd_ref))


def _run(pid, q, qd, q_ref, qd_ref, key=None, qdd_ref=None, traced=False):
    """Cycle a controller over given readings (compiled once per controller structure); numpy
    results unless `traced` (inside jax.grad)."""
    qdd_ref = np.zeros_like(q_ref) if qdd_ref is None else qdd_ref
    arrays = (jnp.asarray(x) for x in (q, qd, q_ref, qd_ref, qdd_ref))
    state, (tau, eint) = _cycles(pid, *arrays, key)
    if traced:
        return tau, eint, state
    return np.asarray(tau), np.asarray(eint), state


GAINS = (np.array([5.0, 3.0]), np.array([2.0, 1.5]), np.array([0.4, 0.2]))


def test_lecture_pseudocode_exactly():
    q, qd, q_ref, qd_ref = _readings()
    pid = make_pid(*GAINS, dt=DT)
    tau, _, state = _run(pid, q, qd, q_ref, qd_ref)
    expected, times = _lecture_pid(*GAINS, DT, q, q_ref, qd_ref)
    np.testing.assert_allclose(tau, expected, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(state.time, times[-1], rtol=1e-14)
    np.testing.assert_array_equal(state.q_prev, q[-1])  # the lecture's q_prev = q


def test_scalar_vector_and_diagonal_matrix_gains_agree():
    q, qd, q_ref, qd_ref = _readings()
    vector = _run(make_pid(*GAINS, dt=DT), q, qd, q_ref, qd_ref)[0]
    matrix = _run(make_pid(*(np.diag(g) for g in GAINS), dt=DT), q, qd, q_ref, qd_ref)[0]
    np.testing.assert_allclose(matrix, vector, rtol=1e-14, atol=1e-14)
    scalar = _run(make_pid(2.0, 1.0, 0.5, dt=DT), q, qd, q_ref, qd_ref)[0]
    as_vector = _run(make_pid(2.0, 1.0, 0.5, dt=DT, n_dof=N), q, qd, q_ref, qd_ref)[0]
    np.testing.assert_allclose(scalar, as_vector, rtol=1e-14)


def test_full_gain_matrix_couples_joints():
    q, qd, q_ref, qd_ref = _readings(steps=1)
    Kp = np.array([[1.0, 2.0], [0.0, 1.0]])
    pid = make_pid(Kp, np.zeros((2, 2)), np.zeros((2, 2)), dt=DT)
    tau = _run(pid, q, qd, q_ref, qd_ref)[0]
    np.testing.assert_allclose(tau[0], Kp @ (q_ref[0] - q[0]), rtol=1e-14)


@settings(max_examples=20, deadline=None)
@given(st.floats(-50, 50, allow_subnormal=False), st.floats(0.1, 20))  # XLA flushes subnormals
def test_limits(tau, limit):
    tau, limit = jnp.asarray(tau), jnp.asarray(limit)
    clipped = apply_limit(tau, limit, "clip")
    smooth = apply_limit(tau, limit, "tanh")
    assert abs(float(clipped)) <= float(limit) and abs(float(smooth)) <= float(limit)
    np.testing.assert_allclose(clipped, np.clip(tau, -limit, limit))
    np.testing.assert_allclose(smooth, limit * np.tanh(tau / limit), rtol=1e-14)
    # tanh is the identity to first order and never flips the sign
    assert float(smooth) * float(tau) >= 0
    np.testing.assert_allclose(jax.grad(apply_limit)(jnp.zeros(()), limit, "tanh"), 1.0)
    np.testing.assert_array_equal(apply_limit(tau, jnp.inf, "tanh"), tau)


def _saturating_case(steps=60):
    """A large constant error: the torque saturates and the integral winds up."""
    q = np.zeros((steps, N))
    q_ref = np.ones((steps, N))
    return q, np.zeros_like(q), q_ref, np.zeros_like(q)


def test_conditional_integration_freezes_the_integral_while_saturated():
    data = _saturating_case()
    plain = make_pid(5.0, 20.0, 0.0, dt=DT, n_dof=N, torque_limit=6.0)
    frozen = plain.replace(anti_windup="conditional")
    tau_p, eint_p, _ = _run(plain, *data)
    tau_c, eint_c, _ = _run(frozen, *data)
    assert np.all(np.abs(tau_p) <= 6.0) and np.all(np.abs(tau_c) <= 6.0)
    np.testing.assert_allclose(eint_p[-1], 60 * DT)  # winds up linearly
    # Kp e = 5 and Ki eint = 20 eint: the integral stops where 5 + 20 eint reaches 6.
    assert np.all(eint_c[-1] <= 0.05 + DT) and np.all(eint_c[-1] >= 0.05)


def test_back_calculation_bounds_the_integral():
    data = _saturating_case(steps=400)
    pid = make_pid(5.0, 20.0, 0.0, dt=DT, n_dof=N, torque_limit=6.0, anti_windup="back-calculation")
    _, eint, _ = _run(pid, *data)
    # Equilibrium of eint' = e + k_aw (tau - tau_raw) with k_aw = 1/Kp: 1 = (5 + 20 eint - 6)/5,
    # so the integral used in the law is 0.3; the one stored after the cycle is 0.3 - e dt.
    np.testing.assert_allclose(eint[-1], 0.3 - DT, rtol=1e-6)
    with pytest.raises(ValueError, match="only used with anti_windup='back-calculation'"):
        _run(pid.replace(anti_windup="conditional", back_calculation_gain=jnp.ones(2)), *data)


def test_derivative_filter_is_a_first_order_lag():
    steps, Tf = 50, 0.05
    q = np.zeros((steps, N))
    qd_ref = np.ones((steps, N))  # edot jumps to 1 at k = 0
    pid = make_pid(0.0, 0.0, 1.0, dt=DT, n_dof=N, derivative_filter=Tf)
    tau = _run(pid, q, q, q, qd_ref)[0]
    alpha = DT / (Tf + DT)
    expected = 1.0 - (1.0 - alpha) ** np.arange(1, steps + 1)
    np.testing.assert_allclose(tau[:, 0], expected, rtol=1e-13)


def test_measured_velocity_replaces_the_finite_difference():
    q, qd, q_ref, qd_ref = _readings()
    pid = make_pid(0.0, 0.0, 1.0, dt=DT, n_dof=N, velocity="measured")
    tau = _run(pid, q, qd, q_ref, qd_ref)[0]
    np.testing.assert_allclose(tau, qd_ref - qd, rtol=1e-14)


def test_delay_shifts_the_readings_by_whole_cycles():
    q, qd, q_ref, qd_ref = _readings(steps=15)
    d = 3
    pid = make_pid(*GAINS, dt=DT)
    delayed = make_pid(*GAINS, dt=DT, delay=d)
    assert delayed.max_delay == d
    # The delayed controller sees q0 for the first d cycles (the arm rested there), then q[k - d].
    shifted = np.concatenate([np.repeat(q[:1], d, axis=0), q[:-d]])
    tau_delayed = _run(delayed, q, qd, q_ref, qd_ref)[0]
    tau_shifted = _run(pid, shifted, qd, q_ref, qd_ref)[0]
    np.testing.assert_allclose(tau_delayed, tau_shifted, rtol=1e-14, atol=1e-14)
    # A batch may vary the delay up to max_delay: delay 0 in a buffer of 3 is no delay.
    tau_zero = _run(delayed.replace(delay=jnp.asarray(0.0)), q, qd, q_ref, qd_ref)[0]
    np.testing.assert_allclose(tau_zero, _run(pid, q, qd, q_ref, qd_ref)[0], rtol=1e-14)


def test_sensor_noise_is_seeded_and_has_the_given_spread():
    steps = 400
    q = np.zeros((steps, N))
    pid = make_pid(1.0, 0.0, 0.0, dt=DT, n_dof=N, noise_std=0.1)  # tau = -reading
    key = jax.random.key(7)
    a = _run(pid, q, q, q, q, key=key)[0]
    b = _run(pid, q, q, q, q, key=key)[0]
    c = _run(pid, q, q, q, q, key=jax.random.key(8))[0]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert 0.09 < np.std(a) < 0.11 and abs(np.mean(a)) < 0.02


def test_feedforward_is_added_before_the_limit():
    arm = planar_two_link()
    q = np.tile([0.3, -0.2], (3, 1))
    zero = np.zeros_like(q)
    pid = make_pid(0.0, 0.0, 0.0, dt=DT, n_dof=N, feedforward=GravityCompensation(arm))
    tau = _run(pid, q, zero, q, zero)[0]
    np.testing.assert_allclose(tau[0], gravity(arm, jnp.asarray(q[0])), rtol=1e-14)
    limited = pid.replace(torque_limit=jnp.array([5.0, 5.0]))
    np.testing.assert_allclose(np.abs(_run(limited, q, zero, q, zero)[0]), 5.0)


def test_gradient_of_torques_with_respect_to_gains_matches_central_differences():
    q, qd, q_ref, qd_ref = _readings()

    def f(gains):
        pid = make_pid(*GAINS, dt=DT, torque_limit=3.0, limit="tanh").replace(**gains)
        return jnp.sum(_run(pid, q, qd, q_ref, qd_ref, traced=True)[0] ** 2)

    gains = {k: jnp.asarray(v) for k, v in zip(("kp", "ki", "kd"), GAINS, strict=True)}
    g = jax.grad(f)(gains)
    for name in gains:
        for i in range(N):
            h = 1e-6
            up = dict(gains, **{name: gains[name].at[i].add(h)})
            dn = dict(gains, **{name: gains[name].at[i].add(-h)})
            fd = (f(up) - f(dn)) / (2 * h)
            np.testing.assert_allclose(g[name][i], fd, rtol=1e-6, atol=1e-8)


def test_whole_pid_is_differentiable():
    # Every leaf is floating (the delay too), so jax.grad of a whole PID works, as optax needs.
    q, qd, q_ref, qd_ref = _readings(steps=5)
    pid = make_pid(*GAINS, dt=DT, torque_limit=3.0, delay=1, derivative_filter=0.02)
    g = jax.grad(lambda p: jnp.sum(_run(p, q, qd, q_ref, qd_ref, traced=True)[0]))(pid)
    assert isinstance(g, PID) and float(g.delay) == 0.0
    assert np.all(np.isfinite(g.kp)) and np.any(g.kp != 0)


def test_vmap_over_gains_equals_a_loop():
    q, qd, q_ref, qd_ref = _readings()
    kps = jnp.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    base = make_pid(*GAINS, dt=DT)

    def taus(kp):
        pid = base.replace(kp=kp)
        state = pid.init(jnp.asarray(q[0]))
        ref = ReferenceValue(jnp.asarray(q_ref[0]), jnp.asarray(qd_ref[0]), jnp.zeros(N))
        return pid(0.0, jnp.asarray(q[0]), jnp.asarray(qd[0]), ref, state)[0]

    batched = jax.vmap(taus)(kps)
    for i in range(3):
        np.testing.assert_allclose(batched[i], taus(kps[i]), rtol=1e-15)


def test_errors():
    q0 = jnp.zeros(N)
    with pytest.raises(ValueError, match=r"PID.kp must be a scalar, a per-joint vector \(2,\)"):
        make_pid(np.ones(3), 0.0, 0.0, dt=DT).init(q0)
    with pytest.raises(ValueError, match="anti_windup='conditional' needs a torque_limit"):
        make_pid(1.0, 1.0, 1.0, dt=DT, anti_windup="conditional").init(q0)
    with pytest.raises(ValueError, match="needs a PRNG key"):
        make_pid(1.0, 1.0, 1.0, dt=DT, noise_std=0.1).init(q0)
    with pytest.raises(ValueError, match="whole number of cycles"):
        make_pid(1.0, 1.0, 1.0, dt=DT, delay=1.5)
    with pytest.raises(ValueError, match=r"PID.limit must be one of \('clip', 'tanh'\)"):
        make_pid(1.0, 1.0, 1.0, dt=DT, limit="soft").init(q0)
    with pytest.raises(ValueError, match="torque_limit must be positive"):
        make_pid(1.0, 1.0, 1.0, dt=DT, torque_limit=0.0, n_dof=N)
    # the numbers are checked with or without n_dof
    with pytest.raises(ValueError, match="torque_limit must be positive"):
        make_pid(1.0, 1.0, 1.0, dt=DT, torque_limit=[1.0, -1.0])
    with pytest.raises(ValueError, match=r"PID.ki has non-finite entries \(the first at \(1,\)\)"):
        make_pid(1.0, [1.0, np.nan], 1.0, dt=DT)
    with pytest.raises(ValueError, match=r"PID.derivative_filter must be >= 0"):
        make_pid(1.0, 1.0, 1.0, dt=DT, derivative_filter=-0.01)
    with pytest.raises(ValueError, match="PID.dt must be a positive Python float"):
        make_pid(1.0, 1.0, 1.0, dt=-1.0)
    with pytest.raises(ValueError, match="PID.velocity must be one of"):
        make_pid(1.0, 1.0, 1.0, dt=DT, velocity="tachometer").init(q0)
    with pytest.raises(ValueError, match=r"q0 must have shape \(n,\)"):
        make_pid(1.0, 1.0, 1.0, dt=DT).init(jnp.zeros((3, N)))
