"""``dfav-fc``: the controller daemon and its tools.

Subcommands live in their own modules and are imported only when used, so ``dfav-fc --help``
stays fast and a broken optional part cannot stop the daemon from starting.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, help); each module has add_arguments(parser) and main(args) -> int
COMMANDS = {
    "run": ("dfav_fc.daemon", "run the controller daemon (vehicle link + ground link)"),
    "learner": ("dfav_fc.learner_process", "run the adaptive-SINDy learner as its own process"),
}
BENCHES = {
    "mpc": ("ground_tools.bench_mpc", "MPC: default solver vs the IPOPT reference"),
    "learner": ("ground_tools.bench_learner", "learner: our STLSQ vs PySINDy, update times"),
    "link": ("ground_tools.bench_link", "MAVLink loopback latency and lockstep speed"),
}


def _add(sub: argparse._SubParsersAction, name: str, module: str, help_: str) -> None:
    p = sub.add_parser(name, help=help_)
    p.set_defaults(_module=module)
    try:
        mod = importlib.import_module(module)
    except ImportError:
        return  # not installed in this build; running it reports the error
    if hasattr(mod, "add_arguments"):
        mod.add_arguments(p)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dfav-fc", description="DFAV flight-control daemon")
    sub = ap.add_subparsers(dest="cmd", required=True)
    wanted = argv[0] if argv else None
    for name, (module, help_) in COMMANDS.items():
        if wanted in (name, None, "-h", "--help"):
            _add(sub, name, module, help_)
        else:
            sub.add_parser(name, help=help_).set_defaults(_module=module)
    bench = sub.add_parser("bench", help="benchmarks (figures, JSON with --json)")
    bsub = bench.add_subparsers(dest="bench", required=True)
    for name, (module, help_) in BENCHES.items():
        if wanted == "bench":
            _add(bsub, name, module, help_)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    try:
        mod = importlib.import_module(args._module)
    except ImportError as exc:
        print(f"dfav-fc: {args.cmd} is unavailable: {exc}", file=sys.stderr)
        return 2
    return int(mod.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
