"""Reference trajectories: each gives $(q_{ref}, \\dot q_{ref}, \\ddot q_{ref})$ at time t.

A reference is a frozen dataclass pytree whose arrays (targets, durations, amplitudes, samples)
are traced leaves, so `jax.grad` reaches them and a batch can vary them under `jax.vmap`.
Calling it, `ref(t)`, returns a `ReferenceValue(q, qd, qdd)` of three (n,) arrays; t is a
scalar in seconds (traced inside a rollout).

- `Step`: a setpoint, optionally switched from `initial` to `target` at `t_step`.
- `Cubic`: cubic point-to-point (Hermite) with given boundary velocities (default rest).
- `Quintic`: quintic point-to-point with given boundary velocities and accelerations.
- `MinimumJerk`: the rest-to-rest quintic $s(\\sigma) = 10\\sigma^3 - 15\\sigma^4 + 6\\sigma^5$,
  which minimises $\\int \\dddot q^2\\, dt$ (Flash and Hogan, 1985).
- `Sinusoid`: $q = q_0 + A \\sin(2\\pi f t + \\varphi)$ per joint.
- `Sampled`: user-supplied samples, linearly interpolated (build with `sampled`, which fills in
  velocities and accelerations by finite differences when they are not given).

Point-to-point references rest at their start before `t0` and at their goal after
`t0 + duration`; their derivatives are zero there.
"""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lagrax.dynamics._checks import concrete

__all__ = [
    "ReferenceValue",
    "Step",
    "Cubic",
    "Quintic",
    "MinimumJerk",
    "Sinusoid",
    "Sampled",
    "sampled",
    "as_reference",
]


class ReferenceValue(NamedTuple):
    """A reference sample: position, velocity and acceleration, each (n,)."""

    q: jax.Array
    qd: jax.Array
    qdd: jax.Array


def _vec(x, name, n=None):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.ndim != 1 or (n is not None and x.shape[0] != n):
        want = "(n,)" if n is None else f"({n},)"
        raise ValueError(f"{name} must be a vector of shape {want}, got shape {x.shape}")
    return x


def _scalar(x, name):
    x = jnp.asarray(x)
    if x.shape != ():
        raise ValueError(f"{name} must be a scalar (seconds), got shape {x.shape}")
    return x


def _rest_or(x, like):
    return (
        jnp.zeros_like(like)
        if x is None
        else jnp.broadcast_to(jnp.asarray(x, like.dtype), like.shape)
    )


def _phase(t, t0, duration):
    """$\\sigma = (t - t_0)/T$ clipped to [0, 1], and whether t lies inside the window."""
    s = (t - t0) / duration
    inside = (s > 0) & (s < 1)
    return jnp.clip(s, 0.0, 1.0), inside


def _polynomial(coeffs, sigma, inside, duration):
    """Evaluate $q = \\sum_k c_k \\sigma^k$ and its first two time derivatives; outside the
    window the derivatives vanish (the reference rests)."""
    q = jnp.zeros_like(coeffs[0])
    dq = jnp.zeros_like(coeffs[0])
    ddq = jnp.zeros_like(coeffs[0])
    for k in reversed(range(len(coeffs))):  # Horner, for all three at once
        ddq = ddq * sigma + 2.0 * dq
        dq = dq * sigma + q
        q = q * sigma + coeffs[k]
    zero = jnp.zeros_like(q)
    qd = jnp.where(inside, dq / duration, zero)
    qdd = jnp.where(inside, ddq / duration**2, zero)
    return ReferenceValue(q, qd, qdd)


def _check_positive(duration, name: str = "duration") -> None:
    """A concrete duration (any shape: also a batch of them) must be > 0; a traced one passes.
    numpy, not jnp: inside a trace a jnp comparison of even a constant is staged out."""
    if concrete(duration) and not np.all(np.asarray(duration) > 0):
        raise ValueError(f"{name} must be positive (seconds), got {np.asarray(duration)}")


def _check_duration(duration):
    duration = _scalar(duration, "duration")
    _check_positive(duration)
    return duration


class _PointToPoint:
    """What the point-to-point references share: the check of their durations before a
    rollout traces them (`_check_values`, batched or not)."""

    def _check_values(self) -> None:
        _check_positive(self.duration, f"{type(self).__name__}.duration")


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["target", "initial", "t_step"], meta_fields=[]
)
@dataclasses.dataclass(frozen=True)
class Step:
    """A setpoint: $q_{ref} = $ `initial` for $t < t_{step}$ and `target` from then on, with
    $\\dot q_{ref} = \\ddot q_{ref} = 0$. With `initial=None` the reference is the constant
    `target` (the lecture's regulation problem).

    Attributes:
        target: (n,) goal position, rad or m.
        initial: (n,) position before the step, or None.
        t_step: () switching time, s.

    Example:
        >>> import jax.numpy as jnp
        >>> ref = Step(jnp.array([0.5, -0.3]))
        >>> print(ref(0.0).q, ref(1.0).qd)
        [ 0.5 -0.3] [0. 0.]
    """

    target: jax.Array
    initial: jax.Array | None = None
    t_step: jax.Array | float = 0.0

    @property
    def n_dof(self) -> int:
        return jnp.shape(self.target)[0]

    def __call__(self, t) -> ReferenceValue:
        target = _vec(self.target, "Step.target")
        q = target
        if self.initial is not None:
            initial = _vec(self.initial, "Step.initial", target.shape[0]).astype(target.dtype)
            q = jnp.where(t < self.t_step, initial, target)
        zero = jnp.zeros_like(q)
        return ReferenceValue(q, zero, zero)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["q0", "q1", "duration", "t0", "qd0", "qd1"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class Cubic(_PointToPoint):
    """Cubic point-to-point from `q0` at `t0` to `q1` at `t0 + duration`.

    With $\\sigma = (t - t_0)/T$, $\\Delta = q_1 - q_0$ and boundary velocities $v_0, v_1$
    (default 0): $q = q_0 + T v_0 \\sigma + (3\\Delta - 2 T v_0 - T v_1)\\sigma^2
    + (-2\\Delta + T v_0 + T v_1)\\sigma^3$. The acceleration jumps at both ends.

    Attributes:
        q0, q1: (n,) start and goal.
        duration: () T > 0, s.
        t0: () start time, s.
        qd0, qd1: (n,) boundary velocities, or None for rest.
    """

    q0: jax.Array
    q1: jax.Array
    duration: jax.Array | float
    t0: jax.Array | float = 0.0
    qd0: jax.Array | None = None
    qd1: jax.Array | None = None

    @property
    def n_dof(self) -> int:
        return jnp.shape(self.q0)[0]

    def __call__(self, t) -> ReferenceValue:
        q0 = _vec(self.q0, "Cubic.q0")
        q1 = _vec(self.q1, "Cubic.q1", q0.shape[0]).astype(q0.dtype)
        T = _check_duration(self.duration)
        V0, V1 = T * _rest_or(self.qd0, q0), T * _rest_or(self.qd1, q0)
        D = q1 - q0
        coeffs = [q0, V0, 3.0 * D - 2.0 * V0 - V1, -2.0 * D + V0 + V1]
        return _polynomial(coeffs, *_phase(t, self.t0, T), T)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["q0", "q1", "duration", "t0", "qd0", "qd1", "qdd0", "qdd1"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class Quintic(_PointToPoint):
    """Quintic point-to-point with boundary positions, velocities and accelerations.

    In $\\sigma = (t - t_0)/T$ with $V_i = T \\dot q_i$, $A_i = T^2 \\ddot q_i$,
    $\\Delta = q_1 - q_0$: $q = \\sum_{k=0}^5 c_k \\sigma^k$, $c_0 = q_0$, $c_1 = V_0$,
    $c_2 = A_0/2$, $c_3 = 10\\Delta - 6V_0 - 4V_1 - (3A_0 - A_1)/2$,
    $c_4 = -15\\Delta + 8V_0 + 7V_1 + (3A_0 - 2A_1)/2$,
    $c_5 = 6\\Delta - 3V_0 - 3V_1 - (A_0 - A_1)/2$.

    Attributes:
        q0, q1: (n,) start and goal.
        duration: () T > 0, s.
        t0: () start time, s.
        qd0, qd1, qdd0, qdd1: (n,) boundary velocities/accelerations, or None for zero.

    Example:
        >>> import jax.numpy as jnp
        >>> ref = Quintic(jnp.zeros(2), jnp.array([1.0, -1.0]), duration=2.0)
        >>> print(ref(1.0).q, ref(1.0).qd)  # half way, peak speed 15/8 * Delta / T
        [ 0.5 -0.5] [ 0.9375 -0.9375]
    """

    q0: jax.Array
    q1: jax.Array
    duration: jax.Array | float
    t0: jax.Array | float = 0.0
    qd0: jax.Array | None = None
    qd1: jax.Array | None = None
    qdd0: jax.Array | None = None
    qdd1: jax.Array | None = None

    @property
    def n_dof(self) -> int:
        return jnp.shape(self.q0)[0]

    def __call__(self, t) -> ReferenceValue:
        q0 = _vec(self.q0, "Quintic.q0")
        q1 = _vec(self.q1, "Quintic.q1", q0.shape[0]).astype(q0.dtype)
        T = _check_duration(self.duration)
        V0, V1 = T * _rest_or(self.qd0, q0), T * _rest_or(self.qd1, q0)
        A0, A1 = T**2 * _rest_or(self.qdd0, q0), T**2 * _rest_or(self.qdd1, q0)
        D = q1 - q0
        coeffs = [
            q0,
            V0,
            0.5 * A0,
            10.0 * D - 6.0 * V0 - 4.0 * V1 - 0.5 * (3.0 * A0 - A1),
            -15.0 * D + 8.0 * V0 + 7.0 * V1 + 0.5 * (3.0 * A0 - 2.0 * A1),
            6.0 * D - 3.0 * V0 - 3.0 * V1 - 0.5 * (A0 - A1),
        ]
        return _polynomial(coeffs, *_phase(t, self.t0, T), T)


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["q0", "q1", "duration", "t0"], meta_fields=[]
)
@dataclasses.dataclass(frozen=True)
class MinimumJerk(_PointToPoint):
    """Minimum-jerk rest-to-rest motion: $q = q_0 + (q_1 - q_0)(10\\sigma^3 - 15\\sigma^4 +
    6\\sigma^5)$, $\\sigma = (t - t_0)/T$ (the `Quintic` with zero boundary velocities and
    accelerations; it minimises $\\int_0^T |\\dddot q|^2 dt$ among rest-to-rest motions).

    Attributes:
        q0, q1: (n,) start and goal.
        duration: () T > 0, s.
        t0: () start time, s.
    """

    q0: jax.Array
    q1: jax.Array
    duration: jax.Array | float
    t0: jax.Array | float = 0.0

    @property
    def n_dof(self) -> int:
        return jnp.shape(self.q0)[0]

    def __call__(self, t) -> ReferenceValue:
        q0 = _vec(self.q0, "MinimumJerk.q0")
        q1 = _vec(self.q1, "MinimumJerk.q1", q0.shape[0]).astype(q0.dtype)
        T = _check_duration(self.duration)
        D = q1 - q0
        zero = jnp.zeros_like(q0)
        coeffs = [q0, zero, zero, 10.0 * D, -15.0 * D, 6.0 * D]
        return _polynomial(coeffs, *_phase(t, self.t0, T), T)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["amplitude", "frequency", "phase", "offset"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class Sinusoid:
    """$q = q_0 + A \\sin(\\omega t + \\varphi)$, $\\omega = 2 \\pi f$, per joint;
    $\\dot q = A \\omega \\cos(\\omega t + \\varphi)$,
    $\\ddot q = -A \\omega^2 \\sin(\\omega t + \\varphi)$.

    Attributes:
        amplitude: (n,) A, rad or m.
        frequency: (n,) or () f, Hz.
        phase: (n,) or () phase, rad.
        offset: (n,) or () centre q_0.
    """

    amplitude: jax.Array
    frequency: jax.Array | float
    phase: jax.Array | float = 0.0
    offset: jax.Array | float = 0.0

    @property
    def n_dof(self) -> int:
        return jnp.shape(self.amplitude)[0]

    def __call__(self, t) -> ReferenceValue:
        A = _vec(self.amplitude, "Sinusoid.amplitude")
        n = A.shape[0]
        for name in ("frequency", "phase", "offset"):
            shape = jnp.shape(getattr(self, name))
            if shape not in ((), (n,)):
                raise ValueError(f"Sinusoid.{name} must be a scalar or shape ({n},), got {shape}")
        w = 2.0 * jnp.pi * jnp.asarray(self.frequency, A.dtype)
        arg = w * t + self.phase
        s, c = jnp.sin(arg), jnp.cos(arg)
        q = jnp.broadcast_to(self.offset + A * s, A.shape).astype(A.dtype)
        return ReferenceValue(q, (A * w * c).astype(A.dtype), (-A * w**2 * s).astype(A.dtype))


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["t", "q", "qd", "qdd"], meta_fields=[]
)
@dataclasses.dataclass(frozen=True)
class Sampled:
    """A user-supplied trajectory, linearly interpolated between samples and held at the end
    values outside $[t_0, t_{K-1}]$ (`jnp.interp`). Build with `sampled`.

    Attributes:
        t: (K,) increasing sample times, s.
        q, qd, qdd: (K, n) samples of position, velocity and acceleration.
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    qdd: jax.Array

    @property
    def n_dof(self) -> int:
        return jnp.shape(self.q)[1]

    def __call__(self, t) -> ReferenceValue:
        def interp(y):
            return jax.vmap(lambda col: jnp.interp(t, self.t, col), in_axes=1)(y)

        return ReferenceValue(interp(self.q), interp(self.qd), interp(self.qdd))


def sampled(t, q, qd=None, qdd=None) -> Sampled:
    """A `Sampled` reference from arrays; missing derivatives by finite differences.

    Velocities and accelerations not given are `jnp.gradient` of the samples (second-order
    central differences inside, one-sided at the ends), so a smooth trajectory sampled finely
    gets consistent derivatives.

    Args:
        t: (K,) strictly increasing times, s, K >= 2.
        q: (K, n) positions.
        qd, qdd: (K, n) velocities and accelerations, or None.

    Raises:
        ValueError: on mismatched shapes, fewer than two samples, or times that do not
            increase.
    """
    t = jnp.asarray(t)
    q = jnp.asarray(q)
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.result_type(float))
    if q.ndim != 2 or t.ndim != 1 or q.shape[0] != t.shape[0] or t.shape[0] < 2:
        raise ValueError(
            f"sampled needs t of shape (K,) and q of shape (K, n) with K >= 2, got t {t.shape} "
            f"and q {q.shape}"
        )
    t = t.astype(q.dtype)
    if concrete(t) and not np.all(np.diff(np.asarray(t)) > 0):
        raise ValueError("sampled needs strictly increasing sample times t")
    if qd is None:
        qd = jnp.gradient(q, t, axis=0)
    if qdd is None:
        qdd = jnp.gradient(qd, t, axis=0)
    qd, qdd = jnp.asarray(qd, q.dtype), jnp.asarray(qdd, q.dtype)
    for name, x in (("qd", qd), ("qdd", qdd)):
        if x.shape != q.shape:
            raise ValueError(f"sampled: {name} must have the shape of q {q.shape}, got {x.shape}")
    return Sampled(t, q, qd, qdd)


def as_reference(reference):
    """A reference object unchanged, or an (n,) array as the constant setpoint `Step(array)`."""
    if callable(reference):
        return reference
    return Step(_vec(reference, "reference setpoint"))
