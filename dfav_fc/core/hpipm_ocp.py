"""HPIPM through its own C interface: the RTI QP as an OCP QP, its workspace kept.

Why: CasADi's HPIPM conic allocates HPIPM's workspace and re-derives the OCP blocks on
every call, and boxes every variable (352 boxes at +-1e4 on a QP that has 100 real ones).
Here HPIPM is called through ``ctypes``, either the ``libhpipm.so`` CasADi ships (its
BLASFEO the generic C target) or a native one whose BLASFEO is built for AVX2 and FMA
(``library("native")``; ``dfav-fc hpipm install``, ``dfav_fc/hpipm_native.py``):

- dimensions, QP, solution, options and workspace are created once;
- the fixed initial state is eliminated (``nx[0] = 0``), not boxed with equal bounds;
- only the inputs and the slack are boxed, and rows with one side at infinity are masked
  (HPIPM's ``d_mask``), not clipped to a far bound;
- each call scatters the compiled ``dfav_qp_data`` output (CasADi's sparse QP, its
  nonzeros in a fixed pattern) into stage blocks by index maps computed once, and makes
  five library calls (set all, solve, status, iterations, get all).

The QP is the one CasADi's conic solves, with its scaling (the cost halved, as CasADi
passes it) and its options (``speed_abs``, ``mu0``, tolerances), so the tolerances keep
their meaning. ``tests/test_qp_solvers.py`` compares the two on flight QPs.

Layout assumed, checked at construction: stage ``k`` owns its state ``x_k`` and inputs
``u_k`` in ``w``; its rows are the dynamics (``A_k x_k + B_k u_k - x_{k+1}``, a minus
identity on ``x_{k+1}``) and inequality rows on ``x_k, u_k`` only; the Hessian is
block-diagonal by stage.
"""

from __future__ import annotations

import ctypes as ct
import os
import sys
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from dfav_fc.core.sparse_qp import SparseResult

_STATUS = {0: "solved", 1: "hpipm_max_iter", 2: "hpipm_min_step", 3: "hpipm_nan_sol",
           4: "hpipm_inconsistent_eq"}
_MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}
_P = ct.c_void_p
_DPP = ct.POINTER(ct.POINTER(ct.c_double))
_IPP = ct.POINTER(ct.POINTER(ct.c_int))


@dataclass(frozen=True)
class HpipmOptions:
    """HPIPM's interior-point options (the names of ``d_ocp_qp_ipm_arg_set_*``)."""

    mode: str = "speed_abs"
    iter_max: int = 40
    mu0: float = 1e2
    tol_stat: float = 1e-4
    tol_eq: float = 1e-5
    tol_ineq: float = 1e-5
    tol_comp: float = 1e-6
    # Start each solve from the previous one's primal-dual solution (HPIPM's warm_start 2;
    # its multipliers and slacks clipped to >= 0.1). A first solve, and the one after a
    # failure or ``reset``, starts cold. Helps only where successive QPs are smooth.
    warm_start: bool = False

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise ValueError(f"mode must be one of {tuple(_MODES)}, got {self.mode!r}")
        if not 1 <= self.iter_max <= 1000:
            raise ValueError(f"iter_max must be in [1, 1000], got {self.iter_max}")
        for name in ("mu0", "tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")


_lib_cache: dict[str, ct.CDLL] = {}
# Where the native build lives (``dfav-fc hpipm install`` puts it there): a directory
# holding ``libhpipm.so`` and the ``libblasfeo.so`` it links.
NATIVE_DIR_ENV = "DFAV_HPIPM_DIR"


def native_dir() -> str:
    """The native build's directory: ``$DFAV_HPIPM_DIR``, else ``<prefix>/share/dfav/hpipm``."""
    return os.environ.get(NATIVE_DIR_ENV) or os.path.join(sys.prefix, "share", "dfav", "hpipm")


def native_status() -> tuple[bool, str]:
    """Whether the native HPIPM loads and runs on this CPU, and if not, why."""
    try:
        library("native")
    except (OSError, RuntimeError) as exc:
        return False, str(exc)
    return True, f"HPIPM on BLASFEO {_lib_cache['native'].dfav_target} ({native_dir()})"


def library(which: str = "casadi") -> ct.CDLL:
    """An ``libhpipm.so``, its prototypes declared (loaded once per process).

    ``casadi``: the one CasADi ships (its BLASFEO is the generic C target). ``native``: an
    HPIPM on a BLASFEO built for x86-64 with AVX2 and FMA (``native_dir()``); refused with
    a reason when absent or when this CPU lacks what it was built for (it would fault).
    """
    if which in _lib_cache:
        return _lib_cache[which]
    if which == "casadi":
        lib = ct.CDLL(os.path.join(os.path.dirname(ca.__file__), "libhpipm.so"))
        lib.dfav_target = "generic"
    elif which == "native":
        lib = _load_native(native_dir())
    else:
        raise ValueError(f"library must be 'casadi' or 'native', got {which!r}")
    _declare(lib)
    _lib_cache[which] = lib
    return lib


def _load_native(folder: str) -> ct.CDLL:
    paths = [os.path.join(folder, f) for f in ("libblasfeo.so", "libhpipm.so")]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        raise RuntimeError(f"native HPIPM not installed: no {missing[0]} "
                           "(`dfav-fc hpipm install` fetches it)")
    # Both libraries are named libhpipm.so (their soname). CasADi's goes first: the
    # dynamic loader resolves a later DT_NEEDED libhpipm.so (CasADi's HPIPM plugin, the
    # fallback solver, loaded on first use) to the first loaded object of that soname, and
    # the plugin binds the other interface generation: it crashed when the native one came
    # first. Then BLASFEO, by path: the native HPIPM's DT_NEEDED libblasfeo.so resolves to
    # it by soname, never to CasADi's generic one (libblasfeo.so.0); DEEPBIND keeps the
    # native HPIPM's symbols bound to its own.
    library("casadi")
    blasfeo = ct.CDLL(paths[0], mode=os.RTLD_LOCAL)
    features = ct.c_int(0)
    if blasfeo.blasfeo_processor_cpu_features(ct.byref(features)) != 1:
        raise RuntimeError("native HPIPM refused: this CPU lacks the instructions its "
                           f"BLASFEO was built for ({_blasfeo_string(blasfeo)})")
    lib = ct.CDLL(paths[1], mode=os.RTLD_LOCAL | getattr(os, "RTLD_DEEPBIND", 0))
    lib.dfav_blasfeo = blasfeo       # kept loaded as long as HPIPM is
    lib.dfav_target = _blasfeo_string(blasfeo)
    return lib


def _blasfeo_string(blasfeo: ct.CDLL) -> str:
    buf = ct.create_string_buffer(256)
    blasfeo.blasfeo_processor_library_string(buf)
    return buf.value.decode(errors="replace").strip() or "?"


def _declare(lib: ct.CDLL) -> None:
    # Two generations of HPIPM's interface: >= 2025-08 (what CasADi 3.7+ ships: one ns per
    # stage, set_all takes idxs_rev) and the one before (nsbx/nsbu/nsg, no idxs_rev; what
    # acados ships). ``dfav_legacy`` says which; the calls differ only in those arguments.
    if not hasattr(lib, "d_ocp_qp_set_idxs_rev"):
        raise RuntimeError("this libhpipm.so predates the interfaces dfav binds")
    lib.dfav_legacy = hasattr(lib, "d_ocp_qp_dim_set_nsbx")
    size = ct.c_size_t
    for name in ("dim", "", "sol", "ipm_arg", "ipm_ws"):
        f = getattr(lib, f"d_ocp_qp{'_' + name if name else ''}_strsize")
        f.restype, f.argtypes = size, []
    lib.d_ocp_qp_dim_memsize.restype, lib.d_ocp_qp_dim_memsize.argtypes = size, [ct.c_int]
    for name in ("d_ocp_qp_memsize", "d_ocp_qp_sol_memsize", "d_ocp_qp_ipm_arg_memsize"):
        getattr(lib, name).restype, getattr(lib, name).argtypes = size, [_P]
    lib.d_ocp_qp_ipm_ws_memsize.restype = size
    lib.d_ocp_qp_ipm_ws_memsize.argtypes = [_P, _P]
    lib.d_ocp_qp_dim_create.argtypes = [ct.c_int, _P, _P]
    ip = ct.POINTER(ct.c_int)
    lib.d_ocp_qp_dim_set_all.argtypes = [ip] * (8 if lib.dfav_legacy else 6) + [_P]
    for name in ("d_ocp_qp_create", "d_ocp_qp_sol_create", "d_ocp_qp_ipm_arg_create"):
        getattr(lib, name).argtypes = [_P, _P, _P]
    lib.d_ocp_qp_ipm_ws_create.argtypes = [_P, _P, _P, _P]
    lib.d_ocp_qp_ipm_arg_set_default.argtypes = [ct.c_int, _P]
    for name in ("mu0", "tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        getattr(lib, f"d_ocp_qp_ipm_arg_set_{name}").argtypes = [ct.POINTER(ct.c_double), _P]
    lib.d_ocp_qp_ipm_arg_set_iter_max.argtypes = [ip, _P]
    lib.d_ocp_qp_ipm_arg_set_warm_start.argtypes = [ip, _P]
    slacks = [_IPP, _DPP, _DPP] if lib.dfav_legacy else [_IPP, _IPP, _DPP, _DPP]
    lib.d_ocp_qp_set_all.argtypes = ([_DPP] * 8 + [_IPP, _DPP, _DPP, _IPP, _DPP, _DPP]
                                     + [_DPP] * 8 + slacks + [_P])
    for side in ("lg", "ug", "lbu", "ubu"):
        getattr(lib, f"d_ocp_qp_set_{side}_mask").argtypes = [
            ct.c_int, ct.POINTER(ct.c_double), _P]
    lib.d_ocp_qp_ipm_solve.argtypes = [_P, _P, _P, _P]
    lib.d_ocp_qp_ipm_get_status.argtypes = [_P, ip]
    lib.d_ocp_qp_ipm_get_iter.argtypes = [_P, ip]
    lib.d_ocp_qp_sol_get_all.argtypes = [_P] + [_DPP] * 11


class _Mem:
    """A struct and its memory, both owned here (HPIPM never allocates)."""

    def __init__(self, struct_size: int, mem_size: int) -> None:
        self.struct = ct.create_string_buffer(int(struct_size))
        # HPIPM aligns its memory itself within what memsize asks for; 64 bytes spare.
        self.mem = ct.create_string_buffer(int(mem_size) + 64)

    @property
    def ptr(self) -> int:
        return ct.addressof(self.struct)

    @property
    def mem_ptr(self) -> int:
        return ct.addressof(self.mem)


def _ptrs(arrays: list[np.ndarray | None], ctype=ct.c_double):
    """An array of pointers into numpy buffers (kept alive by the caller)."""
    out = (ct.POINTER(ctype) * len(arrays))()
    for i, a in enumerate(arrays):
        if a is not None:
            out[i] = a.ctypes.data_as(ct.POINTER(ctype))
    return out


class HpipmOcpQp:
    """HPIPM's OCP QP solver on ``ProblemOne``'s sparse RTI QP.

    ``x_index[k]`` (k = 0..N) and ``u_index[k]`` (k = 0..N-1) are the positions of stage
    k's state and inputs in ``w``; ``dyn_rows[k]`` and ``ineq_rows[k]`` stage k's rows.
    """

    def __init__(self, h: ca.DM, a_pattern: ca.Sparsity, x_index: list[np.ndarray],
                 u_index: list[np.ndarray], dyn_rows: list[np.ndarray],
                 ineq_rows: list[np.ndarray], options: HpipmOptions | None = None,
                 lib: str = "casadi") -> None:
        self.options = options or HpipmOptions()
        self._lib = library(lib)
        n = len(u_index)
        if len(x_index) != n + 1 or len(dyn_rows) != n or len(ineq_rows) != n:
            raise ValueError("need N+1 state blocks and N input, dynamics and row blocks")
        self.n = n
        self.nw = h.shape[0]
        nx = [len(x_index[k]) for k in range(n + 1)]
        nu = [len(u_index[k]) for k in range(n)] + [0]
        ng = [len(ineq_rows[k]) for k in range(n)] + [0]
        if any(len(dyn_rows[k]) != nx[k + 1] for k in range(n)):
            raise ValueError("stage k needs one dynamics row per state of stage k+1")
        self._nx, self._nu, self._ng = nx, nu, ng
        self._x_index = [np.asarray(v) for v in x_index]
        self._u_index = [np.asarray(v) for v in u_index]
        self._x0 = self._x_index[0]
        self._dyn = np.concatenate(dyn_rows)
        self._ineq = np.concatenate(ineq_rows)
        self._maps(a_pattern, dyn_rows, ineq_rows)
        self._cost(h)
        self._create()

    # ------------------------------------------------------------------ set-up
    def _maps(self, a_pattern: ca.Sparsity, dyn_rows, ineq_rows) -> None:
        """Where each nonzero of ``a`` goes: A, B, C, D blocks (stage 0's A, C apart)."""
        n, nx, nu, ng = self.n, self._nx, self._nu, self._ng
        var = np.full((self.nw, 3), -1)          # kind (0 x, 1 u), stage, local index
        for k, idx in enumerate(self._x_index):
            var[idx] = np.column_stack([np.zeros(len(idx)), np.full(len(idx), k),
                                        np.arange(len(idx))])
        for k, idx in enumerate(self._u_index):
            var[idx] = np.column_stack([np.ones(len(idx)), np.full(len(idx), k),
                                        np.arange(len(idx))])
        if np.any(var[:, 0] < 0):
            raise ValueError("every variable must belong to a stage's state or inputs")
        row = np.full((a_pattern.size1(), 3), -1)  # kind (0 dyn, 1 ineq), stage, local
        for k in range(n):
            row[dyn_rows[k]] = np.column_stack([np.zeros(nx[k + 1]), np.full(nx[k + 1], k),
                                                np.arange(nx[k + 1])])
            row[ineq_rows[k]] = np.column_stack([np.ones(ng[k]), np.full(ng[k], k),
                                                 np.arange(ng[k])])
        if np.any(row[:, 0] < 0):
            raise ValueError("every row must be a stage's dynamics or inequality row")
        rows = np.array(a_pattern.row())
        cols = np.repeat(np.arange(self.nw), np.diff(np.array(a_pattern.colind())))
        # Flat, stage-major, column-major blocks (HPIPM's convention). Stage 0's A and C
        # act on the eliminated x_0 and are kept in their own buffers.
        self._a_off = np.concatenate([[0], np.cumsum([nx[k + 1] * nx[k] for k in range(n)])])
        self._b_off = np.concatenate([[0], np.cumsum([nx[k + 1] * nu[k] for k in range(n)])])
        self._c_off = np.concatenate([[0], np.cumsum([ng[k] * nx[k] for k in range(n)])])
        self._d_off = np.concatenate([[0], np.cumsum([ng[k] * nu[k] for k in range(n)])])
        maps = {name: ([], []) for name in ("A", "B", "C", "D", "A0", "C0", "I")}
        for p, (r, c) in enumerate(zip(rows, cols, strict=True)):
            rk, rs, rj = row[r]
            vk, vs, vi = var[c]
            if rk == 0 and vk == 0 and vs == rs + 1 and vi == rj:
                name, pos = "I", 0
            elif vs != rs:
                raise ValueError(f"row {r} (stage {rs}) touches stage {vs}'s variables")
            elif rk == 0:
                m = nx[rs + 1]
                if vk == 0:
                    name, pos = ("A0", rj + vi * m) if rs == 0 else (
                        "A", self._a_off[rs] + rj + vi * m)
                else:
                    name, pos = "B", self._b_off[rs] + rj + vi * m
            else:
                m = ng[rs]
                if vk == 0:
                    name, pos = ("C0", rj + vi * m) if rs == 0 else (
                        "C", self._c_off[rs] + rj + vi * m)
                else:
                    name, pos = "D", self._d_off[rs] + rj + vi * m
            maps[name][0].append(p)
            maps[name][1].append(pos)
        self._map = {k: (np.array(v[0], dtype=np.intp), np.array(v[1], dtype=np.intp))
                     for k, v in maps.items()}
        # Every dynamics row needs its -1 on x_{k+1}: checked on every call's data.
        if len(self._map["I"][0]) != sum(nx[1:]):
            raise ValueError("each dynamics row needs exactly its -1 on the next state")
        # The six blocks are views of one buffer, so each call scatters the QP's
        # nonzeros into them with one fancy-index pair, not six.
        sizes = {"A": self._a_off[-1], "B": self._b_off[-1], "C": self._c_off[-1],
                 "D": self._d_off[-1], "A0": nx[1] * nx[0], "C0": ng[0] * nx[0]}
        self._blk = np.zeros(int(sum(sizes.values())))
        self.buf, src, dst, at = {}, [], [], 0
        for name, size in sizes.items():
            self.buf[name] = self._blk[at:at + size]
            src.append(self._map[name][0])
            dst.append(self._map[name][1] + at)
            at += size
        self._src_all, self._dst_all = np.concatenate(src), np.concatenate(dst)

    def _cost(self, h: ca.DM) -> None:
        """Stage blocks of the constant Hessian, halved as CasADi passes it to HPIPM."""
        hs = sp.csc_matrix(np.asarray(ca.DM(h).full()))
        self._h = hs
        # The cost for the result: the Hessian is diagonal but for a few coupled variables
        # (the terminal state's DARE block), so diagonal part + one small dense block; a
        # sparse mat-vec through scipy cost 50 us of a 0.5 ms solve.
        full = hs.toarray()
        off = full - np.diag(np.diag(full))
        self._h_idx = np.flatnonzero(np.any(off != 0.0, axis=1))
        self._h_diag = np.diag(full).copy()
        self._h_diag[self._h_idx] = 0.0
        self._h_blk = full[np.ix_(self._h_idx, self._h_idx)]
        stage_of = np.full(self.nw, -1)
        for k, idx in enumerate(self._x_index):
            stage_of[idx] = k
        for k, idx in enumerate(self._u_index):
            stage_of[idx] = k
        coo = hs.tocoo()
        if np.any(stage_of[coo.row] != stage_of[coo.col]):
            raise ValueError("the Hessian couples stages; HPIPM's OCP form needs it not to")
        hd = np.asarray(ca.DM(h).full())
        self._q_blk, self._r_blk, self._s_blk = [], [], []
        for k in range(self.n + 1):
            xi = self._x_index[k] if k > 0 else np.array([], dtype=int)
            ui = self._u_index[k] if k < self.n else np.array([], dtype=int)
            self._q_blk.append(np.asfortranarray(0.5 * hd[np.ix_(xi, xi)]).ravel(order="F"))
            self._r_blk.append(np.asfortranarray(0.5 * hd[np.ix_(ui, ui)]).ravel(order="F"))
            # S is nu x nx (HPIPM), the coupling of stage k's inputs with its state.
            self._s_blk.append(np.asfortranarray(0.5 * hd[np.ix_(ui, xi)]).ravel(order="F"))
        # x_0 is eliminated: its coupling with u_0 moves into r_0.
        self._s0 = 0.5 * hd[np.ix_(self._u_index[0], self._x0)]

    def _create(self) -> None:
        lib, n = self._lib, self.n
        nx, nu, ng = self._nx, self._nu, self._ng
        ci = (ct.c_int * (n + 1))
        zero = ci(*([0] * (n + 1)))
        # no soft rows: ns (or nsbx, nsbu, nsg) all zero
        dims = [ci(0, *nx[1:]), ci(*nu), zero, ci(*nu), ci(*ng)] + [zero] * (
            3 if lib.dfav_legacy else 1)
        self._dim = _Mem(lib.d_ocp_qp_dim_strsize(), lib.d_ocp_qp_dim_memsize(n))
        lib.d_ocp_qp_dim_create(n, self._dim.ptr, self._dim.mem_ptr)
        lib.d_ocp_qp_dim_set_all(*dims, self._dim.ptr)
        d = self._dim.ptr
        self._qp = _Mem(lib.d_ocp_qp_strsize(), lib.d_ocp_qp_memsize(d))
        lib.d_ocp_qp_create(d, self._qp.ptr, self._qp.mem_ptr)
        self._sol = _Mem(lib.d_ocp_qp_sol_strsize(), lib.d_ocp_qp_sol_memsize(d))
        lib.d_ocp_qp_sol_create(d, self._sol.ptr, self._sol.mem_ptr)
        self._arg = _Mem(lib.d_ocp_qp_ipm_arg_strsize(), lib.d_ocp_qp_ipm_arg_memsize(d))
        lib.d_ocp_qp_ipm_arg_create(d, self._arg.ptr, self._arg.mem_ptr)
        o = self.options
        lib.d_ocp_qp_ipm_arg_set_default(_MODES[o.mode], self._arg.ptr)
        lib.d_ocp_qp_ipm_arg_set_iter_max(ct.byref(ct.c_int(o.iter_max)), self._arg.ptr)
        self._warm_flag = None       # HPIPM's warm_start as last set (0 or 2)
        self._cold = True
        for name in ("mu0", "tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
            getattr(lib, f"d_ocp_qp_ipm_arg_set_{name}")(
                ct.byref(ct.c_double(getattr(o, name))), self._arg.ptr)
        self._ws = _Mem(lib.d_ocp_qp_ipm_ws_strsize(),
                        lib.d_ocp_qp_ipm_ws_memsize(d, self._arg.ptr))
        lib.d_ocp_qp_ipm_ws_create(d, self._arg.ptr, self._ws.ptr, self._ws.mem_ptr)
        # Per-stage numpy buffers the pointer arrays point into (set once).
        def blocks(flat, off):
            return [flat[off[k]:off[k + 1]] for k in range(n)] + [None]

        b = self.buf
        self._bvec = np.zeros(sum(nx[1:]))
        self._boff = np.concatenate([[0], np.cumsum(nx[1:])])
        self._gl, self._gu = np.zeros(sum(ng)), np.zeros(sum(ng))
        self._goff = np.concatenate([[0], np.cumsum(ng)])
        nut = sum(nu)
        self._uoff = np.concatenate([[0], np.cumsum(nu)])
        self._lbu, self._ubu = np.zeros(nut), np.zeros(nut)
        self._qv = np.zeros(sum(nx[1:]))
        self._rv = np.zeros(nut)
        self._u_sol, self._x_sol = np.zeros(nut), np.zeros(sum(nx[1:]))
        self._pi = np.zeros(sum(nx[1:]))
        nb = nu
        self._lam = {k: np.zeros(max(1, sum(m))) for k, m in (("lb", nb), ("ub", nb),
                                                              ("lg", ng), ("ug", ng))}
        vec = lambda flat, off, m: [flat[off[k]:off[k + 1]] for k in range(m)]  # noqa: E731
        xs = [None] + vec(self._qv, self._boff, n)
        us = vec(self._rv, self._uoff, n) + [None]
        self._idxbu = [np.arange(nu[k], dtype=np.intc) for k in range(n)] + [None]
        self._keep = [self._idxbu, self._q_blk, self._r_blk, self._s_blk]
        none = [None] * (n + 1)
        self._set_args = (
            _ptrs(blocks(b["A"], self._a_off)), _ptrs(blocks(b["B"], self._b_off)),
            _ptrs(vec(self._bvec, self._boff, n) + [None]),
            _ptrs(self._q_blk), _ptrs(self._s_blk), _ptrs(self._r_blk), _ptrs(xs), _ptrs(us),
            _ptrs(none, ct.c_int), _ptrs(none), _ptrs(none),
            _ptrs(self._idxbu, ct.c_int),
            _ptrs(vec(self._lbu, self._uoff, n) + [None]),
            _ptrs(vec(self._ubu, self._uoff, n) + [None]),
            _ptrs(blocks(b["C"], self._c_off)), _ptrs(blocks(b["D"], self._d_off)),
            _ptrs(vec(self._gl, self._goff, n) + [None]),
            _ptrs(vec(self._gu, self._goff, n) + [None]),
            _ptrs(none), _ptrs(none), _ptrs(none), _ptrs(none),
            # idxs (read only where ns > 0), idxs_rev (NULL: set_all reads it if given;
            # the legacy interface has none)
            _ptrs(none, ct.c_int), *(() if lib.dfav_legacy else (None,)),
            _ptrs(none), _ptrs(none), self._qp.ptr)
        lamoff = {k: np.concatenate([[0], np.cumsum(m)]) for k, m in (("b", nb), ("g", ng))}
        self._get_args = (
            self._sol.ptr,
            _ptrs(vec(self._u_sol, self._uoff, n) + [np.zeros(1)]),
            _ptrs([np.zeros(1)] + vec(self._x_sol, self._boff, n)),
            _ptrs(none), _ptrs(none),
            _ptrs(vec(self._pi, self._boff, n) + [None]),
            _ptrs(vec(self._lam["lb"], lamoff["b"], n) + [np.zeros(1)]),
            _ptrs(vec(self._lam["ub"], lamoff["b"], n) + [np.zeros(1)]),
            _ptrs(vec(self._lam["lg"], lamoff["g"], n) + [np.zeros(1)]),
            _ptrs(vec(self._lam["ug"], lamoff["g"], n) + [np.zeros(1)]),
            _ptrs(none), _ptrs(none))
        # the stage-N placeholders above must outlive the pointer arrays
        self._keep.append(self._get_args)
        self._masks = None
        self._status, self._iter = ct.c_int(0), ct.c_int(0)
        self._u_all = np.concatenate(self._u_index[:n])
        self._x_all = np.concatenate(self._x_index[1:])

    # ------------------------------------------------------------------ solve
    def reset(self) -> None:
        """The next solve starts cold (the previous solution says nothing about it)."""
        self._cold = True

    def _set_warm(self, flag: int) -> None:
        if flag != self._warm_flag:
            self._lib.d_ocp_qp_ipm_arg_set_warm_start(ct.byref(ct.c_int(flag)), self._arg.ptr)
            self._warm_flag = flag

    def _set_masks(self, lg_ok, ug_ok, lbu_ok, ubu_ok) -> None:
        key = np.concatenate([lg_ok, ug_ok, lbu_ok, ubu_ok])
        if self._masks is not None and np.array_equal(key, self._masks):
            return
        self._masks = key
        lib, qp = self._lib, self._qp.ptr
        self._mask_bufs = []
        for side, ok, off in (("lg", lg_ok, self._goff), ("ug", ug_ok, self._goff),
                              ("lbu", lbu_ok, self._uoff), ("ubu", ubu_ok, self._uoff)):
            f = getattr(lib, f"d_ocp_qp_set_{side}_mask")
            for k in range(self.n):
                m = np.ascontiguousarray(ok[off[k]:off[k + 1]], dtype=float)
                self._mask_bufs.append(m)
                if m.size:
                    f(k, m.ctypes.data_as(ct.POINTER(ct.c_double)), qp)

    def solve(self, a_nz: np.ndarray, lba: np.ndarray, uba: np.ndarray, g: np.ndarray,
              lbx: np.ndarray, ubx: np.ndarray) -> SparseResult:
        """One QP in ``HpipmQp.solve``'s arguments (CasADi's sparse form, nonzeros)."""
        res = self._solve(a_nz, lba, uba, g, lbx, ubx)
        self._cold = not res.success      # a failed solve's iterate is no start
        return res

    def _failed(self, status: str) -> SparseResult:
        return SparseResult(False, status, np.zeros(self.nw), 0, np.nan)

    def _solve(self, a_nz, lba, uba, g, lbx, ubx) -> SparseResult:
        a_nz, g = a_nz.ravel(), g.ravel()
        lba, uba, lbx, ubx = lba.ravel(), uba.ravel(), lbx.ravel(), ubx.ravel()
        if not (np.isfinite(a_nz).all() and np.isfinite(g).all()):
            return self._failed("qp_data_not_finite")
        if not np.all(a_nz[self._map["I"][0]] == -1.0):
            return self._failed("qp_structure")
        b = self.buf
        self._blk[self._dst_all] = a_nz[self._src_all]
        dx0 = lbx[self._x0]
        if not (np.isfinite(dx0).all() and np.array_equal(dx0, ubx[self._x0])):
            return self._failed("qp_data_not_finite")
        beq = -lba[self._dyn]
        if not np.isfinite(beq).all():
            return self._failed("qp_data_not_finite")
        lg, ug = lba[self._ineq], uba[self._ineq]
        lu, uu = lbx[self._u_all], ubx[self._u_all]
        r0 = 0.5 * g[self._u_index[0]]
        if np.any(dx0 != 0.0):
            nx1, ng0 = self._nx[1], self._ng[0]
            beq[:nx1] += b["A0"].reshape(nx1, -1, order="F") @ dx0
            cx = b["C0"].reshape(ng0, -1, order="F") @ dx0
            lg[:ng0] -= cx
            ug[:ng0] -= cx
            r0 = r0 + self._s0 @ dx0
        self._bvec[:] = beq
        ok = [np.isfinite(lg), np.isfinite(ug), np.isfinite(lu), np.isfinite(uu)]
        if np.any(ok[0] & ok[1] & (lg > ug)) or np.any(ok[2] & ok[3] & (lu > uu)):
            return self._failed("qp_bounds_crossed")
        self._set_masks(*ok)
        self._gl[:] = np.where(ok[0], lg, 0.0)
        self._gu[:] = np.where(ok[1], ug, 0.0)
        self._lbu[:] = np.where(ok[2], lu, 0.0)
        self._ubu[:] = np.where(ok[3], uu, 0.0)
        self._qv[:] = 0.5 * g[self._x_all]
        self._rv[:] = 0.5 * g[self._u_all]
        self._rv[:self._nu[0]] = r0
        lib = self._lib
        self._set_warm(2 if self.options.warm_start and not self._cold else 0)
        lib.d_ocp_qp_set_all(*self._set_args)
        lib.d_ocp_qp_ipm_solve(self._qp.ptr, self._sol.ptr, self._arg.ptr, self._ws.ptr)
        lib.d_ocp_qp_ipm_get_status(self._ws.ptr, ct.byref(self._status))
        lib.d_ocp_qp_ipm_get_iter(self._ws.ptr, ct.byref(self._iter))
        lib.d_ocp_qp_sol_get_all(*self._get_args)
        dw = np.empty(self.nw)
        dw[self._x0] = dx0
        dw[self._u_all] = self._u_sol
        dw[self._x_all] = self._x_sol
        status, iters = int(self._status.value), int(self._iter.value)
        good = status == 0 and bool(np.isfinite(dw).all())
        if good:
            db = dw[self._h_idx]
            cost = float(g @ dw + 0.5 * (self._h_diag @ (dw * dw) + db @ self._h_blk @ db))
        else:
            cost = np.nan
        return SparseResult(good, _STATUS.get(status, f"hpipm_status_{status}")
                            if status or not good else "solved", dw, iters, cost)
