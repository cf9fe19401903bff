"""Validation of gains in MuJoCo MJX: replay a tuning problem there and report the transfer ratio.

Gains tuned on lagrax's dynamics are only as good as the model's integration. `mjx_replay`
runs the same closed loop, scenario by scenario, in MJX on the same model (`to_mjcf` of each
scenario's plant): the same PID with its delay, noise sequence (the same keys), filter and
torque limit, and the same reference, with the controller's torque held over each control
cycle of length dt. The physics may run at the same step (`substeps=1`), at a finer step
dt / s (the controller still acts every dt), or with the other integrator. The cost is the
problem's own `Cost` on the MJX trajectory sampled at the control instants, reduced over the
scenarios as the problem reduces it, and

$$\\text{transfer ratio} = J_{MJX} / J_{lagrax}.$$

With the same step and integrator the ratio is 1 to round-off (both integrate the same
equations of motion the same way, `lagrax.control.integrators`); a finer step or RK4 measures
how much the tuned cost owes to the integrator.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lagrax.control import Trajectory
from lagrax.dynamics import Chain, mjx_model, mjx_rollout
from lagrax.dynamics._compile import jit
from lagrax.optimize.cost import trajectory_cost
from lagrax.optimize.tune import (
    _FAST_COMPILE,
    Problem,
    _gain_shapes,
    _index,
    _with_gains,
    robust_reduce,
    scenario,
)

__all__ = ["REPLAYS", "Replay", "mjx_models", "mjx_replay", "replay_settings", "validate_mjx"]

REPLAYS = ("same", "fine", "other")
"""The default replays, relative to the problem's own integration (`replay_settings`): the same
step and integrator, a 5x finer step, and the other integrator at the same step."""

_FINE = 5


def replay_settings(problem: Problem) -> dict[str, tuple[str, int]]:
    """The (integrator, substeps) of each named replay for this problem: "same" = the
    problem's, "fine" = 5x its substeps, "other" = the other integrator at its substeps.

    Example:
        >>> from lagrax.control import make_pid
        >>> from lagrax.dynamics import planar_two_link
        >>> from lagrax.optimize import make_problem
        >>> p = make_problem(planar_two_link(), make_pid(1.0, 1.0, 1.0, dt=1e-3), jnp.zeros(2),
        ...                  jnp.zeros(2), steps=10, substeps=4)
        >>> replay_settings(p)
        {'same': ('euler', 4), 'fine': ('euler', 20), 'other': ('rk4', 4)}
    """
    other = "rk4" if problem.integrator == "euler" else "euler"
    return {
        "same": (problem.integrator, problem.substeps),
        "fine": (problem.integrator, _FINE * problem.substeps),
        "other": (other, problem.substeps),
    }


def mjx_models(problem: Problem):
    """MJX models of the problem's B scenario plants, stacked: one `mjx.Model` whose array
    leaves have a leading axis B (vmap over it).

    Each scenario's plant (payload, mass scale) is written with `to_mjcf` and compiled by
    MuJoCo; the leaves are stacked on the nominal model's tree structure. Only array leaves
    differ between the scenarios (masses, inertias, and quantities MuJoCo derives from them);
    the static metadata is the nominal model's.

    Raises:
        ValueError: if the plant is not a `lagrax.dynamics.Chain`.
    """
    if not isinstance(problem.system, Chain):
        raise ValueError(
            "an MJX replay needs a lagrax.dynamics.Chain plant (written with to_mjcf), got "
            f"{type(problem.system).__name__}"
        )
    treedef = None
    stacked = []
    for b in range(problem.batch):
        system = scenario(problem, _index(problem.scenarios, b))[0]
        _, m = mjx_model(system)
        lb, tb = jax.tree_util.tree_flatten(m)
        if treedef is None:
            treedef = tb
        stacked.append(lb)
    # Stacked on the host and copied over with device_put: jnp.stack / jnp.asarray would each
    # compile a small XLA program per leaf shape and dtype (dozens of them, ~1.5 s on 2 cores).
    leaves = [
        jax.device_put(np.stack([np.asarray(x[i]) for x in stacked]))
        for i in range(len(stacked[0]))
    ]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _mjx_pid(t, q, qd, state):
    """The PID as an `mjx_rollout` controller, acting every `substeps` physics steps at the
    control instants $t_k = k\\, dt$ (lagrax's clock), its torque held in between."""
    del t
    pid, ref, ps, k, tau_hold, substeps, dt = state
    control = (k % substeps) == 0
    t_c = (k // substeps).astype(q.dtype) * dt
    tau_new, ps_new = pid(t_c, q.astype(pid.kp.dtype), qd.astype(pid.kp.dtype), ref(t_c), ps)
    tau = jnp.where(control, tau_new.astype(tau_hold.dtype), tau_hold)
    ps = jax.tree_util.tree_map(lambda a, b: jnp.where(control, a, b), ps_new, ps)
    return tau, (pid, ref, ps, k + 1, tau, substeps, dt)


def _replay_impl(problem, gains_batch, models, *, integrator, substeps):
    T, s, dt = problem.steps, substeps, problem.dt

    def one(gains, model, sc_one):
        _, pid, ref, q0, key = scenario(_with_gains(problem, gains), sc_one)
        ps = pid.init(q0, problem.qd0, key=key)
        dtype = jnp.result_type(q0, model.body_mass)
        state = (
            pid,
            ref,
            ps,
            jnp.zeros((), jnp.int32),
            jnp.zeros(q0.shape, dtype),
            jnp.asarray(s, jnp.int32),
            jnp.asarray(dt, dtype),
        )
        r = mjx_rollout(
            model,
            q0,
            problem.qd0,
            dt=dt / s,
            steps=T * s,
            integrator=integrator,
            controller=_mjx_pid,
            controller_state=state,
        )
        q, qd, tau = r.q[::s], r.qd[::s], r.tau[::s]
        t = jnp.arange(T + 1, dtype=q0.dtype) * dt
        rv = jax.vmap(ref)(t)
        bad = (
            ~jnp.all(jnp.isfinite(q), axis=1)
            | ~jnp.all(jnp.isfinite(qd), axis=1)
            | (jnp.max(jnp.abs(q), axis=1) > problem.bound)
            | (jnp.max(jnp.abs(qd), axis=1) > problem.bound)
        )
        diverged = jnp.any(bad)
        traj = Trajectory(
            t=t,
            q=jnp.nan_to_num(q).astype(q0.dtype),
            qd=jnp.nan_to_num(qd).astype(q0.dtype),
            tau=jnp.nan_to_num(tau).astype(q0.dtype),
            q_ref=rv.q,
            qd_ref=rv.qd,
            diverged=diverged,
            diverged_step=jnp.where(diverged, jnp.argmax(bad), -1).astype(jnp.int32),
        )
        return trajectory_cost(traj, problem.cost, torque_limit=pid.torque_limit), traj

    # lax.map, not vmap: batching MJX's step inside a scan is what tracing spends its time on
    # (the scan's batching rule re-batches the body until the carry's batching settles, at
    # each vmap level: 17 s of 19 s for the three default replays on a 2-core CPU, 4 s with
    # lax.map); the C B rollouts then run one after the other, which costs little here.
    def per_gains(gains):
        costs, traj = jax.lax.map(lambda x: one(gains, *x), (models, problem.scenarios))
        return robust_reduce(costs, problem.robust), costs, traj

    return jax.lax.map(per_gains, gains_batch)


# A replay runs once per result, so compile time is what the user waits for (see tune.py).
_replay_jit = jit(
    _replay_impl, static_argnames=("integrator", "substeps"), compiler_options=_FAST_COMPILE
)


class Replay(NamedTuple):
    """C gain sets replayed in MJX.

    Attributes:
        integrator: "euler" or "rk4".
        substeps: physics steps per control cycle.
        timestep: the physics step dt / substeps, s.
        cost: (C,) robust costs.
        scenario_cost: (C, B).
        trajectory: a `Trajectory` (C, B, ...) sampled at the control instants.
        diverged: (C, B) rollouts that left finite values or the bound.
    """

    integrator: str
    substeps: int
    timestep: float
    cost: np.ndarray
    scenario_cost: np.ndarray
    trajectory: Trajectory
    diverged: np.ndarray


def mjx_replay(
    problem: Problem,
    gains_batch: dict,
    *,
    integrator: str = "euler",
    substeps: int = 1,
    models=None,
) -> Replay:
    """Replay C gain sets on every scenario in MJX (see the module docstring).

    Args:
        problem: the `Problem` (its plant must be a `Chain`).
        gains_batch: {"kp", "ki", "kd"} (a subset is fine), each (C, n).
        integrator: MJX's "euler" or "rk4".
        substeps: physics steps per control cycle (the controller acts every `problem.dt`).
        models: `mjx_models(problem)`, to reuse across replays (built if None).

    Returns:
        A `Replay`.

    Raises:
        ValueError: for an unknown integrator or substeps that are not a positive int.
    """
    if integrator not in ("euler", "rk4"):
        raise ValueError(f"integrator must be 'euler' or 'rk4', got {integrator!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"substeps must be a positive int, got {substeps!r}")
    models = mjx_models(problem) if models is None else models
    gains_batch = {k: jnp.asarray(v, problem.q0.dtype) for k, v in gains_batch.items()}
    cost, scen, traj = _replay_jit(
        problem, gains_batch, models, integrator=integrator, substeps=substeps
    )
    return Replay(
        integrator=integrator,
        substeps=substeps,
        timestep=problem.dt / substeps,
        cost=np.asarray(cost),
        scenario_cost=np.asarray(scen),
        trajectory=traj,
        diverged=np.asarray(traj.diverged),
    )


def _named_replays(problem: Problem, replays) -> list[tuple[str, str, int]]:
    settings = replay_settings(problem)
    named = []
    for r in replays:
        if isinstance(r, str):
            if r not in settings:
                raise ValueError(f"replay names are {tuple(settings)}, got {r!r}")
            named.append((r, *settings[r]))
        else:
            integrator, substeps = r
            named.append((f"{integrator} x{substeps}", integrator, substeps))
    return named


def compile_replays(problem: Problem, gain_sets: int, *, replays=REPLAYS, models=None):
    """Compile (without running) the MJX replays `validate_mjx` runs for `gain_sets` gain
    sets, so that a caller can prepare them ahead (e.g. in a thread while the tuner runs).

    Returns:
        The stacked `mjx_models(problem)` (built if None), to pass on to `validate_mjx`.
    """
    named = _named_replays(problem, replays)
    models = mjx_models(problem) if models is None else models
    gains = _gain_shapes(problem, gain_sets)
    for _, integrator, substeps in named:
        _replay_jit.lower(
            problem, gains, models, integrator=integrator, substeps=substeps
        ).compile()
    return models


def validate_mjx(
    problem: Problem, gains_batch: dict, lagrax_cost, *, replays=REPLAYS, models=None
) -> dict:
    """Replay gain sets in MJX under several settings and report costs and transfer ratios.

    Args:
        problem: the `Problem`.
        gains_batch: {"kp", "ki", "kd"}, each (C, n).
        lagrax_cost: (C,) the same gain sets' costs on lagrax (e.g. `evaluate(...).cost`).
        replays: names from `replay_settings` ("same", "fine", "other"; default all three)
            or explicit (integrator, substeps) pairs.
        models: `mjx_models(problem)` (or `compile_replays`'s), if already built.

    Returns:
        dict with "replays": a list of dicts (name, integrator, substeps, timestep, cost (C,),
        scenario_cost (C, B), ratio (C,), diverged (C, B); numpy), "transfer_ratio" (C,): the
        largest ratio over the replays, and "trajectories": the `Replay` objects.

    Raises:
        ValueError: for an unknown replay name.
    """
    lagrax_cost = np.asarray(lagrax_cost, np.float64)
    named = _named_replays(problem, replays)
    models = mjx_models(problem) if models is None else models
    out, objs = [], []
    for name, integrator, substeps in named:
        r = mjx_replay(
            problem, gains_batch, integrator=integrator, substeps=substeps, models=models
        )
        objs.append(r)
        out.append(
            {
                "name": name,
                "integrator": integrator,
                "substeps": substeps,
                "timestep": r.timestep,
                "cost": r.cost,
                "scenario_cost": r.scenario_cost,
                "ratio": r.cost / lagrax_cost,
                "diverged": r.diverged,
            }
        )
    ratios = np.stack([o["ratio"] for o in out])
    return {"replays": out, "transfer_ratio": ratios.max(axis=0), "trajectories": objs}
