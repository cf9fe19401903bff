"""Serial chains: product-of-exponentials kinematics and the energies of their links.

A `Chain` of n joints holds, per link i (Modern Robotics, ch. 4 and 8):

- `screw[i]` (6,): the space-frame screw axis $S_i = (v_i, \\omega_i)$ of joint i at q = 0;
  revolute: $|\\omega_i| = 1$, $v_i = -\\omega_i \\times r_i$ for a point $r_i$ on the axis;
  prismatic: $\\omega_i = 0$, $|v_i| = 1$.
- `home[i]` (4, 4): the pose $M_i$ of link i's frame in the space frame at q = 0.
- `mass[i]` (), `com[i]` (3,) (centre of mass in link i's frame) and `inertia[i]` (3, 3)
  (rotational inertia about the COM, in link i's axes).
- `gravity` (3,): the gravitational acceleration in the space frame.

The link poses are $T_i(q) = e^{[S_1] q_1} \\cdots e^{[S_i] q_i} M_i$ and the space twist of
link i is $\\mathcal{V}_i = \\sum_{j \\le i} J_{s,j}(q)\\, \\dot q_j$ with
$J_{s,j} = \\mathrm{Ad}_{e^{[S_1]q_1} \\cdots e^{[S_{j-1}]q_{j-1}}} S_j$. The kinetic energy is
$K = \\sum_i \\tfrac12 m_i |\\dot p_{c,i}|^2 + \\tfrac12 \\omega_{b,i}^T I_i \\omega_{b,i}$ and
the potential $P = -\\sum_i m_i\\, g \\cdot p_{c,i}$; `lagrax.dynamics.lagrangian` takes
M, C and G from $L = K - P$ by autodiff.

Units are SI (m, kg, kg m^2, rad, m/s^2).
"""

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lagrax.dynamics import _checks, lie

__all__ = [
    "Chain",
    "make_chain",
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


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["screw", "home", "mass", "com", "inertia", "gravity"],
    meta_fields=["joint_types", "names"],
)
@dataclasses.dataclass(frozen=True)
class Chain:
    """A serial chain of revolute and prismatic joints (a pytree).

    Array fields are traced leaves, so `jax.grad` reaches masses, inertias and geometry;
    `joint_types` and `names` are static. Build one with `make_chain` (which validates) or a
    builder (`planar_two_link`, `random_chain`, `from_mjcf`).

    Attributes:
        screw: (n, 6) space-frame screw axes (v, w) at q = 0.
        home: (n, 4, 4) home poses of the link frames.
        mass: (n,) link masses, kg.
        com: (n, 3) centres of mass in the link frames, m.
        inertia: (n, 3, 3) rotational inertias about the COMs in the link axes, kg m^2.
        gravity: (3,) gravitational acceleration in the space frame, m/s^2.
        joint_types: "revolute" or "prismatic" for each joint (static).
        names: a name for each link (static).
    """

    screw: jax.Array
    home: jax.Array
    mass: jax.Array
    com: jax.Array
    inertia: jax.Array
    gravity: jax.Array
    joint_types: tuple[str, ...]
    names: tuple[str, ...]

    @property
    def n_dof(self) -> int:
        return len(self.joint_types)

    @property
    def dtype(self):
        return self.mass.dtype


def _default_dtype(dtype):
    # float64 when jax_enable_x64 is on, float32 otherwise; an explicit dtype is kept.
    return jax.dtypes.canonicalize_dtype(jnp.float64 if dtype is None else dtype)


def _is_concrete(*xs) -> bool:
    """Values can be checked in Python unless they are being traced (jit, grad, vmap)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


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
    }
    for field, shape in expected.items():
        value = getattr(chain, field)
        if value.shape != shape:
            raise ValueError(f"Chain.{field} must have shape {shape} for {n} joints, got {value.shape}")
        if not jnp.issubdtype(value.dtype, jnp.floating):
            raise ValueError(f"Chain.{field} must be a floating array, got dtype {value.dtype}")
    if len(chain.names) != n:
        raise ValueError(f"Chain needs one name per link ({n}), got {len(chain.names)}")
    if not _is_concrete(*jax.tree_util.tree_leaves(chain)):
        return  # traced values (grad through a builder) cannot be inspected here
    values = {f: np.asarray(getattr(chain, f), dtype=np.float64) for f in expected}
    for field, value in values.items():
        if not np.all(np.isfinite(value)):
            raise ValueError(f"Chain.{field} has non-finite entries: {value}")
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
        dtype: floating dtype of every array; default float64 under `jax_enable_x64`,
            float32 otherwise.

    Raises:
        ValueError: on a wrong shape, a non-finite value, a non-positive mass, an inertia that
            is not a physical rotational inertia, a screw axis that is not unit length, or a
            home pose that is not a rigid transform.
    """
    dtype = _default_dtype(dtype)
    arrays = [jnp.asarray(x, dtype=dtype) for x in (screw, home, mass, com, inertia, gravity)]
    n = arrays[2].shape[0] if arrays[2].ndim == 1 else -1
    if n < 1:
        raise ValueError(f"mass must be a vector with one entry per link, got shape {arrays[2].shape}")
    joint_types = tuple(joint_types) if joint_types is not None else (REVOLUTE,) * n
    names = tuple(names) if names is not None else tuple(f"link{i + 1}" for i in range(n))
    chain = Chain(*arrays, joint_types=joint_types, names=names)
    _validate(chain)
    return chain


def planar_two_link(m1=1.0, m2=1.0, l1=1.0, l2=1.0, g=9.81, *, dtype=None) -> Chain:
    """The lecture's planar two-link arm.

    Point masses m1, m2 at the ends of massless links l1, l2; both joints turn about z; q1 is
    measured from the x axis, q2 relative to link 1; gravity g along -y, so $P = m g y$. Its
    closed form (Modern Robotics eq. 8.9), with $c_2 = \\cos q_2$:

    $M = \\begin{bmatrix} m_1 l_1^2 + m_2 (l_1^2 + 2 l_1 l_2 c_2 + l_2^2) & m_2 (l_1 l_2 c_2 + l_2^2)
    \\\\ m_2 (l_1 l_2 c_2 + l_2^2) & m_2 l_2^2 \\end{bmatrix}$,
    $G = \\begin{bmatrix} (m_1 + m_2) g l_1 \\cos q_1 + m_2 g l_2 \\cos(q_1 + q_2) \\\\
    m_2 g l_2 \\cos(q_1 + q_2) \\end{bmatrix}$.

    Every argument may be a traced scalar, so `jax.grad` reaches masses and lengths.

    Example:
        >>> from lagrax.dynamics import mass_matrix, gravity
        >>> arm = planar_two_link()
        >>> mass_matrix(arm, jnp.zeros(2))  # [[m1 + 4 m2, 2 m2], [2 m2, m2]] at c2 = 1
        Array([[5., 2.],
               [2., 1.]], dtype=float32)
        >>> gravity(arm, jnp.zeros(2))  # [(m1 + 2 m2) g, m2 g]
        Array([29.43,  9.81], dtype=float32)
    """
    dtype = _default_dtype(dtype)
    m1, m2, l1, l2, g = (jnp.asarray(x, dtype=dtype) for x in (m1, m2, l1, l2, g))
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    screw = jnp.stack(
        [
            jnp.stack([zero, zero, zero, zero, zero, one]),
            jnp.stack([zero, -l1, zero, zero, zero, one]),  # v = -w x (l1, 0, 0)
        ]
    )
    eye = jnp.eye(3, dtype=dtype)
    home = jnp.stack(
        [lie.make_pose(eye, jnp.stack([l1, zero, zero])), lie.make_pose(eye, jnp.stack([l1 + l2, zero, zero]))]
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


def _joint_transform(joint_type: str, S, q):
    """$e^{[S] q}$ as (R, p) for a unit screw axis: Rodrigues without division (the angle is q
    itself), so it is exact and smooth at q = 0 with no special case."""
    v, w = S[:3], S[3:]
    if joint_type == PRISMATIC:
        return jnp.eye(3, dtype=S.dtype), v * q
    W = lie.hat(w)
    W2 = W @ W
    s, c = jnp.sin(q), jnp.cos(q)
    R = jnp.eye(3, dtype=S.dtype) + s * W + (1.0 - c) * W2
    p = q * v + (1.0 - c) * (W @ v) + (q - s) * (W2 @ v)
    return R, p


def _forward_pass(chain: Chain, q, qd=None):
    """One sweep down the chain: every link's pose, space Jacobian column and space twist.

    Returns:
        A list over links of (R, p, J, V): link frame rotation (3, 3) and origin (3,) in the
        space frame, the space Jacobian column of its joint (6,), and its space twist (6,)
        (None when qd is None).
    """
    dtype = jnp.result_type(chain.screw, q)
    R, p = jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype=dtype)
    V = None if qd is None else jnp.zeros(6, dtype=jnp.result_type(dtype, qd))
    links = []
    for i, joint_type in enumerate(chain.joint_types):
        S = chain.screw[i]
        J = lie.transform_twist(lie.make_pose(R, p), S)  # Ad_{P_{i-1}} S_i
        if qd is not None:
            V = V + J * qd[i]
        Rj, pj = _joint_transform(joint_type, S, q[i])
        p = p + R @ pj
        R = R @ Rj
        M = chain.home[i]
        links.append((R @ M[:3, :3], p + R @ M[:3, 3], J, V))
    return links


def kinetic_energy(chain: Chain, q, qd):
    """$K = \\sum_i \\tfrac12 m_i |v_{c,i}|^2 + \\tfrac12 \\omega_{b,i}^T I_i \\omega_{b,i}$, with
    $v_{c,i} = v_i + \\omega_i \\times p_{c,i}$ from link i's space twist $(v_i, \\omega_i)$."""
    K = 0.0
    for i, (R, p, _, V) in enumerate(_forward_pass(chain, q, qd)):
        v, w = V[:3], V[3:]
        p_c = p + R @ chain.com[i]
        v_c = v + jnp.cross(w, p_c)
        w_b = R.T @ w
        K = K + 0.5 * chain.mass[i] * jnp.dot(v_c, v_c) + 0.5 * w_b @ chain.inertia[i] @ w_b
    return K


def potential_energy(chain: Chain, q):
    """$P = -\\sum_i m_i\\, g \\cdot p_{c,i}(q)$ (the lecture's $m g y$ for gravity along -y)."""
    P = 0.0
    for i, (R, p, _, _) in enumerate(_forward_pass(chain, q)):
        P = P - chain.mass[i] * jnp.dot(chain.gravity, p + R @ chain.com[i])
    return P


def _link_index(chain: Chain, link: int) -> int:
    n = chain.n_dof
    if not -n <= link < n:
        raise ValueError(f"link index {link} out of range for a chain of {n} links")
    return link % n


def link_poses(chain: Chain, q) -> jax.Array:
    """Poses $T_i(q)$ of all link frames in the space frame, shape (n, 4, 4)."""
    return jnp.stack([lie.make_pose(R, p) for R, p, _, _ in _forward_pass(chain, q)])


def forward_kinematics(chain: Chain, q, link: int = -1) -> jax.Array:
    """Pose of a link frame: $T(q) = e^{[S_1]q_1} \\cdots e^{[S_k]q_k} M_k$, shape (4, 4).

    Args:
        chain: the chain.
        q: (n,) joint positions (rad or m).
        link: index of the link (default: the last one, the end effector).

    Example:
        >>> arm = planar_two_link(l1=1.0, l2=0.5)
        >>> forward_kinematics(arm, jnp.array([jnp.pi / 2, -jnp.pi / 2]))[:3, 3].round(6)
        Array([0.5, 1. , 0. ], dtype=float32)
    """
    q = _checks.vector(chain, q, "q")
    R, p, _, _ = _forward_pass(chain, q)[_link_index(chain, link)]
    return lie.make_pose(R, p)


def space_jacobian(chain: Chain, q, link: int = -1) -> jax.Array:
    """Space Jacobian of a link, shape (6, n): $\\mathcal{V}_s = J_s(q) \\dot q$.

    Column j is $\\mathrm{Ad}_{e^{[S_1]q_1} \\cdots e^{[S_{j-1}]q_{j-1}}} S_j$ for the joints at or
    before the link and zero after it.

    Example:
        >>> arm = planar_two_link()
        >>> space_jacobian(arm, jnp.zeros(2))[:, 1]  # second joint at (1, 0, 0), about z
        Array([ 0., -1.,  0.,  0.,  0.,  1.], dtype=float32)
    """
    q = _checks.vector(chain, q, "q")
    k = _link_index(chain, link)
    columns = [J if j <= k else jnp.zeros_like(J) for j, (_, _, J, _) in enumerate(_forward_pass(chain, q))]
    return jnp.stack(columns, axis=1)


def body_jacobian(chain: Chain, q, link: int = -1) -> jax.Array:
    """Body Jacobian of a link, shape (6, n): $J_b = \\mathrm{Ad}_{T^{-1}} J_s$, the twist
    expressed in the link's own frame."""
    return lie.adjoint_inverse(forward_kinematics(chain, q, link)) @ space_jacobian(chain, q, link)
