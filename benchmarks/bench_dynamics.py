"""Per-state cost of lagrax's mass matrix, bias and forward dynamics, beside Pinocchio and MJX.

For the lecture's two-link arm (`planar_two_link()`) and the shipped 6-joint arm
(`load_model("arm6")`), this times

- lagrax: `mass_matrix`, `bias` and `forward_dynamics`, jitted, as one call on one state and
  as one call `jax.vmap`-ed over a batch of states (1024 by default);
- MJX, on the same model written by `to_mjcf`: the mass matrix from its smooth pieces
  (`kinematics`, `com_pos`, `crb`, `full_m`), the bias from `kinematics`, `com_pos`,
  `com_vel`, `rne` (`qfrc_bias`), and forward dynamics from `mjx.forward` (`qacc`), single
  and vmapped;
- Pinocchio (C++ through its Python bindings, float64 only), on the same MJCF:
  `crba`, `nonLinearEffects` and `aba`, one state at a time in a Python loop over the batch.

Before anything is timed, the three are checked against each other (float64: M, h and
forward dynamics agree to 1e-9 relative to the largest entry; the run stops if not).

Per-state time is the median over repeats of (wall time of a call) / (states per call), taken
after compilation and with `block_until_ready`. A single jitted call is dominated by JAX's
dispatch (~10 us); the batched column is what a simulation of many states pays. float32 and
float64 run in separate worker processes (x64 is a process-wide JAX switch, and MJX fixes its
dtype when the model is put on the device).

`--variants` times alternative derivative structures that can be built from lagrax's public
functions (a Hessian of L, Christoffel symbols, other solvers, ...) with their XLA flop counts,
to show where the time goes.

XLA_FLAGS: `--xla_cpu_use_fusion_emitters=false` is appended unless XLA_FLAGS already sets
`xla_cpu_use_fusion_emitters`. Without it MJX on CPU (jax >= 0.7) is 10-100x slower on chains
of 5+ bodies (jax issue 33761, mujoco issue 2957); lagrax is timed under the same flags.

Usage (from the repository root):

    python benchmarks/bench_dynamics.py                  # the comparison table
    python benchmarks/bench_dynamics.py --write          # ... and benchmarks/RESULTS-dynamics.md
    python benchmarks/bench_dynamics.py --variants       # alternative derivative structures
    python benchmarks/bench_dynamics.py --variants --write
    options: --batch 1024 --dtypes float32,float64 --systems two_link,arm6 --min-time 0.2

Needs the `bench` extra (`pip install -e .[bench]`, PyPI `pin`) for Pinocchio.
"""

import argparse
import functools
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lagrax._xla_flags import add_cpu_fusion_flag  # noqa: E402

add_cpu_fusion_flag()  # before JAX starts (jaxlib < 0.11 only: lagrax/_xla_flags.py)

HERE = Path(__file__).resolve().parent
SYSTEMS = ("two_link", "arm6")
QUANTITIES = ("mass_matrix", "bias", "forward_dynamics")
AGREE_TOL = 1e-9  # float64, relative to the largest entry of the reference
AGREE_TOL_F32 = 2e-3  # float32: lagrax vs MJX, both single precision, M condition number ~1e3


# --------------------------------------------------------------------------------------------
# Worker: everything below runs in a process whose x64 switch matches its dtype.
# --------------------------------------------------------------------------------------------


def _setup_jax(dtype: str):
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    return jax


class _Job:
    """A prepared measurement: `fn()` runs (and blocks on) one call that covers `per` states."""

    def __init__(self, fn, per: int, first_s: float | None = None, flops: float | None = None):
        self.fn, self.per, self.first_s, self.flops = fn, per, first_s, flops


def _measure(jobs: dict, *, min_time: float, repeats: int) -> dict:
    """Median and best seconds per state of each job, over `repeats` interleaved rounds.

    Each round times every job once, running its call as many times as fit in about
    `min_time / repeats` seconds (at least once). Interleaving spreads a change in the
    machine's other load over all jobs alike instead of biasing whichever ran during it; the
    best round is the estimate least inflated by that load.
    """
    number = {}
    for key, job in jobs.items():
        job.fn()  # warm caches (compiled already)
        t0 = time.perf_counter()
        job.fn()
        number[key] = max(1, int(min_time / repeats / max(time.perf_counter() - t0, 1e-7)))
    samples = {key: [] for key in jobs}
    for _ in range(repeats):
        for key, job in jobs.items():
            t0 = time.perf_counter()
            for _ in range(number[key]):
                job.fn()
            samples[key].append((time.perf_counter() - t0) / number[key] / job.per)
    out = {}
    for key, xs in samples.items():
        xs.sort()
        out[key] = {"median": xs[len(xs) // 2], "best": xs[0]}
    return out


def _states(n: int, batch: int, np_dtype, seed: int = 0):
    import numpy as np

    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, size=(batch, n))
    qd = rng.normal(size=(batch, n)) * 2.0
    tau = rng.normal(size=(batch, n)) * 5.0
    return q.astype(np_dtype), qd.astype(np_dtype), tau.astype(np_dtype)


def _chain(name: str, dtype):
    from lagrax import dynamics as ld

    if name == "two_link":
        return ld.planar_two_link(dtype=dtype)
    return ld.load_model(name, dtype=dtype)


def _rel_err(a, b) -> float:
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


class _Pinocchio:
    """Pinocchio on the MJCF that `to_mjcf` writes for a chain (gravity set from the chain:
    Pinocchio's MJCF reader does not take `<option gravity>`)."""

    def __init__(self, chain):
        import numpy as np
        import pinocchio as pin

        from lagrax import dynamics as ld

        self.pin = pin
        with tempfile.NamedTemporaryFile("w", suffix=".xml", delete=False) as f:
            f.write(ld.to_mjcf(chain))
        try:
            self.model = pin.buildModelFromMJCF(f.name)
        finally:
            os.unlink(f.name)
        if self.model.nv != chain.n_dof:
            raise RuntimeError(f"Pinocchio read {self.model.nv} dofs, expected {chain.n_dof}")
        g = np.asarray(chain.gravity, np.float64)
        self.model.gravity = pin.Motion(g, np.zeros(3))  # (linear, angular)
        self.data = self.model.createData()

    def mass_matrix(self, q):
        import numpy as np

        M = self.pin.crba(self.model, self.data, q).copy()
        return np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle only

    def bias(self, q, qd):
        return self.pin.nonLinearEffects(self.model, self.data, q, qd).copy()

    def forward_dynamics(self, q, qd, tau):
        return self.pin.aba(self.model, self.data, q, qd, tau).copy()

    def loops(self, Q, QD, TAU):
        """Callables running each quantity over the whole batch, one state per call."""
        pin, model, data = self.pin, self.model, self.data

        def mass_matrix():
            for q in Q:
                pin.crba(model, data, q)

        def bias():
            for q, qd in zip(Q, QD, strict=True):
                pin.nonLinearEffects(model, data, q, qd)

        def forward_dynamics():
            for q, qd, tau in zip(Q, QD, TAU, strict=True):
                pin.aba(model, data, q, qd, tau)

        return {"mass_matrix": mass_matrix, "bias": bias, "forward_dynamics": forward_dynamics}


def _mjx_functions():
    """MJX's M, h and qdd for one state, from a model and a template data."""
    from mujoco import mjx

    def state(m, d, q, qd, tau):
        return d.replace(qpos=q, qvel=qd, qfrc_applied=tau)

    def mass_matrix(m, d, q):
        d = d.replace(qpos=q)
        d = mjx.com_pos(m, mjx.kinematics(m, d))
        return mjx.full_m(m, mjx.crb(m, d))

    def bias(m, d, q, qd):
        d = mjx.com_pos(m, mjx.kinematics(m, d.replace(qpos=q, qvel=qd)))
        return mjx.rne(m, mjx.com_vel(m, d)).qfrc_bias

    def forward_dynamics(m, d, q, qd, tau):
        return mjx.forward(m, state(m, d, q, qd, tau)).qacc

    return {"mass_matrix": mass_matrix, "bias": bias, "forward_dynamics": forward_dynamics}


def _args_for(quantity, Q, QD, TAU):
    return {"mass_matrix": (Q,), "bias": (Q, QD), "forward_dynamics": (Q, QD, TAU)}[quantity]


def _prepare_jax(fn, system_args, batch_args, *, batched: bool) -> _Job:
    """Compile fn(*system_args, *state) (vmapped over the batch, or on the first state) and
    return it as a job, with its first-call (compile) time and XLA flop count per state."""
    import jax

    if batched:
        in_axes = (None,) * len(system_args) + (0,) * len(batch_args)
        f = jax.jit(jax.vmap(fn, in_axes=in_axes))
        args = (*system_args, *batch_args)
        per = batch_args[0].shape[0]
    else:
        f = jax.jit(fn)
        args = (*system_args, *(x[0] for x in batch_args))
        per = 1
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    job = _Job(lambda: jax.block_until_ready(f(*args)), per, first, _flops_per_state(f, args, per))
    job.f, job.args = f, args
    return job


def _flops_per_state(f, args, per) -> float | None:
    try:
        cost = f.lower(*args).compile().cost_analysis()
        if isinstance(cost, list | tuple):
            cost = cost[0]
        return float(cost["flops"]) / per
    except Exception:  # cost analysis is best effort: not every backend reports it
        return None


def _check_agreement(system, chain, dtype, Q, QD, TAU, mjx_m, mjx_d, pinocchio):
    """Errors of lagrax against MJX (and Pinocchio in float64) on the first 16 states; raise if
    any exceeds the tolerance."""
    import jax
    import numpy as np

    from lagrax import dynamics as ld

    k = min(16, Q.shape[0])
    Q, QD, TAU = Q[:k], QD[:k], TAU[:k]
    ours = {
        "mass_matrix": jax.jit(jax.vmap(ld.mass_matrix, (None, 0)))(chain, Q),
        "bias": jax.jit(jax.vmap(ld.bias, (None, 0, 0)))(chain, Q, QD),
        "forward_dynamics": jax.jit(jax.vmap(ld.forward_dynamics, (None, 0, 0, 0)))(
            chain, Q, QD, TAU
        ),
    }
    fns = _mjx_functions()
    theirs = {
        q: jax.jit(jax.vmap(fns[q], (None, None) + (0,) * len(_args_for(q, Q, QD, TAU))))(
            mjx_m, mjx_d, *_args_for(q, Q, QD, TAU)
        )
        for q in QUANTITIES
    }
    tol = AGREE_TOL if dtype == "float64" else AGREE_TOL_F32
    errors = {}
    for q in QUANTITIES:
        errors[f"{q} vs MJX"] = _rel_err(ours[q], theirs[q])
    if pinocchio is not None:
        Qn, QDn, TAUn = (np.asarray(x, np.float64) for x in (Q, QD, TAU))
        ref = {
            "mass_matrix": np.stack([pinocchio.mass_matrix(q) for q in Qn]),
            "bias": np.stack([pinocchio.bias(q, v) for q, v in zip(Qn, QDn, strict=True)]),
            "forward_dynamics": np.stack(
                [pinocchio.forward_dynamics(*s) for s in zip(Qn, QDn, TAUn, strict=True)]
            ),
        }
        for q in QUANTITIES:
            errors[f"{q} vs Pinocchio"] = _rel_err(ours[q], ref[q])
    bad = {k: v for k, v in errors.items() if not v <= tol}
    if bad:
        raise AssertionError(f"{system} ({dtype}): lagrax disagrees beyond {tol:g}: {bad}")
    return errors


def worker_table(dtype: str, systems, batch: int, min_time: float, repeats: int):
    _setup_jax(dtype)
    import jax.numpy as jnp
    import numpy as np
    from mujoco import mjx

    from lagrax import dynamics as ld

    jdtype = jnp.float32 if dtype == "float32" else jnp.float64
    results, checks = [], {}
    lagrax_fns = {
        "mass_matrix": ld.mass_matrix,
        "bias": ld.bias,
        "forward_dynamics": ld.forward_dynamics,
    }
    mjx_fns = _mjx_functions()
    for system in systems:
        chain = _chain(system, jdtype)
        Qn, QDn, TAUn = _states(chain.n_dof, batch, np.float64)
        Q, QD, TAU = (jnp.asarray(x, jdtype) for x in (Qn, QDn, TAUn))
        _, mjx_m = ld.mjx_model(chain)
        mjx_d = mjx.make_data(mjx_m)
        if mjx_d.qpos.dtype != jdtype:
            raise RuntimeError(f"MJX data is {mjx_d.qpos.dtype}, expected {dtype}")
        pinocchio = _Pinocchio(chain) if dtype == "float64" else None
        checks[system] = _check_agreement(system, chain, dtype, Q, QD, TAU, mjx_m, mjx_d, pinocchio)
        jobs = {}
        for quantity in QUANTITIES:
            args = _args_for(quantity, Q, QD, TAU)
            for batched in (False, True):
                mode = "batch" if batched else "single"
                jobs[(quantity, "lagrax", mode)] = _prepare_jax(
                    lagrax_fns[quantity], (chain,), args, batched=batched
                )
                jobs[(quantity, "mjx", mode)] = _prepare_jax(
                    mjx_fns[quantity], (mjx_m, mjx_d), args, batched=batched
                )
            if pinocchio is not None:
                loop = pinocchio.loops(Qn, QDn, TAUn)[quantity]
                jobs[(quantity, "pinocchio", "loop")] = _Job(loop, batch)
        timings = _measure(jobs, min_time=min_time, repeats=repeats)
        for (quantity, impl, mode), job in jobs.items():
            t = timings[(quantity, impl, mode)]
            results.append(
                dict(
                    system=system,
                    quantity=quantity,
                    impl=impl,
                    mode=mode,
                    dtype="float64" if impl == "pinocchio" else dtype,
                    us=t["median"] * 1e6,
                    best_us=t["best"] * 1e6,
                    first_s=job.first_s,
                    flops=job.flops,
                )
            )
    return {"results": results, "checks": checks}


# --------------------------------------------------------------------------------------------
# Variants: alternative derivative structures from public functions
# --------------------------------------------------------------------------------------------


def _variants():
    """name -> (quantity, fn(chain, q, qd, tau)) for the --variants mode."""
    import jax
    import jax.numpy as jnp
    import jax.scipy.linalg as jsl

    from lagrax import dynamics as ld

    def L(chain):  # L = K - P from the public energies
        return lambda q, qd: ld.kinetic_energy(chain, q, qd) - ld.potential_energy(chain, q)

    def linearized(chain, q, qd):
        # M and h from one linearisation of (dL/dq, dL/dqd): what forward_dynamics does inside.
        (dL_dq, _), lin = jax.linearize(jax.grad(L(chain), argnums=(0, 1)), q, qd)
        n = q.shape[0]
        tq = jnp.concatenate([qd[None], jnp.zeros((n, n), q.dtype)])
        tqd = jnp.concatenate([jnp.zeros((1, n), q.dtype), jnp.eye(n, dtype=q.dtype)])
        _, cols = jax.vmap(lin)(tq, tqd)
        return cols[1:], cols[0] - dL_dq

    def christoffel_bias(chain, q, qd):
        return ld.coriolis_matrix(chain, q, qd) @ qd + ld.gravity(chain, q)

    def hessian_M(chain, q):
        return jax.hessian(L(chain), argnums=1)(q, jnp.zeros_like(q))

    def cho(M, b):
        return jsl.cho_solve(jsl.cho_factor(M, lower=True), b)

    v = {}
    # The pieces of the Lagrangian path, to see where forward dynamics spends its time.
    v["L(q, qd) value (one forward pass)"] = ("pieces", lambda c, q, qd, t: L(c)(q, qd))
    v["grad L (dL/dq, dL/dqd)"] = ("pieces", lambda c, q, qd, t: jax.grad(L(c), (0, 1))(q, qd))
    v["M and h by one linearize of grad L (the first core's fd, no solve)"] = (
        "pieces",
        lambda c, q, qd, t: linearized(c, q, qd),
    )
    v["M and h separately (mass_matrix, bias)"] = (
        "pieces",
        lambda c, q, qd, t: (ld.mass_matrix(c, q), ld.bias(c, q, qd)),
    )
    # Mass matrix.
    v["M: mass_matrix (shipped)"] = (
        "mass_matrix",
        lambda c, q, qd, t: ld.mass_matrix(c, q),
    )
    v["M: jax.hessian of L in qd (jacfwd of jacrev)"] = (
        "mass_matrix",
        lambda c, q, qd, t: hessian_M(c, q),
    )
    v["M: jacfwd(jacfwd(kinetic_energy)) in qd"] = (
        "mass_matrix",
        lambda c, q, qd, t: jax.jacfwd(jax.jacfwd(lambda u: ld.kinetic_energy(c, q, u)))(qd),
    )
    v["M: jacrev(grad L) in qd (reverse over reverse)"] = (
        "mass_matrix",
        lambda c, q, qd, t: jax.jacrev(jax.grad(L(c), argnums=1), argnums=1)(q, jnp.zeros_like(q)),
    )
    # Bias.
    v["h: bias (shipped)"] = ("bias", lambda c, q, qd, t: ld.bias(c, q, qd))
    v["h: inverse_dynamics(q, qd, 0)"] = (
        "bias",
        lambda c, q, qd, t: ld.inverse_dynamics(c, q, qd, jnp.zeros_like(qd)),
    )
    v["h: coriolis_matrix @ qd + gravity (Christoffel)"] = (
        "bias",
        lambda c, q, qd, t: christoffel_bias(c, q, qd),
    )
    # Forward dynamics.
    v["fd: forward_dynamics (shipped)"] = (
        "forward_dynamics",
        lambda c, q, qd, t: ld.forward_dynamics(c, q, qd, t),
    )
    v["fd: linearize + jax.scipy cho_solve"] = (
        "forward_dynamics",
        lambda c, q, qd, t: cho(*_sub(linearized(c, q, qd), t)),
    )
    v["fd: linearize + jnp.linalg.solve (LU)"] = (
        "forward_dynamics",
        lambda c, q, qd, t: jnp.linalg.solve(*_sub(linearized(c, q, qd), t)),
    )
    v["fd: mass_matrix + bias + cholesky_solve (two passes)"] = (
        "forward_dynamics",
        lambda c, q, qd, t: ld.cholesky_solve(ld.mass_matrix(c, q), t - ld.bias(c, q, qd)),
    )
    v["fd: mass_matrix + bias + jax.scipy cho_solve"] = (
        "forward_dynamics",
        lambda c, q, qd, t: cho(ld.mass_matrix(c, q), t - ld.bias(c, q, qd)),
    )
    v["fd naive: hessian M + Christoffel h + jnp.linalg.solve"] = (
        "forward_dynamics",
        lambda c, q, qd, t: jnp.linalg.solve(hessian_M(c, q), t - christoffel_bias(c, q, qd)),
    )
    return v


def _sub(Mh, tau):
    M, h = Mh
    return M, tau - h


def _solver_variants():
    """name -> fn(M, b): the linear solve alone, on precomputed mass matrices."""
    import jax.numpy as jnp
    import jax.scipy.linalg as jsl

    from lagrax import dynamics as ld

    return {
        "solve only: cholesky_solve (unrolled)": ld.cholesky_solve,
        "solve only: jax.scipy cho_factor + cho_solve": lambda M, b: jsl.cho_solve(
            jsl.cho_factor(M, lower=True), b
        ),
        "solve only: jnp.linalg.solve (LU)": jnp.linalg.solve,
    }


def worker_variants(dtype: str, systems, batch: int, min_time: float, repeats: int):
    jax = _setup_jax(dtype)
    import jax.numpy as jnp
    import numpy as np

    from lagrax import dynamics as ld

    jdtype = jnp.float32 if dtype == "float32" else jnp.float64
    results = []
    for system in systems:
        chain = _chain(system, jdtype)
        Q, QD, TAU = (jnp.asarray(x, jdtype) for x in _states(chain.n_dof, batch, np.float64))
        reference = {
            "mass_matrix": jax.vmap(ld.mass_matrix, (None, 0))(chain, Q),
            "bias": jax.vmap(ld.bias, (None, 0, 0))(chain, Q, QD),
            "forward_dynamics": jax.vmap(ld.forward_dynamics, (None, 0, 0, 0))(chain, Q, QD, TAU),
        }
        tol = 1e-8 if dtype == "float64" else 1e-2
        jobs = {}
        for name, (quantity, fn) in _variants().items():
            job = _prepare_jax(fn, (chain,), (Q, QD, TAU), batched=True)
            if quantity in reference:  # every variant must compute the same thing
                err = _rel_err(job.f(*job.args), reference[quantity])
                if not err <= tol:
                    raise AssertionError(f"variant {name!r} is off by {err:g} ({dtype})")
            jobs[name] = job
        # The chain closed over as a constant instead of passed as a traced argument: XLA may
        # fold the zeros and ones of screw axes and home poses.
        jobs["fd: forward_dynamics, chain as a jit constant"] = _prepare_jax(
            functools.partial(ld.forward_dynamics, chain), (), (Q, QD, TAU), batched=True
        )
        # The solve alone, on precomputed M and tau - h.
        M, b = reference["mass_matrix"], TAU - reference["bias"]
        for name, solve in _solver_variants().items():
            jobs[name] = _prepare_jax(solve, (), (M, b), batched=True)
        timings = _measure(jobs, min_time=min_time, repeats=repeats)
        for name, job in jobs.items():
            results.append(
                dict(
                    system=system,
                    variant=name,
                    dtype=dtype,
                    us=timings[name]["median"] * 1e6,
                    best_us=timings[name]["best"] * 1e6,
                    first_s=job.first_s,
                    flops=job.flops,
                )
            )
    return {"results": results}


# --------------------------------------------------------------------------------------------
# Driver: spawn one worker per dtype, collect, print, write.
# --------------------------------------------------------------------------------------------


def _run_worker(mode, dtype, args):
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        mode,
        "--dtypes",
        dtype,
        "--systems",
        ",".join(args.systems),
        "--batch",
        str(args.batch),
        "--min-time",
        str(args.min_time),
        "--repeats",
        str(args.repeats),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        raise SystemExit(f"worker {mode}/{dtype} failed ({proc.returncode})")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _commit() -> str:
    """The checked-out commit, and a hash of the local changes to dynamics/ if there are any
    (other engineers may be editing the core while this runs)."""
    root = HERE.parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        diff = subprocess.run(
            ["git", "diff", "HEAD", "--", "dynamics"], cwd=root, capture_output=True, text=True
        ).stdout
    except OSError:
        return "unknown"
    if not diff:
        return rev or "unknown"
    digest = hashlib.sha1(diff.encode()).hexdigest()[:8]
    return f"{rev or 'unknown'} + local changes in dynamics/ (diff sha1 {digest})"


def _machine():
    model = platform.processor() or "unknown CPU"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    import jax
    import mujoco

    try:
        import pinocchio

        pin_version = pinocchio.__version__
    except ImportError:
        pin_version = "not installed"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {
        "commit": _commit(),
        "cpu": model,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "pinocchio": pin_version,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load": load,
    }


def _fmt(x, digits=2):
    if x is None:
        return "-"
    if x >= 100:
        return f"{x:.0f}"
    if x >= 10:
        return f"{x:.1f}"
    return f"{x:.{digits}f}"


def _table(results, dtype, batch, stat="us"):
    """Markdown table of one dtype's results; `stat` is "us" (median) or "best_us"."""
    by = {(r["system"], r["quantity"], r["impl"], r["mode"]): r for r in results}
    head = (
        f"| system | quantity | lagrax 1 call | lagrax vmap {batch} | MJX 1 call | "
        f"MJX vmap {batch} | Pinocchio (f64) | lagrax/Pin (vmap) | lagrax/MJX (vmap) | "
        "lagrax/MJX (1 call) |"
    )
    lines = [head, "|" + "---|" * 10]
    for system in dict.fromkeys(r["system"] for r in results):
        for quantity in QUANTITIES:
            ls = by[(system, quantity, "lagrax", "single")][stat]
            lb = by[(system, quantity, "lagrax", "batch")][stat]
            ms = by[(system, quantity, "mjx", "single")][stat]
            mb = by[(system, quantity, "mjx", "batch")][stat]
            pin = by.get((system, quantity, "pinocchio", "loop"), {}).get(stat)
            lines.append(
                f"| {system} | {quantity} | {_fmt(ls)} | {_fmt(lb, 3)} | {_fmt(ms)} | "
                f"{_fmt(mb, 3)} | {_fmt(pin)} | {_fmt(lb / pin if pin else None)} | "
                f"{_fmt(lb / mb)} | {_fmt(ls / ms)} |"
            )
    return "\n".join(lines)


def _compile_text(results):
    """First-call (trace + compile) seconds and XLA flops per state of the vmapped functions."""
    lines = []
    for system in dict.fromkeys(r["system"] for r in results):
        for impl in ("lagrax", "mjx"):
            parts = [
                f"{r['quantity']} {r['first_s']:.1f} s ({r['flops'] / 1e3:.1f}k flops/state)"
                for r in results
                if r["system"] == system and r["impl"] == impl and r["mode"] == "batch"
            ]
            lines.append(f"- {system}, {impl}: " + ", ".join(parts))
    return "\n".join(lines)


def _variants_table(results, systems):
    lines = []
    for system in systems:
        rows = [r for r in results if r["system"] == system]
        dtypes = list(dict.fromkeys(r["dtype"] for r in rows))
        lines.append(
            f"**{system}**: microseconds per state, vmap over the batch, median (best) of the "
            "interleaved rounds; XLA flops per state; first call (trace + compile) in seconds.\n"
        )
        lines.append(
            "| variant | "
            + " | ".join(f"{d} us | {d} flops | {d} compile s" for d in dtypes)
            + " |"
        )
        lines.append("|---|" + "---|---|---|" * len(dtypes))
        names = list(dict.fromkeys(r["variant"] for r in rows))
        by = {(r["variant"], r["dtype"]): r for r in rows}
        for name in names:
            cells = []
            for d in dtypes:
                r = by.get((name, d))
                if r is None:
                    cells += ["-", "-", "-"]
                    continue
                flops = f"{r['flops']:.0f}" if r["flops"] else "-"
                time_us = f"{_fmt(r['us'], 3)} ({_fmt(r['best_us'], 3)})"
                cells += [time_us, flops, f"{r['first_s']:.1f}"]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _checks_text(checks):
    lines = []
    for dtype, per_system in checks.items():
        for system, errs in per_system.items():
            worst = ", ".join(f"{k} {v:.1e}" for k, v in errs.items())
            lines.append(f"- {system}, {dtype}: {worst}")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", action="store_true", help="time alternative structures")
    parser.add_argument("--write", action="store_true", help="write benchmarks/RESULTS-*.md")
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--dtypes", default="float32,float64")
    parser.add_argument("--systems", default=",".join(SYSTEMS))
    parser.add_argument("--min-time", type=float, default=0.3, help="seconds per timing")
    parser.add_argument("--repeats", type=int, default=9, help="interleaved timing rounds")
    parser.add_argument("--worker", choices=["table", "variants"], help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.systems = [s for s in args.systems.split(",") if s]
    dtypes = [d for d in args.dtypes.split(",") if d]

    if args.worker:
        fn = worker_table if args.worker == "table" else worker_variants
        out = fn(dtypes[0], args.systems, args.batch, args.min_time, args.repeats)
        print(json.dumps(out))
        return

    machine = _machine()
    mode = "variants" if args.variants else "table"
    t0 = time.perf_counter()
    outs = {d: _run_worker(mode, d, args) for d in dtypes}
    elapsed = time.perf_counter() - t0
    machine["load_after"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    header = (
        f"Machine: {machine['cpu']}, {machine['cores']} cores; lagrax {machine['commit']}; "
        f"Python {machine['python']}, "
        f"jax {machine['jax']}, mujoco {machine['mujoco']}, pinocchio {machine['pinocchio']}; "
        f"XLA_FLAGS={machine['xla_flags']}; load average {machine['load']:.1f} before, "
        f"{machine['load_after']:.1f} after; batch {args.batch}; run took {elapsed:.0f} s."
    )
    if mode == "table":
        # Pinocchio runs once (float64, in the float64 worker) and is shown beside every dtype.
        pin = [r for d in dtypes for r in outs[d]["results"] if r["impl"] == "pinocchio"]
        sections = []
        for d in dtypes:
            rows = [r for r in outs[d]["results"] if r["impl"] != "pinocchio"] + pin
            sections += [
                f"### {d}: median per-state time (us)\n\n{_table(rows, d, args.batch)}",
                f"### {d}: best round (us), least inflated by other load\n\n"
                f"{_table(rows, d, args.batch, 'best_us')}",
                f"First call (trace + compile) and XLA flops of the vmapped functions, {d}:\n\n"
                f"{_compile_text(rows)}",
            ]
        checks = _checks_text({d: outs[d]["checks"] for d in dtypes})
        text = (
            f"{header}\n\n" + "\n\n".join(sections) + "\n\nAgreement checked before timing "
            f"(max error relative to the largest entry, first 16 states):\n\n{checks}\n"
        )
    else:
        results = [r for d in dtypes for r in outs[d]["results"]]
        text = f"{header}\n\n{_variants_table(results, args.systems)}"
    print(text)
    if args.write:
        _write(mode, text)


_MARK = {
    "table": ("<!-- bench_dynamics table: begin -->", "<!-- bench_dynamics table: end -->"),
    "variants": (
        "<!-- bench_dynamics variants: begin -->",
        "<!-- bench_dynamics variants: end -->",
    ),
}


def _write(mode, text):
    """Replace this mode's section of RESULTS-dynamics.md (between its markers), keeping the
    rest of the file (notes written by hand, the other mode's section)."""
    path = HERE / "RESULTS-dynamics.md"
    begin, end = _MARK[mode]
    block = f"{begin}\n{text.rstrip()}\n{end}"
    old = path.read_text() if path.exists() else "# Dynamics benchmark results\n"
    if begin in old and end in old:
        new = old[: old.index(begin)] + block + old[old.index(end) + len(end) :]
    else:
        new = old.rstrip() + "\n\n" + block + "\n"
    path.write_text(new)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
