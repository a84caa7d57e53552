"""The native HPIPM (BLASFEO built for AVX2 and FMA): installed where the CPU runs it, never
confused with CasADi's copy of the same soname, fetched only as the pinned wheel, and
``qp_solver = "auto"`` falls back to CasADi's HPIPM without it."""

import argparse
import os
import platform
import subprocess
import sys
import zipfile

import pytest

from dfav_fc import hpipm_native
from dfav_fc.core.hpipm_ocp import library, native_status


def _cpu_runs_it() -> bool:
    if platform.machine() != "x86_64":
        return False
    with open("/proc/cpuinfo") as f:
        flags = next((ln.split(":", 1)[1].split() for ln in f if ln.startswith("flags")), [])
    return {"avx2", "fma"} <= set(flags)


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    """A fresh interpreter: which libhpipm.so a process loads first is the point."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, env={**os.environ, **env})


@pytest.mark.skipif(not _cpu_runs_it(), reason="this CPU has no AVX2 and FMA")
def test_the_native_hpipm_is_installed_and_loads_where_the_cpu_runs_it():
    ok, why = native_status()
    assert ok, f"{why} (make venv runs `dfav-fc hpipm install --optional`)"
    lib = library("native")
    assert lib.dfav_legacy and "AVX2" in lib.dfav_target
    assert not library("casadi").dfav_legacy and library("casadi").dfav_target == "generic"


# Load one library, then solve with the other and with the first again: CasADi's HPIPM
# plugin binds its libhpipm.so by soname, which both copies carry.
_BOTH = """
import numpy as np
from dfav_fc.core.hpipm_ocp import library
from dfav_fc.core.mpc import MpcConfig, ProblemOne
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.trim import trim_hover
order = {order!r}
if order[0] == "hpipm-native":
    library("native")
probs = {{q: ProblemOne(MpcConfig(horizon=8, compile=False, qp_solver=q), VehicleParams())
         for q in order}}
tr = trim_hover(VehicleParams())
x0 = np.array(tr.x, float); x0[:3] += (1.0, -0.5, 0.3)
plans = {{}}
for q, p in probs.items():
    r = p.solve(x0, np.tile(tr.x, (9, 1)), np.tile(tr.u, (8, 1)))
    assert r.success and p.qp_fallbacks == 0, (q, r.status)
    plans[q] = r.u_plan
d = float(np.max(np.abs(plans["hpipm"] - plans["hpipm-native"])))
assert d < 2e-3 * float(np.max(np.abs(plans["hpipm"]))), d
print("ok", d)
"""


@pytest.mark.skipif(not _cpu_runs_it(), reason="this CPU has no AVX2 and FMA")
@pytest.mark.parametrize("order", [("hpipm-native", "hpipm"), ("hpipm", "hpipm-native")])
def test_both_hpipm_libraries_serve_one_process_in_either_order(order):
    """Loaded first, the native library once took CasADi's plugin's soname: a segfault."""
    if not native_status()[0]:
        pytest.skip(native_status()[1])
    out = _python(_BOTH.format(order=order))
    assert out.returncode == 0 and out.stdout.startswith("ok"), (out.returncode, out.stderr)


def test_auto_runs_casadis_hpipm_where_the_native_one_is_absent(tmp_path):
    out = _python("""
import numpy as np
from dfav_fc.core.mpc import MpcConfig, ProblemOne, resolve_qp_solver
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.trim import trim_hover
p = ProblemOne(MpcConfig(horizon=8, compile=False), VehicleParams())
tr = trim_hover(VehicleParams())
r = p.solve(np.array(tr.x, float), np.tile(tr.x, (9, 1)), np.tile(tr.u, (8, 1)))
print(p.qp_solver, r.success, '|', p.qp_solver_reason)
""", DFAV_HPIPM_DIR=str(tmp_path))
    assert out.returncode == 0, out.stderr
    solver, success, reason = out.stdout.replace("|", " | ").split(None, 2)
    assert (solver, success) == ("hpipm", "True")
    assert "not installed" in reason and str(tmp_path) in reason


def _args(**kw) -> argparse.Namespace:
    base = {"action": "install", "dest": None, "wheel": None, "optional": False}
    return argparse.Namespace(**{**base, **kw})


def test_the_installer_refuses_a_wheel_that_is_not_the_pinned_one(tmp_path, capsys):
    fake = tmp_path / hpipm_native.WHEEL
    with zipfile.ZipFile(fake, "w") as z:   # the right names, other bytes
        for name in hpipm_native.LIBS:
            z.writestr(hpipm_native._IN_WHEEL + name, b"\x7fELF not a library")
    dest = tmp_path / "lib"
    with pytest.raises(RuntimeError, match="SHA-256"):
        hpipm_native.extract(str(fake), str(dest))
    assert not dest.exists()
    assert hpipm_native.main(_args(dest=str(dest), wheel=str(fake))) == 1
    assert hpipm_native.main(_args(dest=str(dest), wheel=str(fake), optional=True)) == 0
    assert "not installed" in capsys.readouterr().err and not dest.exists()


@pytest.mark.skipif(not _cpu_runs_it(), reason="this CPU has no AVX2 and FMA")
def test_the_installer_fetches_the_pinned_wheel_and_its_libraries_load(tmp_path):
    """The real index, the real wheel: two libraries copied out, and a process told to
    look there runs the native solver."""
    hpipm_native.install(str(tmp_path))
    assert sorted(os.listdir(tmp_path)) == sorted(hpipm_native.LIBS)
    out = _python("from dfav_fc.core.mpc import resolve_qp_solver; "
                  "print(*resolve_qp_solver('auto'), sep='|')", DFAV_HPIPM_DIR=str(tmp_path))
    assert out.returncode == 0, out.stderr
    solver, reason = out.stdout.strip().split("|")
    assert solver == "hpipm-native" and "AVX2" in reason and str(tmp_path) in reason
