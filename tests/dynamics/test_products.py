"""The chain's small products have two forms (einsum on CPU, broadcast multiply-adds on other
backends: `chain._ELEMENTWISE_PRODUCTS`; the kinematics and the stacked sweep use them) and
its Lagrangian sweep two representations (stacked arrays, scalar components: the chain's
`sweep_form`), chosen by backend and by chain length; each pair gives the same kinematics or
dynamics, and the same parameter gradients. CI runs on CPU, so the GPU forms are checked here
by forcing them."""

import dataclasses
import re
from collections import Counter

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from lagrax.dynamics import chain as chain_module
from lagrax.dynamics import (
    lagrangian,
    mass_matrix,
    random_chain,
    scale_masses,
    with_payload,
    with_sweep_form,
)


def _dynamics(system, q, qd, tau):
    # the public functions' unjitted bodies under a fresh jit, so each form is traced anew
    # (in the forms of `lagrangian._positions` and `_velocities`)
    return tuple(
        getattr(lagrangian, name).__wrapped__(system, *args)
        for name, args in (
            ("mass_matrix", (q,)),
            ("gravity", (q,)),
            ("bias", (q, qd)),
            ("forward_dynamics", (q, qd, tau)),
            ("inverse_dynamics", (q, qd, tau)),
        )
    )


def _close(a, b, rtol):
    np.testing.assert_allclose(b, a, rtol=rtol, atol=rtol * (1 + float(jnp.max(jnp.abs(a)))))


def test_elementwise_products_equal_einsum(monkeypatch):
    # the kinematics, and the stacked sweep's dynamics (its joint frames and 3-vector
    # products take the same two forms)
    system = with_sweep_form(random_chain(6, seed=6, prismatic_fraction=0.3), "stacked")
    q, qd, tau = (jnp.asarray(x) for x in np.random.default_rng(0).normal(size=(3, 16, 6)))
    kinematics = jax.vmap(chain_module.forward_pass, in_axes=(None, 0))
    dynamics = jax.vmap(lagrangian.forward_dynamics.__wrapped__, in_axes=(None, 0, 0, 0))
    results = {}
    for elementwise in (False, True):
        monkeypatch.setattr(chain_module, "_ELEMENTWISE_PRODUCTS", elementwise)
        jax.clear_caches()  # read at trace time; the dynamics' inner jits cache their traces
        results[elementwise] = (
            jax.jit(kinematics)(system, q),
            jax.jit(dynamics)(system, q, qd, tau),
        )
    jax.clear_caches()  # no later test reuses a trace of the forced form
    leaves = zip(*(jax.tree_util.tree_leaves(results[k]) for k in (False, True)), strict=True)
    for a, b in leaves:
        _close(a, b, 1e-12)


@pytest.mark.parametrize(("n", "seed"), [(3, 1), (4, 2)])  # both with prismatic joints
def test_both_sweeps_give_the_same_dynamics_and_parameter_gradients(n, seed):
    auto = random_chain(n, seed=seed, prismatic_fraction=0.5)
    rng = np.random.default_rng(1)
    q, qd, tau = (jnp.asarray(rng.normal(size=(8, n))) for _ in range(3))

    def loss(system):
        # through qdd = M^-1 (tau - h): the gradients of M and h in one compile. At one state:
        # XLA's CPU compile of the scalar sweep's gradient grows with a batch (4 joints: 5 s
        # unbatched, 19 s over 8 states), and the batch adds nothing to check here.
        qdd = lagrangian.forward_dynamics.__wrapped__(system, q[0], qd[0], tau[0])
        return jnp.sum(qdd**2)

    results = {}
    for scalar in (False, True):
        system = with_sweep_form(auto, "scalar" if scalar else "stacked")
        assert chain_module._scalar_sweep(system) is scalar
        values = jax.jit(jax.vmap(_dynamics, in_axes=(None, 0, 0, 0)))(system, q, qd, tau)
        results[scalar] = (values, jax.jit(jax.grad(loss))(system))
    leaves = zip(*(jax.tree_util.tree_leaves(results[k]) for k in (False, True)), strict=True)
    for a, b in leaves:
        _close(a, b, 1e-10)


def test_default_forms_follow_the_backend(monkeypatch):
    monkeypatch.setattr(chain_module, "_ELEMENTWISE_PRODUCTS", None)
    on_gpu = jax.default_backend() != "cpu"
    assert chain_module._elementwise() is on_gpu
    assert chain_module._scalar_sweep(random_chain(3, seed=0)) is True
    assert chain_module._scalar_sweep(random_chain(6, seed=0)) is False


def test_the_forms_chains_are_differentiated_in():
    x3, x5, x9 = jnp.zeros(3), jnp.zeros(5), jnp.zeros(9)
    assert isinstance(lagrangian._positions(random_chain(3, seed=0), x3), tuple)
    assert lagrangian._positions(random_chain(5, seed=0), x5) is x5
    assert isinstance(lagrangian._velocities(random_chain(5, seed=0), x5), tuple)
    assert lagrangian._velocities(random_chain(9, seed=0), x9) is x9
    stacked = with_sweep_form(random_chain(3, seed=0), "stacked")
    assert lagrangian._positions(stacked, x3) is x3
    scalar = with_sweep_form(random_chain(5, seed=0), "scalar")  # long chains keep q an array
    assert lagrangian._positions(scalar, x5) is x5


def test_the_sweep_form_is_part_of_the_chains_structure():
    # static: a jitted function traces each form (no program traced for one form is reused for
    # the other), and the form survives the transformations and replacements that keep a tree
    arm = random_chain(4, seed=3)
    forms = {f: with_sweep_form(arm, f) for f in ("auto", "scalar", "stacked")}
    assert {f: c.sweep_form for f, c in forms.items()} == {f: f for f in forms}
    assert jax.tree_util.tree_structure(forms["scalar"]) != jax.tree_util.tree_structure(arm)
    traced = []

    @jax.jit
    def mass(system, q):
        traced.append(chain_module._scalar_sweep(system))
        return lagrangian.mass_matrix.__wrapped__(system, q)

    q = jnp.linspace(-1.0, 1.0, 4)
    values = [mass(forms[f], q) for f in ("stacked", "scalar", "stacked")]
    assert traced == [False, True]  # the second stacked call reuses the first's program
    np.testing.assert_allclose(values[1], values[0], rtol=1e-12)
    np.testing.assert_allclose(mass_matrix(forms["scalar"], q), values[0], rtol=1e-12)
    payloads = jax.vmap(lambda m: with_payload(forms["scalar"], m))(jnp.linspace(0.0, 1.0, 3))
    assert payloads.sweep_form == "scalar"
    with pytest.raises(ValueError, match="sweep_form must be one of 'auto', 'scalar', 'stacked'"):
        with_sweep_form(arm, "scalars")
    with pytest.raises(ValueError, match="sweep_form must be one of"):
        chain_module.make_chain(
            arm.screw, arm.home, arm.mass, arm.com, arm.inertia, sweep_form=True
        )
    with pytest.raises(ValueError, match="expected a lagrax.dynamics.Chain"):
        with_sweep_form(lagrangian.LagrangianSystem(lambda q, qd: qd @ qd, 2), "scalar")


PRISMATIC_FIRST = """
<mujoco><option gravity="0 0 -9.81"><flag contact="disable"/></option><worldbody>
  <body name="a"><joint name="j0" type="slide" axis="0.3 0 1"/>
    <geom type="sphere" size="0.1" mass="1.5"/>
    <body name="b" pos="0.2 0.1 0"><joint name="j1" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.05" mass="0.7"/>
      <body name="c" pos="0.4 0 0"><joint name="j2" type="slide" axis="1 0 0"/>
        <geom type="box" size="0.05 0.05 0.05" mass="0.3"/>
      </body>
    </body>
  </body>
</worldbody></mujoco>
"""


@pytest.mark.parametrize("scalar", [False, True])
def test_a_chain_that_starts_with_a_slide_matches_mujoco_in_both_sweeps(scalar):
    # the first link's twist is a pure translation: the sweeps' trace-time zeros differ there
    import mujoco

    from lagrax.dynamics import from_mjcf

    system = with_sweep_form(from_mjcf(PRISMATIC_FIRST), "scalar" if scalar else "stacked")
    q, qd = np.array([0.1, 0.4, -0.2]), np.array([0.3, -0.5, 0.7])
    m = mujoco.MjModel.from_xml_string(PRISMATIC_FIRST)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, qd
    mujoco.mj_forward(m, d)
    M = np.zeros((3, 3))
    mujoco.mj_fullM(m, d, M)
    ours = jax.jit(_dynamics)(system, jnp.asarray(q), jnp.asarray(qd), jnp.zeros(3))
    np.testing.assert_allclose(ours[0], M, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours[2], d.qfrc_bias, rtol=0, atol=1e-12)
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(ours[1], d.qfrc_bias, rtol=0, atol=1e-12)  # G


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_computed_once_returns_its_inputs_through_the_backends_store(monkeypatch, backend):
    # a product with the identity on the CPU, an optimization barrier elsewhere (on a GPU
    # the product stored nothing measurable)
    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    jax.clear_caches()  # the backend is read at trace time
    q = jnp.linspace(-4.0, 4.0, 9)
    xs = (jnp.cos(q), jnp.sin(q))
    primitives = {e.primitive.name for e in jax.make_jaxpr(chain_module._computed_once)(*xs).eqns}
    assert ("dot_general" in primitives) is (backend == "cpu")
    assert ("optimization_barrier" in primitives) is (backend != "cpu")
    for stored, x in zip(jax.jit(chain_module._computed_once)(*xs), xs, strict=True):
        np.testing.assert_array_equal(stored, x)


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
@pytest.mark.parametrize("once", [False, True])
def test_the_sweeps_cos_sin_and_its_derivatives_equal_jnp(monkeypatch, once, backend):
    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    jax.clear_caches()
    q = jnp.linspace(-4.0, 4.0, 9)

    def ours(k):
        return lambda x: chain_module._cos_sin(x, once)[k]

    for k, ref in enumerate((jnp.cos, jnp.sin)):
        np.testing.assert_array_equal(jax.vmap(ours(k))(q), ref(q))
        for order in range(1, 4):  # M and h take up to third derivatives of L's parts
            d_ours, d_ref = ours(k), ref
            for _ in range(order):
                d_ours, d_ref = jax.grad(d_ours), jax.grad(d_ref)
            np.testing.assert_allclose(jax.vmap(d_ours)(q), jax.vmap(d_ref)(q), rtol=0, atol=1e-15)
        _, tangent = jax.jvp(jax.vmap(ours(k)), (q,), (2.0 * q,))
        np.testing.assert_allclose(tangent, jax.vmap(jax.grad(ref))(q) * 2.0 * q, atol=1e-15)


@pytest.mark.parametrize("n", [4, 6])
def test_off_the_cpu_one_barrier_stores_every_joints_cos_and_sin(monkeypatch, n):
    # one `lax.optimization_barrier` of two (n,) arrays, not one pair per joint: per joint, an
    # H200 ran arm6's folded rollout in 12 kernels a cycle (XLA put the pairs into 5) instead
    # of 8. The dynamics are those of the CPU's path.
    system = with_sweep_form(random_chain(n, seed=n, prismatic_fraction=0.3), "scalar")
    q, qd, tau = (jnp.linspace(-1.0, 1.0, n) * k for k in (1.0, -0.7, 2.0))
    on_cpu = jax.jit(lagrangian.forward_dynamics.__wrapped__)(system, q, qd, tau)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    jax.clear_caches()
    L = chain_module.sweep(system)
    equations = _equations(jax.make_jaxpr(L)(q, qd))
    barriers = [e for e in equations if e.primitive.name == "optimization_barrier"]
    assert [[v.aval.shape for v in e.outvars] for e in barriers] == [[(n,), (n,)]]
    off_cpu = jax.jit(lagrangian.forward_dynamics.__wrapped__)(system, q, qd, tau)
    monkeypatch.undo()
    jax.clear_caches()  # no later test reuses a program traced for the other backend
    np.testing.assert_allclose(off_cpu, on_cpu, rtol=0, atol=1e-12)


def test_a_batched_scalar_sweep_computes_each_sine_and_cosine_once():
    # XLA's CPU fusion copies an elementwise producer into every consumer's loop: before
    # `_cos_sin`, this 4-joint chain's vmapped forward dynamics compiled to 48 cosines
    # (arm6's rollout: 171 per step for 6 joints)
    system = with_sweep_form(random_chain(4, seed=5), "scalar")
    x = jnp.zeros((64, 4))
    fd = jax.jit(jax.vmap(lagrangian.forward_dynamics.__wrapped__, in_axes=(None, 0, 0, 0)))
    hlo = fd.lower(system, x, x, x).compile().as_text()
    revolute = sum(t == chain_module.REVOLUTE for t in system.joint_types)
    assert hlo.count(" cosine(") == hlo.count(" sine(") == revolute


def _operations(hlo: str) -> Counter:
    """How many instructions of each kind a compiled program's HLO text has."""
    return Counter(re.findall(r"^\s*(?:ROOT )?%\S+ = .*? ([a-z][\w-]*)\(", hlo, re.M))


def test_a_chain_compiled_in_has_constant_joint_frames_in_either_product_form(monkeypatch):
    # A chain closed over in a jit (`constant_system=True`) reaches lagrax's jitted functions as
    # an argument, which XLA inlines with constant values (`inner` here). XLA does not fold an
    # operation whose operands are all broadcasts, as the GPU form's 3x3 products are: with
    # them, arm6's scalar-sweep rollouts with the plant compiled in ran 2.6x slower on an H100
    # (session 26). `chain._mm` takes them column by column.
    system = random_chain(6, seed=4, prismatic_fraction=0.3)
    inner = jax.jit(chain_module.joint_frames)
    frames = jax.jit(lambda: inner(system))
    for elementwise in (False, True):
        monkeypatch.setattr(chain_module, "_ELEMENTWISE_PRODUCTS", elementwise)
        jax.clear_caches()
        operations = _operations(frames.lower().compile().as_text())
        assert set(operations) <= {"constant", "copy", "tuple"}, operations
    jax.clear_caches()


def test_a_scalar_sweep_rollout_with_the_plant_compiled_in_is_one_program_in_either_form(
    monkeypatch,
):
    # In scalar components the product form reaches the dynamics only through the joint
    # frames, which a plant compiled in has folded at trace time (`chain.fold`), so the two
    # forms compile to the same program; unfolded by XLA, the GPU form's zeros and ones of the
    # frames stayed in every cycle (arm6's loop had 519 instructions against 174).
    from lagrax.control import Step, batch_rollout, make_pid

    system = with_sweep_form(random_chain(4, seed=2, prismatic_fraction=0.3), "scalar")
    pid = make_pid(np.full(4, 50.0), np.full(4, 5.0), np.full(4, 2.0), dt=1e-3)
    q0s = jnp.asarray(np.random.default_rng(3).normal(scale=0.1, size=(2, 4)))

    def program():
        jax.clear_caches()
        run = jax.jit(
            lambda q0s: (
                batch_rollout(system, pid, Step(jnp.zeros(4)), q0s, steps=3, constant_system=True).q
            )
        )
        return _operations(run.lower(q0s).compile().as_text())

    monkeypatch.setattr(chain_module, "_ELEMENTWISE_PRODUCTS", False)
    dots = program()
    monkeypatch.setattr(chain_module, "_ELEMENTWISE_PRODUCTS", True)
    assert program() == dots
    jax.clear_caches()


def _equations(jaxpr) -> list:
    """A jaxpr's equations and, in their place, those of the jaxprs they call."""
    out = []
    for eqn in jaxpr.eqns:
        out.append(eqn)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            out += _equations(sub)
    return out


def _known_factors(jaxpr) -> int:
    """Multiplications of a jaxpr (with the jaxprs it calls) by a literal 0 or +-1."""
    return sum(
        float(x.val) in (0.0, 1.0, -1.0)
        for eqn in _equations(jaxpr)
        if eqn.primitive.name == "mul"
        for x in eqn.invars
        if isinstance(x, jax.extend.core.Literal)
    )


def test_a_folded_chain_has_the_same_dynamics_in_fewer_operations():
    # arm6's frames are mostly zeros and ones (axes along the frames' own, diagonal inertias):
    # folded into Python floats, the sweep emits nothing for them
    from lagrax.dynamics import load_model

    arm = with_sweep_form(load_model("arm6"), "scalar")
    folded = chain_module.fold(arm)
    assert folded.folded is not None and arm.folded is None
    rng = np.random.default_rng(7)
    q, qd, tau = (jnp.asarray(rng.normal(size=(8, 6))) for _ in range(3))
    dynamics = jax.jit(jax.vmap(_dynamics, in_axes=(None, 0, 0, 0)))
    for a, b in zip(dynamics(arm, q, qd, tau), dynamics(folded, q, qd, tau), strict=True):
        _close(a, b, 1e-12)

    # a chain of general frames and prismatic joints (few known zeros): the same dynamics too
    general = random_chain(3, seed=8, prismatic_fraction=0.5)  # scalar: 3 joints
    assert chain_module.PRISMATIC in general.joint_types
    x = q[:, :3], qd[:, :3], tau[:, :3]
    pairs = zip(dynamics(general, *x), dynamics(chain_module.fold(general), *x), strict=True)
    for a, b in pairs:
        _close(a, b, 1e-12)

    sweeps = [jax.make_jaxpr(chain_module.sweep(c))(q[0], qd[0]).jaxpr for c in (arm, folded)]
    assert _known_factors(sweeps[1]) == 0  # no product with a known 0 or 1 is emitted
    assert len(_equations(sweeps[1])) < 0.6 * len(_equations(sweeps[0]))  # 416 against 854
    fd = jax.jit(lagrangian.forward_dynamics.__wrapped__)
    sizes = [len(_lowered_ops(fd.lower(c, q[0], qd[0], tau[0]))) for c in (arm, folded)]
    assert sizes[1] < 0.75 * sizes[0], sizes  # what XLA is given: 5,271 -> 3,689


def _lowered_ops(lowered) -> list[str]:
    return re.findall(r"= \"?(stablehlo\.[a-z_]+)", lowered.as_text())


def test_fold_keeps_only_what_a_batch_shares_and_never_outlives_its_values():
    from lagrax.dynamics import load_model

    arm = with_sweep_form(load_model("arm6"), "scalar")
    payloads = jax.vmap(with_payload, (None, 0))(arm, jnp.array([0.0, 0.5, 2.0]))
    folded = chain_module.fold(payloads, batched=True).folded
    # a payload changes the last link's mass, centre of mass and inertia; not the geometry
    assert folded.rotation is not None and folded.offset is not None
    assert folded.gravity is not None
    assert folded.com is folded.inertia is folded.mass is None

    whole = chain_module.fold(arm)
    # computed once per plant (every constant_system call folds; on a GPU the frames' small
    # eager operations cost 0.14 s a call): an equal plant, even another object, is a hit
    hits = chain_module._folded.cache_info().hits
    again = chain_module.fold(with_sweep_form(load_model("arm6"), "scalar"))
    assert again.folded is whole.folded
    assert chain_module._folded.cache_info().hits == hits + 1
    assert chain_module.fold(with_payload(arm, 0.1)).folded != whole.folded
    # a batch's key is what it shares (one plant's values), not the whole batch: new
    # payloads are a hit
    heavier_batch = jax.vmap(with_payload, (None, 0))(arm, jnp.array([1.0, 1.5, 3.0]))
    hits = chain_module._folded.cache_info().hits
    assert chain_module.fold(heavier_batch, batched=True).folded is folded
    assert chain_module._folded.cache_info().hits == hits + 1
    assert jax.jit(lambda c: c)(whole).folded == whole.folded  # static: survives a jit
    assert jax.tree_util.tree_structure(whole) != jax.tree_util.tree_structure(arm)
    heavier = with_payload(whole, 0.5).folded  # new masses: those parts are dropped
    assert (
        heavier
        == folded._replace(mass=None, com=None, inertia=None)
        == whole.folded._replace(mass=None, com=None, inertia=None)
    )
    assert scale_masses(whole, 1.2).folded == whole.folded._replace(mass=None, inertia=None)
    assert dataclasses.replace(whole, com=whole.com).folded is None  # anything else drops all
    assert with_sweep_form(whole, "scalar").folded is None
    stacked = with_sweep_form(arm, "stacked")
    assert chain_module.fold(stacked).folded is None  # the stacked sweep does not use it

    with pytest.raises(jax.errors.TracerArrayConversionError):
        jax.jit(chain_module.fold)(arm)


def test_fold_runs_without_a_cpu_backend(monkeypatch):
    # JAX_PLATFORMS=cuda leaves no CPU device: the constants are then computed on the default
    devices = jax.devices

    def no_cpu(backend=None):
        if backend == "cpu":
            raise RuntimeError("Unknown backend cpu")
        return devices(backend)

    monkeypatch.setattr(jax, "devices", no_cpu)
    assert chain_module._host_device() is None
    arm = random_chain(3, seed=9)
    chain_module._folded.cache_clear()
    folded = chain_module.fold(arm).folded
    np.testing.assert_array_equal(
        np.asarray(folded.rotation), np.asarray(chain_module.joint_frames(arm).rotation)
    )
