"""The `lagrax` command line: `lagrax simulate`, `lagrax autotune`.

Each subcommand lives in its own module (`lagrax/simulate.py`, ...) exposing
`add_arguments(parser)` and `run(args) -> int`; this file only dispatches. Bad options exit
with status 2 and a one-line message, never a traceback.
"""

import argparse
import importlib
import sys

from lagrax import __version__
from lagrax._xla_flags import add_cpu_fusion_flag

_COMMANDS = {
    "simulate": "Simulate a batch of controlled arms and write trajectories, metrics and a plot.",
    "autotune": "Tune PID gains by gradient descent and compare with classic rules and MJX.",
    "identify": "Identify an arm's inertial parameters from data or an MJX simulation.",
}


def main(argv: list[str] | None = None) -> int:
    # XLA's old CPU fusion emitters, before JAX starts its backend (lagrax/_xla_flags.py):
    # with the new ones MJX (autotune's and identify's replays and checks) runs 10-100x slower
    # on chains of 5+ bodies, and the gradients of a 6-joint arm's scalar sweep 60-290x slower;
    # `lagrax simulate` ran about as fast either way, end to end (RESULTS-rollout.md, session
    # 14). An XLA_FLAGS that names the flag is left as it is.
    add_cpu_fusion_flag()
    parser = argparse.ArgumentParser(prog="lagrax", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"lagrax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = {}
    for name, help_text in _COMMANDS.items():
        module = importlib.import_module(f"lagrax.{name}")
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        modules[name] = module
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return modules[args.command].run(args)


if __name__ == "__main__":
    sys.exit(main())
