"""Identification of a serial chain's inertial parameters (and joint friction) from data.

Standard inertial parameters. Per link i, in its own frame,
$\\pi_i = (m, m c_x, m c_y, m c_z, I_{xx}, I_{xy}, I_{xz}, I_{yy}, I_{yz}, I_{zz}) \\in
\\mathbb{R}^{10}$, with $I = I_c + m(|c|^2 E - c c^T)$ the rotational inertia about the link
frame's origin. The kinetic and potential energies, and so $\\tau$, are linear in
$\\pi = (\\pi_1, \\dots, \\pi_n)$ (Atkeson, An and Hollerbach 1986):

$\\tau = Y(q, \\dot q, \\ddot q)\\, \\pi$,

and lagrax gets the regressor Y exactly as the Jacobian of `inverse_dynamics` with respect to
$\\pi$ (`regressor`; Jacobian of a linear map, so the same at every $\\pi$).

Friction. A `Chain` carries joint friction, $\\tau_f = f_v \\odot \\dot q + f_c \\odot
\\mathrm{sgn}(\\dot q)$ (`Chain.viscous`, `Chain.coulomb`, the law
`lagrax.dynamics.friction_law`), which `inverse_dynamics` adds: $\\tau = Y \\pi + \\tau_f$.
With `friction=True` the vector gains $(f_v, f_c)$ per joint, $\\pi = (\\pi_1, \\dots, \\pi_n,
f_v, f_c)$ (12 n), still linear, with the Jacobian of that same law as the extra columns; the
fitted coefficients go back into the chain (`with_inertial_parameters`,
`ConsistentFit.chain`), so the identified friction is the friction that `forward_dynamics` and
the rollouts then simulate. With `friction=False` the chain's own friction is taken as known:
it is subtracted from the measured torques before the fit (and added back by
`predict_torque`); for the default zero friction nothing changes.

Identifiability. Stacked over samples, $W \\pi = T$ with W (N n, p). Its rank r is usually
below p: some parameters never act on the joints (a base link's mass) or only in combination.
QR with column pivoting, $W P = Q R$, gives r independent columns and the base parameters
$\\pi_b = \\pi_1 + R_{11}^{-1} R_{12} \\pi_2 = K \\pi$ (Gautier 1990), which least squares
determines uniquely (`identifiability`, `least_squares`).

Physical consistency. Least squares can return a link with negative mass or an inertia that
no body has. A body is physical exactly when its pseudo-inertia
$J = \\begin{bmatrix} \\tfrac12 \\mathrm{tr}(I) E - I & m c \\\\ m c^T & m \\end{bmatrix}$
is positive definite (Wensing, Kim and Slotine 2017): m > 0, $I_c \\succ 0$ and the triangle
inequality. `fit_consistent` writes $J = U U^T$ with U upper triangular with an exponentiated
diagonal (the log-Cholesky parameterisation of Rucker and Wensing 2022), so every iterate is
physical, and minimises the torque loss with optax.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.linalg

from lagrax.dynamics import Chain, friction_law, inverse_dynamics, joint_friction, make_chain
from lagrax.dynamics._compile import jit
from lagrax.optimize.data import Dataset, chunked

__all__ = [
    "LINK_PARAMETERS",
    "ConsistentFit",
    "Friction",
    "Identifiability",
    "LeastSquares",
    "fit_consistent",
    "friction_torque",
    "identifiability",
    "inertial_parameters",
    "is_physical",
    "least_squares",
    "parameter_names",
    "predict_torque",
    "pseudo_inertia",
    "regressor",
    "stacked_regressor",
    "torque_nmse",
    "with_inertial_parameters",
]

LINK_PARAMETERS = ("m", "mc_x", "mc_y", "mc_z", "I_xx", "I_xy", "I_xz", "I_yy", "I_yz", "I_zz")
_SYM = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # the 6 unique entries of I, in order


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["viscous", "coulomb"], meta_fields=[]
)
@dataclasses.dataclass(frozen=True)
class Friction:
    """Joint friction coefficients $f_v$, $f_c$ (the law: `friction_torque`).

    The values of a `Chain`'s `viscous` and `coulomb` fields, as `fit_consistent` reports them
    (`ConsistentFit.chain` carries the same numbers) and as `from_inverse_dynamics(...,
    friction=...)` adds them to a frictionless system's torques.

    Attributes:
        viscous: (n,) $f_v \\ge 0$, N m s/rad.
        coulomb: (n,) $f_c \\ge 0$, N m.
    """

    viscous: jax.Array
    coulomb: jax.Array


def friction_torque(friction: Friction, qd) -> jax.Array:
    """$\\tau_f = f_v \\odot \\dot q + f_c \\odot \\mathrm{sgn}(\\dot q)$, shape (n,): the chain's
    law (`lagrax.dynamics.friction_law`, exact sign) for the coefficients of `friction`."""
    return friction_law(friction.viscous, friction.coulomb, qd)


def _check_chain(chain):
    if not isinstance(chain, Chain):
        raise ValueError(f"identification needs a lagrax.dynamics.Chain, got {type(chain)}")


def parameter_names(chain: Chain, *, friction: bool = False) -> tuple[str, ...]:
    """Names of the entries of $\\pi$: "link2.mc_x", ..., then "joint1.fv", "joint1.fc", ...

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> parameter_names(planar_two_link())[:3]
        ('link1.m', 'link1.mc_x', 'link1.mc_y')
    """
    _check_chain(chain)
    names = [f"{link}.{p}" for link in chain.names for p in LINK_PARAMETERS]
    if friction:
        names += [f"{link}.fv" for link in chain.names] + [f"{link}.fc" for link in chain.names]
    return tuple(names)


def _link_vector(m, com, inertia_c):
    """$\\pi_i$ (10,) from m, c (3,) and the inertia about the COM (3, 3)."""
    h = m * com
    inertia_o = inertia_c + m * (
        jnp.dot(com, com) * jnp.eye(3, dtype=com.dtype) - jnp.outer(com, com)
    )
    return jnp.concatenate([m[None], h, jnp.stack([inertia_o[i, j] for i, j in _SYM])])


def _link_fields(pi):
    """m, c, I_c from $\\pi_i$ (10,): the inverse of `_link_vector` (needs m != 0)."""
    m, h = pi[0], pi[1:4]
    I = jnp.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])
    inertia_o = pi[4:][I]
    com = h / m
    inertia_c = inertia_o - m * (
        jnp.dot(com, com) * jnp.eye(3, dtype=pi.dtype) - jnp.outer(com, com)
    )
    return m, com, inertia_c


def inertial_parameters(chain: Chain, *, friction: bool = False) -> jax.Array:
    """The chain's standard inertial parameters $\\pi$, shape (10 n,) (module docstring), or
    (12 n,) with its friction coefficients $(f_v, f_c)$ appended if `friction`.

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> pi = inertial_parameters(planar_two_link(m1=2.0))  # point mass at the frame origin
        >>> print(pi[:4])
        [2. 0. 0. 0.]
    """
    _check_chain(chain)
    pi = jax.vmap(_link_vector)(chain.mass, chain.com, chain.inertia).reshape(-1)
    return jnp.concatenate([pi, chain.viscous, chain.coulomb]) if friction else pi


def with_inertial_parameters(chain: Chain, pi, *, validate: bool = False) -> Chain:
    """The chain with its masses, COMs and inertias replaced by those of $\\pi$ (10 n,), and
    also its friction coefficients for a (12 n,) $\\pi$ (`friction=True` layout).

    Traceable (for `jax.jacfwd`); no physical check unless `validate` (then through
    `make_chain`, which raises for a non-physical $\\pi$ or negative friction). Every mass
    must be non-zero.
    """
    _check_chain(chain)
    pi = jnp.asarray(pi)
    n = chain.n_dof
    if pi.ndim != 1 or pi.shape[0] not in (10 * n, 12 * n):
        raise ValueError(
            f"pi must have shape ({10 * n},), or ({12 * n},) with friction, got {pi.shape}"
        )
    m, com, inertia = jax.vmap(_link_fields)(pi[: 10 * n].reshape(n, 10))
    out = dataclasses.replace(chain, mass=m, com=com, inertia=inertia)
    if pi.shape[0] == 12 * n:
        out = dataclasses.replace(out, viscous=pi[10 * n : 11 * n], coulomb=pi[11 * n :])
    if validate:
        return make_chain(
            out.screw, out.home, out.mass, out.com, out.inertia, out.gravity,
            joint_types=out.joint_types, names=out.names, viscous=out.viscous,
            coulomb=out.coulomb, coulomb_smoothing=out.coulomb_smoothing,
        )  # fmt: skip
    return out


def _nominal(chain: Chain):
    # The point at which the (constant) Jacobian is taken: unit masses at the link origins with
    # unit inertia, so the pi -> Chain map (which divides by m) is smooth there.
    link = jnp.array([1.0, 0, 0, 0, 1.0, 0, 0, 1.0, 0, 1.0], chain.dtype)
    return jnp.tile(link, chain.n_dof)


def _regressor(chain: Chain, q, qd, qdd, friction: bool):
    def tau(pi):
        return inverse_dynamics(with_inertial_parameters(chain, pi), q, qd, qdd)

    Y = jax.jacfwd(tau)(_nominal(chain))  # the chain's own friction is constant in pi
    if friction:
        Y = jnp.concatenate([Y, _friction_columns(chain, qd[None])], axis=1)
    return Y


def regressor(chain: Chain, q, qd, qdd, *, friction: bool = False) -> jax.Array:
    """The regressor $Y(q, \\dot q, \\ddot q)$ with $\\tau = Y \\pi$, shape (n, p).

    $Y = \\partial \\tau / \\partial \\pi$ by forward-mode autodiff of `inverse_dynamics`; since
    $\\tau$ is linear in $\\pi$ this is exact and independent of the chain's own parameters
    (only its kinematics and gravity enter). p = 10 n, or 12 n with friction: the columns
    $\\partial \\tau_f / \\partial (f_v, f_c)$ of the chain's friction law appended,
    $\\mathrm{diag}(\\dot q)$ and $\\mathrm{diag}(\\mathrm{sgn}\\,\\dot q)$ (or
    $\\mathrm{diag}(\\tanh(\\dot q / v_s))$ for a chain with `coulomb_smoothing` $v_s$).

    Args:
        chain: the chain (its kinematics and gravity are used).
        q, qd, qdd: (n,) one state.
        friction: append the friction columns.

    Example:
        >>> from lagrax.dynamics import planar_two_link, inverse_dynamics
        >>> arm, q = planar_two_link(), jnp.array([0.3, -0.2])
        >>> Y = regressor(arm, q, jnp.ones(2), jnp.zeros(2))
        >>> tau = inverse_dynamics(arm, q, jnp.ones(2), jnp.zeros(2))
        >>> print(bool(jnp.allclose(Y @ inertial_parameters(arm), tau)))
        True
    """
    _check_chain(chain)
    q, qd, qdd = (jnp.atleast_1d(jnp.asarray(x, chain.dtype)) for x in (q, qd, qdd))
    if not q.shape == qd.shape == qdd.shape == (chain.n_dof,):
        raise ValueError(
            f"q, qd, qdd must each have shape ({chain.n_dof},), got {q.shape}, {qd.shape}, "
            f"{qdd.shape}"
        )
    # one row of the chunked, batched regressor: shares its compilation with the datasets'
    Y = _stacked(chain, q[None], qd[None], qdd[None])
    if friction:
        Y = jnp.concatenate([Y, _friction_columns(chain, qd[None])], axis=1)
    return Y


@jit
def _regressors(chain, q, qd, qdd):
    return jax.vmap(lambda a, b, c: _regressor(chain, a, b, c, False))(q, qd, qdd)


def _stacked(chain, q, qd, qdd):
    Y = chunked(functools.partial(_regressors, chain), q, qd, qdd)  # (N, n, 10 n)
    return Y.reshape(-1, Y.shape[-1])


def _friction_columns(chain: Chain, qd):
    """(N n, 2 n): $\\partial \\tau_f / \\partial (f_v, f_c)$ per sample, the Jacobian of the
    chain's friction law (linear in the coefficients, so exact at any point: taken at 0).

    Built outside the jitted rigid-body part, so adding friction compiles nothing new.
    """
    N, n = qd.shape
    zero = jnp.zeros(n, qd.dtype)

    def columns(v):
        J_v, J_c = jax.jacfwd(friction_law, argnums=(0, 1))(zero, zero, v, chain.coulomb_smoothing)
        return jnp.concatenate([J_v, J_c], axis=1)

    return jax.vmap(columns)(qd).reshape(N * n, 2 * n)


def _known_friction(chain: Chain, dataset: Dataset, friction: bool):
    """(N, n): the chain's own friction torques when they are not being identified, else 0."""
    if friction:
        return jnp.zeros_like(dataset.tau)
    return jax.vmap(functools.partial(joint_friction, chain))(dataset.qd).astype(dataset.tau.dtype)


def stacked_regressor(chain: Chain, dataset: Dataset, *, friction: bool = False) -> jax.Array:
    """W (N n, p): the regressors of all samples stacked, so that $W \\pi$ is `tau.reshape(-1)`."""
    _check_chain(chain)
    if dataset.n_dof != chain.n_dof:
        raise ValueError(f"dataset has {dataset.n_dof} joints, the chain {chain.n_dof}")
    W = _stacked(chain, dataset.q, dataset.qd, dataset.qdd)
    if friction:
        W = jnp.concatenate([W, _friction_columns(chain, dataset.qd)], axis=1)
    return W


# --------------------------------------------------------------------------------------------
# Identifiability and least squares
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """Which parameters the data determine (host-side numpy results of `identifiability`).

    Attributes:
        rank: r, the numerical rank of W.
        independent: (r,) indices of the columns kept by the pivoted QR (the base columns).
        dependent: (p - r,) the other column indices.
        base: (r, p) K with $\\pi_b = K \\pi$: rows are the base parameters, each an independent
            parameter plus a combination of dependent ones.
        status: per parameter, "identifiable" (fixed by the data on its own), "combination"
            (only in base combinations) or "unidentifiable" (no effect on the torques).
        names: parameter names, (p,).
        singular_values: (p,) of the column-scaled W, largest first.
    """

    rank: int
    independent: np.ndarray
    dependent: np.ndarray
    base: np.ndarray
    status: tuple[str, ...]
    names: tuple[str, ...]
    singular_values: np.ndarray

    def base_names(self, digits: int = 4) -> tuple[str, ...]:
        """Each base parameter as text, e.g. "link2.I_zz + 1 link2.m"."""
        out = []
        for row in self.base:
            terms, lead = [], True
            for j in np.flatnonzero(np.abs(row) > 1e-9):
                c = row[j]
                if lead and abs(c - 1.0) < 1e-12:
                    terms.append(self.names[j])
                else:
                    terms.append(f"{'-' if c < 0 else '+'} {abs(c):.{digits}g} {self.names[j]}")
                lead = False
            out.append(" ".join(terms))
        return tuple(out)

    def table(self) -> str:
        """A text table of the parameters' status."""
        width = max(len(n) for n in self.names)
        return "\n".join(f"{n:<{width}}  {s}" for n, s in zip(self.names, self.status, strict=True))


def identifiability(W, names=None, *, tol: float = 1e-8) -> Identifiability:
    """Rank, base parameters and per-parameter status of a stacked regressor.

    Columns are scaled to unit norm first (so the rank test does not depend on units), then
    QR with column pivoting $W P = Q R$; the rank r counts $|R_{kk}| > \\mathrm{tol}\\,|R_{00}|$.
    With $P = [P_1, P_2]$ (independent, dependent) the base parameters are
    $\\pi_b = P_1^T \\pi + R_{11}^{-1} R_{12} P_2^T \\pi$. A parameter is identifiable on its own
    when the null space of W has no component along it.

    Args:
        W: (N n, p) stacked regressor (`stacked_regressor`).
        names: (p,) parameter names (default "p0", "p1", ...).
        tol: relative rank tolerance.
    """
    W = np.asarray(W, dtype=np.float64)
    p = W.shape[1]
    names = tuple(names) if names is not None else tuple(f"p{j}" for j in range(p))
    if len(names) != p:
        raise ValueError(f"need {p} names for the {p} columns of W, got {len(names)}")
    norms = np.linalg.norm(W, axis=0)
    scale = np.where(norms > 0, norms, 1.0)
    Ws = W / scale
    _, R, perm = scipy.linalg.qr(Ws, mode="economic", pivoting=True)
    diag = np.abs(np.diag(R))
    rank = int(np.sum(diag > tol * diag[0])) if diag.size and diag[0] > 0 else 0
    independent, dependent = perm[:rank], perm[rank:]
    # Back in unscaled units: pi_b = pi_ind + beta pi_dep, beta = D_ind R11^-1 R12 D_dep^-1.
    beta = scipy.linalg.solve_triangular(R[:rank, :rank], R[:rank, rank:])
    beta = beta / scale[independent][:, None] * scale[dependent][None, :]
    K = np.zeros((rank, p))
    K[np.arange(rank), independent] = 1.0
    K[:, dependent] = beta
    # All p right singular vectors, without the (N, N) left factor a full SVD of a tall W would
    # build (29 GB for 10 s of 1 kHz data on a 6-joint arm): the thin SVD has them when N >= p.
    _, s, Vt = np.linalg.svd(Ws, full_matrices=Ws.shape[0] < Ws.shape[1])
    null = Vt[rank:].T  # (p, p - r) in scaled coordinates; same support as unscaled
    status = []
    for j in range(p):
        if norms[j] <= tol * norms.max():
            status.append("unidentifiable")
        elif null.size == 0 or np.linalg.norm(null[j]) < np.sqrt(tol):
            status.append("identifiable")
        else:
            status.append("combination")
    return Identifiability(rank, independent, dependent, K, tuple(status), names, s)


@dataclasses.dataclass(frozen=True)
class LeastSquares:
    """Result of `least_squares`.

    Attributes:
        pi: (p,) a full parameter vector reproducing the fit: the base solution, with the
            unidentified directions taken from the prior (closest to it in the Euclidean norm).
        base: (r,) the base parameters $\\hat\\pi_b$.
        identifiability: the `Identifiability` of the data.
        residual: () RMS torque residual.
    """

    pi: np.ndarray
    base: np.ndarray
    identifiability: Identifiability
    residual: float


def least_squares(
    chain: Chain,
    dataset: Dataset,
    *,
    friction: bool = False,
    prior=None,
    tol: float = 1e-8,
    W=None,
) -> LeastSquares:
    """Ordinary least squares on the base parameters: $\\hat\\pi_b = \\arg\\min |W_b \\pi_b - T|^2$.

    $W_b = W P_1$ (the independent columns) has full column rank, so $\\hat\\pi_b$ is unique.
    A full vector is then $\\hat\\pi = \\pi_0 + K^+(\\hat\\pi_b - K \\pi_0)$ for a prior $\\pi_0$
    (default 0): every such vector gives the same torques. Nothing constrains it to be physical.
    Without `friction`, T is the measured torque less the chain's own (known) friction.

    Args:
        chain: the chain (kinematics and gravity).
        dataset: the samples.
        friction: identify friction too (p = 12 n).
        prior: (p,) $\\pi_0$ for the unidentified directions.
        tol: rank tolerance (`identifiability`).
        W: a precomputed `stacked_regressor(chain, dataset, friction=friction)`.
    """
    W = np.asarray(stacked_regressor(chain, dataset, friction=friction) if W is None else W)
    T = np.asarray(dataset.tau - _known_friction(chain, dataset, friction)).reshape(-1)
    ident = identifiability(W, parameter_names(chain, friction=friction), tol=tol)
    base, *_ = np.linalg.lstsq(W[:, ident.independent], T, rcond=None)
    prior = np.zeros(W.shape[1]) if prior is None else np.asarray(prior, np.float64)
    K = ident.base
    pi = prior + np.linalg.pinv(K) @ (base - K @ prior)
    residual = float(np.sqrt(np.mean((W @ pi - T) ** 2)))
    return LeastSquares(pi, base, ident, residual)


# --------------------------------------------------------------------------------------------
# Physical consistency
# --------------------------------------------------------------------------------------------


def pseudo_inertia(pi_link) -> jax.Array:
    """The 4x4 pseudo-inertia $J = [[\\tfrac12 \\mathrm{tr}(I) E - I, h], [h^T, m]]$ of one
    link's $\\pi_i$ (10,); positive definite exactly for a physical body."""
    pi_link = jnp.asarray(pi_link)
    m, h = pi_link[0], pi_link[1:4]
    I = pi_link[4:][jnp.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])]
    S = 0.5 * jnp.trace(I) * jnp.eye(3, dtype=I.dtype) - I
    return jnp.block([[S, h[:, None]], [h[None, :], m[None, None]]])


def _from_pseudo_inertia(J):
    S, h, m = J[:3, :3], J[:3, 3], J[3, 3]
    I = jnp.trace(S) * jnp.eye(3, dtype=J.dtype) - S
    return jnp.concatenate([m[None], h, jnp.stack([I[i, j] for i, j in _SYM])])


def is_physical(pi, n_dof: int, *, margin: float = 0.0) -> np.ndarray:
    """Per link, whether $J(\\pi_i) \\succ$ margin (the smallest eigenvalue exceeds it), (n,)."""
    pi = np.asarray(pi)[: 10 * n_dof].reshape(n_dof, 10)
    eig = np.array([np.linalg.eigvalsh(np.asarray(pseudo_inertia(p)))[0] for p in pi])
    return eig > margin


_TRIU = np.triu_indices(4)


def _theta_to_pi(theta, n_dof: int):
    """Log-Cholesky: per link 10 numbers fill U (upper triangular, diagonal exponentiated);
    $J = U U^T$ is then positive definite for every theta."""

    def one(t):
        U = jnp.zeros((4, 4), t.dtype).at[_TRIU].set(t)
        d = jnp.diagonal(U)
        U = U - jnp.diag(d) + jnp.diag(jnp.exp(d))
        return _from_pseudo_inertia(U @ U.T)

    return jax.vmap(one)(theta[: 10 * n_dof].reshape(n_dof, 10)).reshape(-1)


def _pi_to_theta(pi, n_dof: int, floor: float):
    """Inverse of `_theta_to_pi` for a physical pi (a non-physical J is lifted to eigenvalues
    >= floor first, so any starting guess maps to a nearby physical one)."""
    out = []
    flip = np.eye(4)[::-1]
    for p in np.asarray(pi, np.float64)[: 10 * n_dof].reshape(n_dof, 10):
        J = np.asarray(pseudo_inertia(p))
        w, V = np.linalg.eigh(J)
        J = (V * np.maximum(w, floor)) @ V.T
        U = flip @ np.linalg.cholesky(flip @ J @ flip) @ flip  # upper: J = U U^T
        U[np.diag_indices(4)] = np.log(np.diag(U))
        out.append(U[_TRIU])
    return np.concatenate(out)


def _softplus_inv(x):
    return np.log(np.expm1(np.maximum(x, 1e-12)))


@dataclasses.dataclass(frozen=True)
class ConsistentFit:
    """Result of `fit_consistent`.

    Attributes:
        pi: (p,) the fitted parameters (the best point evaluated); every link's pseudo-inertia
            is positive definite.
        theta: (p,) the unconstrained optimisation variables.
        loss: (steps,) the objective per iteration.
        chain: the chain with the fitted inertial parameters (validated by `make_chain`).
        friction: the fitted `Friction`, or None (then `chain` keeps the input chain's).
    """

    pi: np.ndarray
    theta: np.ndarray
    loss: np.ndarray
    chain: Chain
    friction: Friction | None


@functools.partial(jit, static_argnames=("n_dof", "friction", "steps", "solver"))
def _minimise(theta0, R, y, r0, prior, weight, *, n_dof, friction, steps, solver):
    def to_pi(theta):
        pi = _theta_to_pi(theta, n_dof)
        if friction:  # friction coefficients >= 0 through a softplus
            pi = jnp.concatenate([pi, jax.nn.softplus(theta[10 * n_dof :])])
        return pi

    def loss(theta):
        pi = to_pi(theta)
        d, r = pi - prior, R @ pi - y
        return jnp.dot(r, r) + r0 + weight * jnp.dot(d, d)

    if solver == "lbfgs":
        opt = optax.lbfgs()
        lbfgs_value_and_grad = optax.value_and_grad_from_state(loss)

        def value_and_grad(theta, state):  # reuses the line search's last evaluation
            return lbfgs_value_and_grad(theta, state=state)
    else:
        opt = optax.adam(1e-2)

        def value_and_grad(theta, state):
            return jax.value_and_grad(loss)(theta)

    def step(carry, _):
        theta, state, best_theta, best = carry
        value, grad = value_and_grad(theta, state)
        # keep the best point evaluated: near a zero-residual optimum the loss is round-off,
        # and both solvers can step away from it (Adam's steps have size ~lr at any gradient)
        better = value < best
        best_theta = jnp.where(better, theta, best_theta)
        best = jnp.where(better, value, best)
        updates, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=loss)
        return (optax.apply_updates(theta, updates), state, best_theta, best), value

    carry = (theta0, opt.init(theta0), theta0, jnp.asarray(jnp.inf, theta0.dtype))
    (_, _, theta, _), history = jax.lax.scan(step, carry, None, length=steps)
    return theta, to_pi(theta), history


def fit_consistent(
    chain: Chain,
    dataset: Dataset,
    *,
    init=None,
    friction: bool = False,
    prior=None,
    prior_weight: float = 1e-8,
    steps: int = 500,
    solver: str = "lbfgs",
    W=None,
) -> ConsistentFit:
    """Physically consistent identification: minimise the normalised torque loss over a
    log-Cholesky parameterisation of each link's pseudo-inertia.

    Loss: $\\frac{1}{N}\\sum_k |S^{-1}(Y_k \\pi(\\theta) - \\tau_k)|^2
    + \\lambda |\\pi(\\theta) - \\pi_0|^2$ with $S = \\mathrm{diag}$ of the per-joint torque
    standard deviations (so every joint counts alike) and a small pull $\\lambda$ to the prior
    $\\pi_0$ that fixes the directions the data leave free. Because $\\tau = Y\\pi$ exactly, the
    loss is a quadratic in $\\pi$ built once from a QR factorisation of the stacked regressor:
    this is the inverse-dynamics loss, at a cost independent of N per iteration.

    Args:
        chain: the chain (kinematics and gravity; its inertial parameters are the default
            initial guess).
        dataset: the samples.
        init: (p,) initial parameters. Default: the minimiser of the same loss without the
            physical constraint (least squares on the factorised regressor, pulled to the
            prior in the directions the data leave free), friction raised to at least 0.01 so
            that the softplus starts where it has slope. A non-physical guess is lifted to the
            nearest physical one.
        friction: fit viscous and Coulomb friction too (kept >= 0 by a softplus); otherwise
            the chain's own friction is known and subtracted from the torques.
        prior: (p,) $\\pi_0$ (default `init` if given, else the chain's own parameters).
        prior_weight: $\\lambda$, relative to the normalised loss.
        steps: optimiser iterations.
        solver: "lbfgs" (optax.lbfgs with a zoom line search; default) or "adam".
        W: a precomputed stacked regressor.

    Raises:
        ValueError: for an unknown solver, a negative or non-finite prior weight, or an init of
            the wrong length.
    """
    _check_chain(chain)
    if solver not in ("lbfgs", "adam"):
        raise ValueError(f"solver must be 'lbfgs' or 'adam', got {solver!r}")
    if not (np.isfinite(prior_weight) and prior_weight >= 0):
        raise ValueError(f"prior_weight must be a finite number >= 0, got {prior_weight!r}")
    n = chain.n_dof
    p = 12 * n if friction else 10 * n
    own = np.array(inertial_parameters(chain, friction=friction), np.float64)
    if init is not None:
        init = np.asarray(init, np.float64)
        if init.shape != (p,):
            raise ValueError(f"init must have shape ({p},), got {init.shape}")
    prior = (own if init is None else init) if prior is None else np.asarray(prior, np.float64)
    W = stacked_regressor(chain, dataset, friction=friction) if W is None else jnp.asarray(W)
    tau = dataset.tau - _known_friction(chain, dataset, friction)
    s = jnp.std(tau, axis=0) + 1e-12
    Ws = (W.reshape(dataset.n_samples, n, p) / s[None, :, None]).reshape(-1, p)
    Ts = (tau / s).reshape(-1)
    # The loss |A pi - t|^2 / N from one QR factorisation of [A t] / sqrt(N): |R pi - y|^2 + r0,
    # with (R, y) its first p rows and r0 the squared residual nothing in A explains. Summing
    # squares of the p residuals keeps the loss accurate near a zero-residual optimum, where the
    # Gram form pi G pi - 2 b pi + c cancels terms of order 1 to a loss of order 1e-8 (and an
    # L-BFGS line search on those noisy values stepped 2% uphill: session 22).
    Rt = jnp.linalg.qr(jnp.column_stack([Ws, Ts]) / np.sqrt(dataset.n_samples), mode="r")
    Rt = jnp.pad(Rt, ((0, p + 1 - Rt.shape[0]), (0, 0)))  # fewer rows than p + 1: zeros
    R, y, r0 = Rt[:p, :p], Rt[:p, p], Rt[p, p] ** 2
    if init is None:
        # The minimiser of the same quadratic without the physical constraint: the step
        # d = pi - pi_0 minimising |R d - (y - R pi_0)|^2 + lambda |d|^2, solved as the stacked
        # least-squares problem [R; sqrt(lambda) I] d = [y - R pi_0; 0] (the condition number
        # of R, not of the normal equations' R^T R), then lifted below to the nearest physical
        # point. Where it is physical the fit starts at the optimum, otherwise close to it.
        # (From the chain's own parameters L-BFGS crawls along the loss's ill-conditioned
        # directions: 2,000 steps left a viscous coefficient 24% off on a 3-link arm.)
        Rn, yn = np.asarray(R, np.float64), np.asarray(y, np.float64)
        A = np.vstack([Rn, np.sqrt(prior_weight) * np.eye(p)])
        rhs = np.concatenate([yn - Rn @ prior, np.zeros(p)])
        step, *_ = np.linalg.lstsq(A, rhs, rcond=None)
        init = prior + step
        init[10 * n :] = np.maximum(init[10 * n :], 0.01)  # where the softplus has slope
    floor = 1e-6 * max(float(np.abs(init[: 10 * n]).max()), 1.0)
    theta0 = _pi_to_theta(init, n, floor)
    if friction:
        theta0 = np.concatenate([theta0, _softplus_inv(init[10 * n :])])
    dtype = W.dtype
    theta, pi, history = _minimise(
        jnp.asarray(theta0, dtype),
        R,
        y,
        r0,
        jnp.asarray(prior, dtype),
        jnp.asarray(prior_weight, dtype),
        n_dof=n,
        friction=friction,
        steps=steps,
        solver=solver,
    )
    pi = np.asarray(pi)
    # the fitted friction goes into the chain too, so the identified model simulates with it
    fitted = with_inertial_parameters(chain, jnp.asarray(pi, chain.dtype), validate=True)
    fr = Friction(jnp.asarray(pi[10 * n : 11 * n]), jnp.asarray(pi[11 * n :])) if friction else None
    return ConsistentFit(pi, np.asarray(theta), np.asarray(history), fitted, fr)


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def predict_torque(
    chain: Chain, pi, dataset: Dataset, *, friction: bool = False, W=None
) -> jax.Array:
    """$\\hat\\tau_k = Y_k \\pi$ for every sample, (N, n); without `friction`, plus the chain's
    own friction $\\tau_f(\\dot q_k)$ (so it equals `inverse_dynamics` of
    `with_inertial_parameters(chain, pi)` in both cases).

    Args:
        chain, pi, dataset, friction: as in `least_squares`.
        W: a precomputed `stacked_regressor(chain, dataset, friction=friction)`.
    """
    W = stacked_regressor(chain, dataset, friction=friction) if W is None else jnp.asarray(W)
    tau = (W @ jnp.asarray(pi, W.dtype)).reshape(dataset.n_samples, dataset.n_dof)
    return tau + _known_friction(chain, dataset, friction).astype(tau.dtype)


def torque_nmse(tau_pred, tau_true) -> jax.Array:
    """Normalised mean squared error per joint, (n,):
    $\\mathrm{nMSE}_j = \\mathrm{mean}_k (\\hat\\tau_{kj} - \\tau_{kj})^2
    / \\mathrm{var}_k(\\tau_{kj})$
    (0 is perfect, 1 is as good as predicting the mean)."""
    tau_pred, tau_true = jnp.asarray(tau_pred), jnp.asarray(tau_true)
    if tau_pred.shape != tau_true.shape or tau_true.ndim != 2:
        raise ValueError(
            f"need two (N, n) arrays of one shape, got {tau_pred.shape} and {tau_true.shape}"
        )
    return jnp.mean((tau_pred - tau_true) ** 2, axis=0) / jnp.var(tau_true, axis=0)
