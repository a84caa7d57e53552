"""The sparse RTI QP of Problem 1 solved by PIQP, its workspace kept between calls.

Why PIQP: a proximal interior point whose ``sparse_multistage`` KKT solver factorises the
stage-structured KKT system block by block, set up once and then only ``update``d with the
new numbers (the sparsity never changes). CasADi's HPIPM interface allocates its
workspace and copies the QP into OCP blocks on every call and boxes every variable; it
stays the default all the same: a robust PIQP (its scaling recomputed at every update) is
no faster. Measured side by side in ``dfav-fc bench mpc`` (docs/controller.md).

The QP is the one the compiled ``dfav_qp_data`` function assembles for HPIPM (rows per
stage: 12 dynamics equalities, then 15 inequalities), split here into PIQP's form by fixed
index maps computed once: equality rows (the dynamics, and the fixed initial state moved
from its equal bounds into 12 rows, which an interior point cannot take as bounds), and
two-sided inequality rows. Non-finite bounds become PIQP's infinity.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

PIQP_INF = 1e30


@dataclass
class SparseResult:
    success: bool
    status: str
    dw: np.ndarray
    iterations: int
    cost: float


def _csc(pattern: ca.Sparsity) -> sp.csc_matrix:
    """An all-zero scipy CSC matrix with CasADi's (column-compressed) pattern."""
    return sp.csc_matrix((np.zeros(pattern.nnz()), np.array(pattern.row()),
                          np.array(pattern.colind())), shape=pattern.shape)


class PiqpQp:
    """PIQP on the sparse QP ``(h, a)`` patterns of ``ProblemOne``'s SQP path."""

    def __init__(self, h: ca.DM, a_pattern: ca.Sparsity, eq_rows: np.ndarray,
                 x0_idx: np.ndarray, iter_max: int, tol: float) -> None:
        import piqp

        self._piqp = piqp
        self.iter_max, self.tol = iter_max, tol
        nw = h.shape[0]
        self.nw = nw
        hu = sp.triu(sp.csc_matrix(np.asarray(ca.DM(h).full())), format="csc")
        self._p = hu
        # Which of a's nonzeros (CasADi order = CSC order) belong to which sub-matrix.
        rows = np.array(a_pattern.row())
        is_eq = np.isin(rows, eq_rows)
        self._nz_eq, self._nz_in = np.flatnonzero(is_eq), np.flatnonzero(~is_eq)
        in_rows = np.setdiff1d(np.arange(a_pattern.size1()), eq_rows)
        self._eq_rows, self._in_rows = np.asarray(eq_rows), in_rows
        cols = np.repeat(np.arange(nw), np.diff(np.array(a_pattern.colind())))
        renum_eq = {r: i for i, r in enumerate(eq_rows)}
        renum_in = {r: i for i, r in enumerate(in_rows)}
        n_eq = len(eq_rows)
        # Equality rows: the dynamics, in stage order (the multistage KKT solver reads the
        # stage blocks off the pattern). The initial state stays fixed by equal bounds.
        self._a_eq = sp.csc_matrix((np.ones(self._nz_eq.size),
                                    (np.array([renum_eq[r] for r in rows[is_eq]]),
                                     cols[is_eq])), shape=(n_eq, nw))
        self._a_eq.sort_indices()
        ai = sp.csc_matrix((np.ones(self._nz_in.size),
                            (np.array([renum_in[r] for r in rows[~is_eq]]), cols[~is_eq])),
                           shape=(len(in_rows), nw))
        self._a_in = ai.tocsc()
        self._a_in.sort_indices()
        # Map a's nonzeros onto the data arrays of the two CSC matrices (same CSC order
        # within a column, rows kept in order, so a column-stable sort gives the map).
        self._eq_pos = self._data_positions(self._a_eq, rows[is_eq], cols[is_eq], renum_eq)
        self._in_pos = self._data_positions(self._a_in, rows[~is_eq], cols[~is_eq], renum_in)
        self._x0_idx = np.asarray(x0_idx)
        self._n_eq = n_eq
        self._solver = None

    @staticmethod
    def _data_positions(m: sp.csc_matrix, rows, cols, renum) -> np.ndarray:
        pos = np.empty(len(rows), dtype=int)
        lookup = {}
        for c in range(m.shape[1]):
            for k in range(m.indptr[c], m.indptr[c + 1]):
                lookup[(m.indices[k], c)] = k
        for i, (r, c) in enumerate(zip(rows, cols, strict=True)):
            pos[i] = lookup[(renum[r], c)]
        return pos

    def reset(self) -> None:
        self._solver = None

    def solve(self, a_nz: np.ndarray, lba: np.ndarray, uba: np.ndarray, g: np.ndarray,
              lbx: np.ndarray, ubx: np.ndarray) -> SparseResult:
        vals = (a_nz, lba, uba, g)
        if not all(np.all(np.isfinite(v)) for v in vals[:1] + vals[3:]):
            self.reset()
            return SparseResult(False, "qp_data_not_finite", np.zeros(self.nw), 0, np.nan)
        self._a_eq.data[self._eq_pos] = a_nz[self._nz_eq]
        self._a_in.data[self._in_pos] = a_nz[self._nz_in]
        b = lba[self._eq_rows]
        h_l = np.maximum(np.nan_to_num(lba[self._in_rows], nan=-np.inf), -PIQP_INF)
        h_u = np.minimum(np.nan_to_num(uba[self._in_rows], nan=np.inf), PIQP_INF)
        x_l, x_u = np.maximum(lbx, -PIQP_INF), np.minimum(ubx, PIQP_INF)
        if not (np.all(np.isfinite(b)) and np.all(h_l <= h_u)):
            self.reset()
            return SparseResult(False, "qp_data_not_finite", np.zeros(self.nw), 0, np.nan)
        try:
            if self._solver is None:
                s = self._piqp.SparseSolver()
                st = s.settings
                st.kkt_solver = self._piqp.KKTSolver.sparse_multistage
                st.max_iter = self.iter_max
                st.eps_abs, st.eps_rel = self.tol, 0.0
                # The preconditioner (Ruiz scaling) is computed again on every update:
                # reused from the set-up's QP (a flight's first, on the ground), PIQP took
                # 15 instead of 11 iterations along a flight and stalled in the transient of
                # a velocity step into a landing (its iteration limit, or a false 'primal
                # infeasible'; docs/controller.md).
                st.preconditioner_reuse_on_update = False
                s.setup(self._p, g, self._a_eq, b, self._a_in, h_l, h_u, x_l, x_u)
                self._solver = s
            else:
                self._solver.update(c=g, A=self._a_eq, b=b, G=self._a_in, h_l=h_l, h_u=h_u,
                                    x_l=x_l, x_u=x_u)
            status = self._solver.solve()
        except (RuntimeError, ValueError) as exc:
            self.reset()
            return SparseResult(False, f"piqp_error:{exc}", np.zeros(self.nw), 0, np.nan)
        res = self._solver.result
        dw = np.array(res.x, dtype=float)
        ok = status == self._piqp.Status.PIQP_SOLVED and bool(np.all(np.isfinite(dw)))
        if not ok:
            self.reset()
            return SparseResult(False, f"piqp_{status.name}", np.zeros(self.nw),
                                int(res.info.iter), np.nan)
        return SparseResult(True, "solved", dw, int(res.info.iter),
                            float(res.info.primal_obj))


class HpipmQp:
    """CasADi's HPIPM conic called on numpy buffers of its own (``Function.buffer``).

    Why: the keyword call converts every argument and result through CasADi matrices and
    the SWIG layer; here the QP data from the compiled ``dfav_qp_data`` (its nonzeros, in
    the conic's own pattern) is copied into arrays the conic reads in place, and ``h``
    (constant: Gauss-Newton) is set once. The same solver, the same numbers."""

    def __init__(self, conic: ca.Function, h: ca.DM, a_pattern: ca.Sparsity) -> None:
        if conic.sparsity_in("a") != a_pattern:
            raise ValueError("the conic's constraint pattern is not the QP data's")
        self.conic = conic
        self._buf, self._eval = conic.buffer()
        self._in = {}
        for i in range(conic.n_in()):
            self._in[conic.name_in(i)] = np.zeros(conic.sparsity_in(i).nnz())
        self._in["h"][:] = np.asarray(ca.DM(ca.project(ca.DM(h), conic.sparsity_in("h")))
                                      .nonzeros())
        self._out = {conic.name_out(i): np.zeros(conic.sparsity_out(i).nnz())
                     for i in range(conic.n_out())}
        self._views_in = [memoryview(a) for a in self._in.values()]
        self._views_out = [memoryview(a) for a in self._out.values()]

    def solve(self, a_nz: np.ndarray, lba: np.ndarray, uba: np.ndarray, g: np.ndarray,
              lbx: np.ndarray, ubx: np.ndarray) -> SparseResult:
        for name, v in (("a", a_nz), ("lba", lba), ("uba", uba), ("g", g), ("lbx", lbx),
                        ("ubx", ubx)):
            self._in[name][:] = v.ravel()
        # The conic may use its argument and result pointer arrays as scratch (CasADi's
        # calling convention): they are set again before every call.
        for i, v in enumerate(self._views_in):
            self._buf.set_arg(i, v)
        for i, v in enumerate(self._views_out):
            self._buf.set_res(i, v)
        self._eval()
        st = self._buf.stats()
        dw = self._out["x"].copy()
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(dw)))
        return SparseResult(ok, str(st.get("return_status", "")) or "qp_failed", dw,
                            int(st.get("iter_count", 0)), float(self._out["cost"][0]))
