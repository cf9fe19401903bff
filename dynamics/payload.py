"""Payloads and mass changes on a serial chain: what a gripped object or a mass error does to a
`Chain`'s inertial parameters.

Both functions return a new `Chain` with the same kinematics and structure and are pure in
their (traceable) arguments, so `jax.vmap` over payload masses builds a batch of arms and
`jax.grad` reaches the payload mass. They skip `make_chain`'s Python value checks when traced
(the result is physical for every admissible input) and make them when the inputs are concrete.
"""

import jax.numpy as jnp
import numpy as np

from lagrax.dynamics import _checks
from lagrax.dynamics import chain as _chain

__all__ = ["with_payload", "scale_masses"]


def _check_chain(arm, who):
    if not isinstance(arm, _chain.Chain):
        raise ValueError(f"{who} needs a lagrax.dynamics.Chain, got {type(arm).__name__}")


def with_payload(arm: _chain.Chain, mass, offset=None) -> _chain.Chain:
    """Add a point mass to the last link (the load in the gripper).

    The last link's mass $m$, centre of mass $c$ and rotational inertia $I_c$ (about c, in the
    link's axes) combine with a point mass $m_p$ at $r$ (link frame) into

    $m' = m + m_p$, $c' = (m c + m_p r)/m'$,
    $I' = I_c + m\\,(|d|^2 E - d d^T) + m_p\\,(|d_p|^2 E - d_p d_p^T)$ with $d = c - c'$,
    $d_p = r - c'$ (parallel-axis theorem; a point mass has no inertia of its own).

    Args:
        arm: a `Chain` of n links.
        mass: () payload mass $m_p \\ge 0$, kg (may be traced; 0 leaves the arm unchanged).
        offset: (3,) payload position r in the last link's frame, m (default the frame origin,
            which for `planar_two_link` is the tip, where m2 sits).

    Returns:
        The arm carrying the payload.

    Raises:
        ValueError: for a negative or non-finite mass, or an offset that is not (3,).

    Example:
        >>> from lagrax.dynamics import planar_two_link, gravity
        >>> arm = with_payload(planar_two_link(), 0.5)  # m2: 1 kg -> 1.5 kg at the tip
        >>> print(arm.mass, gravity(arm, jnp.zeros(2)).round(3))  # G = [(m1 + 2 m2) g, m2 g]
        [1.  1.5] [39.24 14.715]
    """
    _check_chain(arm, "with_payload")
    dtype = arm.dtype
    mass = jnp.asarray(mass, dtype)
    if mass.shape != ():
        raise ValueError(f"payload mass must be a scalar (kg), got shape {mass.shape}")
    r = jnp.zeros(3, dtype) if offset is None else jnp.asarray(offset, dtype)
    if r.shape != (3,):
        raise ValueError(
            f"payload offset must have shape (3,) (in the last link's frame), got {r.shape}"
        )
    if _checks.concrete(mass, r):
        if not np.isfinite(float(mass)) or float(mass) < 0:
            raise ValueError(f"payload mass must be finite and >= 0 kg, got {float(mass)}")
        if not np.all(np.isfinite(np.asarray(r))):
            raise ValueError(f"payload offset must be finite, got {r}")
    m, c, I = arm.mass[-1], arm.com[-1], arm.inertia[-1]
    m_new = m + mass
    c_new = (m * c + mass * r) / m_new
    E = jnp.eye(3, dtype=dtype)

    def shift(mass_i, d):
        return mass_i * (jnp.dot(d, d) * E - jnp.outer(d, d))

    I_new = I + shift(m, c - c_new) + shift(mass, r - c_new)
    return _chain.replace(
        arm,
        mass=arm.mass.at[-1].set(m_new),
        com=arm.com.at[-1].set(c_new),
        inertia=arm.inertia.at[-1].set(I_new),
    )


def scale_masses(arm: _chain.Chain, scale) -> _chain.Chain:
    """Scale every link's mass and rotational inertia (the same density, a different size of
    error): $m_i' = s_i m_i$, $I_i' = s_i I_i$; centres of mass are unchanged.

    Used for model-error studies (a controller whose model is 20% light) and for randomising a
    batch (`--randomize mass=0.2` draws $s_i \\sim U(0.8, 1.2)$).

    Args:
        arm: a `Chain` of n links.
        scale: () or (n,) positive factors $s_i$.

    Raises:
        ValueError: for a shape other than () or (n,), or a non-positive factor.

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> print(scale_masses(planar_two_link(), jnp.array([1.2, 0.8])).mass)
        [1.2 0.8]
    """
    _check_chain(arm, "scale_masses")
    n = arm.n_dof
    s = jnp.asarray(scale, arm.dtype)
    if s.shape not in ((), (n,)):
        raise ValueError(f"mass scale must be a scalar or shape ({n},), got {s.shape}")
    if _checks.concrete(s) and not np.all(np.asarray(s) > 0):
        raise ValueError(f"mass scale factors must be positive, got {np.asarray(s)}")
    s = jnp.broadcast_to(s, (n,))
    return _chain.replace(arm, mass=arm.mass * s, inertia=arm.inertia * s[:, None, None])
