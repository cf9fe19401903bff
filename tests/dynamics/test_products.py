"""The chain's small products have two forms (einsum on CPU, broadcast multiply-adds on other
backends) and its Lagrangian sweep two representations (stacked arrays, scalar components),
chosen by backend and chain length or forced by `chain.ELEMENTWISE_PRODUCTS`; both give the
same dynamics and the same parameter gradients. CI runs on CPU, so the GPU forms are checked
here by forcing them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lagrax.dynamics import chain as chain_module
from lagrax.dynamics import lagrangian, random_chain


def _dynamics(system, q, qd, tau):
    # the unjitted internals under a fresh jit, so each form is traced anew
    M = lagrangian._mass_matrix_at(system, q, qd)
    h = lagrangian._bias(system, q, qd)
    return M, h, lagrangian.cholesky_solve(M, tau - h)


@pytest.mark.parametrize("n", [2, 6])
def test_elementwise_products_equal_einsum(monkeypatch, n):
    system = random_chain(n, seed=n)
    rng = np.random.default_rng(0)
    q, qd, tau = (jnp.asarray(rng.normal(size=(16, n))) for _ in range(3))
    results = {}
    for elementwise in (False, True):
        monkeypatch.setattr(chain_module, "ELEMENTWISE_PRODUCTS", elementwise)
        f = jax.jit(jax.vmap(_dynamics, in_axes=(None, 0, 0, 0)))
        results[elementwise] = f(system, q, qd, tau)
    for a, b in zip(results[False], results[True], strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(a))))


@pytest.mark.parametrize("n", [3, 5])
def test_both_sweeps_have_the_same_parameter_gradients(monkeypatch, n):
    system = random_chain(n, seed=n - 2, prismatic_fraction=0.5)  # with prismatic joints
    rng = np.random.default_rng(1)
    q, qd, tau = (jnp.asarray(rng.normal(size=n)) for _ in range(3))

    def loss(system):
        M, h, qdd = _dynamics(system, q, qd, tau)
        return jnp.sum(qdd**2) + jnp.sum(M) + jnp.sum(h)

    grads = {}
    for scalar in (False, True):
        monkeypatch.setattr(chain_module, "ELEMENTWISE_PRODUCTS", scalar)
        assert chain_module._scalar_sweep(system) is scalar
        grads[scalar] = jax.jit(jax.grad(loss))(system)
    leaves = zip(
        jax.tree_util.tree_leaves(grads[False]), jax.tree_util.tree_leaves(grads[True]), strict=True
    )
    for a, b in leaves:
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-10 * (1 + float(jnp.max(jnp.abs(a)))))


def test_default_form_follows_the_backend(monkeypatch):
    monkeypatch.setattr(chain_module, "ELEMENTWISE_PRODUCTS", None)
    assert chain_module._elementwise() is (jax.default_backend() != "cpu")
    on_gpu = jax.default_backend() != "cpu"
    assert chain_module._scalar_sweep(random_chain(3, seed=0)) is True
    assert chain_module._scalar_sweep(random_chain(6, seed=0)) is on_gpu
