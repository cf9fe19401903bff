"""What one control cycle compiles to: the while loop of a batched PID rollout, per form.

For each sweep form, product form and way of passing the plant (an argument of the program;
"closed" over in the caller's jit, so that XLA finds it constant once it inlines lagrax's
functions; or "constant": `constant_system=True`, which also folds a scalar sweep's
constants at trace time, `lagrax.dynamics.chain.fold`) it compiles
bench_rollout's closed loop on this machine's backend and reports, for the loop's body after
XLA's optimisation: its instructions, those inside its fusions, its fusions and library
calls (on a GPU each is a kernel launched every cycle, and the GPU loop is bound by
launches), and the instructions that do not depend on the loop's state (work XLA could have
hoisted out of the loop and did not). A plant closed over or constant should give the same
body in either product form with the scalar sweep (`joint_frames` says why); a difference
means its constants were not folded. `--folds` compiles the constant plant with the folding
on, with zeros folded alone, or off (bench_rollout's `--fold`). Nothing is timed.

    python benchmarks/loop_body.py                      # arm6, every combination
    python benchmarks/loop_body.py --models two_link,arm6 --forms scalar --plants constant
    python benchmarks/loop_body.py --forms scalar --products backend --folds on,zeros,off
"""

import argparse
import functools
import re
import sys
from collections import Counter

import bench_rollout as br

# instructions that move or name values rather than compute them
_PLUMBING = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "copy", "reshape"}


def _computations(hlo: str) -> dict[str, list[str]]:
    """{computation name: its instruction lines} of an HLO module's text."""
    computations, current = {}, None
    for line in hlo.splitlines():
        header = re.match(r"^(?:ENTRY )?%(\S+) .*\{$", line)
        if header:
            current = computations.setdefault(header.group(1), [])
        elif current is not None and line.strip().startswith(("%", "ROOT ")):
            current.append(line.strip().removeprefix("ROOT "))
    return computations


def _op(line: str) -> tuple[str, str, str] | None:
    """(name, opcode, operands) of an HLO instruction line."""
    m = re.match(r"%(\S+) = .*? ([a-z][\w\-]*)\((.*)$", line)
    return m.groups() if m else None


def _size(computations: dict[str, list[str]], name: str) -> int:
    """Instructions of a computation that compute, with those of the computations it calls."""
    lines = computations[name]
    own = sum(op is not None and op[1] not in _PLUMBING for op in map(_op, lines))
    calls = [c for x in lines for c in re.findall(r"calls=%([\w.\-]+)", x)]
    return own + sum(_size(computations, c) for c in calls)


def loop_body(hlo: str) -> dict:
    """Counts for the largest while body of a compiled module's HLO text."""
    computations = _computations(hlo)
    bodies = re.findall(r" while\(.*?body=%([\w.\-]+)", hlo)
    if not bodies:
        raise ValueError("the compiled program has no while loop")
    body = max(bodies, key=lambda name: len(computations[name]))
    ops, invariant, state = Counter(), Counter(), set()
    for line in computations[body]:
        if (parsed := _op(line)) is None:
            continue
        name, op, operands = parsed
        ops[op] += 1
        if op == "parameter" or any(x in state for x in re.findall(r"%([\w.\-]+)", operands)):
            state.add(name)
        elif op not in _PLUMBING | {"broadcast", "iota"}:
            invariant[op] += 1
    fused = sum(
        _size(computations, called)
        for line in computations[body]
        for called in re.findall(r"calls=%([\w.\-]+)", line)
    )
    return {
        "instructions": sum(ops.values()),
        "fused instructions": fused,
        "fusions": ops["fusion"],
        "library calls": ops["custom-call"] + ops["dot"],
        "invariant": sum(invariant.values()),
        "invariant kinds": dict(invariant.most_common(4)),
    }


PLANTS = ("argument", "closed", "constant")
FOLDS = ("on", "zeros", "off")


def _compiled_body(chain, pid, ref, q0s, steps: int, plant: str) -> dict:
    """`loop_body` of the jitted `batch_rollout` of bench_rollout's problem, the plant passed
    as `plant` says (`PLANTS`)."""
    import jax

    from lagrax import control

    def rollout(chain, pid, q0s):
        constant = plant == "constant"
        return control.batch_rollout(chain, pid, ref, q0s, steps=steps, constant_system=constant).q

    if plant != "argument":
        lowered = jax.jit(functools.partial(rollout, chain)).lower(pid, q0s)
    else:
        lowered = jax.jit(rollout).lower(chain, pid, q0s)
    return loop_body(lowered.compile().as_text())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default="arm6")
    p.add_argument("--forms", default="stacked,scalar", help="sweep forms")
    p.add_argument("--products", default="backend,einsum,elementwise")
    p.add_argument("--plants", default=",".join(PLANTS), help="of " + ", ".join(PLANTS))
    p.add_argument(
        "--folds",
        default="on",
        help="for the constant plant, comma list of on, zeros, off (bench_rollout's --fold)",
    )
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=10)
    args = p.parse_args(argv)
    for name, given, known in (("--plants", args.plants, PLANTS), ("--folds", args.folds, FOLDS)):
        if unknown := set(given.split(",")) - set(known):
            p.error(f"{name}: unknown {', '.join(sorted(unknown))}; known: {', '.join(known)}")
    import jax

    from lagrax.dynamics import chain as chain_module

    print(f"# {jax.devices()[0].device_kind}, jax {jax.__version__}; B = {args.batch}")
    columns = ["model", "sweep", "products", "plant", "instructions", "inside fusions"]
    columns += ["fusions", "library calls", "not state-dependent"]
    print("| " + " | ".join(columns) + " |")
    print("|---|---|---|---|" + "---:|" * 4 + "---|")
    forms = {"backend": None, "einsum": False, "elementwise": True}
    for model in args.models.split(","):
        for form in args.forms.split(","):
            chain, pid, ref, q0s = br._problem(model, "float32", args.batch, form)
            for products in args.products.split(","):
                chain_module._ELEMENTWISE_PRODUCTS = forms[products]
                runs = [
                    (plant, fold)
                    for plant in args.plants.split(",")
                    for fold in (args.folds.split(",") if plant == "constant" else ["on"])
                ]
                for plant, fold in runs:
                    br.set_fold(fold)
                    jax.clear_caches()  # the product form and the folding are read at trace time
                    c = _compiled_body(chain, pid, ref, q0s, args.steps, plant)
                    kinds = ", ".join(f"{k} {n}" for k, n in c["invariant kinds"].items())
                    label = plant if plant != "constant" else f"constant, fold {fold}"
                    cells = [model, form, products, label, c["instructions"]]
                    cells += [c["fused instructions"], c["fusions"], c["library calls"]]
                    cells += [f"{c['invariant']}" + (f" ({kinds})" if kinds else "")]
                    print("| " + " | ".join(str(x) for x in cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
