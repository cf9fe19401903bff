"""First call of a rollout-cost gradient in a fresh process, with JAX's persistent compilation
cache empty and then filled (what `--cache-dir` gives the commands).

Each measurement is a new Python process (so nothing is cached in memory): the first one
starts from an empty cache directory and fills it, the later ones find the compiled program
there and only trace. The cost is `bench_rollout.py`'s (mean squared tracking error of B
rollouts as a function of the PID gains), differentiated in reverse mode.

    python benchmarks/bench_compile_cache.py                      # arm6, B = 16, T = 200
    python benchmarks/bench_compile_cache.py --model two_link --runs 3
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

from lagrax._xla_flags import add_cpu_fusion_flag

_HERE = os.path.dirname(os.path.abspath(__file__))


def _child(model: str, B: int, steps: int, cache: str) -> None:
    import jax

    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    sys.path.insert(0, _HERE)
    import bench_rollout

    cost, gains, _ = bench_rollout._gain_cost(model, "float32", B, steps, "euler", 1)
    grad = jax.jit(jax.grad(cost))
    t0 = time.perf_counter()
    jax.block_until_ready(grad(gains))
    t1 = time.perf_counter()
    jax.block_until_ready(grad(gains))
    t2 = time.perf_counter()
    print(f"{t1 - t0:.3f} {t2 - t1:.4f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="arm6", choices=("two_link", "arm6"))
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--runs", type=int, default=4, help="processes in all (the first fills)")
    p.add_argument("--child", metavar="CACHE", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return _child(args.model, args.batch, args.steps, args.child)
    env = dict(os.environ)
    add_cpu_fusion_flag(env)  # MJX's setting; only where the jaxlib knows the flag
    print(f"{args.model}, B = {args.batch}, {args.steps} cycles, float32, reverse-mode gradient")
    print("| process | cache | first call s | a later call s |\n| ---: | --- | ---: | ---: |")
    with tempfile.TemporaryDirectory() as cache:
        for k in range(args.runs):
            cmd = [sys.executable, __file__, "--model", args.model, "--batch", str(args.batch)]
            cmd += ["--steps", str(args.steps), "--child", cache]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            first, later = out.stdout.split()[-2:]
            print(f"| {k + 1} | {'empty' if k == 0 else 'filled'} | {first} | {later} |")


if __name__ == "__main__":
    main()
