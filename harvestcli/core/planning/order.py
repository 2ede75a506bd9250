"""Pick order: nearest neighbour from home, improved by 2-opt, on an open path home → picks → home.

Costs may be asymmetric (leaving pick i from its pre-grasp, reaching pick j at its observation pose):
`between[i, j]` is the travel from pick i to pick j, `start[j]` from home to j, `end[i]` from i back home.
2-opt reverses a stretch of the order; prefix sums of the forward and backward edge costs give each move's
change in O(1), and only improving moves are taken, so the result is never worse than the nearest-neighbour
order it starts from.
"""

from __future__ import annotations

import numpy as np


def path_cost(order: list[int], *, start: np.ndarray, between: np.ndarray, end: np.ndarray) -> float:
    if not order:
        return 0.0
    total = float(start[order[0]]) + float(end[order[-1]])
    for a, b in zip(order[:-1], order[1:]):
        total += float(between[a, b])
    return total


def nearest_neighbour(*, start: np.ndarray, between: np.ndarray) -> list[int]:
    """Greedy order: from home, always the cheapest unvisited pick next (ties: the lower index)."""
    n = len(start)
    if n == 0:
        return []
    left = np.ones(n, dtype=bool)
    order = [int(np.argmin(start))]
    left[order[0]] = False
    while left.any():
        row = np.where(left, between[order[-1]], np.inf)
        nxt = int(np.argmin(row))
        order.append(nxt)
        left[nxt] = False
    return order


def two_opt(order: list[int], *, start: np.ndarray, between: np.ndarray, end: np.ndarray,
            max_passes: int = 100) -> list[int]:
    """Improve `order` by segment reversals until none helps (or max_passes)."""
    path = list(order)
    n = len(path)
    if n < 2:
        return path
    for _ in range(max_passes):
        improved = False
        # node sequence with home at both ends: cost(k) of edge k = node k → node k+1
        p = np.array(path)
        fwd = between[p[:-1], p[1:]]
        bwd = between[p[1:], p[:-1]]
        F = np.concatenate([[0.0], np.cumsum(fwd)])  # F[k] = Σ fwd[:k]
        Bk = np.concatenate([[0.0], np.cumsum(bwd)])
        best_delta, best = -1e-12, None
        for i in range(n - 1):
            into_i = start[p[i]] if i == 0 else between[p[i - 1], p[i]]
            for j in range(i + 1, n):
                out_j = end[p[j]] if j == n - 1 else between[p[j], p[j + 1]]
                old = into_i + (F[j] - F[i]) + out_j
                into_j = start[p[j]] if i == 0 else between[p[i - 1], p[j]]
                out_i = end[p[i]] if j == n - 1 else between[p[i], p[j + 1]]
                new = into_j + (Bk[j] - Bk[i]) + out_i
                delta = new - old
                if delta < best_delta:
                    best_delta, best = delta, (i, j)
        if best is not None:
            i, j = best
            path[i:j + 1] = path[i:j + 1][::-1]
            improved = True
        if not improved:
            break
    return path


def plan_order(*, start: np.ndarray, between: np.ndarray, end: np.ndarray) -> tuple[list[int], float, float]:
    """(order, nearest-neighbour cost, final cost)."""
    nn = nearest_neighbour(start=start, between=between)
    nn_cost = path_cost(nn, start=start, between=between, end=end)
    best = two_opt(nn, start=start, between=between, end=end)
    return best, nn_cost, path_cost(best, start=start, between=between, end=end)


__all__ = ["nearest_neighbour", "path_cost", "plan_order", "two_opt"]
