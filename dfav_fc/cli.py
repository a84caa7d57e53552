"""``dfav-fc``: the controller daemon and its tools.

Subcommands live in their own modules and are imported only when used, so ``dfav-fc --help``
stays fast and a broken optional part cannot stop the daemon from starting.
"""

from __future__ import annotations

import argparse
import sys

from dfav_fc.lazy_cli import add_command, run, wants

# name -> (module, help); each module has add_arguments(parser) and main(args) -> int
COMMANDS = {
    "run": ("dfav_fc.daemon", "run the controller daemon (vehicle link + ground link)"),
    "learner": ("dfav_fc.learner_process", "run the adaptive-SINDy learner as its own process"),
    "hpipm": ("dfav_fc.hpipm_native", "fetch or check the native HPIPM (BLASFEO for AVX2)"),
}
BENCHES = {
    "mpc": ("ground_tools.bench_mpc", "MPC: default solver vs the IPOPT reference"),
    "learner": ("ground_tools.bench_learner", "learner: our STLSQ vs PySINDy, update times"),
    "link": ("ground_tools.bench_link", "MAVLink loopback latency and lockstep speed"),
    "sim": ("ground_tools.bench_sim", "the simulator's CPU per lockstep control period"),
}


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dfav-fc", description="DFAV flight-control daemon")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, (module, help_) in COMMANDS.items():
        add_command(sub, name, module, help_, wants(argv, name))
    bench = sub.add_parser("bench", help="benchmarks (figures, JSON with --json)")
    bsub = bench.add_subparsers(dest="bench", required=True)
    asked = bool(argv) and argv[0] == "bench"
    for name, (module, help_) in BENCHES.items():
        if asked:
            add_command(bsub, name, module, help_, True)
    return ap


def main(argv: list[str] | None = None) -> int:
    return run("dfav-fc", build_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
