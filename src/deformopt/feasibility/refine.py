"""The refinement policy: failing intervals re-bounded on finer pieces (de Casteljau), compiled
round by round or step by step, and the reduction of pieces to their interval.
"""

from __future__ import annotations

import numpy as np

from .._native import REFINE_PARTS
from ..bernstein import restriction_matrices
from .numeric import _Prepared


#: Pieces a failing piece is cut into per refinement round (fewer at the end, down to
#: ``1 / max_subdivide`` of its interval): the largest of the compiled pass's cuts.
SPLIT = max(REFINE_PARTS)


def hopeless(ratio: np.ndarray, parent: np.ndarray) -> np.ndarray:
    """Failing pieces (or intervals) whose last cut improved their bound / limit ratio from
    ``parent`` to ``ratio`` by less than their remaining excess ``ratio - 1``: the next, finer cut
    removes less of the Lipschitz margins, so it will not get them below the limit.  Stopping
    there only saves work on motions that are rejected either way (inf - inf is not hopeless; a
    limit <= 0 makes a ratio infinite)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(ratio) & (ratio - 1.0 > parent - ratio)


class _Refinement:
    """Methods of :class:`~deformopt.feasibility.FeasibilityChecker` (refine.py)."""

    @staticmethod
    def _eval_pieces(evaluator, ctrl_rows, h):
        """Any of the per-piece graphs on control points (P, 4 dim) row-major and durations
        (P,), the inputs every one of them starts with; the output is a view of the buffer
        when it fits one (valid until the next call)."""
        width = ctrl_rows.shape[1]

        def fill(z):
            z[:, :width] = ctrl_rows
            z[:, width] = h

        return evaluator.rows(ctrl_rows.shape[0], fill)

    def _cut(self, ctrl, parts: int) -> np.ndarray:
        """Cubic pieces (P, 4, dim) cut into ``parts`` equal pieces each, (P, parts, 4, dim): de
        Casteljau as one product with a cached matrix."""
        flat = self._split_cache.get(parts)
        if flat is None:
            edges = np.arange(parts + 1) / parts
            flat = np.ascontiguousarray(restriction_matrices(3, edges[:-1], edges[1:]).reshape(-1, 4))
            self._split_cache[parts] = flat
        return (flat @ ctrl).reshape(ctrl.shape[0], parts, 4, ctrl.shape[2])

    def _refine_plan(self, m0: int) -> np.ndarray:
        """What the compiled refinement needs besides the pieces: the de Casteljau matrices of
        :meth:`_cut` for ``m0``, 2, 3 and 4 parts, and for every output column the joint whose
        worst piece it is taken from (-1: the maximum over the pieces)."""
        plan = self._split_cache.get(("plan", m0))
        if plan is None:
            for parts in (m0, *REFINE_PARTS):
                self._cut(np.zeros((1, 4, 1)), parts)  # fills the matrix cache
            joint = np.full(self._fused[0].n_out, -1.0)
            joint[self._term_cols] = np.arange(self.robot.dof)[None, :]
            plan = np.concatenate([self._split_cache[m].ravel() for m in (m0, *REFINE_PARTS)] + [joint])
            self._split_cache[("plan", m0)] = plan
        return plan

    def refine(self, prep: "_Prepared", deformed) -> "_Prepared":
        """``prep`` with the intervals that fail at the checker's gains re-bounded on finer pieces.

        A no-op without control points or with ``max_subdivide == subdivide``; refining an
        already refined ``prep`` again is sound (every subdivision bounds the same quantities).
        """
        full = getattr(deformed, "ctrl", None)
        if self.max_subdivide > self.subdivide and full is not None:
            prep = self._refine(prep, np.asarray(full, float))
        return prep

    def _refine(self, prep: "_Prepared", ctrl: np.ndarray) -> "_Prepared":
        """Re-bound the failing intervals on finer pieces (x4 per round, up to ``max_subdivide``).

        Each subdivision gives valid upper bounds of the same quantities, so the elementwise
        minimum over subdivisions is one too (the paper's "more segments" fallback, applied
        only where it is needed).
        """
        pieces = self.subdivide
        prev = None
        while pieces < self.max_subdivide:
            _, bound, limit, _ = self._own_core(prep)
            over = (~(bound[0] <= limit[0])).any(axis=1)
            bad = over | prep.singular | prep.outside
            if not bad.any():
                break
            with np.errstate(divide="ignore", invalid="ignore"):  # a limit <= 0: an infinite ratio
                ratio = np.nan_to_num(np.max(np.where(limit[0] > 0, bound[0] / limit[0], np.inf), axis=1), nan=np.inf)
            if prev is not None:
                bad &= ~(over & ~(prep.singular | prep.outside) & hopeless(ratio, prev))
            prev = ratio
            idx = np.flatnonzero(bad)
            if idx.size == 0:
                break
            pieces = min(pieces * SPLIT, self.max_subdivide)
            sub = self._cut(ctrl[idx], pieces)
            xr = np.stack([sub.min(axis=2), sub.max(axis=2)], axis=-1)
            rows_i, outside_i, kin_i = self._rows(xr, np.diff(prep.t_grid)[idx], sub if self.scope == "segment" else None)
            rows = prep.rows.copy()
            rows[idx] = np.fmin(rows[idx], rows_i)
            outside = prep.outside.copy()
            outside[idx] = outside_i | ~np.isfinite(rows_i[:, 0])
            kin = None
            if kin_i is not None and prep.m_abs is not None:
                kin = [np.array(a, copy=True) for a in (prep.qd, prep.qd_joint, prep.qdd, prep.qdd_joint, prep.m_abs, prep.inert)]
                for full, part in zip(kin, kin_i[:6]):
                    full[idx] = np.fmin(full[idx], part)
                # Joint ranges are replaced, not intersected: two hulls of one set may sit in
                # different 2 pi branches, and their intersection would then not contain it.
                q_range = None
                if prep.q_range is not None and kin_i[6] is not None:
                    q_range = prep.q_range.copy()
                    q_range[idx] = kin_i[6]
                kin.append(q_range)
            prep = self._finish(prep.t_grid, rows, outside, kin, prep.x1, prep.x2)
        return prep
