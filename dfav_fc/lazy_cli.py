"""Command lines whose subcommands import their module only when chosen.

``dfav-fc`` and ``dfav-gcs`` share this: ``--help`` stays fast, a one-line status command
does not import CasADi, and a broken optional part cannot stop the others. A subcommand
module has ``add_arguments(parser)`` (or ``add_arguments_<name>``) and ``main(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable


def add_command(sub: argparse._SubParsersAction, name: str, module: str, help_: str,
                load: bool) -> argparse.ArgumentParser:
    """A subparser for ``name``; its arguments only when ``load`` (the command was asked)."""
    p = sub.add_parser(name, help=help_)
    p.set_defaults(_module=module)
    if not load:
        return p
    try:
        mod = importlib.import_module(module)
    except ImportError:
        return p  # not installed in this build; running it reports the error
    add = getattr(mod, f"add_arguments_{name}", None) or getattr(mod, "add_arguments", None)
    if add is not None:
        add(p)
    return p


def wants(argv: list[str], name: str) -> bool:
    """Whether the command line asks for ``name`` (or for the overall help)."""
    first = argv[0] if argv else None
    return first in (name, None, "-h", "--help")


def run(prog: str, build_parser: Callable[[list[str]], argparse.ArgumentParser],
        argv: list[str] | None) -> int:
    """Parse, import the chosen subcommand's module, run its ``main``."""
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    try:
        mod = importlib.import_module(args._module)
    except ImportError as exc:
        print(f"{prog}: {args.cmd} is unavailable: {exc}", file=sys.stderr)
        return 2
    return int(mod.main(args) or 0)
