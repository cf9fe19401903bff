"""A learned Lagrangian in the manner of Deep Lagrangian Networks (Lutter, Ritter and Peters 2019).

The network gives the Lagrangian, not the torques:

$L(q, \\dot q) = \\tfrac12 \\dot q^T M(q) \\dot q - V(q)$,
$M(q) = \\Lambda(q) \\Lambda(q)^T + \\epsilon I$,

with $\\Lambda$ lower triangular, its diagonal made positive by a softplus, from one MLP of the
joint angles' $(\\sin q, \\cos q)$, and the potential V from a second MLP. M is then symmetric
positive definite for every q and every weight, and lagrax's `inverse_dynamics` turns the
Lagrangian into $\\tau = M \\ddot q + C \\dot q + G$ by autodiff (`delan_system` wraps it as a
`LagrangianSystem`), so training on torques fits M, C and G at once and any rollout conserves
the learned energy $\\tfrac12 \\dot q^T M \\dot q + V$ at zero torque.

For comparison, `mlp_torque` is an unstructured network of the same inputs predicting $\\tau$
from $(\\sin q, \\cos q, \\dot q, \\ddot q)$ directly. Both train with `fit_torque_model` (optax
Adam on the torque MSE). Networks are plain JAX: a list of (W, b) layers with tanh.
"""

import functools

import jax
import jax.numpy as jnp
import optax

from lagrax.dynamics import LagrangianSystem, inverse_dynamics
from lagrax.optimize.data import Dataset

__all__ = [
    "DELAN_EPS",
    "delan_lagrangian",
    "delan_system",
    "fit_torque_model",
    "init_delan",
    "init_mlp",
    "mlp",
    "mlp_torque",
    "predict_delan",
]

DELAN_EPS = 1e-3  # the eps I added to M: a floor on its eigenvalues, kg m^2


def init_mlp(key, sizes, *, dtype=None):
    """Weights of an MLP with layer sizes `sizes` (input first), Glorot-uniform, zero biases."""
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64 if dtype is None else dtype)
    layers = []
    keys = jax.random.split(key, len(sizes) - 1)
    for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=True):
        limit = jnp.sqrt(6.0 / (a + b))
        layers.append((jax.random.uniform(k, (a, b), dtype, -limit, limit), jnp.zeros(b, dtype)))
    return layers


def mlp(layers, x):
    """tanh hidden layers, linear output: (d_in,) -> (d_out,)."""
    for W, b in layers[:-1]:
        x = jnp.tanh(x @ W + b)
    W, b = layers[-1]
    return x @ W + b


def _features(q):
    return jnp.concatenate([jnp.sin(q), jnp.cos(q)])


def init_delan(key, n_dof: int, *, hidden=(64, 64), dtype=None) -> dict:
    """Weights of a DeLaN: `{"cholesky": MLP(2n -> n(n+1)/2), "potential": MLP(2n -> 1)}`."""
    if n_dof < 1:
        raise ValueError(f"n_dof must be >= 1, got {n_dof}")
    k1, k2 = jax.random.split(key)
    n_chol = n_dof * (n_dof + 1) // 2
    return {
        "cholesky": init_mlp(k1, (2 * n_dof, *hidden, n_chol), dtype=dtype),
        "potential": init_mlp(k2, (2 * n_dof, *hidden, 1), dtype=dtype),
    }


def _mass_matrix(params, q):
    n = q.shape[0]
    out = mlp(params["cholesky"], _features(q))
    rows, cols = jnp.tril_indices(n)
    Lam = jnp.zeros((n, n), q.dtype).at[rows, cols].set(out)
    Lam = Lam - jnp.diag(jnp.diag(Lam)) + jnp.diag(jax.nn.softplus(jnp.diag(Lam)))
    return Lam @ Lam.T + DELAN_EPS * jnp.eye(n, dtype=q.dtype)


def delan_lagrangian(q, qd, params):
    """$L = \\tfrac12 \\dot q^T (\\Lambda \\Lambda^T + \\epsilon I) \\dot q - V(q)$, a scalar."""
    return 0.5 * qd @ _mass_matrix(params, q) @ qd - mlp(params["potential"], _features(q))[0]


def delan_system(params, n_dof: int) -> LagrangianSystem:
    """The DeLaN as a `LagrangianSystem` (one module-level Lagrangian: no recompiles)."""
    return LagrangianSystem(delan_lagrangian, n_dof, params)


def predict_delan(params, q, qd, qdd):
    """$\\tau$ (n,) of the learned Lagrangian by lagrax's `inverse_dynamics`."""
    return inverse_dynamics(delan_system(params, q.shape[0]), q, qd, qdd)


def mlp_torque(params, q, qd, qdd):
    """Unstructured baseline: $\\tau = \\mathrm{MLP}(\\sin q, \\cos q, \\dot q, \\ddot q)$."""
    return mlp(params, jnp.concatenate([_features(q), qd, qdd]))


@functools.partial(jax.jit, static_argnames=("predict", "steps", "optimizer"))
def _train(params, q, qd, qdd, tau, *, predict, steps, optimizer):
    def loss(params):
        pred = jax.vmap(functools.partial(predict, params))(q, qd, qdd)
        return jnp.mean(jnp.sum((pred - tau) ** 2, axis=1))

    def step(carry, _):
        params, state = carry
        value, grad = jax.value_and_grad(loss)(params)
        updates, state = optimizer.update(grad, state, params)
        return (optax.apply_updates(params, updates), state), value

    (params, _), history = jax.lax.scan(step, (params, optimizer.init(params)), None, length=steps)
    return params, history


def fit_torque_model(
    predict, params, dataset: Dataset, *, steps: int = 2000, learning_rate: float = 3e-3
):
    """Fit `predict(params, q, qd, qdd) -> tau` to a dataset: full-batch Adam on
    $\\frac1N \\sum_k |\\hat\\tau_k - \\tau_k|^2$ with a cosine-decayed step size.

    Args:
        predict: `predict_delan`, `mlp_torque` or any such function (static: keep one object).
        params: initial weights (`init_delan`, `init_mlp`).
        dataset: training samples.
        steps: Adam iterations.
        learning_rate: the initial step size.

    Returns:
        `(params, loss_history)`.
    """
    optimizer = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.01))
    return _train(
        params, dataset.q, dataset.qd, dataset.qdd, dataset.tau,
        predict=predict, steps=steps, optimizer=optimizer,
    )  # fmt: skip
