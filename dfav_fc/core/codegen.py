"""Compile CasADi functions to shared objects once and cache them on disk by problem key.

Only small, stage-structured functions are compiled (a stage linearisation mapped over the
horizon), never the expanded NLP: code size stays independent of the horizon and a compile
takes seconds. The cache key is a hash of everything that defines the problem plus the CasADi
version, so a restarted daemon loads the object in milliseconds.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca


def default_cache_dir() -> Path:
    env = os.environ.get("DFAV_CACHE_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dfav"


def problem_hash(key: str) -> str:
    return hashlib.sha256(f"{key}|casadi={ca.__version__}".encode()).hexdigest()[:20]


@dataclass(frozen=True)
class Compiled:
    function: ca.Function
    compiled: bool        # False: fell back to CasADi's virtual machine (no compiler)
    cache_hit: bool
    path: Path | None


def compile_function(fn: ca.Function, key: str, cache_dir: Path | None = None,
                     flags: tuple[str, ...] = ("-O2", "-march=native")) -> Compiled:
    """Return ``fn`` compiled to native code, from the cache when present.

    Writes to a temporary file and renames atomically so concurrent processes (e.g. the
    parallel evaluation) never load a half-written object.
    """
    cache_dir = cache_dir or default_cache_dir()
    name = fn.name()
    so = cache_dir / f"{name}_{problem_hash(key)}.so"
    if so.exists():
        try:
            return Compiled(ca.external(name, str(so)), True, True, so)
        except RuntimeError:
            so.unlink(missing_ok=True)  # corrupt object: rebuild below
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        return Compiled(fn, False, False, None)
    cache_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
        src = Path(tmp) / f"{name}.c"
        gen = ca.CodeGenerator(src.name, {"with_header": False})
        gen.add(fn)
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            gen.generate()
        finally:
            os.chdir(cwd)
        out = Path(tmp) / "out.so"
        res = subprocess.run([cc, *flags, "-fPIC", "-shared", str(src), "-o", str(out), "-lm"],
                             capture_output=True, text=True)
        if res.returncode != 0:
            res = subprocess.run([cc, "-O2", "-fPIC", "-shared", str(src), "-o", str(out),
                                  "-lm"], capture_output=True, text=True)
        if res.returncode != 0:
            return Compiled(fn, False, False, None)
        os.replace(out, so)
    return Compiled(ca.external(name, str(so)), True, False, so)


def compile_dependencies(solver: ca.Function, key: str, cache_dir: Path | None = None,
                         flags: tuple[str, ...] = ("-O2",)) -> Compiled | None:
    """An ``nlpsol``'s functions (objective, constraints and their derivatives, the exact
    Hessian of the Lagrangian) generated to C and compiled into the disk cache; the shared
    object's path for ``ca.nlpsol(name, plugin, path, opts)``. None without a compiler."""
    cache_dir = cache_dir or default_cache_dir()
    name = solver.name()
    so = cache_dir / f"{name}_{problem_hash(key)}.so"
    if so.exists():
        return Compiled(solver, True, True, so)
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        return None
    cache_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            solver.generate_dependencies(f"{name}.c")
        finally:
            os.chdir(cwd)
        out = Path(tmp) / "out.so"
        res = subprocess.run([cc, *flags, "-fPIC", "-shared", str(Path(tmp) / f"{name}.c"),
                              "-o", str(out), "-lm"], capture_output=True, text=True)
        if res.returncode != 0:
            return None
        os.replace(out, so)
    return Compiled(solver, True, False, so)
