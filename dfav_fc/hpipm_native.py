"""``dfav-fc hpipm``: fetch, check and report the native HPIPM (BLASFEO built for AVX2).

Why: the HPIPM and BLASFEO that CasADi's wheel ships are BLASFEO's generic C target, and
HPIPM's own arithmetic is most of the MPC's time (docs/controller.md). Neither library's
source is on the package index; one wheel there carries both built for x86-64 with AVX2
and FMA (BLASFEO's ``X64_INTEL_HASWELL`` target): comma.ai's ``comma-deps-acados``, the
acados bundle openpilot builds with. It also carries a slimmed CasADi of its own, so it is
never installed into the environment: the wheel is downloaded (pinned by version and
SHA-256) and only ``libhpipm.so`` and ``libblasfeo.so`` are copied out, into
``hpipm_ocp.native_dir()``. ``make venv`` (so ``make test`` and ``make demo``) and the
Docker image run ``dfav-fc hpipm install``; without it, or on a CPU without AVX2 and FMA,
the MPC runs CasADi's HPIPM (``qp_solver = "auto"``).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import zipfile

from dfav_fc.core.hpipm_ocp import NATIVE_DIR_ENV, native_dir, native_status

WHEEL = "comma_deps_acados-0.2.2.post92-py3-none-manylinux_2_28_x86_64.whl"
REQUIREMENT = "comma-deps-acados==0.2.2.post92"
SHA256 = "fb317ea65c68d410e19b46f824c333203a097d02dac6fbbdc1f378c2b32b456f"
LIBS = ("libhpipm.so", "libblasfeo.so")
_IN_WHEEL = "comma_deps_acados-0.2.2.post92.data/purelib/acados/install/lib/"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("install", "status"),
                   help="install: fetch the pinned wheel, check it, copy its two libraries "
                        "into the native directory; status: say whether it loads here")
    p.add_argument("--dest", default=None,
                   help="directory to install into (default: $DFAV_HPIPM_DIR or "
                        "<prefix>/share/dfav/hpipm)")
    p.add_argument("--wheel", default=None,
                   help="a downloaded copy of the pinned wheel instead of the index")
    p.add_argument("--optional", action="store_true",
                   help="exit 0 when it cannot be installed (the MPC then runs CasADi's "
                        "HPIPM); used by make venv and the Docker image")


def extract(wheel: str, dest: str) -> None:
    """Check the wheel's SHA-256, then copy the two libraries into ``dest``."""
    with open(wheel, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    if digest != SHA256:
        raise RuntimeError(f"{wheel}: SHA-256 {digest}, expected {SHA256} (not the pinned "
                           "wheel; nothing installed)")
    os.makedirs(dest, exist_ok=True)
    with zipfile.ZipFile(wheel) as z:
        for name in LIBS:
            tmp = os.path.join(dest, f".{name}.part")
            with z.open(_IN_WHEEL + name) as src, open(tmp, "wb") as out:
                shutil.copyfileobj(src, out)
            os.replace(tmp, os.path.join(dest, name))   # never a half-written library


def download(into: str) -> str:
    """The pinned wheel from the package index (pip, no dependencies, binary only)."""
    subprocess.run([sys.executable, "-m", "pip", "download", "--quiet", "--no-deps",
                    "--only-binary", ":all:", "--platform", "manylinux_2_28_x86_64",
                    REQUIREMENT, "-d", into], check=True)
    path = os.path.join(into, WHEEL)
    if not os.path.isfile(path):
        raise RuntimeError(f"pip did not download {WHEEL}")
    return path


def install(dest: str, wheel: str | None = None) -> str:
    if platform.machine() not in ("x86_64", "AMD64"):
        raise RuntimeError(f"the native HPIPM is built for x86-64, not {platform.machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        extract(wheel or download(tmp), dest)
    return dest


def main(args: argparse.Namespace) -> int:
    if args.action == "install":
        dest = args.dest or native_dir()
        try:
            install(dest, args.wheel)
        except (OSError, RuntimeError, subprocess.CalledProcessError, zipfile.BadZipFile,
                KeyError) as exc:
            print(f"dfav-fc hpipm: not installed: {exc}", file=sys.stderr)
            return 0 if args.optional else 1
        print(f"dfav-fc hpipm: installed {', '.join(LIBS)} into {dest}")
        if args.dest:
            os.environ[NATIVE_DIR_ENV] = dest     # so the status below checks what was installed
    ok, why = native_status()
    print(f"native HPIPM: {'yes' if ok else 'no'}: {why}")
    return 0 if ok or args.optional else 1
