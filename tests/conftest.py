"""Shared test setup: one compiled-artefact cache for the whole run."""

import os
from pathlib import Path

# The MPC compiles its stage-mapped QP data once per problem (~20 s) and caches the shared
# object; every test (and every subprocess they start) uses the same cache directory.
os.environ.setdefault("DFAV_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".dfav_cache"))
