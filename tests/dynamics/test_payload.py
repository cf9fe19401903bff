"""Payloads and mass scaling: the closed form, an independent energy check, gradients, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lagrax.dynamics import (
    forward_kinematics,
    kinetic_energy,
    planar_two_link,
    potential_energy,
    random_chain,
    scale_masses,
    space_jacobian,
    with_payload,
)


def test_payload_at_the_tip_of_the_lecture_arm_is_a_heavier_m2():
    # planar_two_link's m2 sits at the last link's frame origin, where the payload goes.
    arm = with_payload(planar_two_link(m1=1.0, m2=1.0), 0.7)
    reference = planar_two_link(m1=1.0, m2=1.7)
    for field in ("mass", "com", "inertia"):
        np.testing.assert_allclose(getattr(arm, field), getattr(reference, field), atol=1e-15)
    assert with_payload(planar_two_link(), 0.0).mass[1] == 1.0


def _point_velocity(chain, q, qd, r):
    """Velocity of a point r fixed in the last link's frame: v_s + w_s x p (space twist)."""
    V = space_jacobian(chain, q) @ qd
    p = (forward_kinematics(chain, q) @ jnp.append(r, 1.0))[:3]
    return V[:3] + jnp.cross(V[3:], p), p


@settings(max_examples=8, deadline=None)
@given(
    st.floats(0.0, 3.0),
    st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3),
    st.integers(0, 1000),
)
def test_energies_gain_exactly_the_point_mass_terms(mass, offset, seed):
    # Independent of the parallel-axis algebra: K' = K + m_p |v_r|^2 / 2, P' = P - m_p g . p_r.
    chain = random_chain(3, seed=7)
    rng = np.random.default_rng(seed)
    q, qd = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3))
    r = jnp.asarray(offset)
    loaded = with_payload(chain, mass, r)
    v, p = _point_velocity(chain, q, qd, r)
    K_expected = kinetic_energy(chain, q, qd) + 0.5 * mass * jnp.dot(v, v)
    P_expected = potential_energy(chain, q) - mass * jnp.dot(chain.gravity, p)
    np.testing.assert_allclose(kinetic_energy(loaded, q, qd), K_expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(potential_energy(loaded, q), P_expected, rtol=1e-12, atol=1e-12)
    moments = np.linalg.eigvalsh(np.asarray(loaded.inertia[-1]))
    assert moments[0] >= -1e-12 and moments[0] + moments[1] >= moments[2] - 1e-12


def test_vmap_and_grad_over_the_payload_mass():
    arm = planar_two_link()
    masses = jnp.array([0.0, 0.5, 2.0])
    arms = jax.vmap(with_payload, in_axes=(None, 0))(arm, masses)
    np.testing.assert_allclose(arms.mass[:, 1], 1.0 + masses)
    q = jnp.array([0.2, 0.3])

    def P(m):
        return potential_energy(with_payload(arm, m, jnp.array([0.1, 0.0, 0.0])), q)

    h = 1e-6
    np.testing.assert_allclose(jax.grad(P)(0.4), (P(0.4 + h) - P(0.4 - h)) / (2 * h), rtol=1e-8)


def test_scale_masses():
    chain = random_chain(3, seed=2)
    scaled = scale_masses(chain, jnp.array([0.8, 1.0, 1.2]))
    np.testing.assert_allclose(scaled.mass, chain.mass * jnp.array([0.8, 1.0, 1.2]))
    np.testing.assert_allclose(scaled.inertia[2], 1.2 * chain.inertia[2])
    np.testing.assert_array_equal(scaled.com, chain.com)
    q, qd = jnp.array([0.1, 0.2, 0.3]), jnp.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(
        kinetic_energy(scale_masses(chain, 1.1), q, qd), 1.1 * kinetic_energy(chain, q, qd)
    )


def test_errors():
    arm = planar_two_link()
    with pytest.raises(ValueError, match="payload mass must be finite and >= 0 kg"):
        with_payload(arm, -1.0)
    with pytest.raises(ValueError, match=r"payload offset must have shape \(3,\)"):
        with_payload(arm, 1.0, jnp.zeros(2))
    with pytest.raises(ValueError, match="needs a lagrax.dynamics.Chain"):
        with_payload("arm", 1.0)
    with pytest.raises(ValueError, match="mass scale factors must be positive"):
        scale_masses(arm, jnp.array([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"mass scale must be a scalar or shape \(2,\)"):
        scale_masses(arm, jnp.ones(3))
