"""lagrax.control: references, controllers, integrators and closed-loop rollouts.

- References (`Step`, `Cubic`, `Quintic`, `MinimumJerk`, `Sinusoid`, `Sampled`): `ref(t)` gives
  a `ReferenceValue(q, qd, qdd)`.
- Controllers: the lecture's discrete `PID` (`make_pid`), `ComputedTorque`,
  `GravityCompensation`, and the pairings `pd_gravity`, `computed_torque_pid`; each is a pytree
  of its tunable parameters with `state = ctrl.init(q0, qd0, key=...)` and
  `tau, state = ctrl(t, q, qd, ref, state)`.
- Integrators: `euler_step` (semi-implicit, MJX's Euler), `rk4_step`, `integrate`.
- Rollouts: `rollout` (one closed loop, a jitted `lax.scan`) and `batch_rollout` (vmap over any
  mix of systems, controllers, references, initial states and noise keys, sharded over devices),
  returning a `Trajectory`.
"""

from lagrax.control.feedforward import (
    ComputedTorque,
    GravityCompensation,
    computed_torque,
    computed_torque_pid,
    pd_gravity,
)
from lagrax.control.integrators import INTEGRATORS, euler_step, integrate, rk4_step
from lagrax.control.pid import (
    ANTI_WINDUP,
    LIMITS,
    PID,
    VELOCITY_SOURCES,
    PIDState,
    apply_limit,
    make_pid,
)
from lagrax.control.reference import (
    Cubic,
    MinimumJerk,
    Quintic,
    ReferenceValue,
    Sampled,
    Sinusoid,
    Step,
    as_reference,
    sampled,
)
from lagrax.control.rollout import (
    BATCHABLE,
    RolloutInterrupted,
    Trajectory,
    batch_rollout,
    broadcast_batch,
    rollout,
)

__all__ = [
    "ANTI_WINDUP",
    "BATCHABLE",
    "INTEGRATORS",
    "LIMITS",
    "PID",
    "VELOCITY_SOURCES",
    "ComputedTorque",
    "Cubic",
    "GravityCompensation",
    "MinimumJerk",
    "PIDState",
    "Quintic",
    "ReferenceValue",
    "RolloutInterrupted",
    "Sampled",
    "Sinusoid",
    "Step",
    "Trajectory",
    "apply_limit",
    "as_reference",
    "batch_rollout",
    "broadcast_batch",
    "computed_torque",
    "computed_torque_pid",
    "euler_step",
    "integrate",
    "make_pid",
    "pd_gravity",
    "rk4_step",
    "rollout",
    "sampled",
]
