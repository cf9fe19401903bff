"""Identification data: samples of (q, qd, qdd, tau), exciting trajectories, noise, differentiation.

A `Dataset` holds N samples of a robot's motion, each a state $(q, \\dot q, \\ddot q)$ and the
generalised force $\\tau$ that produced it, every field (N, n). It comes

- from arrays (`make_dataset`) or a `.npz` file (`load_dataset`, `save_dataset`);
- from lagrax itself (`from_inverse_dynamics`: $\\tau = M\\ddot q + h$ along a trajectory);
- from MJX playing the real robot (`from_mjx`: a PD loop tracking a trajectory in `mjx_rollout`);
- from measured positions alone (`from_trajectory`), with $\\dot q$, $\\ddot q$ by numerical
  differentiation (`differentiate`: central differences or a Savitzky-Golay filter).

Exciting trajectories are the finite Fourier series of identification practice (Swevers et
al. 1997), one per joint, with seeded random coefficients (`exciting_trajectory`):

$q_j(t) = q_{0,j} + \\sum_{k=1}^{K} \\frac{a_{jk}}{\\omega_f k} \\sin(\\omega_f k t)
- \\frac{b_{jk}}{\\omega_f k} \\cos(\\omega_f k t)$,

periodic with period $2\\pi/\\omega_f$, so a whole number of periods averages noise evenly.
"""

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from lagrax.control import ReferenceValue
from lagrax.dynamics import Chain, LagrangianSystem, inverse_dynamics, mjx_rollout
from lagrax.dynamics._checks import concrete
from lagrax.dynamics._compile import jit
from lagrax.dynamics.mjx import _check_mjx_model

__all__ = [
    "Dataset",
    "Excitation",
    "add_noise",
    "concatenate",
    "differentiate",
    "exciting_trajectory",
    "from_inverse_dynamics",
    "from_mjx",
    "from_trajectory",
    "load_dataset",
    "make_dataset",
    "save_dataset",
]

_FIELDS = ("q", "qd", "qdd", "tau")


@functools.partial(jax.tree_util.register_dataclass, data_fields=list(_FIELDS), meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Dataset:
    """N samples of motion and the forces behind it (a pytree; build with `make_dataset`).

    Attributes:
        q: (N, n) joint positions, rad or m.
        qd: (N, n) joint velocities.
        qdd: (N, n) joint accelerations.
        tau: (N, n) generalised forces, N m or N.
    """

    q: jax.Array
    qd: jax.Array
    qdd: jax.Array
    tau: jax.Array

    @property
    def n_samples(self) -> int:
        return self.q.shape[0]

    @property
    def n_dof(self) -> int:
        return self.q.shape[1]

    def __getitem__(self, index) -> "Dataset":
        """Rows of every field: `ds[::10]`, `ds[:500]`, `ds[mask]`."""
        return Dataset(*(getattr(self, f)[index] for f in _FIELDS))


def make_dataset(q, qd, qdd, tau, *, dtype=None) -> Dataset:
    """Build and check a `Dataset` from four (N, n) arrays.

    Args:
        q, qd, qdd, tau: (N, n) arrays, one row per sample.
        dtype: floating dtype of the fields (default: the inputs' common floating dtype).

    Raises:
        ValueError: if the arrays are not 2-D, their shapes differ, or a value is not finite.
    """
    arrays = [jnp.asarray(x) for x in (q, qd, qdd, tau)]
    if dtype is None:
        dtype = jnp.result_type(*arrays, float)
    arrays = [x.astype(dtype) for x in arrays]
    shape = arrays[0].shape
    for name, x in zip(_FIELDS, arrays, strict=True):
        if x.ndim != 2:
            raise ValueError(f"Dataset.{name} must be (N, n): one row per sample, got {x.shape}")
        if x.shape != shape:
            raise ValueError(f"Dataset.{name} has shape {x.shape}; expected {shape} like q")
        if concrete(x) and not bool(jnp.all(jnp.isfinite(x))):
            raise ValueError(f"Dataset.{name} has non-finite entries; drop those samples first")
    return Dataset(*arrays)


def concatenate(datasets) -> Dataset:
    """Join datasets of the same n along the sample axis."""
    datasets = list(datasets)
    if not datasets:
        raise ValueError("concatenate needs at least one Dataset")
    return make_dataset(
        *(jnp.concatenate([getattr(d, f) for d in datasets], axis=0) for f in _FIELDS)
    )


def save_dataset(path, dataset: Dataset) -> None:
    """Write a dataset to a `.npz` file with arrays q, qd, qdd, tau."""
    np.savez(path, **{f: np.asarray(getattr(dataset, f)) for f in _FIELDS})


def load_dataset(path, *, dt=None, method: str = "savgol", window: int = 21, order: int = 3):
    """Read a `.npz` file: either q, qd, qdd, tau (N, n), or q and tau with t (N,) or `dt`.

    When qd and qdd are missing they are computed from q by `differentiate` (the edges that the
    filter cannot reach are dropped, from tau too).

    Raises:
        ValueError: if the file lacks q or tau, or has neither qd/qdd nor a time base.
    """
    if not os.path.exists(path):
        raise ValueError(f"no dataset file at {path!r}")
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    missing = [k for k in ("q", "tau") if k not in data]
    if missing:
        raise ValueError(f"{path}: a dataset file needs arrays q and tau; missing {missing}")
    if "qd" in data and "qdd" in data:
        return make_dataset(data["q"], data["qd"], data["qdd"], data["tau"])
    if dt is None:
        if "t" not in data:
            raise ValueError(
                f"{path}: without qd and qdd, give the sample times as array t or pass dt"
            )
        dt = float(np.mean(np.diff(data["t"])))
    return from_trajectory(data["q"], data["tau"], dt=dt, method=method, window=window, order=order)


# --------------------------------------------------------------------------------------------
# Exciting trajectories
# --------------------------------------------------------------------------------------------


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["a", "b", "offset", "frequency"], meta_fields=[]
)
@dataclasses.dataclass(frozen=True)
class Excitation:
    """A finite Fourier series per joint; a reference (`ref(t) -> ReferenceValue`).

    $\\dot q_j = \\sum_k a_{jk} \\cos(\\omega_f k t) + b_{jk} \\sin(\\omega_f k t)$, and
    $q_j$, $\\ddot q_j$ its integral (plus `offset`) and derivative.

    Attributes:
        a, b: (n, K) velocity amplitudes of harmonic k = 1..K, rad/s.
        offset: (n,) $q_0$.
        frequency: () base frequency $f = \\omega_f / 2\\pi$, Hz.
    """

    a: jax.Array
    b: jax.Array
    offset: jax.Array
    frequency: jax.Array

    @property
    def n_dof(self) -> int:
        return self.a.shape[0]

    @property
    def period(self) -> float:
        return 1.0 / float(self.frequency)

    def __call__(self, t) -> ReferenceValue:
        w = 2.0 * jnp.pi * self.frequency * jnp.arange(1, self.a.shape[1] + 1, dtype=self.a.dtype)
        s, c = jnp.sin(w * t), jnp.cos(w * t)
        q = self.offset + jnp.sum((self.a * s - self.b * c) / w, axis=1)
        qd = jnp.sum(self.a * c + self.b * s, axis=1)
        qdd = jnp.sum(w * (self.b * c - self.a * s), axis=1)
        return ReferenceValue(q, qd, qdd)


def exciting_trajectory(
    n_dof: int,
    *,
    seed: int = 0,
    harmonics: int = 5,
    frequency: float = 0.2,
    amplitude: float = 1.0,
    offset=None,
    dtype=None,
) -> Excitation:
    """A seeded random Fourier-series excitation for every joint.

    Coefficients are drawn normal and scaled so that each joint's position swing
    $\\max_t |q_j - q_{0,j}|$ is about `amplitude` (the bound
    $\\sum_k \\sqrt{a_{jk}^2 + b_{jk}^2}/(\\omega_f k)$ is set to it, so it is never exceeded).

    Args:
        n_dof: number of joints n.
        seed: seed of the numpy generator (the same seed gives the same trajectory).
        harmonics: number of harmonics K.
        frequency: base frequency f, Hz (period 1/f).
        amplitude: bound on each joint's swing about the offset, rad or m.
        offset: (n,) centre $q_0$ (default 0).
        dtype: floating dtype (default float64 under x64).

    Raises:
        ValueError: for n_dof < 1, harmonics < 1, or a non-positive frequency or amplitude.
    """
    if n_dof < 1 or harmonics < 1:
        raise ValueError(f"need n_dof >= 1 and harmonics >= 1, got {n_dof} and {harmonics}")
    if frequency <= 0 or amplitude <= 0:
        raise ValueError(
            f"frequency and amplitude must be positive, got {frequency} Hz and {amplitude}"
        )
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64 if dtype is None else dtype)
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(2, n_dof, harmonics))
    w = 2.0 * np.pi * frequency * np.arange(1, harmonics + 1)
    swing = np.sum(np.hypot(a, b) / w, axis=1, keepdims=True)
    a, b = a * amplitude / swing, b * amplitude / swing
    offset = np.zeros(n_dof) if offset is None else np.broadcast_to(offset, (n_dof,))
    return Excitation(
        jnp.asarray(a, dtype),
        jnp.asarray(b, dtype),
        jnp.asarray(offset, dtype),
        jnp.asarray(frequency, dtype),
    )


def _times(duration: float, dt: float, dtype):
    steps = int(round(duration / dt))
    if steps < 1:
        raise ValueError(f"duration {duration} s is shorter than one step of {dt} s")
    return steps, jnp.arange(steps, dtype=dtype) * dt


# --------------------------------------------------------------------------------------------
# Simulated data
# --------------------------------------------------------------------------------------------


CHUNK = 256


def chunked(fn, *arrays, chunk: int = CHUNK):
    """`fn(*arrays)` for a jitted, row-wise `fn`, evaluated on blocks of `chunk` rows (the last
    zero-padded) and concatenated.

    Every dataset length then reuses one compiled block: compile time, not run time, dominates
    identification on a CPU, and a jitted function recompiles for every new number of samples.
    """
    N = arrays[0].shape[0]
    outs = []
    for start in range(0, N, chunk):
        block = [x[start : start + chunk] for x in arrays]
        rows = block[0].shape[0]
        if rows < chunk:
            block = [jnp.pad(x, [(0, chunk - rows)] + [(0, 0)] * (x.ndim - 1)) for x in block]
        out = fn(*block)
        outs.append(jax.tree_util.tree_map(lambda y, rows=rows: y[:rows], out))
    return jax.tree_util.tree_map(lambda *ys: jnp.concatenate(ys, axis=0), *outs)


@jit
def _inverse_dynamics_samples(system, excitation, t):
    ref = jax.vmap(excitation)(t)
    tau = jax.vmap(functools.partial(inverse_dynamics, system))(ref.q, ref.qd, ref.qdd)
    return ref.q, ref.qd, ref.qdd, tau


def from_inverse_dynamics(
    system, excitation: Excitation, *, duration: float, dt: float = 1e-3, friction=None
) -> Dataset:
    """Samples along an excitation with exact torques from lagrax's inverse dynamics.

    $\\tau_k = M(q_k) \\ddot q_k + h(q_k, \\dot q_k)\\ [+ \\tau_f(\\dot q_k)]$ at
    $t_k = k\\,\\Delta t$, with $(q, \\dot q, \\ddot q)$ the excitation's closed form.

    Args:
        system: the true plant, a `Chain` or `LagrangianSystem` of n DoF.
        excitation: an `Excitation` (or any reference) of n joints.
        duration: length of the record, s; `round(duration / dt)` samples.
        dt: sample interval, s.
        friction: optional `lagrax.optimize.Friction` added to the torques.

    Raises:
        ValueError: if the excitation's n differs from the system's.
    """
    if not isinstance(system, Chain | LagrangianSystem):
        raise ValueError(f"expected a Chain or LagrangianSystem, got {type(system).__name__}")
    if excitation.n_dof != system.n_dof:
        raise ValueError(
            f"excitation has {excitation.n_dof} joints but the system has {system.n_dof}"
        )
    _, t = _times(duration, dt, excitation.a.dtype)
    q, qd, qdd, tau = chunked(functools.partial(_inverse_dynamics_samples, system, excitation), t)
    if friction is not None:
        from lagrax.optimize.identify import friction_torque

        tau = tau + jax.vmap(functools.partial(friction_torque, friction))(qd)
    return make_dataset(q, qd, qdd, tau)


def _tracking_controller(t, q, qd, state):
    """PD tracking of an excitation plus an optional computed-torque feedforward,
    $\\tau = \\hat M \\ddot q_r + \\hat h(q_r, \\dot q_r) + K_p (q_r - q)
    + K_d (\\dot q_r - \\dot q)$.

    Module level with everything it needs in `state`, so every call of `from_mjx` for one model
    structure reuses the compiled MJX rollout (the controller is a static argument there).
    """
    excitation, kp, kd, nominal = state
    ref = excitation(t)
    tau = kp * (ref.q - q) + kd * (ref.qd - qd)
    if nominal is not None:
        tau = tau + inverse_dynamics(nominal, ref.q, ref.qd, ref.qdd)
    return tau, state


def from_mjx(
    mjx_model,
    excitation: Excitation,
    *,
    duration: float,
    dt: float = 1e-3,
    kp=100.0,
    kd=10.0,
    feedforward: Chain | None = None,
    torques=None,
) -> tuple[Dataset, object]:
    """Data from MJX as the real robot: a PD loop tracking the excitation, or given torques.

    MJX's semi-implicit Euler makes $\\dot q_{k+1} = \\dot q_k + \\Delta t\\, \\ddot q_k$ with
    $\\ddot q_k = M^{-1}(\\tau_k - h)$ at the state at the start of step k, so the forward
    difference of the recorded velocities is that step's acceleration (to rounding): the
    samples $(q_k, \\dot q_k, (\\dot q_{k+1} - \\dot q_k)/\\Delta t, \\tau_k)$ satisfy MJX's own
    equations of motion, k = 0..T-1. (A real robot measures only q: see `from_trajectory`.)

    Args:
        mjx_model: an `mjx.Model` (`lagrax.dynamics.mjx_model(...)[1]`); its armature and damping
            should be 0 for the identified model to be a rigid-body chain.
        excitation: the trajectory to track; the rollout starts on it at t = 0.
        duration, dt: record length and MJX step, s.
        kp, kd: () or (n,) PD gains of the tracking loop. The loop is explicit in MJX's Euler
            step: keep $\\Delta t\\, k_d / \\lambda_{min}(M) \\lesssim 1$ or it diverges
            (planar_3link has $\\lambda_{min}(M) \\approx 0.007$ kg m^2, so kd = 10 at 1 kHz is
            the limit).
        feedforward: a nominal `Chain` whose inverse dynamics along the excitation is added
            (computed-torque feedforward, for tight tracking); default none.
        torques: (T, n) open-loop torques instead of the loop.

    Returns:
        `(dataset, rollout)`: the T samples and MJX's `MjxRollout`.

    Raises:
        ValueError: if the excitation's n differs from the model's, or the rollout diverged.
        TypeError: if mjx_model is not an `mjx.Model`.
    """
    _check_mjx_model(mjx_model)
    n = mjx_model.nv
    if excitation.n_dof != n:
        raise ValueError(f"excitation has {excitation.n_dof} joints but the model has {n}")
    steps, _ = _times(duration, dt, excitation.a.dtype)
    start = excitation(jnp.zeros((), excitation.a.dtype))
    if torques is not None:
        out = mjx_rollout(mjx_model, start.q, start.qd, dt=dt, steps=steps, torques=torques)
    else:
        dtype = excitation.a.dtype
        gains = (jnp.broadcast_to(jnp.asarray(k, dtype), (n,)) for k in (kp, kd))
        out = mjx_rollout(
            mjx_model,
            start.q,
            start.qd,
            dt=dt,
            steps=steps,
            controller=_tracking_controller,
            controller_state=(excitation, *gains, feedforward),
        )
    if not bool(out.finite):
        raise ValueError("the MJX rollout diverged; lower the excitation amplitude or the gains")
    qdd = jnp.diff(out.qd, axis=0) / dt
    return make_dataset(out.q[:-1], out.qd[:-1], qdd, out.tau), out


# --------------------------------------------------------------------------------------------
# Noise and numerical differentiation
# --------------------------------------------------------------------------------------------


def add_noise(dataset: Dataset, key, *, q=0.0, qd=0.0, qdd=0.0, tau=0.0) -> Dataset:
    """Independent zero-mean Gaussian noise of the given standard deviations on each field.

    Args:
        dataset: the clean samples.
        key: a `jax.random` key.
        q, qd, qdd, tau: () or (n,) standard deviations (0 leaves the field unchanged).
    """
    keys = jax.random.split(key, 4)
    fields = {}
    for k, name, std in zip(keys, _FIELDS, (q, qd, qdd, tau), strict=True):
        x = getattr(dataset, name)
        fields[name] = x + jnp.asarray(std, x.dtype) * jax.random.normal(k, x.shape, x.dtype)
    return Dataset(**fields)


def _savgol_coefficients(window: int, order: int, dt: float):
    """Rows 0, 1, 2: the least-squares polynomial's value, slope and curvature at the window's
    centre, as weights on the window's samples."""
    half = window // 2
    x = np.arange(-half, half + 1) * dt
    V = np.vander(x, order + 1, increasing=True)  # columns 1, x, x^2, ...
    P = np.linalg.pinv(V)  # polynomial coefficients c = P y
    return P[0], P[1], 2.0 * P[2]


def differentiate(q, dt: float, *, method: str = "savgol", window: int = 21, order: int = 3):
    """Velocities and accelerations of sampled positions.

    - "central": $\\dot q_k = (q_{k+1} - q_{k-1}) / 2\\Delta t$,
      $\\ddot q_k = (q_{k+1} - 2 q_k + q_{k-1}) / \\Delta t^2$ (exact for quadratics; noise on q
      is amplified by $1/\\Delta t^2$ in $\\ddot q$).
    - "savgol": a Savitzky-Golay filter: fit a polynomial of degree `order` by least squares to
      `window` samples centred on k and take its value, slope and curvature at k (smooths as it
      differentiates; the window trades noise against lag-free bias).

    Args:
        q: (N, n) positions sampled every dt seconds.
        dt: sample interval, s.
        method: "central" or "savgol".
        window: odd window length (savgol).
        order: polynomial degree, 2 <= order < window (savgol).

    Returns:
        `(q, qd, qdd, valid)`: (N', n) arrays for the samples the stencil reaches and the slice
        of the input rows they belong to (N' = N - 2 for central, N - window + 1 for savgol).

    Raises:
        ValueError: for an unknown method, an even or too short window, or too few samples.
    """
    q = jnp.asarray(q)
    if q.ndim != 2:
        raise ValueError(f"q must be (N, n), got shape {q.shape}")
    if method == "central":
        if q.shape[0] < 3:
            raise ValueError(f"central differences need at least 3 samples, got {q.shape[0]}")
        qd = (q[2:] - q[:-2]) / (2.0 * dt)
        qdd = (q[2:] - 2.0 * q[1:-1] + q[:-2]) / dt**2
        return q[1:-1], qd, qdd, slice(1, q.shape[0] - 1)
    if method != "savgol":
        raise ValueError(f"method must be 'central' or 'savgol', got {method!r}")
    if window % 2 != 1 or not 2 <= order < window:
        raise ValueError(
            f"savgol needs an odd window and 2 <= order < window, got window={window}, "
            f"order={order}"
        )
    if q.shape[0] < window:
        raise ValueError(f"savgol with window {window} needs >= {window} samples, got {q.shape[0]}")
    half = window // 2
    coef = [jnp.asarray(c, q.dtype) for c in _savgol_coefficients(window, order, dt)]
    idx = jnp.arange(q.shape[0] - 2 * half)[:, None] + jnp.arange(window)[None, :]
    windows = q[idx]  # (N', window, n)
    q_s, qd, qdd = (jnp.einsum("w,kwn->kn", c, windows) for c in coef)
    return q_s, qd, qdd, slice(half, q.shape[0] - half)


def from_trajectory(
    q, tau, *, dt: float, method: str = "savgol", window: int = 21, order: int = 3
) -> Dataset:
    """Samples from positions and torques alone, differentiating q numerically.

    Args:
        q: (N, n) measured positions, sampled every dt.
        tau: (N, n) the torques applied at the same instants.
        dt: sample interval, s.
        method, window, order: see `differentiate`.

    Returns:
        A `Dataset` of the N' samples the differentiator reaches (tau trimmed to match).
    """
    q, tau = jnp.asarray(q), jnp.asarray(tau)
    if tau.shape != q.shape:
        raise ValueError(f"tau must match q's shape {q.shape}, got {tau.shape}")
    q_s, qd, qdd, valid = differentiate(q, dt, method=method, window=window, order=order)
    return make_dataset(q_s, qd, qdd, tau[valid])
