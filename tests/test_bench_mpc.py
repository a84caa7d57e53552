"""The MPC benchmark command runs and reports the documented keys (figures, not thresholds)."""

import json
import math
import shutil
import subprocess
import sys

import pytest


def test_bench_mpc_json_has_the_documented_figures():
    """The default solver's figures; the IPOPT references are in ``make bench`` only: the
    compiled reference's first build compiles ~15 MB of generated C (minutes on a busy
    2-core machine), and CI starts from an empty cache. Their equivalence is tested below
    on a small problem."""
    out = subprocess.run([sys.executable, "-m", "dfav_fc.cli", "bench", "mpc", "--json",
                          "--duration", "0.5", "--no-reference", "--no-alternatives"],
                         capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    side = r["default"]
    for key in ("solver", "derivatives", "horizon", "median_ms", "p99_ms", "max_ms", "mae_m"):
        assert key in side
    for key in ("median_ms", "p99_ms", "max_ms", "mae_m"):
        assert math.isfinite(side[key]) and side[key] > 0
    from dfav_fc.core.mpc import resolve_qp_solver

    qp, why = resolve_qp_solver("auto")  # the default: the native HPIPM where it loads
    assert side["horizon"] == 20 and side["solver"] == f"sqp-rti+{qp}"
    assert side["qp_solver_reason"] == why
    assert side["derivatives"] == ("compiled" if shutil.which("gcc") or shutil.which("cc")
                                   else "plain")
    assert not {"reference", "piqp", "daqp"} & set(r) and r["paper_mean_ms"] == 18.62


@pytest.mark.slow
def test_compiled_ipopt_solves_the_same_nlp_as_the_expanded_one():
    """The fair reference (a map of one stage, compiled derivatives) is the same Problem 1
    as the expanded SX NLP: same solution, same iterations, from the same start."""
    import numpy as np

    from dfav_fc.core.mpc import MpcConfig, ProblemOne
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.trim import trim_hover

    params = VehicleParams()
    tr = trim_hover(params)
    x0 = np.array(tr.x, float)
    x0[[0, 1, 2]] += (1.0, -0.5, 0.3)
    xref = np.tile(np.array(tr.x, float), (7, 1))
    uref = np.tile(np.array(tr.u, float), (6, 1))
    sols = {}
    for der in ("compiled", "plain"):
        prob = ProblemOne(MpcConfig(horizon=6, solver="ipopt", ipopt_derivatives=der), params)
        sols[der] = prob.solve(x0, xref, uref)
        assert sols[der].success, sols[der].status
    a, b = sols["compiled"], sols["plain"]
    np.testing.assert_allclose(a.x_plan, b.x_plan, atol=1e-6)
    np.testing.assert_allclose(a.u_plan, b.u_plan, atol=1e-6)
    assert a.iterations == b.iterations
