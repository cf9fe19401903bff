"""Trace-time input checks shared by kinematics and dynamics (plain Python: free under jit)."""

import jax.numpy as jnp


def vector(system, x, name: str):
    """`x` as an (n,) floating array for a system of n degrees of freedom, or a ValueError.

    Integer input (a list like [0, 0]) is promoted to the default float dtype; floating input
    keeps its dtype (float32 stays float32, nothing is silently downcast).
    """
    x = jnp.asarray(x)
    n = system.n_dof
    if x.shape != (n,):
        hint = " (batch with jax.vmap; the physics takes one state)" if x.ndim > 1 else ""
        raise ValueError(f"{name} must have shape ({n},) for a {n}-DoF system, got {x.shape}{hint}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        if not (jnp.issubdtype(x.dtype, jnp.integer) or x.dtype == bool):
            raise ValueError(f"{name} must be a real floating array, got dtype {x.dtype}")
        x = x.astype(jnp.result_type(float))
    return x
