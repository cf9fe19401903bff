"""The lecture's discrete PID controller, with the options a real drive has.

The lecture's pseudocode, one control cycle of length dt (Modern Robotics, sec. 11.3):

    time = 0; eint = 0; q_prev = sense()          # initialise with the first reading
    loop:
        q_ref, qd_ref = trajectory(time)
        q = sense()
        qdot = (q - q_prev) / dt                   # velocity by finite difference
        q_prev = q
        e = q_ref - q
        edot = qd_ref - qdot
        eint = eint + e * dt                       # integrate before the torque law
        tau = Kp e + Ki eint + Kd edot
        command(tau)
        time = time + dt

`PID` is exactly this when its options are left at their defaults. It is a frozen dataclass
pytree: the gains (and every numeric option: torque limits, filter time constants, noise levels,
delay) are traced leaves, so `jax.grad` and optax reach them and `jax.vmap` batches over them;
the modes (limit shape, anti-windup scheme, velocity source) and the cycle time are static.
The running state is a separate pytree, optax style::

    state = pid.init(q0, qd0, key=key)
    tau, state = pid(t, q, qd, ref, state)      # ref = ReferenceValue(q, qd, qdd) at t

Gains may be scalars (), per-joint vectors (n,) or full matrices (n, n) (then $K e$ is a
matrix-vector product). Build with `make_pid`, which converts gains to arrays of an explicit
dtype (weak-typed Python floats would retrace a jitted rollout after the first optax update).

Stability: with semi-implicit Euler the finite difference $(q_k - q_{k-1})/dt$ equals the
integrator's velocity $\\dot q_k$ exactly, so the loop is a PD(+I) on the true velocity; it is
unstable once $dt\\, K_d / \\lambda_{\\min}(M) \\gtrsim 2$ (or $dt^2 K_p / \\lambda_{\\min}(M)
\\gtrsim 4$), e.g. $K_d \\gtrsim 340$ N m s/rad for the lecture's arm at dt = 1 ms, where
$\\lambda_{\\min}(M(0)) \\approx 0.17$ kg m^2. Rollouts flag divergence instead of raising.
"""

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from lagrax.dynamics._checks import check_finite, concrete

__all__ = ["PID", "PIDState", "make_pid", "LIMITS", "ANTI_WINDUP", "VELOCITY_SOURCES"]

LIMITS = ("clip", "tanh")
ANTI_WINDUP = (None, "conditional", "back-calculation")
VELOCITY_SOURCES = ("finite-difference", "measured")
# The optional per-joint numbers: the torque limit (> 0) and the others (>= 0).
_OPTIONS = (
    "torque_limit",
    "back_calculation_gain",
    "derivative_filter",
    "noise_std",
    "velocity_noise_std",
)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["eint", "q_prev", "edot", "time", "q_hist", "qd_hist", "key"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class PIDState:
    """The PID's running state (a pytree; not a parameter, so not differentiated).

    Attributes:
        eint: (n,) error integral $\\int e\\, dt$, rad s.
        q_prev: (n,) the previous reading (before the first cycle: the reading `init` takes,
            the lecture's `q_prev = sense()`).
        edot: (n,) the filtered derivative of the error (zeros without a filter).
        time: () the lecture's clock, advanced by dt each cycle, s.
        q_hist, qd_hist: (max_delay, n) the last true positions/velocities, oldest first, for
            the measurement delay (empty without one).
        key: a PRNG key for sensor noise, or None without noise.
    """

    eint: jax.Array
    q_prev: jax.Array
    edot: jax.Array
    time: jax.Array
    q_hist: jax.Array
    qd_hist: jax.Array
    key: Any = None


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "kp",
        "ki",
        "kd",
        "torque_limit",
        "back_calculation_gain",
        "derivative_filter",
        "noise_std",
        "velocity_noise_std",
        "delay",
        "feedforward",
    ],
    meta_fields=["dt", "limit", "anti_windup", "velocity", "max_delay"],
)
@dataclasses.dataclass(frozen=True)
class PID:
    """The lecture's discrete PID, $\\tau = K_p e + K_i e_{int} + K_d \\dot e$, with options.

    One cycle (`__call__`), given the true state $(q, \\dot q)$ and the reference
    $(q_{ref}, \\dot q_{ref})$ at the cycle's time:

    1. Sense: $y = q(t - d\\,dt) + \\sigma_q \\xi$ (delay d whole cycles, Gaussian noise
       $\\xi$), and likewise $\\dot q$ when it is measured.
    2. Velocity: $v = (y - y_{prev}) / dt$, with $y_{prev}$ at the first cycle the reading
       `init` took (the lecture's `q_prev = sense()` before the loop: the same value for a
       noise-free sensor, so $v_0 = 0$; an independent noisy reading otherwise); or the
       measured velocity.
    3. $e = q_{ref} - y$, $\\dot e = \\dot q_{ref} - v$, filtered if asked:
       $\\dot e_f \\leftarrow \\dot e_f + \\frac{dt}{T_f + dt}(\\dot e - \\dot e_f)$ (backward-Euler
       first-order low pass of time constant $T_f$, starting from 0).
    4. $e_{int} \\leftarrow e_{int} + e\\, dt$ (before the torque law, as in the lecture).
    5. $\\tau_{raw} = \\tau_{ff} + K_p e + K_i e_{int} + K_d \\dot e$ ($\\tau_{ff}$ from
       `feedforward`, 0 without), then the limit: $\\mathrm{clip}(\\tau_{raw}, \\pm\\tau_{max})$
       or $\\tau_{max} \\tanh(\\tau_{raw}/\\tau_{max})$.
    6. Anti-windup (with a torque limit only): "conditional" skips step 4 on a joint whose
       torque saturates while the integral pushes it further ($|\\tau_{raw}| > \\tau_{max}$ and
       $(K_i e)\\,\\tau_{raw} > 0$), recomputing $\\tau$; "back-calculation" feeds the excess back,
       $e_{int} \\leftarrow e_{int} + dt\\, k_{aw} (\\tau - \\tau_{raw})$, with $k_{aw}$ =
       `back_calculation_gain` (default $1/K_p$, i.e. tracking time $T_t = T_i = K_p/K_i$).

    Attributes:
        kp, ki, kd: gains, (), (n,) or (n, n); N m/rad, N m/(rad s), N m s/rad.
        dt: cycle time, s (static; must equal the rollout's dt).
        torque_limit: (), (n,) or None: $\\tau_{max} > 0$, N m.
        back_calculation_gain: (), (n,) or None: $k_{aw}$ for back-calculation, rad/(N m).
        derivative_filter: (), (n,) or None: filter time constant $T_f \\ge 0$, s.
        noise_std: (), (n,) or None: standard deviation of the position reading, rad.
        velocity_noise_std: (), (n,) or None: that of the measured velocity, rad/s.
        delay: () or None: measurement delay in whole cycles, a float leaf rounded to an
            integer in [0, max_delay] (zero gradient; a float so that `jax.grad` of a whole
            PID works).
        feedforward: None or a feedforward term with `torque(t, q, qd, ref)`, e.g.
            `GravityCompensation(model)` or `ComputedTorque(model)` (its model parameters are
            leaves too).
        limit: "clip" (hard, default) or "tanh" (smooth).
        anti_windup: None (default: the plain law), "conditional" or "back-calculation".
        velocity: "finite-difference" (default, the lecture's) or "measured" ($\\dot q$).
        max_delay: the largest delay a batch may use, cycles (static: it sizes the buffer).

    Example:
        >>> import jax.numpy as jnp
        >>> from lagrax.control import ReferenceValue
        >>> pid = make_pid(10.0, 1.0, 0.5, dt=0.01, n_dof=1)
        >>> q0 = jnp.zeros(1)
        >>> state = pid.init(q0)
        >>> ref = ReferenceValue(jnp.ones(1), jnp.zeros(1), jnp.zeros(1))
        >>> tau, state = pid(0.0, q0, q0, ref, state)  # Kp 1 + Ki (1 * 0.01) + Kd 0
        >>> print(tau, state.eint, state.time)
        [10.01] [0.01] 0.01
    """

    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    dt: float
    torque_limit: jax.Array | None = None
    back_calculation_gain: jax.Array | None = None
    derivative_filter: jax.Array | None = None
    noise_std: jax.Array | None = None
    velocity_noise_std: jax.Array | None = None
    delay: jax.Array | None = None
    feedforward: Any = None
    limit: str = "clip"
    anti_windup: str | None = None
    velocity: str = "finite-difference"
    max_delay: int = 0

    @property
    def gains(self) -> dict[str, jax.Array]:
        """The gains `{"kp", "ki", "kd"}`, e.g. to differentiate a cost with respect to them
        alone: `jax.grad(lambda g: cost(rollout(sys, pid.replace(**g), ...)))(pid.gains)`."""
        return {"kp": self.kp, "ki": self.ki, "kd": self.kd}

    def replace(self, **changes) -> "PID":
        """A copy with some fields changed (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)

    # ---------------------------------------------------------------------------------------

    def _check(self, n: int) -> None:
        """Trace-time checks of shapes and static options (plain Python, free under jit)."""
        _check_dt(self.dt)
        if self.limit not in LIMITS:
            raise ValueError(f"PID.limit must be one of {LIMITS}, got {self.limit!r}")
        if self.anti_windup not in ANTI_WINDUP:
            raise ValueError(
                f"PID.anti_windup must be one of {ANTI_WINDUP}, got {self.anti_windup!r}"
            )
        if self.velocity not in VELOCITY_SOURCES:
            raise ValueError(
                f"PID.velocity must be one of {VELOCITY_SOURCES}, got {self.velocity!r}"
            )
        if (
            isinstance(self.max_delay, bool)
            or not isinstance(self.max_delay, int)
            or self.max_delay < 0
        ):
            raise ValueError(f"PID.max_delay must be an int >= 0 (cycles), got {self.max_delay!r}")
        for name in ("kp", "ki", "kd"):
            _check_gain(getattr(self, name), name, n)
        for name in _OPTIONS:
            _check_option(getattr(self, name), name, n)
        if self.anti_windup is not None and self.torque_limit is None:
            raise ValueError(
                f"PID.anti_windup={self.anti_windup!r} needs a torque_limit (windup happens only "
                "when the torque saturates)"
            )
        if self.back_calculation_gain is not None and self.anti_windup != "back-calculation":
            raise ValueError(
                "PID.back_calculation_gain is only used with anti_windup='back-calculation'"
            )
        if self.delay is not None and jnp.shape(self.delay) != ():
            raise ValueError(
                f"PID.delay must be a scalar number of cycles, got shape {jnp.shape(self.delay)}"
            )
        if self.feedforward is not None and not hasattr(self.feedforward, "torque"):
            raise ValueError(
                "PID.feedforward must have a torque(t, q, qd, ref) method (GravityCompensation, "
                f"ComputedTorque), got {type(self.feedforward).__name__}"
            )
        self._check_values()

    def _check_values(self) -> None:
        """The checks of the numbers, on the concrete fields, whatever their shapes (so also a
        batch of controllers before it is traced): finite gains, positive torque limits,
        non-negative options, a whole delay within the buffer."""
        for name in ("kp", "ki", "kd"):
            check_finite(getattr(self, name), f"PID.{name}")
        for name in _OPTIONS:
            x = getattr(self, name)
            if x is None or not concrete(x):
                continue
            x = np.asarray(x, dtype=np.float64)
            if name == "torque_limit" and not np.all(x > 0):
                raise ValueError(
                    f"PID.torque_limit must be positive (use None for no limit), got {x}"
                )
            if name != "torque_limit" and not np.all(x >= 0):
                raise ValueError(f"PID.{name} must be >= 0, got {x}")
        if self.delay is not None and concrete(self.delay):
            d = np.asarray(self.delay, np.float64)
            if not np.all((d == np.round(d)) & (d >= 0) & (d <= self.max_delay)):
                raise ValueError(
                    "PID.delay must be a whole number of cycles in "
                    f"[0, max_delay={self.max_delay}], got {d} (make_pid sets max_delay "
                    "from the delay)"
                )

    def init(self, q0, qd0=None, *, key=None) -> PIDState:
        """The state before the first cycle: zero integral, the first reading as `q_prev` (the
        lecture's `q_prev = sense()`: q0, plus sensor noise if there is any), the delay buffer
        filled with the initial state (the arm rested there), clock at 0.

        Args:
            q0: (n,) initial position.
            qd0: (n,) initial velocity (default zero).
            key: a PRNG key (`jax.random.key(seed)`), required with sensor noise.

        Raises:
            ValueError: on a bad option or gain shape, or noise without a key.
        """
        q0 = jnp.asarray(q0)
        if q0.ndim != 1:
            raise ValueError(f"q0 must have shape (n,), got {q0.shape} (batch with jax.vmap)")
        if not jnp.issubdtype(q0.dtype, jnp.floating):
            q0 = q0.astype(jnp.result_type(float))
        n = q0.shape[0]
        self._check(n)
        qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, q0.dtype)
        noisy = self.noise_std is not None or self.velocity_noise_std is not None
        if noisy and key is None:
            raise ValueError(
                "PID with noise_std/velocity_noise_std needs a PRNG key: pass "
                "key=jax.random.key(seed) to init (or to rollout)"
            )
        zero = jnp.zeros_like(q0)
        D = self.max_delay
        q_prev = q0
        if self.noise_std is not None:  # the first reading is a reading like any other
            key, k = jax.random.split(key)
            q_prev = q0 + self.noise_std * jax.random.normal(k, q0.shape, q0.dtype)
        return PIDState(
            eint=zero,
            q_prev=q_prev,
            edot=zero,
            time=jnp.zeros((), q0.dtype),
            q_hist=jnp.broadcast_to(q0, (D, n)),
            qd_hist=jnp.broadcast_to(qd0, (D, n)),
            key=key if noisy else None,
        )

    def _sense(self, q, qd, state: PIDState):
        """Delayed, noisy readings of q and qd, and the updated buffers and key."""
        q_hist, qd_hist, key = state.q_hist, state.qd_hist, state.key
        if self.max_delay > 0:
            hq = jnp.concatenate([state.q_hist, q[None]])  # (D + 1, n), newest last
            hqd = jnp.concatenate([state.qd_hist, qd[None]])
            # The delay is discrete: round (zero gradient by construction) and clip to the buffer.
            d = 0 if self.delay is None else jnp.clip(jnp.round(self.delay), 0, self.max_delay)
            idx = self.max_delay - jnp.asarray(d, jnp.int32)
            q, qd = hq[idx], hqd[idx]
            q_hist, qd_hist = hq[1:], hqd[1:]
        if key is not None:
            key, kq, kv = jax.random.split(key, 3)
            if self.noise_std is not None:
                q = q + self.noise_std * jax.random.normal(kq, q.shape, q.dtype)
            if self.velocity_noise_std is not None:
                qd = qd + self.velocity_noise_std * jax.random.normal(kv, qd.shape, qd.dtype)
        return q, qd, q_hist, qd_hist, key

    def _limit(self, tau):
        return apply_limit(tau, self.torque_limit, self.limit)

    def __call__(self, t, q, qd, ref, state: PIDState):
        """One control cycle: `(tau, new_state)`.

        Args:
            t: () the cycle's time, s (passed to the feedforward; the PID's own clock is
                `state.time`).
            q, qd: (n,) the true state at the start of the cycle (sensed with delay/noise).
            ref: `ReferenceValue` (q, qd, qdd), each (n,), at t.
            state: the `PIDState` from `init` or the previous cycle.

        Returns:
            `(tau, state)`: the commanded torque (n,) and the next state.
        """
        n = jnp.shape(q)[0]
        self._check(n)
        dt = self.dt
        y, yd, q_hist, qd_hist, key = self._sense(q, qd, state)
        if self.velocity == "finite-difference":
            # No branch on "first cycle" here: init took the first reading (a select on a
            # scalar predicate in this loop body measured +30-60% on a batched rollout).
            v = (y - state.q_prev) / dt
        else:
            v = yd
        e = ref.q - y
        edot = ref.qd - v
        if self.derivative_filter is not None:
            alpha = dt / (self.derivative_filter + dt)
            edot = state.edot + alpha * (edot - state.edot)
        eint = state.eint + e * dt
        tau_ff = 0.0 if self.feedforward is None else self.feedforward.torque(t, y, yd, ref)
        tau_pd = tau_ff + _apply(self.kp, e) + _apply(self.kd, edot)
        tau_raw = tau_pd + _apply(self.ki, eint)
        tau = self._limit(tau_raw)
        if self.anti_windup == "conditional":
            pushing = _apply(self.ki, e) * tau_raw > 0
            frozen = (jnp.abs(tau_raw) > self.torque_limit) & pushing
            eint = jnp.where(frozen, state.eint, eint)
            tau_raw = tau_pd + _apply(self.ki, eint)
            tau = self._limit(tau_raw)
        elif self.anti_windup == "back-calculation":
            k_aw = self.back_calculation_gain
            if k_aw is None:
                k_aw = 1.0 / _diagonal(self.kp, n)
            eint = eint + dt * k_aw * (tau - tau_raw)
        new_state = PIDState(
            eint=eint,
            q_prev=y,
            edot=edot if self.derivative_filter is not None else state.edot,
            time=state.time + dt,
            q_hist=q_hist,
            qd_hist=qd_hist,
            key=key,
        )
        return tau, new_state


def apply_limit(tau, torque_limit, limit: str = "clip"):
    """Torque limit: $\\mathrm{clip}(\\tau, -\\tau_{max}, \\tau_{max})$ ("clip") or
    $\\tau_{max} \\tanh(\\tau / \\tau_{max})$ ("tanh", smooth, slope 1 at 0); None: no limit.
    An infinite limit passes tau through in both modes."""
    if torque_limit is None:
        return tau
    if limit == "clip":
        return jnp.clip(tau, -torque_limit, torque_limit)
    if limit == "tanh":
        finite = jnp.isfinite(torque_limit)
        safe = jnp.where(finite, torque_limit, 1.0)  # double where: no inf/inf in the gradient
        return jnp.where(finite, safe * jnp.tanh(tau / safe), tau)
    raise ValueError(f"limit must be one of {LIMITS}, got {limit!r}")


def _apply(K, x):
    return K @ x if jnp.ndim(K) == 2 else K * x


def _diagonal(K, n):
    return jnp.diagonal(K) if jnp.ndim(K) == 2 else jnp.broadcast_to(K, (n,))


def _check_dt(dt):
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)) or not dt > 0:
        raise ValueError(f"PID.dt must be a positive Python float (the cycle time, s), got {dt!r}")


def _check_gain(K, name: str, n: int) -> None:
    shape = jnp.shape(K)
    if shape not in ((), (n,), (n, n)):
        raise ValueError(
            f"PID.{name} must be a scalar, a per-joint vector ({n},) or a gain matrix ({n}, {n}) "
            f"for {n} joints, got shape {shape}"
        )
    if not jnp.issubdtype(jnp.result_type(K), jnp.floating):
        raise ValueError(
            f"PID.{name} must be floating (gains are tuned by gradient), got {jnp.result_type(K)}"
        )


def _check_option(x, name: str, n: int) -> None:
    if x is None:
        return
    shape = jnp.shape(x)
    if shape not in ((), (n,)):
        raise ValueError(
            f"PID.{name} must be a scalar or a per-joint vector ({n},), got shape {shape}"
        )


def make_pid(
    kp,
    ki,
    kd,
    *,
    dt: float,
    n_dof: int | None = None,
    dtype=None,
    torque_limit=None,
    limit: str = "clip",
    anti_windup: str | None = None,
    back_calculation_gain=None,
    derivative_filter=None,
    velocity: str = "finite-difference",
    noise_std=None,
    velocity_noise_std=None,
    delay=None,
    max_delay: int | None = None,
    feedforward=None,
) -> PID:
    """Build and check a `PID`, with every numeric field an array of an explicit dtype.

    Args:
        kp, ki, kd: gains: scalars, (n,) vectors or (n, n) matrices.
        dt: cycle time, s.
        n_dof: if given, scalar gains and options are broadcast to (n,) vectors (so a batch
            or an optimiser can vary each joint) and all shapes are checked against n.
        dtype: floating dtype of the arrays (default: float64 under `jax_enable_x64`, else
            float32).
        torque_limit, limit, anti_windup, back_calculation_gain, derivative_filter, velocity,
        noise_std, velocity_noise_std, feedforward: see `PID`.
        delay: measurement delay, whole cycles (stored as a float leaf).
        max_delay: buffer size in cycles (default: the delay, or 0).

    Raises:
        ValueError: on a gain or option of the wrong shape, a non-positive limit, a negative
            noise level or filter constant, a delay that is not a whole number of cycles, or
            an unknown mode.
    """
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64 if dtype is None else dtype)

    def arr(x, vector=True):
        if x is None:
            return None
        x = jnp.asarray(x, dtype)
        if n_dof is not None and vector and x.ndim == 0:
            x = jnp.full((n_dof,), x, dtype)
        return x

    if delay is not None:
        d = float(delay)
        if d != round(d) or d < 0:
            raise ValueError(f"delay must be a whole number of cycles >= 0, got {delay!r}")
        if max_delay is None:
            max_delay = int(d)
    pid = PID(
        kp=arr(kp),
        ki=arr(ki),
        kd=arr(kd),
        dt=float(dt)
        if isinstance(dt, (int, float, np.floating)) and not isinstance(dt, bool)
        else dt,
        torque_limit=arr(torque_limit),
        back_calculation_gain=arr(back_calculation_gain),
        derivative_filter=arr(derivative_filter),
        noise_std=arr(noise_std),
        velocity_noise_std=arr(velocity_noise_std),
        delay=arr(delay, vector=False),
        feedforward=feedforward,
        limit=limit,
        anti_windup=anti_windup,
        velocity=velocity,
        max_delay=0 if max_delay is None else max_delay,
    )
    if n_dof is not None:
        pid._check(n_dof)
    else:
        _check_dt(pid.dt)
        pid._check_values()
    return pid
