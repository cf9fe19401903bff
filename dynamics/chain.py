"""Serial chains: product-of-exponentials kinematics and the energies of their links.

A `Chain` of n joints holds, per link i (Modern Robotics, ch. 4 and 8):

- `screw[i]` (6,): the space-frame screw axis $S_i = (v_i, \\omega_i)$ of joint i at q = 0;
  revolute: $|\\omega_i| = 1$, $v_i = -\\omega_i \\times r_i$ for a point $r_i$ on the axis;
  prismatic: $\\omega_i = 0$, $|v_i| = 1$.
- `home[i]` (4, 4): the pose $M_i$ of link i's frame in the space frame at q = 0.
- `mass[i]` (), `com[i]` (3,) (centre of mass in link i's frame) and `inertia[i]` (3, 3)
  (rotational inertia about the COM, in link i's axes).
- `gravity` (3,): the gravitational acceleration in the space frame.
- `viscous` (n,) and `coulomb` (n,): joint friction coefficients $f_v, f_c \\ge 0$ (default 0),
  the generalised force $\\tau_f = f_v \\odot \\dot q + f_c \\odot \\mathrm{sgn}(\\dot q)$
  that the joints lose (`friction_law`); `lagrax.dynamics.lagrangian` adds it to the dynamics,
  $M \\ddot q + C \\dot q + G + \\tau_f = \\tau$.

The link poses are $T_i(q) = e^{[S_1] q_1} \\cdots e^{[S_i] q_i} M_i$ and the space twist of
link i is $\\mathcal{V}_i = \\sum_{j \\le i} J_{s,j}(q)\\, \\dot q_j$ with
$J_{s,j} = \\mathrm{Ad}_{e^{[S_1]q_1} \\cdots e^{[S_{j-1}]q_{j-1}}} S_j$ (`forward_pass`, behind
the kinematics functions). The kinetic energy is
$K = \\sum_i \\tfrac12 m_i |\\dot p_{c,i}|^2 + \\tfrac12 \\omega_{b,i}^T I_i \\omega_{b,i}$ and
the potential $P = -\\sum_i m_i\\, g \\cdot p_{c,i}$; `lagrangian` evaluates $L = K - P$ by
one sweep in joint frames (the same quantities, with no 3x3 product per state), and
`lagrax.dynamics.lagrangian` takes M, C and G from it by autodiff. Friction is not part of L
(it dissipates; no Lagrangian gives it): it enters the equations of motion as the extra
generalised force $\\tau_f$ above, outside the bias $h = C \\dot q + G$.

Units are SI (m, kg, kg m^2, rad, m/s^2; friction N m s/rad and N m, or N s/m and N for a
prismatic joint).
"""

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lagrax.dynamics import _checks, lie

__all__ = [
    "Chain",
    "friction_law",
    "make_chain",
    "with_friction",
    "with_sweep_form",
    "SWEEP_FORMS",
    "planar_two_link",
    "random_chain",
    "link_poses",
    "forward_kinematics",
    "space_jacobian",
    "body_jacobian",
    "REVOLUTE",
    "PRISMATIC",
]

REVOLUTE = "revolute"
PRISMATIC = "prismatic"
_JOINT_TYPES = (REVOLUTE, PRISMATIC)


@dataclasses.dataclass(frozen=True)
class Chain:
    """A serial chain of revolute and prismatic joints (a pytree).

    Array fields are traced leaves, so `jax.grad` reaches masses, inertias, geometry and
    friction; `joint_types`, `names`, `coulomb_smoothing` and `sweep_form` are static. Build
    one with `make_chain` (which validates) or a builder (`planar_two_link`, `random_chain`,
    `from_mjcf`); give an existing chain friction with `with_friction`, another computational
    form with `with_sweep_form`.

    Attributes:
        screw: (n, 6) space-frame screw axes (v, w) at q = 0.
        home: (n, 4, 4) home poses of the link frames.
        mass: (n,) link masses, kg.
        com: (n, 3) centres of mass in the link frames, m.
        inertia: (n, 3, 3) rotational inertias about the COMs in the link axes, kg m^2.
        gravity: (3,) gravitational acceleration in the space frame, m/s^2.
        viscous: (n,) viscous friction coefficients $f_v \\ge 0$, N m s/rad (N s/m).
        coulomb: (n,) Coulomb friction levels $f_c \\ge 0$, N m (N).
        joint_types: "revolute" or "prismatic" for each joint (static).
        names: a name for each link (static).
        coulomb_smoothing: velocity scale $v_s \\ge 0$ of the Coulomb term (static, rad/s or
            m/s): 0 (the default) for the exact $\\mathrm{sgn}(\\dot q)$, else the smooth
            $\\tanh(\\dot q / v_s)$ (see `friction_law`).
        sweep_form: how the Lagrangian's sweep is computed (static; the same dynamics to
            round-off, at different speeds and compile times): "auto" (the default: scalar
            components for chains of up to 3 joints, stacked arrays beyond), "scalar" or
            "stacked" (`with_sweep_form`).
        folded: the scalar sweep's constants as Python floats (static), or None (the
            default): set by `fold` for a chain compiled into a program, and dropped by
            `dataclasses.replace` and every builder, so that it never outlives the values it
            was folded from (`chain.replace` keeps the parts a change does not touch).
    """

    screw: jax.Array
    home: jax.Array
    mass: jax.Array
    com: jax.Array
    inertia: jax.Array
    gravity: jax.Array
    viscous: jax.Array
    coulomb: jax.Array
    joint_types: tuple[str, ...]
    names: tuple[str, ...]
    coulomb_smoothing: float = 0.0
    sweep_form: str = "auto"
    folded: "_Folded | None" = dataclasses.field(
        default=None, init=False, repr=False, compare=False
    )

    @property
    def n_dof(self) -> int:
        return len(self.joint_types)

    @property
    def dtype(self):
        return self.mass.dtype


_DATA_FIELDS = ("screw", "home", "mass", "com", "inertia", "gravity", "viscous", "coulomb")
_META_FIELDS = ("joint_types", "names", "coulomb_smoothing", "sweep_form", "folded")


def _flatten(chain: Chain):
    leaves = [(jax.tree_util.GetAttrKey(f), getattr(chain, f)) for f in _DATA_FIELDS]
    return leaves, tuple(getattr(chain, f) for f in _META_FIELDS)


def _unflatten(meta, leaves) -> Chain:
    """A chain of these leaves, with `folded` kept (it is static: the leaves a transformation
    puts here are tracers of the same values, or a batch whose folded parts are shared)."""
    chain = object.__new__(Chain)
    for field, x in zip(_DATA_FIELDS + _META_FIELDS, (*leaves, *meta), strict=True):
        object.__setattr__(chain, field, x)
    return chain


jax.tree_util.register_pytree_with_keys(Chain, _flatten, _unflatten)


def _default_dtype(dtype):
    # float64 when jax_enable_x64 is on, float32 otherwise; an explicit dtype is kept.
    return jax.dtypes.canonicalize_dtype(jnp.float64 if dtype is None else dtype)


def _validate(chain: Chain) -> None:
    """Refuse physically impossible or malformed chains with a message that says what to fix."""
    n = chain.n_dof
    for jt in chain.joint_types:
        if jt not in _JOINT_TYPES:
            raise ValueError(f"joint type must be 'revolute' or 'prismatic', got {jt!r}")
    expected = {
        "screw": (n, 6),
        "home": (n, 4, 4),
        "mass": (n,),
        "com": (n, 3),
        "inertia": (n, 3, 3),
        "gravity": (3,),
        "viscous": (n,),
        "coulomb": (n,),
    }
    _check_smoothing(chain.coulomb_smoothing)
    _check_sweep_form(chain.sweep_form)
    for field, shape in expected.items():
        value = getattr(chain, field)
        if value.shape != shape:
            raise ValueError(
                f"Chain.{field} must have shape {shape} for {n} joints, got {value.shape}"
            )
        if not jnp.issubdtype(value.dtype, jnp.floating):
            raise ValueError(f"Chain.{field} must be a floating array, got dtype {value.dtype}")
    if len(chain.names) != n:
        raise ValueError(f"Chain needs one name per link ({n}), got {len(chain.names)}")
    if not _checks.concrete(chain):
        return  # traced values (grad through a builder) cannot be inspected here
    values = {f: np.asarray(getattr(chain, f), dtype=np.float64) for f in expected}
    for field, value in values.items():
        if not np.all(np.isfinite(value)):
            raise ValueError(f"Chain.{field} has non-finite entries: {value}")
    for field in ("viscous", "coulomb"):
        if np.any(values[field] < 0.0):
            raise ValueError(
                f"Chain.{field} friction must be >= 0 for every joint (friction dissipates "
                f"energy; a negative coefficient would feed it in), got {values[field]}"
            )
    tol = 1e-6
    for i, (jt, name) in enumerate(zip(chain.joint_types, chain.names, strict=True)):
        v, w = values["screw"][i, :3], values["screw"][i, 3:]
        if jt == REVOLUTE and abs(np.linalg.norm(w) - 1.0) > tol:
            raise ValueError(
                f"link {name!r}: a revolute screw axis needs a unit rotation part |w| = 1, got "
                f"|w| = {np.linalg.norm(w):.6g} (S = {values['screw'][i]}); normalise the axis"
            )
        if jt == PRISMATIC and (np.linalg.norm(w) > tol or abs(np.linalg.norm(v) - 1.0) > tol):
            raise ValueError(
                f"link {name!r}: a prismatic screw axis needs w = 0 and |v| = 1, got "
                f"S = {values['screw'][i]}"
            )
        R = values["home"][i, :3, :3]
        if (
            np.abs(R.T @ R - np.eye(3)).max() > tol
            or np.linalg.det(R) < 0
            or np.abs(values["home"][i, 3] - [0.0, 0.0, 0.0, 1.0]).max() > tol
        ):
            raise ValueError(
                f"link {name!r}: home pose must be a rigid transform (orthonormal R with det +1, "
                f"last row [0, 0, 0, 1]), got\n{values['home'][i]}"
            )
        m = values["mass"][i]
        if m <= 0.0:
            raise ValueError(f"link {name!r}: mass must be positive, got {m}")
        inertia = values["inertia"][i]
        scale = max(np.abs(inertia).max(), 1e-12)
        if np.abs(inertia - inertia.T).max() > tol * scale:
            raise ValueError(f"link {name!r}: rotational inertia must be symmetric, got\n{inertia}")
        moments = np.linalg.eigvalsh(inertia)
        if moments[0] < -tol * scale:
            raise ValueError(
                f"link {name!r}: rotational inertia must be positive semi-definite (zero for a "
                f"point mass), got principal moments {moments}"
            )
        if moments[0] + moments[1] < moments[2] - tol * scale:
            raise ValueError(
                f"link {name!r}: principal moments {moments} violate the triangle inequality "
                f"I1 + I2 >= I3, which every rigid body satisfies"
            )


def make_chain(
    screw,
    home,
    mass,
    com,
    inertia,
    gravity=(0.0, 0.0, -9.81),
    joint_types: Sequence[str] | None = None,
    names: Sequence[str] | None = None,
    *,
    viscous=None,
    coulomb=None,
    coulomb_smoothing: float = 0.0,
    sweep_form: str = "auto",
    dtype=None,
) -> Chain:
    """Build and validate a `Chain` (see the module docstring for the meaning of each field).

    Args:
        screw: (n, 6) space screw axes at q = 0.
        home: (n, 4, 4) link home poses.
        mass: (n,) masses, kg; positive.
        com: (n, 3) COM in the link frames.
        inertia: (n, 3, 3) rotational inertias about the COMs; symmetric positive semi-definite,
            satisfying the triangle inequality.
        gravity: (3,) gravity in the space frame; default 9.81 m/s^2 along -z.
        joint_types: "revolute"/"prismatic" per joint; default all revolute.
        names: link names; default "link1", "link2", ...
        viscous: (n,) viscous joint friction $f_v \\ge 0$, N m s/rad; default 0.
        coulomb: (n,) Coulomb joint friction $f_c \\ge 0$, N m; default 0.
        coulomb_smoothing: $v_s \\ge 0$ of `friction_law` (0: the exact sign).
        sweep_form: "auto", "scalar" or "stacked" (`with_sweep_form`).
        dtype: floating dtype of every array; default float64 under `jax_enable_x64`,
            float32 otherwise.

    Raises:
        ValueError: on a wrong shape, a non-finite value, a non-positive mass, an inertia that
            is not a physical rotational inertia, a screw axis that is not unit length, a
            home pose that is not a rigid transform, negative friction, or an unknown sweep
            form.
    """
    dtype = _default_dtype(dtype)
    arrays = [jnp.asarray(x, dtype=dtype) for x in (screw, home, mass, com, inertia, gravity)]
    n = arrays[2].shape[0] if arrays[2].ndim == 1 else -1
    if n < 1:
        raise ValueError(
            f"mass must be a vector with one entry per link, got shape {arrays[2].shape}"
        )
    viscous, coulomb = (
        jnp.zeros(n, dtype) if x is None else jnp.asarray(x, dtype=dtype)
        for x in (viscous, coulomb)
    )
    joint_types = tuple(joint_types) if joint_types is not None else (REVOLUTE,) * n
    names = tuple(names) if names is not None else tuple(f"link{i + 1}" for i in range(n))
    chain = Chain(
        *arrays,
        viscous=viscous,
        coulomb=coulomb,
        joint_types=joint_types,
        names=names,
        coulomb_smoothing=coulomb_smoothing,
        sweep_form=sweep_form,
    )
    _validate(chain)
    return chain


def with_friction(chain: Chain, viscous=None, coulomb=None, *, coulomb_smoothing=None) -> Chain:
    """The chain with new joint friction (everything else unchanged).

    Traceable in the coefficients (so `jax.grad` and `jax.vmap` reach them); their values are
    checked when they are concrete.

    Args:
        chain: a `Chain` of n joints.
        viscous: () or (n,) $f_v \\ge 0$, N m s/rad (N s/m for a prismatic joint); None keeps
            the chain's.
        coulomb: () or (n,) $f_c \\ge 0$, N m (N); None keeps the chain's.
        coulomb_smoothing: a Python float $v_s \\ge 0$ (static), rad/s (m/s): 0 for the exact
            sign, > 0 for $\\tanh(\\dot q / v_s)$ (`friction_law`); None keeps the chain's.

    Returns:
        The chain with $\\tau_f = f_v \\odot \\dot q + f_c \\odot \\mathrm{sgn}(\\dot q)$.

    Raises:
        ValueError: for a shape other than () or (n,), a non-finite or negative coefficient, or
            a smoothing that is not a finite float >= 0.

    Example:
        >>> from lagrax.dynamics import planar_two_link, forward_dynamics
        >>> arm = with_friction(planar_two_link(g=0.0), viscous=jnp.array([0.5, 0.0]))
        >>> print(arm.viscous, arm.coulomb)
        [0.5 0. ] [0. 0.]
    """
    _check_chain(chain)
    n, dtype = chain.n_dof, chain.dtype
    changes = {}
    for field, value in (("viscous", viscous), ("coulomb", coulomb)):
        if value is None:
            continue
        x = jnp.asarray(value)
        if x.shape not in ((), (n,)):
            raise ValueError(
                f"{field} friction must be a scalar or have shape ({n},) (one per joint), "
                f"got shape {x.shape}"
            )
        if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)):
            raise ValueError(f"{field} friction must be a real array, got dtype {x.dtype}")
        changes[field] = jnp.broadcast_to(x.astype(dtype), (n,))
    if coulomb_smoothing is not None:
        changes["coulomb_smoothing"] = _check_smoothing(coulomb_smoothing)
    out = dataclasses.replace(chain, **changes)
    _validate(out)  # values only when concrete (a traced coefficient cannot be inspected)
    return out


def _check_smoothing(v) -> float:
    """`coulomb_smoothing` must be a concrete Python number >= 0: it picks the law (static)."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v < 0:
        raise ValueError(
            f"coulomb_smoothing must be a finite Python float >= 0 (a static velocity scale, "
            f"rad/s; 0 for the exact sign), got {v!r}"
        )
    return float(v)


SWEEP_FORMS = ("auto", "scalar", "stacked")


def _check_sweep_form(form) -> str:
    if form not in SWEEP_FORMS:
        raise ValueError(
            f"sweep_form must be one of {', '.join(map(repr, SWEEP_FORMS))}, got {form!r}"
        )
    return form


def with_sweep_form(chain: Chain, form: str) -> Chain:
    """The chain with its Lagrangian swept in another computational form (same dynamics).

    `lagrangian` runs its sweep down the chain against a small vector algebra in one of two
    representations: stacked (3,) arrays with small products (einsum on the CPU, multiply-adds
    on other backends; few, wide operations) or scalar components (every 3-vector three scalars
    and every product written out, all elementwise over a batch, so XLA fuses a sweep and its
    derivatives into a few loops). Both give the same M, C, G and their derivatives to round-off
    (the tests compare them); they differ in speed and compile time. Measured
    (benchmarks/RESULTS-rollout.md): batched PID rollouts in scalars, CPU two-link 4.8-6.5x and
    H100 two-link 1.4x faster, at the same compile time (session 4). The 6-joint arm in scalars
    (session 9): on the CPU (fusion off) rollouts 2-3x faster at B = 256 to 1024 and the
    reverse-mode gain gradient 2.3x faster, but they compile in 8.7 s instead of 6.5 s and 25 s
    instead of 17 s; on the H100 (session 10, B = 16384, `batch_rollout`) rollouts 2.5x faster
    (199M steps/s, 3.6x MJX), compiled in 17 s instead of 9 s (with `batch_rollout(...,
    constant_system=True)` on an H200, session 11: 461M, 8.05x MJX), and the forward-mode gain
    gradient 1.5x the rollout (H200). Elsewhere the longer compiles add up: with scalars for 4-6
    joints the test suite ran 10:54 instead of 8:40-9:30 (session 8). Hence the default, "auto":
    scalars for chains of up to 3 joints; "scalar" pays for longer chains in long simulations
    and tuning runs.

    On the CPU, differentiate a longer chain's scalar sweep with XLA's old fusion emitters
    (`XLA_FLAGS=--xla_cpu_use_fusion_emitters=false` before JAX starts, jaxlib < 0.11, as
    the command line and the tests set it): with the new ones (jax's default) the 6-joint
    arm's gain gradients ran 62x (reverse mode) and 290x (forward mode) slower (session 14,
    B = 16, 200 cycles), while its rollouts ran 1.1-1.9x faster and the stacked form's
    rollouts and gradients 1.4-1.6x faster (benchmarks/RESULTS-rollout.md, "Session 14").

    The form is static (part of the chain's pytree structure), so a jitted function compiles
    once per form and a chain of another form never reuses a program traced for this one.

    Args:
        chain: a `Chain`.
        form: "auto", "scalar" or "stacked".

    Raises:
        ValueError: for any other form.

    Example:
        >>> from lagrax.dynamics import mass_matrix, random_chain
        >>> arm = random_chain(6, seed=0)
        >>> fast = with_sweep_form(arm, "scalar")
        >>> bool(jnp.allclose(mass_matrix(arm, jnp.ones(6)), mass_matrix(fast, jnp.ones(6))))
        True
    """
    _check_chain(chain)
    return dataclasses.replace(chain, sweep_form=_check_sweep_form(form))


def friction_law(viscous, coulomb, qd, smoothing: float = 0.0) -> jax.Array:
    """Joint friction $\\tau_f = f_v \\odot \\dot q + f_c \\odot \\sigma(\\dot q)$, shape (n,).

    The one place lagrax writes the friction law: the dynamics (`forward_dynamics`,
    `inverse_dynamics` through `joint_friction`) and identification (its regressor columns
    are this function's Jacobian in $(f_v, f_c)$) both call it.

    The Coulomb term's sign function $\\sigma$:

    - `smoothing` = 0 (default): the exact $\\sigma = \\mathrm{sgn}$ with $\\mathrm{sgn}(0) = 0$.
      This is a kinetic (sliding) friction model without stiction: a joint at rest feels no
      Coulomb force, so under an explicit integrator a joint that should stick chatters about
      $\\dot q = 0$ with a velocity amplitude of about $\\Delta t\\, f_c / M_{jj}$. Derivatives:
      $\\tau_f$ is linear in $(f_v, f_c)$, so gradients with respect to the coefficients are
      exact everywhere; in $\\dot q$ JAX's `sign` has derivative 0 (the jump at 0 is
      not differentiable, and its Dirac part is dropped), so $\\partial \\tau_f / \\partial \\dot q
      = f_v$ on both sides and at 0.
    - `smoothing` = $v_s$ > 0: $\\sigma = \\tanh(\\dot q / v_s)$, smooth everywhere with slope
      $f_c / v_s$ at rest (a steep viscous damper near 0: an explicit step needs
      $\\Delta t (f_v + f_c / v_s) / \\lambda_{\\min}(M) \\lesssim 2$); within 1e-4 $f_c$ of
      the exact law for $|\\dot q| > 5 v_s$.

    Args:
        viscous: (n,) $f_v$, N m s/rad.
        coulomb: (n,) $f_c$, N m.
        qd: (n,) joint velocities.
        smoothing: $v_s$ (a Python float), rad/s.

    Example:
        >>> fv, fc = jnp.array([0.5, 0.5]), jnp.array([2.0, 2.0])
        >>> print(friction_law(fv, fc, jnp.array([-1.0, 0.0])))  # -0.5 - 2, and 0 at rest
        [-2.5  0. ]
    """
    if smoothing == 0.0:
        sign = jnp.sign(qd)
    else:
        sign = jnp.tanh(qd / smoothing)
    return viscous * qd + coulomb * sign


def planar_two_link(m1=1.0, m2=1.0, l1=1.0, l2=1.0, g=9.81, *, dtype=None) -> Chain:
    """The lecture's planar two-link arm.

    Point masses m1, m2 at the ends of massless links l1, l2; both joints turn about z; q1 is
    measured from the x axis, q2 relative to link 1; gravity g along -y, so $P = m g y$. Its
    closed form (Modern Robotics eq. 8.9), with $c_2 = \\cos q_2$:

    $M = \\begin{bmatrix} m_1 l_1^2 + m_2 (l_1^2 + 2 l_1 l_2 c_2 + l_2^2)
    & m_2 (l_1 l_2 c_2 + l_2^2)
    \\\\ m_2 (l_1 l_2 c_2 + l_2^2) & m_2 l_2^2 \\end{bmatrix}$,
    $G = \\begin{bmatrix} (m_1 + m_2) g l_1 \\cos q_1 + m_2 g l_2 \\cos(q_1 + q_2) \\\\
    m_2 g l_2 \\cos(q_1 + q_2) \\end{bmatrix}$.

    Every argument may be a traced scalar, so `jax.grad` reaches masses and lengths.

    Example:
        >>> from lagrax.dynamics import mass_matrix, gravity
        >>> arm = planar_two_link()
        >>> print(mass_matrix(arm, jnp.zeros(2)))  # [[m1 + 4 m2, 2 m2], [2 m2, m2]] at c2 = 1
        [[5. 2.]
         [2. 1.]]
        >>> print(gravity(arm, jnp.zeros(2)).round(4))  # [(m1 + 2 m2) g, m2 g]
        [29.43  9.81]
    """
    dtype = _default_dtype(dtype)
    m1, m2, l1, l2, g = (jnp.asarray(x, dtype=dtype) for x in (m1, m2, l1, l2, g))
    if _checks.concrete(l1, l2) and not (np.all(l1 > 0) and np.all(l2 > 0)):
        raise ValueError(
            f"planar_two_link needs positive link lengths, got l1={l1} and l2={l2} (a point "
            "mass on a link of length 0 sits on its joint's axis and makes M singular)"
        )
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    screw = jnp.stack(
        [
            jnp.stack([zero, zero, zero, zero, zero, one]),
            jnp.stack([zero, -l1, zero, zero, zero, one]),  # v = -w x (l1, 0, 0)
        ]
    )
    eye = jnp.eye(3, dtype=dtype)
    home = jnp.stack(
        [
            lie.make_pose(eye, jnp.stack([l1, zero, zero])),
            lie.make_pose(eye, jnp.stack([l1 + l2, zero, zero])),
        ]
    )
    return make_chain(
        screw,
        home,
        jnp.stack([m1, m2]),
        jnp.zeros((2, 3), dtype),
        jnp.zeros((2, 3, 3), dtype),  # point masses
        jnp.stack([zero, -g, zero]),
        names=("link1", "link2"),
        dtype=dtype,
    )


def random_chain(
    n_dof: int, *, seed: int = 0, prismatic_fraction: float = 0.25, dtype=None
) -> Chain:
    """A random spatial serial chain, for tests and benchmarks.

    Random unit joint axes through random points, random home orientations, masses in
    [0.5, 3] kg, COM offsets within 0.1 m, and rotational inertias with random principal axes
    and principal moments that satisfy the triangle inequality. About `prismatic_fraction` of
    the joints are prismatic (the first joint is always revolute).

    Args:
        n_dof: number of joints (>= 1).
        seed: seed of the numpy generator, so a seed always gives the same chain.
        prismatic_fraction: probability that a joint after the first is prismatic.
        dtype: floating dtype (default as in `make_chain`).
    """
    if n_dof < 1:
        raise ValueError(f"random_chain needs n_dof >= 1, got {n_dof}")
    rng = np.random.default_rng(seed)

    def rotation():
        return np.asarray(lie.exp(jnp.asarray(rng.normal(size=3) * 2.0, jnp.float32)), np.float64)

    def unit(v):
        return v / np.linalg.norm(v)

    screw, home, mass, com, inertia, types = [], [], [], [], [], []
    origin = np.zeros(3)
    for i in range(n_dof):
        prismatic = i > 0 and rng.uniform() < prismatic_fraction
        axis = unit(rng.normal(size=3))
        origin = origin + rng.uniform(-0.4, 0.4, size=3)
        if prismatic:
            screw.append(np.concatenate([axis, np.zeros(3)]))
        else:
            screw.append(np.concatenate([-np.cross(axis, origin), axis]))
        types.append(PRISMATIC if prismatic else REVOLUTE)
        R = rotation()
        R, _ = np.linalg.qr(R)  # re-orthonormalise the float32 exponential in float64
        R *= np.sign(np.linalg.det(R))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, origin + rng.uniform(-0.2, 0.2, size=3)
        home.append(pose)
        mass.append(rng.uniform(0.5, 3.0))
        com.append(rng.uniform(-0.1, 0.1, size=3))
        a, b = rng.uniform(0.01, 0.1, size=2)
        c = rng.uniform(abs(a - b), a + b)  # triangle inequality holds by construction
        Q = rotation()
        Q, _ = np.linalg.qr(Q)
        inertia.append(Q @ np.diag([a, b, c]) @ Q.T)
    return make_chain(
        np.array(screw),
        np.array(home),
        np.array(mass),
        np.array(com),
        np.array(inertia),
        rng.choice([-1.0, 1.0]) * unit(rng.normal(size=3)) * 9.81,
        joint_types=types,
        dtype=dtype,
    )


# Stacked small products (the kinematics', the joint frames' and the stacked sweep's), in the
# form that is fastest on the backend that traces them. CPU (vmapped over 1024 states,
# float32): dot/einsum beat broadcast multiply-adds by 2-4x at run time
# (benchmarks/bench_dynamics.py --variants; the stacked sweep's arm6 rollouts 3.5-5x at
# B = 1024, benchmarks/RESULTS-rollout.md). GPU (H100, float32, B = 16384): the multiply-adds
# fuse into the surrounding elementwise kernels while each tiny dot is a library call, so they
# ran 1.6x (forward dynamics) to 2x (a PID rollout) faster in the space-frame core before the
# sweep, and the stacked sweep's arm6 rollouts 1.56x (123M against 78.7M steps/s) and its
# forward-mode gain gradient 1.67x faster (session 26); and float32 dots on the GPU run at
# TF32-like default precision (errors ~1e-3 relative in qdd), which the multiply-adds avoid.
# `_ELEMENTWISE_PRODUCTS` is a test and benchmark hook (the tests force the GPU form on the
# CPU): None, the choice by backend, unless set; it is read at trace time.
_ELEMENTWISE_PRODUCTS: bool | None = None


def _elementwise() -> bool:
    if _ELEMENTWISE_PRODUCTS is not None:
        return _ELEMENTWISE_PRODUCTS
    return jax.default_backend() != "cpu"


def _scalar_sweep(chain: Chain) -> bool:
    """Whether the chain's Lagrangian sweeps in scalar components (`_Scalars`) rather than
    stacked arrays (`_Stacked`): its `sweep_form`, "auto" being scalars for up to 3 joints."""
    if chain.sweep_form == "auto":
        return chain.n_dof <= 3
    return chain.sweep_form == "scalar"


def _mv(A, x):
    """A x for stacks of small matrices: (..., i, j), (..., j) -> (..., i)."""
    if _elementwise():
        return jnp.sum(A * x[..., None, :], axis=-1)
    return jnp.einsum("...ij,...j->...i", A, x)


def _mtv(A, x):
    """A^T x: (..., j, i), (..., j) -> (..., i)."""
    if _elementwise():
        return jnp.sum(A * x[..., :, None], axis=-2)
    return jnp.einsum("...ji,...j->...i", A, x)


def _dot(a, b):
    """a . b: (..., i), (..., i) -> (...)."""
    if _elementwise():
        return jnp.sum(a * b, axis=-1)
    return jnp.einsum("...i,...i->...", a, b)


def _mm(A, B):
    """A B: (..., i, k), (..., k, j) -> (..., i, j).

    As multiply-adds, column by column (`_mv` of each of B's columns): a product of constants
    then folds, which a single multiply of both operands broadcast to (..., i, k, j) does not
    (`joint_frames` says why it matters)."""
    if _elementwise():
        return jnp.stack([_mv(A, B[..., :, j]) for j in range(B.shape[-1])], axis=-1)
    return jnp.matmul(A, B)


def _joint_transforms(chain: Chain, q):
    """$e^{[S_i] q_i}$ for every joint at once, as R (n, 3, 3) and p (n, 3).

    Rodrigues' formula for a unit screw, with the angle q itself (no division, so exact and
    smooth at q = 0): $R = I + \\sin q\\,[\\omega] + (1 - \\cos q)[\\omega]^2$,
    $p = (I q + (1 - \\cos q)[\\omega] + (q - \\sin q)[\\omega]^2)\\, v$. A prismatic joint has
    $\\omega = 0$, where the same formula gives $R = I$, $p = v q$: one expression serves both
    joint types, so the chain needs no per-joint branch.
    """
    v, w = chain.screw[:, :3], chain.screw[:, 3:]
    W = jax.vmap(lie.hat)(w)
    Wv = _mv(W, v)
    s, c = jnp.sin(q), jnp.cos(q)
    eye = jnp.eye(3, dtype=W.dtype)
    R = eye + s[:, None, None] * W + (1.0 - c)[:, None, None] * _mm(W, W)
    p = q[:, None] * v + (1.0 - c)[:, None] * Wv + (q - s)[:, None] * _mv(W, Wv)
    return R, p


def forward_pass(chain: Chain, q):
    """One sweep down the chain: link poses and space Jacobian columns.

    Only the product $P_i = P_{i-1} e^{[S_i] q_i}$ is sequential (a short unrolled loop of
    3x3 products); everything else is vectorised over the links, which keeps the compiled graph
    small (compile time grows with it, and second derivatives multiply it).

    Returns:
        R (n, 3, 3) and p (n, 3): link frame rotations and origins in the space frame;
        J (n, 6): column i of the space Jacobian, $\\mathrm{Ad}_{P_{i-1}} S_i$.
    """
    Rj, pj = _joint_transforms(chain, q)
    R, p = jnp.eye(3, dtype=Rj.dtype), jnp.zeros(3, dtype=pj.dtype)
    R_prev, p_prev = [], []
    for i in range(chain.n_dof):
        R_prev.append(R)
        p_prev.append(p)
        p = p + _mv(R, pj[i])
        R = _mm(R, Rj[i])
    R_prev, p_prev = jnp.stack(R_prev), jnp.stack(p_prev)
    w = _mv(R_prev, chain.screw[:, 3:])
    v = _mv(R_prev, chain.screw[:, :3]) + jnp.cross(p_prev, w)
    R_joint = _mm(R_prev, Rj)
    p_joint = p_prev + _mv(R_prev, pj)
    R_link = _mm(R_joint, chain.home[:, :3, :3])
    p_link = p_joint + _mv(R_joint, chain.home[:, :3, 3])
    return R_link, p_link, jnp.concatenate([v, w], axis=1)


class JointFrames(NamedTuple):
    """The chain re-expressed in joint frames, for the Lagrangian's recursion (`joint_frames`).

    Joint frame i has its z axis along joint i's axis and, for a revolute joint, its origin on
    the axis; at q its pose is $F_{i-1}(q)\\, C_i\\, e^{[\\hat z] q_i}$ (a rotation about or a
    translation along its own z), where $C_i = (R_i, p_i)$ is the constant transform from frame
    i-1 to frame i at q = 0 (frame 0: the space frame).

    Attributes:
        rotation: (n, 3, 3) $R_i$.
        offset: (n, 3) $p_i$.
        com: (n, 3) link i's centre of mass in joint frame i.
        inertia: (n, 3, 3) link i's rotational inertia about its COM, in joint frame i's axes.
    """

    rotation: jax.Array
    offset: jax.Array
    com: jax.Array
    inertia: jax.Array


def _frame_along(a):
    """A rotation whose third column is the unit vector a (Duff et al., "Building an
    orthonormal basis, revisited", 2017): no division by zero for any a, smooth in a away from
    the plane a_z = 0, where it switches branch (any frame about the axis gives the same
    energies, so gradients are unaffected)."""
    s = jnp.where(a[2] >= 0.0, 1.0, -1.0).astype(a.dtype)
    k = -1.0 / (s + a[2])
    b = a[0] * a[1] * k
    x = jnp.stack([1.0 + s * a[0] ** 2 * k, s * b, -s * a[0]])
    y = jnp.stack([b, s + a[1] ** 2 * k, -a[1]])
    return jnp.stack([x, y, a], axis=1)


def joint_frames(chain: Chain) -> JointFrames:
    """`JointFrames` of a chain: a function of its parameters alone, not of the state.

    For a revolute joint the frame's origin is $\\omega_i \\times v_i$, the point of the axis
    nearest the space origin ($v_i = -\\omega_i \\times r_i$); a prismatic joint's frame sits
    at its link's home origin. With $e^{[S_i] q_i} F_i^0 = F_i^0 e^{[\\hat z] q_i}$ (the screw
    of joint i seen from its own frame is the unit z screw) the product of exponentials becomes
    $T_{F_i}(q) = T_{F_{i-1}}(q)\\, C_i\\, e^{[\\hat z] q_i}$ with
    $C_i = (F_{i-1}^0)^{-1} F_i^0$.

    $F_0^0$ is the space frame, so $C_1 = F_1^0$ with no product: XLA does not fold a product
    with an identity built in the trace (`jnp.eye`: an iota, not a constant), and its GPU
    backend kept it in a rollout's loop, three tiny kernels per control cycle (the CPU's
    hoisted it out).

    A plant compiled into a program (`constant_system=True`, or a chain closed over in a
    caller's jit) enters lagrax's jitted functions as an argument that XLA finds constant
    once it inlines them, so the frames are constants only if XLA folds their products. It
    folds an operation on constants, and on broadcasts of constants if one operand is not a
    broadcast: the dots of the CPU's form and the GPU form's matrix-vector multiply-adds
    (`_mv`: a matrix times a broadcast vector), which is why the GPU form's 3x3 products
    (`_mm`) are taken column by column. As one multiply of both operands broadcast, arm6's
    scalar-sweep rollouts with the plant compiled in ran 2.6x slower on an H100 than with
    dots (228M against 586M steps/s, B = 16384, session 26); on the CPU, forced into the GPU
    form, 1.75-2.1x slower than by columns (session 27).
    """
    R_prev = p_prev = None  # the space frame
    frames = []
    for i, joint_type in enumerate(chain.joint_types):
        v, w = chain.screw[i, :3], chain.screw[i, 3:]
        R_home, p_home = chain.home[i, :3, :3], chain.home[i, :3, 3]
        if joint_type == REVOLUTE:
            R, p = _frame_along(w), jnp.cross(w, v)
        else:
            R, p = _frame_along(v), p_home
        R_link = _mm(R.T, R_home)  # link axes in the joint frame
        frames.append(
            (
                R if R_prev is None else _mm(R_prev.T, R),
                p if p_prev is None else _mtv(R_prev, p - p_prev),
                _mtv(R, p_home - p) + _mv(R_link, chain.com[i]),
                _mm(_mm(R_link, chain.inertia[i]), R_link.T),
            )
        )
        R_prev, p_prev = R, p
    return JointFrames(*(jnp.stack(x) for x in zip(*frames, strict=True)))


class _Stacked:
    """3-vectors as (3,) arrays and 3x3 matrices as (3, 3) arrays, products in the backend's
    form (`_mv`: einsum on the CPU, multiply-adds elsewhere): few, wide operations (the form
    for longer chains). A vector known to be zero at trace time (the base at rest) is the
    Python 0.0, and costs nothing. Only static methods: a namespace that `lagrangian` is
    written against, as is `_Scalars`."""

    @staticmethod
    def vector(x):
        return x

    matrix = vector

    @staticmethod
    def cos_sin(q):
        """cos and sin of the (n,) joint positions, each one (n,) array."""
        return jnp.cos(q), jnp.sin(q)

    @staticmethod
    def zero():
        return 0.0

    @staticmethod
    def add(a, b):
        return _sum(a, b)

    @staticmethod
    def plus_z(a, s):
        return _sum(a, jnp.zeros(3, s.dtype).at[2].set(1.0) * s)

    @staticmethod
    def scaled_column(R, k, s):
        return R[:, k] * s

    @staticmethod
    def cross(a, b):
        return 0.0 if _is_zero(a) or _is_zero(b) else jnp.cross(a, b)

    @staticmethod
    def dot(a, b):
        return 0.0 if _is_zero(a) or _is_zero(b) else _dot(a, b)

    @staticmethod
    def mv(A, x):
        return 0.0 if _is_zero(x) else _mv(A, x)

    @staticmethod
    def mtv(A, x):
        return 0.0 if _is_zero(x) else _mtv(A, x)

    @staticmethod
    def turned(R, c, s):
        """$R\\, R_z$ for a constant R and the rotation $R_z$ about z by the angle with cosine
        c and sine s: a mix of R's first two columns. Formed once per state and joint, then
        applied to every vector that crosses the joint (measured faster than rotating each
        vector by R and then by $R_z$: CPU, arm6, vmap 1024, forward dynamics 5.5 -> 3.8 us
        per state)."""
        return jnp.stack([R[:, 0] * c + R[:, 1] * s, R[:, 1] * c - R[:, 0] * s, R[:, 2]], axis=1)


def _is_zero(x) -> bool:
    return type(x) is float and x == 0.0


def _sum(*terms):
    """The sum of `terms`, skipping the Python 0.0 that stands for a zero known at trace time
    (the base at rest): no operation is emitted for it."""
    live = [t for t in terms if not _is_zero(t)]
    total = live[0] if live else 0.0
    for t in live[1:]:
        total = total + t
    return total


def _prod(a, b):
    """a b, emitting nothing for a factor known at trace time to be 0 or +-1 (a Python float:
    the base at rest, or a constant of a `fold`ed chain) but the negation of -1."""
    if _is_zero(a) or _is_zero(b):
        return 0.0
    for x, y in ((a, b), (b, a)) if _FOLD_UNITS else ():
        if type(x) is float and abs(x) == 1.0:
            return y if x > 0.0 else -y
    return a * b


def _diff(a, b):
    if _is_zero(b):
        return a
    return -b if _is_zero(a) else a - b


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _cos_sin(q, once: bool):
    """cos q and sin q, for the scalar sweep: its only transcendentals, each computed once per
    state (with `once`, also stored once: `_computed_once`).

    The derivative is formed from these same two values ($d \\cos q = -\\sin q \\, dq$), not
    from a new sine and cosine of q in each JVP, as `jnp.cos`'s rule does. XLA's fusion copies
    an elementwise producer into the loop of each of its consumers, so arm6's scalar rollout
    computed 171 sines and 171 cosines per state and step for its 6 joints (CPU). Measured
    (`benchmarks/RESULTS-rollout.md`, sessions 9 and 10), arm6 in scalars: CPU (B = 1024)
    1.9-2.3x faster with both (0.67-0.80M -> 1.25-1.84M steps/s; the rule alone 1.3-1.4x),
    reverse-mode gain gradient 3.4x; H100 (B = 16384, `batch_rollout`) 186M steps/s with the
    rule alone, 202M with both. The two-link arm gains 16% on the CPU with both; on a GPU
    storing its pair gained nothing (H100: 1.14G steps/s against 1.16G with the rule alone),
    so `once` is set on the CPU and for chains of more than 3 joints."""
    c, s = jnp.cos(q), jnp.sin(q)
    return _computed_once(c, s) if once else (c, s)


@_cos_sin.defjvp
def _cos_sin_jvp(once, primals, tangents):
    (q,), (dq,) = primals, tangents
    c, s = _cos_sin(q, once)
    return (c, s), (-s * dq, c * dq)


def _computed_once(*xs):
    """xs unchanged, but computed once and stored, so that every consumer reads them instead
    of recomputing them in its own loop (XLA's fusion copies an elementwise producer into
    each consumer). On the CPU through one product with the identity, which XLA does not fuse
    into its consumers (its pipeline removes `lax.optimization_barrier` before fusion); exact
    at full precision up to the sign of a zero: each entry is $x \\cdot 1$ plus zeros (here xs
    are cos and sin of one q, finite together or NaN together). Elsewhere through
    `lax.optimization_barrier`: on a GPU the product stored nothing measurable (H100, arm6 in
    scalars, B = 16384, session 10: 173M steps/s with it, 186M with nothing stored, 202M
    behind the barrier; the product's final states equal the unstored ones bit for bit, as if
    the compiler had turned so small a product into multiply-adds and fused them again)."""
    if jax.default_backend() != "cpu":
        return tuple(jax.lax.optimization_barrier(xs))
    x = jnp.stack(xs, axis=-1)
    y = jnp.matmul(x, jnp.eye(len(xs), dtype=x.dtype), precision=jax.lax.Precision.HIGHEST)
    return tuple(y[..., k] for k in range(len(xs)))


class _Scalars:
    """3-vectors as tuples of 3 scalars and 3x3 matrices as row tuples: every operation is
    elementwise over the batch, with no stacking, slicing or reduction (but for the sines and
    cosines `_cos_sin` stores), so XLA fuses a whole sweep and its derivatives into a few
    loops (the form for short chains). Components known to be zero at trace time are Python
    0.0 and cost nothing."""

    @staticmethod
    def vector(x):
        return (x[0], x[1], x[2])

    @staticmethod
    def matrix(A):
        return tuple((A[r, 0], A[r, 1], A[r, 2]) for r in range(3))

    @staticmethod
    def cos_sin(q):
        """cos and sin of each joint position; q is an (n,) array or a tuple of n scalars (the
        form of `lagrangian._positions`).

        Where they are stored off the CPU (`_computed_once`), they are stored together, as two
        (n,) arrays behind one barrier. With a barrier per joint, XLA's GPU fusion put the
        pairs into a varying number of kernels: arm6 folded (`fold`) ran 12 kernels a cycle,
        5 of them for the pairs, and 8 stored together (`benchmarks/loop_body.py`); on one
        H200 (B = 16384, rollouts returning q, session 30) 663M steps/s against 518M, with
        the same compile time. The CPU keeps one product per joint: there the stacked
        product ran 1.5-2.5x slower (2-core CPU, arm6, B = 1024 and 16384)."""
        cpu = jax.default_backend() == "cpu"
        if not cpu and len(q) > 3:  # stored together
            c, s = _cos_sin(jnp.stack(q) if isinstance(q, tuple) else q, True)
            return [c[i] for i in range(len(q))], [s[i] for i in range(len(q))]
        pairs = [_cos_sin(q[i], cpu) for i in range(len(q))]  # stored on the CPU only
        return [c for c, _ in pairs], [s for _, s in pairs]

    @staticmethod
    def zero():
        return (0.0, 0.0, 0.0)

    @staticmethod
    def add(a, b):
        return tuple(_sum(x, y) for x, y in zip(a, b, strict=True))

    @staticmethod
    def plus_z(a, s):
        return (a[0], a[1], _sum(a[2], s))

    @staticmethod
    def scaled_column(R, k, s):
        return tuple(_prod(row[k], s) for row in R)

    @staticmethod
    def cross(a, b):
        return (
            _diff(_prod(a[1], b[2]), _prod(a[2], b[1])),
            _diff(_prod(a[2], b[0]), _prod(a[0], b[2])),
            _diff(_prod(a[0], b[1]), _prod(a[1], b[0])),
        )

    @staticmethod
    def dot(a, b):
        return _sum(*(_prod(x, y) for x, y in zip(a, b, strict=True)))

    @staticmethod
    def mv(A, x):
        return tuple(_Scalars.dot(row, x) for row in A)

    @staticmethod
    def mtv(A, x):
        return tuple(_sum(*(_prod(A[k][j], x[k]) for k in range(3))) for j in range(3))

    @staticmethod
    def turned(R, c, s):
        """`_Stacked.turned`, row by row."""
        return tuple(
            (_sum(_prod(r[0], c), _prod(r[1], s)), _diff(_prod(r[1], c), _prod(r[0], s)), r[2])
            for r in R
        )


def lagrangian(chain: Chain, q, qd) -> jax.Array:
    """$L = K - P$ of the chain at one state, by one sweep down the chain in joint frames.

    Each link's body twist $(\\omega_i, v_i)$ (angular velocity and the velocity of joint frame
    i's origin, in frame i's axes) and the gravity vector $\\gamma_i$ in frame i follow from the
    parent's by the constant rotation $R_i$ and the joint's own rotation about z:
    $\\omega_i = (R_i R_z(q_i))^T \\omega_{i-1} + \\hat z \\dot q_i$,
    $v_i = (R_i R_z(q_i))^T (v_{i-1} + \\omega_{i-1} \\times p_i)$ (a prismatic joint:
    $R_z = I$, $p_i$ grows by $R_i \\hat z q_i$ and $v_i$ gains $\\hat z \\dot q_i$). Then
    $K = \\sum_i \\tfrac12 m_i |v_i + \\omega_i \\times c_i|^2
    + \\tfrac12 \\omega_i^T I_i \\omega_i$ and
    $P = -\\sum_i m_i (g \\cdot o_i + \\gamma_i \\cdot c_i)$, with the height of frame i's origin
    along gravity $g \\cdot o_i = g \\cdot o_{i-1} + \\gamma_{i-1} \\cdot p_i$.

    Only vectors travel down the chain: per state and joint there is one mix of two columns of
    a constant rotation (`turned`; the constants are `joint_frames`, computed once per chain)
    and no product of 3x3 matrices, which makes this L and its derivatives several times
    cheaper than composing link poses in the space frame (`forward_pass`, kept for the
    kinematics functions). The sweep is written once against a small vector algebra, in one
    of two representations chosen at trace time (`_scalar_sweep`): stacked (3,) arrays or
    scalar components. qd may also be a tuple of n scalars, and so may q in scalar components
    (the forms `lagrax.dynamics.lagrangian` differentiates in: `_velocities`, `_positions`).
    """
    return sweep(chain)(q, qd)


def sweep(chain: Chain):
    """`lagrangian` as a function `L(q, qd)` of the state alone, with the chain's constants
    (`joint_frames`, the masses and gravity, in the sweep's representation) formed once, here.

    The derivatives of `lagrax.dynamics.lagrangian` trace L many times (each column of M, the
    bias); with the constants formed outside those traces, none of them recomputes the joint
    frames or slices their entries again (arm6 forward dynamics: about a fifth fewer traced
    operations). They close over the constants, so derivatives in the chain's parameters pass
    through them as through any other value.
    """
    V = _Scalars if _scalar_sweep(chain) else _Stacked
    folded = chain.folded if V is _Scalars else None
    constants = folded._asdict() if folded is not None else dict.fromkeys(_Folded._fields)
    if any(x is None for x in constants.values()):  # some not folded: traced
        frames = joint_frames(chain)
        traced = {
            "rotation": [V.matrix(x) for x in frames.rotation],
            "offset": [V.vector(x) for x in frames.offset],
            "com": [V.vector(x) for x in frames.com],
            "inertia": [V.matrix(x) for x in frames.inertia],
            "mass": [chain.mass[i] for i in range(chain.n_dof)],
            "gravity": V.vector(chain.gravity),
        }
        constants = {k: traced[k] if x is None else x for k, x in constants.items()}
    links = list(
        zip(
            chain.joint_types,
            *(constants[k] for k in ("rotation", "offset", "com", "inertia", "mass")),
            strict=True,
        )
    )
    gravity = constants["gravity"]

    def L(q, qd):
        cos, sin = V.cos_sin(q)
        w = v = V.zero()  # the base is at rest
        gamma, height = gravity, 0.0
        K = P = 0.0
        for i, (joint_type, R, p, com, inertia, m) in enumerate(links):
            c, s = (cos[i], sin[i]) if joint_type == REVOLUTE else (None, None)
            state = (w, v, gamma, height)
            # traced inline where known values save work: the first links (the base's zeros)
            # and every link of a folded chain (a jit's arguments would be traced)
            step = _link if folded is not None or any(map(_is_zero, state)) else _link_jit
            w, v, gamma, height, dK, dP = step(
                V, joint_type, R, p, com, inertia, m, c, s, q[i], qd[i], *state
            )
            K = K + dK
            P = P - dP
        return K - P

    return L


class _Folded(NamedTuple):
    """The constants of a chain's scalar sweep (`sweep`) as nested tuples of Python floats, in
    `_Scalars`' form (per link: rotation and inertia as row tuples, offset and com as 3-tuples;
    mass per link; gravity a 3-tuple), each None where it is not folded (it depends on a field
    that varies over a batch of plants: `_FOLDED_FROM`)."""

    rotation: tuple | None
    offset: tuple | None
    com: tuple | None
    inertia: tuple | None
    mass: tuple | None
    gravity: tuple | None


# Benchmark hooks (`bench_rollout.py --fold off|zeros`): `_FOLD` False leaves every chain
# unfolded; `_FOLD_UNITS` False folds the zeros alone (`_prod` multiplies by a known +-1).
_FOLD = True
_FOLD_UNITS = True

# the fields each folded constant is computed from
_FOLDED_FROM = {
    "rotation": {"screw", "home"},
    "offset": {"screw", "home"},
    "com": {"screw", "home", "com"},
    "inertia": {"screw", "home", "inertia"},
    "mass": {"mass"},
    "gravity": {"gravity"},
}


def fold(chain: Chain, *, batched: bool = False, host: Chain | None = None) -> Chain:
    """The chain with its scalar sweep's constants folded at trace time: `joint_frames`,
    masses and gravity as Python floats (`Chain.folded`), so that the sweep emits no operation
    for a product with an entry that is 0 or 1 (most of a real arm's: axes along the frames',
    diagonal inertias), which XLA does not remove (IEEE semantics: $0 \\cdot x$ is NaN for an
    infinite x). A chain in stacked form is returned as it is.

    For a chain compiled into a program (`batch_rollout(..., constant_system=True)`, the
    tuner's nominal plant); the values must be concrete. With `batched`, the chain is a batch
    of plants (a leading axis on every leaf) and only the constants that depend on fields the
    batch shares are folded (a batch of payloads: the rotations and offsets). Measured (arm6
    in scalars, rollouts with the plant compiled in, float32, 1,000 cycles; session 29, 2-core
    CPU, B = 2048): the lowered program 4,411 operations instead of 7,039, XLA's compile
    1.5-1.6 s instead of 1.9-2.3 s (the trace 0.4 s longer: every link is traced inline), a
    cycle 7,201 fused instructions instead of 16,873 closed over (`benchmarks/loop_body.py`);
    the run about as fast with lagrax's compiler options (`bench_rollout.py --fold off`) and
    2-3x faster under a plain `jax.jit` without them. On an H200 (B = 16384, session 30,
    `benchmarks/RESULTS-rollout.md`, with the joints' cosines and sines stored together:
    `_Scalars.cos_sin`): 656M steps/s against 427M unfolded in one run, XLA's compile 7.0-7.3
    s against 21.9 s. The results are equal to round-off (the folded constants' own products
    are taken in double precision). `host`: the chain's values as host arrays, where the
    caller has them already (`jax.tree_util.tree_map(np.asarray, chain)`), so they are not
    copied from the device again."""
    if not (_FOLD and _scalar_sweep(chain)):
        return chain
    host = jax.tree_util.tree_map(np.asarray, chain) if host is None else host
    arrays = {f: getattr(host, f) for f in _DATA_FIELDS}
    shared = set(arrays)
    if batched:  # one plant of the batch, and the fields the batch shares
        shared = {f for f, x in arrays.items() if bool(np.all(x == x[:1]))}
        arrays = {f: x[0] for f, x in arrays.items()}
    return _with_folded(chain, _folded(_Plant(dataclasses.replace(chain, **arrays), shared)))


class _Plant:
    """One plant (host arrays) and the fields to fold from, hashed and compared by those
    fields' values (shapes, dtypes and bytes): the key of `_folded`'s cache, small even for a
    batch of plants."""

    def __init__(self, chain: Chain, shared: set[str]):
        self.chain, self.shared = chain, frozenset(shared)
        self._key = (chain.joint_types, self.shared) + tuple(
            (f, x.dtype.str, x.shape, x.tobytes())
            for f in sorted(self.shared)
            for x in [np.asarray(getattr(chain, f))]
        )

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _Plant) and self._key == other._key


@functools.lru_cache(maxsize=64)
def _folded(plant: _Plant) -> _Folded:
    """`fold`'s constants, computed once per distinct plant, on the host's CPU: every
    `batch_rollout(..., constant_system=True)` call folds its plant, and uncached the frames'
    few dozen small eager operations cost 5.3 ms a call on the 2-core CPU (arm6 at B = 1
    returning the whole trajectory: 57.4k steps/s uncached, 147k cached) and about 0.14 s on
    an H200, where they ran on the GPU (arm6 at B = 16384: 93.7M steps/s against 479M
    unfolded; session 29)."""
    with jax.ensure_compile_time_eval(), jax.default_device(_host_device()):
        one = plant.chain
        constants = {**joint_frames(one)._asdict(), "mass": one.mass, "gravity": one.gravity}
        return _Folded(
            **{
                k: _tuples(np.asarray(constants[k], np.float64).tolist())
                if _FOLDED_FROM[k] <= plant.shared
                else None
                for k in _Folded._fields
            }
        )


def _host_device():
    """The host's CPU device, or None (the default device) where JAX runs without its CPU
    backend (`JAX_PLATFORMS=cuda`)."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


def replace(chain: Chain, **changes) -> Chain:
    """`dataclasses.replace(chain, **changes)` that keeps those of the chain's folded constants
    (`fold`) that depend on none of the changed fields: a payload (`with_payload`) or a mass
    scale (`scale_masses`) on a plant compiled in leaves its rotations and offsets folded."""
    out = dataclasses.replace(chain, **changes)
    if chain.folded is None:
        return out
    kept = {
        k: None if _FOLDED_FROM[k] & changes.keys() else x
        for k, x in chain.folded._asdict().items()
    }
    return _with_folded(out, _Folded(**kept))


def _with_folded(chain: Chain, folded: _Folded) -> Chain:
    out = dataclasses.replace(chain)
    object.__setattr__(out, "folded", folded)
    return out


def _tuples(x):
    return tuple(map(_tuples, x)) if isinstance(x, list) else x


def _link(V, joint_type, R, p, com, inertia, m, c, s, qi, qdi, w, v, gamma, height):
    """One link of `sweep`'s L: from the parent's body twist (w, v), gravity in its frame and
    its origin's height, link i's (w, v, gamma, height) and its kinetic and potential energy.
    c, s: cos and sin of a revolute joint's q_i (None for a prismatic one)."""
    if joint_type == REVOLUTE:
        R = V.turned(R, c, s)
    else:
        p = V.add(p, V.scaled_column(R, 2, qi))
    # R now takes frame i's axes to frame i-1's: V.mtv(R, x) is x in frame i's axes
    height = _sum(height, V.dot(gamma, p))
    gamma = V.mtv(R, gamma)
    v = V.mtv(R, V.add(v, V.cross(w, p)))
    w = V.mtv(R, w)
    if joint_type == REVOLUTE:
        w = V.plus_z(w, qdi)
    else:
        v = V.plus_z(v, qdi)
    v_com = V.add(v, V.cross(w, com))
    w_inertia = V.dot(w, V.mv(inertia, w))
    dK = 0.5 * (m * V.dot(v_com, v_com) + w_inertia)
    dP = m * _sum(height, V.dot(gamma, com))
    return w, v, gamma, height, dK, dP


# Jitted, for its trace: JAX caches a nested jit's trace and each of its derivative rules, so
# the links after the first ones (the same shapes) are traced once per transformation instead
# of once per link; XLA inlines the calls. Measured (2-core CPU, session 18, arm6 reverse-mode
# gain gradient, `.trace` in turns in one process): 3.4-3.7 s instead of 4.7-6.1 s stacked,
# 6.0-7.2 s instead of 10.3-10.9 s in scalars; rollouts and gradients as fast or faster, the
# results equal to round-off.
_link_jit = jax.jit(_link, static_argnums=(0, 1))


def _check_chain(chain) -> None:
    if not isinstance(chain, Chain):
        raise ValueError(f"expected a lagrax.dynamics.Chain, got {type(chain).__name__}")


_public = _checks.entry_point(_check_chain)
_public_link = _checks.entry_point(_check_chain, static_argnames="link")


def _link_index(chain: Chain, link: int) -> int:
    n = chain.n_dof
    if not -n <= link < n:
        raise ValueError(f"link index {link} out of range for a chain of {n} links")
    return link % n


@_public
def link_poses(chain: Chain, q) -> jax.Array:
    """Poses $T_i(q)$ of all link frames in the space frame, shape (n, 4, 4)."""
    R, p, _ = forward_pass(chain, _checks.vector(chain, q, "q"))
    return jax.vmap(lie.make_pose)(R, p)


@_public_link
def forward_kinematics(chain: Chain, q, link: int = -1) -> jax.Array:
    """Pose of a link frame: $T(q) = e^{[S_1]q_1} \\cdots e^{[S_k]q_k} M_k$, shape (4, 4).

    Args:
        chain: the chain.
        q: (n,) joint positions (rad or m).
        link: index of the link (default: the last one, the end effector).

    Example:
        >>> arm = planar_two_link(l1=1.0, l2=0.5)
        >>> T = forward_kinematics(arm, jnp.array([jnp.pi / 2, -jnp.pi / 2]))
        >>> print(T[:3, 3].round(4) + 0.0)  # the tip at (l2, l1)
        [0.5 1.  0. ]
    """
    q = _checks.vector(chain, q, "q")
    k = _link_index(chain, link)
    R, p, _ = forward_pass(chain, q)
    return lie.make_pose(R[k], p[k])


@_public_link
def space_jacobian(chain: Chain, q, link: int = -1) -> jax.Array:
    """Space Jacobian of a link, shape (6, n): $\\mathcal{V}_s = J_s(q) \\dot q$.

    Column j is $\\mathrm{Ad}_{e^{[S_1]q_1} \\cdots e^{[S_{j-1}]q_{j-1}}} S_j$ for the joints at or
    before the link and zero after it.

    Example:
        >>> arm = planar_two_link()
        >>> print(space_jacobian(arm, jnp.zeros(2))[:, 1])  # second joint at (1, 0, 0), about z
        [ 0. -1.  0.  0.  0.  1.]
    """
    q = _checks.vector(chain, q, "q")
    k = _link_index(chain, link)
    _, _, J = forward_pass(chain, q)
    return jnp.where(jnp.arange(chain.n_dof)[:, None] <= k, J, 0.0).T


@_public_link
def body_jacobian(chain: Chain, q, link: int = -1) -> jax.Array:
    """Body Jacobian of a link, shape (6, n): $J_b = \\mathrm{Ad}_{T^{-1}} J_s$, the twist
    expressed in the link's own frame."""
    return lie.adjoint_inverse(forward_kinematics(chain, q, link)) @ space_jacobian(chain, q, link)
