"""The learned Lagrangian (DeLaN) on the lecture's two-link arm: structure and torque fit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lagrax.dynamics import mass_matrix, planar_two_link
from lagrax.optimize import (
    concatenate,
    delan_system,
    exciting_trajectory,
    fit_torque_model,
    from_inverse_dynamics,
    init_delan,
    predict_delan,
    torque_nmse,
)


@pytest.fixture(scope="module")
def trained():
    arm = planar_two_link()
    train = concatenate(
        from_inverse_dynamics(arm, exciting_trajectory(2, seed=s, frequency=0.5), duration=2.0,
                              dt=2e-2)
        for s in range(4)
    )  # fmt: skip
    params0 = init_delan(jax.random.key(0), 2, hidden=(32, 32))
    params, history = fit_torque_model(predict_delan, params0, train, steps=1500)
    return params, history


def test_delan_mass_matrix_is_positive_definite_for_any_weights():
    params = init_delan(jax.random.key(3), 2, hidden=(8,))
    for q in np.random.default_rng(0).normal(size=(5, 2)) * 3:
        M = mass_matrix(delan_system(params, 2), jnp.asarray(q))
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(np.asarray(M))[0] >= 1e-3 - 1e-12  # eps I floor


def test_delan_fits_held_out_torques(trained):
    params, history = trained
    assert history[-1] < 1e-2 * history[0]
    arm = planar_two_link()
    held = from_inverse_dynamics(arm, exciting_trajectory(2, seed=9, frequency=0.5), duration=2.0,
                                 dt=2e-2)  # fmt: skip
    tau = jax.vmap(lambda q, qd, qdd: predict_delan(params, q, qd, qdd))(held.q, held.qd, held.qdd)
    assert np.all(torque_nmse(tau, held.tau) < 1e-2)
