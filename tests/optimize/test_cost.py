"""Costs and step metrics against hand-computed values (no rollouts: fast)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lagrax.control import Trajectory
from lagrax.optimize import (
    Cost,
    cost_terms,
    effort,
    overshoot,
    robust_reduce,
    saturation,
    step_info,
    step_metrics,
    torque_rate,
    tracking_error,
    trajectory_cost,
)


def traj(q, q_ref, tau, dt=0.1, diverged_step=-1):
    q, q_ref, tau = (jnp.asarray(x, jnp.float64) for x in (q, q_ref, tau))
    K = q.shape[0]
    return Trajectory(
        t=jnp.arange(K) * dt,
        q=q,
        qd=jnp.zeros_like(q),
        tau=tau,
        q_ref=q_ref,
        qd_ref=jnp.zeros_like(q),
        diverged=jnp.asarray(diverged_step >= 0),
        diverged_step=jnp.asarray(diverged_step, jnp.int32),
    )


# A 1-joint trajectory of 5 samples, dt = 0.1: e = 1 throughout, tau = 0, 1, 3, 3.
UNIT = traj(np.zeros((5, 1)), np.ones((5, 1)), [[0.0], [1.0], [3.0], [3.0]])


def test_tracking_terms_by_hand():
    assert float(tracking_error(UNIT, "mse")) == pytest.approx(1.0)
    assert float(tracking_error(UNIT, "iae")) == pytest.approx(5 * 0.1)
    assert float(tracking_error(UNIT, "itae")) == pytest.approx((0 + 0.1 + 0.2 + 0.3 + 0.4) * 0.1)
    # two joints: the mean over joints
    two = traj(np.zeros((5, 2)), np.tile([1.0, 3.0], (5, 1)), np.zeros((4, 2)))
    assert float(tracking_error(two, "mse")) == pytest.approx((1 + 9) / 2)
    assert float(tracking_error(two, "iae")) == pytest.approx((1 + 3) / 2 * 0.5)


def test_torque_terms_by_hand():
    assert float(effort(UNIT)) == pytest.approx((0 + 1 + 9 + 9) / 4)
    assert float(torque_rate(UNIT)) == pytest.approx((10**2 + 20**2 + 0) / 3)
    # |tau| / 2 - 0.9 = -0.9, -0.4, 0.6, 0.6
    assert float(saturation(UNIT, 2.0, 0.9)) == pytest.approx((0.36 + 0.36) / 4)
    assert float(saturation(UNIT, None)) == 0.0


def test_overshoot_counts_only_travel_past_the_goal():
    up = traj([[0.0], [0.5], [1.2], [1.1], [1.0]], np.linspace(0, 1, 5)[:, None], np.zeros((4, 1)))
    assert float(overshoot(up)) == pytest.approx((0.2**2 + 0.1**2) / 5)
    down = traj(-np.asarray(up.q), -np.asarray(up.q_ref), np.zeros((4, 1)))
    assert float(overshoot(down)) == pytest.approx(float(overshoot(up)))
    still = traj([[0.0], [0.3], [-0.3], [0.1], [0.0]], np.zeros((5, 1)), np.zeros((4, 1)))
    assert float(overshoot(still)) == 0.0  # a joint that is not commanded to move


def test_samples_after_a_divergence_are_masked_and_penalised():
    q = np.zeros((5, 1))
    q[3:] = 1e6  # junk after the divergence
    bad = traj(q, np.ones((5, 1)), [[0.0], [1.0], [1e6], [1e6]], diverged_step=3)
    assert float(tracking_error(bad, "mse")) == pytest.approx(1.0)  # samples 0..2
    assert float(effort(bad)) == pytest.approx((0 + 1) / 2)  # torques into samples 1, 2
    J = trajectory_cost(bad, Cost(divergence=100.0))
    assert float(J) == pytest.approx(1.0 + 100.0)


def test_weighted_sum_and_gradient():
    cost = Cost(effort=0.1, torque_rate=1e-3, saturation=2.0, overshoot=3.0)
    terms = cost_terms(UNIT, cost, torque_limit=2.0)
    J = trajectory_cost(UNIT, cost, torque_limit=2.0)
    want = terms["tracking"] + 0.1 * terms["effort"] + 1e-3 * terms["torque_rate"]
    want += 2.0 * terms["saturation"] + 3.0 * terms["overshoot"]
    assert float(J) == pytest.approx(float(want))

    # the cost is differentiable in the trajectory: grad vs central differences
    def f(tau):
        return trajectory_cost(traj(np.zeros((5, 1)), np.ones((5, 1)), tau), cost, torque_limit=2.0)

    tau = jnp.asarray([[0.3], [1.7], [2.5], [-1.9]])
    g = jax.grad(f)(tau)
    h = 1e-6
    fd = [(f(tau.at[i, 0].add(h)) - f(tau.at[i, 0].add(-h))) / (2 * h) for i in range(4)]
    np.testing.assert_allclose(np.asarray(g)[:, 0], np.asarray(fd), rtol=1e-6, atol=1e-9)


def test_cost_errors():
    with pytest.raises(ValueError, match="tracking must be one of"):
        Cost(tracking="rms")
    with pytest.raises(ValueError, match="effort must be a finite weight >= 0"):
        Cost(effort=-1.0)
    batched = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), UNIT)
    with pytest.raises(ValueError, match="vmap over a batch"):
        tracking_error(batched)
    with pytest.raises(ValueError, match="kind must be one of"):
        tracking_error(UNIT, "ise")


def test_robust_reduce():
    c = jnp.array([1.0, 4.0, 2.0, 3.0, 0.5])
    assert float(robust_reduce(c, "mean")) == pytest.approx(2.1)
    assert float(robust_reduce(c, "worst")) == 4.0
    assert float(robust_reduce(c, "cvar:0.2")) == 4.0  # ceil(0.2 * 5) = 1 scenario
    assert float(robust_reduce(c, "cvar:0.5")) == pytest.approx((4 + 3 + 2) / 3)  # ceil(2.5)
    assert float(robust_reduce(c, "cvar:1")) == pytest.approx(2.1)
    g = jax.grad(lambda c: robust_reduce(c, "cvar:0.4"))(c)  # the two worst share the gradient
    np.testing.assert_allclose(g, [0.0, 0.5, 0.0, 0.5, 0.0])
    for bad in ("median", "cvar:0", "cvar:1.5", "cvar:x"):
        with pytest.raises(ValueError, match="robust must be"):
            robust_reduce(c, bad)


# ------------------------------------------------------------------------------------------
# Step metrics: python-control's definitions on responses with closed-form characteristics
# ------------------------------------------------------------------------------------------

T = np.arange(0.0, 30.0, 1e-3)


def test_step_info_first_order():
    tau = 0.5
    y = 2.0 * (1.0 - np.exp(-T / tau))  # final value 2
    info = step_info(T, y)
    assert info["rise_time"] == pytest.approx(tau * np.log(9.0), abs=2e-3)  # 10% -> 90%
    assert info["settling_time"] == pytest.approx(tau * np.log(50.0), abs=2e-3)  # 2% band
    assert info["overshoot"] == 0.0 and info["undershoot"] == 0.0
    assert info["steady_state_value"] == pytest.approx(2.0)
    neg = step_info(T, -y)  # a step downwards: the same times
    assert neg["rise_time"] == pytest.approx(info["rise_time"])
    assert neg["settling_time"] == pytest.approx(info["settling_time"])


def test_step_info_second_order_underdamped():
    zeta, w = 0.3, 2.0
    wd = w * np.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * w * T) * (np.cos(wd * T) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * T))
    info = step_info(T, y, yfinal=1.0)
    assert info["overshoot"] == pytest.approx(
        100 * np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), rel=1e-5
    )
    assert info["peak_time"] == pytest.approx(np.pi / wd, abs=1e-3)
    assert info["peak"] == pytest.approx(1 + info["overshoot"] / 100, rel=1e-6)
    # settling: the envelope exp(-zeta w t) / sqrt(1 - zeta^2) bounds the last exit
    bound = np.log(1 / (0.02 * np.sqrt(1 - zeta**2))) / (zeta * w)
    assert 0.8 * bound < info["settling_time"] <= bound


def test_step_info_undershoot_and_undefined_cases():
    y = 1 - np.exp(-T) - 3 * T * np.exp(-T)  # dips to 1 - 3 e^(-2/3) at t = 2/3
    info = step_info(T, y, yfinal=1.0)
    assert info["undershoot"] == pytest.approx(-100 * (1 - 3 * np.exp(-2 / 3)), rel=1e-6)
    never = step_info(T, 1 + 0.5 * np.sin(T), yfinal=1.0)  # still outside the band at the end
    assert np.isnan(never["settling_time"])
    flat = step_info(T, np.zeros_like(T))  # y_final = 0: undefined, as in python-control
    assert np.isnan(flat["rise_time"]) and flat["peak"] == np.inf
    with pytest.raises(ValueError, match="one shape"):
        step_info(T, y[:-1])


def test_step_metrics_per_joint():
    t = np.arange(0, 5, 0.01)
    q = np.stack([0.5 * (1 - np.exp(-t / 0.2)), np.zeros_like(t)], axis=1)
    q_ref = np.tile([0.5, 0.0], (len(t), 1))
    tr = traj(q, q_ref, np.tile([2.0, -3.0], (len(t) - 1, 1)), dt=0.01)
    m = step_metrics(tr)
    assert m["rise_time"][0] == pytest.approx(0.2 * np.log(9), abs=0.011)
    assert np.isnan(m["rise_time"][1])  # the second joint does not move
    np.testing.assert_allclose(m["peak_torque"], [2.0, 3.0])
    np.testing.assert_allclose(m["rmse"], np.sqrt(np.mean((q_ref - q) ** 2, axis=0)))
    assert m["steady_state_error"][0] == pytest.approx(0.5 * np.exp(-t[-1] / 0.2))
