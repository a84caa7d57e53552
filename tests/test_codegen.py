"""The compile cache: one compile per object, however many processes start on it at once."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest

from dfav_fc.core.codegen import DenseBuffered, find_compiler

# Each process builds the same small function and compiles it into the shared cache. The
# function is big enough (a chain of 200 sines) that gcc takes a noticeable time, so the
# processes overlap.
CHILD = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    import casadi as ca
    from dfav_fc.core.codegen import compile_function
    x = ca.SX.sym("x", 8)
    y = x
    for _ in range(200):
        y = ca.sin(y) + 0.5 * y
    fn = ca.Function("dfav_lock_probe", [x], [y])
    t0 = time.monotonic()
    comp = compile_function(fn, "lock-probe", Path(sys.argv[1]))
    val = float(comp.function(ca.DM.ones(8))[0])
    print(json.dumps({"hit": comp.cache_hit, "compiled": comp.compiled, "value": val}))
""")


@pytest.mark.skipif(find_compiler() is None, reason="no C compiler here")
def test_processes_starting_together_on_a_cold_cache_compile_once(tmp_path):
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(3)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        results.append(json.loads(out))
    assert all(r["compiled"] for r in results)
    # Exactly one of them compiled; the others waited for it and loaded its object.
    assert sorted(r["hit"] for r in results) == [False, True, True]
    assert len({r["value"] for r in results}) == 1
    objects = list(tmp_path.glob("dfav_lock_probe_*.so"))
    assert len(objects) == 1
    assert not [p for p in tmp_path.iterdir() if p.is_dir()]   # no temporary left behind


def test_dense_buffered_gives_the_dm_conversions_matrix_and_wants_one_output():
    """A sparse Jacobian on buffers, scattered dense: the matrix ``np.asarray`` of the
    DM gives, zeros included, call after call (the buffer is reused)."""
    x = ca.SX.sym("x", 4)
    jac = ca.Function("j", [x], [ca.jacobian(ca.vertcat(x[0] * x[1], ca.sin(x[2]), x[3] ** 2),
                                              x)])
    assert jac.sparsity_out(0).nnz() < jac.sparsity_out(0).numel()
    dense = DenseBuffered(jac)
    rng = np.random.default_rng(2)
    for _ in range(3):
        v = rng.normal(size=4)
        assert np.array_equal(dense(v), np.asarray(jac(v)))
    with pytest.raises(ValueError, match="expected 1"):
        DenseBuffered(ca.Function("two", [x], [x, 2 * x]))
