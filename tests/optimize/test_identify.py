"""Identification: data, the autodiff regressor, base parameters, least squares (lagrax and MJX
data), the physically consistent fit, friction, and numerical differentiation.

One chain structure throughout (the shipped planar_3link: three uniform rods), so the regressor,
the inverse dynamics and the L-BFGS fit compile once for the whole module.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lagrax.dynamics import (
    inverse_dynamics,
    joint_friction,
    load_model,
    mjx_model,
    with_friction,
)
from lagrax.optimize import (
    Friction,
    add_noise,
    differentiate,
    exciting_trajectory,
    fit_consistent,
    friction_torque,
    from_inverse_dynamics,
    from_mjx,
    from_trajectory,
    inertial_parameters,
    is_physical,
    least_squares,
    load_dataset,
    make_dataset,
    predict_torque,
    pseudo_inertia,
    regressor,
    save_dataset,
    stacked_regressor,
    torque_nmse,
    with_inertial_parameters,
)


@pytest.fixture(scope="module")
def arm():
    return load_model("planar_3link")


@pytest.fixture(scope="module")
def pi_true(arm):
    return np.asarray(inertial_parameters(arm))


@pytest.fixture(scope="module")
def train(arm):
    ex = exciting_trajectory(3, seed=0, frequency=0.5)
    return from_inverse_dynamics(arm, ex, duration=2.0, dt=1e-2)


@pytest.fixture(scope="module")
def held_out(arm):
    ex = exciting_trajectory(3, seed=9, frequency=0.5)
    return from_inverse_dynamics(arm, ex, duration=2.0, dt=1e-2)


@pytest.fixture(scope="module")
def W(arm, train):
    return np.asarray(stacked_regressor(arm, train))


def _base_error(ls, pi_true):
    """Largest error of the identified base parameters, relative to the largest true one."""
    true = ls.identifiability.base @ pi_true
    return np.max(np.abs(ls.base - true)) / np.max(np.abs(true))


def test_parameters_round_trip(arm, pi_true):
    back = with_inertial_parameters(arm, pi_true, validate=True)
    np.testing.assert_allclose(back.mass, arm.mass, rtol=1e-14)
    np.testing.assert_allclose(back.com, arm.com, atol=1e-14)
    np.testing.assert_allclose(back.inertia, arm.inertia, atol=1e-14)
    # the rods' pseudo-inertias are positive definite (barely: thin rods)
    assert is_physical(pi_true, 3).all()
    with pytest.raises(ValueError, match=r"pi must have shape \(30,\), or \(36,\) with friction"):
        with_inertial_parameters(arm, np.ones(29))
    # with friction: (36,) sets the chain's coefficients too, and round-trips
    pi_f = np.concatenate([pi_true, [0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    chain_f = with_inertial_parameters(arm, pi_f, validate=True)
    np.testing.assert_array_equal(chain_f.viscous, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(chain_f.coulomb, [0.4, 0.5, 0.6])
    np.testing.assert_allclose(inertial_parameters(chain_f, friction=True), pi_f, atol=1e-14)
    with pytest.raises(ValueError, match=r"Chain.coulomb friction must be >= 0"):
        with_inertial_parameters(arm, np.concatenate([pi_true, np.zeros(3), -np.ones(3)]),
                                 validate=True)  # fmt: skip


def test_regressor_reproduces_tau(W, train, pi_true):
    tau = train.tau.reshape(-1)
    assert np.max(np.abs(W @ pi_true - tau)) <= 1e-12 * np.max(np.abs(tau))


def test_tau_is_linear_in_pi(arm, pi_true, train, W):
    """The regressor is the same at any parameters, and tau(a p1 + b p2) = a tau(p1) + b tau(p2)
    through the pi -> Chain map (same shapes as the fixtures, so nothing recompiles)."""
    rng = np.random.default_rng(1)
    p2 = pi_true * rng.uniform(0.5, 1.5, size=30)
    W2 = stacked_regressor(with_inertial_parameters(arm, p2), train)
    np.testing.assert_allclose(W2, W, rtol=0, atol=1e-10)
    ex = exciting_trajectory(3, seed=0, frequency=0.5)

    def tau(p):
        chain = with_inertial_parameters(arm, jnp.asarray(p))
        return from_inverse_dynamics(chain, ex, duration=2.0, dt=1e-2).tau

    mix = 0.3 * pi_true + 0.7 * p2
    np.testing.assert_allclose(tau(mix), 0.3 * train.tau + 0.7 * tau(p2), atol=1e-10)
    np.testing.assert_allclose((W @ p2).reshape(-1, 3), tau(p2), atol=1e-10)


def test_single_state_regressor(arm, pi_true, train):
    q, qd, qdd, tau = train.q[7], train.qd[7], train.qdd[7], train.tau[7]
    Y = regressor(arm, q, qd, qdd, friction=True)
    assert Y.shape == (3, 36)
    np.testing.assert_allclose(Y[:, :30] @ pi_true, tau, atol=1e-12)
    np.testing.assert_allclose(Y[:, 30:33], np.diag(qd))
    np.testing.assert_allclose(Y[:, 33:], np.diag(np.sign(qd)))
    with pytest.raises(ValueError, match=r"must each have shape \(3,\)"):
        regressor(arm, q[:2], qd, qdd)


def test_base_parameters_of_planar_chain(arm, train, W):
    """A planar 3R chain has 3 base parameters per link (ZZR, MXR, MY: Khalil and Dombre)."""
    ls = least_squares(arm, train, W=W)
    ident = ls.identifiability
    assert ident.rank == 9
    status = dict(zip(ident.names, ident.status, strict=True))
    for link in arm.names:  # out of plane: never acts on joints about z
        for p in ("mc_z", "I_xz", "I_yz", "I_xy"):
            assert status[f"{link}.{p}"] == "unidentifiable"
    assert status["link3.mc_y"] == "identifiable"
    assert status["link1.m"] == "unidentifiable"  # at the origin, on joint 1's axis
    assert status["link2.m"] == "combination"
    assert len(ident.base_names()) == 9


def test_least_squares_lagrax_noise_free(arm, train, W, pi_true, held_out):
    ls = least_squares(arm, train, W=W)
    assert _base_error(ls, pi_true) < 1e-6
    assert ls.residual < 1e-10
    nmse = torque_nmse(predict_torque(arm, ls.pi, held_out), held_out.tau)
    assert np.all(nmse < 1e-12)


def test_least_squares_mjx_noise_free(arm, pi_true):
    """MJX's Euler rollout under a PD loop: the velocity differences are its accelerations."""
    _, m = mjx_model(arm)
    ex = exciting_trajectory(3, seed=3, frequency=0.5)
    ds, out = from_mjx(m, ex, duration=1.0, dt=1e-3, kp=50.0, kd=5.0)
    assert ds.n_samples == 1000 and bool(out.finite)
    with pytest.raises(TypeError, match="expected an mjx.Model, got tuple"):
        from_mjx(mjx_model(arm), ex, duration=1.0)
    ls = least_squares(arm, ds)
    assert ls.identifiability.rank == 9
    assert _base_error(ls, pi_true) < 1e-6


def test_consistent_fit_noise_free(arm, train, W, pi_true):
    fit = fit_consistent(arm, train, init=1.3 * pi_true, W=W, prior_weight=0.0, steps=300)
    ls = least_squares(arm, train, W=W)
    K = ls.identifiability.base
    assert np.max(np.abs(K @ fit.pi - K @ pi_true)) < 1e-5 * np.max(np.abs(K @ pi_true))
    assert is_physical(fit.pi, 3).all()
    # fit.pi is the best point evaluated: at a zero-residual optimum L-BFGS's later iterates
    # step about on round-off (which ones depends on the last bits of W), so the loss of the
    # returned point is the history's minimum, not its last entry
    assert fit.loss.min() < 1e-10 * fit.loss[0]


@pytest.mark.parametrize("duration", [1.0, 0.05])  # 300 torque rows, and 15 (< 30 parameters)
def test_consistent_fit_loss_is_the_normalised_torque_loss(arm, duration):
    """The loss history (from one QR factorisation of the normalised regressor and torques)
    is the docstring's loss: at the returned point it equals the loss computed from the
    predicted torques, with noise (a residual no parameters explain) and with fewer torque
    rows than parameters."""
    ex = exciting_trajectory(3, seed=0, frequency=0.5)
    ds = add_noise(
        from_inverse_dynamics(arm, ex, duration=duration, dt=1e-2), jax.random.key(1), tau=0.1
    )
    fit = fit_consistent(arm, ds, steps=30)
    s = np.std(np.asarray(ds.tau), axis=0) + 1e-12
    residual = (np.asarray(predict_torque(arm, fit.pi, ds)) - np.asarray(ds.tau)) / s
    prior = np.asarray(inertial_parameters(arm))
    direct = np.mean(np.sum(residual**2, axis=1)) + 1e-8 * np.sum((fit.pi - prior) ** 2)
    np.testing.assert_allclose(fit.loss.min(), direct, rtol=1e-9, atol=1e-14)
    if duration == 1.0:
        assert direct > 1e-4  # the noise leaves a residual: the constant term is tested too


def test_consistent_fit_default_start_and_adam(arm, train, W, pi_true):
    """The default start (the unconstrained minimiser, lifted to physical) fits the noise-free
    data already; both solvers keep the best point they evaluate, so a few steps return the
    base parameters (L-BFGS from an arbitrary start needs ~300 steps, Adam far more)."""
    K = least_squares(arm, train, W=W).identifiability.base
    scale = np.max(np.abs(K @ pi_true))
    for solver in ("lbfgs", "adam"):
        fit = fit_consistent(arm, train, W=W, steps=20, solver=solver)
        assert np.all(np.isfinite(fit.loss)) and is_physical(fit.pi, 3).all()
        assert np.max(np.abs(K @ fit.pi - K @ pi_true)) < 1e-5 * scale


def test_consistent_fit_default_start_is_accurate_to_round_off(arm, train, W):
    """The default start solves the regularised least squares in its stacked form, so on
    noise-free data its normalised torque loss is round-off squared (6e-31 measured); the
    normal equations square the regressor's condition number and started at 7.6e-25."""
    fit = fit_consistent(arm, train, W=W, steps=1)
    assert fit.loss[0] < 1e-27


def test_consistent_fit_rejects_a_bad_prior_weight(arm, train, W):
    for weight in (-1e-8, float("nan")):
        with pytest.raises(ValueError, match="prior_weight must be a finite number >= 0"):
            fit_consistent(arm, train, W=W, prior_weight=weight)


def test_least_squares_goes_non_physical_where_consistent_fit_does_not(arm, pi_true, held_out):
    """Poor excitation (0.1 rad, two harmonics, 1 s) and torque noise 0.2 N m. Least squares,
    even given the true parameters for every direction the data leave free, returns links whose
    pseudo-inertia is indefinite; the log-Cholesky fit stays physical and predicts held-out
    torques better."""
    ex = exciting_trajectory(3, seed=0, frequency=0.5, amplitude=0.1, harmonics=2)
    clean = from_inverse_dynamics(arm, ex, duration=1.0, dt=1e-2)
    noisy = add_noise(clean, jax.random.key(0), tau=0.2)
    W = stacked_regressor(arm, noisy)
    ls = least_squares(arm, noisy, W=W, prior=pi_true)
    fit = fit_consistent(arm, noisy, init=pi_true, W=W, steps=300, prior_weight=1e-4)
    assert not is_physical(ls.pi, 3).any()
    eig = [np.linalg.eigvalsh(np.asarray(pseudo_inertia(p)))[0] for p in ls.pi.reshape(3, 10)]
    assert min(eig) < -1e-3
    assert is_physical(fit.pi, 3).all()
    assert np.all(np.linalg.eigvalsh(np.asarray(fit.chain.inertia)) >= 0)
    nmse_ls = torque_nmse(predict_torque(arm, ls.pi, held_out), held_out.tau)
    nmse_fit = torque_nmse(predict_torque(arm, fit.pi, held_out), held_out.tau)
    assert np.all(nmse_fit < nmse_ls)


def test_noisy_positions_differentiated(arm, pi_true):
    """1 mrad noise on q at 1 kHz, qd and qdd by Savitzky-Golay: held-out torque nMSE < 1 %."""
    ex = exciting_trajectory(3, seed=4, frequency=0.5)
    clean = from_inverse_dynamics(arm, ex, duration=4.0, dt=1e-3)
    q_meas = clean.q + 1e-3 * jax.random.normal(jax.random.key(1), clean.q.shape)
    ds = from_trajectory(q_meas, clean.tau, dt=1e-3, window=101, order=3)
    assert ds.n_samples == clean.n_samples - 100
    ls = least_squares(arm, ds[::4])
    held = from_inverse_dynamics(arm, exciting_trajectory(3, seed=5, frequency=0.5), duration=2.0)
    nmse = torque_nmse(predict_torque(arm, ls.pi, held[::10]), held.tau[::10])
    assert np.all(nmse < 1e-2), nmse


def test_friction_identified(arm, train, W, pi_true):
    friction = Friction(jnp.array([0.5, 0.3, 0.1]), jnp.array([1.0, 0.4, 0.2]))
    ex = exciting_trajectory(3, seed=0, frequency=0.5)
    ds = from_inverse_dynamics(arm, ex, duration=2.0, dt=1e-2, friction=friction)
    ls = least_squares(arm, ds, friction=True)
    ident = ls.identifiability
    assert ident.rank == 15
    status = dict(zip(ident.names, ident.status, strict=True))
    assert all(status[f"{link}.{k}"] == "identifiable" for link in arm.names for k in ("fv", "fc"))
    np.testing.assert_allclose(ls.pi[30:33], friction.viscous, rtol=1e-8)
    np.testing.assert_allclose(ls.pi[33:], friction.coulomb, rtol=1e-8)
    assert _base_error(ls, np.concatenate([pi_true, friction.viscous, friction.coulomb])) < 1e-6


FV_TRUE, FC_TRUE = np.array([0.5, 0.3, 0.1]), np.array([1.0, 0.4, 0.2])


def test_friction_torque_is_the_chains_law(arm):
    qd = jnp.array([0.7, 0.0, -2.0])
    chain = with_friction(arm, viscous=FV_TRUE, coulomb=FC_TRUE)
    np.testing.assert_array_equal(
        friction_torque(Friction(chain.viscous, chain.coulomb), qd), joint_friction(chain, qd)
    )


def test_chain_friction_is_identified_and_then_simulates(arm):
    """Data from a chain that carries friction (inverse_dynamics adds it): least squares
    recovers it, the identified parameters make a chain whose own dynamics (friction included)
    reproduce held-out torques, and the consistent fit hands its friction to its chain."""
    true = with_friction(arm, viscous=FV_TRUE, coulomb=FC_TRUE)
    ex = exciting_trajectory(3, seed=0, frequency=0.5)
    ds = from_inverse_dynamics(true, ex, duration=2.0, dt=1e-2)
    W = stacked_regressor(arm, ds, friction=True)
    prior = inertial_parameters(arm, friction=True)  # nonzero masses in the free directions
    ls = least_squares(arm, ds, friction=True, W=W, prior=prior)
    np.testing.assert_allclose(ls.pi[30:33], FV_TRUE, rtol=1e-8)
    np.testing.assert_allclose(ls.pi[33:], FC_TRUE, rtol=1e-8)
    identified = with_inertial_parameters(arm, ls.pi)
    np.testing.assert_allclose(identified.viscous, FV_TRUE, rtol=1e-8)
    # the identified chain simulates: its inverse dynamics (friction included) on new motion
    held = from_inverse_dynamics(true, exciting_trajectory(3, seed=9, frequency=0.5), duration=2.0)
    tau_id = jax.vmap(lambda a, b, c: inverse_dynamics(identified, a, b, c))(
        held.q, held.qd, held.qdd
    )
    assert np.all(torque_nmse(tau_id, held.tau) < 1e-12)
    np.testing.assert_allclose(
        predict_torque(arm, ls.pi, held, friction=True), tau_id, rtol=1e-9, atol=1e-9
    )
    fit = fit_consistent(arm, ds, friction=True, W=W, steps=50)
    # started at the unconstrained minimiser (lifted to physical), it recovers the friction
    # (measured: 1e-4 relative at worst; from the chain's own parameters 2,000 L-BFGS steps
    # had left 24%)
    np.testing.assert_allclose(fit.pi[30:33], FV_TRUE, rtol=1e-3)
    np.testing.assert_allclose(fit.pi[33:], FC_TRUE, rtol=1e-3)
    np.testing.assert_array_equal(fit.chain.viscous, fit.pi[30:33])
    np.testing.assert_array_equal(fit.chain.coulomb, fit.friction.coulomb)
    assert np.all(fit.pi[30:] >= 0)
    # it starts at the optimum (up to the lift and the prior's pull): the iterates stay there
    # to round-off (the last one may sit a few ulps of the loss above the first)
    assert np.all(np.isfinite(fit.loss)) and fit.loss.max() < fit.loss[0] * (1 + 1e-5)


def test_known_chain_friction_is_subtracted(arm, pi_true, W):
    """friction=False: the chain's own friction is known; the inertial fit is as exact as
    without friction, and predict_torque adds the friction back."""
    true = with_friction(arm, viscous=FV_TRUE, coulomb=FC_TRUE)
    ds = from_inverse_dynamics(true, exciting_trajectory(3, seed=0, frequency=0.5), duration=2.0,
                               dt=1e-2)  # fmt: skip
    ls = least_squares(true, ds, W=W)
    assert _base_error(ls, pi_true) < 1e-6
    np.testing.assert_allclose(predict_torque(true, ls.pi, ds, W=W), ds.tau, atol=1e-9)
    # ... while ignoring it (the frictionless nominal) leaves a large residual
    assert least_squares(arm, ds, W=W).residual > 0.1


def test_excitation_derivatives_and_swing():
    ex = exciting_trajectory(2, seed=2, frequency=0.3, amplitude=0.7, offset=[0.1, -0.2])
    t = jnp.asarray(1.234)
    ref, (dq, dqd) = jax.jvp(lambda t: tuple(ex(t)[:2]), (t,), (jnp.ones(()),))
    np.testing.assert_allclose(dq, ex(t).qd, atol=1e-12)
    np.testing.assert_allclose(dqd, ex(t).qdd, atol=1e-12)
    q = jax.vmap(ex)(jnp.linspace(0.0, ex.period, 2001)).q
    assert np.all(np.abs(q - ex.offset).max(axis=0) <= 0.7 + 1e-12)
    np.testing.assert_allclose(ex(0.0).q, ex(ex.period).q, atol=1e-12)  # periodic
    with pytest.raises(ValueError, match="frequency and amplitude must be positive"):
        exciting_trajectory(2, amplitude=0.0)


def test_differentiate_is_exact_on_polynomials():
    t = np.arange(50) * 0.01
    q = np.stack([1 + 2 * t - 3 * t**2, 0.5 * t**3 - t], axis=1)
    qd_true = np.stack([2 - 6 * t, 1.5 * t**2 - 1], axis=1)
    qdd_true = np.stack([-6 + 0 * t, 3 * t], axis=1)
    _, qd, qdd, valid = differentiate(q, 0.01, method="savgol", window=7, order=3)
    np.testing.assert_allclose(qd, qd_true[valid], atol=1e-9)
    np.testing.assert_allclose(qdd, qdd_true[valid], atol=1e-7)
    _, qd, qdd, valid = differentiate(q[:, :1], 0.01, method="central")
    np.testing.assert_allclose(qd, qd_true[valid, :1], atol=1e-9)
    np.testing.assert_allclose(qdd, qdd_true[valid, :1], atol=1e-7)
    with pytest.raises(ValueError, match="odd window"):
        differentiate(q, 0.01, window=8)
    with pytest.raises(ValueError, match="'central' or 'savgol'"):
        differentiate(q, 0.01, method="spline")


def test_dataset_io_and_errors(tmp_path, train):
    path = tmp_path / "data.npz"
    save_dataset(path, train)
    back = load_dataset(path)
    np.testing.assert_array_equal(back.tau, train.tau)
    np.savez(tmp_path / "q_only.npz", q=np.asarray(train.q), tau=np.asarray(train.tau))
    with pytest.raises(ValueError, match="give the sample times"):
        load_dataset(tmp_path / "q_only.npz")
    short = load_dataset(tmp_path / "q_only.npz", dt=1e-2, window=5)
    assert short.n_samples == train.n_samples - 4
    with pytest.raises(ValueError, match=r"Dataset.tau has shape \(3, 2\); expected \(3, 3\)"):
        make_dataset(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        make_dataset(*(np.full((2, 2), np.nan),) * 4)
