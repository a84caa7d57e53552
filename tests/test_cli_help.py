"""Every command's ``--help`` prints: argparse formats help strings with ``%``, so one
unescaped percent sign in a help text (``80 % of``) crashed ``dfav-sim run --help``."""

import argparse
import contextlib
import io

import pytest

from dfav_fc import cli as fc_cli
from ground_tools import cli as gcs_cli
from sim_bridge import cli as sim_cli


def _subcommands(parser: argparse.ArgumentParser) -> list[str]:
    return [name for a in parser._actions if isinstance(a, argparse._SubParsersAction)
            for name in a.choices]


PARSERS = {"dfav-fc": lambda: fc_cli.build_parser([]),
           "dfav-gcs": lambda: gcs_cli.build_parser([]),
           "dfav-sim": sim_cli.build_parser}
CASES = [(tool, sub) for tool, make in PARSERS.items() for sub in [None, *_subcommands(make())]]


@pytest.mark.parametrize(("tool", "sub"), CASES, ids=[f"{t} {s or ''}" for t, s in CASES])
def test_help_prints(tool, sub):
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as e:
        PARSERS[tool]().parse_args([sub, "--help"] if sub else ["--help"])
    assert e.value.code == 0
    assert "usage:" in out.getvalue()
