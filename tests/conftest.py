"""Shared test setup: one compiled-artefact cache for the whole run."""

import os
from pathlib import Path

# The MPC compiles its stage-mapped QP data once per problem (~20 s) and caches the shared
# object; every test (and every subprocess they start) uses the same cache directory.
os.environ.setdefault("DFAV_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".dfav_cache"))

# The longest test files (30 s to 2 min each in a serial run, 2026-12-21), started first:
# with a file per worker at a time (make test), one of them left for the end keeps a
# worker busy alone while the other has finished.
LONG_FILES = ("test_readme.py", "test_daemon_integration.py", "test_stack_determinism.py",
              "test_bench_mpc.py", "test_process_faults.py", "test_mavproxy_session.py",
              "test_late_goto_flight.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda it: rank.get(Path(str(it.fspath)).name, len(rank)))
