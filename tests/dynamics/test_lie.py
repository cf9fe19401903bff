"""The lecture's adjoint identities and the exponential map, against independent truth
(matrix exponential of the hat, numpy inverses) on random group elements."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lagrax.dynamics import lie

TOL = 1e-12
seeds = st.integers(min_value=0, max_value=2**31 - 1)
SETTINGS = settings(max_examples=20, deadline=None)


def random_pose(rng, scale=2.0):
    xi = rng.normal(size=6) * scale
    return lie.exp(jnp.asarray(xi))


def test_hat_vee_round_trip():
    rng = np.random.default_rng(0)
    for shape in [(3,), (6,)]:
        x = jnp.asarray(rng.normal(size=shape))
        np.testing.assert_allclose(lie.vee(lie.hat(x)), x, atol=0)
    w, u = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(lie.hat(jnp.asarray(w)) @ u, np.cross(w, u), atol=TOL)


@SETTINGS
@given(seeds, st.floats(min_value=1e-9, max_value=6.0))
def test_exp_equals_matrix_exponential_of_hat(seed, scale):
    rng = np.random.default_rng(seed)
    xi = rng.normal(size=6)
    xi = jnp.asarray(xi / np.linalg.norm(xi[3:]) * scale)
    np.testing.assert_allclose(lie.exp(xi), jax.scipy.linalg.expm(lie.hat(xi)), atol=1e-11)
    np.testing.assert_allclose(lie.exp(xi[3:]), jax.scipy.linalg.expm(lie.hat(xi[3:])), atol=1e-11)


def test_exp_of_pure_translation_and_zero():
    v = jnp.array([0.3, -0.2, 1.5])
    T = lie.exp(jnp.concatenate([v, jnp.zeros(3)]))
    np.testing.assert_allclose(T, lie.make_pose(jnp.eye(3), v), atol=0)
    np.testing.assert_allclose(lie.exp(jnp.zeros(6)), jnp.eye(4), atol=0)


def test_exp_gradient_is_finite_at_zero_and_equals_generators():
    """d/dt exp(t xi) at t = 0 is hat(xi), also through the zero-angle branch."""
    xi = jnp.array([0.1, 0.2, 0.3, 0.4, -0.5, 0.6])
    J = jax.jacfwd(lie.exp)(jnp.zeros(6))  # (4, 4, 6)
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J @ xi, lie.hat(xi), atol=TOL)
    g = jax.grad(lambda x: lie.exp(x).sum())(jnp.zeros(6))
    assert np.all(np.isfinite(g))


@SETTINGS
@given(seeds)
def test_adjoint_of_inverse_is_inverse_of_adjoint(seed):
    T = random_pose(np.random.default_rng(seed))
    Ad = lie.adjoint(T)
    np.testing.assert_allclose(lie.adjoint(lie.inverse(T)), np.linalg.inv(Ad), atol=1e-10)
    np.testing.assert_allclose(lie.adjoint_inverse(T), np.linalg.inv(Ad), atol=1e-10)
    np.testing.assert_allclose(lie.inverse(T) @ T, np.eye(4), atol=TOL)


@SETTINGS
@given(seeds)
def test_adjoint_is_a_homomorphism(seed):
    rng = np.random.default_rng(seed)
    T1, T2 = random_pose(rng), random_pose(rng)
    np.testing.assert_allclose(lie.adjoint(T1) @ lie.adjoint(T2), lie.adjoint(T1 @ T2), atol=1e-10)


@SETTINGS
@given(seeds)
def test_adjoint_transpose_is_not_adjoint_of_transpose(seed):
    """[Ad_g]^T is the wrench map; it is neither [Ad_{g^T}] (g^T = (R^T, d) is not the inverse)
    nor [Ad_{g^-1}] for a general g."""
    T = random_pose(np.random.default_rng(seed))
    R, d = T[:3, :3], T[:3, 3]
    Ad_T = lie.adjoint(T).T
    assert np.abs(Ad_T - lie.adjoint(lie.make_pose(R.T, d))).max() > 1e-3
    assert np.abs(Ad_T - lie.adjoint(lie.inverse(T))).max() > 1e-3


@SETTINGS
@given(seeds)
def test_block_forms_of_inverse_and_transpose(seed):
    T = random_pose(np.random.default_rng(seed))
    R, d = np.asarray(T[:3, :3]), np.asarray(T[:3, 3])
    D = np.asarray(lie.hat(jnp.asarray(d)))
    Z = np.zeros((3, 3))
    np.testing.assert_allclose(
        np.linalg.inv(lie.adjoint(T)), np.block([[R.T, -R.T @ D], [Z, R.T]]), atol=1e-10
    )
    np.testing.assert_allclose(lie.adjoint(T).T, np.block([[R.T, Z], [-R.T @ D, R.T]]), atol=TOL)


@SETTINGS
@given(seeds)
def test_power_is_invariant_under_change_of_frame(seed):
    rng = np.random.default_rng(seed)
    T_ab = random_pose(rng)
    xi_b, F_b = jnp.asarray(rng.normal(size=6)), jnp.asarray(rng.normal(size=6))
    xi_a = lie.transform_twist(T_ab, xi_b)
    F_a = lie.transform_wrench(lie.inverse(T_ab), F_b)  # F_a = Ad_{g_ba}^T F_b
    np.testing.assert_allclose(jnp.dot(F_a, xi_a), jnp.dot(F_b, xi_b), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(xi_a, lie.adjoint(T_ab) @ xi_b, atol=1e-11)
    np.testing.assert_allclose(F_a, lie.adjoint(lie.inverse(T_ab)).T @ F_b, atol=1e-11)


def test_twist_of_a_rotating_frame_matches_adjoint():
    """Spin about z at the point (1, 0, 0): seen from the origin, v = -w x r = (0, -1, 0)."""
    T = lie.make_pose(jnp.eye(3), jnp.array([1.0, 0.0, 0.0]))
    xi = lie.transform_twist(T, jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(xi, [0.0, -1.0, 0.0, 0.0, 0.0, 1.0], atol=0)


def test_swap_twist_order_is_an_involution():
    x = jnp.arange(6.0)
    np.testing.assert_array_equal(lie.swap_twist_order(x), [3, 4, 5, 0, 1, 2])
    np.testing.assert_array_equal(lie.swap_twist_order(lie.swap_twist_order(x)), x)
    J = jnp.arange(12.0).reshape(6, 2)
    np.testing.assert_array_equal(lie.swap_twist_order(J)[0], J[3])


def test_functions_work_under_jit_and_vmap():
    xs = jnp.asarray(np.random.default_rng(1).normal(size=(5, 6)))
    batched = jax.jit(jax.vmap(lie.exp))(xs)
    np.testing.assert_allclose(batched, np.stack([lie.exp(x) for x in xs]), atol=1e-13)


@pytest.mark.parametrize(
    "fn, arg, match",
    [
        (lie.hat, jnp.zeros(4), r"shape \(3,\) or a twist of shape \(6,\)"),
        (lie.vee, jnp.zeros((2, 2)), r"\(3, 3\) or \(4, 4\) matrix"),
        (lie.exp, jnp.zeros(5), r"rotation vector \(3,\) or a twist \(6,\)"),
        (lie.swap_twist_order, jnp.zeros(5), "leading axis of length 6"),
    ],
)
def test_bad_shapes_are_refused(fn, arg, match):
    with pytest.raises(ValueError, match=match):
        fn(arg)
