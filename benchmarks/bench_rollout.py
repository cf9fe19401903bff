"""Batched closed-loop rollouts: lagrax against MJX on the same model, integrator and dtype.

For the lecture's two-link arm and the shipped 6-joint arm (`load_model("two_link")`,
`load_model("arm6")`; MJX gets the same chains through `to_mjcf`), each engine runs B rollouts
of T control cycles (default B in 1, 1024, 16384 and T = 1000, dt = 1 ms) of the same closed
loop: the lecture's PID (`lagrax.control.make_pid`, gains from diag M(q0)) tracking a step of
0.2 rad on every joint from seeded random initial states, and one integrator step per cycle.

- lagrax: `lagrax.control.batch_rollout` (a vmapped `lax.scan`; sharded over the devices when
  there are several).
- lagrax-L (two-link only): the same loop on a hand-written `LagrangianSystem` of the same arm
  (L written out in scalars): what the autodiff Lagrangian costs without the chain's algebra.
- lagrax-q: `batch_rollout` under `jax.jit` (model, gains and initial states as arguments)
  returning q and the divergence flag only, as MJX's batch does.
- lagrax-c: `batch_rollout(..., constant_system=True)`, the model compiled into the program
  as constants (XLA folds the zeros and ones of its frames and inertias; the whole
  `Trajectory` returned).
- lagrax-qc: both: `constant_system=True` under `jax.jit` (gains and initial states as
  arguments, the model closed over) returning q and the divergence flag only.
- MJX: `jax.vmap` of `lagrax.dynamics.mjx.mjx_rollout` (a `lax.scan` of `mjx.step` with the
  same PID object as controller, torques through `qfrc_applied`).

lagrax returns its whole `Trajectory` (t, q, qd, tau, the reference samples, masked after a
divergence); MJX's jitted batch returns q and the divergence flag only, so XLA drops the rest
of its trajectory. That favours MJX (on the CPU the whole `Trajectory` costs two-link 1.3x
against q alone: RESULTS-rollout.md, "Session 10"); lagrax-q returns what MJX returns.
`--unroll` sets `lax.scan`'s unroll factor (control cycles per compiled loop iteration) for
every engine alike: on a GPU each loop iteration costs launches and a host round trip for the
loop condition. Reported: compile time (first call minus a timed call), run time (best of the
timed calls), steps per second = B T / run time, and the ratio lagrax / MJX. Before timing,
the engines' final states at B = 1 are compared (they must agree to 1e-4 in float32, 1e-8 in
float64).

Compiler options: every program compiles with lagrax's `COMPILER_OPTIONS` (XLA's CPU fast
math with NaN, infinity, division and functions honoured, and copy insertion with region
analysis: `lagrax.dynamics._compile`). lagrax's own entry points use them; the programs this
script jits itself (lagrax-q, lagrax-qc, MJX, the gradients) pass them, as the docs tell users
who jit lagrax code to. MJX gets the same options: on the CPU fast math made its rollouts
1.04-1.10x faster, lagrax's in scalars 1.1-2.7x and its stacked arm6 programs 0.95-1.05x
(`bench_fast_math.py` measures both with and without them); copy insertion moved MJX by
0.99-1.02x (session 20).

XLA_FLAGS: on CPU, MJX on chains of 5+ bodies is 10-100x slower with XLA's fusion emitters
(jax >= 0.7; jax issue 33761, mujoco issue 2957). Every engine runs twice, in separate worker
processes (XLA reads the flag at startup): with the default emitters ("fusion on") and with
`--xla_cpu_use_fusion_emitters=false` ("fusion off"). On GPU the flag does nothing and only one
variant runs. A measurement whose projected time (from the previous batch size) exceeds
`--max-seconds` is skipped and reported as such. `--mjx-fusion off` leaves MJX out of the
fusion-on workers (arm6: 1.46k steps/s at B = 256, a quarter of an hour per timed size), so
that lagrax's fusion-on rows are measured against MJX's best setting in the same run.

Gradients (lagrax, `--grad-batch` rollouts, default 1024): the cost is the mean squared tracking
error of the batch, differentiated with respect to the PID gains (kp, ki, kd: 3n numbers) in
reverse mode (`jax.grad`; also with `checkpoint=1`, every cycle rematerialised) and forward mode
(`jax.jacfwd`; and one `jax.jvp`, the price of one direction of it), each timed against the
forward rollout of the same batch in `--grad-rounds` interleaved rounds of the two alone: the
ratio of the best times, and the median (and quartiles) of the ratios within a round. Memory:
the temporary buffer size XLA reports for the gradient of one 10,000-step rollout with and
without `checkpoint` (`compiled.memory_analysis()`).

Usage (from the repository root):

    python benchmarks/bench_rollout.py                      # the full table (long on CPU)
    python benchmarks/bench_rollout.py --quick              # B in 1, 256; T = 200; no MJX grads
    python benchmarks/bench_rollout.py --batches 1,1024 --models two_link --json out.json
    options: --steps --dtype float32|float64 --integrator euler|rk4 --engines lagrax,mjx
             --fusion on,off --unroll 1,8 --max-seconds --grad-batch --grad-rounds --no-grad
             --no-memory --markdown PATH --payload LO:HI (a randomised plant per lagrax rollout)
    forms of L's derivatives other than lagrax's choice (to re-measure that choice on
    another backend): --scalar-sweep on|off  --velocity-components N (6 or less: arm6's
    velocities stay an array)  --products einsum|elementwise (the chain's small products,
    kinematics and stacked sweep: einsum is the CPU's choice, multiply-adds the others')
    --fold off (a plant compiled in keeps its scalar sweep's constants traced, for XLA to fold)
"""

import argparse
import functools
import itertools
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from lagrax._xla_flags import FUSION_OFF, fusion_flag_supported

HERE = Path(__file__).resolve().parent
MODELS = ("two_link", "arm6")
ENGINES = ("lagrax", "lagrax-L", "lagrax-q", "lagrax-c", "lagrax-qc", "mjx")
GRAD_PLANTS = ("argument", "constant")
DT = 1e-3


# --------------------------------------------------------------------------------------------
# Worker (one engine, one model, one XLA_FLAGS setting; prints one JSON line per result)
# --------------------------------------------------------------------------------------------


def _emit(record: dict) -> None:
    print("RESULT " + json.dumps(record), flush=True)


def _setup(spec: dict):
    """Import JAX for a worker: its float width, and where the command overrides lagrax's
    choice, the largest chain whose velocities are differentiated as scalars
    (`--velocity-components`) and the form of the chain's small products (`--products`; the
    chain's sweep form, `--scalar-sweep`, is set on the chain by `_problem`)."""
    import jax

    jax.config.update("jax_enable_x64", spec["dtype"] == "float64")
    from lagrax.dynamics import chain, lagrangian

    if spec.get("velocity_components") is not None:
        lagrangian._VELOCITY_COMPONENTS_MAX_DOF = spec["velocity_components"]
    if spec.get("products") is not None:
        chain._ELEMENTWISE_PRODUCTS = spec["products"] == "elementwise"
    set_fold(spec.get("fold", "on"))
    return jax


def set_fold(fold: str) -> None:
    """Set lagrax's folding hooks for `--fold` on, zeros or off (read at trace time)."""
    from lagrax.dynamics import chain

    chain._FOLD, chain._FOLD_UNITS = fold != "off", fold == "on"


def _hand_two_link(jnp):
    from lagrax.dynamics import LagrangianSystem

    def L(q, qd):  # the lecture's arm: m1 = m2 = 1 kg at the ends of 1 m links, g along -y
        c1, s1 = jnp.cos(q[0]), jnp.sin(q[0])
        c12, s12 = jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])
        w1, w12 = qd[0], qd[0] + qd[1]
        v2x, v2y = -s1 * w1 - s12 * w12, c1 * w1 + c12 * w12
        return 0.5 * w1**2 + 0.5 * (v2x**2 + v2y**2) - 9.81 * (2 * s1 + s12)

    return LagrangianSystem(L, 2)


def _problem(model: str, dtype: str, B: int, form: str = "auto", seed: int = 0):
    """The shared closed loop: chain (with sweep form `form`), PID, reference and B initial
    states."""
    import jax.numpy as jnp
    import numpy as np

    from lagrax import control
    from lagrax.dynamics import mass_matrix, with_sweep_form
    from lagrax.dynamics.mjx import load_model

    dt = jnp.float64 if dtype == "float64" else jnp.float32
    chain = with_sweep_form(load_model(model, dtype=dt), form)
    n = chain.n_dof
    q_home = np.full(n, 0.1)
    m = np.diag(np.asarray(mass_matrix(chain, jnp.asarray(q_home, dt)), np.float64))
    w = 8.0
    pid = control.make_pid(3 * w * w * m, w**3 * m, 3 * w * m, dt=DT, dtype=dt)
    ref = control.Step(jnp.asarray(q_home + 0.2, dt))
    rng = np.random.default_rng(seed)
    q0s = jnp.asarray(q_home + rng.uniform(-0.05, 0.05, size=(B, n)), dt)
    return chain, pid, ref, q0s


def _time(fn, repeats: int):
    """(first-call seconds, best of `repeats` later calls)."""
    import jax

    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return first, best


def _round_times(fns: dict, rounds: int) -> dict:
    """{key: [seconds in each round]} of no-argument functions timed in interleaved rounds
    (A B C A B C ...), so that a load change on a shared machine hits all of them alike."""
    import jax

    times = {key: [] for key in fns}
    for _ in range(rounds):
        for key, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn())
            times[key].append(time.perf_counter() - start)
    return times


def _best_times(fns: dict, rounds: int) -> dict:
    """{key: best seconds} over `_round_times`' interleaved rounds."""
    return {key: min(t) for key, t in _round_times(fns, rounds).items()}


def _paired_ratios(times: dict, key, base) -> tuple[float, float, float]:
    """(median, lower quartile, upper quartile) over the rounds of `_round_times` of key's
    time over base's in the same round. On a host whose speed drifts by the second (the
    2-core sandbox: 1.5x between calls at times) a best-of ratio favours the shorter program,
    which meets a quiet moment more often; the paired median does not."""
    import numpy as np

    ratios = np.asarray(times[key]) / np.asarray(times[base])
    return tuple(float(np.quantile(ratios, q)) for q in (0.5, 0.25, 0.75))


def _relative_difference(a, b) -> float:
    """max |a - b| relative to a's largest entry; for flags and integers 0 if equal, else inf."""
    import numpy as np

    a, b = np.asarray(a), np.asarray(b)
    if not np.issubdtype(a.dtype, np.floating):
        return 0.0 if np.array_equal(a, b) else float("inf")
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(a))), 1e-30))


def _program(
    engine: str,
    model: str,
    dtype: str,
    B: int,
    steps: int,
    integrator: str,
    unroll: int,
    payload: list[float] | None = None,
    form: str = "auto",
):
    """`(fun, args, jitted)`: engine's batch as a function of its arguments, returning (q of
    every rollout, diverged), and whether the engine runs it under `jax.jit` (lagrax-q,
    lagrax-qc, MJX); the others call lagrax's `batch_rollout` as it is (which compiles with
    `COMPILER_OPTIONS` itself). With `payload` (lo, hi), each of lagrax's rollouts (not
    lagrax-L's) gets its own plant: a seeded uniform payload in [lo, hi] kg at the last link
    (`with_payload`)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from lagrax import control
    from lagrax.dynamics import with_payload

    chain, pid, ref, q0s = _problem(model, dtype, B, form)
    batched = ("q0",)
    if engine == "lagrax-L":
        chain = _hand_two_link(jnp)
    elif payload is not None and engine.startswith("lagrax"):
        masses = np.random.default_rng(1).uniform(*payload, size=B)
        chain = jax.vmap(with_payload, (None, 0))(chain, jnp.asarray(masses, q0s.dtype))
        batched = ("system", "q0")
    if engine != "mjx":

        def batch(chain, pid, q0s):
            traj = control.batch_rollout(
                chain,
                pid,
                ref,
                q0s,
                steps=steps,
                integrator=integrator,
                unroll=unroll,
                batched=batched,
                constant_system=engine in ("lagrax-c", "lagrax-qc"),
            )
            return traj.q, traj.diverged

        if engine == "lagrax-qc":  # the model closed over: concrete, so compiled in
            return (lambda pid, q0s: batch(chain, pid, q0s)), (pid, q0s), True
        # lagrax-q jitted: XLA drops what is not returned, as for MJX
        return batch, (chain, pid, q0s), engine == "lagrax-q"
    from lagrax.dynamics.mjx import mjx_model, mjx_rollout

    _, m = mjx_model(chain)

    def controller(t, q, qd, state):
        return pid(t, q, qd, ref(t), state)

    def batched_mjx(q0s):
        def one(q0):
            r = mjx_rollout(
                m,
                q0,
                jnp.zeros_like(q0),
                dt=DT,
                steps=steps,
                integrator=integrator,
                unroll=unroll,
                controller=controller,
                controller_state=pid.init(q0),
            )
            return r.q, ~r.finite

        return jax.vmap(one)(q0s)

    return batched_mjx, (q0s,), True


def _rollout_fn(*args, **kwargs):
    """A no-argument function running `_program`'s batch; the jitted engines (MJX among them)
    compile with lagrax's `COMPILER_OPTIONS`, so every engine runs under the same options."""
    import jax

    from lagrax.dynamics import COMPILER_OPTIONS

    fun, fun_args, jitted = _program(*args, **kwargs)
    if jitted:
        fun = jax.jit(fun, compiler_options=COMPILER_OPTIONS)
    return functools.partial(fun, *fun_args)


def _worker_rollouts(spec: dict) -> None:
    """All engines for one model and one XLA_FLAGS setting, size by size. The engines' timed
    calls are interleaved (A B C A B C ...), so a load change on a shared machine hits all of
    them alike and the ratios stay meaningful."""
    jax = _setup(spec)
    import numpy as np

    device = str(jax.devices()[0])
    previous = {}  # engine -> (B, run seconds) of its last measured batched size
    for B in spec["batches"]:
        fns, firsts, repeats = {}, {}, spec["repeats"]
        for engine in spec["engines"]:
            keys = ("model", "fusion", "dtype", "integrator", "steps", "unroll")
            base = {k: spec[k] for k in keys}
            base.update(engine=engine, B=B, device=device, devices=len(jax.devices()))
            # Project from a batched size only: at B = 1 a step is latency-bound, and scaling
            # that linearly would overestimate a batch by orders of magnitude.
            if engine in previous and previous[engine][0] >= 256:
                one_run = previous[engine][1] * B / previous[engine][0]
                if one_run >= 30:
                    repeats = 1  # long runs: one timed call each
                if one_run * (1 + repeats) > spec["max_seconds"]:
                    projected = one_run * (1 + repeats)
                    _emit(dict(base, skipped=f"projected {projected:.0f} s > --max-seconds"))
                    continue
            fn = _rollout_fn(
                engine,
                spec["model"],
                spec["dtype"],
                B,
                spec["steps"],
                spec["integrator"],
                spec["unroll"],
                spec.get("payload"),
                spec["form"],
            )
            start = time.perf_counter()
            out = jax.block_until_ready(fn())
            firsts[engine] = (time.perf_counter() - start, out, base)
            fns[engine] = fn
        best = _best_times(fns, repeats)
        for engine, (first, (q, diverged), base) in firsts.items():
            run = best[engine]
            _emit(
                dict(
                    base,
                    compile_s=max(first - run, 0.0),
                    run_s=run,
                    steps_per_s=B * spec["steps"] / run,
                    diverged=int(np.sum(np.asarray(diverged))),
                    q_final=np.asarray(q[0, -1], np.float64).tolist(),
                )
            )
            previous[engine] = (B, run)


def _gain_cost(
    model: str,
    dtype: str,
    B: int,
    steps: int,
    integrator: str,
    unroll: int,
    form: str = "auto",
    constant: bool = False,
):
    """`(cost, gains, n_dof)`: the batch's mean squared tracking error as a function of the
    PID's gains (`cost(gains, checkpoint=None)`), and the gains it starts from; with
    `constant`, the plant compiled in (`constant_system=True`, as the tuner does)."""
    import jax.numpy as jnp

    from lagrax import control

    chain, pid, ref, q0s = _problem(model, dtype, B, form)

    def cost(gains, checkpoint=None):
        traj = control.batch_rollout(
            chain,
            pid.replace(**gains),
            ref,
            q0s,
            steps=steps,
            integrator=integrator,
            unroll=unroll,
            checkpoint=checkpoint,
            constant_system=constant,
        )
        return jnp.mean(traj.error**2)

    return cost, pid.gains, chain.n_dof


def _gain_programs(cost) -> dict:
    """{name: function of the gains}: the rollout cost, its gradient three ways, and what
    one direction of forward mode costs."""
    import jax

    return {
        "rollout cost": cost,
        "grad reverse": jax.grad(cost),
        # every cycle rematerialised: only the carry is stored, the backward loop recomputes
        "grad reverse, checkpoint=1": jax.grad(functools.partial(cost, checkpoint=1)),
        "grad forward": jax.jacfwd(cost),
        # along the gains themselves (all scaled at once): a direction XLA cannot fold, as it
        # folds some of jacfwd's constant basis
        "jvp, one direction": lambda gains: jax.jvp(cost, (gains,), (gains,))[1],
    }


def _worker_grads(spec: dict) -> None:
    jax = _setup(spec)
    cost, gains, n_dof = _gain_cost(
        spec["model"],
        spec["dtype"],
        spec["B"],
        spec["steps"],
        spec["integrator"],
        spec["unroll"],
        spec["form"],
        spec["plant"] == "constant",
    )
    from lagrax.dynamics import COMPILER_OPTIONS

    fns = {
        k: jax.jit(f, compiler_options=COMPILER_OPTIONS) for k, f in _gain_programs(cost).items()
    }
    base = {k: spec[k] for k in ("model", "fusion", "dtype", "integrator", "steps", "B", "unroll")}
    base.update(engine="lagrax", device=str(jax.devices()[0]), params=3 * n_dof)
    base.update(plant=spec["plant"])
    firsts = {}
    for name, fn in fns.items():
        start = time.perf_counter()
        jax.block_until_ready(fn(gains))
        firsts[name] = time.perf_counter() - start
    # Each program is timed in rounds with the rollout cost alone: timed beside the others it
    # pays for their memory (the two-link arm's checkpoint=1 gradient, B = 1024, ran 1.16-1.20x
    # slower in rounds that also held plain reverse mode's gradient).
    calls = {k: functools.partial(f, gains) for k, f in fns.items()}
    rollout = "rollout cost"
    pairs = {
        name: _round_times({rollout: calls[rollout], name: calls[name]}, spec["repeats"])
        for name in fns
        if name != rollout
    }
    pairs[rollout] = {rollout: [t for times in pairs.values() for t in times[rollout]]}
    for name in fns:
        times = pairs[name]
        best = min(times[name])
        median, lower, upper = _paired_ratios(times, name, rollout)
        _emit(
            dict(
                base,
                mode=name,
                compile_s=max(firsts[name] - best, 0.0),
                run_s=best,
                ratio=best / min(times[rollout]),
                ratio_median=median,
                ratio_quartiles=[lower, upper],
                rounds=len(times[name]),
            )
        )


def _worker_memory(spec: dict) -> None:
    jax = _setup(spec)
    import jax.numpy as jnp

    from lagrax import control
    from lagrax.dynamics import COMPILER_OPTIONS

    chain, pid, ref, q0s = _problem(spec["model"], spec["dtype"], 1, spec["form"])
    steps = spec["steps"]
    for checkpoint in (None, 100):

        def cost(gains, checkpoint=checkpoint):
            traj = control.rollout(
                chain, pid.replace(**gains), ref, q0s[0], steps=steps, checkpoint=checkpoint
            )
            return jnp.mean(traj.error**2)

        start = time.perf_counter()
        compiled = jax.jit(jax.grad(cost), compiler_options=COMPILER_OPTIONS)
        compiled = compiled.lower(pid.gains).compile()
        compile_s = time.perf_counter() - start
        mem = compiled.memory_analysis()
        _emit(
            dict(
                model=spec["model"],
                dtype=spec["dtype"],
                steps=steps,
                checkpoint=checkpoint,
                temp_bytes=int(getattr(mem, "temp_size_in_bytes", -1)),
                output_bytes=int(getattr(mem, "output_size_in_bytes", -1)),
                compile_s=compile_s,
                kind="memory",
            )
        )


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------


def _spawn(kind: str, spec: dict, fusion: str, timeout: float) -> list[dict]:
    """Run one worker process; its records (each tagged with `kind`), plus an error record if
    it failed or timed out (the records it printed before are kept)."""
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "").replace(FUSION_OFF, "").strip()
    if fusion == "off":
        flags = (flags + " " + FUSION_OFF).strip()
    env["XLA_FLAGS"] = flags
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, json.dumps(spec)]
    error = None
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
        out = proc.stdout
        if proc.returncode != 0:
            tail = proc.stderr.strip().splitlines()[-3:] or [f"exit status {proc.returncode}"]
            error = " | ".join(tail)
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        error = f"worker timed out after {timeout:.0f} s"
    records = [json.loads(line[7:]) for line in out.splitlines() if line.startswith("RESULT ")]
    if error is not None:
        records.append(dict(spec, fusion=fusion, error=error))
    return [dict(r, kind=kind) for r in records]


def _machine() -> dict:
    import jax

    info = {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "device_kind": jax.devices()[0].device_kind,
        # what the user set (the workers add or drop the fusion flag themselves)
        "xla_flags": os.environ.get("XLA_FLAGS", "").replace(FUSION_OFF, "").strip(),
    }
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    try:
        cpu = Path("/proc/cpuinfo").read_text()
        info["cpu_model"] = next(
            ln.split(":", 1)[1].strip() for ln in cpu.splitlines() if ln.startswith("model name")
        )
    except (OSError, StopIteration):
        pass
    try:
        info["commit"] = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        pass
    return info


def _fmt_rate(x) -> str:
    if x is None:
        return "-"
    for unit, scale in (("M", 1e6), ("k", 1e3)):
        if x >= scale:
            return f"{x / scale:.3g}{unit}"
    return f"{x:.3g}"


def _row_order(r: dict):
    return r.get("engine", ""), r.get("fusion", ""), r.get("unroll", 1)


def _tables(records: list[dict], machine: dict, args) -> str:
    lines = []
    lines.append(
        f"Machine: {machine.get('cpu_model', machine['processor'])}, {machine['cpus']} CPUs, "
        f"backend {machine['backend']} ({', '.join(machine['devices'])}, "
        f"{machine.get('device_kind', '?')}); jax {machine['jax']}, "
        f"mujoco {machine.get('mujoco', '?')}, lagrax commit {machine.get('commit', '?')}."
    )
    if machine.get("xla_flags"):
        lines.append(f"XLA_FLAGS (every engine): {machine['xla_flags']}")
    lines.append(
        f"{args.steps} cycles of {DT * 1e3:g} ms, {args.integrator}, {args.dtype}; steps/s = B T / "
        "best run time; compile = first call - best run."
    )
    if machine.get("forms"):  # saved with the records, so --render shows the run's own
        lines.append("lagrax forms overridden: " + ", ".join(machine["forms"]) + ".")
    if machine.get("payload"):
        lo, hi = machine["payload"]
        lines.append(
            f"lagrax's plants randomised: a payload uniform in [{lo:g}, {hi:g}] kg at the last "
            "link, one plant per rollout (batched); MJX and lagrax-L run the nominal plant."
        )
    lines.append("")
    lines.append(
        "| model | B | engine | fusion | unroll | steps/s | run s | compile s "
        "| vs MJX (same fusion, unroll) | vs best MJX |"
    )
    lines.append("|---|---:|---|---|---:|---:|---:|---:|---:|---:|")
    roll = [r for r in records if r.get("kind") == "rollouts"]
    for model in args.models:
        for B in args.batches:
            rows = [r for r in roll if r.get("model") == model and r.get("B") == B]
            mjx_best = max(
                (r.get("steps_per_s", 0) for r in rows if r.get("engine") == "mjx"), default=0
            )
            for r in sorted(rows, key=_row_order):
                u = r.get("unroll", 1)
                if "error" in r:
                    what = f"error: {r['error'][:80]}"
                    eng = r.get("engine", ",".join(r.get("engines", [])))
                    lines.append(f"| {model} | {B} | {eng} | {r['fusion']} | {u} | {what} |||||")
                    continue
                if "skipped" in r:
                    what = f"skipped ({r['skipped']})"
                    row = f"| {model} | {B} | {r['engine']} | {r['fusion']} | {u} | {what} |||||"
                    lines.append(row)
                    continue
                same = next(
                    (
                        m
                        for m in rows
                        if m.get("engine") == "mjx"
                        and m.get("fusion") == r["fusion"]
                        and m.get("unroll", 1) == u
                        and "steps_per_s" in m
                    ),
                    None,
                )
                ratio = (
                    "-"
                    if same is None or r["engine"] == "mjx"
                    else f"{r['steps_per_s'] / same['steps_per_s']:.2f}x"
                )
                best = (
                    "-"
                    if not mjx_best or r["engine"] == "mjx"
                    else f"{r['steps_per_s'] / mjx_best:.2f}x"
                )
                div = f" ({r['diverged']} diverged)" if r.get("diverged") else ""
                rate = _fmt_rate(r["steps_per_s"]) + div
                lines.append(
                    f"| {model} | {B} | {r['engine']} | {r['fusion']} | {u} | {rate} "
                    f"| {r['run_s']:.3g} | {r['compile_s']:.3g} | {ratio} | {best} |"
                )
    grads = [r for r in records if r.get("kind") == "grads"]
    if grads:
        lines.append("")
        lines.append(
            "Gradient of the batch's mean squared tracking error with respect to the PID gains:"
        )
        lines.append("")
        lines.append(
            "| model | B | fusion | unroll | plant | what | params | run s | x rollout | "
            "x rollout, paired median (quartiles) | rounds | compile s |"
        )
        lines.append("|---|---:|---|---:|---|---|---:|---:|---:|---:|---:|---:|")
        for r in grads:
            if "error" in r:
                what = f"error: {r['error'][:80]}"
                lines.append(
                    f"| {r.get('model')} | {r.get('B')} | {r.get('fusion')} | "
                    f"{r.get('unroll', 1)} | {r.get('plant', 'argument')} | {what} |||||||"
                )
                continue
            paired = "-"
            if "ratio_median" in r:  # records of session 20 on
                lower, upper = r["ratio_quartiles"]
                paired = f"{r['ratio_median']:.2f} ({lower:.2f}-{upper:.2f})"
            lines.append(
                f"| {r['model']} | {r['B']} | {r['fusion']} | {r.get('unroll', 1)} "
                f"| {r.get('plant', 'argument')} | {r['mode']} | {r['params']} "
                f"| {r['run_s']:.3g} | {r['ratio']:.2f} "
                f"| {paired} | {r.get('rounds', 1)} | {r['compile_s']:.3g} |"
            )
    memory = [r for r in records if r.get("kind") == "memory"]
    if memory:
        lines.append("")
        lines.append("Memory of the reverse-mode gradient of one rollout (XLA temporary buffers):")
        lines.append("")
        lines.append("| model | steps | checkpoint | temp MiB | compile s |")
        lines.append("|---|---:|---|---:|---:|")
        for r in memory:
            if "error" in r:
                lines.append(f"| {r.get('model')} | | | error: {r['error'][:80]} | |")
                continue
            lines.append(
                f"| {r['model']} | {r['steps']} | {r['checkpoint'] or 'none'} | "
                f"{r['temp_bytes'] / 2**20:.1f} | {r['compile_s']:.3g} |"
            )
    checks = [] if machine.get("payload") else _parity(roll)
    if checks:
        lines.append("")
        lines.append("Parity at B = 1 (final state, max |q_lagrax - q_MJX|): " + "; ".join(checks))
    return "\n".join(lines)


def _parity(roll: list[dict]) -> list[str]:
    out = []
    for r in roll:
        if r.get("engine") != "lagrax" or r.get("B") != 1 or "q_final" not in r:
            continue
        m = next(
            (
                m
                for m in roll
                if m.get("engine") == "mjx"
                and m.get("model") == r["model"]
                and m.get("B") == 1
                and "q_final" in m
            ),
            None,
        )
        if m is not None:
            err = max(abs(a - b) for a, b in zip(r["q_final"], m["q_final"], strict=True))
            out.append(f"{r['model']} ({r['fusion']}): {err:.2e}")
    return sorted(set(out))


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--worker"]:
        kind, spec = argv[1], json.loads(argv[2])
        {"rollouts": _worker_rollouts, "grads": _worker_grads, "memory": _worker_memory}[kind](spec)
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick", action="store_true", help="B in 1, 256; T = 200; memory at 2,000 steps"
    )
    p.add_argument("--batches", help="comma list of batch sizes (default 1,1024,16384)")
    p.add_argument("--steps", type=int, help="control cycles T (default 1000)")
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--engines", default="lagrax,lagrax-L,mjx")
    p.add_argument("--fusion", default="on,off", help="XLA CPU fusion emitters: on,off (CPU only)")
    p.add_argument(
        "--mjx-fusion",
        default="on,off",
        help="the fusion settings (of --fusion) in which MJX runs too (default on,off)",
    )
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--integrator", choices=("euler", "rk4"), default="euler")
    p.add_argument(
        "--unroll", default="1", help="comma list of lax.scan unroll factors, for every engine"
    )
    p.add_argument("--repeats", type=int, default=2, help="timed calls after the first")
    p.add_argument("--max-seconds", type=float, default=300.0, help="skip a size projected longer")
    p.add_argument(
        "--grad-batch", type=int, help="rollouts in the gradient benchmark (default 1024)"
    )
    p.add_argument(
        "--grad-rounds",
        type=int,
        default=5,
        help="interleaved timed rounds of the gradient programs (best and paired median)",
    )
    p.add_argument("--no-grad", action="store_true")
    p.add_argument(
        "--grad-plant",
        default="argument",
        help="comma list: the gradients' plant an argument of the program, or constant "
        "(compiled in: constant_system=True, as the tuner does)",
    )
    p.add_argument(
        "--scalar-sweep",
        choices=("auto", "on", "off"),
        default="auto",
        help="the chain's sweep in scalar components (on: sweep_form 'scalar', off: "
        "'stacked'; auto: lagrax's choice)",
    )
    p.add_argument(
        "--velocity-components",
        type=int,
        help="largest chain whose velocities are differentiated as scalars (default: lagrax's, 8)",
    )
    p.add_argument(
        "--products",
        choices=("einsum", "elementwise"),
        help="the chain's small products (default: lagrax's, einsum on the CPU only)",
    )
    p.add_argument(
        "--fold",
        choices=("on", "zeros", "off"),
        default="on",
        help="off: a plant compiled in keeps its scalar sweep's constants traced "
        "(lagrax.dynamics.chain.fold not applied); zeros: only its zeros are folded, a "
        "factor of +-1 is multiplied (default on, lagrax's choice)",
    )
    p.add_argument(
        "--payload",
        help="LO:HI: lagrax's rollouts each get a plant with a seeded payload in [LO, HI] kg",
    )
    p.add_argument("--no-memory", action="store_true")
    p.add_argument(
        "--memory-steps", type=int, help="horizon of the memory measurement (default 10000)"
    )
    p.add_argument("--json", help="write all records to this JSON file")
    p.add_argument("--markdown", help="write the tables to this Markdown file")
    p.add_argument("--render", help="only print the tables of a JSON file written by --json")
    args = p.parse_args(argv)
    args.batches = [
        int(b) for b in (args.batches or ("1,256" if args.quick else "1,1024,16384")).split(",")
    ]
    args.steps = args.steps or (200 if args.quick else 1000)
    args.grad_batch = args.grad_batch or (64 if args.quick else 1024)
    args.memory_steps = args.memory_steps or (2000 if args.quick else 10000)
    args.models = [m for m in args.models.split(",") if m]
    args.form = {"auto": "auto", "on": "scalar", "off": "stacked"}[args.scalar_sweep]
    args.unroll = [int(u) for u in args.unroll.split(",") if u]
    args.grad_plant = [x for x in args.grad_plant.split(",") if x]
    if args.payload is not None:
        try:
            lo, hi = (float(x) for x in args.payload.split(":"))
        except ValueError:
            p.error(f"--payload takes LO:HI in kg (e.g. 0:2), got {args.payload!r}")
        if not 0 <= lo <= hi:
            p.error(f"--payload needs 0 <= LO <= HI, got {args.payload!r}")
        args.payload = [lo, hi]
    engines = [e for e in args.engines.split(",") if e]
    for name, given, known in (
        ("--models", args.models, MODELS),
        ("--engines", engines, ENGINES),
        ("--grad-plant", args.grad_plant, GRAD_PLANTS),
    ):
        unknown = [x for x in given if x not in known]
        if unknown:
            p.error(f"{name}: unknown {', '.join(map(repr, unknown))}; known: {', '.join(known)}")
    if args.render:
        saved = json.loads(Path(args.render).read_text())
        print(_tables(saved["records"], saved["machine"], args))
        return 0
    machine = _machine()
    machine["forms"] = [
        f"{name} = {value}"
        for name, value in (
            ("sweep_form", None if args.form == "auto" else repr(args.form)),
            ("lagrangian._VELOCITY_COMPONENTS_MAX_DOF", args.velocity_components),
            (
                "chain._ELEMENTWISE_PRODUCTS",
                None if args.products is None else args.products == "elementwise",
            ),
            ("chain._FOLD", False if args.fold == "off" else None),
            ("chain._FOLD_UNITS", False if args.fold == "zeros" else None),
        )
        if value is not None
    ]
    machine["payload"] = args.payload
    fusions = [f for f in args.fusion.split(",") if f] if machine["backend"] == "cpu" else ["n/a"]
    if "off" in fusions and not fusion_flag_supported():  # jaxlib >= 0.11 has no such flag
        print("# jaxlib >= 0.11: no --xla_cpu_use_fusion_emitters, fusion on only", file=sys.stderr)
        fusions = [f for f in fusions if f != "off"]
    mjx_fusions = [f for f in args.mjx_fusion.split(",") if f]
    records = []

    def run(kind, spec, fusion, timeout):
        print(
            f"# {kind} {','.join(spec.get('engines', []))} {spec['model']} fusion={fusion} "
            f"unroll={spec.get('unroll', 1)}",
            file=sys.stderr,
            flush=True,
        )
        got = _spawn(kind, dict(spec, fusion=fusion), "off" if fusion == "off" else "on", timeout)
        for r in got:
            print("  " + json.dumps(r), file=sys.stderr, flush=True)
        records.extend(got)

    common = dict(
        dtype=args.dtype,
        integrator=args.integrator,
        steps=args.steps,
        repeats=args.repeats,
        form=args.form,
        velocity_components=args.velocity_components,
        products=args.products,
        fold=args.fold,
        payload=args.payload,
    )
    for model in args.models:
        model_engines = [e for e in engines if e != "lagrax-L" or model == "two_link"]
        for fusion in fusions:
            fusion_engines = [
                e for e in model_engines if e != "mjx" or fusion in mjx_fusions + ["n/a"]
            ]
            for unroll in args.unroll:
                spec = dict(
                    common,
                    engines=fusion_engines,
                    model=model,
                    batches=args.batches,
                    max_seconds=args.max_seconds,
                    unroll=unroll,
                )
                budget = args.max_seconds * len(fusion_engines) * (len(args.batches) + 1) + 900
                run("rollouts", spec, fusion, timeout=budget)
    if not args.no_grad:
        for model in args.models:
            for fusion in fusions:
                for unroll, plant in itertools.product(args.unroll, args.grad_plant):
                    spec = dict(common, model=model, B=args.grad_batch, unroll=unroll)
                    spec.update(repeats=args.grad_rounds, plant=plant)
                    run("grads", spec, fusion, timeout=6 * args.max_seconds + 1800)
    if not args.no_memory:
        for model in args.models:
            spec = dict(common, model=model, steps=args.memory_steps)
            run("memory", spec, fusions[-1], timeout=1800)
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine, "records": records}, indent=1))
    text = _tables(records, machine, args)
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
