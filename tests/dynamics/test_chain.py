"""Product-of-exponentials kinematics: closed forms, autodiff of the forward kinematics, and
the refusal of impossible chains."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lagrax.dynamics import (
    body_jacobian,
    forward_kinematics,
    lie,
    link_poses,
    make_chain,
    planar_two_link,
    random_chain,
    space_jacobian,
)
from lagrax.dynamics.chain import _frame_along, _joint_transforms, joint_frames, lagrangian

TOL = 1e-12


def test_two_link_forward_kinematics_matches_closed_form():
    rng = np.random.default_rng(0)
    for _ in range(10):
        l1, l2 = rng.uniform(0.2, 2.0, size=2)
        q = rng.uniform(-np.pi, np.pi, size=2)
        arm = planar_two_link(l1=l1, l2=l2)
        T = link_poses(arm, jnp.asarray(q))
        elbow = [l1 * np.cos(q[0]), l1 * np.sin(q[0]), 0.0]
        tip = [elbow[0] + l2 * np.cos(q.sum()), elbow[1] + l2 * np.sin(q.sum()), 0.0]
        np.testing.assert_allclose(T[0, :3, 3], elbow, atol=TOL)
        np.testing.assert_allclose(T[1, :3, 3], tip, atol=TOL)
        np.testing.assert_allclose(T[1, :3, :3], lie.exp(jnp.array([0.0, 0.0, q.sum()])), atol=TOL)


@pytest.mark.parametrize("seed", range(4))
def test_joint_transform_equals_exponential_of_screw(seed):
    chain = random_chain(5, seed=seed, prismatic_fraction=0.5)
    q = jnp.asarray(np.random.default_rng(seed).uniform(-2, 2, size=5))
    assert "prismatic" in chain.joint_types and "revolute" in chain.joint_types
    R, p = _joint_transforms(chain, q)
    for i in range(5):
        np.testing.assert_allclose(
            lie.make_pose(R[i], p[i]), lie.exp(chain.screw[i] * q[i]), atol=TOL
        )


def test_forward_kinematics_is_product_of_exponentials():
    chain = random_chain(4, seed=3)
    q = jnp.array([0.3, -1.1, 0.7, 2.0])
    P = jnp.eye(4)
    for i in range(4):
        P = P @ lie.exp(chain.screw[i] * q[i])
        np.testing.assert_allclose(forward_kinematics(chain, q, i), P @ chain.home[i], atol=1e-12)


@pytest.mark.parametrize(
    "axis", [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0], [0.6, 0.0, -0.8], [1e-9, 0.0, -1.0]]
)
def test_frame_along_an_axis_is_a_rotation_with_that_axis_as_z(axis):
    a = jnp.asarray(axis, dtype=jnp.float64)
    a = a / jnp.linalg.norm(a)
    R = _frame_along(a)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=TOL)
    np.testing.assert_allclose(jnp.linalg.det(R), 1.0, atol=TOL)
    np.testing.assert_allclose(R[:, 2], a, atol=TOL)


@pytest.mark.parametrize("seed", range(3))
def test_joint_frame_lagrangian_equals_the_space_frame_energies(seed):
    # Independent route: body twists from body_jacobian (PoE, space frame), the spatial
    # inertia of each link about its own frame, COM heights from link_poses.
    chain = random_chain(5, seed=seed, prismatic_fraction=0.5)
    assert "prismatic" in chain.joint_types
    rng = np.random.default_rng(seed)
    q, qd = jnp.asarray(rng.normal(size=5)), jnp.asarray(rng.normal(size=5))
    poses = link_poses(chain, q)
    K = P = 0.0
    for i in range(5):
        v, w = jnp.split(body_jacobian(chain, q, i) @ qd, 2)
        m, c, inertia = chain.mass[i], chain.com[i], chain.inertia[i]
        v_com = v + jnp.cross(w, c)
        K += 0.5 * m * v_com @ v_com + 0.5 * w @ inertia @ w
        P -= m * chain.gravity @ (poses[i, :3, :3] @ c + poses[i, :3, 3])
    np.testing.assert_allclose(lagrangian(chain, q, qd), K - P, rtol=1e-12, atol=1e-12)
    frames = joint_frames(chain)  # each joint turns about (slides along) its frame's z axis
    for i, joint_type in enumerate(chain.joint_types):
        z = jnp.array([0, 0, 1.0, 0, 0, 0] if joint_type == "prismatic" else [0, 0, 0, 0, 0, 1.0])
        S = lie.adjoint(_joint_frame_pose(frames, i)) @ z
        np.testing.assert_allclose(S, chain.screw[i], atol=1e-12)


def test_joint_frames_build_no_identity_that_a_rollout_loop_would_keep():
    # XLA does not fold an iota-built identity, and on a GPU it kept C_1 = I^T R in the
    # rollout loop: three kernels in every control cycle (session 18).
    for chain in (planar_two_link(), random_chain(6, seed=0, prismatic_fraction=0.5)):
        jaxpr = jax.make_jaxpr(joint_frames)(chain)
        primitives = {eqn.primitive.name for eqn in jaxpr.jaxpr.eqns}
        assert "iota" not in primitives, primitives


def test_the_links_after_the_base_are_traced_once():
    # `chain._link_jit`: the links whose inputs no longer hold the base's known zeros (all but
    # the first two of a revolute chain) are calls of one jitted function with one trace.
    chain = random_chain(6, seed=1, prismatic_fraction=0.0)
    jaxpr = jax.make_jaxpr(lambda q, qd: lagrangian(chain, q, qd))(jnp.zeros(6), jnp.ones(6))
    calls = [
        eqn
        for eqn in jaxpr.jaxpr.eqns
        if eqn.primitive.name in ("pjit", "jit") and eqn.params["name"] == "_link"
    ]
    assert len(calls) == 4
    assert len({id(eqn.params["jaxpr"]) for eqn in calls}) == 1


def _joint_frame_pose(frames, i):
    T = jnp.eye(4)
    for k in range(i + 1):
        T = T @ lie.make_pose(frames.rotation[k], frames.offset[k])
    return T


@pytest.mark.parametrize("seed", range(2))
def test_jacobians_equal_autodiff_of_forward_kinematics(seed):
    """[J_s,i] = dT/dq_i T^-1 and [J_b,i] = T^-1 dT/dq_i, and J_s = Ad_T J_b."""
    n = 6
    chain = random_chain(n, seed=seed, prismatic_fraction=0.3)
    q = jnp.asarray(np.random.default_rng(seed).uniform(-2, 2, size=n))
    for link in (n - 1, 2):
        T = forward_kinematics(chain, q, link)
        dT = jax.jacfwd(forward_kinematics, argnums=1)(chain, q, link)  # (4, 4, n)
        Js, Jb = space_jacobian(chain, q, link), body_jacobian(chain, q, link)
        for i in range(n):
            np.testing.assert_allclose(lie.hat(Js[:, i]), dT[..., i] @ lie.inverse(T), atol=1e-11)
            np.testing.assert_allclose(lie.hat(Jb[:, i]), lie.inverse(T) @ dT[..., i], atol=1e-11)
        np.testing.assert_allclose(Js, lie.adjoint(T) @ Jb, atol=1e-11)
        np.testing.assert_allclose(Js[:, link + 1 :], 0.0, atol=0)


def test_space_jacobian_columns_at_home_are_the_screw_axes():
    chain = random_chain(5, seed=7)
    np.testing.assert_allclose(space_jacobian(chain, jnp.zeros(5)), chain.screw.T, atol=TOL)


def test_kinematics_under_jit_and_vmap():
    chain = random_chain(3, seed=2)
    qs = jnp.asarray(np.random.default_rng(0).normal(size=(4, 3)))
    fk = jax.jit(jax.vmap(forward_kinematics, in_axes=(None, 0)))
    np.testing.assert_allclose(fk(chain, qs), np.stack([forward_kinematics(chain, q) for q in qs]))


def test_builders_default_to_the_enabled_float_width_and_keep_explicit_dtypes():
    assert planar_two_link().dtype == jnp.float64  # conftest enables x64
    arm32 = planar_two_link(dtype=jnp.float32)
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(arm32))
    assert forward_kinematics(arm32, jnp.zeros(2, jnp.float32)).dtype == jnp.float32


def test_chain_is_a_pytree_with_static_structure():
    chain = random_chain(3, seed=1)
    leaves, treedef = jax.tree_util.tree_flatten(chain)
    assert len(leaves) == 8  # screw, home, mass, com, inertia, gravity, viscous, coulomb
    rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
    assert rebuilt.joint_types == chain.joint_types and rebuilt.names == chain.names


def _two_link_fields(**overrides):
    arm = planar_two_link()
    fields = dict(
        screw=arm.screw,
        home=arm.home,
        mass=arm.mass,
        com=arm.com,
        inertia=arm.inertia,
        gravity=arm.gravity,
        names=("a", "b"),
    )
    fields.update(overrides)
    return fields


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"mass": jnp.array([1.0, -2.0])}, r"link 'b': mass must be positive, got -2.0"),
        ({"mass": jnp.array([0.0, 1.0])}, r"link 'a': mass must be positive"),
        ({"mass": jnp.array([1.0, jnp.nan])}, r"Chain.mass has non-finite entries"),
        ({"mass": jnp.ones(3)}, r"Chain.screw must have shape \(3, 6\)"),
        (
            {"inertia": jnp.array([jnp.eye(3), [[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]])},
            r"link 'b': rotational inertia must be symmetric",
        ),
        (
            {"inertia": jnp.array([jnp.eye(3), -jnp.eye(3)])},
            r"link 'b': rotational inertia must be positive semi-definite",
        ),
        (
            {"inertia": jnp.array([jnp.diag(jnp.array([0.1, 0.1, 0.5])), jnp.eye(3)])},
            r"link 'a': principal moments .* violate the triangle inequality",
        ),
        (
            {"screw": jnp.array([[0, 0, 0, 0, 0, 2.0], [0, -1.0, 0, 0, 0, 1]])},
            r"link 'a': a revolute screw axis needs a unit rotation part",
        ),
        (
            {"home": jnp.stack([2.0 * jnp.eye(4), jnp.eye(4)])},
            r"link 'a': home pose must be a rigid transform",
        ),
        ({"gravity": jnp.zeros(2)}, r"Chain.gravity must have shape \(3,\)"),
        ({"names": ("a",)}, r"one name per link \(2\)"),
    ],
)
def test_impossible_chains_are_refused(overrides, match):
    with pytest.raises(ValueError, match=match):
        make_chain(**_two_link_fields(**overrides))


def test_joint_type_errors():
    with pytest.raises(ValueError, match="joint type must be 'revolute' or 'prismatic'"):
        make_chain(**_two_link_fields(), joint_types=("revolute", "ball"))
    with pytest.raises(ValueError, match="prismatic screw axis needs w = 0 and |v| = 1"):
        make_chain(**_two_link_fields(), joint_types=("revolute", "prismatic"))


def test_bad_kinematics_inputs_are_refused():
    arm = planar_two_link()
    with pytest.raises(
        ValueError, match=r"q must have shape \(2,\) for a 2-DoF system, got \(3,\)"
    ):
        forward_kinematics(arm, jnp.zeros(3))
    with pytest.raises(ValueError, match=r"batch with jax.vmap"):
        space_jacobian(arm, jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="link index 2 out of range for a chain of 2 links"):
        forward_kinematics(arm, jnp.zeros(2), link=2)
    with pytest.raises(ValueError, match="random_chain needs n_dof >= 1"):
        random_chain(0)
    with pytest.raises(ValueError, match="planar_two_link needs positive link lengths"):
        planar_two_link(l2=0.0)  # M would be singular
