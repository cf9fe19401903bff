"""Time M + bias (and forward dynamics) at a batch of states: lagrax against MJX, same model.

For a shipped model (default `arm6`, the 6-joint UR5-like arm) this times, jitted and
`jax.vmap`-ed over B states (default 1024), in one dtype (default float32):

- lagrax: `mass_matrix(chain, q)` and `bias(chain, q, qd)` (the public functions, autodiff of
  the Lagrangian), and `forward_dynamics(chain, q, qd, tau)`;
- MJX on `to_mjcf(chain)` (the same dynamics, one body per link): the smooth pipeline that M
  and the bias need (`kinematics`, `com_pos`, `crb`, `com_vel`, `rne`, then `full_m` and
  `qfrc_bias`), and the whole `mjx.forward` (which also factors M and solves for `qacc`).

Both are checked against each other first (relative to the largest entry; the run stops if they
disagree). A timing is the median over `--repeats` rounds of (wall time of a call) with
`block_until_ready`, each round calling often enough to last `--min-time` seconds; compile time
is the first call's.

XLA_FLAGS: `--xla_cpu_use_fusion_emitters=false` is added unless XLA_FLAGS already sets
`xla_cpu_use_fusion_emitters`: without it MJX on CPU (jax >= 0.7) is 10-100x slower on chains of
5+ bodies (jax issue 33761, mujoco issue 2957). lagrax runs under the same flags.

Usage (from the repository root):

    python benchmarks/bench_mjx_dynamics.py                      # float32, B = 1024, arm6
    python benchmarks/bench_mjx_dynamics.py --dtype float64 --batch 4096
    options: --model arm6|planar_3link|two_link --repeats 7 --min-time 0.3
"""

import argparse
import os
import platform
import statistics
import time

_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FUSION_FLAG).strip()


def _parse(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument("--batch", type=int, default=1024, help="states per call (B)")
    parser.add_argument("--model", default="arm6", help="a shipped model (model_names())")
    parser.add_argument("--repeats", type=int, default=7, help="timing rounds (median)")
    parser.add_argument("--min-time", type=float, default=0.3, help="seconds per round")
    args = parser.parse_args(argv)
    if args.batch < 1:
        parser.error(f"--batch must be positive, got {args.batch}")
    return args


def _time(fn, *, repeats: int, min_time: float) -> float:
    """Median seconds per call of a (compiled) function that blocks on its result."""
    start, calls = time.perf_counter(), 0
    while time.perf_counter() - start < min_time / 4 or calls < 2:  # calibrate the round length
        fn()
        calls += 1
    per_round = max(1, int(calls * min_time / (time.perf_counter() - start)))
    rounds = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(per_round):
            fn()
        rounds.append((time.perf_counter() - start) / per_round)
    return statistics.median(rounds)


def main(argv=None):
    args = _parse(argv)
    import jax

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    import jax.numpy as jnp
    import numpy as np
    from mujoco import mjx

    from lagrax.dynamics import (
        bias,
        forward_dynamics,
        load_model,
        mass_matrix,
        mjx_model,
        model_names,
    )

    if args.model not in model_names():
        raise SystemExit(f"unknown model {args.model!r}; shipped models: {model_names()}")
    dtype = jnp.dtype(args.dtype)
    chain = load_model(args.model, dtype=dtype)
    _, m = mjx_model(chain)
    n, B = chain.n_dof, args.batch
    rng = np.random.default_rng(0)
    qs, qds, taus = (jnp.asarray(x, dtype) for x in rng.uniform(-1.0, 1.0, size=(3, B, n)))
    qs = qs * jnp.pi

    @jax.jit
    def lagrax_M_h(chain, qs, qds):
        return jax.vmap(lambda q, qd: (mass_matrix(chain, q), bias(chain, q, qd)))(qs, qds)

    @jax.jit
    def lagrax_fd(chain, qs, qds, taus):
        return jax.vmap(lambda q, qd, tau: forward_dynamics(chain, q, qd, tau))(qs, qds, taus)

    def data(m, q, qd, tau):
        return mjx.make_data(m).replace(qpos=q, qvel=qd, qfrc_applied=tau)

    @jax.jit
    def mjx_smooth_M_h(m, qs, qds):
        def one(q, qd):
            d = data(m, q, qd, jnp.zeros_like(q))
            d = mjx.com_pos(m, mjx.kinematics(m, d))
            d = mjx.rne(m, mjx.com_vel(m, mjx.crb(m, d)))
            return mjx.full_m(m, d), d.qfrc_bias

        return jax.vmap(one)(qs, qds)

    @jax.jit
    def mjx_forward(m, qs, qds, taus):
        def one(q, qd, tau):
            d = mjx.forward(m, data(m, q, qd, tau))
            return mjx.full_m(m, d), d.qfrc_bias, d.qacc

        return jax.vmap(one)(qs, qds, taus)

    # Agreement first (a benchmark of two different answers would mean nothing); the first
    # calls also give the compile times.
    calls = {
        "lagrax mass_matrix + bias": (lagrax_M_h, chain, qs, qds),
        "MJX kinematics..crb, com_vel, rne": (mjx_smooth_M_h, m, qs, qds),
        "MJX mjx.forward (M, bias)": (mjx_forward, m, qs, qds, taus),
        "lagrax forward_dynamics": (lagrax_fd, chain, qs, qds, taus),
    }
    compile_s, results = {}, {}
    for name, (f, *a) in calls.items():
        start = time.perf_counter()
        results[name] = jax.block_until_ready(f(*a))
        compile_s[name] = time.perf_counter() - start
    (M_l, h_l), (M_s, h_s), (M_f, h_f, a_f), a_l = results.values()

    def rel(a, b):
        return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))

    tol = 1e-9 if args.dtype == "float64" else 2e-3
    errors = {
        "M (smooth)": rel(M_l, M_s),
        "bias (smooth)": rel(h_l, h_s),
        "M (forward)": rel(M_l, M_f),
        "bias (forward)": rel(h_l, h_f),
        "qdd (forward)": rel(a_l, a_f),
    }
    bad = {k: v for k, v in errors.items() if not v < tol}
    if bad:
        raise SystemExit(f"lagrax and MJX disagree beyond {tol:g}: {bad}")

    rows = {
        name: _time(
            lambda f=f, a=a: jax.block_until_ready(f(*a)),
            repeats=args.repeats,
            min_time=args.min_time,
        )
        for name, (f, *a) in calls.items()
    }

    cpu = platform.processor() or platform.machine()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(
        f"M + bias at B = {B} states, {args.model} ({n} joints), {args.dtype}, jitted + vmapped; "
        f"{os.cpu_count()} CPU cores ({cpu}), load average {load}; jax {jax.__version__}, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}\n"
    )
    base_smooth = rows["MJX kinematics..crb, com_vel, rne"]
    base_forward = rows["MJX mjx.forward (M, bias)"]
    print("| computation | per call (ms) | per state (us) | vs MJX smooth | compile (s) |")
    print("|---|---:|---:|---:|---:|")
    for name, t in rows.items():
        print(
            f"| {name} | {t * 1e3:.2f} | {t / B * 1e6:.2f} | {t / base_smooth:.2f}x "
            f"| {compile_s[name]:.1f} |"
        )
    ratio = rows["lagrax mass_matrix + bias"]
    print(
        f"\nlagrax M + bias / MJX smooth M + bias = {ratio / base_smooth:.2f}; "
        f"lagrax M + bias / mjx.forward = {ratio / base_forward:.2f} (> 1: lagrax is slower)."
    )
    print(
        "lagrax forward_dynamics / mjx.forward = "
        f"{rows['lagrax forward_dynamics'] / base_forward:.2f}."
    )
    agreement = ", ".join(f"{k} {v:.1e}" for k, v in errors.items())
    print(f"agreement (max error / max entry): {agreement}")


if __name__ == "__main__":
    main()
