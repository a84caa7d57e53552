"""``dfav-gcs``: the ground tools a user types.

Like ``dfav-fc``, every subcommand lives in its own module (``add_arguments(parser)`` and
``main(args) -> int``) and is imported only when used; adding one is one ``COMMANDS`` entry.
"""

from __future__ import annotations

import argparse
import sys

from dfav_fc.lazy_cli import add_command, run, wants

# name -> (module, help)
_GCS = "ground_tools.gcs_commands"
COMMANDS = {
    "status": (_GCS, "show the vehicle's state (--watch: live view at 2 Hz)"),
    "arm": (_GCS, "arm the vehicle"),
    "disarm": (_GCS, "disarm the vehicle"),
    "takeoff": (_GCS, "take off (to --alt above home)"),
    "goto": (_GCS, "fly to a local NED position and hold there"),
    "fly": (_GCS, "fly a named trajectory with the MPC's full preview"),
    "land": (_GCS, "land"),
    "params": (_GCS, "list, get or set parameters (with units)"),
    "view": ("ground_tools.viewer", "live Rerun view of the Zenoh bus, or record it to .rrd"),
    "demo": ("ground_tools.demo", "the whole system on loopback: fly, summarise, record"),
    "eval": ("ground_tools.evaluation", "reproduce the paper's study: Table 2, Figs. 5-9"),
    "sweep": ("ground_tools.sweep", "choose controller settings with Ray Tune on training "
              "seeds, re-fly them on held-out seeds"),
}


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dfav-gcs", description="DFAV ground tools")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, (module, help_) in COMMANDS.items():
        add_command(sub, name, module, help_, wants(argv, name))
    return ap


def main(argv: list[str] | None = None) -> int:
    return run("dfav-gcs", build_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
