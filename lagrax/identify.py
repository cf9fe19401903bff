"""`lagrax identify`: identify an arm's inertial parameters from data, with held-out errors.

The bare command plays the real robot with MuJoCo MJX: the shipped planar_3link arm carrying a
hidden 0.5 kg payload (at the last link's frame origin; `--payload-at 0.3,0,0` puts it at the
tip) tracks a seeded Fourier excitation under a PD loop for 2 s at 1 kHz; lagrax identifies it
from the nominal (payload-free) model by least squares on the base parameters and by the
physically consistent log-Cholesky fit, and checks both on a second, held-out excitation
(about 25 s on a 2-core CPU, most of it compiling):

    lagrax identify --payload-at 0.3,0,0
    lagrax identify --system two_link --payload 1.0 --noise 1e-3 --method both
    lagrax identify data.npz --system planar_3link --method consistent

Data: a `.npz` file (`lagrax.optimize.load_dataset`: q, qd, qdd, tau, or q and tau with t;
the last `--holdout` fraction of its samples is held out), or `--simulate` (the default when no
file is given) from a shipped model or an MJCF path with a payload (`--payload KG`), optional
position noise (`--noise RAD`, then qd and qdd by a Savitzky-Golay filter, as a real robot
measures only q), optional hidden joint friction (`--viscous`, `--coulomb`: the plant's, to be
found with `--friction`; MuJoCo has no Coulomb friction, so `--coulomb` needs `--source
lagrax`), with `--source mjx` (MJX's rollout, the default) or `--source lagrax`
(exact inverse dynamics along the excitation).

Outputs in `--out DIR`, each written atomically (a temporary file, then `os.replace`):
`parameters.json` (per method: the fitted parameters per link, the base parameters, each
parameter's identifiability status and each link's physical-consistency flag; the truth when
simulated), `errors.csv` (per method and joint: held-out torque nMSE, and the base parameters'
error against the truth when known) and `fit.png` (measured and predicted held-out torques).
Bad options print one line and exit with status 2.
"""

import argparse
import csv
import io
import json
import math
import os
import pathlib
import sys
import time

import numpy as np

from lagrax import _options
from lagrax._options import UsageError, per_joint, system

_METHODS = ("ls", "consistent", "both")
_LABELS = {"ls": "least squares", "consistent": "consistent fit"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `lagrax identify`."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _EPILOG
    parser.add_argument(
        "data", nargs="?", help=".npz dataset (q, qd, qdd, tau, or q, tau and t); omit to simulate"
    )
    g = parser.add_argument_group("model")
    g.add_argument(
        "--system",
        default="planar_3link",
        help="the nominal model: a shipped model (two_link, planar_3link, arm6), two-link (the "
        "lecture's arm) or an MJCF path (default: planar_3link)",
    )
    g.add_argument("--friction", action="store_true", help="identify viscous and Coulomb friction")
    g = parser.add_argument_group("simulated data (--simulate)")
    g.add_argument(
        "--simulate", action="store_true", help="simulate the data (the default with no file)"
    )
    g.add_argument("--source", choices=("mjx", "lagrax"), default="mjx", help="(default mjx)")
    g.add_argument("--payload", type=float, default=0.5, help="hidden payload, kg (default 0.5)")
    g.add_argument(
        "--payload-at",
        help="payload position X,Y,Z in the last link's frame, m (default its origin: the tip "
        "of the two-link arm, the last joint of planar_3link)",
    )
    g.add_argument(
        "--viscous",
        help="hidden viscous joint friction of the plant, N m s/rad (one value or one per joint; "
        "MJX: joint damping)",
    )
    g.add_argument(
        "--coulomb",
        help="hidden Coulomb joint friction of the plant, N m (one value or one per joint; "
        "needs --source lagrax)",
    )
    g.add_argument(
        "--noise", type=float, default=0.0, help="position noise std, rad (default 0: exact)"
    )
    g.add_argument("--duration", type=float, default=2.0, help="record length, s (default 2)")
    g.add_argument("--dt", type=float, default=1e-3, help="sample interval, s (default 0.001)")
    g.add_argument("--frequency", type=float, default=0.5, help="excitation base frequency, Hz")
    g.add_argument("--amplitude", type=float, default=1.0, help="excitation swing per joint, rad")
    g.add_argument("--kp", type=float, default=50.0, help="MJX tracking loop kp (default 50)")
    g.add_argument("--kd", type=float, default=5.0, help="MJX tracking loop kd (default 5)")
    _options.add(g, "seed", help="seed of the excitation and noise")
    g = parser.add_argument_group("identification")
    g.add_argument("--method", choices=_METHODS, default="both", help="(default both)")
    g.add_argument("--iters", type=int, default=200, help="consistent-fit L-BFGS iterations")
    g.add_argument("--subsample", type=int, default=4, help="fit on every k-th sample (default 4)")
    g.add_argument(
        "--holdout", type=float, default=0.25, help="held-out fraction of a data file (0.25)"
    )
    g.add_argument("--window", type=int, default=101, help="Savitzky-Golay window with --noise")
    _options.add_output(parser.add_argument_group("output"), command="identify", plots="fit.png")


_EPILOG = """\
examples:
  lagrax identify --payload-at 0.3,0,0
  lagrax identify --system two_link --payload 1.0 --noise 1e-3
  lagrax identify --source lagrax --duration 4 --method consistent --iters 500
  lagrax identify recorded.npz --system arm6 --holdout 0.2
"""


def _check(args) -> None:
    positive = {"--duration": args.duration, "--dt": args.dt, "--frequency": args.frequency}
    positive |= {"--amplitude": args.amplitude}
    for name, value in positive.items():
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"{name} must be a positive number, got {value}")
    if not (math.isfinite(args.payload) and args.payload >= 0):
        raise UsageError(f"--payload must be >= 0 kg, got {args.payload}")
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise UsageError(f"--noise must be >= 0 rad, got {args.noise}")
    if args.kp < 0 or args.kd < 0:
        raise UsageError(f"--kp and --kd must be >= 0, got {args.kp} and {args.kd}")
    if args.iters < 1:
        raise UsageError(f"--iters must be >= 1, got {args.iters}")
    if args.subsample < 1:
        raise UsageError(f"--subsample must be >= 1, got {args.subsample}")
    if not 0 < args.holdout < 1:
        raise UsageError(f"--holdout must be a fraction between 0 and 1, got {args.holdout}")
    if args.window < 5 or args.window % 2 == 0:
        raise UsageError(f"--window must be an odd number >= 5, got {args.window}")
    _payload_offset(args)
    if args.data is not None and args.simulate:
        raise UsageError("give a data file or --simulate, not both")
    if args.data is not None and not pathlib.Path(args.data).is_file():
        raise UsageError(f"no such data file {args.data!r}")
    steps = int(round(args.duration / args.dt))
    need = max(4 * args.subsample, args.window + 10 if args.noise > 0 else 0)
    if args.data is None and steps < need:
        raise UsageError(
            f"--duration {args.duration} s at --dt {args.dt} s gives {steps} samples; need at "
            f"least {need}"
        )


def _payload_offset(args) -> np.ndarray:
    """--payload-at: the hidden payload's position (3,) in the last link's frame."""
    return per_joint(args.payload_at, "--payload-at", 3, np.zeros(3), what="X,Y,Z")


def run(args) -> int:
    """Run `lagrax identify`; 0 on success, 2 on a bad option (one line on stderr)."""
    return _options.run("identify", _run, args)


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------


def _simulated(args, nominal, true, stage):
    """(train, held-out) datasets from the true plant along two seeded excitations."""
    import jax

    from lagrax import optimize as opt
    from lagrax.dynamics import mjx_model

    n = nominal.n_dof
    excitations = [
        opt.exciting_trajectory(
            n, seed=args.seed + k, frequency=args.frequency, amplitude=args.amplitude
        )
        for k in (0, 1000)
    ]
    if args.source == "mjx":
        stage("MJX rollouts")
        try:
            _, m = mjx_model(true)
        except Exception as e:  # MuJoCo refuses some MJCF: report, do not trace back
            raise UsageError(f"--system {args.system}: MJX cannot load the model: {e}") from None
    out = []
    for k, ex in enumerate(excitations):
        if args.source == "mjx":
            try:
                ds, roll = opt.from_mjx(
                    m, ex, duration=args.duration, dt=args.dt, kp=args.kp, kd=args.kd
                )
            except ValueError as e:
                raise UsageError(str(e)) from None
            q, tau = roll.q[:-1], ds.tau
        else:
            ds = opt.from_inverse_dynamics(true, ex, duration=args.duration, dt=args.dt)
            q, tau = ds.q, ds.tau
        if args.noise > 0:
            key = jax.random.fold_in(jax.random.key(args.seed), k)
            q = q + args.noise * jax.random.normal(key, q.shape, q.dtype)
            ds = opt.from_trajectory(q, tau, dt=args.dt, window=args.window, order=3)
        out.append(ds)
    return out


def _from_file(args, nominal):
    from lagrax import optimize as opt

    try:
        ds = opt.load_dataset(args.data, dt=None, window=args.window)
    except (ValueError, OSError, KeyError) as e:
        raise UsageError(f"{args.data}: {e}") from None
    if ds.n_dof != nominal.n_dof:
        raise UsageError(
            f"{args.data} has {ds.n_dof} joints but --system {args.system} has {nominal.n_dof}"
        )
    split = int(round(ds.n_samples * (1 - args.holdout)))
    if split < 4 or ds.n_samples - split < 2:
        raise UsageError(f"{args.data}: {ds.n_samples} samples are too few to hold some out")
    return ds[:split], ds[split:]


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def _run(args) -> int:
    _check(args)
    _options.compilation_cache(args.cache_dir)
    import jax

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from lagrax import optimize as opt
    from lagrax.dynamics import Chain, with_payload

    nominal, system_name = system(args.system, jnp.float64)
    if not isinstance(nominal, Chain):
        raise UsageError(f"--system {args.system}: identification needs a serial chain model")
    n = nominal.n_dof
    simulated = args.data is None
    methods = ("ls", "consistent") if args.method == "both" else (args.method,)

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        total = 3 + len(methods)
        bar = tqdm(total=total, desc="lagrax identify", unit="stage", file=sys.stderr)

    def stage(text):
        if bar is not None:
            bar.set_postfix_str(text)

    def done():
        if bar is not None:
            bar.update(1)

    start = time.perf_counter()
    timings = {}
    try:
        t0 = time.perf_counter()
        true = None
        if simulated:
            offset = _payload_offset(args)
            true = with_payload(nominal, args.payload, jnp.asarray(offset, jnp.float64))
            true = _with_hidden_friction(args, true)
            train, held = _simulated(args, nominal, true, stage)
        else:
            stage("reading data")
            train, held = _from_file(args, nominal)
        timings["data"] = time.perf_counter() - t0
        done()
        fit_ds = train[:: args.subsample]
        t0 = time.perf_counter()
        stage("regressor")
        W = np.asarray(opt.stacked_regressor(nominal, fit_ds, friction=args.friction))
        timings["regressor"] = time.perf_counter() - t0
        done()
        results = {}
        t0 = time.perf_counter()
        stage("least squares")
        # The directions the data leave free are taken from the nominal model (not from 0, which
        # would put zero masses on links whose mass the torques never see).
        prior = np.asarray(opt.inertial_parameters(nominal, friction=args.friction))
        ls = opt.least_squares(nominal, fit_ds, friction=args.friction, W=W, prior=prior)
        timings["least_squares"] = time.perf_counter() - t0
        ident = ls.identifiability
        if "ls" in methods:
            results["ls"] = ls.pi
            done()
        if "consistent" in methods:
            t0 = time.perf_counter()
            stage("consistent fit")
            fit = opt.fit_consistent(nominal, fit_ds, friction=args.friction, steps=args.iters, W=W)
            results["consistent"] = fit.pi
            timings["consistent"] = time.perf_counter() - t0
            done()
        t0 = time.perf_counter()
        stage("held-out torques")
        W_held = np.asarray(opt.stacked_regressor(nominal, held, friction=args.friction))
        tau_held = np.asarray(held.tau)
        predictions = {  # Y pi, plus the nominal's own (known) friction unless identified
            k: np.asarray(opt.predict_torque(nominal, pi, held, friction=args.friction, W=W_held))
            for k, pi in results.items()
        }
        nmse = {k: np.asarray(opt.torque_nmse(p, tau_held)) for k, p in predictions.items()}
        timings["evaluate"] = time.perf_counter() - t0
        done()
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - start

    # Parameter errors against the truth: only base parameters are fixed by the data
    names = list(nominal.names)
    pi_true = None
    if true is not None:
        pi_true = np.asarray(opt.inertial_parameters(true, friction=args.friction))
    K = ident.base
    base_error = {}
    if pi_true is not None:
        b_true = K @ pi_true
        for k, pi in results.items():
            base_error[k] = float(np.max(np.abs(K @ pi - b_true)) / np.max(np.abs(b_true)))
    physical = {k: opt.is_physical(pi, n).tolist() for k, pi in results.items()}

    summary = _summary(
        args, system_name, nominal, ident, results, physical, nmse, base_error, pi_true
    )
    summary.update(
        samples={"train": train.n_samples, "fit": fit_ds.n_samples, "held_out": held.n_samples},
        timing={"seconds": elapsed, "stages": timings, "note": "includes compilation"},
        device=str(jax.devices()[0]),
    )
    out = pathlib.Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out: cannot create {str(out)!r}: {e}") from None
    _write_text(out / "parameters.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    _write_text(out / "errors.csv", _errors_csv(results, nmse, base_error, names))
    written = ["parameters.json", "errors.csv"]
    if not args.no_plot:
        dt = args.dt if simulated else 1.0
        _plot(out / "fit.png", tau_held, predictions, names, system_name, dt, simulated)
        written.append("fit.png")
    if not args.quiet:
        _print_table(summary, names, elapsed)
        print(f"wrote {', '.join(str(out / w) for w in written)}")
    return 0


def _with_hidden_friction(args, true):
    """The simulated plant with `--viscous` / `--coulomb` friction (none by default)."""
    from lagrax.dynamics import with_friction

    n = true.n_dof
    viscous = per_joint(args.viscous, "--viscous", n)
    coulomb = per_joint(args.coulomb, "--coulomb", n)
    for option, values in (("--viscous", viscous), ("--coulomb", coulomb)):
        if values is not None and not (np.all(np.isfinite(values)) and np.all(values >= 0)):
            raise UsageError(f"{option} must be finite and >= 0, got {values.tolist()}")
    if coulomb is not None and np.any(coulomb > 0) and args.source == "mjx":
        raise UsageError(
            "--coulomb needs --source lagrax: MuJoCo has no Coulomb joint friction (its "
            "frictionloss is a sticking constraint)"
        )
    if viscous is None and coulomb is None:
        return true
    return with_friction(true, viscous=viscous, coulomb=coulomb)


def _per_link(pi, names, friction: bool):
    from lagrax.optimize import LINK_PARAMETERS

    n = len(names)
    links = {}
    for i, name in enumerate(names):
        values = dict(zip(LINK_PARAMETERS, pi[10 * i : 10 * i + 10].tolist(), strict=True))
        if friction:
            values.update(fv=float(pi[10 * n + i]), fc=float(pi[11 * n + i]))
        links[name] = values
    return links


def _summary(args, system_name, nominal, ident, results, physical, nmse, base_error, pi_true):
    names = list(nominal.names)
    base_names = ident.base_names()
    K = ident.base
    import lagrax

    config = {k: v for k, v in vars(args).items() if k != "func"}
    config.update(system_resolved=system_name, n_dof=nominal.n_dof, joint_names=names)
    summary = {
        "config": config,
        "parameter_order": "per link: m, m c (x, y, z), I about the link frame origin "
        "(xx, xy, xz, yy, yz, zz); kg, kg m, kg m^2",
        "identifiability": {
            "rank": ident.rank,
            "n_parameters": len(ident.names),
            "status": dict(zip(ident.names, ident.status, strict=True)),
            "base_parameters": list(base_names),
        },
        "methods": {},
        "versions": {"lagrax": lagrax.__version__},
    }
    for k, pi in results.items():
        entry = {
            "label": _LABELS[k],
            "links": _per_link(pi, names, args.friction),
            "base": dict(zip(base_names, (K @ pi).tolist(), strict=True)),
            "physical": dict(zip(names, physical[k], strict=True)),
            "held_out_nmse": dict(zip(names, nmse[k].tolist(), strict=True)),
        }
        if k in base_error:
            entry["base_relative_error"] = base_error[k]
        summary["methods"][k] = entry
    if pi_true is not None:
        summary["truth"] = {
            "payload_kg": args.payload,
            "payload_at_m": _payload_offset(args).tolist(),
            "links": _per_link(pi_true, names, args.friction),
            "base": dict(zip(base_names, (K @ pi_true).tolist(), strict=True)),
        }
    return summary


# --------------------------------------------------------------------------------------------
# Files (atomic: a temporary file in the same folder, then os.replace)
# --------------------------------------------------------------------------------------------


def _write_text(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _errors_csv(results, nmse, base_error, names) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "joint", "held_out_torque_nmse", "base_parameter_relative_error"])
    for k in results:
        err = f"{base_error[k]:.6g}" if k in base_error else ""
        for j, name in enumerate(names):
            w.writerow([k, name, f"{nmse[k][j]:.6g}", err])
    return buf.getvalue()


def _plot(path, tau, predictions, names, system_name, dt, simulated) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(names)
    t = np.arange(tau.shape[0]) * dt
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.9 * n + 0.9), squeeze=False, sharex=True)
    for j, ax in enumerate(axes[:, 0]):
        ax.plot(t, tau[:, j], "k", lw=2.0, alpha=0.35, label="measured")
        for k, p in predictions.items():
            ax.plot(t, p[:, j], lw=1.0, ls="--" if k == "consistent" else "-", label=_LABELS[k])
        ax.set_ylabel(f"tau {names[j]} [N m]")
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]" if simulated else "sample")
    fig.suptitle(f"lagrax identify: {system_name}, held-out torques")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=100, format="png")
    os.replace(tmp, path)
    plt.close(fig)


def _print_table(summary, names, elapsed) -> None:
    cfg = summary["config"]
    ident = summary["identifiability"]
    s = summary["samples"]
    source = cfg["data"] or (
        f"{cfg['source']} simulation, payload {cfg['payload']:g} kg, noise {cfg['noise']:g} rad"
    )
    print(
        f"lagrax identify: {cfg['system_resolved']} ({source}); {s['fit']} samples fitted, "
        f"{s['held_out']} held out; rank {ident['rank']} of {ident['n_parameters']} "
        f"parameters; {elapsed:.1f} s incl. compile"
    )
    col = 12
    short = names if max(len(n) for n in names) <= 6 else [f"j{j + 1}" for j in range(len(names))]
    header = f"{'method':<16}" + "".join(f"{'nMSE ' + n:>{col}}" for n in short)
    header += f"{'base err':>{col}}{'physical':>{col}}"
    print(header)
    print("-" * len(header))
    for m in summary["methods"].values():
        cells = "".join(f"{m['held_out_nmse'][n]:>{col}.3g}" for n in names)
        err = m.get("base_relative_error")
        err = "-" if err is None else f"{err:.3g}"
        phys = sum(m["physical"].values())
        print(f"{m['label']:<16}{cells}{err:>{col}}{f'{phys}/{len(names)} links':>{col}}")
    if short is not names:
        print("joints: " + ", ".join(f"{a} = {b}" for a, b in zip(short, names, strict=True)))
    print("(nMSE: held-out torque MSE / variance per joint; base err: max relative error of the")
    print(" base parameters against the truth; physical: links with a positive definite")
    print(" pseudo-inertia)")
