"""Compile CasADi functions to shared objects once and cache them on disk by problem key.

Only small, stage-structured functions are compiled (a stage linearisation mapped over the
horizon), never the expanded NLP: code size stays independent of the horizon and a compile
takes seconds. The cache key is a hash of everything that defines the problem, the CasADi
version, the compiler flags and, for ``-march=native``, the CPU (model and instruction-set
flags), so a restarted daemon loads the object in milliseconds and a cache moved to another
CPU (a Docker image) compiles anew instead of dying with an illegal instruction.

``DFAV_MARCH`` picks the target: ``native`` (default: this CPU), ``portable`` (no ``-march``:
the compiler's default for the architecture, what the Docker image uses) or any gcc
``-march`` value. Without a C compiler (``$CC``, ``gcc`` or ``cc``) nothing is compiled and
the function runs on CasADi's virtual machine, several times slower (``Compiled.reason``).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np


def default_cache_dir() -> Path:
    env = os.environ.get("DFAV_CACHE_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dfav"


def problem_hash(key: str) -> str:
    return hashlib.sha256(f"{key}|casadi={ca.__version__}".encode()).hexdigest()[:20]


def default_flags() -> tuple[str, ...]:
    """Compiler flags from ``DFAV_MARCH`` (module docstring)."""
    march = os.environ.get("DFAV_MARCH", "native").strip() or "native"
    return ("-O2",) if march == "portable" else ("-O2", f"-march={march}")


def cpu_fingerprint() -> str:
    """The CPU a ``-march=native`` object was built for: model name and ISA flags."""
    import platform

    model = flags = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                k, _, v = line.partition(":")
                k = k.strip().lower()
                if k in ("model name", "cpu model") and not model:
                    model = v.strip()
                elif k in ("flags", "features") and not flags:
                    flags = " ".join(sorted(v.split()))
                if model and flags:
                    break
    except OSError:
        pass
    return f"{platform.machine()}|{model or platform.processor()}|{flags}"


def find_compiler() -> str | None:
    """The C compiler compile_function would use, or None."""
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


@dataclass(frozen=True)
class Compiled:
    function: ca.Function
    compiled: bool        # False: fell back to CasADi's virtual machine (see reason)
    cache_hit: bool
    path: Path | None
    reason: str = ""      # why not compiled ("" when compiled)


def compile_function(fn: ca.Function, key: str, cache_dir: Path | None = None,
                     flags: tuple[str, ...] | None = None) -> Compiled:
    """Return ``fn`` compiled to native code, from the cache when present.

    Writes to a temporary file and renames atomically so concurrent processes (e.g. the
    parallel evaluation) never load a half-written object.
    """
    flags = default_flags() if flags is None else tuple(flags)
    cache_dir = cache_dir or default_cache_dir()
    name = fn.name()
    target = "|".join(flags)
    if any(f == "-march=native" for f in flags):
        target += "|" + cpu_fingerprint()
    so = cache_dir / f"{name}_{problem_hash(key + '|' + target)}.so"
    if so.exists():
        try:
            return Compiled(ca.external(name, str(so)), True, True, so)
        except RuntimeError:
            so.unlink(missing_ok=True)  # corrupt object: rebuild below
    cc = find_compiler()
    if cc is None:
        return Compiled(fn, False, False, None,
                        f"no C compiler found (CC={os.environ.get('CC', '')!r}, gcc, cc)")

    def source() -> str:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(fn)
        gen.generate()
        return f"{name}.c"

    hit, err = _build_once(so, cc, flags, source)
    if err:
        return Compiled(fn, False, False, None, err)
    return Compiled(ca.external(name, str(so)), True, hit, so)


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
    cc = find_compiler()
    if cc is None:
        return None

    def source() -> str:
        solver.generate_dependencies(f"{name}.c")
        return f"{name}.c"

    hit, err = _build_once(so, cc, flags, source)
    return None if err else Compiled(solver, True, hit, so)


@contextlib.contextmanager
def _compile_lock(so: Path):
    """One compile per object across processes: a fleet's daemons, or a test run's workers,
    starting on a cold cache all wait for the first one instead of each compiling the same
    object on the same cores. An advisory lock: it dies with its holder."""
    with open(so.with_name(so.name + ".lock"), "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _build_once(so: Path, cc: str, flags: tuple[str, ...],
                write_source: Callable[[], str]) -> tuple[bool, str]:
    """Build ``so`` unless another process did while this one waited for the lock;
    (cache hit, error: "" when the object is there).

    ``write_source`` writes the C file into the current directory (a temporary one beside
    the cache) and returns its name. The object is compiled there and renamed into place
    atomically, so no process ever loads a half-written one; a failure with ``flags`` is
    retried once with plain ``-O2``."""
    so.parent.mkdir(parents=True, exist_ok=True)
    with _compile_lock(so):
        if so.exists():
            return True, ""
        with tempfile.TemporaryDirectory(dir=so.parent) as tmp:
            cwd = os.getcwd()
            try:
                os.chdir(tmp)
                src = Path(tmp) / write_source()
            finally:
                os.chdir(cwd)
            out = Path(tmp) / "out.so"
            res = None
            for fl in dict.fromkeys((tuple(flags), ("-O2",))):
                res = subprocess.run([cc, *fl, "-fPIC", "-shared", str(src), "-o", str(out),
                                      "-lm"], capture_output=True, text=True)
                if res.returncode == 0:
                    os.replace(out, so)
                    return False, ""
            return False, f"{cc} failed: {res.stderr.strip().splitlines()[-1:]}"


class BufferedFunction:
    """Call a CasADi function on preallocated numpy buffers (``Function.buffer``).

    Why: converting a dense 300 x 100 DM result to numpy costs milliseconds through the
    SWIG layer, more than the compiled function itself. Here the function writes straight
    into arrays that live as long as this object. Every output must be dense, unless
    ``sparse_ok``: a sparse output is then returned as its nonzeros (column-compressed
    order, as ``fn.sparsity_out(i)`` describes them). The returned arrays are reused by the
    next call: copy what must outlive it."""

    def __init__(self, fn: ca.Function, sparse_ok: bool = False) -> None:
        for i in range(fn.n_out()):
            sp = fn.sparsity_out(i)
            if sp.nnz() != sp.numel() and not sparse_ok:
                raise ValueError(f"output {fn.name_out(i)} of {fn.name()} is not dense")
        self.fn = fn
        self._buf, self._eval = fn.buffer()
        self._ins = [np.zeros(fn.sparsity_in(i).numel()) for i in range(fn.n_in())]
        self._in_shapes = [fn.sparsity_in(i).shape for i in range(fn.n_in())]
        for i, a in enumerate(self._ins):
            self._buf.set_arg(i, memoryview(a))
        self._outs = [np.zeros(fn.sparsity_out(i).nnz()) for i in range(fn.n_out())]
        for i, a in enumerate(self._outs):
            self._buf.set_res(i, memoryview(a))
        self._views = [a.reshape(fn.sparsity_out(i).shape, order="F")
                       if a.size == fn.sparsity_out(i).numel() else a
                       for i, a in enumerate(self._outs)]

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        if len(args) != len(self._ins):
            raise ValueError(f"{self.fn.name()} takes {len(self._ins)} inputs")
        for dst, shape, a in zip(self._ins, self._in_shapes, args, strict=True):
            a = np.asarray(a, dtype=float)
            if a.size != dst.size:
                raise ValueError(f"{self.fn.name()}: input of size {a.size}, expected "
                                 f"{shape}")
            dst[:] = a.ravel(order="F") if a.ndim > 1 else a
        self._eval()
        return self._views

    @property
    def args(self) -> list[np.ndarray]:
        """The input buffers themselves (flat, column-major). A hot loop writes them in
        place and calls :meth:`evaluate`, which skips ``__call__``'s checks and copies
        (the plant's sub-step: the same evaluation, ~4 us less of a ~20 us call)."""
        return self._ins

    def evaluate(self) -> list[np.ndarray]:
        """Evaluate on the input buffers as they stand (see :attr:`args`)."""
        self._eval()
        return self._views


class DenseBuffered:
    """A one-output function with a sparse result (a Jacobian), on numpy buffers, returned
    dense: its structural nonzeros scattered into a preallocated matrix, zeros elsewhere,
    which is what ``np.asarray`` of the CasADi DM gives, without the DM conversions
    (~0.25 ms a call for the learner's 12 x 12 Jacobian). The returned matrix is reused by
    the next call: copy what must outlive it."""

    def __init__(self, fn: ca.Function) -> None:
        if fn.n_out() != 1:
            raise ValueError(f"{fn.name()} has {fn.n_out()} outputs, expected 1")
        self._buffered = BufferedFunction(fn, sparse_ok=True)
        sp = fn.sparsity_out(0)
        self._rows, self._cols = sp.get_triplet()
        self._dense = np.zeros(sp.shape)

    def __call__(self, *args: np.ndarray) -> np.ndarray:
        nz = self._buffered(*args)[0]
        self._dense[self._rows, self._cols] = nz.ravel(order="F")
        return self._dense
