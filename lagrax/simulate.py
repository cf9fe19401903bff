"""`lagrax simulate`: run a batch of controlled arms and write trajectories, metrics and a plot.

The defaults run the lecture's two-link arm under the lecture's discrete PID, 2,000 cycles of
1 ms, semi-implicit Euler, float64, so the bare command works:

    lagrax simulate
    lagrax simulate --batch 1000 --randomize payload=0:2,mass=0.2 --reference quintic:1,-0.8:1.0
    lagrax simulate --system arm6 --controller computed-torque-pid --integrator rk4

Outputs in `--out DIR`: `trajectories.npz` (t (T+1,); q, qd (B, T+1, n) including the initial
state; tau (B, T, n); q_ref (T+1, n), or (B, T+1, n) when each rollout has its own reference;
diverged (B,); and the randomised parameters), `summary.json` (the full configuration and the
tracking metrics per joint with their spread over the batch) and `tracking.png`. Bad options
print one line and exit with status 2. Ctrl-C during a long run (one with a progress bar)
keeps the cycles that finished: the outputs are written for them, and `summary.json` says
`"interrupted": true` and `steps_done`.

Precision: float64 turns on `jax_enable_x64` for the process (the command line's own); float32
builds every array as float32 explicitly.
"""

import argparse
import json
import sys
import time

import numpy as np

from lagrax import _options

# The shared option parsing, under the names lagrax.identify imports from here.
from lagrax._options import UsageError
from lagrax._options import per_joint as _per_joint
from lagrax._options import system as _system

_CONTROLLERS = ("pid", "pd-gravity", "computed-torque", "computed-torque-pid")
_OMEGA = 8.0  # default closed-loop bandwidth (rad/s) behind the default gains


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `lagrax simulate` (shared with `lagrax autotune` in `lagrax._options`)."""
    _options.add_plant(parser, _EPILOG)
    g = parser.add_argument_group("controller")
    g.add_argument("--controller", choices=_CONTROLLERS, default="pid", help="(default: pid)")
    for name, unit in _options.GAIN_UNITS.items():
        g.add_argument(
            f"--{name}",
            help=f"{name} per joint, comma list, {unit} (default: from diag M(q0), a triple pole "
            f"at {_OMEGA:g} rad/s)",
        )
    g.add_argument("--torque-limit", help="torque limit per joint, comma list, N m (default none)")
    _options.add_drive(
        g, anti_windup_help="anti-windup (needs --torque-limit; default none: the lecture's law)"
    )
    _options.add(g, "noise", help="position sensor noise, standard deviation, rad")
    _options.add(g, "delay", help="measurement delay, whole cycles")
    g = parser.add_argument_group("reference")
    _options.add_reference(g, default="step:0.5,-0.3 for the two-link arm, q0 + 0.2 rad otherwise")
    g = parser.add_argument_group("batch")
    _options.add(g, "batch", default=1, help="number of rollouts B (default 1)")
    _options.add(
        g,
        "randomize",
        help=f"{_options.RANDOMIZE}, gains=F (x U(1-F, 1+F)); comma-separate or repeat",
    )
    _options.add(g, "seed", help="seed of the randomisation and noise")
    g = parser.add_argument_group("simulation")
    _options.add_simulation(g, steps=2000)
    _options.add(g, "unroll")
    _options.add_output(
        parser.add_argument_group("output"), command="simulate", plots="tracking.png"
    )


_EPILOG = """\
examples:
  lagrax simulate --steps 500
  lagrax simulate --batch 1000 --randomize payload=0:2,mass=0.2 --out runs/payload
  lagrax simulate --reference quintic:1.0,-0.8:1.0 --controller computed-torque-pid
  lagrax simulate --system arm6 --integrator rk4 --precision float32
"""


# --------------------------------------------------------------------------------------------
# Option checks (the shared ones in lagrax._options)
# --------------------------------------------------------------------------------------------


def _check_scalars(args) -> None:
    _options.check(args)
    if args.controller == "computed-torque":
        given = [f"--{k}" for k in ("kp", "ki", "kd") if getattr(args, k) is not None]
        pid_only = {
            "--anti-windup": args.anti_windup != "none",
            "--derivative-filter": args.derivative_filter is not None,
            "--noise": args.noise is not None,
            "--delay": args.delay is not None,
            "--velocity": args.velocity != "finite-difference",
        }
        given += [k for k, v in pid_only.items() if v]
        if given:
            raise UsageError(
                f"{', '.join(given)} do not apply to --controller computed-torque (feedforward "
                "only); use computed-torque-pid for feedback"
            )


# --------------------------------------------------------------------------------------------
# Metrics (numpy, per rollout and joint; NaN where undefined)
# --------------------------------------------------------------------------------------------

METRICS = {
    "rmse": "rad",
    "max_error": "rad",
    "overshoot": "%",
    "rise_time": "s",
    "settling_time": "s",
    "steady_state_error": "rad",
    "peak_torque": "N m",
}


def tracking_metrics(t, q, q_ref, tau) -> dict:
    """Tracking metrics of a rollout or a batch of them, each (..., n): t (T+1,), q and q_ref
    (..., T+1, n), tau (..., T, n).

    With $e = q_{ref} - q$ and the move $\\Delta = q_{ref}(T) - q(0)$ towards the final
    reference value: RMSE and max |e| over the horizon; overshoot = the largest excursion past
    $q_{ref}(T)$ in the direction of the move, % of $|\\Delta|$; rise time from 10% to 90% of
    the move; settling time = the first time after which $|q - q_{ref}(T)| \\le 2\\% |\\Delta|$;
    steady-state error = mean |e| over the last 10% of the horizon; peak |tau|. Overshoot, rise
    and settling times are NaN for joints that do not move ($|\\Delta| < 10^{-9}$) or never
    rise/settle. Traceable (jax.numpy): jit it for large batches.
    """
    import jax.numpy as jnp

    t, q, q_ref, tau = (jnp.asarray(x) for x in (t, q, q_ref, tau))
    e = q_ref - q
    last = q.shape[-2] - 1  # the index of the final sample
    out = {
        "rmse": jnp.sqrt(jnp.mean(e**2, axis=-2)),
        "max_error": jnp.max(jnp.abs(e), axis=-2),
        "steady_state_error": jnp.mean(jnp.abs(e[..., -max(1, len(t) // 10) :, :]), axis=-2),
        "peak_torque": (
            jnp.max(jnp.abs(tau), axis=-2)
            if tau.shape[-2]
            else jnp.zeros(q.shape[:-2] + q.shape[-1:])
        ),
    }
    final = q_ref[..., -1, :]
    delta = final - q[..., 0, :]
    moving = jnp.abs(delta) >= 1e-9
    progress = (q - q[..., :1, :]) / jnp.where(moving, delta, 1.0)[..., None, :]  # 0 -> 1

    def first(hit):  # the first sample index where hit holds, and whether it ever does
        return jnp.argmax(hit, axis=-2), jnp.any(hit, axis=-2)

    (i10, rose10), (i90, rose90) = first(progress >= 0.1), first(progress >= 0.9)
    outside = jnp.abs(q - final[..., None, :]) > 0.02 * jnp.abs(delta)[..., None, :]
    i_in, ever_outside = first(outside[..., ::-1, :])  # counted from the end
    last_outside = last - i_in
    settle = jnp.where(ever_outside, t[jnp.minimum(last_outside + 1, last)], 0.0)
    settle = jnp.where(ever_outside & (last_outside == last), jnp.nan, settle)
    overshoot = jnp.maximum(0.0, jnp.max(progress, axis=-2) - 1.0) * 100.0
    out.update(
        overshoot=jnp.where(moving, overshoot, jnp.nan),
        rise_time=jnp.where(moving & rose10 & rose90, t[i90] - t[i10], jnp.nan),
        settling_time=jnp.where(moving, settle, jnp.nan),
    )
    return out


def _stats(values: np.ndarray) -> dict[str, float | None]:
    """mean, std and percentiles over the batch (NaN-aware; None where nothing is defined)."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {k: None for k in ("mean", "std", "min", "p5", "p50", "p95", "max", "count")} | {
            "count": 0
        }
    p5, p50, p95 = np.percentile(finite, [5, 50, 95])
    return {
        "mean": float(finite.mean()),
        "std": float(finite.std()),
        "min": float(finite.min()),
        "p5": float(p5),
        "p50": float(p50),
        "p95": float(p95),
        "max": float(finite.max()),
        "count": int(finite.size),
    }


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def _default_gains(system, q0, controller: str):
    """Triple pole at omega on each joint with m_i = M_ii(q0): kp = 3 w^2 m, ki = w^3 m,
    kd = 3 w m (ki = 0 for pd-gravity)."""
    import jax.numpy as jnp

    from lagrax.dynamics import mass_matrix

    m = np.maximum(np.diag(np.asarray(mass_matrix(system, jnp.asarray(q0)), np.float64)), 1e-6)
    kp, ki, kd = 3 * _OMEGA**2 * m, _OMEGA**3 * m, 3 * _OMEGA * m
    if controller == "pd-gravity":
        ki = np.zeros_like(ki)
    return kp, ki, kd


# With the plant compiled in (`constant_system`), the sweep of a longer chain in scalars
# compiles on the CPU about as fast as stacked and runs 3x faster (session 11, 6-joint arm,
# B = 16384: 2.33M against 716k steps/s, compiled in 7.9 s against 6.5 s; B = 1: 4.9 s
# against 3.1 s for nothing gained): `--sweep auto` takes scalars there for runs of this many
# steps (B T) or more. A randomised plant keeps its geometry compiled in (session 12, B =
# 16384, payload 0-2 kg: 22.9 s instead of 37.5 s in all, compile included). On a GPU scalars
# compile 3.5x longer (23 s against 6.7 s), and a
# controller with a model (pd-gravity, computed torque) differentiates a traced chain, whose
# scalar sweep compiles longer: both stay stacked.
_SCALAR_WORK = 1_000_000


def _auto_scalar(args, n: int) -> bool:
    """Whether `--sweep auto` takes scalars for this run rather than the library's default:
    a long PID run on the CPU of a chain of more than 3 joints."""
    import jax

    return (
        args.sweep == "auto"
        and n > 3
        and args.controller == "pid"
        and jax.default_backend() == "cpu"
        and args.batch * args.steps >= _SCALAR_WORK
    )


def _chunk(steps: int, work: int, quiet: bool) -> int | None:
    """Cycles per call for the progress bar: only for long runs; a divisor of steps when one
    is near a tenth (one compiled chunk)."""
    if quiet or work < 2_000_000 or steps < 20:
        return None
    for k in (10, 8, 12, 5, 16, 20, 4):
        if steps % k == 0:
            return steps // k
    return -(-steps // 10)


def run(args) -> int:
    """Run `lagrax simulate`; 0 on success, 2 on a bad option (one line on stderr)."""
    return _options.run("simulate", _run, args)


def _run(args) -> int:
    _check_scalars(args)
    randomize = _options.randomize(args.randomize)
    _options.compilation_cache(args.cache_dir)
    import jax

    if args.precision == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from lagrax import control
    from lagrax.dynamics import chain as chain_module
    from lagrax.dynamics import scale_masses, with_payload, with_sweep_form
    from lagrax.dynamics._compile import jit

    dtype = jnp.float64 if args.precision == "float64" else jnp.float32
    system, system_name = _system(args.system, dtype, args.sweep)
    n = system.n_dof
    if _auto_scalar(args, n):
        system = with_sweep_form(system, "scalar")
    q0 = _per_joint(args.q0, "--q0", n, default=np.zeros(n))
    horizon = args.steps * args.dt
    ref_text = args.reference
    if ref_text is None:
        two_link = system_name == "two-link" and n == 2
        ref_text = "step:0.5,-0.3" if two_link else "step:" + ",".join(f"{x + 0.2:g}" for x in q0)
    make_ref, ref_needs_q0, ref_text = _options.reference(ref_text, n, horizon, dtype)
    if "payload" in randomize and not hasattr(system, "mass"):
        raise UsageError("--randomize payload needs a chain model")

    # Controller
    ctrl_name = args.controller
    gains = None
    if ctrl_name != "computed-torque":
        kp0, ki0, kd0 = _default_gains(system, q0, ctrl_name)
        gains = {
            "kp": _per_joint(args.kp, "--kp", n, kp0),
            "ki": _per_joint(args.ki, "--ki", n, ki0),
            "kd": _per_joint(args.kd, "--kd", n, kd0),
        }
    limit = _options.torque_limit(args.torque_limit, n)
    options = _options.pid_options(args, dtype, limit, noise=args.noise)
    try:
        if ctrl_name == "pid":
            ctrl = control.make_pid(gains["kp"], gains["ki"], gains["kd"], **options)
        elif ctrl_name == "pd-gravity":
            ctrl = control.pd_gravity(system, gains["kp"], gains["kd"], ki=gains["ki"], **options)
        elif ctrl_name == "computed-torque-pid":
            ctrl = control.computed_torque_pid(
                system, gains["kp"], gains["ki"], gains["kd"], **options
            )
        else:
            ctrl = control.computed_torque(
                system, torque_limit=limit, limit=args.limit, dtype=dtype
            )
    except ValueError as e:
        raise UsageError(str(e)) from None

    # The batch: the plant (payload, masses), initial states, gains; the controller's model
    # stays the nominal one (a model error is what randomising the plant studies).
    B = args.batch
    rng = np.random.default_rng(args.seed)
    extras = {}
    plant, batched = system, ["q0"]
    if "payload" in randomize or "mass" in randomize:
        lo, hi = randomize.get("payload", (0.0, 0.0))
        payload = rng.uniform(lo, hi, size=B)
        F = randomize.get("mass", (0.0,))[0]
        scales = rng.uniform(1 - F, 1 + F, size=(B, n))
        extras.update(payload=payload, mass_scale=scales)

        def build(m, s):
            return scale_masses(with_payload(system, m), s)

        plant = jax.vmap(build)(jnp.asarray(payload, dtype), jnp.asarray(scales, dtype))
        batched.append("system")
    q0s = np.broadcast_to(q0, (B, n)).copy()
    if "q0" in randomize:
        q0s = q0s + rng.uniform(-1, 1, size=(B, n)) * randomize["q0"][0]
        extras["q0"] = q0s
    if "gains" in randomize and gains is not None:
        F = randomize["gains"][0]
        factors = {k: rng.uniform(1 - F, 1 + F, size=(B, n)) for k in gains}
        ctrl = control.broadcast_batch(ctrl, B).replace(
            **{k: jnp.asarray(gains[k] * factors[k], dtype) for k in gains}
        )
        extras.update({f"{k}_batch": gains[k] * factors[k] for k in gains})
        batched.append("controller")
    if ref_needs_q0 and "q0" in randomize:
        reference = jax.vmap(make_ref)(jnp.asarray(q0s, dtype))
        batched.append("reference")
    else:
        reference = make_ref(q0)
    key = None
    if args.noise is not None:
        key = jax.random.split(jax.random.key(args.seed), B)
        batched.append("key")

    # Run, with a progress bar on long runs
    chunk = _chunk(args.steps, B * args.steps, args.quiet)
    bar = None
    if chunk is not None:
        from tqdm import tqdm

        bar = tqdm(total=args.steps, unit="cycle", desc="compiling", file=sys.stderr)
        done = [0]

        def progress(k):
            if not done[0]:
                bar.set_description_str("lagrax simulate", refresh=False)
            bar.update(k - done[0])
            done[0] = k
    else:
        progress = None
    start = time.perf_counter()
    steps_done = args.steps
    try:
        traj = control.batch_rollout(
            plant,
            ctrl,
            reference,
            jnp.asarray(q0s, dtype),
            steps=args.steps,
            dt=args.dt,
            integrator=args.integrator,
            substeps=args.substeps,
            unroll=args.unroll,
            key=key,
            batched=tuple(batched),
            chunk=chunk,
            progress=progress,
            # the plant is concrete: what its batch shares (the geometry at least) is
            # compiled in as constants (faster, shorter compiles)
            constant_system=True,
        )
    except control.RolloutInterrupted as stop:  # Ctrl-C: keep the cycles that finished
        traj, steps_done = stop.trajectory, stop.steps_done
    except ValueError as e:
        raise UsageError(str(e)) from None
    finally:
        if bar is not None:
            bar.close()
    traj = jax.tree_util.tree_map(np.asarray, traj)
    elapsed = time.perf_counter() - start

    # Metrics over the accepted rollouts
    diverged = np.asarray(traj.diverged)
    metrics_of = jit(tracking_metrics)  # fused: 3x faster than NumPy (arm6, B = 16384)
    chunks = [  # a thousand rollouts at a time bound the temporaries' memory
        metrics_of(
            traj.t[0], traj.q[b : b + 1024], traj.q_ref[b : b + 1024], traj.tau[b : b + 1024]
        )
        for b in range(0, B, 1024)
    ]
    names = list(getattr(system, "names", [f"q{i + 1}" for i in range(n)]))
    metrics = {}
    for metric in METRICS:
        values = np.concatenate([np.asarray(m[metric], np.float64) for m in chunks])  # (B, n)
        values[diverged] = np.nan
        metrics[metric] = {names[j]: _stats(values[:, j]) for j in range(n)}

    out = _options.out_dir(args.out)
    q_ref = traj.q_ref if "reference" in batched else traj.q_ref[0]
    np.savez(
        out / "trajectories.npz",
        t=traj.t[0],
        q=traj.q,
        qd=traj.qd,
        tau=traj.tau,
        q_ref=q_ref,
        diverged=diverged,
        diverged_step=np.asarray(traj.diverged_step),
        **extras,
    )
    config = {k: v for k, v in vars(args).items() if k not in ("func",)}
    config.update(
        system_resolved=system_name,
        n_dof=n,
        joint_names=names,
        reference_resolved=ref_text,
        q0_resolved=q0.tolist(),
        gains=None if gains is None else {k: v.tolist() for k, v in gains.items()},
        randomize_resolved={k: list(v) for k, v in randomize.items()},
        batched=batched,
        sweep_resolved="scalar" if chain_module._scalar_sweep(system) else "stacked",
    )
    import lagrax

    summary = {
        "config": config,
        "interrupted": steps_done < args.steps,
        "steps_done": steps_done,
        "batch": B,
        "diverged": int(diverged.sum()),
        "diverged_indices": np.nonzero(diverged)[0][:1000].tolist(),
        "metrics": metrics,
        "units": METRICS,
        "timing": {
            "seconds": elapsed,
            "steps_per_second": B * steps_done / elapsed,
            "note": "includes compilation",
        },
        "versions": {"lagrax": lagrax.__version__, "jax": jax.__version__},
        "device": str(jax.devices()[0]),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    written = ["trajectories.npz", "summary.json"]
    if not args.no_plot:
        _plot(out / "tracking.png", traj, q_ref, diverged, names, system_name, ctrl_name)
        written.append("tracking.png")
    if not args.quiet:
        _print_summary(summary, names, system_name, ctrl_name, args, elapsed)
        print(f"wrote {', '.join(str(out / w) for w in written)}")
    return 0


def _plot(path, traj, q_ref, diverged, names, system_name, ctrl_name) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = traj.t[0]
    ok = ~diverged
    n = len(names)
    fig, axes = plt.subplots(n, 2, figsize=(10, 2.2 * n + 0.8), squeeze=False, sharex=True)
    q, tau = traj.q[ok], traj.tau[ok]
    refs = q_ref[ok] if q_ref.ndim == 3 else q_ref[None]
    for j in range(n):
        ax_q, ax_t = axes[j]
        if len(q) > 1:
            lo, mid, hi = np.percentile(q[:, :, j], [5, 50, 95], axis=0)
            ax_q.fill_between(t, lo, hi, alpha=0.3, label="5-95%")
            ax_q.plot(t, mid, label="median")
            tlo, tmid, thi = np.percentile(tau[:, :, j], [5, 50, 95], axis=0)
            ax_t.fill_between(t[:-1], tlo, thi, alpha=0.3)
            ax_t.plot(t[:-1], tmid)
        elif len(q) == 1:
            ax_q.plot(t, q[0, :, j], label="q")
            ax_t.plot(t[:-1], tau[0, :, j])
        ax_q.plot(t, np.median(refs[:, :, j], axis=0), "k--", lw=1, label="reference")
        ax_q.set_ylabel(f"{names[j]} [rad]")
        ax_t.set_ylabel(f"tau {names[j]} [N m]")
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    title = f"lagrax simulate: {system_name}, {ctrl_name}, B = {len(diverged)}"
    if diverged.any():
        title += f" ({int(diverged.sum())} diverged, not shown)"
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _fmt(x, digits=4) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def _print_summary(summary, names, system_name, ctrl_name, args, elapsed) -> None:
    B = summary["batch"]
    if summary["interrupted"]:
        print(f"interrupted: the first {summary['steps_done']} of {args.steps} cycles kept")
    print(
        f"lagrax simulate: {system_name}, {ctrl_name}, B = {B}, {summary['steps_done']} cycles of "
        f"{args.dt * 1e3:g} ms ({args.integrator}, {args.precision}): {elapsed:.2f} s incl. "
        f"compile, {summary['timing']['steps_per_second']:.3g} steps/s, "
        f"{summary['diverged']} diverged"
    )
    rows = {}
    for metric, unit in METRICS.items():
        cells = []
        for name in names:
            s = summary["metrics"][metric][name]
            if B > 1:
                cells.append(f"{_fmt(s['mean'], 3)} [{_fmt(s['p5'], 3)}, {_fmt(s['p95'], 3)}]")
            else:
                cells.append(_fmt(s["mean"]))
        rows[f"{metric} [{unit}]"] = cells
    # each column as wide as its widest cell, two spaces apart
    widths = [
        2 + max(len(name), *(len(c[j]) for c in rows.values())) for j, name in enumerate(names)
    ]
    header = f"{'metric':<26}" + "".join(f"{x:>{w}}" for x, w in zip(names, widths, strict=True))
    print(header)
    print("-" * len(header))
    for label, cells in rows.items():
        print(f"{label:<26}" + "".join(f"{c:>{w}}" for c, w in zip(cells, widths, strict=True)))
    if B > 1:
        print("(mean [5th, 95th percentile] over the rollouts that did not diverge)")
