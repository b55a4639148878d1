"""Gating and assignment: Mahalanobis distances, appearance distances, a combined cost and
``scipy.optimize.linear_sum_assignment``."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from comatrack.memory.track import Track

INFEASIBLE: float = 1e6
"""Cost of a pair outside a gate."""


def mahalanobis_sq(tracks: Sequence[Track], z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis distances (T, N) between track predictions and floor points z (N, 2) with
    covariances R (N, 2, 2), d^2 = y' S^-1 y with y = z - H x, S = H P H' + R, and log det S (T, N)."""
    if not tracks or len(z) == 0:
        return np.zeros((len(tracks), len(z))), np.zeros((len(tracks), len(z)))
    xs = np.array([t.kf.x for t in tracks])[:, :2, 0]
    Ps = np.array([t.kf.P for t in tracks])[:, :2, :2]
    y = z[None, :, :] - xs[:, None, :]
    S = Ps[:, None] + R[None]
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    y0, y1 = y[..., 0], y[..., 1]
    return (d * y0 * y0 - (b + c) * y0 * y1 + a * y1 * y1) / det, np.log(det)


def appearance_distance(tracks: Sequence[Track], embeddings: np.ndarray | None,
                        has_embedding: np.ndarray) -> np.ndarray:
    """Cosine distances (T, N) 1 - max_k <g_k, e_j> between track galleries and detection embeddings
    (N, D); NaN where either side has no appearance."""
    out = np.full((len(tracks), len(has_embedding)), np.nan)
    if embeddings is None or not has_embedding.any():
        return out
    every = bool(has_embedding.all())
    cols = slice(None) if every else has_embedding.nonzero()[0]
    E_T = (embeddings if every else embeddings[cols]).T
    for i, track in enumerate(tracks):
        gallery = track.gallery
        if gallery.shape[0] and gallery.shape[1] == E_T.shape[0]:
            out[i, cols] = 1.0 - (gallery @ E_T).max(axis=0)
    return out


def combined_cost(d2: np.ndarray, logdet: np.ndarray, app: np.ndarray, gate_chi2: float,
                  appearance_gate: float, appearance_weight: float) -> np.ndarray:
    """Cost (T, N) = (1 - lambda) nll / gate + lambda d_app / appearance_gate inside both gates, with the
    motion negative log-likelihood nll = d^2 + log det S (so a coasting track's broad prediction does not
    out-bid a fresh one), motion only where appearance is unknown, ``INFEASIBLE`` outside a gate."""
    motion = (d2 + logdet) / gate_chi2
    known = ~np.isnan(app)
    cost = motion.copy()
    cost[known] = (1.0 - appearance_weight) * motion[known] + appearance_weight * app[known] / appearance_gate
    outside = (d2 > gate_chi2) | (known & (app > appearance_gate))
    cost[outside] = INFEASIBLE
    return cost


def assign(cost: np.ndarray, limit: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Minimum-cost pairs (row, column) with feasible cost. With ``limit`` (same shape, the cost at which a
    pair is no better than leaving both unmatched), the pairs maximise the total gain sum(limit - cost)
    over pairs with cost < limit, so a row may stay unmatched: without it the solver must place every row
    and would pair a track with a poor detection just so that another track can take its good one."""
    if cost.size == 0:
        return []
    if limit is None:
        pairs = _solve(cost)
        return [(r, c) for r, c in pairs if cost[r, c] < INFEASIBLE]
    return assign_gains(pair_gains(cost, limit))


def pair_gains(cost: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """What pairing saves against leaving both unmatched, as a cost to minimise: ``min(cost - limit, 0)``
    where feasible, else 0 (elementwise, so the gains of a sub-matrix are the sub-matrix of the gains)."""
    return np.where(cost < INFEASIBLE, np.minimum(cost - limit, 0.0), 0.0)


def assign_gains(gain: np.ndarray) -> list[tuple[int, int]]:
    """:func:`assign` on precomputed :func:`pair_gains`: the pairs that save something."""
    if gain.size == 0:
        return []
    return [(r, c) for r, c in _solve(gain) if gain[r, c] < 0.0]


def _solve(cost: np.ndarray) -> list[tuple[int, int]]:
    """``linear_sum_assignment`` as (row, column) pairs; a single row or column (most cascade levels, the
    opponent's tracker) is its minimum, without the solver's set-up."""
    if cost.shape[0] == 1:
        return [(0, int(cost[0].argmin()))]
    if cost.shape[1] == 1:
        return [(int(cost[:, 0].argmin()), 0)]
    rows, cols = linear_sum_assignment(cost)
    return list(zip(rows.tolist(), cols.tolist()))
