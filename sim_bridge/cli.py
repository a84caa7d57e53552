"""``dfav-sim``: the virtual vehicle's command line."""

from __future__ import annotations

import argparse
import json
import sys

from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.trim import TrimError, trim_hover, trim_level, trim_level_at_pitch


def _cmd_trim(args: argparse.Namespace) -> int:
    params, limits = VehicleParams(), ActuatorLimits()
    try:
        if args.pitch_deg is not None:
            import math
            tr = trim_level_at_pitch(params, math.radians(args.pitch_deg), limits)
        elif args.speed > 0:
            tr = trim_level(params, args.speed, limits)
        else:
            tr = trim_hover(params, limits)
    except (TrimError, ValueError) as exc:
        print(f"dfav-sim trim: {exc}", file=sys.stderr)
        return 2
    d = tr.as_dict()
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        for k, v in d.items():
            print(f"{k:18s} {v}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dfav-sim", description="DFAV virtual vehicle")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("trim", help="print a trim of the default vehicle")
    t.add_argument("--json", action="store_true", help="machine-readable output")
    t.add_argument("--speed", type=float, default=0.0, help="level-flight speed, m/s (0: hover)")
    t.add_argument("--pitch-deg", type=float, default=None,
                   help="level flight at this pitch (deg); solves for the speed")
    t.set_defaults(func=_cmd_trim)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
