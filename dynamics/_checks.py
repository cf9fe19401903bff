"""Trace-time input checks shared by kinematics and dynamics (plain Python: free under jit)."""

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from lagrax.dynamics._compile import jit


def concrete(*trees) -> bool:
    """Whether the values can be checked in Python: no leaf of the trees is being traced (under
    jit, grad or vmap a check of a value cannot run, and is left to the caller's concrete
    call)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def check_finite(x, name: str) -> None:
    """A ValueError naming the first non-finite entry of a concrete floating array `x` (any
    shape, so also a batch); a traced or non-floating one passes."""
    if not concrete(x):
        return
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        return
    bad = ~np.isfinite(x)
    if np.any(bad):
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name} has non-finite entries (the first at {at}): {x}")


def vector(system, x, name: str):
    """`x` as an (n,) floating array for a system of n degrees of freedom, or a ValueError.

    Integer input (a list like [0, 0]) is promoted to the default float dtype; floating input
    keeps its dtype, promoted to the system's when the system is wider (a float64 chain driven
    by float32 states computes, and differentiates, in float64: nothing is silently downcast).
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
    system_dtype = getattr(system, "dtype", None)  # a Chain's; a LagrangianSystem has none
    if system_dtype is not None:
        x = x.astype(jnp.result_type(x.dtype, system_dtype))
    return x


def entry_point(check_system: Callable[[object], None], **jit_kwargs):
    """Decorator for a public `f(system, ...)`: jit it, and check the system in plain Python
    first, so a wrong first argument gets lagrax's message rather than one from inside jit.

    The jitted function is compiled once per system structure (joint types, n) and dtype and
    the compilation is shared by every later call, from notebooks and tests alike.
    """

    def decorate(fn):
        jitted = jit(fn, **jit_kwargs)

        @functools.wraps(fn)
        def wrapper(system, *args, **kwargs):
            check_system(system)
            return jitted(system, *args, **kwargs)

        return wrapper

    return decorate
