"""``dfav-gcs``: the ground tools a user types.

Like ``dfav-fc``, every subcommand lives in its own module (``add_arguments(parser)`` and
``main(args) -> int``) and is imported only when used; adding one is one ``COMMANDS`` entry.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, help)
_GCS = "ground_tools.gcs_commands"
COMMANDS = {
    "status": (_GCS, "show the vehicle's state"),
    "arm": (_GCS, "arm the vehicle"),
    "disarm": (_GCS, "disarm the vehicle"),
    "takeoff": (_GCS, "take off (to --alt above home)"),
    "goto": (_GCS, "fly to a local NED position and hold there"),
    "fly": (_GCS, "fly a named trajectory with the MPC's full preview"),
    "land": (_GCS, "land"),
    "view": ("ground_tools.viewer", "live Rerun view of the Zenoh bus, or record it to .rrd"),
    "demo": ("ground_tools.demo", "the whole system on loopback: fly, summarise, record"),
    "eval": ("ground_tools.evaluation", "reproduce the paper's study: Table 2, Figs. 5-9"),
}


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dfav-gcs", description="DFAV ground tools")
    sub = ap.add_subparsers(dest="cmd", required=True)
    wanted = argv[0] if argv else None
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        p.set_defaults(_module=module)
        if wanted not in (name, None, "-h", "--help"):
            continue
        try:
            mod = importlib.import_module(module)
        except ImportError:
            continue  # not available in this build; running it reports the error
        add = getattr(mod, f"add_arguments_{name}", None) or getattr(mod, "add_arguments", None)
        if add is not None:
            add(p)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    try:
        mod = importlib.import_module(args._module)
    except ImportError as exc:
        print(f"dfav-gcs: {args.cmd} is unavailable: {exc}", file=sys.stderr)
        return 2
    return int(mod.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
