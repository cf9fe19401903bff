"""Systems shared by the control tests.

Most tests here are about the controllers and the rollout's own logic, not the chain code, so
they use Lagrangians written out by hand (a fraction of a chain's compile time); the MJX
comparisons and the chain-specific tests use `lagrax.dynamics` chains.
"""

import jax.numpy as jnp
import pytest

from lagrax.dynamics import LagrangianSystem


def _lecture_arm_lagrangian(q, qd, m):
    """The lecture's two-link arm (point masses m = (m1, m2) at the ends of 1 m links, q from
    the x axis, gravity 9.81 along -y), written out by hand."""
    c1, s1 = jnp.cos(q[0]), jnp.sin(q[0])
    c12, s12 = jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])
    w1, w12 = qd[0], qd[0] + qd[1]
    v2x, v2y = -s1 * w1 - s12 * w12, c1 * w1 + c12 * w12
    K = 0.5 * m[0] * w1**2 + 0.5 * m[1] * (v2x**2 + v2y**2)
    P = 9.81 * (m[0] * s1 + m[1] * (s1 + s12))
    return K - P


def lecture_arm(m1=1.0, m2=1.0):
    """`planar_two_link(m1, m2)` as a `LagrangianSystem` whose masses are traced parameters."""
    return LagrangianSystem(_lecture_arm_lagrangian, 2, params=jnp.stack([m1, m2]).astype(float))


@pytest.fixture(scope="session")
def hand_arm():
    return lecture_arm
