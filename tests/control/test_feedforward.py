"""Computed torque, gravity compensation and their pairing with the PID, measured on the
lecture's two-link arm."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lagrax.control import (
    ComputedTorque,
    GravityCompensation,
    Quintic,
    computed_torque,
    computed_torque_pid,
    make_pid,
    pd_gravity,
    rollout,
)
from lagrax.dynamics import forward_dynamics, gravity, planar_two_link

DT = 1e-3
STEPS = 1500
M_DIAG = np.array([5.0, 1.0])  # diag M(0) of the lecture's arm
W = 10.0  # closed-loop bandwidth, rad/s: a triple pole of the PID loop on each joint
KP, KI, KD = 3 * W**2 * M_DIAG, W**3 * M_DIAG, 3 * W * M_DIAG


@pytest.fixture(scope="module")
def arm():
    return planar_two_link()


@pytest.fixture(scope="module")
def quintic():
    return Quintic(jnp.zeros(2), jnp.array([1.0, -0.8]), duration=1.0)


def test_the_hand_written_arm_is_the_lecture_arm(arm, hand_arm):
    # Forward dynamics at a state with velocity and torque: M, C qd and G all enter.
    q, qd, tau = jnp.array([0.3, -0.7]), jnp.array([0.5, 1.1]), jnp.array([2.0, -1.0])
    ours, lecture = forward_dynamics(hand_arm(), q, qd, tau), forward_dynamics(arm, q, qd, tau)
    np.testing.assert_allclose(ours, lecture, rtol=1e-12, atol=1e-12)


@pytest.fixture(scope="module")
def max_errors(hand_arm, quintic):
    """Largest tracking error over 1.5 s (the move and 0.5 s at rest) for each controller, on
    the lecture's arm (hand-written Lagrangian: the same dynamics, compiled much faster)."""
    arm = hand_arm()
    wrong = hand_arm(0.8, 0.8)  # the controller's model is 20% light
    q0 = jnp.zeros(2)

    def err(controller):
        traj = rollout(arm, controller, quintic, q0, steps=STEPS, dt=DT)
        assert not bool(traj.diverged)
        return float(jnp.max(jnp.abs(traj.error)))

    return {
        "ff exact": err(computed_torque(arm)),
        "ff wrong": err(computed_torque(wrong)),
        "ff wrong + pid": err(computed_torque_pid(wrong, KP, KI, KD, dt=DT)),
        "pid": err(make_pid(KP, KI, KD, dt=DT)),
    }


def test_computed_torque_is_the_exact_inverse_of_the_model(hand_arm, quintic):
    # Along the whole reference, M^-1 (tau_ff - h) reproduces qdd_ref to round-off.
    arm = hand_arm()
    ct = ComputedTorque(arm)

    def residual(t):
        r = quintic(t)
        tau = ct.torque(t, r.q, r.qd, r)
        return forward_dynamics(arm, r.q, r.qd, tau) - r.qdd

    res = jax.jit(jax.vmap(residual))(jnp.linspace(0.0, 1.2, 61))
    assert float(jnp.max(jnp.abs(res))) < 1e-12


def test_exact_feedforward_tracks_up_to_the_zero_order_hold(max_errors):
    # The only error left is the torque held over each cycle, first order in dt: measured
    # 1.06e-3 rad at dt = 1 ms and 5.2e-4 at 0.5 ms (Euler; RK4 alike), no model error.
    assert max_errors["ff exact"] < 2e-3


def test_pid_feedback_recovers_most_of_a_20_percent_model_error(max_errors):
    # Open loop the wrong model lets the arm sag by radians; the PID brings it back to
    # centiradians, and the pairing beats the PID alone (the feedforward does most of the work).
    assert max_errors["ff wrong"] > 100 * max_errors["ff exact"]
    assert max_errors["ff wrong + pid"] < 0.02 * max_errors["ff wrong"]
    assert max_errors["ff wrong + pid"] < 0.3 * max_errors["pid"]


def test_pd_plus_gravity_has_no_steady_state_error(hand_arm):
    # A quick move (0.25 s) and 1.25 s at rest; the same compiled rollouts as above.
    arm = hand_arm()
    move = Quintic(jnp.zeros(2), jnp.array([0.6, 0.4]), duration=0.25)
    kp, kd = 3 * W**2 * M_DIAG, 3 * W * M_DIAG
    with_g = rollout(arm, pd_gravity(arm, kp, kd, dt=DT), move, jnp.zeros(2), steps=STEPS)
    without = rollout(arm, make_pid(kp, 0.0 * kp, kd, dt=DT), move, jnp.zeros(2), steps=STEPS)
    assert float(jnp.max(jnp.abs(with_g.error[-1]))) < 1e-5  # Takegaki-Arimoto
    # plain PD settles where Kp e = G(q): a steady error of about G / Kp
    e = without.error[-1]
    np.testing.assert_allclose(kp * e, gravity(arm, without.q[-1]), rtol=2e-3)


def test_gravity_compensation_uses_the_measured_position(hand_arm):
    arm = hand_arm()
    q = jnp.array([0.3, -0.5])
    tau = GravityCompensation(arm).torque(0.0, q, jnp.zeros(2), None)
    np.testing.assert_allclose(tau, gravity(arm, q), rtol=1e-15)


def test_errors(arm):
    with pytest.raises(ValueError, match="needs a model of the plant"):
        computed_torque("two_link")
    with pytest.raises(ValueError, match="needs a model of the plant"):
        pd_gravity(None, 1.0, 1.0, dt=DT)
    with pytest.raises(ValueError, match=r"ComputedTorque.limit must be one of"):
        ComputedTorque(arm, limit="soft").init(jnp.zeros(2))
