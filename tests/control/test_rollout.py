"""Closed-loop rollouts: MJX parity, divergence flags, gradients, transforms, batches, errors."""

import importlib
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import lagrax.dynamics
from lagrax.control import (
    Quintic,
    RolloutInterrupted,
    Step,
    Trajectory,
    batch_rollout,
    broadcast_batch,
    make_pid,
    rollout,
)
from lagrax.dynamics import LagrangianSystem, planar_two_link, with_payload

rollout_module = importlib.import_module("lagrax.control.rollout")  # the name is the function

DT = 1e-3
STEPS = 300


def _coupled_lagrangian(q, qd, m):
    """A cheap 2-DoF system with a load mass m (compiles in a fraction of a chain's time), for
    the tests of the rollout's own logic."""
    M11, M12, M22 = 2.0 + m + jnp.cos(q[1]), 0.5 * jnp.cos(q[1]), 1.0 + m
    K = 0.5 * (M11 * qd[0] ** 2 + 2 * M12 * qd[0] * qd[1] + M22 * qd[1] ** 2)
    return K - 9.81 * (1.0 + m) * jnp.sin(q[0])


def cheap(m=0.0):
    return LagrangianSystem(_coupled_lagrangian, 2, params=jnp.asarray(m))


CHEAP = cheap()
KP, KI, KD = [960.0, 192.0], [2560.0, 512.0], [120.0, 24.0]
TARGET = jnp.array([0.5, -0.3])


@pytest.fixture(scope="module")
def arm():
    return planar_two_link()


@pytest.fixture(scope="module")
def pid():
    return make_pid(KP, KI, KD, dt=DT)


@pytest.fixture(scope="module")
def ref():
    return Step(TARGET)


def _cost(traj: Trajectory):
    """Mean squared tracking error over the valid samples (a diverged tail counts nothing)."""
    w = traj.valid[..., None]
    return jnp.sum(jnp.where(w, traj.error**2, 0.0)) / jnp.maximum(jnp.sum(w), 1)


def test_lecture_pid_equals_the_same_closed_loop_in_mjx(arm, pid, ref):
    """The issue's acceptance check: 2,000 steps at dt = 1 ms, Euler, float64, to 1e-8."""
    mjx_bridge = lagrax.dynamics
    chain = mjx_bridge.load_model("two_link")
    _, m = mjx_bridge.mjx_model(chain)
    q0 = jnp.array([0.1, -0.2])

    def controller(t, q, qd, state):
        return pid(t, q, qd, ref(t), state)

    theirs = mjx_bridge.mjx_rollout(
        m, q0, jnp.zeros(2), dt=DT, steps=2000, controller=controller, controller_state=pid.init(q0)
    )
    ours = rollout(chain, pid, ref, q0, steps=2000)
    assert not bool(ours.diverged) and bool(theirs.finite)
    np.testing.assert_allclose(ours.q, theirs.q, atol=1e-8, rtol=0)
    np.testing.assert_allclose(ours.qd, theirs.qd, atol=1e-8, rtol=0)
    np.testing.assert_allclose(ours.tau, theirs.tau, atol=1e-8, rtol=0)


def test_trajectory_fields(pid, ref):
    q0 = jnp.array([0.1, -0.2])
    traj = rollout(CHEAP, pid, ref, q0, steps=STEPS)
    T = STEPS
    assert traj.t.shape == (T + 1,) and traj.q.shape == (T + 1, 2) and traj.qd.shape == (T + 1, 2)
    assert traj.tau.shape == (T, 2) and traj.q_ref.shape == (T + 1, 2)
    assert (
        traj.q.dtype == jnp.float64 and traj.diverged.shape == () and int(traj.diverged_step) == -1
    )
    np.testing.assert_allclose(traj.t, np.arange(T + 1) * DT, rtol=1e-15)
    np.testing.assert_array_equal(traj.q[0], q0)
    np.testing.assert_array_equal(traj.q_ref, np.broadcast_to(TARGET, (T + 1, 2)))
    # the first torque is the PID's at the initial state (finite-difference velocity 0)
    e = TARGET - q0
    np.testing.assert_allclose(traj.tau[0], np.array(KP) * e + np.array(KI) * e * DT, rtol=1e-14)
    assert bool(jnp.all(traj.valid))


def test_unstable_gains_are_flagged_exactly_and_the_rest_are_right(pid, ref):
    # dt kd / lambda_min(M) >> 2 for the second and fourth elements.
    kd = jnp.array([KD, [120.0, 3000.0], [60.0, 12.0], [1200.0, 2400.0]])
    pids = broadcast_batch(pid, 4).replace(kd=kd)
    batch = batch_rollout(CHEAP, pids, ref, jnp.zeros(2), steps=STEPS, batched=("controller",))
    np.testing.assert_array_equal(batch.diverged, [False, True, False, True])
    steps = np.asarray(batch.diverged_step)
    assert np.all(steps[[1, 3]] > 0) and np.all(steps[[0, 2]] == -1)
    # no NaN or inf anywhere, so batch statistics stay finite
    for leaf in jax.tree_util.tree_leaves(batch):
        assert bool(jnp.all(jnp.isfinite(leaf)))
    assert np.isfinite(float(jnp.mean(batch.q)))
    # frozen after divergence, zero torque recorded
    k = int(batch.diverged_step[1])
    np.testing.assert_array_equal(
        batch.q[1, k:], np.broadcast_to(batch.q[1, k - 1], batch.q[1, k:].shape)
    )
    np.testing.assert_array_equal(batch.tau[1, k - 1 :], 0.0)
    # vmap equals a loop, every field of every member (the frozen tails too), and so does the
    # batch run in chunks (pieces of 128, 128 and 44 cycles)
    chunked = batch_rollout(
        CHEAP, pids, ref, jnp.zeros(2), steps=STEPS, batched=("controller",), chunk=128
    )
    for i in range(4):
        single = rollout(CHEAP, pid.replace(kd=kd[i]), ref, jnp.zeros(2), steps=STEPS)
        for b in (batch, chunked):
            member = jax.tree_util.tree_map(lambda x, i=i: x[i], b)
            leaves = zip(
                jax.tree_util.tree_leaves(member), jax.tree_util.tree_leaves(single), strict=True
            )
            for a, s in leaves:
                np.testing.assert_allclose(a, s, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("bound", [0.2, 0.45])
def test_the_bound_flags_the_first_state_beyond_it(pid, ref, bound):
    # The loop's acceptance test (component by component, not a reduction) against the same
    # closed loop run with the default bound: the first state with some |q_i| or |qd_i| above
    # the bound is rejected, every state before it is kept.
    free = rollout(CHEAP, pid, ref, jnp.zeros(2), steps=STEPS)
    beyond = np.max(np.abs(np.concatenate([free.q, free.qd], axis=1)), axis=1) > bound
    assert beyond.any() and not beyond[0]
    k = int(np.argmax(beyond))
    bounded = rollout(CHEAP, pid, ref, jnp.zeros(2), steps=STEPS, bound=bound)
    assert bool(bounded.diverged) and int(bounded.diverged_step) == k
    np.testing.assert_array_equal(bounded.q[:k], free.q[:k])


def test_an_infinite_bound_still_flags_non_finite_states(pid, ref):
    unstable = pid.replace(kd=jnp.array([1200.0, 2400.0]))
    free = rollout(CHEAP, unstable, ref, jnp.zeros(2), steps=3000, bound=float("inf"))
    assert bool(free.diverged) and int(free.diverged_step) > 0
    assert bool(jnp.all(jnp.isfinite(free.q))) and bool(jnp.all(jnp.isfinite(free.tau)))


def test_gradient_of_a_batch_with_a_diverged_member_is_finite(pid, ref):
    kd = jnp.array([KD, [120.0, 3000.0]])

    def cost(kd):
        pids = broadcast_batch(pid, 2).replace(kd=kd)
        traj = batch_rollout(CHEAP, pids, ref, jnp.zeros(2), steps=STEPS, batched=("controller",))
        return jnp.mean(jax.vmap(_cost)(traj))

    g = jax.grad(cost)(kd)
    assert bool(jnp.all(jnp.isfinite(g))), g
    assert bool(jnp.any(g[0] != 0))


@pytest.fixture(scope="module")
def cost_fn(arm, ref):
    """Cost as a function of (gains, payload, q0, target): one compiled function reused."""

    def cost(params):
        plant = with_payload(arm, params["payload"])
        controller = make_pid(KP, KI, KD, dt=DT).replace(**params["gains"])
        traj = rollout(plant, controller, Step(params["target"]), params["q0"], steps=STEPS)
        return _cost(traj)

    return cost


@pytest.fixture(scope="module")
def params():
    return {
        "gains": {"kp": jnp.array(KP) / 4, "ki": jnp.array(KI) / 4, "kd": jnp.array(KD) / 2},
        "payload": jnp.asarray(0.3),
        "q0": jnp.array([0.1, -0.2]),
        "target": TARGET,
    }


def test_gradient_matches_central_differences(cost_fn, params):
    """Gains, system parameter (payload mass), initial state and reference, against
    central finite differences of the same jitted cost."""
    g = jax.jit(jax.grad(cost_fn))(params)
    f = jax.jit(cost_fn)
    leaves, treedef = jax.tree_util.tree_flatten(params)
    grads = jax.tree_util.tree_leaves(g)
    for i, (x, gx) in enumerate(zip(leaves, grads, strict=True)):
        flat = np.atleast_1d(np.asarray(x))
        for j in range(flat.size):
            h = 1e-6 * max(1.0, abs(flat[j]))

            def shifted(delta, i=i, j=j):
                new = list(leaves)
                v = np.atleast_1d(np.array(leaves[i], dtype=np.float64))
                v[j] += delta
                new[i] = jnp.asarray(v.reshape(np.shape(leaves[i])))
                return float(f(jax.tree_util.tree_unflatten(treedef, new)))

            fd = (shifted(h) - shifted(-h)) / (2 * h)
            np.testing.assert_allclose(np.atleast_1d(np.asarray(gx))[j], fd, rtol=2e-5, atol=1e-10)


def test_forward_mode_and_checkpointed_reverse_mode_agree(ref, params):
    def cost(gains, checkpoint=None):
        controller = make_pid(KP, KI, KD, dt=DT).replace(**gains)
        traj = rollout(CHEAP, controller, ref, params["q0"], steps=STEPS, checkpoint=checkpoint)
        return _cost(traj)

    gains = params["gains"]
    reverse = jax.grad(cost)(gains)
    forward = jax.jacfwd(cost)(gains)
    chunked = jax.grad(lambda g: cost(g, checkpoint=64))(gains)  # 4 chunks of 64 + 44
    for k in gains:
        assert bool(jnp.all(reverse[k] != 0))
        np.testing.assert_allclose(forward[k], reverse[k], rtol=1e-10)
        np.testing.assert_allclose(chunked[k], reverse[k], rtol=1e-12)


def test_unrolled_loop_equals_the_plain_one(pid, ref):
    q0 = jnp.array([0.1, -0.2])
    plain = rollout(CHEAP, pid, ref, q0, steps=50)
    # 3 does not divide 50, nor the chunks of 20 (scan's remainder path); chunked with it too
    for unrolled in (
        rollout(CHEAP, pid, ref, q0, steps=50, unroll=3),
        rollout(CHEAP, pid, ref, q0, steps=50, unroll=3, checkpoint=20),
        batch_rollout(CHEAP, pid, ref, q0[None], steps=50, unroll=3, chunk=20),
    ):
        leaves = zip(
            jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(unrolled), strict=True
        )
        for a, b in leaves:
            np.testing.assert_allclose(
                np.squeeze(b, 0) if b.ndim > a.ndim else b, a, rtol=1e-13, atol=1e-15
            )


def test_the_loop_carries_each_joints_state_apart_and_joins_it_exactly():
    # What the loop splits: the (n,) floating leaves (q, qd, eint, q_prev, edot); the clock,
    # the flags, the (max_delay, n) histories and the noise key stay whole.
    pid = make_pid(
        [9.0, 4.0], [1.0, 0.5], [2.0, 1.0], dt=DT, derivative_filter=0.01, noise_std=0.01,
        delay=1, max_delay=2,
    )  # fmt: skip
    q0, qd0 = jnp.array([0.1, -0.2]), jnp.array([0.3, 0.4])
    carry = rollout_module._init_carry(pid, q0, qd0, jax.random.key(0))
    to_joints, from_joints = rollout_module._per_joint(carry)
    parts = to_joints(carry)
    leaves = jax.tree_util.tree_leaves(carry)
    split = [isinstance(p, tuple) for p in parts]
    assert sum(split) == 5
    for leaf, part in zip(leaves, parts, strict=True):
        if isinstance(part, tuple):
            assert leaf.shape == (2,) and [p.shape for p in part] == [(), ()]
        else:
            assert part is leaf
    joined = jax.tree_util.tree_leaves(from_joints(parts))
    for a, b in zip(leaves, joined, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        if jnp.issubdtype(a.dtype, jnp.floating):
            np.testing.assert_array_equal(a, b)


def test_the_joints_stay_whole_off_the_cpu_and_the_rollout_is_the_same(monkeypatch, pid, ref):
    # The GPU's form (session 18: there the split carry halved the rollouts), forced here: no
    # leaf is split, and the trajectory equals the CPU form's to round-off (XLA may order a
    # sum differently: 1 ulp here in float64), flags and divergence steps exactly.
    assert rollout_module._joints_apart()  # the tests run on the CPU backend
    q0 = jnp.array([0.1, -0.2])
    apart = jax.tree_util.tree_leaves(rollout(CHEAP, pid, ref, q0, steps=20))
    with monkeypatch.context() as patch:
        patch.setattr(rollout_module, "_joints_apart", lambda: False)
        jax.clear_caches()  # the form is chosen at trace time
        carry = rollout_module._init_carry(pid, q0, jnp.zeros(2), jax.random.key(0))
        to_joints, _ = rollout_module._per_joint(carry)
        assert not any(isinstance(part, tuple) for part in to_joints(carry))
        whole = jax.tree_util.tree_leaves(rollout(CHEAP, pid, ref, q0, steps=20))
    jax.clear_caches()  # the tests that follow trace in the CPU's form again
    for a, b in zip(apart, whole, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-15)


def test_jit_equals_eager(pid, ref):
    q0 = jnp.array([0.1, -0.2])
    jitted = rollout(CHEAP, pid, ref, q0, steps=5)
    with jax.disable_jit():
        eager = rollout(CHEAP, pid, ref, q0, steps=5)
    for a, b in zip(
        jax.tree_util.tree_leaves(jitted), jax.tree_util.tree_leaves(eager), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)


def test_no_retrace_on_new_values_or_after_an_optax_update(pid, ref):
    q0 = jnp.zeros(2)
    rollout(CHEAP, pid, ref, q0, steps=STEPS)
    size = rollout_module._rollout_jit._cache_size()
    rollout(CHEAP, pid.replace(kp=pid.kp * 1.1), ref, q0 + 0.1, steps=STEPS)
    optimizer = optax.adam(1e-2)
    gains = pid.gains
    state = optimizer.init(gains)
    grads = jax.tree_util.tree_map(jnp.ones_like, gains)
    updates, state = optimizer.update(grads, state)
    gains = optax.apply_updates(gains, updates)
    rollout(CHEAP, pid.replace(**gains), ref, q0, steps=STEPS)
    rollout(cheap(1.0), pid, Step(jnp.array([0.1, 0.2])), q0, steps=STEPS)
    assert rollout_module._rollout_jit._cache_size() == size


def test_a_constant_system_changes_no_result_and_compiles_once_per_value(pid, ref):
    arm = planar_two_link()  # a chain, whose frames hold zeros and ones for XLA to fold
    q0s = jnp.array([[0.1, -0.2], [0.3, 0.0]])
    plain = batch_rollout(arm, pid, ref, q0s, steps=50)
    size = rollout_module._batch_rollout_jit._cache_size()
    for traj in (
        batch_rollout(arm, pid, ref, q0s, steps=50, constant_system=True),
        batch_rollout(planar_two_link(), pid, ref, q0s, steps=50, constant_system=True),
        batch_rollout(arm, pid, ref, q0s, steps=50, chunk=20, constant_system=True),
    ):
        leaves = zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(traj), strict=True)
        for a, b in leaves:
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-14)
    assert rollout_module._batch_rollout_jit._cache_size() == size + 1  # equal values
    heavier = with_payload(arm, 0.5)
    batch_rollout(heavier, pid, ref, q0s, steps=50, constant_system=True)
    assert rollout_module._batch_rollout_jit._cache_size() == size + 2

    def final(mass):
        traj = batch_rollout(with_payload(arm, mass), pid, ref, q0s, steps=5, constant_system=True)
        return traj.q[0, -1, 0]

    with pytest.raises(ValueError, match="constant_system needs a system with concrete"):
        jax.grad(final)(0.5)


def test_a_batch_of_constant_systems_compiles_in_what_they_share(pid, ref):
    # Plants that differ in their payload alone: geometry and gravity are compiled in, the
    # masses, centres of mass and inertias stay batched arguments, so new payload values (or
    # another batch size of the same kind) reuse the compiled program.
    arm = planar_two_link()
    q0s = jnp.array([[0.1, -0.2], [0.3, 0.0], [0.0, 0.1]])
    args = dict(steps=50, batched=("system", "q0"))

    def plants(masses):
        return jax.vmap(with_payload, (None, 0))(arm, jnp.asarray(masses))

    plain = batch_rollout(plants([0.0, 0.5, 2.0]), pid, ref, q0s, **args)
    constant = batch_rollout(plants([0.0, 0.5, 2.0]), pid, ref, q0s, constant_system=True, **args)
    leaves = zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(constant), strict=True)
    for a, b in leaves:
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-14)
    for i, mass in enumerate([0.0, 0.5, 2.0]):  # each rollout ran its own plant
        single = rollout(with_payload(arm, mass), pid, ref, q0s[i], steps=50)
        np.testing.assert_allclose(constant.q[i], single.q, rtol=1e-12, atol=1e-13)
    wrapped = rollout_module._Constant(plants([0.0, 0.5, 2.0]), batched=True).tree()
    assert wrapped.screw.shape == arm.screw.shape  # shared: compiled in, without a batch axis
    assert wrapped.home.shape == arm.home.shape
    assert wrapped.mass.shape == (3, 2)  # varies: a batched argument

    size = rollout_module._batch_rollout_jit._cache_size()
    other = batch_rollout(plants([1.0, 1.5, 0.2]), pid, ref, q0s, constant_system=True, **args)
    assert rollout_module._batch_rollout_jit._cache_size() == size  # new payloads, same program
    assert not np.allclose(other.q, constant.q)
    batch_rollout(  # a batch in which every leaf is shared compiles them all in
        plants([0.5, 0.5, 0.5]), pid, ref, q0s, constant_system=True, **args
    )
    assert rollout_module._batch_rollout_jit._cache_size() == size + 1


def test_batch_over_systems_states_and_keys_equals_a_loop(ref):
    pid = make_pid(KP, KI, KD, dt=DT, noise_std=1e-3)
    masses = jnp.array([0.0, 0.5, 2.0])
    systems = jax.vmap(cheap)(masses)
    q0s = jnp.array([[0.0, 0.0], [0.1, 0.0], [0.0, -0.1]])
    keys = jax.random.split(jax.random.key(0), 3)
    args = dict(steps=100, key=keys, batched=("system", "q0", "key"))
    batch = batch_rollout(systems, pid, ref, q0s, **args)
    chunked = batch_rollout(systems, pid, ref, q0s, chunk=50, **args)
    for i in range(3):
        single = rollout(cheap(masses[i]), pid, ref, q0s[i], steps=100, key=keys[i])
        np.testing.assert_allclose(batch.q[i], single.q, rtol=1e-13, atol=1e-13)
    leaves = zip(jax.tree_util.tree_leaves(batch), jax.tree_util.tree_leaves(chunked), strict=True)
    for a, b in leaves:
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    other_key = rollout(CHEAP, pid, ref, q0s[0], steps=100, key=keys[1])
    assert not np.allclose(batch.q[0], other_key.q)


SHARDED = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert len(jax.devices()) == 4, jax.devices()
    from lagrax.control import Step, batch_rollout, make_pid
    from lagrax.dynamics import LagrangianSystem

    def L(q, qd):  # a cheap 2-DoF system: this test is about the sharding
        return 0.5 * ((2.0 + jnp.cos(q[1])) * qd[0] ** 2 + qd[1] ** 2) - 9.81 * jnp.sin(q[0])

    system, pid = LagrangianSystem(L, 2), make_pid([50.0, 20.0], [10.0, 5.0], [5.0, 2.0], dt=1e-3)
    q0s = jnp.linspace(-0.2, 0.2, 14).reshape(7, 2)  # 7 does not divide over 4 devices
    args = (system, pid, Step(jnp.array([0.5, -0.3])), q0s)
    sharded = batch_rollout(*args, steps=50)
    single = batch_rollout(*args, steps=50, devices=jax.devices()[:1])
    assert sharded.q.shape == (7, 51, 2), sharded.q.shape
    np.testing.assert_allclose(sharded.q, single.q, rtol=1e-13, atol=1e-13)
    constant = batch_rollout(*args, steps=50, constant_system=True)
    np.testing.assert_allclose(constant.q, single.q, rtol=1e-12, atol=1e-12)
    assert len(constant.q.sharding.device_set) == 4
    print("ok", len(sharded.q.sharding.device_set))
    """
)


def test_batch_shards_over_several_host_devices():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    result = subprocess.run(
        [sys.executable, "-c", SHARDED], env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "ok 4" in result.stdout.splitlines(), result.stdout  # the result spans 4 devices


def test_errors(arm, pid, ref):
    q0 = jnp.zeros(2)
    with pytest.raises(
        ValueError, match=r"cycle time dt=0.001 differs from the rollout's dt=0.002"
    ):
        rollout(arm, pid, ref, q0, steps=10, dt=2e-3)
    with pytest.raises(ValueError, match="steps must be a positive int"):
        rollout(arm, pid, ref, q0, steps=0)
    with pytest.raises(ValueError, match=r"integrator must be one of \('euler', 'rk4'\)"):
        rollout(arm, pid, ref, q0, steps=10, integrator="leapfrog")
    with pytest.raises(ValueError, match=r"q0 must have shape \(2,\) for this 2-DoF system"):
        rollout(arm, pid, ref, jnp.zeros(3), steps=10)
    with pytest.raises(ValueError, match="batch with batch_rollout or jax.vmap"):
        rollout(arm, pid, ref, jnp.zeros((4, 2)), steps=10)
    with pytest.raises(ValueError, match="checkpoint must be None or a positive int"):
        rollout(arm, pid, ref, q0, steps=10, checkpoint=0)
    with pytest.raises(ValueError, match="unroll must be a positive int"):
        rollout(arm, pid, ref, q0, steps=10, unroll=0)
    with pytest.raises(ValueError, match="controller must have init"):
        rollout(arm, lambda *a: None, ref, q0, steps=10, dt=DT)
    with pytest.raises(ValueError, match="batched must name some of"):
        batch_rollout(arm, pid, ref, jnp.zeros((3, 2)), steps=10, batched=("gains",))
    with pytest.raises(ValueError, match="batched arguments disagree on the batch size"):
        batch_rollout(
            arm, pid, ref, jnp.zeros((3, 2)), jnp.zeros((4, 2)), steps=10, batched=("q0", "qd0")
        )


def test_numbers_that_cannot_be_simulated_are_refused_before_tracing(arm, pid, ref):
    # Under jit these would be tracers and pass unseen (a NaN trajectory flagged diverged):
    # rollout and batch_rollout check the concrete values first, a whole batch at once.
    q0, B = jnp.zeros(2), 3
    with pytest.raises(ValueError, match=r"PID.kp has non-finite entries \(the first at \(0,\)\)"):
        rollout(arm, pid.replace(kp=jnp.array([jnp.nan, 1.0])), ref, q0, steps=10)
    kps = jnp.ones((B, 2)).at[2, 1].set(jnp.inf)
    with pytest.raises(
        ValueError, match=r"PID.kp has non-finite entries \(the first at \(2, 1\)\)"
    ):
        batch_rollout(
            arm,
            broadcast_batch(pid, B).replace(kp=kps),
            ref,
            jnp.zeros((B, 2)),
            steps=10,
            batched=("controller", "q0"),
        )
    with pytest.raises(ValueError, match="PID.torque_limit must be positive"):
        rollout(arm, pid.replace(torque_limit=jnp.array([-1.0, 1.0])), ref, q0, steps=10)
    with pytest.raises(ValueError, match=r"Quintic.duration must be positive \(seconds\)"):
        rollout(arm, pid, Quintic(q0, q0 + 1.0, 0.0), q0, steps=10)
    quintics = jax.vmap(lambda T: Quintic(q0, q0 + 1.0, T))(jnp.array([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"Quintic.duration must be positive"):
        batch_rollout(arm, pid, quintics, jnp.zeros((2, 2)), steps=10, batched=("reference", "q0"))
    with pytest.raises(ValueError, match=r"q0 has non-finite entries \(the first at \(0,\)\)"):
        rollout(arm, pid, ref, jnp.array([jnp.nan, 0.0]), steps=10)
    with pytest.raises(ValueError, match=r"qd0 has non-finite entries \(the first at \(1, 0\)\)"):
        batch_rollout(
            arm, pid, ref, jnp.zeros((B, 2)), jnp.zeros((B, 2)).at[1, 0].set(jnp.inf),
            steps=10, batched=("q0", "qd0"),
        )  # fmt: skip
    with pytest.raises(ValueError, match=r"the reference gives q, qd, qdd of shapes \(\(3,\)"):
        rollout(arm, pid, Step(jnp.zeros(3)), q0, steps=10)
    # the same checks let traced values through (derivatives with respect to gains, q0)
    cost = lambda kp: jnp.sum(rollout(arm, pid.replace(kp=kp), ref, q0, steps=10).q[-1])  # noqa: E731
    assert np.all(np.isfinite(jax.grad(cost)(pid.kp)))


def test_ctrl_c_in_a_chunked_batch_keeps_the_chunks_that_finished(arm, pid, ref):
    q0s = jnp.zeros((3, 2)).at[:, 0].set(jnp.array([0.0, 0.1, 0.2]))
    full = batch_rollout(arm, pid, ref, q0s, steps=50)
    seen = []

    def progress(done):  # called once a chunk has run (not merely been queued)
        seen.append(done)
        if done == 40:
            raise KeyboardInterrupt

    with pytest.raises(RolloutInterrupted) as stop:
        batch_rollout(arm, pid, ref, q0s, steps=50, chunk=20, progress=progress)
    assert seen == [20, 40] and stop.value.steps_done == 40
    part = stop.value.trajectory
    assert part.q.shape == (3, 41, 2) and part.tau.shape == (3, 40, 2) and part.t.shape == (3, 41)
    for field in ("t", "q", "qd", "q_ref"):
        np.testing.assert_allclose(getattr(part, field), getattr(full, field)[:, :41], rtol=1e-14)
    np.testing.assert_allclose(part.tau, full.tau[:, :40], rtol=1e-14)
    assert isinstance(stop.value, KeyboardInterrupt)  # callers that know nothing of it stop
