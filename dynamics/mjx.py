"""The MJX bridge: read MuJoCo models into chains, write chains as MJCF, check against MJX.

Three groups of functions:

- Import and export: `from_mjcf` (MJCF text, a file path, a `.urdf` file through MuJoCo's own
  compiler, or a `mujoco.MjModel`), `from_urdf`, `to_mjcf`; the shipped models `load_model`,
  `model_xml`, `model_names`.
- Cross-checks against MJX, pure functions usable from tests, notebooks and users' code:
  `mjx_model`, `mjx_dynamics` (one state), `dynamics_errors` (one state, vmappable) and
  `compare_dynamics` (a batch, reduced to maxima), `mjx_rollout` (a trajectory).
- The documentation of what MJX's integrators do, below, so that lagrax's own integrators can
  reproduce them to round-off.

Coordinates: lagrax's q is MuJoCo's qpos and qd its qvel, joint for joint (for a serial chain
MuJoCo numbers the joints root to tip, which is the chain's order). A joint's `ref` is honoured:
MuJoCo measures a hinge or slide from `qpos0 = ref`, and `from_mjcf` reads the home poses at
qpos = 0, so the chain and MuJoCo agree at every q.

## What MJX's integrators do

With no constraint rows (the models written by `to_mjcf` disable contacts and constraints),
one `mjx.step(m, d)` of time step h from $(t_k, q_k, v_k)$ with generalised force
$\\tau_k$ in `d.qfrc_applied` (and `ctrl` held) first calls `mjx.forward`, which computes
$a(q, v) = M(q)^{-1} (\\tau_k - h(q, v) - D v)$ (a Cholesky solve; h is `qfrc_bias`, the
recursive Newton-Euler $C(q, v) v + G(q)$, and D the joint damping), and then:

**Euler** (`integrator="Euler"`, semi-implicit, also called symplectic Euler):

$$a_k = a(q_k, v_k), \\quad v_{k+1} = v_k + h\\, a_k, \\quad q_{k+1} = q_k + h\\, v_{k+1},
\\quad t_{k+1} = t_k + h.$$

The position update uses the *new* velocity. Joint damping D (lagrax's viscous friction
$f_v$) is a passive force $-D v$ in `qfrc_passive`, so $a(q, v) = M^{-1}(\\tau - h - D v)$,
which is lagrax's `forward_dynamics` with $\\tau_f = f_v \\odot \\dot q$. With the `eulerdamp`
flag on (MuJoCo's default) Euler instead integrates damping implicitly, replacing $a_k$ by
$(M + h D)^{-1}(\\tau - h - D v)$ (a second factorisation every step); that is a different
integrator whenever D != 0, so `to_mjcf` turns the flag off: the written model's Euler is
lagrax's explicit semi-implicit Euler, damping included (and with D = 0 nothing changes but
the saved factorisation). RK4 always evaluates damping explicitly, in every stage.

**RK4** (`integrator="RK4"`, the classic tableau $c = (0, \\tfrac12, \\tfrac12, 1)$,
$b = (\\tfrac16, \\tfrac13, \\tfrac13, \\tfrac16)$), with $\\tau_k$ held over the whole step:

$$\\begin{aligned}
(x_1, u_1) &= (q_k, v_k), & a_1 &= a(x_1, u_1),\\\\
(x_2, u_2) &= (q_k + \\tfrac h2 u_1,\\; v_k + \\tfrac h2 a_1), & a_2 &= a(x_2, u_2),\\\\
(x_3, u_3) &= (q_k + \\tfrac h2 u_2,\\; v_k + \\tfrac h2 a_2), & a_3 &= a(x_3, u_3),\\\\
(x_4, u_4) &= (q_k + h\\, u_3,\\; v_k + h\\, a_3), & a_4 &= a(x_4, u_4),
\\end{aligned}$$

$$q_{k+1} = q_k + h \\textstyle\\sum_i b_i u_i, \\qquad v_{k+1} = v_k + h \\sum_i b_i a_i,
\\qquad t_{k+1} = t_k + h.$$

In floating point MJX evaluates the stages as `q_k + h * (c_i * u_{i-1})` and
`v_k + h * (c_i * a_{i-1})`, the sums in the order $b_1 (\\cdot)_1 + b_2 (\\cdot)_2 + b_3
(\\cdot)_3 + b_4 (\\cdot)_4$ with the floats `1.0 / 6.0` and `1.0 / 3.0`, and the update as
`q_k + h * sum_u`, `v_k + h * sum_a` (Euler: `v_k + a_k * h`, then `q_k + h * v_{k+1}`). Fed
MJX's accelerations, an integrator that keeps these orders reproduces MJX's step bit for bit;
lagrax's accelerations differ from MJX's by round-off (other algorithms), so its trajectories
agree with MJX's to round-off and its growth (about 1e-11 rad over 2,000 steps of the 6-joint
arm, see the tests). The stage times $t_k + c_i h$ only matter to time-dependent model parts
(none here). Four `forward` calls per step.

After `mjx.step` the derived fields of `d` (qacc, qfrc_bias, the mass matrix, positions of
bodies) are stale: they belong to the state *before* the step (Euler) or to the last RK4 stage.
Only `time`, `qpos`, `qvel` (and `act`) are advanced. Call `mjx.forward` before reading them.
"""

import contextlib
import copy
import functools
import importlib.resources
import io
import os
import pathlib
from collections.abc import Callable
from typing import Any, NamedTuple
from xml.sax.saxutils import quoteattr

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco.mjx prints "Failed to import warp" to stdout when the optional GPU backend (warp) is
# absent; lagrax never uses that backend, and the message would land in every command's output.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx as _mjx

from lagrax.dynamics import _checks
from lagrax.dynamics import chain as _chain
from lagrax.dynamics._compile import jit
from lagrax.dynamics.lagrangian import (
    bias,
    coriolis_matrix,
    forward_dynamics,
    gravity,
    mass_matrix,
)

__all__ = [
    "from_mjcf",
    "from_urdf",
    "to_mjcf",
    "load_model",
    "model_xml",
    "model_names",
    "mjx_model",
    "mjx_dynamics",
    "dynamics_errors",
    "compare_dynamics",
    "mjx_rollout",
    "MjxRollout",
    "INERTIA_EPS",
]

INERTIA_EPS = 1e-12
"""Smallest principal moment (kg m^2) that `to_mjcf` writes. MuJoCo refuses a moving body with a
principal moment below mjMINVAL = 1e-15, so point masses and thin rods get this much; see
`to_mjcf` for the residual it leaves in M."""

_MODELS_PACKAGE = "lagrax.dynamics"
_MODELS_FOLDER = "models"

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)
_JOINT_KIND = {
    int(mujoco.mjtJoint.mjJNT_FREE): "free",
    int(mujoco.mjtJoint.mjJNT_BALL): "ball",
    _SLIDE: "slide",
    _HINGE: "hinge",
}
_DSBL = mujoco.mjtDisableBit


# --------------------------------------------------------------------------------------------
# Import: MJCF / URDF / MjModel -> Chain
# --------------------------------------------------------------------------------------------


def _compile(source) -> mujoco.MjModel:
    """A compiled `mujoco.MjModel` from MJCF/URDF text, a path, or an MjModel (returned as is)."""
    if isinstance(source, mujoco.MjModel):
        return source
    if isinstance(source, os.PathLike) or (
        isinstance(source, str) and not source.lstrip().startswith("<")
    ):
        path = pathlib.Path(source)
        if not path.is_file():
            raise ValueError(
                f"no model file at {str(path)!r}; expected MJCF or URDF text (starting with '<'), "
                f"the path of an existing .xml/.urdf file, or a mujoco.MjModel"
            )
        try:
            return mujoco.MjModel.from_xml_path(str(path))
        except ValueError as e:
            raise ValueError(f"MuJoCo could not compile {str(path)!r}: {e}") from e
    if isinstance(source, str):
        try:
            return mujoco.MjModel.from_xml_string(source)
        except ValueError as e:
            raise ValueError(f"MuJoCo could not compile the model text: {e}") from e
    raise ValueError(
        f"expected MJCF or URDF text, a file path or a mujoco.MjModel, got {type(source).__name__}"
    )


def _name(m: mujoco.MjModel, kind: str, i: int) -> str:
    name = getattr(m, kind)(i).name
    return repr(name) if name else f"#{i} (unnamed)"


def _disabled(m: mujoco.MjModel, *bits) -> bool:
    """Whether any of the disable flags is set."""
    return any(m.opt.disableflags & int(bit) for bit in bits)


def _geom_label(m: mujoco.MjModel, g: int) -> str:
    return f"geom {_name(m, 'geom', g)} of body {_name(m, 'body', int(m.geom_bodyid[g]))}"


def _first_contact_pair(m: mujoco.MjModel):
    """The first geom pair MuJoCo's collision detection would test, or None.

    Mirrors MuJoCo's broad-phase filter (as in `mjx._src.collision_driver`): explicit <pair>s,
    then geoms in different weld bodies with matching contype/conaffinity bits, skipping
    <exclude>d body pairs and parent-child pairs (unless filterparent is disabled; the world
    body is never a "parent" for this filter).
    """
    if m.npair:
        return int(m.pair_geom1[0]), int(m.pair_geom2[0]), "an explicit <contact><pair>"
    excluded = set(int(s) for s in m.exclude_signature)
    filterparent = not _disabled(m, _DSBL.mjDSBL_FILTERPARENT)
    for g1 in range(m.ngeom):
        for g2 in range(g1 + 1, m.ngeom):
            if not (
                (m.geom_contype[g1] & m.geom_conaffinity[g2])
                or (m.geom_contype[g2] & m.geom_conaffinity[g1])
            ):
                continue
            b1, b2 = sorted((int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])))
            if (b1 << 16) + b2 in excluded:
                continue
            w1, w2 = int(m.body_weldid[b1]), int(m.body_weldid[b2])
            if w1 == w2:
                continue
            w1_parent = int(m.body_weldid[m.body_parentid[w1]])
            w2_parent = int(m.body_weldid[m.body_parentid[w2]])
            if filterparent and w1 and w2 and (w1 == w2_parent or w2 == w1_parent):
                continue
            both_planes = m.geom_type[g1] == m.geom_type[g2] == int(mujoco.mjtGeom.mjGEOM_PLANE)
            if both_planes:
                continue
            return g1, g2, "contype/conaffinity"
    return None


def _refuse_unsupported(m: mujoco.MjModel, *, ignore_contacts: bool, ignore_limits: bool):
    """Raise NotImplementedError naming the first element lagrax does not model.

    Joint damping is read as viscous friction (`from_mjcf`). The other passive joint properties
    (armature, stiffness, polynomials) are refused whatever the flags say, and damping is
    refused under a `spring` or `damper` disable flag, because MuJoCo C and MJX treat those
    flags differently (MJX-NOTES: MJX 3.17 drops all passive forces for either one).
    Constraint-type features (limits, friction loss, equality, contacts) are refused only when
    they can act, i.e. unless the `constraint` flag (or their own flag) is disabled.
    """
    constraints_on = not _disabled(m, _DSBL.mjDSBL_CONSTRAINT)
    fix_passive = "set it to 0 (lagrax models rigid-body dynamics only; add such forces as tau)"
    for j in range(m.njnt):
        joint = f"joint {_name(m, 'joint', j)} (in body {_name(m, 'body', int(m.jnt_bodyid[j]))})"
        kind = _JOINT_KIND.get(int(m.jnt_type[j]), str(m.jnt_type[j]))
        if int(m.jnt_type[j]) not in (_HINGE, _SLIDE):
            raise NotImplementedError(
                f"{joint} is a {kind} joint; lagrax models serial chains of hinge and slide joints "
                f"only. Replace it with hinge/slide joints in nested bodies."
            )
        dof = int(m.jnt_dofadr[j])
        if m.dof_damping[dof] != 0.0 and _disabled(m, _DSBL.mjDSBL_SPRING, _DSBL.mjDSBL_DAMPER):
            raise NotImplementedError(
                f"{joint} has damping={m.dof_damping[dof]:g} and the model disables springs or "
                f'dampers (<flag spring/damper="disable"/>), which MuJoCo C and MJX apply '
                f"differently (MJX drops all passive forces for either flag): remove the flag "
                f"(lagrax reads damping as viscous friction) or set the damping to 0"
            )
        for field, value in (
            ("armature", m.dof_armature[dof]),
            ("stiffness", m.jnt_stiffness[j]),
        ):
            if value != 0.0:
                raise NotImplementedError(f"{joint} has {field}={value:g}; {fix_passive}")
        for field, values in (
            ("damping polynomial (dampingpoly)", m.dof_dampingpoly[dof]),
            ("stiffness polynomial (stiffnesspoly)", m.jnt_stiffnesspoly[j]),
        ):
            if np.any(values != 0.0):
                raise NotImplementedError(f"{joint} has a {field} {values}; {fix_passive}")
        frictionloss_on = constraints_on and not _disabled(m, _DSBL.mjDSBL_FRICTIONLOSS)
        if frictionloss_on and m.dof_frictionloss[dof] != 0.0:
            raise NotImplementedError(
                f"{joint} has frictionloss={m.dof_frictionloss[dof]:g}; MuJoCo's friction loss is "
                f"a constraint (dry friction that sticks), which lagrax does not model (its "
                f"Coulomb friction, Chain.coulomb, slides: f_c sgn(qd)): set it to 0 or disable "
                f'constraints (<flag constraint="disable"/>), and give the chain Coulomb friction '
                f"with lagrax.dynamics.with_friction if that is what you mean"
            )
        limits_on = constraints_on and not _disabled(m, _DSBL.mjDSBL_LIMIT)
        if limits_on and m.jnt_limited[j] and not ignore_limits:
            raise NotImplementedError(
                f"{joint} is limited (range [{m.jnt_range[j, 0]:g}, {m.jnt_range[j, 1]:g}]) and "
                f"constraints are enabled; lagrax does not model joint limits. Remove the range, "
                f'disable limits (<option><flag limit="disable"/></option>, or '
                f"model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_LIMIT on an MjModel), or "
                f"pass ignore_limits=True to read the free dynamics"
            )
    for b in range(1, m.nbody):
        if m.body_gravcomp[b] != 0.0:
            raise NotImplementedError(
                f"body {_name(m, 'body', b)} has gravcomp={m.body_gravcomp[b]:g}; lagrax does not "
                f"model gravity compensation forces: set it to 0"
            )
    if m.ntendon:
        raise NotImplementedError(
            f"the model has {m.ntendon} tendon(s), the first {_name(m, 'tendon', 0)}; lagrax does "
            f"not model tendons: remove the <tendon> section"
        )
    equality_on = constraints_on and not _disabled(m, _DSBL.mjDSBL_EQUALITY)
    if m.neq and equality_on:
        kind = mujoco.mjtEq(int(m.eq_type[0])).name.removeprefix("mjEQ_").lower()
        raise NotImplementedError(
            f"the model has {m.neq} equality constraint(s), the first {_name(m, 'eq', 0)} of type "
            f"{kind!r}; lagrax models open serial chains: remove the <equality> section or "
            f'disable constraints (<flag constraint="disable"/>)'
        )
    if m.nflex:
        raise NotImplementedError(
            f"the model has {m.nflex} flex(es), the first {_name(m, 'flex', 0)}; lagrax models "
            f"rigid serial chains only: remove them"
        )
    if m.nplugin:
        raise NotImplementedError(
            f"the model uses {m.nplugin} plugin instance(s); plugins may add forces that lagrax "
            f"does not model: remove them"
        )
    if m.opt.density != 0.0 or m.opt.viscosity != 0.0:
        raise NotImplementedError(
            f"<option> sets fluid density={m.opt.density:g}, viscosity={m.opt.viscosity:g}; lagrax "
            f"does not model fluid forces: set both to 0"
        )
    contacts_on = constraints_on and not _disabled(m, _DSBL.mjDSBL_CONTACT)
    if contacts_on and not ignore_contacts:
        pair = _first_contact_pair(m)
        if pair is not None:
            g1, g2, why = pair
            raise NotImplementedError(
                f"contacts are enabled and {_geom_label(m, g1)} can collide with "
                f"{_geom_label(m, g2)} ({why}); lagrax does not model contact. Disable contacts "
                f'(<option><flag contact="disable"/></option>, or model.opt.disableflags |= '
                f"mujoco.mjtDisableBit.mjDSBL_CONTACT on an MjModel, e.g. one compiled from a "
                f'URDF), set contype="0" conaffinity="0" on the geoms, or pass '
                f"ignore_contacts=True to read the contact-free dynamics"
            )


def _serial_order(m: mujoco.MjModel) -> list[int]:
    """Moving bodies (those with a joint) from root to tip, or NotImplementedError if branching.

    `link[b]` is body b's nearest ancestor-or-self with a joint (0 for the world): a jointless
    body is welded to it. MuJoCo numbers bodies so that parents come first.
    """
    link = [0] * m.nbody
    child_of: dict[int, int] = {}
    for b in range(1, m.nbody):
        parent_link = link[int(m.body_parentid[b])]
        if m.body_jntnum[b] == 0:
            link[b] = parent_link
            continue
        link[b] = b
        if m.body_jntnum[b] > 1:
            joints = [_name(m, "joint", int(m.body_jntadr[b]) + k) for k in range(m.body_jntnum[b])]
            raise NotImplementedError(
                f"body {_name(m, 'body', b)} has {m.body_jntnum[b]} joints ({', '.join(joints)}); "
                f"a lagrax link carries one joint and MuJoCo needs mass on every moving body, so "
                f"this cannot be split losslessly: give each joint its own body with its own mass"
            )
        if parent_link in child_of:
            parent = "the world" if parent_link == 0 else f"body {_name(m, 'body', parent_link)}"
            raise NotImplementedError(
                f"bodies {_name(m, 'body', child_of[parent_link])} and {_name(m, 'body', b)} both "
                f"hang from {parent}: the tree branches, and lagrax models serial chains only "
                f"(each body has at most one descendant chain carrying joints)"
            )
        child_of[parent_link] = b
    for b in range(1, m.nbody):
        if m.body_mocapid[b] >= 0 and any(
            link[c] != 0 and _is_ancestor(m, b, c) for c in range(b + 1, m.nbody)
        ):
            raise NotImplementedError(
                f"body {_name(m, 'body', b)} is a mocap body carrying the chain; lagrax chains are "
                f"fixed to the world: make it an ordinary body"
            )
    order, b = [], 0
    while b in child_of:
        b = child_of[b]
        order.append(b)
    if not order:
        raise ValueError(
            "the model has no joints: a lagrax Chain needs at least one hinge or slide"
        )
    return order


def _is_ancestor(m: mujoco.MjModel, a: int, b: int) -> bool:
    while b > 0:
        b = int(m.body_parentid[b])
        if b == a:
            return True
    return False


def from_mjcf(source, *, ignore_contacts: bool = False, ignore_limits: bool = False, dtype=None):
    """Read a serial chain from a MuJoCo model.

    Uses the compiled `mujoco.MjModel`, so every way MJCF can state an orientation
    (quat/euler/axisangle/xyaxes/zaxis), `<default>` classes, `childclass`, `<include>` and
    inertias from `fullinertia` are resolved by MuJoCo itself, not by hand-parsed XML. MuJoCo's
    kinematics at qpos = 0 gives, for each moving body i, its frame $M_i$ (`xpos`, `xmat`), its
    joint's axis $\\omega_i$ and anchor $r_i$ in the world (`xaxis`, `xanchor`), and the screw
    axis $S_i = (-\\omega_i \\times r_i, \\omega_i)$ (hinge) or $(\\omega_i, 0)$ (slide).
    The inertial of each body (`body_mass`, `body_ipos`, `body_iquat`, `body_inertia`) is
    expressed in its link's frame; jointless bodies are welded to their nearest moving ancestor
    (masses add, inertias by the parallel-axis theorem), or to the world, where they are ignored.
    Gravity is `opt.gravity` (zero if the gravity flag is disabled). Joint `damping` (MuJoCo's
    `dof_damping`, the passive force $-D \\dot q$) becomes the chain's viscous friction
    `viscous`, and `coulomb` is 0. MuJoCo's Euler integrates damping implicitly unless the
    model disables `eulerdamp` (`to_mjcf` does), so a damped model's Euler trajectories match
    lagrax's (explicit) Euler only with that flag off; its RK4 always matches. Actuators are
    ignored: lagrax's generalised forces are inputs.

    Args:
        source: MJCF text, URDF text, a path to an .xml or .urdf file, or a `mujoco.MjModel`.
        ignore_contacts: read a model whose geoms can collide anyway, as if contacts were off.
        ignore_limits: read a model with joint limits anyway, as if they were off.
        dtype: floating dtype of the chain (default as in `make_chain`).

    Returns:
        A `Chain` with one link per moving body, named after the bodies; q is MuJoCo's qpos.

    Raises:
        ValueError: when the file is missing or malformed (MuJoCo's message, with its line),
            or has no joint.
        NotImplementedError: naming the element, for what lagrax does not model: ball and free
            joints, bodies with several joints, branching trees, mocap bodies carrying the chain,
            tendons, equality constraints, flexes, plugins, fluid forces, gravity compensation,
            joint armature/stiffness, damping polynomials, damping under a spring/damper disable
            flag, friction loss (a constraint), and (unless ignored) joint limits and contacts
            left enabled between bodies.

    Example:
        >>> arm = from_mjcf(model_xml("two_link"))
        >>> arm.names, arm.joint_types
        (('link1', 'link2'), ('revolute', 'revolute'))
    """
    m = _compile(source)
    _refuse_unsupported(m, ignore_contacts=ignore_contacts, ignore_limits=ignore_limits)
    order = _serial_order(m)
    d = mujoco.MjData(m)
    d.qpos[:] = 0.0
    mujoco.mj_kinematics(m, d)

    link_of = {b: b for b in order}
    for b in range(1, m.nbody):
        if b not in link_of:
            link_of[b] = link_of.get(int(m.body_parentid[b]), 0)

    screw, home, mass, com, inertia, types, names, viscous = [], [], [], [], [], [], [], []
    damper_off = _disabled(m, _DSBL.mjDSBL_DAMPER)  # then damping is 0 (or refused above)
    for b in order:
        j = int(m.body_jntadr[b])
        viscous.append(0.0 if damper_off else float(m.dof_damping[int(m.jnt_dofadr[j])]))
        w, r = np.array(d.xaxis[j]), np.array(d.xanchor[j])
        if m.jnt_type[j] == _HINGE:
            screw.append(np.concatenate([-np.cross(w, r), w]))
            types.append(_chain.REVOLUTE)
        else:
            screw.append(np.concatenate([w, np.zeros(3)]))
            types.append(_chain.PRISMATIC)
        R, p = np.array(d.xmat[b]).reshape(3, 3), np.array(d.xpos[b])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, p
        home.append(pose)
        # Welded inertials, all in the world frame at q = 0, then into the link frame.
        parts = [c for c in range(1, m.nbody) if link_of[c] == b and m.body_mass[c] > 0.0]
        masses = np.array([m.body_mass[c] for c in parts])
        coms = np.array([d.xipos[c] for c in parts])
        total = masses.sum() if parts else 0.0
        c_world = (masses[:, None] * coms).sum(0) / total if total > 0 else p
        I_world = np.zeros((3, 3))
        for k, c in enumerate(parts):
            Rc = np.array(d.ximat[c]).reshape(3, 3)
            r_c = coms[k] - c_world
            I_world += Rc @ np.diag(m.body_inertia[c]) @ Rc.T
            I_world += masses[k] * (r_c @ r_c * np.eye(3) - np.outer(r_c, r_c))
        mass.append(total)
        com.append(R.T @ (c_world - p))
        I_link = R.T @ I_world @ R
        inertia.append(0.5 * (I_link + I_link.T))
        names.append(m.body(b).name or f"body{b}")
    gravity = np.zeros(3) if _disabled(m, _DSBL.mjDSBL_GRAVITY) else np.array(m.opt.gravity)
    return _chain.make_chain(
        np.array(screw),
        np.array(home),
        np.array(mass),
        np.array(com),
        np.array(inertia),
        gravity,
        joint_types=types,
        names=names,
        viscous=np.array(viscous),
        dtype=dtype,
    )


def from_urdf(path, *, ignore_contacts: bool = False, ignore_limits: bool = False, dtype=None):
    """Read a serial chain from a URDF file through MuJoCo's URDF compiler.

    Same as `from_mjcf` on the path (see there for what is read and refused). URDF cannot say
    "no contacts", and its collision geoms and joint limits become MuJoCo geoms and limits: pass
    `ignore_contacts=True` / `ignore_limits=True` to read the free rigid-body dynamics, or
    compile it yourself (`mujoco.MjModel.from_xml_path`), edit the MjModel (e.g.
    `model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT`) and pass that.

    Raises:
        ValueError: when the file is missing or is not a URDF (no `<robot>` element).
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"no URDF file at {str(path)!r}")
    if "<robot" not in path.read_text(errors="replace"):
        raise ValueError(f"{str(path)!r} is not a URDF file: it has no <robot> element")
    return from_mjcf(
        path, ignore_contacts=ignore_contacts, ignore_limits=ignore_limits, dtype=dtype
    )


# --------------------------------------------------------------------------------------------
# Export: Chain -> MJCF
# --------------------------------------------------------------------------------------------


def _num(x) -> str:
    """Shortest decimal that reads back as the same float64 (strtod is exact)."""
    return repr(float(x))


def _nums(xs) -> str:
    return " ".join(_num(x) for x in np.ravel(xs))


def _quat(R) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return q


def to_mjcf(
    chain,
    *,
    timestep: float = 0.002,
    integrator: str = "Euler",
    inertia_eps: float = INERTIA_EPS,
    model_name: str = "lagrax_chain",
) -> str:
    """MJCF for a chain, which MuJoCo and MJX load to the chain's dynamics.

    One body per link, nested root to tip, each body frame the link frame $M_i$ at q = 0 (so
    `from_mjcf(to_mjcf(chain))` gives back the same fields); the joint axis and anchor are
    $S_i$ taken into that frame, $\\mathrm{Ad}_{M_i^{-1}} S_i$. The model is a plain rigid-body
    ODE: contacts and constraints disabled, zero armature, friction loss and stiffness, no
    joint limits, an explicit `<inertial>` with `fullinertia` (and
    `inertiafromgeom="false"`, `boundmass="0"`, `boundinertia="0"`, `balanceinertia="false"`
    so the compiler keeps it), and a visual sphere at each COM that never collides. A motor
    with gear 1 and no control or force range drives each joint, so `ctrl` (or
    `qfrc_applied`) is the generalised force $\\tau$. Float64 values are written exactly.

    Friction: the chain's viscous friction $f_v$ is written as joint `damping`, and the
    `eulerdamp` flag is disabled, so MuJoCo's Euler treats damping explicitly as lagrax does
    (module docstring); MuJoCo's `qfrc_passive` is then $-f_v \\odot \\dot q$ and `qacc` is
    lagrax's `forward_dynamics`. Coulomb friction has no MuJoCo counterpart (`frictionloss` is a
    constraint that sticks, with its own solver, not the sliding $f_c\\,\\mathrm{sgn}(\\dot q)$),
    so a chain with nonzero `coulomb` is refused rather than exported with other dynamics.

    Point masses: MuJoCo refuses a moving body whose principal moments are below 1e-15, so
    every principal moment smaller than `inertia_eps` is raised to `inertia_eps`. That changes
    M by at most `inertia_eps` per link and axis; for the lecture's two-link arm (point masses,
    both joints about z) the MuJoCo model's mass matrix is exactly
    $M + \\epsilon \\begin{bmatrix} 2 & 1 \\\\ 1 & 1 \\end{bmatrix}$ ($\\epsilon$ = 1e-12 by
    default), and G and the Coriolis terms are unchanged.

    Args:
        chain: the chain (concrete values, not traced ones).
        timestep: `<option timestep>`, s.
        integrator: `<option integrator>` ("Euler", "RK4", "implicitfast", ...).
        inertia_eps: the smallest principal moment written, kg m^2 (>= 1e-15).
        model_name: the `<mujoco model>` attribute.

    Returns:
        MJCF text.

    Raises:
        ValueError: for traced values, a revolute screw with nonzero pitch (a helical joint,
            which MJCF cannot express), Coulomb friction, duplicate link names, or
            `inertia_eps` below MuJoCo's bound.

    Example:
        >>> from lagrax.dynamics import planar_two_link
        >>> xml = to_mjcf(planar_two_link())
        >>> m = mujoco.MjModel.from_xml_string(xml)
        >>> m.nv, m.body_mass[1:].tolist()
        (2, [1.0, 1.0])
    """
    if not isinstance(chain, _chain.Chain):
        raise ValueError(f"to_mjcf expects a lagrax.dynamics.Chain, got {type(chain).__name__}")
    if not _checks.concrete(chain):
        raise ValueError("to_mjcf needs concrete values; it cannot be called on a traced chain")
    if not inertia_eps >= 1e-15:
        raise ValueError(f"inertia_eps must be >= 1e-15 (MuJoCo's mjMINVAL), got {inertia_eps}")
    if len(set(chain.names)) != len(chain.names):
        raise ValueError(f"link names must be unique for MJCF, got {chain.names}")
    screw, home, mass, com, inertia, gravity, viscous, coulomb = (
        np.asarray(getattr(chain, f), np.float64)
        for f in ("screw", "home", "mass", "com", "inertia", "gravity", "viscous", "coulomb")
    )
    if np.any(coulomb != 0.0):
        raise ValueError(
            f"the chain has Coulomb friction {coulomb}, which MuJoCo cannot express (its "
            f"frictionloss is a sticking constraint, not f_c sgn(qd)); export the rest with "
            f"lagrax.dynamics.with_friction(chain, coulomb=0.0) and keep in mind that the "
            f"MuJoCo model then lacks it"
        )
    lines = [
        f"<mujoco model={quoteattr(model_name)}>",
        "  <!-- written by lagrax.dynamics.to_mjcf: a plain rigid-body ODE (no contacts, no",
        "       constraints, no armature/friction loss/springs, no limits; joint damping is",
        "       lagrax's viscous friction, explicit in Euler as eulerdamp is disabled). -->",
        '  <compiler angle="radian" autolimits="true" inertiafromgeom="false" boundmass="0"'
        ' boundinertia="0" balanceinertia="false"/>',
        f'  <option timestep="{_num(timestep)}" integrator={quoteattr(integrator)}'
        f' gravity="{_nums(gravity)}">',
        '    <flag contact="disable" constraint="disable" eulerdamp="disable"/>',
        "  </option>",
        "  <worldbody>",
    ]
    parent = np.eye(4)
    for i, (jt, name) in enumerate(zip(chain.joint_types, chain.names, strict=True)):
        T = home[i]
        rel = np.linalg.solve(parent, T)  # parent^-1 T: the body pose in its parent's frame
        R, p = T[:3, :3], T[:3, 3]
        v, w = screw[i, :3], screw[i, 3:]
        indent = "  " * (i + 2)
        if jt == _chain.REVOLUTE:
            pitch = float(w @ v)
            if abs(pitch) > 1e-9 * max(1.0, float(np.linalg.norm(v))):
                raise ValueError(
                    f"link {name!r}: revolute screw axis S = {screw[i]} has pitch w.v = {pitch:g}; "
                    f"a helical joint cannot be written in MJCF (expected v = -w x r)"
                )
            r = np.cross(w, v)  # the point on the axis closest to the origin: v = -w x r
            joint = f'type="hinge" pos="{_nums(R.T @ (r - p))}" axis="{_nums(R.T @ w)}"'
        else:
            joint = f'type="slide" pos="0 0 0" axis="{_nums(R.T @ v)}"'
        moments, Q = np.linalg.eigh(0.5 * (inertia[i] + inertia[i].T))
        I = inertia[i] + Q @ np.diag(np.maximum(inertia_eps - moments, 0.0)) @ Q.T
        radius = 0.02 * float(np.cbrt(mass[i]))
        lines += [
            f'{indent}<body name={quoteattr(name)} pos="{_nums(rel[:3, 3])}"'
            f' quat="{_nums(_quat(rel[:3, :3]))}">',
            f'{indent}  <joint name={quoteattr(name + "_joint")} {joint} limited="false"'
            f' damping="{_num(viscous[i])}" armature="0" frictionloss="0" stiffness="0"/>',
            f'{indent}  <inertial pos="{_nums(com[i])}" mass="{_num(mass[i])}"'
            f' fullinertia="{_nums([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])}"/>',
            f'{indent}  <geom type="sphere" size="{_num(radius)}" pos="{_nums(com[i])}"'
            ' contype="0" conaffinity="0" group="1"/>',
        ]
        parent = T
    for i in reversed(range(chain.n_dof)):
        lines.append("  " * (i + 2) + "</body>")
    lines += ["  </worldbody>", "  <actuator>"]
    for name in chain.names:
        lines.append(
            f"    <motor name={quoteattr(name + '_motor')} joint={quoteattr(name + '_joint')}"
            ' gear="1" ctrllimited="false" forcelimited="false"/>'
        )
    lines += ["  </actuator>", "</mujoco>", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Shipped models
# --------------------------------------------------------------------------------------------


def _models_dir():
    return importlib.resources.files(_MODELS_PACKAGE).joinpath(_MODELS_FOLDER)


def model_names() -> tuple[str, ...]:
    """Names of the models shipped in `lagrax/dynamics/models/*.xml`, sorted.

    Example:
        >>> model_names()
        ('arm6', 'planar_3link', 'two_link')
    """
    return tuple(
        sorted(
            f.name.removesuffix(".xml") for f in _models_dir().iterdir() if f.name.endswith(".xml")
        )
    )


def model_xml(name: str) -> str:
    """The MJCF text of a shipped model (see `model_names`).

    Raises:
        ValueError: for an unknown name, listing the known ones.
    """
    if name not in model_names():
        raise ValueError(f"unknown model {name!r}; shipped models are {model_names()}")
    return _models_dir().joinpath(f"{name}.xml").read_text()


def load_model(name: str, *, dtype=None):
    """A shipped model as a `Chain` (`from_mjcf` of its MJCF).

    - "two_link": the lecture's arm, m1 = m2 = 1 kg at the ends of massless 1 m links, both
      joints about z, q measured from the x axis, gravity along -y. Equal to `planar_two_link()`
      up to the point-mass inertia 1e-12 kg m^2 that MuJoCo requires (`to_mjcf` explains).
    - "planar_3link": three uniform rods (0.5, 0.4, 0.3 m; 2, 1.5, 1 kg) in the x-y plane,
      joints about z, gravity along -y.
    - "arm6": a 6-joint spatial arm with UR5-like proportions and masses (shoulder 0.089 m
      above the base, 0.425 m upper arm, 0.392 m forearm, 3-axis wrist; 3.7, 8.39, 2.28, 1.22,
      1.22 and 0.19 kg links plus a 0.3 kg tool welded to the last), inertias of solid cylinders,
      gravity along -z.

    Example:
        >>> load_model("arm6").n_dof
        6
    """
    return from_mjcf(model_xml(name), dtype=dtype)


# --------------------------------------------------------------------------------------------
# Cross-checks against MJX
# --------------------------------------------------------------------------------------------


def mjx_model(source, *, timestep: float | None = None, integrator: str | None = None):
    """Compile a chain or a MuJoCo model for MJX: `(mj_model, mjx_model)`.

    The MJX model's dtype is float64 if `jax_enable_x64` is on when this is called, float32
    otherwise (MJX decides at `put_model`).

    Args:
        source: a `Chain` (written with `to_mjcf`), MJCF/URDF text, a path or a `mujoco.MjModel`.
            No refusal checks are made on MuJoCo models; `mjx.put_model` makes its own.
        timestep: if given, replaces `opt.timestep` (s).
        integrator: if given, replaces `opt.integrator`: "euler", "rk4" or "implicitfast".

    Returns:
        The `mujoco.MjModel` and the `mjx.Model` made from it by `mjx.put_model`.
    """
    if isinstance(source, _chain.Chain):
        m = mujoco.MjModel.from_xml_string(to_mjcf(source))
    else:
        m = _compile(source)
        if timestep is not None or integrator is not None:
            m = copy.deepcopy(m)  # the caller's MjModel is left as it was
    if timestep is not None:
        m.opt.timestep = timestep
    if integrator is not None:
        m.opt.integrator = _integrator_type(integrator)
    return m, _mjx.put_model(m)


_INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}


def _integrator_type(name: str):
    try:
        return _INTEGRATORS[name.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"integrator must be one of {tuple(_INTEGRATORS)}, got {name!r}") from None


def _as_model_dtype(name: str, x, shape: tuple, dtype):
    """x as a `dtype` array of `shape`, or a ValueError (never a silent downcast)."""
    x = jnp.asarray(x)
    if x.shape != shape:
        raise ValueError(f"{name} must have shape {shape} for this model, got {x.shape}")
    if jnp.finfo(jnp.result_type(x, float)).bits > jnp.finfo(dtype).bits:
        raise ValueError(
            f"{name} is {x.dtype} but the MJX model is {dtype}; enable jax_enable_x64 before "
            f"mjx_model/put_model, or pass {dtype} inputs"
        )
    return x.astype(dtype)


def _check_mjx_model(m) -> None:
    """Refuse anything but an `mjx.Model`, naming the usual slip: `mjx_model(...)` returns the
    pair `(mj_model, mjx_model)`, and its second item is the one MJX steps."""
    if isinstance(m, _mjx.Model):
        return
    hint = ""
    if isinstance(m, tuple):
        hint = "; mjx_model(...) returns (mj_model, mjx_model): pass its second item"
    elif isinstance(m, mujoco.MjModel):
        hint = "; make one with mjx_model(mj_model)[1] or mujoco.mjx.put_model(mj_model)"
    raise TypeError(f"expected an mjx.Model, got {type(m).__name__}{hint}")


def _state_for(m, q, qd, tau):
    """MJX data at (q, qd) with qfrc_applied = tau."""
    _check_mjx_model(m)
    d = _mjx.make_data(m)
    q, qd, tau = (
        _as_model_dtype(k, x, (m.nv,), d.qpos.dtype)
        for k, x in zip(("q", "qd", "tau"), (q, qd, tau), strict=True)
    )
    return d.replace(qpos=q, qvel=qd, qfrc_applied=tau)


def mjx_dynamics(mjx_model, q, qd, tau) -> dict[str, jax.Array]:
    """MJX's dynamics quantities at one state, in lagrax's names.

    `mjx.forward` at (q, qd, tau) gives M (`mjx.full_m`), the bias $h = C\\dot q + G$
    (`qfrc_bias`, recursive Newton-Euler) and the forward dynamics $\\ddot q$ (`qacc`); then
    `mjx.fwd_velocity` with qvel = 0 on the same positions gives $G$ (`qfrc_bias` at rest).
    MJX never forms C; `coriolis` is $C(q, \\dot q)\\, \\dot q = h - G$.

    Args:
        mjx_model: an `mjx.Model` with nv = n (hinge/slide joints).
        q, qd, tau: (n,) state and generalised force.

    Returns:
        dict with "mass_matrix" (n, n), "bias", "gravity", "coriolis", "forward_dynamics" (n,).
    """
    d = _mjx.forward(mjx_model, _state_for(mjx_model, q, qd, tau))
    d0 = _mjx.fwd_velocity(mjx_model, d.replace(qvel=jnp.zeros_like(d.qvel)))
    return {
        "mass_matrix": _mjx.full_m(mjx_model, d),
        "bias": d.qfrc_bias,
        "gravity": d0.qfrc_bias,
        "coriolis": d.qfrc_bias - d0.qfrc_bias,
        "forward_dynamics": d.qacc,
    }


def _lagrax_dynamics(chain, q, qd, tau) -> dict[str, jax.Array]:
    """lagrax's public functions, each on its own (so each is checked)."""
    return {
        "mass_matrix": mass_matrix(chain, q),
        "bias": bias(chain, q, qd),
        "gravity": gravity(chain, q),
        "coriolis": coriolis_matrix(chain, q, qd) @ qd,
        "forward_dynamics": forward_dynamics(chain, q, qd, tau),
    }


_QUANTITIES = ("mass_matrix", "bias", "gravity", "coriolis", "forward_dynamics")


def dynamics_errors(chain, mjx_model, q, qd, tau) -> dict[str, jax.Array]:
    """Errors of lagrax's dynamics against MJX's at one state (pure; batch with `jax.vmap`).

    For each quantity X in "mass_matrix" (M), "bias" ($h = C \\dot q + G$), "gravity" (G),
    "coriolis" ($C \\dot q$: lagrax's Christoffel-symbol `coriolis_matrix` times $\\dot q$ against
    MJX's $h - G$, as MJX never forms C) and "forward_dynamics" ($\\ddot q$): the absolute
    error $\\max |X_{lagrax} - X_{MJX}|$ (over entries) and the normwise relative error
    $\\max |X_{lagrax} - X_{MJX}| / \\max |X_{MJX}|$ (0 where both are 0).

    Args:
        chain: the lagrax chain.
        mjx_model: its MJX model (e.g. `mjx_model(chain)[1]`), same joint order.
        q, qd, tau: (n,) state and generalised force.

    Returns:
        dict with keys "<quantity>_abs" and "<quantity>_rel", scalars.
    """
    ours = _lagrax_dynamics(chain, q, qd, tau)
    theirs = mjx_dynamics(mjx_model, q, qd, tau)
    out = {}
    for k in _QUANTITIES:
        err = jnp.max(jnp.abs(ours[k] - theirs[k]))
        scale = jnp.max(jnp.abs(theirs[k]))
        out[f"{k}_abs"] = err
        out[f"{k}_rel"] = jnp.where(err == 0, 0.0, err / jnp.where(scale == 0, 1.0, scale))
        out[f"{k}_rel"] = jnp.where((scale == 0) & (err > 0), jnp.inf, out[f"{k}_rel"])
    return out


# A cross-check runs once per model, so its compile time is what a user waits for: on CPU XLA's
# optimisation level 0 compiles these graphs 3-4x faster (a 6-joint arm: ~18 s instead of ~60 s
# on a 2-core CPU) and runs them about as fast at the batch sizes of a check.
_CHECK_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


@functools.partial(jit, compiler_options=_CHECK_COMPILER_OPTIONS)
def _batch_errors(chain, mjx_model, qs, qds, taus):
    return jax.vmap(dynamics_errors, in_axes=(None, None, 0, 0, 0))(chain, mjx_model, qs, qds, taus)


def compare_dynamics(chain, mjx_model, qs, qds, taus, *, per_state: bool = False) -> dict:
    """Largest errors of lagrax's M, h, G, C qd and forward dynamics against MJX over a batch.

    `jax.vmap` of `dynamics_errors` over the states, jitted (the compiled function is reused
    for the same chain structure, model and batch shape; compiled at XLA optimisation level 0,
    since compile time dominates a one-off check), reduced to the maxima.

    Args:
        chain: the lagrax chain.
        mjx_model: its MJX model (e.g. `mjx_model(chain)[1]`).
        qs, qds, taus: (B, n) states and generalised forces.
        per_state: return each state's errors, (B,) arrays, instead of the maxima (for
            histograms; the same compiled function).

    Returns:
        dict with "<quantity>_abs" and "<quantity>_rel" for the quantities of
        `dynamics_errors` (Python floats, the maxima over the batch, or (B,) numpy arrays if
        `per_state`), and "states" = B.

    Example:
        >>> arm = load_model("two_link")
        >>> qs, qds, taus = np.random.default_rng(0).normal(size=(3, 4, 2))
        >>> errs = compare_dynamics(arm, mjx_model(arm)[1], qs, qds, taus)
        >>> errs["mass_matrix_rel"] < 1e-4 and errs["bias_rel"] < 1e-4  # 1e-4: also float32
        True
    """
    _check_mjx_model(mjx_model)
    if getattr(chain, "n_dof", mjx_model.nv) != mjx_model.nv:
        raise ValueError(
            f"the chain has {chain.n_dof} joints but the MJX model {mjx_model.nv} degrees of "
            "freedom: compare a chain with its own model (mjx_model(chain)[1])"
        )
    qs, qds, taus = (jnp.asarray(x) for x in (qs, qds, taus))
    if qs.ndim != 2 or qs.shape != qds.shape or qs.shape != taus.shape:
        raise ValueError(
            f"qs, qds, taus must all have shape (B, n), got {qs.shape}, {qds.shape}, {taus.shape}"
        )
    errors = _batch_errors(chain, mjx_model, qs, qds, taus)
    reduce = np.asarray if per_state else (lambda v: float(jnp.max(v)))
    out: dict = {k: reduce(v) for k, v in errors.items()}
    out["states"] = int(qs.shape[0])
    return out


class MjxRollout(NamedTuple):
    """A trajectory from `mjx_rollout`, T steps.

    Attributes:
        t: (T + 1,) MJX's clock, s (accumulated as t += dt, starting at 0).
        q: (T + 1, n) positions, including the initial state.
        qd: (T + 1, n) velocities, including the initial state.
        tau: (T, n) the generalised force applied over each step.
        finite: () True if every q and qd is finite (False flags a diverged rollout).
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    tau: jax.Array
    finite: jax.Array


def mjx_rollout(
    mjx_model,
    q0,
    qd0,
    *,
    dt,
    steps: int,
    integrator: str = "euler",
    torques=None,
    controller: Callable | None = None,
    controller_state: Any = None,
    unroll: int = 1,
) -> MjxRollout:
    """Step MJX from (q0, qd0) under given torques or a controller: a `lax.scan` of `mjx.step`.

    At step k (k = 0 .. steps - 1) the generalised force is `torques[k]`, or
    `tau_k, state = controller(t_k, q_k, qd_k, state)` evaluated at the state at the start of
    the step (zero if neither is given); it goes into `qfrc_applied` and is held over the step
    (all four RK4 stages). `ctrl` stays 0. Euler and RK4 do exactly what the module docstring
    says; only `qpos`/`qvel`/`time` are read after each step, so the stale fields are never used.

    Jitted, with `steps`, `integrator` and `controller` static: keep one controller function
    object (not a fresh lambda per call) to reuse the compiled rollout. Batch with `jax.vmap`.

    Args:
        mjx_model: an `mjx.Model` (e.g. `mjx_model(chain)[1]`).
        q0, qd0: (n,) initial state.
        dt: time step h, s (replaces `opt.timestep`; may be traced).
        steps: number of steps T.
        integrator: "euler" (semi-implicit) or "rk4".
        torques: (T, n) generalised forces, one per step.
        controller: a pure function `(t, q, qd, state) -> (tau, state)`, t a scalar, q, qd and
            tau (n,), state any pytree (or None).
        controller_state: the controller's initial state.
        unroll: steps per iteration of the compiled loop (`lax.scan`'s unroll; static).

    Returns:
        An `MjxRollout` (t, q, qd with T + 1 rows; tau with T rows; finite).

    Raises:
        ValueError: for an unknown integrator, both torques and controller, a torques array of
            the wrong shape, or inputs of higher precision than the model.
        TypeError: if mjx_model is not an `mjx.Model` (the pair `mjx_model(...)` returns, say).
    """
    _check_mjx_model(mjx_model)
    if integrator.lower() not in ("euler", "rk4"):
        raise ValueError(f"integrator must be 'euler' or 'rk4', got {integrator!r}")
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if isinstance(unroll, bool) or not isinstance(unroll, int) or unroll < 1:
        raise ValueError(f"unroll must be a positive int, got {unroll!r}")
    if torques is not None and controller is not None:
        raise ValueError("give torques or a controller, not both")
    if torques is not None:
        torques = jnp.asarray(torques)
        if torques.shape != (steps, mjx_model.nv):
            raise ValueError(
                f"torques must have shape (steps, n) = ({steps}, {mjx_model.nv}), "
                f"got {torques.shape}"
            )
    return _rollout(
        mjx_model,
        q0,
        qd0,
        dt,
        torques,
        controller_state,
        steps=steps,
        integrator=integrator.lower(),
        controller=controller,
        unroll=unroll,
    )


@functools.partial(jit, static_argnames=("steps", "integrator", "controller", "unroll"))
def _rollout(m, q0, qd0, dt, torques, controller_state, *, steps, integrator, controller, unroll):
    d0 = _state_for(m, q0, qd0, jnp.zeros(m.nv))
    dtype = d0.qpos.dtype
    m = m.tree_replace(
        {"opt.integrator": _INTEGRATORS[integrator], "opt.timestep": jnp.asarray(dt, dtype)}
    )
    if torques is None:
        xs = jnp.zeros((steps, m.nv), dtype)
    else:
        xs = _as_model_dtype("torques", torques, (steps, m.nv), dtype)

    def step(carry, tau_k):
        d, state = carry
        if controller is not None:
            tau_k, state = controller(d.time, d.qpos, d.qvel, state)
            tau_k = jnp.asarray(tau_k, dtype)
        d = _mjx.step(m, d.replace(qfrc_applied=tau_k))
        return (d, state), (d.time, d.qpos, d.qvel, tau_k)

    _, (t, q, qd, tau) = jax.lax.scan(step, (d0, controller_state), xs, unroll=unroll)
    t = jnp.concatenate([d0.time[None], t])
    q = jnp.concatenate([d0.qpos[None], q])
    qd = jnp.concatenate([d0.qvel[None], qd])
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
    return MjxRollout(t=t, q=q, qd=qd, tau=tau, finite=finite)
