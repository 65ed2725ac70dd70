"""Method flow's Jacobian of the rig-model pixels at the solve points, reused while the pose moves little.

    cache = JacobianCache()
    keep, q, jq = cache.get(s, u, idx, q_u, face_tol, fd_step, tol)   # the points kept, their pixels, d pixels / d u

`idx` indexes the setup's solve rows (FlowSetup.solve_rows). With `tol` 0 every call differentiates afresh at u (a
second call at the same u and rows, a solve made again, reuses the last): one batch of D + 1 rig-model evaluations
(one-sided finite differences into the [0, 1] box, step `fd_step`). With `tol` > 0 the Jacobian rows measured since
the pose was last within `tol` (max over the free axes of |u - u_measured|) are kept, per solve row, and the pixels
are the caller's exact ones at u (`q_u`, the correspondences' own rig-model evaluation): a solve point without a
kept row is left out of the solve while they are at most MISSING of them; more, and the Jacobian is measured afresh
at u. The cache is per method instance (one fit at a time) and keyed by the setup. `stable_subsample` picks at most
k of the valid solve rows by a fixed rank (bit-reversed row order: spread over the rows like an even subsample) so
that passes whose valid sets differ a little pick mostly the same rows, the ones the cache holds.
"""

from __future__ import annotations

import numpy as np

from rigfit_trainer.timing import timed


def finite_differences(s, u: np.ndarray, verts: np.ndarray, fd_step: float) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (n, 2) of the vertex rows `verts` at u, their Jacobian (n, 2, D) in the free axes of u)."""
    free = s.space.free
    fi = np.argwhere(free)
    x = u[free].astype(np.float64)
    h = float(fd_step)
    sign = np.where(x < 0.5, 1.0, -1.0)
    xs = np.vstack([x[None], x[None] + np.diag(sign * h)])
    us = np.repeat(u[None], len(xs), axis=0)
    us[:, fi[:, 0], fi[:, 1]] = xs
    qs = s.pixels(us, verts)  # (D + 1, n, 2)
    return qs[0], ((qs[1:] - qs[0][None]) / (sign * h)[:, None, None]).transpose(1, 2, 0)


class JacobianCache:
    """Jacobian rows of the solve points, kept while the pose stays within a tolerance (module docstring)."""

    MISSING = 0.2  # a share of unmeasured solve points above which the Jacobian is measured afresh

    def __init__(self):
        self.key, self.x_at, self.jq, self.have = None, None, None, None
        self._last = None  # (setup id, u, vertex rows, pixels, Jacobian): a second solve at the same point

    def get(self, s, u: np.ndarray, idx: np.ndarray, q: np.ndarray, face_tol: float, fd_step: float,
            tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keep (n,) bool: the solve points `idx` that have a Jacobian row, their pixels at u (from `q`, the
        (n, 2) rig-model pixels of idx at u) and Jacobian rows (k, 2, D))."""
        rows = s.solve_rows(face_tol)
        verts = rows[idx]
        with timed("jacobian"):
            if tol <= 0:
                last = self._last
                if last is None or last[0] != id(s) or not (np.array_equal(last[1], u) and
                                                            np.array_equal(last[2], verts)):
                    last = self._last = (id(s), u.copy(), verts.copy(), *finite_differences(s, u, verts, fd_step))
                return np.ones(len(idx), bool), last[3], last[4]
            x = u[s.space.free].astype(np.float64)
            key = (id(s), len(rows), len(x))
            fresh = self.key != key or np.abs(x - self.x_at).max(initial=0.0) > tol
            if fresh or (~self.have[idx]).mean() > self.MISSING:
                self.key, self.x_at = key, x.copy()
                self.jq, self.have = np.zeros((len(rows), 2, len(x))), np.zeros(len(rows), bool)
                q_fd, jq = finite_differences(s, u, verts, fd_step)
                self.jq[idx], self.have[idx] = jq, True
                return np.ones(len(idx), bool), q_fd, jq
            keep = self.have[idx]
            return keep, q[keep], self.jq[idx[keep]]


def bit_reversed_rank(n: int) -> np.ndarray:
    """(n,) the rank of each of n rows in bit-reversed order (0, n/2, n/4, 3n/4, ...: every prefix spread)."""
    bits = max(int(np.ceil(np.log2(max(n, 2)))), 1)
    i = np.arange(1 << bits, dtype=np.int64)
    rev = np.zeros_like(i)
    for b in range(bits):
        rev |= ((i >> b) & 1) << (bits - 1 - b)
    order = rev[rev < n]  # the rows in bit-reversed order
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    return rank


def stable_subsample(valid: np.ndarray, k: int, rank: np.ndarray) -> np.ndarray:
    """At most k of the sorted row indices `valid`, those of lowest `rank`, in increasing order."""
    if len(valid) <= k:
        return valid
    return np.sort(valid[np.argpartition(rank[valid], k - 1)[:k]])
