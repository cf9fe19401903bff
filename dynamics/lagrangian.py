"""Equations of motion from a Lagrangian, by automatic differentiation.

For $L(q, \\dot q) = K(q, \\dot q) - P(q)$ the Euler-Lagrange equations
$\\tau = \\frac{d}{dt} \\frac{\\partial L}{\\partial \\dot q} - \\frac{\\partial L}{\\partial q}$
give the lecture's $\\tau = M(q) \\ddot q + C(q, \\dot q) \\dot q + G(q)$ with

- $M = \\partial^2 L / \\partial \\dot q^2$,
- $G = \\partial P / \\partial q$,
- $h = C \\dot q + G = (\\partial_q \\partial_{\\dot q} L)\\, \\dot q - \\partial L / \\partial q$:
  one Jacobian-vector product of $\\partial L / \\partial \\dot q$, no C needed,
- $C_{ij} = \\sum_k \\Gamma_{ijk} \\dot q_k$ with the Christoffel symbols
  $\\Gamma_{ijk} = \\tfrac12 (\\partial_k M_{ij} + \\partial_j M_{ik}
  - \\partial_i M_{jk})$, so that
  $\\dot M - 2C$ is skew-symmetric.

Joint friction is not in L (a Lagrangian describes conservative forces only). A `Chain`'s
friction $\\tau_f(\\dot q) = f_v \\odot \\dot q + f_c \\odot \\mathrm{sgn}(\\dot q)$
(`joint_friction`, `lagrax.dynamics.chain.friction_law`) is a generalised force the joints
lose, so the equations of motion become $M \\ddot q + h + \\tau_f = \\tau$: it enters
`forward_dynamics` and `inverse_dynamics`, while M, C, G and the bias h keep their
definitions (friction-free), as MuJoCo keeps damping out of `qfrc_bias`. A
`LagrangianSystem` is frictionless.

Derivatives of the forward dynamics (a rollout's gradient, a parameter fit) come from those
of the inverse dynamics: $\\mathrm{ID}(q, \\dot q, \\ddot q) = \\tau$ at the solution, so
$d\\ddot q = M^{-1} (d\\tau - d\\mathrm{ID})$ at fixed $\\ddot q$ (a custom JVP rule, exact,
transposed for reverse mode) rather than autodiff through M, h and the Cholesky factor.

Every function works for a `Chain` and a `LagrangianSystem`, takes one state (batch with
`jax.vmap`) and is differentiable in the state and in the system's parameters. The public
functions are jitted (compiled once per system structure and dtype), so plain calls from a
notebook are fast too; shape checks run at trace time and raise before anything is compiled.
"""

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from lagrax.dynamics import _checks, chain

__all__ = [
    "LagrangianSystem",
    "kinetic_energy",
    "potential_energy",
    "mass_matrix",
    "coriolis_matrix",
    "gravity",
    "bias",
    "forward_dynamics",
    "inverse_dynamics",
    "joint_friction",
    "cholesky_solve",
]


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["params"], meta_fields=["lagrangian", "n_dof"]
)
@dataclasses.dataclass(frozen=True)
class LagrangianSystem:
    """A mechanical system given by its Lagrangian alone (conservative: no joint friction).

    `lagrangian(q, qd)` (or `lagrangian(q, qd, params)` when `params` is given) returns the
    scalar $L = K - P$. The kinetic energy is taken to vanish at rest, so
    $P(q) = -L(q, 0)$ and $K = L(q, \\dot q) - L(q, 0)$.

    Attributes:
        lagrangian: the function L (static: compared by identity, so keep one function object
            rather than a fresh lambda per call to avoid recompiles).
        n_dof: number of degrees of freedom n (static).
        params: optional pytree of traced parameters passed as L's third argument, so that
            `jax.grad` reaches them (a learned Lagrangian's weights, physical constants).

    Example:
        >>> def L(q, qd):  # a pendulum of mass 2 kg and length 0.5 m
        ...     return 0.5 * 2.0 * 0.5**2 * qd[0] ** 2 + 2.0 * 9.81 * 0.5 * jnp.cos(q[0])
        >>> pendulum = LagrangianSystem(L, 1)
        >>> print(mass_matrix(pendulum, jnp.zeros(1)))  # m l^2
        [[0.5]]
    """

    lagrangian: Callable[..., jax.Array]
    n_dof: int
    params: Any = None

    def __call__(self, q, qd):
        if self.params is None:
            return self.lagrangian(q, qd)
        return self.lagrangian(q, qd, self.params)


def _check_system(system):
    if isinstance(system, chain.Chain):
        return
    if isinstance(system, LagrangianSystem):
        if not callable(system.lagrangian):
            raise ValueError(
                f"LagrangianSystem.lagrangian must be callable, got {system.lagrangian!r}"
            )
        if not isinstance(system.n_dof, int) or system.n_dof < 1:
            raise ValueError(f"LagrangianSystem.n_dof must be a positive int, got {system.n_dof!r}")
        return
    raise ValueError(
        f"expected a lagrax.dynamics.Chain or LagrangianSystem, got {type(system).__name__}"
    )


_public = _checks.entry_point(_check_system)


def _state(system, q, qd=None):
    q = _checks.vector(system, q, "q")
    return q if qd is None else (q, _checks.vector(system, qd, "qd"))


def _lagrangian_function(system):
    """The system's $L(q, \\dot q)$ for one state: a chain's joint-frame sweep
    (`lagrax.dynamics.chain.sweep`, its constants formed once per call of this function, outside
    the derivatives that trace L) or the user's function, checked to return a scalar.

    The derivative calls below need only L: M is the forward-mode Jacobian of
    $\\partial L / \\partial \\dot q$ in $\\dot q$ (exact, K being quadratic in $\\dot q$; no
    tangent passes through the q-dependent parts), and h and the inverse dynamics come from
    one JVP of $\\nabla L$, whose primal output is the $\\partial L / \\partial q$ they also need.
    """
    if isinstance(system, chain.Chain):
        return chain.sweep(system)

    def user_lagrangian(q, qd):
        L = system(q, qd)
        if jnp.shape(L) != ():
            raise ValueError(f"the Lagrangian must return a scalar, got shape {jnp.shape(L)}")
        return L

    return user_lagrangian


def _lagrangian(system, q, qd):
    return _lagrangian_function(system)(q, qd)


def _split(x):
    """The (n,) array x as a tuple of its n scalars, by one `lax.split` (not n slices): in
    reverse mode the split transposes to one concatenation of the cotangents, where n
    slices transpose to n zero-padded (n,) arrays and their sum. In the compiled backward
    cycle of a batched rollout's gain gradient that is fewer loops over the batch (CPU, B =
    1024, with the rollout's carry split alike: two-link 42 -> 37 with `checkpoint=1`, 29 ->
    24 without; arm6 287 -> 267); the forward cycles and the results are unchanged (two
    processes, session 21). Its effect on run times is not measured: session 20's A/B timed
    one program against itself (benchmarks/RESULTS-rollout.md)."""
    return tuple(jnp.squeeze(part, 0) for part in jax.lax.split(x, [1] * x.shape[0]))


def _positions(system, q):
    """q (n,) in the form the system's L is differentiated in: for a chain of up to
    `_POSITION_COMPONENTS_MAX_DOF` joints whose sweep runs in scalar components
    (`chain._scalar_sweep`), a tuple of n scalars, else the array itself.

    With scalar inputs the gradients come out as scalars too, where an array's gradient is
    scattered into an (n,) array that the next step slices again: a batched two-link cycle
    then fuses into fewer, smaller loops (benchmarks/RESULTS-rollout.md).
    """
    if (
        isinstance(system, chain.Chain)
        and system.n_dof <= _POSITION_COMPONENTS_MAX_DOF
        and chain._scalar_sweep(system)
    ):
        return _split(q)
    return q


def _velocities(system, v):
    """Velocities (or accelerations) (n,) in the form L is differentiated in: for a chain of
    up to `_VELOCITY_COMPONENTS_MAX_DOF` joints a tuple of n scalars, else the array.

    Then M's column j is one JVP in $\\dot q_j$ alone (`_mass_matrix_at`), in which every other
    velocity's tangent is a symbolic zero, so the tangent enters the sweep only at joint j:
    M costs about half the flops of a batched Jacobian (arm6's forward dynamics: 8.7k flops
    per state instead of 15.8k). A velocity in the form of a chain that keeps q an array is
    also a tangent of q: `_array` gives it that form.
    """
    if isinstance(system, chain.Chain) and system.n_dof <= _VELOCITY_COMPONENTS_MAX_DOF:
        return _split(v)
    return v


# Measured on the 2-core CPU (benchmarks/RESULTS-dynamics.md, RESULTS-rollout.md). Positions
# in components: beyond 3 joints XLA's compile time of parameter gradients explodes (a
# 5-joint scalar-sweep chain's forward dynamics: 350 s), and 3 joints already take 31 s
# instead of 23 s. Velocities in components: forward dynamics 1.15-1.7x faster for 4-12
# joints, for a compile time that grows with n^2 instead of n (8 joints: 9.0 s instead of
# 5.0 s; 12 joints: 20 s instead of 8.5 s).
_POSITION_COMPONENTS_MAX_DOF = 3
_VELOCITY_COMPONENTS_MAX_DOF = 8


def _array(x):
    """An (n,) or (n, n) array from the component form (a tuple of scalars, or of rows)."""
    if not isinstance(x, tuple):
        return x
    return jnp.stack([_array(c) for c in x])


def _minus(a, b):
    """a - b for two (n,) vectors, each an array or in the component form (then a tuple)."""
    if isinstance(a, tuple) or isinstance(b, tuple):
        return tuple(a[i] - b[i] for i in range(len(b)))
    return a - b


def _zeros(x):
    return jax.tree_util.tree_map(jnp.zeros_like, x)


@_public
def kinetic_energy(system, q, qd) -> jax.Array:
    """Kinetic energy $K(q, \\dot q) = \\tfrac12 \\dot q^T M(q) \\dot q$, a scalar (J)."""
    q, qd = _state(system, q, qd)
    return _lagrangian(system, q, qd) + _potential(system, q)


def _potential(system, q):
    return -_lagrangian(system, q, _zeros(q))  # P = -L(q, 0): K vanishes at rest


@_public
def potential_energy(system, q) -> jax.Array:
    """Potential energy $P(q)$, a scalar (J); for a chain $-\\sum_i m_i g \\cdot p_{c,i}$."""
    return _potential(system, _state(system, q))


def _mass_matrix_at(system, q, qd):
    # Forward mode over the (reverse-mode) qd-gradient: n JVPs of one reverse sweep, in qd
    # only. Forward over forward (jacfwd of jacfwd) gives the value 1.1-1.5x faster on CPU,
    # but a reverse-mode gradient through it (a rollout's, with respect to gains or masses)
    # cost 3x more on arm6, and on the GPU it was slower throughout
    # (benchmarks/RESULTS-dynamics.md), so this one is kept.
    grad = jax.grad(_lagrangian_function(system), argnums=1)
    if not isinstance(qd, tuple):
        return jax.jacfwd(grad, argnums=1)(q, qd)

    # Velocities in components (`_velocities`): column j is one JVP in qd_j alone (every
    # other velocity's tangent a symbolic zero); M as a tuple of rows.
    def column(j):
        def in_qd_j(x):
            return grad(q, qd[:j] + (x,) + qd[j + 1 :])

        return jax.jvp(in_qd_j, (qd[j],), (jnp.ones_like(qd[j]),))[1]

    columns = [column(j) for j in range(len(qd))]
    return tuple(tuple(c[i] for c in columns) for i in range(len(qd)))


def _d_dt_momentum(system, q, qd, qdd=None):
    """$\\frac{d}{dt} \\partial_{\\dot q} L$ along $(\\dot q, \\ddot q)$, and $\\partial_q L$:
    one JVP of $\\nabla L = (\\partial_q L, \\partial_{\\dot q} L)$ in the direction
    $(\\dot q, \\ddot q)$, whose tangent's second half is
    $(\\partial_q \\partial_{\\dot q} L)\\, \\dot q + (\\partial^2_{\\dot q} L)\\, \\ddot q$.

    `qdd=None` is $\\ddot q = 0$ as a symbolic zero (the bias): the JVP is then in q alone and
    pushes no tangent through the velocities. (With an array of zeros XLA folds most of that
    work away, but not all: 36 flops of arm6's 5.1k per state.) q is in the form of
    `_positions`, qd and qdd in that of `_velocities`; d_dt comes in the velocities' form,
    dL_dq in the positions'."""
    grad = jax.grad(_lagrangian_function(system), argnums=(0, 1))
    dq = qd if isinstance(q, tuple) else _array(qd)  # qd as a tangent of q
    if qdd is None:
        (dL_dq, _), (_, d_dt) = jax.jvp(lambda q: grad(q, qd), (q,), (dq,))
    else:
        (dL_dq, _), (_, d_dt) = jax.jvp(grad, (q, qd), (dq, qdd))
    return d_dt, dL_dq


@_public
def mass_matrix(system, q) -> jax.Array:
    """Mass matrix $M(q) = \\partial^2 L / \\partial \\dot q^2$, shape (n, n), symmetric positive
    definite (kg m^2 for revolute joints).

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> print(mass_matrix(planar_two_link(), jnp.array([0.0, jnp.pi / 2])).round(4))
        [[3. 1.]
         [1. 1.]]
    """
    q = _state(system, q)
    x, v = _positions(system, q), _velocities(system, jnp.zeros_like(q))
    return _array(_mass_matrix_at(system, x, v))


@_public
def gravity(system, q) -> jax.Array:
    """Gravity vector $G(q) = \\partial P / \\partial q$, shape (n,) (N m or N).

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> arm = planar_two_link(m1=1.0, m2=2.0)
        >>> print(gravity(arm, jnp.zeros(2)).round(4))  # [(m1 + m2) g l1 + m2 g l2, m2 g l2]
        [49.05 19.62]
    """
    x = _positions(system, _state(system, q))
    return _array(jax.grad(functools.partial(_potential, system))(x))


def _bias(system, q, qd):
    d_dt, dL_dq = _d_dt_momentum(system, q, qd)
    return _minus(d_dt, dL_dq)


@_public
def bias(system, q, qd) -> jax.Array:
    """Bias force $h(q, \\dot q) = C(q, \\dot q) \\dot q + G(q)$, shape (n,), without forming C:
    $h = (\\partial_q \\partial_{\\dot q} L)\\, \\dot q - \\partial_q L$ is one JVP.

    Joint friction is not part of h (it is `joint_friction`, added by `forward_dynamics` and
    `inverse_dynamics`), just as MuJoCo's `qfrc_bias` leaves damping to `qfrc_passive`.

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> arm = planar_two_link(g=0.0)  # h = C qd = m2 l1 l2 s2 [-(2 qd1 qd2 + qd2^2), qd1^2]
        >>> print(bias(arm, jnp.array([0.0, jnp.pi / 2]), jnp.array([1.0, 0.0])).round(4) + 0.0)
        [0. 1.]
    """
    q, qd = _state(system, q, qd)
    return _array(_bias(system, _positions(system, q), _velocities(system, qd)))


@_public
def coriolis_matrix(system, q, qd) -> jax.Array:
    """Coriolis matrix by the Christoffel symbols of M, shape (n, n).

    $C_{ij} = \\sum_k \\tfrac12 (\\partial_k M_{ij} + \\partial_j M_{ik} - \\partial_i M_{jk})\\,
    \\dot q_k$; with this choice $\\dot M - 2C$ is skew-symmetric and $C \\dot q = h - G$.

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> q, qd = jnp.array([0.0, jnp.pi / 2]), jnp.array([1.0, 1.0])
        >>> C = coriolis_matrix(planar_two_link(), q, qd)
        >>> print(C.round(4) + 0.0)  # m2 l1 l2 s2 [[-qd2, -(qd1 + qd2)], [qd1, 0]]
        [[-1. -2.]
         [ 1.  0.]]
    """
    q, qd = _state(system, q, qd)
    dM = jax.jacfwd(lambda q: _mass_matrix_at(system, q, jnp.zeros_like(q)))(
        q
    )  # [i, j, k] = d_k M_ij
    return 0.5 * (
        jnp.einsum("ijk,k->ij", dM, qd)
        + jnp.einsum("ikj,k->ij", dM, qd)
        - jnp.einsum("jki,k->ij", dM, qd)
    )


def cholesky_solve(M, b):
    """Solve $M x = b$ for symmetric positive definite M (n, n) by a Cholesky factor.

    For the small n of manipulators the factorisation is unrolled in Python (static n), which
    XLA fuses into straight-line code; under `vmap` that is far faster than a batched LAPACK
    call. Larger systems use `jax.scipy.linalg.cho_solve`. M and b may also be given by their
    entries (a tuple of rows of scalars, a tuple of scalars); x is an (n,) array.
    """
    return _substitute(_cholesky_factor(M), b)


def _cholesky_factor(M):
    """M's lower Cholesky factor: for n <= 12 its entries as a tuple of rows (row i holds
    L[i][0..i]), unrolled; beyond, the (n, n) array of `jax.scipy.linalg.cho_factor`."""
    n = len(M)
    if n > 12:
        return jax.scipy.linalg.cho_factor(_array(M), lower=True)[0]
    Lf = [[None] * n for _ in range(n)]
    for j in range(n):
        d = M[j][j] - sum(Lf[j][k] ** 2 for k in range(j))
        Lf[j][j] = jnp.sqrt(d)
        for i in range(j + 1, n):
            Lf[i][j] = (M[i][j] - sum(Lf[i][k] * Lf[j][k] for k in range(j))) / Lf[j][j]
    return tuple(tuple(Lf[i][: i + 1]) for i in range(n))


def _substitute(Lf, b):
    """x with $L L^T x = b$ for a factor from `_cholesky_factor`; b an (n,) array or tuple."""
    if not isinstance(Lf, tuple):
        return jax.scipy.linalg.cho_solve((Lf, True), _array(b))
    n = len(Lf)
    y = [None] * n
    for i in range(n):  # L y = b
        y[i] = (b[i] - sum(Lf[i][k] * y[k] for k in range(i))) / Lf[i][i]
    x = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        x[i] = (y[i] - sum(Lf[k][i] * x[k] for k in range(i + 1, n))) / Lf[i][i]
    return jnp.stack(x)


def _friction(system, qd):
    """$\\tau_f(\\dot q)$ of a chain, or None for a (frictionless) `LagrangianSystem`.

    For a chain it is always computed, also when the coefficients are 0: they are traced
    leaves, so their values are not known at trace time (a few multiply-adds on n numbers).
    """
    if isinstance(system, chain.Chain):
        return chain.friction_law(system.viscous, system.coulomb, qd, system.coulomb_smoothing)
    return None


@_public
def joint_friction(system, qd) -> jax.Array:
    """Joint friction $\\tau_f = f_v \\odot \\dot q + f_c \\odot \\mathrm{sgn}(\\dot q)$, shape (n,)
    (N m or N): the generalised force the joints lose, which the drives must also supply.

    A `Chain`'s `viscous` and `coulomb` coefficients and its `coulomb_smoothing` (the sign's
    treatment at $\\dot q = 0$ and its derivative: `lagrax.dynamics.chain.friction_law`); zero
    for a `LagrangianSystem`.

    Example:
        >>> from lagrax.dynamics import planar_two_link, with_friction
        >>> arm = with_friction(planar_two_link(), viscous=0.5, coulomb=jnp.array([2.0, 1.0]))
        >>> print(joint_friction(arm, jnp.array([1.0, -2.0])))  # 0.5 qd + fc sgn(qd)
        [ 2.5 -2. ]
    """
    qd = _checks.vector(system, qd, "qd")
    f = _friction(system, qd)
    return jnp.zeros_like(qd) if f is None else f


@_public
def forward_dynamics(system, q, qd, tau) -> jax.Array:
    """Forward dynamics $\\ddot q = M^{-1} (\\tau - h - \\tau_f)$ by a Cholesky solve, shape (n,).

    $h = C \\dot q + G$ is the `bias`; $\\tau_f$ the chain's `joint_friction` (none for a
    `LagrangianSystem`). Its derivatives, in every input and the system's parameters, come
    from one JVP of the inverse dynamics and the same factor of M (`_forward_dynamics_jvp`).
    M must be positive definite, as it is for every physical chain; a `LagrangianSystem`
    whose kinetic energy is not positive definite in $\\dot q$ gets NaN here (and a rollout
    of it is flagged as diverged at its first step).

    Args:
        system: a `Chain` or `LagrangianSystem`.
        q, qd, tau: (n,) positions, velocities and generalised forces.

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> arm, q, qd = planar_two_link(), jnp.zeros(2), jnp.zeros(2)
        >>> print(forward_dynamics(arm, q, qd, jnp.array([29.43, 9.81])).round(4) + 0.0)  # tau = G
        [0. 0.]
    """
    q, qd = _state(system, q, qd)
    return _forward_dynamics(system, q, qd, _checks.vector(system, tau, "tau"))


@jax.jit  # plain: only ever called inside another jit, where JAX refuses compiler options
def _forward(system, q, qd, tau):
    """$\\ddot q$ and M's Cholesky factor (which the derivative rule below reuses).

    Jitted, so that the rule's call (once per transformation: vmap, linearize) reuses the
    primal's trace instead of tracing the Lagrangian's derivatives anew."""
    x, v = _positions(system, q), _velocities(system, qd)
    rhs = _minus(tau, _bias(system, x, v))
    f = _friction(system, qd)
    factor = _cholesky_factor(_mass_matrix_at(system, x, v))
    return _substitute(factor, rhs if f is None else _minus(rhs, f)), factor


def _forward_in_mesh_context(system, q, qd, tau):
    """`_forward` with the abstract mesh set explicitly to the current one (a no-op on the
    values). JAX keys its trace cache on that context: unset where the primal is traced,
    but set (to the same, empty, mesh) where linearize replays a loop body and calls the
    rule. Without this the rule traced `_forward` again: arm6's reverse gradient traced in
    7.1 s instead of 4.5."""
    with jax.sharding.use_abstract_mesh(jax.sharding.get_abstract_mesh()):
        return _forward(system, q, qd, tau)


# The name of the forward dynamics' (qdd, factor of M) for `jax.checkpoint` policies.
_SAVED = "lagrax_forward_dynamics"


@jax.custom_jvp
def _forward_dynamics(system, q, qd, tau):
    return _forward_in_mesh_context(system, q, qd, tau)[0]


@functools.partial(_forward_dynamics.defjvp, symbolic_zeros=True)
def _forward_dynamics_jvp(primals, tangents):
    """The derivative of the forward dynamics from that of the inverse dynamics.

    $\\ddot q(s, q, \\dot q, \\tau)$ solves $\\mathrm{ID}(s, q, \\dot q, \\ddot q) = \\tau$
    (s the system's parameters), so by the implicit function theorem
    $d\\ddot q = M^{-1} (d\\tau - \\partial_{s, q, \\dot q} \\mathrm{ID} \\cdot (ds, dq, d\\dot q))$
    at fixed $\\ddot q$ ($\\partial \\mathrm{ID} / \\partial \\ddot q = M$), with the primal's
    factor of M. That is one JVP of the inverse dynamics (itself one JVP of the gradient of
    L) instead of a JVP through M's n columns, the bias and the factorisation: the same
    derivative (exact: the chain rule in another order) at a fraction of the work, in forward
    mode and, transposed, in reverse mode. Only the inputs whose tangents are not symbolic
    zeros are differentiated (`symbolic_zeros=True`), so a gradient with respect to a
    controller's gains pushes no tangent through the system's parameters.

    The primal's qdd and factor are named `_SAVED` (`jax.ad_checkpoint.checkpoint_name`),
    so that a `jax.checkpoint` with `save_only_these_names(_SAVED)` stores them rather
    than recomputing M, h and the factor in the backward pass (`rollout`'s `checkpoint`).
    """
    system, q, qd, tau = primals
    qdd, factor = checkpoint_name(_forward_in_mesh_context(system, q, qd, tau), _SAVED)
    leaves, tree = jax.tree_util.tree_flatten((system, q, qd))
    dots = jax.tree_util.tree_leaves(tangents[:3], is_leaf=_is_zero)
    live = [i for i, d in enumerate(dots) if not _is_zero(d)]

    def inverse(*values):
        args = list(leaves)
        for i, value in zip(live, values, strict=True):
            args[i] = value
        return _inverse(*jax.tree_util.tree_unflatten(tree, args), qdd)

    rhs = jnp.zeros_like(qdd) if _is_zero(tangents[3]) else tangents[3]
    if live:
        _, d_id = jax.jvp(inverse, [leaves[i] for i in live], [dots[i] for i in live])
        rhs = rhs - d_id
    return qdd, _substitute(factor, rhs)


def _is_zero(tangent):
    return isinstance(tangent, jax.custom_derivatives.SymbolicZero)


@_public
def inverse_dynamics(system, q, qd, qdd) -> jax.Array:
    """Inverse dynamics $\\tau = M \\ddot q + h + \\tau_f$, shape (n,), as one JVP:
    $M \\ddot q + h = \\frac{d}{dt} \\partial_{\\dot q} L - \\partial_q L$ along
    $(\\dot q, \\ddot q)$, plus the chain's `joint_friction` $\\tau_f(\\dot q)$ (none for a
    `LagrangianSystem`).

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> arm, q, qd = planar_two_link(), jnp.zeros(2), jnp.zeros(2)
        >>> print(inverse_dynamics(arm, q, qd, jnp.array([1.0, 0.0])).round(4))  # M[:, 0] + G
        [34.43 11.81]
    """
    q, qd = _state(system, q, qd)
    return _inverse(system, q, qd, _checks.vector(system, qdd, "qdd"))


def _inverse(system, q, qd, qdd):
    x, v, a = _positions(system, q), _velocities(system, qd), _velocities(system, qdd)
    d_dt, dL_dq = _d_dt_momentum(system, x, v, a)
    tau = _array(_minus(d_dt, dL_dq))
    f = _friction(system, qd)
    return tau if f is None else tau + f
