"""Closed-loop rollouts: `lax.scan` over control cycles, single or batched and sharded.

One cycle k (time $t_k = k\\,dt$) of `rollout`:

1. the reference gives $(q_{ref}, \\dot q_{ref}, \\ddot q_{ref})(t_k)$;
2. the controller gives $\\tau_k$ from the state $(q_k, \\dot q_k)$ and its own running state;
3. the integrator advances $(q_k, \\dot q_k) \\to (q_{k+1}, \\dot q_{k+1})$ under the held
   $\\tau_k$ (`substeps` physics steps of $dt / s$).

Divergence: a state that is not finite or leaves $|q_i|, |\\dot q_i| \\le$ `bound` is not
accepted. From then on the rollout is frozen at its last accepted state, records zero torque,
and sets `diverged` (and `diverged_step`). The loop keeps running (a batch runs in lockstep),
but from rest at q = 0, where any physical chain's dynamics are finite, so neither values nor
gradients of a frozen rollout carry NaN into a batch's statistics (the "double where"). Only
the step on which divergence is detected can see non-finite intermediate values; detecting by
`bound` (long before overflow) keeps even those finite in practice. (A `LagrangianSystem`
whose mass matrix is singular at q = 0 is the one case where this safe state is not safe.)

Differentiation: everything is differentiable with respect to the system's parameters, the
controller's leaves (gains, limits, filter constants, the feedforward model), the reference's
leaves and the initial state. Reverse mode through `lax.scan` stores every step's residuals:
`checkpoint=c` splits the horizon into chunks of c steps rematerialised in the backward pass
(`jax.checkpoint`), so memory falls from O(T) step residuals to O(T/c) carries plus O(c)
residuals; $c \\approx \\sqrt{T}$ is the usual choice (see benchmarks/RESULTS-rollout.md for the
measured memory of a 10,000-step gradient). The chunks keep each cycle's forward dynamics
(qdd and M's factor) and recompute the rest. `checkpoint=1` stores only the carry and those
and recomputes each cycle in the backward loop: it can also be the faster gradient, where
storing a cycle's many small residuals costs more than recomputing it (on the CPU, B = 256,
session 21: the two-link arm 3.4x the rollout instead of 5.6x, the 6-joint arm 2.2x instead of
2.8x; on an H100 both arms, before the forward dynamics were kept: 5.9x instead of 11.3x and
7.0x instead of 10.3x).
Forward mode (`jax.jvp`, `jax.jacfwd`) needs no checkpointing and is cheaper for a handful of
gains (on an H100: 1.5x for the two-link arm's 6 gains, 3.4x for the 6-joint arm's 18).

Costs are separate pure functions of a `Trajectory`; compose them, e.g.
`jax.grad(lambda g: cost(rollout(arm, pid.replace(**g), ref, q0, steps=2000)))(pid.gains)`.
`rollout` and `batch_rollout` compile with `lagrax.dynamics.COMPILER_OPTIONS` (XLA's CPU fast
math, NaN and infinity honoured; copy insertion that spares the carry's copies) when called
directly; under a caller's `jax.jit`, that jit's options apply, so jit such compositions with
`jax.jit(f, compiler_options=COMPILER_OPTIONS)` (on the CPU arm6 in scalars runs 2x faster).
"""

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lagrax.control import integrators
from lagrax.control.reference import as_reference
from lagrax.dynamics._checks import check_finite
from lagrax.dynamics._compile import jit
from lagrax.dynamics.chain import Chain, fold
from lagrax.dynamics.lagrangian import _SAVED, _split

__all__ = ["Trajectory", "rollout", "batch_rollout", "broadcast_batch", "BATCHABLE"]

BATCHABLE = ("system", "controller", "reference", "q0", "qd0", "key")


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["t", "q", "qd", "tau", "q_ref", "qd_ref", "diverged", "diverged_step"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A closed-loop trajectory of T control cycles (batched: every field gains a leading B).

    Attributes:
        t: (T + 1,) times $k\\, dt$, s.
        q, qd: (T + 1, n) positions and velocities, including the initial state; frozen at the
            last accepted state after a divergence.
        tau: (T, n) torque applied over each cycle (zero after a divergence).
        q_ref, qd_ref: (T + 1, n) the reference at each time.
        diverged: () bool, True if the state left finite values or the bound.
        diverged_step: () int32, the index k of the first rejected state $q_k$ (so
            `q[:diverged_step]` is the valid part), or -1 if the rollout never diverged.
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    tau: jax.Array
    q_ref: jax.Array
    qd_ref: jax.Array
    diverged: jax.Array
    diverged_step: jax.Array

    @property
    def error(self) -> jax.Array:
        """Tracking error $e = q_{ref} - q$, (T + 1, n)."""
        return self.q_ref - self.q

    @property
    def valid(self) -> jax.Array:
        """(T + 1,) mask of accepted samples (all True unless the rollout diverged)."""
        k = jnp.arange(self.t.shape[-1])
        ds = jnp.expand_dims(self.diverged_step, -1)
        return (ds < 0) | (k < ds)


class RolloutInterrupted(KeyboardInterrupt):
    """Ctrl-C during a chunked `batch_rollout`: a `KeyboardInterrupt` that carries the
    trajectory of the cycles that had finished (`trajectory`, a `Trajectory` of `steps_done`
    cycles), so a long run keeps what it has computed.

    Example:
        >>> try:  # doctest: +SKIP
        ...     traj = batch_rollout(arm, pid, ref, q0s, steps=10**6, chunk=10**4)
        ... except RolloutInterrupted as stop:
        ...     traj = stop.trajectory  # stop.steps_done cycles
    """

    def __init__(self, trajectory: Trajectory, steps_done: int):
        super().__init__(f"interrupted after {steps_done} cycles")
        self.trajectory = trajectory
        self.steps_done = steps_done


class _Carry(NamedTuple):
    q: jax.Array  # the state the next cycle starts from (rest at 0 once diverged)
    qd: jax.Array
    controller_state: Any
    diverged: jax.Array
    diverged_step: jax.Array


@dataclasses.dataclass(frozen=True)
class _Config:
    """The static part of a rollout (hashable: a jit cache key)."""

    dt: float
    steps: int
    integrator: str
    substeps: int
    checkpoint: int | None
    bound: float
    unroll: int


# ------------------------------------------------------------------------------------------
# Checks (plain Python, run once per call before tracing)
# ------------------------------------------------------------------------------------------


def _config(controller, dt, steps, integrator, substeps, checkpoint, bound, unroll) -> _Config:
    ctrl_dt = getattr(controller, "dt", None)
    if dt is None:
        if ctrl_dt is None:
            raise ValueError("rollout needs dt (the control cycle, s): this controller has no dt")
        dt = ctrl_dt
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)) or not dt > 0:
        raise ValueError(f"dt must be a positive Python float (static, s), got {dt!r}")
    dt = float(dt)
    if ctrl_dt is not None and float(ctrl_dt) != dt:
        raise ValueError(
            f"the controller's cycle time dt={ctrl_dt} differs from the rollout's dt={dt}; "
            "use the same cycle time (or leave the rollout's dt out)"
        )
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if integrator not in integrators.INTEGRATORS:
        raise ValueError(f"integrator must be one of {integrators.INTEGRATORS}, got {integrator!r}")
    substeps = integrators._check_substeps(substeps)
    if checkpoint is not None and (
        isinstance(checkpoint, bool)
        or not isinstance(checkpoint, (int, np.integer))
        or checkpoint < 1
    ):
        raise ValueError(
            f"checkpoint must be None or a positive int (steps per chunk), got {checkpoint!r}"
        )
    if isinstance(unroll, bool) or not isinstance(unroll, (int, np.integer)) or unroll < 1:
        raise ValueError(
            f"unroll must be a positive int (cycles per loop iteration), got {unroll!r}"
        )
    if not isinstance(bound, (int, float, np.floating)) or not bound > 0:
        raise ValueError(
            f"bound must be a positive float (largest accepted |q|, |qd|), got {bound!r}"
        )
    if not (callable(controller) and hasattr(controller, "init")):
        raise ValueError(
            "controller must have init(q0, qd0, key=...) and __call__(t, q, qd, ref, state) "
            f"(e.g. lagrax.control.PID), got {type(controller).__name__}"
        )
    return _Config(
        dt=dt,
        steps=int(steps),
        integrator=integrator,
        substeps=substeps,
        checkpoint=None if checkpoint is None else int(checkpoint),
        bound=float(bound),
        unroll=int(unroll),
    )


def _floating_leaves(*trees):
    out = []
    for leaf in jax.tree_util.tree_leaves(trees):
        if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.floating):
            out.append(leaf)
    return out


def _initial_state(system, controller, reference, q0, qd0):
    """(q0, qd0) as (n,) arrays of the common floating dtype of all inputs (never downcast)."""
    q0 = jnp.asarray(q0)
    if q0.ndim != 1:
        raise ValueError(
            f"q0 must have shape (n,), got {q0.shape}; batch with batch_rollout or jax.vmap"
        )
    qd0 = (
        jnp.zeros(q0.shape, q0.dtype if jnp.issubdtype(q0.dtype, jnp.floating) else float)
        if qd0 is None
        else jnp.asarray(qd0)
    )
    n = getattr(system, "n_dof", None)
    if n is not None and q0.shape != (n,):
        raise ValueError(f"q0 must have shape ({n},) for this {n}-DoF system, got {q0.shape}")
    if qd0.shape != q0.shape:
        raise ValueError(f"qd0 must have the shape of q0 {q0.shape}, got {qd0.shape}")
    leaves = _floating_leaves(system, controller, reference)
    dtype = jnp.result_type(
        *[x for x in (q0, qd0) if jnp.issubdtype(x.dtype, jnp.floating)], *leaves, float
    )
    return q0.astype(dtype), qd0.astype(dtype)


def _check_values(controller, reference, q0, qd0) -> None:
    """The concrete numbers of the inputs, checked before they are traced (where a NaN gain
    or a zero duration would pass unseen), batched or not: the controller's and the
    reference's own `_check_values` (PID gains and limits, point-to-point durations), and a
    finite initial state."""
    for obj in (controller, reference):
        check = getattr(obj, "_check_values", None)
        if check is not None:
            check()
    for name, x in (("q0", q0), ("qd0", qd0)):
        if x is not None:
            check_finite(x, name)


# ------------------------------------------------------------------------------------------
# The scan
# ------------------------------------------------------------------------------------------


def _accepted(x, bound: float):
    """() bool: every component of the (n,) state x is finite and within +-bound.

    Written elementwise, one component at a time, not as reductions over n: a reduction ends
    an XLA fusion, so `jnp.all`/`jnp.max` here split a batched cycle into extra kernels
    (GPU launches; on the CPU, extra loops over the batch). `|x| <= bound` is already False
    for NaN and +-inf when the bound is finite.
    """
    within = jnp.isfinite(x) if np.isinf(bound) else jnp.abs(x) <= bound
    return functools.reduce(jnp.logical_and, [within[i] for i in range(x.shape[0])])


def _init_carry(controller, q0, qd0, key) -> _Carry:
    state = controller.init(q0, qd0, key=key)
    return _Carry(q0, qd0, state, jnp.zeros((), bool), jnp.full((), -1, jnp.int32))


def _joints_apart() -> bool:
    """Whether the loop keeps each joint's state apart (`_per_joint`): on the CPU backend only.

    On one H100 (session 18, `benchmarks/bench_carry.py`, B = 16384, float32, rollouts with
    the plant compiled in) the split carry ran at about half the speed: two-link 0.64G against
    1.20G steps/s, arm6 in scalars 304M against 547M. Decided at trace time from JAX's
    default backend, which is what a jitted rollout runs on unless its inputs are placed
    elsewhere. The two forms agree to round-off (bit for bit in the benchmarks' float32
    rollouts and gradients)."""
    return jax.default_backend() == "cpu"


def _per_joint(carry: _Carry):
    """`(to_joints, from_joints)`: the carry as the loop holds it, and back. Where the joints
    are kept apart (`_joints_apart`), each floating leaf of shape (n,) (q, qd, and the
    controller's per-joint state) is split into its n joints' scalars; elsewhere the carry's
    leaves stay whole.

    A batch of such leaves is a (B, n) array. The Lagrangian's sweep in scalar components
    reads each joint's column of it, and the reverse pass writes each column's cotangent back
    into a padded (B, n) array: XLA's CPU backend fused the two-link arm's backward cycle into
    (B, n) loops over those pads, which ran at under half the speed per operation of the
    forward cycle's (B,) loops. Kept apart, every carried value is a (B,) vector in both
    passes, and the benchmarks' results are equal bit for bit. Measured on the 2-core CPU
    (`benchmarks/bench_carry.py`, both forms compiled in one process and timed in turns,
    float32): the two-link arm's reverse-mode gain gradient 1.26-1.41x faster (B = 256 to
    4096), arm6's in scalars 1.28x, whole-trajectory rollouts 1.3-1.4x (two-link and arm6
    stacked, B = 4096-16384); rollouts returning q only unchanged (0.97-1.03x), and arm6's
    stacked gradient 0.91-0.99x."""
    n = carry.q.shape[0]
    apart = _joints_apart()
    split = [
        apart and jnp.shape(x) == (n,) and jnp.issubdtype(jnp.result_type(x), jnp.floating)
        for x in jax.tree_util.tree_leaves(carry)
    ]
    treedef = jax.tree_util.tree_structure(carry)

    def to_joints(carry: _Carry) -> list:
        leaves = jax.tree_util.tree_leaves(carry)
        pairs = zip(leaves, split, strict=True)
        return [_split(x) if s else x for x, s in pairs]

    def from_joints(parts: list) -> _Carry:
        leaves = [jnp.stack(x) if s else x for x, s in zip(parts, split, strict=True)]
        return jax.tree_util.tree_unflatten(treedef, leaves)

    return to_joints, from_joints


def _advance(system, controller, reference, carry: _Carry, k0, cfg: _Config, steps: int):
    """`steps` cycles from cycle index k0: `(carry, (tau, q, qd))` with the raw per-step
    outputs stacked (q and qd at the start of each step; the state after the last one is the
    carry's; `_trajectory` masks what follows a divergence)."""
    dtype = carry.q.dtype
    dt = cfg.dt

    def step(carry: _Carry, k):
        t = k.astype(dtype) * dt
        ref = reference(t)
        shapes = tuple(jnp.shape(x) for x in (ref.q, ref.qd, ref.qdd))
        if any(shape != carry.q.shape for shape in shapes):  # at trace time
            raise ValueError(
                f"the reference gives q, qd, qdd of shapes {shapes}; the system has "
                f"{carry.q.shape[0]} joints, so each must be {carry.q.shape}"
            )
        tau, cs = controller(t, carry.q, carry.qd, ref, carry.controller_state)
        tau = jnp.asarray(tau)
        if tau.shape != carry.q.shape:
            raise ValueError(
                f"the controller returned tau of shape {tau.shape}, expected {carry.q.shape}"
            )
        tau = tau.astype(dtype)
        qn, qdn = integrators.integrate(
            system, carry.q, carry.qd, tau, dt, integrator=cfg.integrator, substeps=cfg.substeps
        )
        ok = _accepted(qn, cfg.bound) & _accepted(qdn, cfg.bound)
        bad = carry.diverged | ~ok
        # Double where, in the carry: once diverged, the next cycles start from rest at
        # q = 0 (finite dynamics for any physical chain), so the discarded computations stay
        # finite and their zero cotangents cannot turn into NaN; the recorded trajectory is
        # masked after the loop (`_trajectory`). Measured on a batched rollout, the
        # alternatives cost more: selecting the inputs inside the cycle +35%, restarting from
        # q0 instead of 0 +25-37%, carrying the last accepted state +14%. The controller's
        # state runs on from the safe state too: it is never returned.
        zero = jnp.zeros_like(qn)
        q_next = jnp.where(bad, zero, qn)
        qd_next = jnp.where(bad, zero, qdn)
        ds = jnp.where(~carry.diverged & ~ok, (k + 1).astype(jnp.int32), carry.diverged_step)
        return _Carry(q_next, qd_next, cs, bad, ds), (tau, carry.q, carry.qd)

    to_joints, from_joints = _per_joint(carry)

    def cycle(parts, k):
        carry, ys = step(from_joints(parts), k)
        return to_joints(carry), ys

    ks = k0 + jnp.arange(steps, dtype=jnp.int32)
    c = cfg.checkpoint
    if c is None or c >= steps:
        parts, ys = jax.lax.scan(cycle, to_joints(carry), ks, unroll=cfg.unroll)
        return from_joints(parts), ys

    # Chunks of c steps, each rematerialised in the backward pass: the outer scan stores one
    # carry per chunk, the inner scan's residuals live only while its chunk is differentiated.
    # Of those residuals the forward dynamics' qdd and factor of M are kept
    # (`lagrangian._SAVED`), which the backward pass would otherwise recompute (M, h and the
    # factorisation) only for the derivative rule to reuse them: n + n(n + 1)/2 numbers per
    # cycle and rollout. Measured on the CPU (B = 256, 1,000 cycles, float32, paired medians,
    # session 21): arm6's `checkpoint=1` gradient 1.42x faster (2.19x its rollout instead of
    # 2.99x) and compiled in 14.0 s instead of 18.5; the two-link arm's 0.92-0.97x in three
    # runs (B = 256 and 1024, both orders of compilation): its scalar-form dynamics fuse into
    # a few loops, which cost less to recompute than the stores.
    policy = jax.checkpoint_policies.save_only_these_names(_SAVED)

    @functools.partial(jax.checkpoint, prevent_cse=False, policy=policy)
    def chunk(parts, ks_chunk):
        return jax.lax.scan(cycle, parts, ks_chunk, unroll=cfg.unroll)

    n_chunks, rem = divmod(steps, c)
    parts, ys = jax.lax.scan(chunk, to_joints(carry), ks[: n_chunks * c].reshape(n_chunks, c))
    ys = jax.tree_util.tree_map(lambda y: y.reshape((n_chunks * c,) + y.shape[2:]), ys)
    if rem:
        parts, ys_rem = chunk(parts, ks[n_chunks * c :])
        ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), ys, ys_rem)
    return from_joints(parts), ys


def _trajectory(reference, carry: _Carry, ys, cfg: _Config) -> Trajectory:
    tau, q, qd = ys
    # The states at the start of each cycle, then the last one. (Not q0 from outside the
    # loop: reusing the loop's initial value after it measured +35% on a batched rollout.)
    q = jnp.concatenate([q, carry.q[None]])
    qd = jnp.concatenate([qd, carry.qd[None]])
    # After a divergence at state k* (= diverged_step): hold q[k* - 1], record zero torque.
    ds = carry.diverged_step
    k = jnp.arange(cfg.steps + 1)
    valid = (ds < 0) | (k < ds)
    last = jnp.where(ds < 0, cfg.steps, ds - 1)
    q = jnp.where(valid[:, None], q, q[last])
    qd = jnp.where(valid[:, None], qd, qd[last])
    tau = jnp.where(valid[1:, None], tau, jnp.zeros_like(tau))
    # The reference samples, outside the loop (at the same times k dt as inside it): writing
    # them from the loop body cost ~10% of a batched rollout.
    t = k.astype(jnp.int32).astype(carry.q.dtype) * cfg.dt
    ref = jax.vmap(reference)(t)
    return Trajectory(
        t=t,
        q=q,
        qd=qd,
        tau=tau,
        q_ref=ref.q,
        qd_ref=ref.qd,
        diverged=carry.diverged,
        diverged_step=ds,
    )


def _rollout(system, controller, reference, q0, qd0, key, cfg: _Config) -> Trajectory:
    carry = _init_carry(controller, q0, qd0, key)
    carry, ys = _advance(system, controller, reference, carry, 0, cfg, cfg.steps)
    return _trajectory(reference, carry, ys, cfg)


_rollout_jit = jit(_rollout, static_argnames=("cfg",))


def rollout(
    system,
    controller,
    reference,
    q0,
    qd0=None,
    *,
    steps: int,
    dt: float | None = None,
    integrator: str = "euler",
    substeps: int = 1,
    key=None,
    checkpoint: int | None = None,
    bound: float = 1e4,
    unroll: int = 1,
) -> Trajectory:
    """Simulate one closed loop for `steps` control cycles (a jitted `lax.scan`).

    Args:
        system: the plant, a `lagrax.dynamics.Chain` or `LagrangianSystem` (n DoF).
        controller: an object with `init(q0, qd0, key=None) -> state` and
            `__call__(t, q, qd, ref, state) -> (tau, state)`: `PID`, `ComputedTorque`, ...
        reference: a reference (`Step`, `Quintic`, ...; called as `ref(t)`) or an (n,) array
            (a constant setpoint).
        q0, qd0: (n,) initial state (qd0 defaults to rest).
        steps: number of control cycles T (static).
        dt: control cycle, s (static; default the controller's `dt`; must equal it).
        integrator: "euler" (semi-implicit, MJX's Euler) or "rk4" (static).
        substeps: physics steps per control cycle (static).
        key: PRNG key for the controller's sensor noise (`jax.random.key(seed)`).
        checkpoint: None, or chunk length c for `jax.checkpoint` (bounded memory in reverse
            mode for long horizons; static).
        bound: largest accepted $|q_i|$, $|\\dot q_i|$; beyond it the rollout is flagged
            diverged and frozen (static).
        unroll: control cycles per iteration of the compiled loop (`lax.scan`'s unroll;
            static). Larger values trade compile time for fewer loop iterations, which pays
            where each iteration costs a launch (GPU); see benchmarks/RESULTS-rollout.md.

    Returns:
        A `Trajectory` (t, q, qd, tau, q_ref, qd_ref, diverged, diverged_step). Its dtype is the
        common floating dtype of q0, the system, the controller and the reference.

    Raises:
        ValueError: on inconsistent static settings (dt, steps, integrator, ...), shapes that
            do not match the system (q0, qd0, the reference's), a controller option error, or
            concrete numbers that cannot be simulated (a non-finite gain or initial state, a
            non-positive torque limit or duration).

    Example:
        >>> import jax.numpy as jnp
        >>> from lagrax.dynamics import planar_two_link
        >>> from lagrax.control import Step, make_pid
        >>> pid = make_pid([960.0, 192.0], [2560.0, 512.0], [120.0, 24.0], dt=1e-3)
        >>> arm, ref = planar_two_link(), Step(jnp.array([0.5, -0.3]))
        >>> traj = rollout(arm, pid, ref, jnp.zeros(2), steps=2000)
        >>> print(traj.q.shape, traj.tau.shape, bool(traj.diverged))
        (2001, 2) (2000, 2) False
        >>> print(jnp.abs(traj.error[-1]).max() < 1e-3)
        True
    """
    cfg = _config(controller, dt, steps, integrator, substeps, checkpoint, bound, unroll)
    reference = as_reference(reference)
    _check_values(controller, reference, q0, qd0)
    q0, qd0 = _initial_state(system, controller, reference, q0, qd0)
    return _rollout_jit(system, controller, reference, q0, qd0, key, cfg=cfg)


# ------------------------------------------------------------------------------------------
# Batches
# ------------------------------------------------------------------------------------------


def broadcast_batch(tree, size: int):
    """Every array leaf of `tree` with a new leading axis of length `size` (a copy per batch
    element), e.g. to vary one gain of an otherwise shared controller:
    `broadcast_batch(pid, B).replace(kp=kps)` with kps of shape (B, n)."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (size,) + jnp.shape(x)), tree)


def _batch_size(args: dict, names: Sequence[str]) -> int:
    sizes = {}
    for name in names:
        leaves = jax.tree_util.tree_leaves(args[name])
        if not leaves:
            raise ValueError(f"batched argument {name!r} has no arrays to batch over")
        for leaf in leaves:
            shape = jnp.shape(leaf)
            if not shape:
                raise ValueError(
                    f"batched argument {name!r} has a scalar leaf; every leaf needs a leading "
                    "batch axis (build the batch with jax.vmap of a builder, or broadcast_batch "
                    "and replace)"
                )
            sizes.setdefault(name, shape[0])
            if shape[0] != sizes[name]:
                raise ValueError(
                    f"the leaves of batched argument {name!r} disagree on the batch size: "
                    f"{shape[0]} vs {sizes[name]}"
                )
    if len(set(sizes.values())) != 1:
        raise ValueError(f"batched arguments disagree on the batch size: {sizes}")
    return next(iter(sizes.values()))


def _pad(tree, pad: int):
    def pad_leaf(x):
        return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])

    return jax.tree_util.tree_map(pad_leaf, tree)


def _unpad(traj: Trajectory, B: int) -> Trajectory:
    """The first B rollouts (those before the padding of an uneven sharding)."""
    if jax.tree_util.tree_leaves(traj)[0].shape[0] == B:
        return traj
    return jax.tree_util.tree_map(lambda x: x[:B], traj)


def _batch_carry(controller, q0, qd0, key, *, axes, size: int) -> _Carry:
    """The initial carry of each of the `size` rollouts: every leaf has the batch axis."""
    init_axes = (axes[1], axes[3], axes[4], axes[5])  # controller, q0, qd0, key
    if all(ax is None for ax in init_axes):  # only the system or the reference is batched
        return broadcast_batch(_init_carry(controller, q0, qd0, key), size)
    return jax.vmap(_init_carry, in_axes=init_axes)(controller, q0, qd0, key)


def _batch_cycles(system, controller, reference, carry, k0, *, cfg, steps, axes):
    def fn(system, controller, reference, carry):
        return _advance(_value(system), controller, reference, carry, k0, cfg, steps)

    return jax.vmap(fn, in_axes=(axes[0], axes[1], axes[2], 0))(
        system, controller, reference, carry
    )


def _batch_trajectory(reference, carry, ys, *, cfg, axes):
    def fn(reference, carry, ys):
        return _trajectory(reference, carry, ys, cfg)

    return jax.vmap(fn, in_axes=(axes[2], 0, 0))(reference, carry, ys)


@functools.partial(jit, static_argnames=("cfg", "axes", "size"))
def _batch_rollout_jit(system, controller, reference, q0, qd0, key, *, cfg, axes, size):
    # The initial carry is built with the batch axis on every leaf (not by vmap of
    # `_rollout`): a carry leaf that starts shared and becomes batched in the loop (the
    # divergence flag, a PID's integral) makes vmap's scan rule batch the cycle a second
    # time, which doubled the trace time of a 6-joint rollout (benchmarks/RESULTS-rollout.md).
    carry = _batch_carry(controller, q0, qd0, key, axes=axes, size=size)
    carry, ys = _batch_cycles(
        system, controller, reference, carry, 0, cfg=cfg, steps=cfg.steps, axes=axes
    )
    return _batch_trajectory(reference, carry, ys, cfg=cfg, axes=axes)


_batch_init = jit(_batch_carry, static_argnames=("axes", "size"))
_batch_advance = jit(_batch_cycles, static_argnames=("cfg", "steps", "axes"))
_batch_finish = jit(_batch_trajectory, static_argnames=("cfg", "axes"))


class _Constants:
    """The static half of a `_Constant`: the tree's structure, which of its leaves are constant
    (`same`), and their values; hashed and compared by value (dtypes, shapes and bytes)."""

    def __init__(self, treedef, same: tuple[bool, ...], values: tuple[Any, ...]):
        self.treedef, self.same, self.values = treedef, same, values
        arrays = [np.asarray(x) for x in values]
        self._key = (treedef, same, tuple((x.dtype.str, x.shape, x.tobytes()) for x in arrays))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _Constants) and self._key == other._key


@jax.tree_util.register_pytree_node_class
class _Constant:
    """A concrete pytree compiled into a jitted program: a pytree node whose static data is
    the tree's constant leaves (`_Constants`). A jitted function given one traces those values
    as constants, so XLA folds them, and an equal tree reuses the compiled program. `_value`
    gives the tree back.

    `batched=True` takes a batch of trees (a leading axis on every leaf): a leaf equal across
    the batch is compiled in once, without its batch axis, and a leaf that varies stays a
    child (a traced, batched argument), so a batch of plants that differ in their masses alone
    keeps their geometry constant. Otherwise the node has no children. A `Chain` has its
    shared constants folded at trace time as well (`lagrax.dynamics.chain.fold`)."""

    def __init__(self, tree, batched: bool = False):
        host = jax.tree_util.tree_map(np.asarray, tree)  # TracerArrayConversionError if traced
        if isinstance(tree, Chain):
            tree = fold(tree, batched=batched, host=host)
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        arrays = jax.tree_util.tree_leaves(host)
        same = tuple(not batched or bool(np.all(x == x[:1])) for x in arrays)
        values = tuple(
            (jnp.asarray(a[0]) if batched else x)
            for x, a, s in zip(leaves, arrays, same, strict=True)
            if s
        )
        self.constants = _Constants(treedef, same, values)
        self.varying = tuple(x for x, s in zip(leaves, same, strict=True) if not s)

    def tree(self):
        """The whole tree: the constant leaves and the varying ones in their places."""
        constants, varying = iter(self.constants.values), iter(self.varying)
        leaves = [next(constants) if s else next(varying) for s in self.constants.same]
        return jax.tree_util.tree_unflatten(self.constants.treedef, leaves)

    def tree_flatten(self):
        return self.varying, self.constants

    @classmethod
    def tree_unflatten(cls, constants, varying):
        node = object.__new__(cls)
        node.constants, node.varying = constants, tuple(varying)
        return node


def _value(x):
    """The tree a `_Constant` holds; anything else as it is."""
    return x.tree() if isinstance(x, _Constant) else x


def batch_rollout(
    system,
    controller,
    reference,
    q0,
    qd0=None,
    *,
    steps: int,
    batched: Sequence[str] = ("q0",),
    dt: float | None = None,
    integrator: str = "euler",
    substeps: int = 1,
    key=None,
    checkpoint: int | None = None,
    bound: float = 1e4,
    unroll: int = 1,
    devices: Sequence[Any] | None = None,
    chunk: int | None = None,
    progress: Callable[[int], None] | None = None,
    constant_system: bool = False,
) -> Trajectory:
    """`rollout` over a batch: `jax.vmap` over the arguments named in `batched`, sharded over
    devices with `jax.sharding` (a 1-D mesh over the batch axis).

    Any mix of arguments may be batched: each named one carries a leading batch axis of the
    same size B on every array leaf (build a batch of systems with `jax.vmap` of a builder, e.g.
    `jax.vmap(with_payload, (None, 0))(arm, masses)`, or with `broadcast_batch`). The others
    are shared. For patterns this does not cover (batching one leaf only), `jax.vmap(rollout)`
    works directly: rollout is a pure function.

    Sharding: with more than one device (default: all of `jax.devices()`), batched inputs are
    placed with `NamedSharding(Mesh(devices, ("batch",)), P("batch"))` and shared ones
    replicated, so XLA runs each device's slice of the batch locally; a batch that does not
    divide evenly is padded with copies of its last element, which are dropped again.

    Args:
        system, controller, reference, q0, qd0, steps, dt, integrator, substeps, key,
        checkpoint, bound, unroll: as in `rollout` (key may be a batch of keys:
            `batched=("key", ...)`, e.g. `jax.random.split(jax.random.key(0), B)`).
        batched: names among "system", "controller", "reference", "q0", "qd0", "key".
        devices: the devices to shard over (default all); a single device disables sharding.
        chunk: if given, run the horizon in chunks of this many cycles (one compiled chunk,
            reused), each waited for, then `progress(cycles_done)` called: for progress bars
            and interruptible long runs (Ctrl-C raises `RolloutInterrupted`, which holds the
            trajectory of the chunks that finished).
        progress: callback for chunked runs.
        constant_system: compile the system's parameters into the program as constants, so
            that XLA folds the zeros and ones of its frames and inertias (a third fewer
            multiplies for the shipped 6-joint arm). A chain in scalar components has them
            folded before XLA sees them (`lagrax.dynamics.chain.fold`): its sweep emits no
            product with a known 0 or 1, which XLA keeps (the 6-joint arm in scalars: the
            lowered rollout 4,411 operations instead of 7,039). Measured before that
            folding on the CPU (B = 1024, float32):
            the 6-joint arm in scalars (`with_sweep_form(arm, "scalar")`) 1.3x faster and
            compiled in 6 s instead of 12; stacked, as fast as before, compiled in 6 s
            instead of 9.
            On an H200 (B = 16384): the 6-joint arm in scalars 2.4x faster (8.05x MJX),
            stacked 1.2x, the two-link arm 1.5x, each compiled in less time. Results change by
            float rounding only. The system must be concrete (not traced: no derivatives
            with respect to it); each distinct system compiles its own program, and an equal
            one reuses it. A batched system (in `batched`) compiles in the leaves its batch
            shares and keeps the others batched arguments: plants that differ in payload or
            masses keep their geometry constant, and new masses reuse the program (the
            6-joint arm in scalars with a payload per rollout, CPU, B = 1024: 1.56x faster,
            compiled in 8.6 s instead of 10.9).

    Returns:
        A `Trajectory` whose every field has a leading axis B.

    Raises:
        ValueError: for an unknown name in `batched`, batch sizes that disagree, a
            `constant_system` that is traced, or any error `rollout` raises.
        RolloutInterrupted: on Ctrl-C in a chunked run after at least one chunk finished.
    """
    names = tuple(batched)
    unknown = [b for b in names if b not in BATCHABLE]
    if unknown or not names:
        raise ValueError(f"batched must name some of {BATCHABLE}, got {tuple(batched)!r}")
    cfg = _config(controller, dt, steps, integrator, substeps, checkpoint, bound, unroll)
    reference = as_reference(reference)
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"chunk must be None or a positive int (cycles per call), got {chunk!r}")
    if "qd0" in names and qd0 is None:
        raise ValueError("batched names 'qd0' but qd0 is None")
    if "key" in names and key is None:
        raise ValueError("batched names 'key' but key is None")
    q0 = jnp.asarray(q0)
    if qd0 is None:
        qd0 = jnp.zeros(
            q0.shape[-1:], q0.dtype if jnp.issubdtype(q0.dtype, jnp.floating) else float
        )
    args = {
        "system": system,
        "controller": controller,
        "reference": reference,
        "q0": q0,
        "qd0": jnp.asarray(qd0),
        "key": key,
    }
    B = _batch_size(args, names)
    _check_values(controller, reference, q0, qd0)

    # Dtype and shape checks on one element (cheap, unbatched), then cast the batch alike.
    one = {
        k: (jax.tree_util.tree_map(lambda x: x[0], v) if k in names else v) for k, v in args.items()
    }
    q_one, _ = _initial_state(
        one["system"], one["controller"], one["reference"], one["q0"], one["qd0"]
    )
    args["q0"] = args["q0"].astype(q_one.dtype)
    args["qd0"] = args["qd0"].astype(q_one.dtype)
    if constant_system:  # the system's constant leaves become part of the compiled program
        try:
            args["system"] = _Constant(system, batched="system" in names)
        except jax.errors.TracerArrayConversionError:
            raise ValueError(
                "constant_system needs a system with concrete parameters, got traced ones "
                "(under jax.jit, jax.grad or jax.vmap over the system): use "
                "constant_system=False"
            ) from None

    devices = list(jax.devices()) if devices is None else list(devices)
    pad = (-B) % len(devices) if len(devices) > 1 else 0
    if pad:
        args = {k: (_pad(v, pad) if k in names else v) for k, v in args.items()}
    if len(devices) > 1:
        mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
        spec = jax.sharding.PartitionSpec
        shard = jax.sharding.NamedSharding(mesh, spec("batch"))
        replicated = jax.sharding.NamedSharding(mesh, spec())
        args = {k: jax.device_put(v, shard if k in names else replicated) for k, v in args.items()}
    axes = tuple(0 if k in names else None for k in BATCHABLE)
    a = [args[k] for k in BATCHABLE]

    size = B + pad
    if chunk is None or chunk >= cfg.steps:
        traj = _batch_rollout_jit(*a, cfg=cfg, axes=axes, size=size)
        if progress is not None:
            progress(cfg.steps)
        return _unpad(traj, B)
    system_, controller_, reference_, q0_, qd0_, key_ = a

    def finish(carry, pieces, done):
        ys = jax.tree_util.tree_map(lambda *p: jnp.concatenate(p, axis=1), *pieces)
        part = dataclasses.replace(cfg, steps=done)
        return _unpad(_batch_finish(reference_, carry, ys, cfg=part, axes=axes), B)

    # (carry, pieces, cycles done) after the chunks that have finished, replaced at once
    run = (_batch_init(controller_, q0_, qd0_, key_, axes=axes, size=size), (), 0)
    try:
        while run[2] < cfg.steps:
            carry, pieces, done = run
            n = min(chunk, cfg.steps - done)
            carry, ys = _batch_advance(
                system_, controller_, reference_, carry, done, cfg=cfg, steps=n, axes=axes
            )
            # waited for, so that progress counts cycles run (not queued: dispatch is
            # asynchronous) and an interruption knows what has finished
            jax.block_until_ready(carry)
            run = (carry, (*pieces, ys), done + n)
            if progress is not None:
                progress(run[2])
    except KeyboardInterrupt:
        if not run[1]:
            raise
        raise RolloutInterrupted(finish(*run), run[2]) from None
    return finish(*run)
