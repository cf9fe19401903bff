"""Lagrangian dynamics by autodiff against the lecture's closed form, the laws that hold for
every chain, central finite differences, and the JAX transformations."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lagrax.dynamics import (
    LagrangianSystem,
    bias,
    cholesky_solve,
    coriolis_matrix,
    forward_dynamics,
    gravity,
    inverse_dynamics,
    kinetic_energy,
    lagrangian,
    mass_matrix,
    planar_two_link,
    potential_energy,
    random_chain,
    with_friction,
)

TOL = 1e-9  # the closed-form tolerance (float64)
SETTINGS = settings(max_examples=15, deadline=None)
seeds = st.integers(min_value=0, max_value=2**31 - 1)


def closed_form(m1, m2, l1, l2, g, q, qd):
    """Modern Robotics eq. 8.9: M, c = C qd and G of the lecture's two-link arm."""
    c1, c2, s2, c12 = np.cos(q[0]), np.cos(q[1]), np.sin(q[1]), np.cos(q[0] + q[1])
    M = np.array(
        [
            [m1 * l1**2 + m2 * (l1**2 + 2 * l1 * l2 * c2 + l2**2), m2 * (l1 * l2 * c2 + l2**2)],
            [m2 * (l1 * l2 * c2 + l2**2), m2 * l2**2],
        ]
    )
    c = np.array(
        [-m2 * l1 * l2 * s2 * (2 * qd[0] * qd[1] + qd[1] ** 2), m2 * l1 * l2 * qd[0] ** 2 * s2]
    )
    G = np.array([(m1 + m2) * l1 * g * c1 + m2 * g * l2 * c12, m2 * g * l2 * c12])
    return M, c, G


def random_two_link_case(seed):
    rng = np.random.default_rng(seed)
    params = dict(
        m1=rng.uniform(0.1, 5.0),
        m2=rng.uniform(0.1, 5.0),
        l1=rng.uniform(0.1, 2.0),
        l2=rng.uniform(0.1, 2.0),
        g=rng.uniform(0.0, 20.0),
    )
    q, qd, x = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-5, 5, 2), rng.uniform(-10, 10, 2)
    return params, q, qd, x


def test_two_link_coriolis_matrix_is_the_christoffel_form():
    params, q, qd, _ = random_two_link_case(11)
    m2, l1, l2 = params["m2"], params["l1"], params["l2"]
    s2 = np.sin(q[1])
    C = m2 * l1 * l2 * s2 * np.array([[-qd[1], -(qd[0] + qd[1])], [qd[0], 0.0]])
    np.testing.assert_allclose(coriolis_matrix(planar_two_link(**params), q, qd), C, atol=1e-12)


# The public functions are jitted and cache their compilations per chain structure, so tests
# that call them directly on the same few chains share compilations: keep the structures few.
CHAINS = {n: random_chain(n, seed=n, prismatic_fraction=0.3) for n in (1, 3, 5)}
chain_sizes = st.sampled_from(sorted(CHAINS))


def random_chain_state(seed, n):
    rng = np.random.default_rng(seed)
    chain = CHAINS[n] if n in CHAINS else random_chain(n, seed=seed, prismatic_fraction=0.3)
    q, qd, tau = (jnp.asarray(rng.uniform(-2, 2, n)) for _ in range(3))
    return chain, q, qd, tau


@SETTINGS
@given(seeds)
def test_two_link_equals_the_lectures_closed_form(seed):
    params, q, qd, x = random_two_link_case(seed)
    arm = planar_two_link(**params)
    M, c, G = closed_form(**params, q=q, qd=qd)
    h = c + G
    scale = 1.0 + np.abs(M).max() * 10 + np.abs(h).max()
    np.testing.assert_allclose(mass_matrix(arm, q), M, atol=TOL * scale)
    np.testing.assert_allclose(gravity(arm, q), G, atol=TOL * scale)
    np.testing.assert_allclose(bias(arm, q, qd), h, atol=TOL * scale)
    np.testing.assert_allclose(coriolis_matrix(arm, q, qd) @ qd, c, atol=TOL * scale)
    tau = inverse_dynamics(arm, q, qd, x)
    np.testing.assert_allclose(tau, M @ x + h, atol=TOL * scale)
    qdd = forward_dynamics(arm, q, qd, x)
    np.testing.assert_allclose(qdd, np.linalg.solve(M, x - h), atol=TOL * scale)
    K = 0.5 * qd @ M @ qd
    np.testing.assert_allclose(kinetic_energy(arm, q, qd), K, atol=TOL * scale)
    y = params["l1"] * np.sin(q[0]), params["l1"] * np.sin(q[0]) + params["l2"] * np.sin(q.sum())
    P = params["g"] * (params["m1"] * y[0] + params["m2"] * y[1])  # P = m g y
    np.testing.assert_allclose(potential_energy(arm, q), P, atol=TOL * scale)


@SETTINGS
@given(seeds, chain_sizes)
def test_mass_matrix_is_symmetric_positive_definite(seed, n):
    chain, q, _, _ = random_chain_state(seed, n)
    M = mass_matrix(chain, q)
    np.testing.assert_allclose(M, M.T, atol=1e-13)
    assert np.linalg.eigvalsh(M).min() > 0.0


def mdot_minus_2c(chain, q, qd):
    Mdot = jax.jvp(lambda q: mass_matrix(chain, q), (q,), (qd,))[1]
    return Mdot - 2.0 * coriolis_matrix(chain, q, qd)


@SETTINGS
@given(seeds, chain_sizes)
def test_mdot_minus_2c_is_skew_symmetric(seed, n):
    chain, q, qd, _ = random_chain_state(seed, n)
    N = mdot_minus_2c(chain, q, qd)
    np.testing.assert_allclose(N, -N.T, atol=1e-10)
    # and the passivity identity that skew-symmetry buys: qd^T (Mdot - 2C) qd = 0
    np.testing.assert_allclose(qd @ N @ qd, 0.0, atol=1e-10)


@SETTINGS
@given(seeds, chain_sizes)
def test_identities_on_random_chains(seed, n):
    chain, q, qd, tau = random_chain_state(seed, n)
    G = gravity(chain, q)
    np.testing.assert_allclose(bias(chain, q, jnp.zeros_like(qd)), G, atol=1e-11)
    np.testing.assert_allclose(
        coriolis_matrix(chain, q, qd) @ qd + G, bias(chain, q, qd), atol=1e-10
    )
    qdd = forward_dynamics(chain, q, qd, tau)
    np.testing.assert_allclose(inverse_dynamics(chain, q, qd, qdd), tau, atol=1e-10)
    M = mass_matrix(chain, q)
    K = kinetic_energy(chain, q, qd)
    np.testing.assert_allclose(K, 0.5 * qd @ M @ qd, atol=1e-11)


@pytest.mark.parametrize("n", [7])
def test_inverse_of_forward_dynamics_for_every_size(n):
    chain, q, qd, tau = random_chain_state(n, n)
    qdd = forward_dynamics(chain, q, qd, tau)
    np.testing.assert_allclose(inverse_dynamics(chain, q, qd, qdd), tau, atol=1e-10)
    assert np.linalg.eigvalsh(mass_matrix(chain, q)).min() > 0.0


def rk4_step(system, q, qd, dt):
    def f(x):
        q, qd = jnp.split(x, 2)
        return jnp.concatenate([qd, forward_dynamics(system, q, qd, jnp.zeros_like(q))])

    x = jnp.concatenate([q, qd])
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return jnp.split(x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), 2)


@jax.jit
def energy(system, q, qd):
    return kinetic_energy(system, q, qd) + potential_energy(system, q)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_free_chain_conserves_energy_to_the_order_of_rk4(seed):
    """One RK4 step changes the energy by O(dt^5): halving dt divides the error by ~32."""
    chain, q, qd, _ = random_chain_state(seed, 3)
    step = jax.jit(rk4_step)
    E0 = energy(chain, q, qd)
    errors = [abs(energy(chain, *step(chain, q, qd, dt)) - E0) for dt in (4e-3, 2e-3)]
    assert errors[0] < 1e-6 * (1.0 + abs(E0))
    assert 16.0 < errors[0] / errors[1] < 64.0, errors


def test_free_two_link_energy_drift_over_a_swing():
    arm = planar_two_link()
    q, qd = jnp.array([0.4, 0.3]), jnp.zeros(2)

    @jax.jit
    def swing(q, qd):
        def body(state, _):
            return tuple(rk4_step(arm, *state, 1e-3)), None

        return jax.lax.scan(body, (q, qd), length=2000)[0]

    q1, qd1 = swing(q, qd)
    E0 = energy(arm, q, qd)
    assert abs(energy(arm, q1, qd1) - E0) < 1e-8 * abs(E0)
    assert np.abs(qd1).max() > 0.1  # it did swing


def test_grad_with_respect_to_link_masses_equals_central_differences():
    chain, q, qd, tau = random_chain_state(5, 5)

    def scalar(mass):
        system = _replace(chain, mass=mass)
        qdd = forward_dynamics(system, q, qd, tau)
        return jnp.sum(qdd * jnp.arange(1.0, 6.0)) + jnp.sum(qdd**2)

    grad = jax.grad(scalar)(chain.mass)
    eps = 1e-6
    scalar = jax.jit(scalar)
    fd = np.array(
        [
            (scalar(chain.mass.at[i].add(eps)) - scalar(chain.mass.at[i].add(-eps))) / (2 * eps)
            for i in range(5)
        ]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7)


def _replace(chain, **fields):
    return dataclasses.replace(chain, **fields)


def test_grad_with_respect_to_lengths_and_inertias_equals_central_differences():
    q, qd, tau = jnp.array([0.3, -0.8]), jnp.array([1.0, 0.5]), jnp.array([2.0, -1.0])

    def scalar(lengths):
        arm = planar_two_link(m1=1.3, m2=0.7, l1=lengths[0], l2=lengths[1])
        return jnp.sum(forward_dynamics(arm, q, qd, tau) ** 2)

    lengths = jnp.array([0.9, 0.6])
    grad = jax.grad(scalar)(lengths)
    eps = 1e-6
    fd = [(scalar(lengths + eps * e) - scalar(lengths - eps * e)) / (2 * eps) for e in jnp.eye(2)]
    np.testing.assert_allclose(grad, fd, rtol=1e-6)

    chain, q, qd, tau = random_chain_state(8, 3)

    def of_inertia(inertia):
        return jnp.sum(forward_dynamics(_replace(chain, inertia=inertia), q, qd, tau))

    direction = jnp.asarray(np.random.default_rng(0).normal(size=(3, 3, 3)))
    direction = direction + direction.transpose(0, 2, 1)
    along = jnp.sum(jax.grad(of_inertia)(chain.inertia) * direction)
    fd = (
        of_inertia(chain.inertia + eps * direction) - of_inertia(chain.inertia - eps * direction)
    ) / (2 * eps)
    np.testing.assert_allclose(along, fd, rtol=1e-6)


def test_forward_and_reverse_mode_agree():
    chain, q, qd, tau = random_chain_state(3, 3)
    f = functools.partial(forward_dynamics, chain)
    np.testing.assert_allclose(jax.jacfwd(f)(q, qd, tau), jax.jacrev(f)(q, qd, tau), atol=1e-10)


def _saved_by(policy, capsys) -> list[str]:
    """The residuals that `jax.checkpoint(..., policy)` of a squared forward dynamics stores
    beyond its constants and arguments, as `print_saved_residuals` reports them."""
    arm = planar_two_link()

    def f(q, qd, tau):
        return jnp.sum(forward_dynamics(arm, q, qd, tau) ** 2)

    capsys.readouterr()
    jax.ad_checkpoint.print_saved_residuals(
        jax.checkpoint(f, policy=policy), jnp.ones(2), jnp.ones(2), jnp.ones(2)
    )
    lines = capsys.readouterr().out.splitlines()
    return [line.split()[0] for line in lines if "constant" not in line and "argument" not in line]


def test_a_checkpoint_can_keep_the_forward_dynamics_and_factor(capsys):
    # What rollout's checkpointed chunks keep (lagrangian._SAVED): qdd (2,) and M's Cholesky
    # factor of the 2x2 mass matrix (3 numbers), not recomputed in the backward pass.
    keep = jax.checkpoint_policies.save_only_these_names(lagrangian._SAVED)
    assert sorted(_saved_by(keep, capsys)) == ["f64[2]", "f64[]", "f64[]", "f64[]"]
    assert _saved_by(jax.checkpoint_policies.nothing_saveable, capsys) == []


def _quadratic_lagrangian(q, qd, p):
    """A 13-DoF system (beyond the unrolled Cholesky solve) with a configuration-dependent
    mass matrix, cheap to compile: M = diag(p) + 0.1 (1 + cos q) (1 + cos q)^T."""
    w = 1.0 + jnp.cos(q)
    return 0.5 * jnp.sum(p * qd**2) + 0.05 * jnp.dot(w, qd) ** 2 + 9.81 * jnp.sum(jnp.sin(q))


@pytest.mark.parametrize(
    ("system", "every_check"),
    [
        (with_friction(planar_two_link(m1=1.3, m2=0.7), viscous=0.3, coulomb=0.2), True),
        (random_chain(4, seed=8, prismatic_fraction=0.5), False),  # positions an array
        (LagrangianSystem(_quadratic_lagrangian, 13, params=jnp.linspace(1.0, 2.0, 13)), True),
    ],
    ids=["two-link-friction", "4-dof", "13-dof-lagrangian"],
)
def test_forward_dynamics_derivatives_equal_plain_autodiff(system, every_check):
    # forward_dynamics differentiates by its inverse dynamics (a custom JVP rule); plain
    # autodiff of the same computation (M, h, Cholesky) is the independent truth here: in
    # reverse mode for every input; where every_check, also in forward mode, for some inputs
    # alone (the others' tangents symbolic zeros) and to second order (the 4-dof chain's
    # compiles are the slow ones)
    n = system.n_dof
    rng = np.random.default_rng(n)
    q, qd, tau = (jnp.asarray(rng.normal(size=n)) for _ in range(3))
    fd = forward_dynamics.__wrapped__
    plain = jax.jit(lambda *args: lagrangian._forward(*args)[0])
    argnums = (0, 1, 2, 3)
    expected = jax.jacfwd(plain, argnums)(system, q, qd, tau)
    checks = [(jax.jacrev, argnums)]
    if every_check:
        checks += [(jax.jacfwd, argnums), (jax.jacrev, (1, 3))]
    for mode, nums in checks:
        got = jax.jit(mode(fd, nums))(system, q, qd, tau)
        want = [expected[i] for i in nums]
        for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9)
    if every_check:

        def second(f):
            def cost(q, qd):
                return jnp.sum(f(system, q, qd, tau) ** 2)

            return jax.jit(jax.hessian(cost, (0, 1)))(q, qd)

        leaves = zip(jax.tree.leaves(second(plain)), jax.tree.leaves(second(fd)), strict=True)
        for a, b in leaves:
            np.testing.assert_allclose(b, a, rtol=1e-8, atol=1e-8)


def test_the_derivative_rule_reuses_the_primal_trace_in_a_loop():
    # Trace cost, not values: a gradient through a scan of forward_dynamics traces the
    # Lagrangian for the primal once and for one JVP of the inverse dynamics, no more (JAX's
    # trace cache missed the rule's call of the primal in loops, doubling a rollout
    # gradient's trace; lagrangian._forward_in_mesh_context)
    def counted_system():
        calls = []

        def L(q, qd):
            calls.append(None)
            return 0.5 * jnp.sum(qd**2) * (2.0 + jnp.cos(q[1])) - 9.81 * jnp.sum(jnp.sin(q))

        return LagrangianSystem(L, 2), calls

    x = jnp.array([0.3, -0.2])
    system, primal = counted_system()
    jax.jit(forward_dynamics).trace(system, x, x, x)
    system, inverse = counted_system()
    jax.jit(inverse_dynamics).trace(system, x, x, x)
    system, gradient = counted_system()

    def cost(tau):
        def step(state, _):
            q, qd = state
            qd = qd + 1e-3 * forward_dynamics(system, q, qd, tau)
            return (q + 1e-3 * qd, qd), None

        (q, _), _ = jax.lax.scan(step, (x, x), None, length=5)
        return jnp.sum(q**2)

    jax.jit(jax.grad(cost)).trace(x)
    assert len(gradient) == len(primal) + len(inverse)


def test_the_chain_constants_are_formed_once_per_derivative_call(monkeypatch):
    # Trace cost, not values: forward dynamics traces a chain's L once per column of M and
    # once for the bias, but forms the chain's constants (joint frames and their entries) only
    # where `_lagrangian_function` is called, once for M and once for the bias (chain.sweep);
    # forming them inside L made every one of those traces repeat them
    from lagrax.dynamics import chain as chain_module

    calls = []
    joint_frames = chain_module.joint_frames

    def counted(chain):
        calls.append(None)
        return joint_frames(chain)

    monkeypatch.setattr(chain_module, "joint_frames", counted)
    system = random_chain(4, seed=1)
    x = jnp.linspace(0.1, 0.4, 4)
    jax.make_jaxpr(lagrangian._forward.__wrapped__)(system, x, x, x)
    assert len(calls) == 2


def test_jit_equals_eager_and_vmap_equals_a_loop():
    chain = CHAINS[3]
    rng = np.random.default_rng(4)
    qs, qds, taus = (jnp.asarray(rng.normal(size=(3, 3))) for _ in range(3))
    for fn, args in [
        (forward_dynamics, (qs, qds, taus)),
        (inverse_dynamics, (qs, qds, taus)),
        (mass_matrix, (qs,)),
    ]:
        batched = jax.jit(jax.vmap(fn, in_axes=(None,) + (0,) * len(args)))(chain, *args)
        looped = np.stack([fn(chain, *(a[i] for a in args)) for i in range(3)])
        np.testing.assert_allclose(batched, looped, atol=1e-12, err_msg=fn.__name__)


def test_vmap_over_system_parameters():
    masses = jnp.array([[1.0, 1.0], [2.0, 0.5], [0.3, 3.0]])
    q, qd, tau = jnp.array([0.2, 0.4]), jnp.zeros(2), jnp.zeros(2)

    def qdd(m):
        return forward_dynamics(planar_two_link(m1=m[0], m2=m[1]), q, qd, tau)

    np.testing.assert_allclose(jax.vmap(qdd)(masses), np.stack([qdd(m) for m in masses]))


def test_a_second_call_with_new_values_does_not_retrace():
    traces = []

    @jax.jit
    def step(chain, q, qd, tau):
        traces.append(1)
        return forward_dynamics(chain, q, qd, tau)

    chain = CHAINS[3]
    step(chain, jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))
    step(_replace(chain, mass=chain.mass * 2.0), jnp.ones(3), jnp.ones(3), jnp.ones(3))
    assert len(traces) == 1


def test_dtype_follows_the_inputs():
    arm32 = planar_two_link(dtype=jnp.float32)
    z32 = jnp.zeros(2, jnp.float32)
    assert forward_dynamics(arm32, z32, z32, z32).dtype == jnp.float32
    assert mass_matrix(arm32, z32).dtype == jnp.float32
    # a float64 system is never computed (or differentiated) in the states' float32
    assert forward_dynamics(planar_two_link(), z32, z32, z32).dtype == jnp.float64


def test_cholesky_solve_matches_numpy_for_small_and_large_systems():
    rng = np.random.default_rng(0)
    for n in (1, 3, 7, 13):
        A = rng.normal(size=(n, n))
        M = A @ A.T + n * np.eye(n)
        b = rng.normal(size=n)
        np.testing.assert_allclose(
            cholesky_solve(jnp.asarray(M), jnp.asarray(b)), np.linalg.solve(M, b), rtol=1e-10
        )


def two_link_lagrangian(q, qd, p):
    """The lecture's L = K - P for the two-link arm, written by hand (p = m1, m2, l1, l2, g)."""
    m1, m2, l1, l2, g = p
    y1 = l1 * jnp.sin(q[0])
    y2 = y1 + l2 * jnp.sin(q[0] + q[1])
    v1 = l1 * qd[0]
    v2x = -l1 * jnp.sin(q[0]) * qd[0] - l2 * jnp.sin(q[0] + q[1]) * (qd[0] + qd[1])
    v2y = l1 * jnp.cos(q[0]) * qd[0] + l2 * jnp.cos(q[0] + q[1]) * (qd[0] + qd[1])
    K = 0.5 * m1 * v1**2 + 0.5 * m2 * (v2x**2 + v2y**2)
    return K - (m1 * g * y1 + m2 * g * y2)


def test_user_lagrangian_gives_the_same_dynamics_as_the_chain():
    p = jnp.array([1.3, 0.7, 0.9, 0.6, 9.81])
    system = LagrangianSystem(two_link_lagrangian, 2, params=p)
    arm = planar_two_link(*p)
    rng = np.random.default_rng(1)
    for _ in range(5):
        q, qd, tau = (jnp.asarray(rng.uniform(-2, 2, 2)) for _ in range(3))
        for fn, args in [
            (mass_matrix, (q,)),
            (gravity, (q,)),
            (bias, (q, qd)),
            (coriolis_matrix, (q, qd)),
            (forward_dynamics, (q, qd, tau)),
            (inverse_dynamics, (q, qd, tau)),
            (kinetic_energy, (q, qd)),
            (potential_energy, (q,)),
        ]:
            np.testing.assert_allclose(fn(system, *args), fn(arm, *args), atol=1e-11)


def test_grad_with_respect_to_lagrangian_parameters():
    q, qd, tau = jnp.array([0.3, -0.8]), jnp.array([1.0, 0.5]), jnp.array([2.0, -1.0])

    def scalar(p):
        return jnp.sum(forward_dynamics(LagrangianSystem(two_link_lagrangian, 2, p), q, qd, tau))

    def scalar_chain(p):
        return jnp.sum(forward_dynamics(planar_two_link(*p), q, qd, tau))

    p = jnp.array([1.3, 0.7, 0.9, 0.6, 9.81])
    np.testing.assert_allclose(jax.grad(scalar)(p), jax.grad(scalar_chain)(p), rtol=1e-10)


def test_closure_lagrangian_without_params():
    pendulum = LagrangianSystem(lambda q, qd: 0.5 * qd[0] ** 2 + 9.81 * jnp.cos(q[0]), 1)
    np.testing.assert_allclose(
        forward_dynamics(pendulum, jnp.array([0.5]), jnp.zeros(1), jnp.zeros(1)),
        [-9.81 * np.sin(0.5)],
    )


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda a: mass_matrix(a, jnp.zeros(3)), r"q must have shape \(2,\) for a 2-DoF system"),
        (lambda a: bias(a, jnp.zeros(2), jnp.zeros(1)), r"qd must have shape \(2,\)"),
        (
            lambda a: forward_dynamics(a, jnp.zeros(2), jnp.zeros(2), jnp.zeros((8, 2))),
            r"tau must have shape \(2,\).*batch with jax.vmap",
        ),
        (
            lambda a: inverse_dynamics(a, jnp.zeros(2), jnp.zeros(2), jnp.zeros(2, complex)),
            r"qdd must be a real floating array, got dtype complex128",
        ),
        (lambda a: gravity("arm", jnp.zeros(2)), r"expected a lagrax.dynamics.Chain or Lagrangian"),
        (
            lambda a: mass_matrix(LagrangianSystem(lambda q, qd: q, 2), jnp.zeros(2)),
            r"the Lagrangian must return a scalar, got shape \(2,\)",
        ),
        (
            lambda a: gravity(LagrangianSystem(lambda q, qd: 0.0, 0), jnp.zeros(0)),
            r"n_dof must be a positive int",
        ),
    ],
)
def test_bad_inputs_are_refused_with_a_clear_message(call, match):
    with pytest.raises(ValueError, match=match):
        call(planar_two_link())


def test_integer_states_are_promoted_not_refused():
    np.testing.assert_allclose(gravity(planar_two_link(), [0, 0]), [3 * 9.81, 9.81], rtol=1e-12)
