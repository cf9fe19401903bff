"""Model-based torques: computed-torque feedforward, gravity compensation, and their pairing
with the PID.

Each holds a model of the plant (a `Chain` or `LagrangianSystem`, a pytree whose parameters are
leaves, so a batch can give the controller a wrong model on purpose) and provides
`torque(t, q, qd, ref) -> tau` (n,). Used alone, `ComputedTorque` is also a controller
(`init`/`__call__`, no running state); inside a `PID` (`feedforward=`) its torque is added before
the limit:

- feedforward (computed torque) $\\tau = M(q_{ref})\\,\\ddot q_{ref} + h(q_{ref}, \\dot q_{ref})$:
  the inverse dynamics along the reference, independent of the measured state; exact tracking on
  an exact model that starts on the reference, drift otherwise;
- PD plus gravity compensation $\\tau = K_p e + K_d \\dot e + G(q)$ (`pd_gravity`): with exact
  G, a setpoint is globally asymptotically stable for any positive definite $K_p, K_d$
  (Takegaki and Arimoto, 1981);
- computed torque with PID feedback $\\tau = M(q_{ref})\\ddot q_{ref} + h(q_{ref}, \\dot q_{ref})
  + K_p e + K_i e_{int} + K_d \\dot e$ (`computed_torque_pid`): the feedforward does the work and
  the PID corrects the model error.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp

from lagrax.control.pid import LIMITS, PID, apply_limit, make_pid
from lagrax.dynamics import Chain, LagrangianSystem, gravity, inverse_dynamics

__all__ = [
    "ComputedTorque",
    "GravityCompensation",
    "computed_torque",
    "pd_gravity",
    "computed_torque_pid",
]


def _check_model(model, who: str):
    if not isinstance(model, (Chain, LagrangianSystem)):
        raise ValueError(
            f"{who} needs a model of the plant (a lagrax.dynamics.Chain or LagrangianSystem), "
            f"got {type(model).__name__}"
        )


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["model", "torque_limit"], meta_fields=["limit"]
)
@dataclasses.dataclass(frozen=True)
class ComputedTorque:
    """Feedforward $\\tau = M(q_{ref}) \\ddot q_{ref} + h(q_{ref}, \\dot q_{ref})$ from the model's
    inverse dynamics (one JVP of the Lagrangian, `lagrax.dynamics.inverse_dynamics`).

    Attributes:
        model: the controller's model of the plant (its parameters are leaves).
        torque_limit: (), (n,) or None: limit applied when used alone as a controller.
        limit: "clip" or "tanh" (static).

    Example:
        >>> import jax.numpy as jnp
        >>> from lagrax.dynamics import planar_two_link
        >>> from lagrax.control import ReferenceValue
        >>> ct = ComputedTorque(planar_two_link())
        >>> z = jnp.zeros(2)
        >>> print(ct.torque(0.0, z, z, ReferenceValue(z, z, z)).round(2))  # G(0)
        [29.43  9.81]
    """

    model: Chain | LagrangianSystem
    torque_limit: jax.Array | None = None
    limit: str = "clip"

    def torque(self, t, q, qd, ref):
        """$M(q_{ref})\\ddot q_{ref} + h(q_{ref}, \\dot q_{ref})$, (n,); q, qd are unused."""
        del t, q, qd
        _check_model(self.model, "ComputedTorque")
        return inverse_dynamics(self.model, ref.q, ref.qd, ref.qdd)

    def init(self, q0, qd0=None, *, key=None):
        """No running state: returns an empty tuple."""
        del q0, qd0, key
        if self.limit not in LIMITS:
            raise ValueError(f"ComputedTorque.limit must be one of {LIMITS}, got {self.limit!r}")
        return ()

    def __call__(self, t, q, qd, ref, state):
        """`(tau, state)` with tau the (limited) feedforward torque."""
        return apply_limit(self.torque(t, q, qd, ref), self.torque_limit, self.limit), state


@functools.partial(jax.tree_util.register_dataclass, data_fields=["model"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class GravityCompensation:
    """Gravity compensation $\\tau = G(q)$ at the measured position.

    Attributes:
        model: the controller's model of the plant.
    """

    model: Chain | LagrangianSystem

    def torque(self, t, q, qd, ref):
        """$G(q)$, (n,), at the sensed q."""
        del t, qd, ref
        _check_model(self.model, "GravityCompensation")
        return gravity(self.model, q)


def computed_torque(model, *, torque_limit=None, limit: str = "clip", dtype=None) -> ComputedTorque:
    """Computed-torque feedforward alone (see `ComputedTorque`).

    Raises:
        ValueError: if the model is not a Chain or LagrangianSystem.
    """
    _check_model(model, "computed_torque")
    if torque_limit is not None:
        torque_limit = jnp.asarray(
            torque_limit, jax.dtypes.canonicalize_dtype(jnp.float64 if dtype is None else dtype)
        )
    return ComputedTorque(model, torque_limit=torque_limit, limit=limit)


def pd_gravity(model, kp, kd, *, dt: float, **options) -> PID:
    """PD plus gravity compensation, $\\tau = K_p e + K_d \\dot e + G(q)$: a `PID` with
    $K_i = 0$ and `feedforward=GravityCompensation(model)`.

    The velocity is the lecture's finite difference unless `velocity="measured"` is passed; all
    other `make_pid` options apply (torque limit, noise, delay, ...). `ki` may be passed as an
    option to get PID plus gravity.
    """
    _check_model(model, "pd_gravity")
    ki = options.pop("ki", jnp.zeros_like(jnp.asarray(kp)))
    return make_pid(kp, ki, kd, dt=dt, feedforward=GravityCompensation(model), **options)


def computed_torque_pid(model, kp, ki, kd, *, dt: float, **options) -> PID:
    """Computed torque with PID feedback, $\\tau = M(q_{ref})\\ddot q_{ref} + h(q_{ref},
    \\dot q_{ref}) + K_p e + K_i e_{int} + K_d \\dot e$: a `PID` with
    `feedforward=ComputedTorque(model)`; the torque limit applies to the sum."""
    _check_model(model, "computed_torque_pid")
    return make_pid(kp, ki, kd, dt=dt, feedforward=ComputedTorque(model), **options)
