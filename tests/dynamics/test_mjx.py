"""The MJX bridge against MuJoCo's C engine and MJX itself, in float64.

Independent truths: MuJoCo's recursive Newton-Euler (`qfrc_bias`) and composite rigid body
mass matrix (`mj_fullM`, `mjx.full_m`), the lecture's closed form, and, for rollouts, a minimal
semi-implicit Euler / classic RK4 stepper written here on `lagrax.dynamics.forward_dynamics`.

Compile time dominates these tests on a small CPU (a 6-joint `forward_dynamics` compiles in
~13 s at XLA's default optimisation level and ~4 s at level 0, and runs about as fast at these
sizes), so every jit here asks for level 0 (`jit` below); a jit nested inside (`mjx_rollout`'s)
is compiled as part of the outer one, with its options.
"""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from lagrax.dynamics import (
    INERTIA_EPS,
    MjxRollout,
    bias,
    compare_dynamics,
    forward_dynamics,
    from_mjcf,
    from_urdf,
    link_poses,
    load_model,
    make_chain,
    mass_matrix,
    mjx_dynamics,
    mjx_model,
    mjx_rollout,
    model_names,
    model_xml,
    planar_two_link,
    random_chain,
    to_mjcf,
)

REL = 1e-8  # the tolerance for M and the bias against MuJoCo (float64)
FAST_COMPILE = {"xla_backend_optimization_level": 0}
FIELDS = ("screw", "home", "mass", "com", "inertia", "gravity")


def jit(f, **kwargs):
    return jax.jit(f, compiler_options=FAST_COMPILE, **kwargs)


def _lagrax_M_h(chain, qs, qds):
    return jax.vmap(lambda q, qd: (mass_matrix(chain, q), bias(chain, q, qd)))(qs, qds)


lagrax_M_h = jit(_lagrax_M_h)  # one jitted function: a chain structure compiles once per session
batched_mjx = jit(jax.vmap(mjx_dynamics, in_axes=(None, 0, 0, 0)))


def mujoco_M_h(m: mujoco.MjModel, qs, qds):
    """MuJoCo C: dense M (mj_fullM, MuJoCo 4 signature) and qfrc_bias at each state."""
    d = mujoco.MjData(m)
    Ms, hs = [], []
    for q, qd in zip(qs, qds, strict=True):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        Ms.append(M)
        hs.append(d.qfrc_bias.copy())
    return np.array(Ms), np.array(hs)


def rel_err(a, b):
    """Normwise relative error per state: max |a - b| / max |b| over each state's entries."""
    a, b = np.asarray(a), np.asarray(b)
    axes = tuple(range(1, a.ndim))
    return np.abs(a - b).max(axis=axes) / np.abs(b).max(axis=axes)


def states(n, count, seed, *, scale=1.5):
    """Random (q, qd) with one zero-velocity row, so qfrc_bias = G is checked too."""
    rng = np.random.default_rng(seed)
    qs, qds = rng.uniform(-scale, scale, size=(2, count, n))
    qds[0] = 0.0
    return qs, qds


# --------------------------------------------------------------------------------------------
# A model that uses what MJCF offers: every orientation syntax, defaults and childclass, joint
# ref, fullinertia, jointless bodies welded to a link and to the world, gravity off-axis. Its
# links are named and typed like random_chain(4, seed=1004) (link1..4; hinge, slide, hinge,
# slide), and the URDF below like random_chain(2, seed=1002), so that lagrax's compiled
# functions are shared (names and joint types are a chain's static structure).
# --------------------------------------------------------------------------------------------

EXOTIC = """
<mujoco model="exotic">
  <compiler angle="degree" inertiafromgeom="false"/>
  <option gravity="0.3 -2 -9.5"><flag contact="disable" constraint="disable"/></option>
  <default>
    <default class="arm"><joint type="hinge" axis="0 1 0"/></default>
  </default>
  <worldbody>
    <body name="table" pos="1 1 0"><inertial pos="0 0 0" mass="9" diaginertia="1 1 1"/></body>
    <body name="base" pos="0.1 0.2 0.3" euler="10 20 30">
      <inertial pos="0 0 0" mass="5" diaginertia="1 1 1"/>
      <body name="link1" pos="0 0 0.2" axisangle="1 1 0 30" childclass="arm">
        <joint name="ja" pos="0.05 0 0" ref="15"/>
        <inertial pos="0.1 0.02 -0.03" quat="0.9 0.1 0.3 0.2" mass="1.2"
                  diaginertia="0.02 0.03 0.04"/>
        <body name="a_cover" pos="0.2 0 0" xyaxes="0 1 0 -1 0 0">
          <inertial pos="0.01 0 0" mass="0.4" fullinertia="0.002 0.003 0.004 0.0001 0 0.0002"/>
          <body name="link2" pos="0.1 0 0" zaxis="0 1 1">
            <joint name="jb" type="slide" axis="1 0 1" ref="0.05"/>
            <inertial pos="0 0.1 0" mass="0.8" fullinertia="0.01 0.012 0.015 0.001 0.002 -0.001"/>
            <body name="link3" pos="0 0.3 0" euler="0 90 0">
              <joint name="jc" axis="0 0 1" pos="0 0.02 0"/>
              <inertial pos="0.15 0 0" mass="0.5" diaginertia="0.005 0.004 0.003"/>
              <body name="link4" pos="0.3 0 0">
                <joint name="jd" type="slide" axis="1 0 0" ref="-0.1"/>
                <inertial pos="0.05 0.05 0" mass="0.3" diaginertia="0.001 0.001 0.0015"/>
                <body name="tip" pos="0.1 0 0" quat="0 1 0 0">
                  <inertial pos="0.02 0 0" mass="0.2" diaginertia="1e-4 2e-4 2.5e-4"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


# --------------------------------------------------------------------------------------------
# Random serial chains through to_mjcf into MuJoCo
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", range(1, 8))
def test_random_chain_M_and_bias_equal_mujoco(n):
    chain = random_chain(n, seed=1000 + n, prismatic_fraction=0.4)
    m = mujoco.MjModel.from_xml_string(to_mjcf(chain))
    qs, qds = states(n, 6, seed=n)
    M_mj, h_mj = mujoco_M_h(m, qs, qds)
    M, h = lagrax_M_h(chain, qs, qds)
    assert rel_err(M, M_mj).max() < REL
    assert rel_err(h, h_mj).max() < REL  # row 0 has qd = 0: that is G


def test_random_chains_cover_hinge_and_slide():
    types = {
        t
        for n in range(1, 8)
        for t in random_chain(n, seed=1000 + n, prismatic_fraction=0.4).joint_types
    }
    assert types == {"revolute", "prismatic"}


def test_random_chain_in_mjx():
    """MJX itself on a random chain: it equals MuJoCo C, and so lagrax."""
    chain = random_chain(3, seed=1003, prismatic_fraction=0.4)
    assert chain.joint_types == ("revolute", "prismatic", "revolute")
    m, mx = mjx_model(chain)
    qs, qds = states(3, 6, seed=3)  # the states of test_random_chain_M_and_bias_equal_mujoco[3]
    taus = np.random.default_rng(3).normal(size=qs.shape)
    theirs = {k: np.asarray(v) for k, v in batched_mjx(mx, qs, qds, taus).items()}
    M_mj, h_mj = mujoco_M_h(m, qs, qds)
    assert rel_err(theirs["mass_matrix"], M_mj).max() < 1e-12
    assert rel_err(theirs["bias"], h_mj).max() < 1e-12
    M, h = (np.asarray(x) for x in lagrax_M_h(chain, qs, qds))
    assert rel_err(M, theirs["mass_matrix"]).max() < REL
    assert rel_err(h, theirs["bias"]).max() < REL
    assert rel_err(h[:1], theirs["gravity"][:1]).max() < REL  # qd = 0 in row 0: h = G
    qdd = np.linalg.solve(M, (taus - h)[..., None])[..., 0]
    assert rel_err(qdd, theirs["forward_dynamics"]).max() < REL


def test_compare_dynamics_reports_max_errors():
    arm = planar_two_link()  # point masses, against the shipped MJCF with its eps inertias
    _, mx = mjx_model(model_xml("two_link"))
    qs, qds = states(2, 5, seed=1)
    taus = np.random.default_rng(0).normal(size=qs.shape)
    errs = compare_dynamics(arm, mx, qs, qds, taus)
    assert errs["states"] == 5
    assert set(errs) == {"states"} | {
        f"{k}_{e}"
        for k in ("mass_matrix", "bias", "gravity", "coriolis", "forward_dynamics")
        for e in ("abs", "rel")
    }
    # The point-mass residual (to_mjcf) is in M only, so it shows in M and forward dynamics.
    assert 1e-12 < errs["mass_matrix_abs"] < 3.1 * INERTIA_EPS
    assert errs["bias_rel"] < 1e-12 and errs["gravity_rel"] < 1e-12
    assert errs["forward_dynamics_rel"] < 1e-9
    # A wrong model is caught: gravity of the wrong sign shows in G and the bias, not in M.
    wrong = make_chain(
        arm.screw, arm.home, arm.mass, arm.com, arm.inertia, -arm.gravity, arm.joint_types
    )
    errs = compare_dynamics(wrong, mx, qs, qds, taus)
    assert errs["mass_matrix_rel"] < 1e-9 and errs["gravity_rel"] > 1.0
    with pytest.raises(ValueError, match=r"shape \(B, n\)"):
        compare_dynamics(arm, mx, qs[0], qds[0], taus[0])
    with pytest.raises(ValueError, match="the chain has 3 joints but the MJX model 2 degrees"):
        compare_dynamics(load_model("planar_3link"), mx, qs, qds, taus)


# --------------------------------------------------------------------------------------------
# from_mjcf: what MuJoCo compiles is what lagrax reads; round trips
# --------------------------------------------------------------------------------------------


def test_from_mjcf_reads_what_mujoco_compiles():
    chain = from_mjcf(EXOTIC)
    assert chain.names == ("link1", "link2", "link3", "link4")
    assert chain.joint_types == random_chain(4, seed=1004, prismatic_fraction=0.4).joint_types
    np.testing.assert_allclose(chain.gravity, [0.3, -2.0, -9.5])
    # cover welded to a, tip welded to d; table and base are welded to the world and ignored
    np.testing.assert_allclose(chain.mass, [1.6, 0.8, 0.5, 0.5])
    m = mujoco.MjModel.from_xml_string(EXOTIC)
    qs, qds = states(4, 6, seed=11)
    M_mj, h_mj = mujoco_M_h(m, qs, qds)
    M, h = lagrax_M_h(chain, qs, qds)
    assert rel_err(M, M_mj).max() < REL
    assert rel_err(h, h_mj).max() < REL


def test_from_mjcf_honours_joint_ref():
    # MuJoCo measures a joint from qpos0 = ref; lagrax's q is MuJoCo's qpos all the same.
    m = mujoco.MjModel.from_xml_string(EXOTIC)
    np.testing.assert_allclose(m.qpos0, [np.deg2rad(15.0), 0.05, 0.0, -0.1])
    chain = from_mjcf(m)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # at qpos = qpos0
    T = np.asarray(jit(link_poses)(chain, jnp.asarray(m.qpos0)))
    np.testing.assert_allclose(T[:, :3, 3], d.xpos[[3, 5, 6, 7]], atol=1e-14)
    np.testing.assert_allclose(T[:, :3, :3], d.xmat[[3, 5, 6, 7]].reshape(-1, 3, 3), atol=1e-14)


@pytest.mark.parametrize("source", ["two_link", "planar_3link", "arm6", "exotic"])
def test_round_trip_to_mjcf_from_mjcf(source):
    xml = EXOTIC if source == "exotic" else model_xml(source)
    chain = from_mjcf(xml)
    written = to_mjcf(chain)
    again = from_mjcf(written)
    assert again.names == chain.names and again.joint_types == chain.joint_types
    for field in FIELDS:
        np.testing.assert_allclose(
            getattr(again, field), getattr(chain, field), rtol=0, atol=1e-12, err_msg=field
        )
    # ... and MuJoCo sees the same dynamics in the written model as in the source.
    qs, qds = states(chain.n_dof, 5, seed=3)
    M0, h0 = mujoco_M_h(mujoco.MjModel.from_xml_string(xml), qs, qds)
    M1, h1 = mujoco_M_h(mujoco.MjModel.from_xml_string(written), qs, qds)
    assert rel_err(M1, M0).max() < 1e-12
    assert rel_err(h1, h0).max() < 1e-12


def test_round_trip_in_mjx():
    chain = random_chain(3, seed=1003, prismatic_fraction=0.4)  # as in test_random_chain_in_mjx
    written = to_mjcf(chain)
    _, first = mjx_model(written)
    _, again = mjx_model(to_mjcf(from_mjcf(written)))
    qs, qds = states(3, 6, seed=3)
    taus = np.random.default_rng(3).normal(size=qs.shape)
    a, b = batched_mjx(first, qs, qds, taus), batched_mjx(again, qs, qds, taus)
    for key in ("mass_matrix", "bias", "forward_dynamics"):
        assert rel_err(b[key], a[key]).max() < 1e-12, key


def test_to_mjcf_writes_a_plain_rigid_body_ode():
    m = mujoco.MjModel.from_xml_string(to_mjcf(random_chain(3, seed=1), timestep=0.01))
    flags = mujoco.mjtDisableBit
    assert (
        m.opt.disableflags & flags.mjDSBL_CONTACT and m.opt.disableflags & flags.mjDSBL_CONSTRAINT
    )
    assert m.opt.timestep == 0.01
    for field in (
        "dof_damping",
        "dof_armature",
        "dof_frictionloss",
        "jnt_stiffness",
        "jnt_limited",
    ):
        assert not np.any(getattr(m, field)), field
    assert np.all(m.actuator_gear[:, 0] == 1) and not np.any(m.actuator_gear[:, 1:])
    assert not np.any(m.actuator_ctrllimited) and not np.any(m.actuator_forcelimited)
    assert not np.any(m.geom_contype) and not np.any(m.geom_conaffinity)
    d = mujoco.MjData(m)
    d.ctrl[:] = [1.0, -2.0, 0.5]
    mujoco.mj_forward(m, d)
    np.testing.assert_array_equal(d.qfrc_actuator, d.ctrl)  # motors: tau = ctrl


def test_to_mjcf_refuses_what_mjcf_cannot_say():
    arm = planar_two_link()
    helical = make_chain(
        arm.screw.at[0, 2].set(0.1), arm.home, arm.mass, arm.com, arm.inertia, arm.gravity
    )
    with pytest.raises(ValueError, match="pitch"):
        to_mjcf(helical)
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(lambda c: jnp.asarray(len(to_mjcf(c))))(arm)
    with pytest.raises(ValueError, match="inertia_eps"):
        to_mjcf(arm, inertia_eps=0.0)
    twins = make_chain(*(getattr(arm, f) for f in FIELDS), names=("x", "x"))
    with pytest.raises(ValueError, match="unique"):
        to_mjcf(twins)
    with pytest.raises(ValueError, match="Chain"):
        to_mjcf(model_xml("two_link"))


# --------------------------------------------------------------------------------------------
# The lecture's arm: to_mjcf vs the closed form, within the documented point-mass residual
# --------------------------------------------------------------------------------------------


def closed_form(q, qd, m1=1.0, m2=1.0, l1=1.0, l2=1.0, g=9.81):
    """Modern Robotics eq. 8.9: M, C qd and G of the lecture's two-link arm."""
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
    M = np.array(
        [
            [m1 * l1**2 + m2 * (l1**2 + 2 * l1 * l2 * c2 + l2**2), m2 * (l1 * l2 * c2 + l2**2)],
            [m2 * (l1 * l2 * c2 + l2**2), m2 * l2**2],
        ]
    )
    c = np.array(
        [-m2 * l1 * l2 * s2 * (2 * qd[0] * qd[1] + qd[1] ** 2), m2 * l1 * l2 * s2 * qd[0] ** 2]
    )
    G = np.array([(m1 + m2) * g * l1 * c1 + m2 * g * l2 * c12, m2 * g * l2 * c12])
    return M, c, G


RESIDUAL = INERTIA_EPS * np.array([[2.0, 1.0], [1.0, 1.0]])


@pytest.mark.parametrize("engine", ["mujoco", "mjx"])
def test_lecture_arm_in_mujoco_matches_closed_form(engine):
    qs, qds = states(2, 8, seed=21, scale=3.0)
    if engine == "mujoco":
        Ms, hs = mujoco_M_h(mujoco.MjModel.from_xml_string(to_mjcf(planar_two_link())), qs, qds)
    else:
        _, mx = mjx_model(planar_two_link())
        out = batched_mjx(mx, qs, qds, np.zeros_like(qs))
        Ms, hs = np.asarray(out["mass_matrix"]), np.asarray(out["bias"])
    for q, qd, M, h in zip(qs, qds, Ms, hs, strict=True):
        M_cf, c_cf, G_cf = closed_form(q, qd)
        assert np.abs(M - M_cf).max() <= 1e-6  # the target
        np.testing.assert_allclose(
            M - M_cf, RESIDUAL, rtol=0, atol=1e-14
        )  # exactly eps [[2,1],[1,1]]
        np.testing.assert_allclose(h, c_cf + G_cf, rtol=0, atol=1e-12)  # no residual in h


def test_shipped_two_link_is_the_lecture_arm():
    shipped, lecture = load_model("two_link"), planar_two_link()
    qs, qds = states(2, 6, seed=4, scale=3.0)
    M_s, h_s = lagrax_M_h(shipped, qs, qds)
    M_l, h_l = lagrax_M_h(lecture, qs, qds)
    np.testing.assert_allclose(
        np.asarray(M_s) - np.asarray(M_l), np.broadcast_to(RESIDUAL, (6, 2, 2)), atol=1e-14
    )
    np.testing.assert_allclose(h_s, h_l, rtol=0, atol=1e-12)
    for q, qd, h in zip(qs, qds, np.asarray(h_l), strict=True):
        _, c_cf, G_cf = closed_form(q, qd)
        np.testing.assert_allclose(h, c_cf + G_cf, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Shipped models
# --------------------------------------------------------------------------------------------


def test_model_names():
    assert model_names() == ("arm6", "planar_3link", "two_link")
    with pytest.raises(ValueError, match="unknown model 'ur5'.*arm6"):
        load_model("ur5")


@pytest.mark.parametrize(
    "name, names",
    [
        ("two_link", ("link1", "link2")),
        ("planar_3link", ("link1", "link2", "link3")),
        (
            "arm6",
            (
                "shoulder_link",
                "upper_arm_link",
                "forearm_link",
                "wrist_1_link",
                "wrist_2_link",
                "wrist_3_link",
            ),
        ),
    ],
)
def test_shipped_model_loads(name, names):
    # Its dynamics: test_round_trip_to_mjcf_from_mjcf shows MuJoCo sees the same in the shipped
    # MJCF and in to_mjcf of the loaded chain, whose dynamics equal lagrax's for any chain
    # (the random chain tests); the rollout tests check arm6 against MJX on its shipped MJCF.
    chain = load_model(name)
    assert chain.names == names and set(chain.joint_types) == {"revolute"}
    assert load_model(name, dtype=jnp.float32).dtype == jnp.float32


def test_arm6_is_ur5_like():
    arm = load_model("arm6")
    # UR5's link masses, plus the 0.3 kg tool welded to the last link
    np.testing.assert_allclose(arm.mass, [3.7, 8.393, 2.275, 1.219, 1.219, 0.1879 + 0.3])
    m = mujoco.MjModel.from_xml_string(model_xml("arm6"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)  # at q = 0: outstretched along x
    assert 0.8 < d.xpos[m.body("tool").id][0] < 0.85  # 0.425 + 0.392 m of arm
    assert 40.0 < abs(d.qfrc_bias[1]) < 80.0  # shoulder torque holding the arm out, N m
    M = np.zeros((6, 6))
    mujoco.mj_fullM(m, d, M)
    assert 0.0 < np.linalg.eigvalsh(M)[0] and np.linalg.cond(M) < 1e5


# --------------------------------------------------------------------------------------------
# Refusals: every unsupported feature is named; nothing refused loads silently
# --------------------------------------------------------------------------------------------


def model(body="", *, option='<flag contact="disable" constraint="disable"/>', extra=""):
    """A one-link pendulum (plus `body` inside it) with `extra` sections appended."""
    return f"""
    <mujoco>
      <compiler angle="radian"/>
      <option>{option}</option>
      <worldbody>
        <body name="link1">
          <joint name="hinge1" axis="0 1 0"/>
          <geom name="rod1" type="capsule" fromto="0 0 0 0 0 -1" size="0.05" mass="1"/>
          {body}
        </body>
      </worldbody>
      {extra}
    </mujoco>"""


CHILD = """<body name="link2" pos="0 0 -1"><joint name="hinge2" {}/>
             <geom name="rod2" size="0.1" mass="1"/></body>"""
SIBLING = """<body name="link3" pos="0 0 -1"><joint name="hinge3"/>
               <geom name="rod3" size="0.1" mass="1"/></body>"""
NO_CONTACT_CHILD = """<body name="link2" pos="0 0 -1"><joint name="hinge2"/>
    <geom name="rod2" size="0.1" mass="1" contype="0" conaffinity="0"/></body>"""
CONSTRAINTS_ON = '<flag contact="disable"/>'

REFUSED = {
    "ball joint": (
        model(CHILD.format('type="ball"')),
        r"joint 'hinge2' \(in body 'link2'\) is a ball",
    ),
    "free joint": (
        model(
            extra='<worldbody><body name="box"><freejoint name="f"/><geom size="1"/></body>'
            "</worldbody>"
        ),
        r"joint 'f' \(in body 'box'\) is a free joint",
    ),
    "two joints in a body": (
        model('<joint name="extra" axis="1 0 0"/>'),
        r"body 'link1' has 2 joints \('hinge1', 'extra'\)",
    ),
    "branching": (
        model(CHILD.format("") + SIBLING),
        r"bodies 'link2' and 'link3' both hang from body 'link1'",
    ),
    "two chains": (
        model(
            extra='<worldbody><body name="other"><joint name="h"/><geom size=".1"/></body>'
            "</worldbody>"
        ),
        r"bodies 'link1' and 'other' both hang from the world",
    ),
    "equality": (
        model(
            CHILD.format(""),
            option=CONSTRAINTS_ON,
            extra='<equality><joint name="couple" joint1="hinge1" joint2="hinge2"/></equality>',
        ),
        r"equality constraint.*'couple' of type 'joint'",
    ),
    "tendon": (
        model(
            CHILD.format(""),
            extra='<tendon><fixed name="t"><joint joint="hinge1" coef="1"/></fixed></tendon>',
        ),
        r"tendon.*'t'.*remove the <tendon>",
    ),
    "damping with springs off": (
        model(
            CHILD.format('damping="0.5"'),
            option='<flag contact="disable" constraint="disable" spring="disable"/>',
        ),
        r"joint 'hinge2' \(in body 'link2'\) has damping=0.5 and the model disables springs",
    ),
    "armature": (model(CHILD.format('armature="0.1"')), r"joint 'hinge2' .* has armature=0.1"),
    "spring": (model(CHILD.format('stiffness="3"')), r"joint 'hinge2' .* has stiffness=3"),
    "friction loss": (
        model(CHILD.format('frictionloss="0.2"'), option=CONSTRAINTS_ON),
        r"joint 'hinge2' .* has frictionloss=0.2",
    ),
    "joint limit": (
        model(CHILD.format('range="-1 1"'), option=CONSTRAINTS_ON),
        r"joint 'hinge2' .* is limited \(range \[-1, 1\]\)",
    ),
    "contact": (
        model(CHILD.format(""), option='<flag filterparent="disable"/>'),
        r"contacts are enabled and geom 'rod1' of body 'link1' can collide with "
        r"geom 'rod2' of body 'link2'",
    ),
    "contact with the world": (
        model(
            option="",
            extra='<worldbody><geom name="floor" type="plane" size="5 5 1" pos="0 0 -3"/>'
            "</worldbody>",
        ),
        r"geom 'floor' of body 'world' can collide with geom 'rod1' of body 'link1'",
    ),
    "contact pair": (
        model(
            NO_CONTACT_CHILD,
            option="",
            extra='<contact><pair geom1="rod1" geom2="rod2"/></contact>',
        ),
        r"explicit <contact><pair>",
    ),
    "gravcomp": (
        model(CHILD.format("").replace('<body name="link2"', '<body name="link2" gravcomp="1"')),
        r"body 'link2' has gravcomp=1",
    ),
    "fluid": (
        model(option='<flag contact="disable"/>').replace("<option>", '<option density="1.2">'),
        r"fluid density=1.2",
    ),
    "mocap": (
        """<mujoco><option><flag contact="disable"/></option><worldbody>
        <body name="hand" mocap="true"><body name="finger"><joint name="j"/><geom size=".1"/></body>
        </body></worldbody></mujoco>""",
        r"body 'hand' is a mocap body carrying the chain",
    ),
}


@pytest.mark.parametrize("feature", list(REFUSED))
def test_unsupported_feature_is_refused_by_name(feature):
    xml, message = REFUSED[feature]
    mujoco.MjModel.from_xml_string(xml)  # a valid MuJoCo model ...
    with pytest.raises(NotImplementedError, match=message):  # ... that lagrax does not model
        from_mjcf(xml)


def test_constraint_features_load_when_they_cannot_act():
    # Limits, friction loss, equality and contacts do nothing with constraints disabled.
    inert = model(
        CHILD.format('range="-1 1" frictionloss="0.2"'),
        option='<flag constraint="disable"/>',
        extra='<equality><joint joint1="hinge1" joint2="hinge2"/></equality>',
    )
    assert from_mjcf(inert).n_dof == 2
    limited = model(CHILD.format('range="-1 1"'), option=CONSTRAINTS_ON)
    assert from_mjcf(limited, ignore_limits=True).n_dof == 2
    # Contacts that MuJoCo never tests: parent-child pairs (filterparent), <exclude>d pairs.
    assert from_mjcf(model(CHILD.format(""), option="")).n_dof == 2
    colliding = model(CHILD.format(""), option='<flag filterparent="disable"/>')
    excluded = colliding.replace(
        "</mujoco>", '<contact><exclude body1="link1" body2="link2"/></contact></mujoco>'
    )
    assert from_mjcf(excluded).n_dof == 2
    assert from_mjcf(colliding, ignore_contacts=True).n_dof == 2
    no_gravity = from_mjcf(model(option='<flag contact="disable" gravity="disable"/>'))
    np.testing.assert_array_equal(no_gravity.gravity, np.zeros(3))


def test_refused_passive_forces_do_change_mjx_dynamics():
    # Why armature is refused: MJX adds it to M. Damping is read (as viscous friction).
    arm = planar_two_link()
    plain = to_mjcf(arm)
    passive = "\n".join(
        line.replace('damping="0.0" armature="0"', 'damping="0.5" armature="0.25"')
        if 'name="link2_joint"' in line
        else line
        for line in plain.splitlines()
    )
    assert passive != plain
    with pytest.raises(NotImplementedError, match="link2_joint.*armature=0.25"):
        from_mjcf(passive)
    damped = from_mjcf(passive.replace('armature="0.25"', 'armature="0"'))
    np.testing.assert_array_equal(damped.viscous, [0.0, 0.5])
    qs, qds = states(2, 8, seed=21, scale=3.0)  # shapes as in the lecture-arm test: one compile
    taus = np.zeros_like(qs)
    a = batched_mjx(mjx_model(plain)[1], qs, qds, taus)
    b = batched_mjx(mjx_model(passive)[1], qs, qds, taus)
    np.testing.assert_allclose(
        b["mass_matrix"] - a["mass_matrix"],
        np.broadcast_to(np.diag([0.0, 0.25]), (8, 2, 2)),
        atol=1e-14,
    )
    assert np.abs(np.asarray(b["forward_dynamics"] - a["forward_dynamics"])).max() > 0.1


@pytest.mark.parametrize(
    "source, message",
    [
        ("<mujoco><worldbody><body><joint/>", r"could not compile the model text: XML parse error"),
        (
            '<mujoco><worldbody><body><joint typo="1"/></body></worldbody></mujoco>',
            r"unrecognized attribute: 'typo'",
        ),
        ("<mujoco><worldbody/></mujoco>", r"the model has no joints"),
        ("/no/such/model.xml", r"no model file at '/no/such/model.xml'"),
        (42, r"expected MJCF or URDF text, a file path or a mujoco.MjModel, got int"),
    ],
)
def test_malformed_source_is_a_value_error(source, message):
    with pytest.raises(ValueError, match=message):
        from_mjcf(source)


def test_malformed_file_names_the_file_and_line(tmp_path):
    path = tmp_path / "broken.xml"
    path.write_text(
        '<mujoco>\n<worldbody>\n<body>\n<joint type="hinge" axis="0 0 0"/>\n'
        "</body></worldbody></mujoco>"
    )
    with pytest.raises(ValueError, match=r"(?s)could not compile '.*broken.xml'.*line 4"):
        from_mjcf(path)


# --------------------------------------------------------------------------------------------
# URDF through MuJoCo's compiler
# --------------------------------------------------------------------------------------------

URDF = """<?xml version="1.0"?>
<robot name="r">
  <link name="base"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <link name="link1">
    <inertial><origin xyz="0 0 0.2" rpy="0.1 0.2 0.3"/><mass value="1"/>
      <inertia ixx="0.02" iyy="0.03" izz="0.04" ixy="0.001" ixz="0" iyz="0"/></inertial>
    <collision><origin xyz="0 0 0.2"/>
      <geometry><cylinder radius="0.03" length="0.4"/></geometry></collision>
  </link>
  <link name="link2">
    <inertial><origin xyz="0.1 0 0"/><mass value="0.5"/>
      <inertia ixx="0.002" iyy="0.003" izz="0.004" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0.5"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
  <joint name="j2" type="prismatic"><parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.4"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
</robot>
"""


def test_from_urdf(tmp_path):
    path = tmp_path / "r.urdf"
    path.write_text(URDF)
    with pytest.raises(NotImplementedError, match=r"joint 'j1' \(in body 'link1'\) is limited"):
        from_urdf(path)
    with pytest.raises(
        NotImplementedError,
        match=r"geom .* of body 'world' can collide with geom .* of body 'link1'",
    ):
        from_urdf(path, ignore_limits=True)
    chain = from_urdf(path, ignore_limits=True, ignore_contacts=True)
    assert chain.names == ("link1", "link2") and chain.joint_types == ("revolute", "prismatic")
    # the same through from_mjcf given the path, or an MjModel with contacts and limits off
    m = mujoco.MjModel.from_xml_path(str(path))
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_LIMIT
    for other in (from_mjcf(path, ignore_limits=True, ignore_contacts=True), from_mjcf(m)):
        for field in FIELDS:
            np.testing.assert_array_equal(getattr(other, field), getattr(chain, field))
    qs, qds = states(2, 6, seed=6)
    M_mj, h_mj = mujoco_M_h(m, qs, qds)
    M, h = lagrax_M_h(chain, qs, qds)
    assert rel_err(M, M_mj).max() < REL
    assert rel_err(h, h_mj).max() < REL
    not_urdf = tmp_path / "x.urdf"
    not_urdf.write_text(EXOTIC)
    with pytest.raises(ValueError, match="not a URDF"):
        from_urdf(not_urdf)


# --------------------------------------------------------------------------------------------
# Rollouts: MJX's Euler and RK4 against a minimal stepper on lagrax's forward dynamics
# --------------------------------------------------------------------------------------------

DT, STEPS = 1e-3, 2000


def reference_euler(chain, q, v, taus, dt):
    """Semi-implicit Euler: v += dt a(q, v, tau); q += dt v (the new v)."""

    def step(state, tau):
        q, v = state
        v = v + dt * forward_dynamics(chain, q, v, tau)
        q = q + dt * v
        return (q, v), (q, v)

    return jax.lax.scan(step, (q, v), taus)[1]


def reference_rk4(chain, q, v, taus, dt):
    """Classic RK4 on (q, v)' = (v, a(q, v, tau)), tau held over the step.

    Stage i evaluates a at (q + c_i dt u_{i-1}, v + c_i dt a_{i-1}), c = (0, 1/2, 1/2, 1), and
    the step adds dt sum_i b_i (u_i, a_i), b = (1/6, 1/3, 1/3, 1/6). The four stages are a
    scan, so forward_dynamics is compiled once.
    """
    c = jnp.array([0.0, 0.5, 0.5, 1.0])
    b = jnp.array([1.0, 2.0, 2.0, 1.0]) / 6.0

    def step(state, tau):
        q0, v0 = state

        def stage(carry, cb):
            u_prev, a_prev, sum_u, sum_a = carry
            c_i, b_i = cb
            x, u = q0 + c_i * dt * u_prev, v0 + c_i * dt * a_prev
            a = forward_dynamics(chain, x, u, tau)
            return (u, a, sum_u + b_i * u, sum_a + b_i * a), None

        zero = jnp.zeros_like(q0)
        (_, _, sum_u, sum_a), _ = jax.lax.scan(stage, (v0, zero, zero, zero), (c, b))
        q, v = q0 + dt * sum_u, v0 + dt * sum_a
        return (q, v), (q, v)

    return jax.lax.scan(step, (q, v), taus)[1]


# One jitted function each, so tests with the same shapes share a compile.
euler_rollout = jit(functools.partial(mjx_rollout, dt=DT, steps=STEPS, integrator="euler"))
rk4_rollout = jit(functools.partial(mjx_rollout, dt=DT, steps=STEPS, integrator="rk4"))


@pytest.fixture(scope="module")
def arm6_rollout_setup():
    """arm6 near hanging down, driven by sinusoidal torques on top of its gravity load at q0."""
    arm = load_model("arm6")
    m, mx = mjx_model(model_xml("arm6"))  # the shipped MJCF itself, base and tool bodies included
    q0 = np.array([0.2, np.pi / 2 - 0.3, 0.4, -0.2, 0.3, 0.1])
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    t = np.arange(STEPS) * DT
    amplitude = np.array([4.0, 8.0, 3.0, 0.4, 0.4, 0.02])  # N m, about 1 rad/s^2 per joint
    frequency = np.array([0.7, 0.5, 0.9, 1.3, 1.1, 1.7])  # Hz
    torques = d.qfrc_bias + amplitude * np.sin(2 * np.pi * frequency * t[:, None])
    return arm, mx, jnp.asarray(q0), jnp.zeros(6), jnp.asarray(torques)


@pytest.mark.slow  # MJX's RK4 step compiles in ~15-25 s on a 2-core CPU
@pytest.mark.parametrize(
    "rollout, reference",
    [(euler_rollout, reference_euler), (rk4_rollout, reference_rk4)],
    ids=["euler", "rk4"],
)
def test_arm6_torque_rollout_matches_mjx(arm6_rollout_setup, rollout, reference):
    arm, mx, q0, qd0, torques = arm6_rollout_setup
    out = rollout(mx, q0, qd0, torques=torques)
    assert isinstance(out, MjxRollout) and bool(out.finite)
    assert out.q.shape == out.qd.shape == (STEPS + 1, 6) and out.tau.shape == (STEPS, 6)
    np.testing.assert_array_equal(out.q[0], q0)
    np.testing.assert_array_equal(out.tau, torques)
    np.testing.assert_allclose(out.t, np.arange(STEPS + 1) * DT, rtol=1e-12)
    q, qd = jit(reference)(arm, q0, qd0, torques, DT)
    assert np.abs(np.asarray(out.q[1:] - q0)).max() > 0.3  # the arm really moves
    np.testing.assert_allclose(out.q[1:], q, rtol=0, atol=1e-8)
    np.testing.assert_allclose(out.qd[1:], qd, rtol=0, atol=1e-8)


def test_rollout_flags_divergence(arm6_rollout_setup):
    _, mx, q0, qd0, torques = arm6_rollout_setup
    out = euler_rollout(mx, q0, qd0, torques=1e12 * torques)  # the compile of the test above
    assert not bool(out.finite)


def pid(t, q, qd, integral):
    """PID towards q* = (0.5, -0.5) with gravity feed-forward at q*; its state is the integral."""
    error = jnp.array([0.5, -0.5]) - q
    tau = jnp.array([20.0, 10.0]) * error - jnp.array([4.0, 2.0]) * qd + 2.0 * integral + 0.1 * t
    return tau, integral + 1e-3 * error


def test_controller_rollout_matches_reference():
    arm = planar_two_link()
    _, mx = mjx_model(arm)
    steps = 300
    out = jit(functools.partial(mjx_rollout, dt=1e-3, steps=steps, controller=pid))(
        mx, jnp.zeros(2), jnp.zeros(2), controller_state=jnp.zeros(2)
    )
    fd = jit(forward_dynamics)
    q, qd, integral, taus = jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), []
    for k in range(steps):
        tau, integral = pid(k * 1e-3, q, qd, integral)
        taus.append(tau)
        qd = qd + 1e-3 * fd(arm, q, qd, tau)
        q = q + 1e-3 * qd
    np.testing.assert_allclose(out.tau, np.array(taus), rtol=0, atol=1e-9)
    # 1e-9: lagrax's point masses vs MuJoCo's eps inertias (to_mjcf) differ by ~1e-12 in M
    np.testing.assert_allclose(out.q[-1], q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.qd[-1], qd, rtol=0, atol=1e-9)


def test_rollout_refuses_bad_arguments():
    pair = mjx_model(planar_two_link())
    mj, mx = pair
    zeros = jnp.zeros(2)
    # The pair mjx_model returns, or the MuJoCo model, instead of the MJX one: named, at once.
    with pytest.raises(TypeError, match=r"got tuple; mjx_model\(...\) returns .*second item"):
        mjx_rollout(pair, zeros, zeros, dt=1e-3, steps=5)
    with pytest.raises(TypeError, match="got MjModel; make one with mjx_model"):
        mjx_dynamics(mj, zeros, zeros, zeros)
    with pytest.raises(TypeError, match="got tuple"):
        compare_dynamics(planar_two_link(), pair, zeros[None], zeros[None], zeros[None])
    with pytest.raises(ValueError, match="'euler' or 'rk4'"):
        mjx_rollout(mx, zeros, zeros, dt=1e-3, steps=5, integrator="midpoint")
    with pytest.raises(ValueError, match="not both"):
        mjx_rollout(mx, zeros, zeros, dt=1e-3, steps=5, torques=jnp.zeros((5, 2)), controller=pid)
    with pytest.raises(ValueError, match=r"torques must have shape \(steps, n\) = \(5, 2\)"):
        mjx_rollout(mx, zeros, zeros, dt=1e-3, steps=5, torques=jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"q must have shape \(2,\)"):
        mjx_rollout(mx, jnp.zeros(3), zeros, dt=1e-3, steps=5)
    with pytest.raises(ValueError, match="unroll must be a positive int"):
        mjx_rollout(mx, zeros, zeros, dt=1e-3, steps=5, unroll=0)


def test_rollout_unrolled_equals_plain():
    _, mx = mjx_model(planar_two_link())
    q0, taus = jnp.array([0.1, -0.2]), jnp.linspace(-1.0, 1.0, 14).reshape(7, 2)
    plain = mjx_rollout(mx, q0, jnp.zeros(2), dt=1e-3, steps=7, torques=taus)
    unrolled = mjx_rollout(mx, q0, jnp.zeros(2), dt=1e-3, steps=7, torques=taus, unroll=3)
    np.testing.assert_allclose(unrolled.q, plain.q, rtol=0, atol=1e-14)
    np.testing.assert_allclose(unrolled.qd, plain.qd, rtol=0, atol=1e-14)
