"""Learned dynamics: Deep Lagrangian Networks (Lutter, Ritter and Peters 2019), a hybrid of the
analytic chain and a learned residual, and an unstructured baseline.

The DeLaN network gives the Lagrangian, not the torques:

$L(q, \\dot q) = \\tfrac12 \\dot q^T M(q) \\dot q - V(q)$,
$M(q) = s_M \\Lambda(q) \\Lambda(q)^T + \\epsilon I$,

with $\\Lambda$ lower triangular, its diagonal made positive by a softplus, from one MLP of the
joint angles' $(\\sin q, \\cos q)$, and the potential $V = s_V\\, \\mathrm{MLP}(\\sin q, \\cos q)$
from a second MLP ($s_M$, $s_V$ are fixed units, kg m^2 and J, so that the networks work with
numbers of order one). M is then symmetric positive definite for every q and every weight, and
lagrax's `inverse_dynamics` turns the Lagrangian into $\\tau = M \\ddot q + C \\dot q + G$ by
autodiff (`delan_system` wraps it as a `LagrangianSystem`), so training on torques fits M, C and
G at once and any free rollout conserves the learned energy $\\tfrac12 \\dot q^T M \\dot q + V$.

The hybrid (`init_hybrid`, `hybrid_system`) keeps a nominal analytic model $L_0$ (a `Chain`
with the parameters one believes) and learns only what it misses,

$L = L_0(q, \\dot q) + \\tfrac12 \\dot q^T s_M \\Lambda \\Lambda^T \\dot q - s_V\\, \\Delta V(q)$,

with $\\Lambda$ unconstrained lower triangular: the residual inertia is positive semidefinite
(a payload, an unmodelled motor inertia), so $M_0 + \\Delta M$ stays positive definite. It is a
`LagrangianSystem` too, so it rolls out with `lagrax.control.rollout` like the true chain.

The unstructured baseline (`init_forward_mlp`, `mlp_forward`) is one MLP
$\\ddot q = \\mathrm{MLP}(\\sin q, \\cos q, \\dot q, \\tau)$ trained on accelerations
(`fit_forward_model`); `same_size_width` picks its width so that it has as many weights as a
DeLaN. `mlp_torque` is the inverse-model counterpart (torques from $(q, \\dot q, \\ddot q)$).

Evaluation: `torque_mse` (units (N m)^2), `simulate` (RK4 rollouts of any forward model
`forward(params, q, qd, tau)`, free or under a lagrax controller), `energy_drift` (the true
energy along a rollout) and `rollout_drift` (distance to the true rollout under the same
controller). Networks are plain JAX: a list of (W, b) layers with tanh; training is optax Adam.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import optax

from lagrax.control import as_reference
from lagrax.control.integrators import rk4
from lagrax.control.rollout import _accepted  # the same acceptance test as control.rollout
from lagrax.dynamics import (
    LagrangianSystem,
    inverse_dynamics,
    kinetic_energy,
    potential_energy,
)
from lagrax.dynamics._compile import jit
from lagrax.optimize.data import Dataset

__all__ = [
    "DELAN_EPS",
    "ModelRollout",
    "delan_lagrangian",
    "delan_system",
    "energy_drift",
    "fit_forward_model",
    "fit_hybrid",
    "fit_torque_model",
    "hybrid_lagrangian",
    "hybrid_system",
    "init_delan",
    "init_forward_mlp",
    "init_hybrid",
    "init_mlp",
    "mlp",
    "mlp_forward",
    "mlp_torque",
    "n_parameters",
    "predict_delan",
    "predict_hybrid",
    "rollout_drift",
    "same_size_width",
    "simulate",
    "torque_mse",
]

DELAN_EPS = 1e-3  # the eps I added to M: a floor on its eigenvalues, kg m^2


# --------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------


def init_mlp(key, sizes, *, dtype=None, last_scale: float = 1.0):
    """Weights of an MLP with layer sizes `sizes` (input first), Glorot-uniform, zero biases;
    the last layer's weights are multiplied by `last_scale` (small for a residual)."""
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64 if dtype is None else dtype)
    layers = []
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (k, a, b) in enumerate(zip(keys, sizes[:-1], sizes[1:], strict=True)):
        limit = math.sqrt(6.0 / (a + b)) * (last_scale if i == len(sizes) - 2 else 1.0)
        layers.append((jax.random.uniform(k, (a, b), dtype, -limit, limit), jnp.zeros(b, dtype)))
    return layers


def mlp(layers, x):
    """tanh hidden layers, linear output: (d_in,) -> (d_out,)."""
    for W, b in layers[:-1]:
        x = jnp.tanh(x @ W + b)
    W, b = layers[-1]
    return x @ W + b


def n_parameters(params) -> int:
    """Number of trainable network weights in `params` (the (W, b) layers; fixed scales and a
    hybrid's nominal model are not counted)."""
    if isinstance(params, dict):
        return sum(n_parameters(v) for k, v in params.items() if k not in ("scale", "nominal"))
    return sum(W.size + b.size for W, b in params)


def same_size_width(n_weights: int, n_in: int, n_out: int, depth: int = 2) -> int:
    """Width h of a `depth`-hidden-layer MLP n_in -> h -> ... -> n_out with about `n_weights`
    weights (the nearest h), e.g. to give a baseline as many weights as a DeLaN."""
    best = min(
        range(1, 4096),
        key=lambda h: abs((n_in + 1) * h + (depth - 1) * (h + 1) * h + (h + 1) * n_out - n_weights),
    )
    return best


def _features(q):
    return jnp.concatenate([jnp.sin(q), jnp.cos(q)])


def _fixed(x):
    # Unit scales and normalisers are choices, not weights: no gradient reaches them, so Adam
    # leaves them exactly as initialised (its update for a zero gradient is exactly zero).
    return jax.lax.stop_gradient(x)


def _data_scales(dataset: Dataset | None, dtype):
    """$(s_M, s_V)$ from a dataset: $s_V$ = RMS torque times 1 rad (J), $s_M$ = RMS torque over
    RMS acceleration (kg m^2); (1, 1) without data."""
    if dataset is None:
        return jnp.ones((), dtype), jnp.ones((), dtype)
    tau = jnp.sqrt(jnp.mean(dataset.tau**2))
    qdd = jnp.sqrt(jnp.mean(dataset.qdd**2))
    return (tau / qdd).astype(dtype), tau.astype(dtype)


# --------------------------------------------------------------------------------------------
# Deep Lagrangian Networks
# --------------------------------------------------------------------------------------------


def init_delan(key, n_dof: int, *, hidden=(64, 64), data: Dataset | None = None, dtype=None):
    """Weights of a DeLaN: `{"cholesky": MLP(2n -> n(n+1)/2), "potential": MLP(2n -> 1),
    "scale": (s_M, s_V)}`.

    Args:
        key: PRNG key.
        n_dof: number of joints n.
        hidden: hidden layer widths of both MLPs.
        data: optional training data; sets the fixed units $s_V$ (RMS torque x 1 rad, J) and
            $s_M$ (RMS torque / RMS acceleration, kg m^2); without it both are 1.
        dtype: floating dtype (default float64 under x64).
    """
    if n_dof < 1:
        raise ValueError(f"n_dof must be >= 1, got {n_dof}")
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64 if dtype is None else dtype)
    k1, k2 = jax.random.split(key)
    n_chol = n_dof * (n_dof + 1) // 2
    return {
        "cholesky": init_mlp(k1, (2 * n_dof, *hidden, n_chol), dtype=dtype),
        "potential": init_mlp(k2, (2 * n_dof, *hidden, 1), dtype=dtype),
        "scale": _data_scales(data, dtype),
    }


def _scales(params, dtype):
    if "scale" in params:  # weights saved before the fixed units existed have none
        return tuple(_fixed(s) for s in params["scale"])
    return jnp.ones((), dtype), jnp.ones((), dtype)


def _lower(out, n, dtype):
    rows, cols = jnp.tril_indices(n)
    return jnp.zeros((n, n), dtype).at[rows, cols].set(out)


def _mass_matrix(params, q):
    n = q.shape[0]
    s_M, _ = _scales(params, q.dtype)
    Lam = _lower(mlp(params["cholesky"], _features(q)), n, q.dtype)
    Lam = Lam - jnp.diag(jnp.diag(Lam)) + jnp.diag(jax.nn.softplus(jnp.diag(Lam)))
    return s_M * (Lam @ Lam.T) + DELAN_EPS * jnp.eye(n, dtype=q.dtype)


def delan_lagrangian(q, qd, params):
    """$L = \\tfrac12 \\dot q^T (s_M \\Lambda \\Lambda^T + \\epsilon I) \\dot q - s_V V(q)$,
    a scalar."""
    _, s_V = _scales(params, q.dtype)
    V = s_V * mlp(params["potential"], _features(q))[0]
    return 0.5 * qd @ _mass_matrix(params, q) @ qd - V


def delan_system(params, n_dof: int) -> LagrangianSystem:
    """The DeLaN as a `LagrangianSystem` (one module-level Lagrangian: no recompiles)."""
    return LagrangianSystem(delan_lagrangian, n_dof, params)


def predict_delan(params, q, qd, qdd):
    """$\\tau$ (n,) of the learned Lagrangian by lagrax's `inverse_dynamics`."""
    return inverse_dynamics(delan_system(params, q.shape[0]), q, qd, qdd)


# --------------------------------------------------------------------------------------------
# Hybrid: analytic model plus a learned residual Lagrangian
# --------------------------------------------------------------------------------------------


def init_hybrid(
    key, nominal, *, hidden=(32, 32), data: Dataset | None = None, init_scale: float = 0.1
) -> dict:
    """Parameters of the hybrid model: `{"nominal": nominal, "residual": {...}}`.

    Args:
        key: PRNG key.
        nominal: the analytic model, a `Chain` or `LagrangianSystem` (n DoF); its dtype is
            the networks'.
        hidden: hidden widths of the residual's two MLPs (inertia factor and potential).
        data: optional training data for the fixed units $s_M$, $s_V$ (as in `init_delan`).
        init_scale: factor on the last layers' initial weights, so that the hybrid starts
            close to the nominal model (not 0: $\\Lambda \\Lambda^T$ has zero gradient at
            $\\Lambda = 0$).
    """
    n = nominal.n_dof
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(nominal), float)
    k1, k2 = jax.random.split(key)
    n_chol = n * (n + 1) // 2
    residual = {
        "cholesky": init_mlp(k1, (2 * n, *hidden, n_chol), dtype=dtype, last_scale=init_scale),
        "potential": init_mlp(k2, (2 * n, *hidden, 1), dtype=dtype, last_scale=init_scale),
        "scale": _data_scales(data, dtype),
    }
    return {"nominal": nominal, "residual": residual}


def hybrid_lagrangian(q, qd, params):
    """$L = L_0(q, \\dot q) + \\tfrac12 \\dot q^T s_M \\Lambda \\Lambda^T \\dot q
    - s_V \\Delta V(q)$ with $L_0 = K_0 - P_0$ of `params["nominal"]`, a scalar."""
    nominal, residual = params["nominal"], params["residual"]
    n = q.shape[0]
    s_M, s_V = _scales(residual, q.dtype)
    Lam = _lower(mlp(residual["cholesky"], _features(q)), n, q.dtype)
    dV = s_V * mlp(residual["potential"], _features(q))[0]
    L0 = kinetic_energy(nominal, q, qd) - potential_energy(nominal, q)
    return L0 + 0.5 * s_M * jnp.sum((Lam.T @ qd) ** 2) - dV


def hybrid_system(params) -> LagrangianSystem:
    """The hybrid as a `LagrangianSystem` (for `forward_dynamics`, `lagrax.control.rollout`)."""
    return LagrangianSystem(hybrid_lagrangian, params["nominal"].n_dof, params)


def predict_hybrid(params, q, qd, qdd):
    """$\\tau$ (n,) of the hybrid model by lagrax's `inverse_dynamics`."""
    return inverse_dynamics(hybrid_system(params), q, qd, qdd)


# --------------------------------------------------------------------------------------------
# Unstructured baselines
# --------------------------------------------------------------------------------------------


def mlp_torque(params, q, qd, qdd):
    """Unstructured inverse model: $\\tau = \\mathrm{MLP}(\\sin q, \\cos q, \\dot q, \\ddot q)$."""
    return mlp(params, jnp.concatenate([_features(q), qd, qdd]))


def init_forward_mlp(key, data: Dataset, *, hidden=(64, 64)) -> dict:
    """An unstructured forward model $\\ddot q = \\mathrm{MLP}(\\sin q, \\cos q, \\dot q, \\tau)$:
    `{"layers": MLP(4n -> n), "scale": (s_qd, s_tau, s_qdd)}` with the per-joint RMS of the
    training data as fixed input and output units (so the baseline is as well conditioned as
    the DeLaN)."""
    n = data.n_dof
    dtype = data.q.dtype

    def rms(x):
        return jnp.sqrt(jnp.mean(x**2, axis=0)).astype(dtype)

    return {
        "layers": init_mlp(key, (4 * n, *hidden, n), dtype=dtype),
        "scale": (rms(data.qd), rms(data.tau), rms(data.qdd)),
    }


def mlp_forward(params, q, qd, tau):
    """$\\ddot q$ (n,) of the unstructured forward model."""
    s_qd, s_tau, s_qdd = (_fixed(s) for s in params["scale"])
    x = jnp.concatenate([_features(q), qd / s_qd, tau / s_tau])
    return s_qdd * mlp(params["layers"], x)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


@functools.partial(jit, static_argnames=("predict", "steps", "frozen"))
def _train(params, inputs, target, weight, learning_rate, *, predict, steps, frozen):
    # The optimiser is built inside from traced numbers, so another learning rate or dataset
    # of the same shape reuses the compiled loop (a fresh optax schedule object would not).
    optimizer = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.01))

    def loss(params):
        # Frozen entries (a hybrid's nominal chain) get no gradient, hence no Adam update.
        if frozen:
            params = {k: _fixed(v) if k in frozen else v for k, v in params.items()}
        pred = jax.vmap(functools.partial(predict, params))(*inputs)
        return jnp.mean(jnp.sum(weight * (pred - target) ** 2, axis=1))

    def step(carry, _):
        params, state = carry
        value, grad = jax.value_and_grad(loss)(params)
        updates, state = optimizer.update(grad, state, params)
        return (optax.apply_updates(params, updates), state), value

    (params, _), history = jax.lax.scan(step, (params, optimizer.init(params)), None, length=steps)
    return params, history


def _fit(predict, params, inputs, target, steps, learning_rate, normalize, frozen):
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if normalize:
        weight = 1.0 / jnp.var(target, axis=0)
    else:
        weight = jnp.ones(target.shape[1], target.dtype)
    lr = jnp.asarray(learning_rate, target.dtype)
    return _train(
        params, inputs, target, weight, lr, predict=predict, steps=steps, frozen=tuple(frozen)
    )


def fit_torque_model(
    predict,
    params,
    dataset: Dataset,
    *,
    steps: int = 2000,
    learning_rate: float = 3e-3,
    normalize: bool = False,
    frozen=(),
):
    """Fit `predict(params, q, qd, qdd) -> tau` to a dataset: full-batch Adam on
    $\\frac1N \\sum_k \\sum_j w_j (\\hat\\tau_{kj} - \\tau_{kj})^2$ with a cosine-decayed step.

    Args:
        predict: `predict_delan`, `predict_hybrid`, `mlp_torque` or any such function
            (static: keep one object).
        params: initial weights (`init_delan`, `init_hybrid`, `init_mlp`).
        dataset: training samples.
        steps: Adam iterations.
        learning_rate: the initial step size.
        normalize: weight joint j by $w_j = 1 / \\mathrm{var}(\\tau_j)$ (the DeLaN paper's
            normalised loss) instead of 1.
        frozen: keys of a dict `params` to keep fixed (a hybrid's `"nominal"`).

    Returns:
        `(params, loss_history)`, the history (steps,) in (N m)^2 (or normalised).
    """
    inputs = (dataset.q, dataset.qd, dataset.qdd)
    return _fit(predict, params, inputs, dataset.tau, steps, learning_rate, normalize, frozen)


def fit_hybrid(params, dataset: Dataset, *, steps=2000, learning_rate=3e-3, normalize=False):
    """`fit_torque_model` of the hybrid's residual, its nominal model held fixed."""
    return fit_torque_model(
        predict_hybrid, params, dataset, steps=steps, learning_rate=learning_rate,
        normalize=normalize, frozen=("nominal",),
    )  # fmt: skip


def fit_forward_model(
    forward, params, dataset: Dataset, *, steps=2000, learning_rate=3e-3, normalize=True
):
    """Fit `forward(params, q, qd, tau) -> qdd` (`mlp_forward`) to a dataset: full-batch Adam
    on the acceleration error, joint j weighted by $1/\\mathrm{var}(\\ddot q_j)$ if `normalize`.

    Returns:
        `(params, loss_history)`.
    """
    inputs = (dataset.q, dataset.qd, dataset.tau)
    return _fit(forward, params, inputs, dataset.qdd, steps, learning_rate, normalize, ())


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def torque_mse(tau_pred, tau_true) -> jax.Array:
    """Torque mean squared error per joint, (n,), in (N m)^2:
    $\\mathrm{mean}_k (\\hat\\tau_{kj} - \\tau_{kj})^2$. Its sum over joints is the DeLaN
    paper's "torque MSE" ($\\frac1N \\sum_k |\\hat\\tau_k - \\tau_k|^2$)."""
    tau_pred, tau_true = jnp.asarray(tau_pred), jnp.asarray(tau_true)
    if tau_pred.shape != tau_true.shape or tau_true.ndim != 2:
        raise ValueError(
            f"need two (N, n) arrays of one shape, got {tau_pred.shape} and {tau_true.shape}"
        )
    return jnp.mean((tau_pred - tau_true) ** 2, axis=0)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["t", "q", "qd", "tau", "diverged"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class ModelRollout:
    """A rollout of a forward model (`simulate`).

    Attributes:
        t: (T + 1,) times, s.
        q, qd: (T + 1, n) states, from the initial one; frozen at the last finite state.
        tau: (T, n) torques applied over each cycle.
        diverged: () bool, True if a state left finite values or the bound.
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    tau: jax.Array
    diverged: jax.Array


@functools.partial(jit, static_argnames=("forward", "steps", "dt", "substeps", "bound"))
def _simulate(forward, params, controller, reference, q0, qd0, *, steps, dt, substeps, bound):
    dtype = q0.dtype
    h = dt / substeps
    state0 = None if controller is None else controller.init(q0, qd0)

    def step(carry, k):
        q, qd, cs, diverged = carry
        t = k.astype(dtype) * dt
        if controller is None:
            tau = jnp.zeros_like(q)
        else:
            tau, cs = controller(t, q, qd, reference(t), cs)
            tau = jnp.asarray(tau, dtype)

        def accel(x, u, tau):
            return forward(params, x, u, tau)

        qn, qdn = jax.lax.fori_loop(0, substeps, lambda _, s: rk4(accel, *s, tau, h), (q, qd))
        bad = diverged | ~(_accepted(qn, bound) & _accepted(qdn, bound))
        # Freeze at the last accepted state, so one diverging model of a batch stays finite.
        qn, qdn = jnp.where(bad, q, qn), jnp.where(bad, qd, qdn)
        return (qn, qdn, cs, bad), (qn, qdn, tau)

    carry = (q0, qd0, state0, jnp.zeros((), bool))
    (_, _, _, diverged), (q, qd, tau) = jax.lax.scan(
        step, carry, jnp.arange(steps, dtype=jnp.int32)
    )
    t = jnp.arange(steps + 1, dtype=dtype) * dt
    return ModelRollout(
        t, jnp.concatenate([q0[None], q]), jnp.concatenate([qd0[None], qd]), tau, diverged
    )


def simulate(
    forward,
    params,
    q0,
    qd0=None,
    *,
    steps: int,
    dt: float,
    controller=None,
    reference=None,
    substeps: int = 1,
    bound: float = 1e4,
) -> ModelRollout:
    """Roll out any forward model $\\ddot q = f(\\theta, q, \\dot q, \\tau)$ with classic RK4,
    the torque held over each control cycle; free ($\\tau = 0$) without a controller.

    The same loop for every model, so a learned Lagrangian, the unstructured baseline and the
    true plant are compared under identical numerics: `simulate(forward_dynamics, arm, ...)`,
    `simulate(forward_dynamics, delan_system(params, 2), ...)`, `simulate(mlp_forward, w, ...)`.
    (Lagrangian models also run in `lagrax.control.rollout`, integrator "rk4", to the same
    numbers.)

    Args:
        forward: `forward(params, q, qd, tau) -> qdd` (static: keep one function object).
        params: its first argument (a system or network weights; a pytree).
        q0, qd0: (n,) initial state (qd0 defaults to rest).
        steps: control cycles T (static).
        dt: control cycle, s (static).
        controller: None (free motion), or a lagrax controller (`PID`, `ComputedTorque`):
            `init(q0, qd0)` and `controller(t, q, qd, ref, state) -> (tau, state)`.
        reference: the controller's reference (anything `lagrax.control.as_reference` takes).
        substeps: RK4 steps per cycle (static).
        bound: largest accepted $|q_i|$, $|\\dot q_i|$ before the rollout is flagged diverged.

    Returns:
        A `ModelRollout`.
    """
    q0 = jnp.asarray(q0)
    qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, q0.dtype)
    if q0.ndim != 1 or qd0.shape != q0.shape:
        raise ValueError(f"q0 and qd0 must be (n,) vectors, got {q0.shape} and {qd0.shape}")
    if steps < 1 or substeps < 1:
        raise ValueError(f"steps and substeps must be >= 1, got {steps} and {substeps}")
    if controller is not None:
        if reference is None:
            raise ValueError("a controller needs a reference (a setpoint array or ref(t))")
        reference = as_reference(reference)
    return _simulate(
        forward, params, controller, reference, q0, qd0,
        steps=steps, dt=float(dt), substeps=substeps, bound=float(bound),
    )  # fmt: skip


@jit
def _energies(system, q, qd):
    def one(q, qd):
        return kinetic_energy(system, q, qd) + potential_energy(system, q)

    return jax.vmap(one)(q, qd)


def energy_drift(system, q, qd) -> jax.Array:
    """The true energy along a trajectory relative to its start, (T + 1,), J:
    $E(q_k, \\dot q_k) - E(q_0, \\dot q_0)$ with $E = K + P$ of `system` (the true plant).

    For a free rollout of a model of that plant, this measures how far the model's motion
    breaks the plant's energy conservation (a learned Lagrangian conserves its own learned
    energy exactly, up to the integrator; an unstructured network conserves nothing).

    Args:
        system: the true plant, a `Chain` or `LagrangianSystem`.
        q, qd: (T + 1, n) trajectory (a `ModelRollout`'s q and qd).
    """
    E = _energies(system, jnp.asarray(q), jnp.asarray(qd))
    return E - E[0]


def rollout_drift(q_model, q_true) -> jax.Array:
    """Distance between a model's rollout and the true one, $|q_k - q^{true}_k|$, (T + 1,),
    rad: both simulated from the same initial state under the same controller and reference."""
    q_model, q_true = jnp.asarray(q_model), jnp.asarray(q_true)
    if q_model.shape != q_true.shape or q_true.ndim != 2:
        raise ValueError(
            f"need two (T + 1, n) trajectories of one shape, got {q_model.shape}, {q_true.shape}"
        )
    return jnp.linalg.norm(q_model - q_true, axis=1)
