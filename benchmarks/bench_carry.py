"""The rollout loop's carry per joint (`control.rollout._per_joint`, lagrax's form on the CPU)
against the same carry as (n,) vectors (its form elsewhere), in one process: each program
compiled side by side, timed in interleaved rounds (so that the host's load hits both alike),
results compared.

Each form is forced on whatever backend runs, by replacing `control.rollout._joints_apart`
for its compile. It reuses bench_rollout's problem: the rollouts are its engines (lagrax-qc:
the plant compiled in and q returned; lagrax: the whole trajectory, here under jit), the
gradient its reverse-mode gain gradient of the mean squared tracking error. Each program is
compiled ahead of time, before the other form's `jax.clear_caches()`, which would otherwise
make a jitted function trace again in the form then in force. On a CPU with jaxlib < 0.11 it
runs with `XLA_FLAGS=--xla_cpu_use_fusion_emitters=false` (added unless XLA_FLAGS sets it),
as the command line does.

    python benchmarks/bench_carry.py                                  # two-link, gradient
    python benchmarks/bench_carry.py --model arm6 --form scalar --what lagrax-qc --batch 16384
"""

import argparse
import functools
import importlib
import time

import bench_rollout as br

from lagrax._xla_flags import add_cpu_fusion_flag


def _compiled(args):
    """`(compiled, arguments)`: the program `args` names, compiled for the loop form in force."""
    import jax

    from lagrax import control

    if args.what == "grad":
        cost, gains, _ = br._gain_cost(
            args.model, "float32", args.batch, args.steps, "euler", 1, args.form
        )
        return jax.jit(jax.grad(cost)).lower(gains).compile(), (gains,)
    chain, pid, ref, q0s = br._problem(args.model, "float32", args.batch, args.form)
    constant = args.what == "lagrax-qc"  # bench_rollout's engines: the plant compiled in, q out

    def batch(pid, q0s):
        traj = control.batch_rollout(
            chain, pid, ref, q0s, steps=args.steps, constant_system=constant
        )
        return traj.q if constant else traj

    return jax.jit(batch).lower(pid, q0s).compile(), (pid, q0s)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="two_link", choices=("two_link", "arm6"))
    p.add_argument("--what", default="grad", choices=("grad", "lagrax", "lagrax-qc"))
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--form", default="auto", choices=("auto", "scalar", "stacked"))
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    add_cpu_fusion_flag()
    import jax
    import numpy as np

    module = importlib.import_module("lagrax.control.rollout")  # the name is also a function
    joints_apart = module._joints_apart
    fns, results = {}, {}
    for name, apart in (("(n,) vectors", False), ("per joint", True)):
        module._joints_apart = lambda apart=apart: apart
        jax.clear_caches()  # the loop's form is chosen at trace time: trace everything anew
        start = time.perf_counter()
        fn, args_ = _compiled(args)  # compiled ahead of time: immune to the next clear_caches
        results[name] = [np.asarray(x) for x in jax.tree_util.tree_leaves(fn(*args_))]
        seconds, ops = time.perf_counter() - start, fn.as_text().count(" fusion(")
        print(f"{name}: traced, compiled and run in {seconds:.2f} s ({ops} fusions)")
        fns[name] = functools.partial(fn, *args_)
    module._joints_apart = joints_apart

    pairs = zip(*results.values(), strict=True)
    diff = max(br._relative_difference(a, b) for a, b in pairs)
    best = br._best_times(fns, args.rounds)
    print(f"{args.model} ({args.form}), {args.what}, B = {args.batch}, {args.steps} cycles, "
          f"float32, best of {args.rounds}; largest relative difference {diff:.2g}")  # fmt: skip
    for name, t in best.items():
        rate = "" if args.what == "grad" else f"  {args.batch * args.steps / t / 1e6:.2f}M steps/s"
        print(f"  {name:14s} {t * 1e3:9.1f} ms{rate}")
    print(f"  per joint / (n,) vectors: {best['(n,) vectors'] / best['per joint']:.2f}x faster")


if __name__ == "__main__":
    main()
