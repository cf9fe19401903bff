"""The options lagrax's commands share: declarations, parsing, checks.

One place for what `lagrax simulate` and `lagrax autotune` have in common (the plant, the PID's
drive options, the conditions, the reference, the simulation, the output, the compilation
cache), and the few that `lagrax identify` shares with them, so that they cannot drift apart. A
command declares an option with `add(group, name, **changes)`, where `changes` are the few
argparse settings in which it differs (a default and the help text that states it); parsing
(`per_joint`, `randomize`, `system`, `reference`) and the common checks (`check`) raise
`UsageError`, which `run` reports as one line `lagrax <command>: error: ...` with exit
status 2. Plain Python: nothing here imports JAX before a command runs.
"""

import argparse
import math
import os
import pathlib
import sys
from collections.abc import Callable

import numpy as np


class UsageError(ValueError):
    """A bad option: reported as one line with exit status 2."""


# --------------------------------------------------------------------------------------------
# Declarations
# --------------------------------------------------------------------------------------------

REFERENCES = "step:Q | cubic:Q[:T] | quintic:Q[:T] | minjerk:Q[:T] | sine:A[:F[:C]] | file:PATH"
RANDOMIZE = "payload=LO:HI (kg at the tip), mass=F (link masses x U(1-F, 1+F)), q0=D (+- D rad)"
GAIN_UNITS = {"kp": "N m/rad", "ki": "N m/(rad s)", "kd": "N m s/rad"}


def _seed(text: str) -> int:
    """--seed's type: a non-negative integer (what NumPy's and JAX's generators take)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


_SPECS: dict[str, dict] = {
    "system": dict(
        default="two-link",
        help="two-link (the lecture's arm), a shipped model (two_link, planar_3link, arm6) or an "
        "MJCF/URDF path (default: two-link)",
    ),
    "q0": dict(help="initial position, comma list (one value or n; default 0)"),
    "limit": dict(choices=("clip", "tanh"), default="clip", help="limit shape"),
    "anti-windup": dict(
        choices=("none", "conditional", "back-calculation"),
        default="none",
        help="anti-windup (default none: the lecture's law)",
    ),
    "derivative-filter": dict(type=float, help="derivative filter time constant, s"),
    "velocity": dict(
        choices=("finite-difference", "measured"),
        default="finite-difference",
        help="velocity for the D term (default: the lecture's finite difference)",
    ),
    "noise": dict(type=float),
    "delay": dict(type=int),
    "reference": dict(),
    "batch": dict(type=int),
    "randomize": dict(action="append", default=[], metavar="KEY=SPEC"),
    "seed": dict(type=_seed, default=0),
    "steps": dict(type=int),
    "dt": dict(type=float, default=1e-3, help="control cycle, s (default 0.001)"),
    "substeps": dict(type=int, default=1, help="physics steps per cycle (default 1)"),
    "integrator": dict(choices=("euler", "rk4"), default="euler", help="(default euler)"),
    "unroll": dict(
        type=int,
        default=1,
        help="control cycles per compiled loop iteration: compiles longer, runs faster on a GPU "
        "(default 1)",
    ),
    "precision": dict(choices=("float32", "float64"), default="float64"),
    "sweep": dict(
        choices=("auto", "stacked", "scalar"),
        default="auto",
        help="the chain's Lagrangian sweep in stacked arrays or scalar components: scalar "
        "simulates a 6-joint arm 2-3x faster on a CPU and 2.5x faster on a GPU (its CPU "
        "gradients 2.3x), but compiles 1.3-1.5x (CPU) to 2x (GPU) longer (default auto: "
        "scalar for chains of up to 3 joints, and in lagrax simulate on a CPU for PID runs "
        "of a fixed plant of 10^6 steps (batch x steps) or more, where the plant is compiled "
        "in and scalars compile about as fast)",
    ),
    "out": dict(),
    "cache-dir": dict(
        help="JAX's persistent compilation cache: a later run of the same programs skips most "
        "of their compiling (default $LAGRAX_CACHE_DIR or ~/.cache/lagrax/jax; none: off; an "
        "existing JAX_COMPILATION_CACHE_DIR is kept)"
    ),
    "no-plot": dict(action="store_true"),
    "quiet": dict(action="store_true", help="no progress bar or table"),
}


def add_plant(parser: argparse.ArgumentParser, epilog: str) -> None:
    """A command's help layout (its examples as the epilog) and the plant group: --system,
    --q0."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = epilog
    g = parser.add_argument_group("plant")
    add(g, "system")
    add(g, "q0")


def add(group, name: str, **changes) -> None:
    """Declare the shared option `--name` in an argparse group, with a command's `changes`."""
    group.add_argument(f"--{name}", **{**_SPECS[name], **changes})


def add_reference(group, *, default: str) -> None:
    """--reference, its formats and the command's `default` in the help."""
    add(group, "reference", help=f"{REFERENCES} (default: {default})")


def add_simulation(group, *, steps: int) -> None:
    """--steps (with its default T), --dt, --substeps, --integrator, --precision, --sweep."""
    add(group, "steps", default=steps, help=f"control cycles T (default {steps})")
    for name in ("dt", "substeps", "integrator", "precision", "sweep"):
        add(group, name)


def add_output(group, *, command: str, plots: str) -> None:
    """--out (default runs/<command>), --cache-dir, --no-plot (skipping `plots`), --quiet."""
    add(group, "out", default=f"runs/{command}", help=f"output folder (default runs/{command})")
    add(group, "cache-dir")
    add(group, "no-plot", help=f"skip {plots}")
    add(group, "quiet")


def add_drive(group, *, anti_windup_help: str | None = None) -> None:
    """--limit, --anti-windup, --derivative-filter, --velocity (after a command's gains and
    --torque-limit)."""
    add(group, "limit")
    add(group, "anti-windup", **({} if anti_windup_help is None else {"help": anti_windup_help}))
    add(group, "derivative-filter")
    add(group, "velocity")


# --------------------------------------------------------------------------------------------
# Parsing (plain Python; every error is a UsageError with the option's name)
# --------------------------------------------------------------------------------------------


def floats(text: str, option: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise UsageError(
            f"{option}: expected a comma-separated list of numbers, got {text!r}"
        ) from None
    if not all(math.isfinite(v) for v in values):
        raise UsageError(f"{option}: values must be finite, got {text!r}")
    return values


def per_joint(
    text: str | None, option: str, n: int, default=None, *, what: str = "one per joint"
) -> np.ndarray | None:
    """A comma list of 1 or n numbers (`what` they are) as an (n,) array (`default` if `text`
    is None)."""
    if text is None:
        return default
    values = floats(text, option)
    if len(values) == 1:
        values = values * n
    if len(values) != n:
        raise UsageError(f"{option}: expected 1 or {n} values ({what}), got {len(values)}")
    return np.asarray(values)


RANDOMIZE_KEYS = ("payload", "mass", "q0", "gains")


def randomize(items: list[str]) -> dict[str, tuple[float, ...]]:
    """`--randomize KEY=SPEC[,KEY=SPEC]` (repeatable) as {key: numbers}."""
    specs = {}
    for item in items:
        for part in item.split(","):
            if not part:
                continue
            key, sep, value = part.partition("=")
            if not sep or key not in RANDOMIZE_KEYS:
                raise UsageError(
                    f"--randomize: expected KEY=SPEC with KEY in {', '.join(RANDOMIZE_KEYS)}, "
                    f"got {part!r}"
                )
            try:
                numbers = tuple(float(x) for x in value.split(":"))
            except ValueError:
                raise UsageError(f"--randomize {key}: expected numbers, got {value!r}") from None
            if key == "payload":
                if len(numbers) == 1:
                    numbers = (0.0, numbers[0])
                if len(numbers) != 2 or not 0 <= numbers[0] <= numbers[1]:
                    raise UsageError(
                        f"--randomize payload=LO:HI needs 0 <= LO <= HI (kg), got {value!r}"
                    )
            elif key in ("mass", "gains"):
                if len(numbers) != 1 or not 0 <= numbers[0] < 1:
                    raise UsageError(
                        f"--randomize {key}=F needs one fraction 0 <= F < 1 (e.g. 0.2 for +-20%), "
                        f"got {value!r}"
                    )
            elif len(numbers) != 1 or numbers[0] < 0:
                raise UsageError(f"--randomize q0=D needs one spread D >= 0 (rad), got {value!r}")
            specs[key] = numbers
    return specs


def torque_limit(text: str | None, n: int) -> np.ndarray | None:
    """--torque-limit as an (n,) positive array (None without one)."""
    limit = per_joint(text, "--torque-limit", n)
    if limit is not None and not np.all(limit > 0):
        raise UsageError(f"--torque-limit must be positive, got {text}")
    return limit


def check(args, *, min_steps: int = 1, why_steps: str = "") -> None:
    """The checks of the shared scalar options (those the command has)."""
    if args.batch < 1:
        raise UsageError(f"--batch must be >= 1, got {args.batch}")
    if args.steps < min_steps:
        raise UsageError(f"--steps must be >= {min_steps}{why_steps}, got {args.steps}")
    if not (math.isfinite(args.dt) and args.dt > 0):
        raise UsageError(f"--dt must be a positive number of seconds, got {args.dt}")
    if args.substeps < 1:
        raise UsageError(f"--substeps must be >= 1, got {args.substeps}")
    if getattr(args, "unroll", 1) < 1:
        raise UsageError(f"--unroll must be >= 1, got {args.unroll}")
    if args.derivative_filter is not None and not args.derivative_filter >= 0:
        raise UsageError(f"--derivative-filter must be >= 0 s, got {args.derivative_filter}")
    if args.noise is not None and not (math.isfinite(args.noise) and args.noise >= 0):
        raise UsageError(f"--noise must be >= 0 rad, got {args.noise}")
    if args.delay is not None and args.delay < 0:
        raise UsageError(f"--delay must be >= 0 cycles, got {args.delay}")
    if args.anti_windup != "none" and args.torque_limit in (None, "none"):
        raise UsageError("--anti-windup needs --torque-limit (windup only happens when saturated)")


def pid_options(args, dtype, limit, noise) -> dict:
    """The PID's drive options (`lagrax.control.make_pid` keywords) from the shared options."""
    return dict(
        dt=args.dt,
        dtype=dtype,
        torque_limit=limit,
        limit=args.limit,
        anti_windup=None if args.anti_windup == "none" else args.anti_windup,
        derivative_filter=args.derivative_filter,
        velocity=args.velocity,
        noise_std=noise,
        delay=args.delay if args.delay else None,
    )


def system(name: str, dtype, sweep: str = "auto"):
    """--system, with --sweep as its `sweep_form`: `(system, resolved name)`."""
    from lagrax.dynamics import planar_two_link, with_sweep_form

    if name in ("two-link", "lecture"):
        return with_sweep_form(planar_two_link(dtype=dtype), sweep), "two-link"
    from lagrax.dynamics import mjx as bridge

    if name in bridge.model_names():
        return with_sweep_form(bridge.load_model(name, dtype=dtype), sweep), name
    path = pathlib.Path(name)
    if path.is_file():
        try:
            chain = bridge.from_mjcf(str(path), dtype=dtype)
        except (ValueError, NotImplementedError) as e:
            raise UsageError(f"--system {name}: {e}") from None
        return with_sweep_form(chain, sweep), str(path)
    raise UsageError(
        f"--system: {name!r} is not two-link, a shipped model ({', '.join(bridge.model_names())}) "
        "or an existing MJCF/URDF file"
    )


_FORMATS = {
    "step": "Q",
    "cubic": "Q[:T]",
    "quintic": "Q[:T]",
    "minjerk": "Q[:T]",
    "sine": "A[:F[:C]]",
}
_FIELDS = {"step": 1, "cubic": 2, "quintic": 2, "minjerk": 2, "sine": 3}


def reference(text: str, n: int, horizon: float, dtype):
    """--reference: `(builder taking q0, depends_on_q0, text)`."""
    import jax.numpy as jnp

    from lagrax import control

    kind, _, rest = text.partition(":")
    if kind == "file":
        ref = _file_reference(rest, n, dtype)
        return (lambda q0: ref), False, text
    fields = rest.split(":") if rest else []

    def vec(i, name, default=None):
        if i < len(fields) and fields[i] != "":
            return per_joint(fields[i], f"--reference {kind} {name}", n)
        if default is None:
            raise UsageError(f"--reference {kind}: missing {name} (format {kind}:{_FORMATS[kind]})")
        return default

    def scalar(i, name, default):
        if i < len(fields) and fields[i] != "":
            try:
                value = float(fields[i])
            except ValueError:
                raise UsageError(
                    f"--reference {kind}: {name} must be a number, got {fields[i]!r}"
                ) from None
            if not value > 0:
                raise UsageError(f"--reference {kind}: {name} must be positive, got {value}")
            return value
        return default

    if kind not in _FORMATS:
        raise UsageError(
            f"--reference: unknown kind {kind!r}; use one of "
            + ", ".join(f"{k}:{v}" for k, v in _FORMATS.items())
        )
    if len(fields) > _FIELDS[kind]:
        raise UsageError(
            f"--reference {kind}: too many fields in {text!r} (format {kind}:{_FORMATS[kind]})"
        )
    a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    if kind == "step":
        goal = vec(0, "Q")
        return (lambda q0: control.Step(a(goal))), False, text
    if kind in ("cubic", "quintic", "minjerk"):
        goal, T = vec(0, "Q"), scalar(1, "T", horizon / 2)
        cls = {"cubic": control.Cubic, "quintic": control.Quintic, "minjerk": control.MinimumJerk}[
            kind
        ]
        return (lambda q0: cls(a(q0), a(goal), a(T))), True, text
    amplitude = vec(0, "A")
    frequency = scalar(1, "F", 0.5)
    centre = vec(2, "C", default=None) if len(fields) > 2 and fields[2] else None
    if centre is None:
        return (lambda q0: control.Sinusoid(a(amplitude), a(frequency), a(0.0), a(q0))), True, text
    return (lambda q0: control.Sinusoid(a(amplitude), a(frequency), a(0.0), a(centre))), False, text


def _file_reference(path: str, n: int, dtype):
    import jax.numpy as jnp

    from lagrax import control

    p = pathlib.Path(path)
    if not p.is_file():
        raise UsageError(f"--reference file: no such file {path!r}")
    try:
        if p.suffix == ".npz":
            data = np.load(p)
            t, q = data["t"], data["q"]
            qd = data["qd"] if "qd" in data else None
            qdd = data["qdd"] if "qdd" in data else None
        else:
            table = np.loadtxt(p, delimiter=",", ndmin=2, comments="#")
            t, q, qd, qdd = table[:, 0], table[:, 1:], None, None
    except (OSError, KeyError, ValueError) as e:
        raise UsageError(
            f"--reference file: cannot read {path!r} as .npz (t, q[, qd, qdd]) or CSV "
            f"(t, q1..qn): {e}"
        ) from None
    if q.ndim != 2 or q.shape[1] != n:
        raise UsageError(f"--reference file: q must have {n} columns, got shape {q.shape}")
    try:
        return control.sampled(
            jnp.asarray(t, dtype),
            jnp.asarray(q, dtype),
            None if qd is None else jnp.asarray(qd, dtype),
            None if qdd is None else jnp.asarray(qdd, dtype),
        )
    except ValueError as e:
        raise UsageError(f"--reference file: {e}") from None


# --------------------------------------------------------------------------------------------
# Running a command
# --------------------------------------------------------------------------------------------


def out_dir(text: str) -> pathlib.Path:
    """--out, created (with its parents)."""
    out = pathlib.Path(text)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out: cannot create {str(out)!r}: {e}") from None
    return out


def compilation_cache(option: str | None) -> None:
    """--cache-dir: turn on JAX's persistent compilation cache before anything is compiled.

    The directory is the option's, else $LAGRAX_CACHE_DIR's, else ~/.cache/lagrax/jax; "none"
    (as either) leaves the cache off, and so does a JAX_COMPILATION_CACHE_DIR already set
    (JAX then uses that one). Programs that compile in under half a second are not stored,
    unless JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS says otherwise.
    """
    import jax

    path = option or os.environ.get("LAGRAX_CACHE_DIR") or "~/.cache/lagrax/jax"
    if path == "none" or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    path = os.path.expanduser(path)
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--cache-dir: cannot create {path!r}: {e}") from None
    jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def run(command: str, body: Callable[[argparse.Namespace], int], args) -> int:
    """`body(args)`; a `UsageError` becomes one line on stderr and exit status 2, a Ctrl-C
    that the command did not turn into results of its own one line and status 130."""
    try:
        return body(args)
    except UsageError as e:
        print(f"lagrax {command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lagrax {command}: interrupted", file=sys.stderr)
        return 130
