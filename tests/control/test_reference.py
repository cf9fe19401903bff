"""Reference trajectories: closed forms, boundary conditions, derivative consistency, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lagrax.control import (
    Cubic,
    MinimumJerk,
    Quintic,
    ReferenceValue,
    Sinusoid,
    Step,
    as_reference,
    sampled,
)

floats = st.floats(-2.0, 2.0, allow_nan=False)
vec2 = st.lists(floats, min_size=2, max_size=2).map(np.array)


def _time_derivatives(ref, t):
    """d/dt of q and qd by forward-mode autodiff in t: an independent check of qd and qdd."""
    dq = jax.jacfwd(lambda t: ref(t).q)(t)
    dqd = jax.jacfwd(lambda t: ref(t).qd)(t)
    return dq, dqd


def test_step_is_constant_or_switches():
    ref = Step(jnp.array([0.5, -0.3]))
    for t in (0.0, 1.0, 10.0):
        value = ref(t)
        assert isinstance(value, ReferenceValue)
        np.testing.assert_array_equal(value.q, [0.5, -0.3])
        np.testing.assert_array_equal(value.qd, [0.0, 0.0])
        np.testing.assert_array_equal(value.qdd, [0.0, 0.0])
    switched = Step(jnp.array([1.0, 2.0]), initial=jnp.zeros(2), t_step=0.5)
    np.testing.assert_array_equal(switched(0.49).q, [0.0, 0.0])
    np.testing.assert_array_equal(switched(0.5).q, [1.0, 2.0])


def test_quintic_closed_form_midpoint_and_ends():
    # Rest to rest over T: q(T/2) = mid, qd(T/2) = 15/8 D/T, qdd(T/2) = 0 (by symmetry).
    q0, q1, T = jnp.array([0.0, 1.0]), jnp.array([1.0, -1.0]), 2.0
    ref = Quintic(q0, q1, duration=T, t0=0.5)
    mid = ref(0.5 + T / 2)
    np.testing.assert_allclose(mid.q, (q0 + q1) / 2, atol=1e-15)
    np.testing.assert_allclose(mid.qd, 15 / 8 * (q1 - q0) / T, atol=1e-14)
    np.testing.assert_allclose(mid.qdd, 0.0, atol=1e-13)
    for t, q in ((0.0, q0), (0.5, q0), (2.5, q1), (9.0, q1)):
        value = ref(t)
        np.testing.assert_allclose(value.q, q, atol=1e-15)
        np.testing.assert_allclose(value.qd, 0.0, atol=1e-14)


def test_minimum_jerk_equals_rest_to_rest_quintic():
    q0, q1 = jnp.array([0.2, -0.1]), jnp.array([1.0, 0.5])
    mj, qu = MinimumJerk(q0, q1, duration=1.5), Quintic(q0, q1, duration=1.5)
    for t in np.linspace(-0.2, 1.7, 23):
        for a, b in zip(mj(t), qu(t), strict=True):
            np.testing.assert_allclose(a, b, atol=1e-14)
    # The classic profile 10 s^3 - 15 s^4 + 6 s^5 at s = 0.25.
    s = 0.25
    np.testing.assert_allclose(mj(s * 1.5).q, q0 + (q1 - q0) * (10 * s**3 - 15 * s**4 + 6 * s**5))


@settings(max_examples=25, deadline=None)
@given(vec2, vec2, vec2, vec2, vec2, vec2, st.floats(0.2, 3.0))
def test_quintic_meets_all_boundary_conditions(q0, q1, v0, v1, a0, a1, T):
    ref = Quintic(q0, q1, duration=T, qd0=v0, qd1=v1, qdd0=a0, qdd1=a1)
    # Just inside the window, where the derivatives are the polynomial's. Close enough that the
    # jerk's first-order drift of qdd (up to ~1e5 rad/s^3 at T = 0.2 s) stays below 1e-6.
    eps = 1e-12
    start, end = ref(eps), ref(T - eps)
    np.testing.assert_allclose(start.q, q0, atol=1e-8)
    np.testing.assert_allclose(start.qd, v0, atol=1e-6)
    np.testing.assert_allclose(start.qdd, a0, atol=1e-5)
    np.testing.assert_allclose(end.q, q1, atol=1e-8)
    np.testing.assert_allclose(end.qd, v1, atol=1e-6)
    np.testing.assert_allclose(end.qdd, a1, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(vec2, vec2, vec2, vec2, st.floats(0.2, 3.0))
def test_cubic_meets_boundary_conditions(q0, q1, v0, v1, T):
    ref = Cubic(q0, q1, duration=T, qd0=v0, qd1=v1)
    eps = 1e-9
    np.testing.assert_allclose(ref(eps).q, q0, atol=1e-8)
    np.testing.assert_allclose(ref(eps).qd, v0, atol=1e-6)
    np.testing.assert_allclose(ref(T - eps).q, q1, atol=1e-8)
    np.testing.assert_allclose(ref(T - eps).qd, v1, atol=1e-6)


REFERENCES = {
    "cubic": Cubic(
        jnp.array([0.1, 0.2]), jnp.array([1.0, -0.4]), 1.3, 0.1, qd0=jnp.array([0.3, 0.0])
    ),
    "quintic": Quintic(
        jnp.array([0.1, 0.2]), jnp.array([1.0, -0.4]), 1.3, qdd1=jnp.array([0.5, 1.0])
    ),
    "minjerk": MinimumJerk(jnp.array([0.1, 0.2]), jnp.array([1.0, -0.4]), 1.3),
    "sine": Sinusoid(jnp.array([0.3, 0.1]), jnp.array([0.5, 2.0]), 0.2, jnp.array([0.1, -0.2])),
}


@pytest.mark.parametrize("name", sorted(REFERENCES))
@pytest.mark.parametrize("t", [0.37, 0.9, 1.21])
def test_velocity_and_acceleration_are_time_derivatives(name, t):
    ref = REFERENCES[name]
    dq, dqd = _time_derivatives(ref, jnp.asarray(t))
    np.testing.assert_allclose(ref(t).qd, dq, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ref(t).qdd, dqd, rtol=1e-12, atol=1e-12)


def test_sinusoid_closed_form():
    ref = Sinusoid(jnp.array([0.3]), 0.5, phase=0.1, offset=1.0)
    w = 2 * np.pi * 0.5
    t = 0.7
    np.testing.assert_allclose(ref(t).q, 1.0 + 0.3 * np.sin(w * t + 0.1))
    np.testing.assert_allclose(ref(t).qd, 0.3 * w * np.cos(w * t + 0.1))
    np.testing.assert_allclose(ref(t).qdd, -0.3 * w**2 * np.sin(w * t + 0.1))


def test_sampled_interpolates_and_differentiates():
    t = np.linspace(0.0, 1.0, 2001)
    q = np.stack([np.sin(2 * t), t**2], axis=1)
    ref = sampled(t, q)
    np.testing.assert_allclose(ref(t[37]).q, q[37], atol=1e-15)
    np.testing.assert_allclose(ref(0.5).qd, [2 * np.cos(1.0), 1.0], atol=1e-6)
    np.testing.assert_allclose(ref(0.5).qdd, [-4 * np.sin(1.0), 2.0], atol=1e-4)
    np.testing.assert_allclose(ref(5.0).q, q[-1])  # held after the last sample
    given_qd = sampled(t, q, qd=np.ones_like(q))
    np.testing.assert_allclose(given_qd(0.3).qd, [1.0, 1.0])


def test_references_under_jit_and_vmap():
    ref = REFERENCES["quintic"]
    ts = jnp.linspace(0.0, 1.5, 7)
    batched = jax.vmap(ref)(ts)
    jitted = jax.jit(lambda t: ref(t))
    for i, t in enumerate(ts):
        np.testing.assert_allclose(batched.q[i], jitted(t).q, atol=1e-15)
    targets = jnp.array([[0.1, 0.2], [0.3, 0.4]])
    qs = jax.vmap(lambda g: Step(g)(0.0).q)(targets)
    np.testing.assert_array_equal(qs, targets)


def test_gradient_with_respect_to_reference_parameters():
    def f(q1):
        return jnp.sum(Quintic(jnp.zeros(2), q1, 2.0)(0.7).q ** 2)

    q1 = jnp.array([0.4, -0.9])
    s = 10 * 0.35**3 - 15 * 0.35**4 + 6 * 0.35**5
    np.testing.assert_allclose(jax.grad(f)(q1), 2 * s * s * q1, rtol=1e-12)


def test_as_reference():
    np.testing.assert_array_equal(as_reference([1.0, 2.0])(0.0).q, [1.0, 2.0])
    ref = REFERENCES["sine"]
    assert as_reference(ref) is ref


def test_errors():
    with pytest.raises(ValueError, match=r"duration must be positive"):
        Quintic(jnp.zeros(2), jnp.ones(2), duration=0.0)(0.1)
    with pytest.raises(ValueError, match=r"Cubic.q1 must be a vector of shape \(2,\)"):
        Cubic(jnp.zeros(2), jnp.ones(3), duration=1.0)(0.1)
    with pytest.raises(ValueError, match=r"Step.target must be a vector"):
        Step(jnp.zeros((2, 2)))(0.0)
    with pytest.raises(ValueError, match=r"strictly increasing"):
        sampled([0.0, 0.0, 1.0], np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"t of shape \(K,\) and q of shape \(K, n\)"):
        sampled([0.0, 1.0], np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"Sinusoid.frequency must be a scalar or shape \(2,\)"):
        Sinusoid(jnp.ones(2), jnp.ones(3))(0.0)
