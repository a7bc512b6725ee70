"""Assignment of clusters to RANSAC/LM workers: best-fit decreasing by cluster size (paper section VI-C).

Cluster size (its number of correspondences) estimates its cost. Clusters are taken largest first and each
goes to the worker whose load is smallest so far, the one it fits best: on identical workers this is
Graham's longest-processing-time rule, whose makespan is at most (4/3 - 1/(3m)) of the optimum. A short
local search then moves or swaps clusters off the most loaded worker while that lowers its load; it also
runs from the plain round-robin plan and the better result is kept, so the plan is never worse than
round-robin either.
"""
from __future__ import annotations

import heapq


def assign_clusters(sizes: list[int], workers: list[str]) -> dict[str, list[int]]:
    """Cluster indices for each worker (every index exactly once). Deterministic: ties go to the earlier
    worker and, among equal sizes, to the lower index."""
    if not workers:
        raise ValueError("no live workers to assign clusters to")
    best_fit: list[list[int]] = [[] for _ in workers]
    heap = [(0, i) for i in range(len(workers))]
    for c in sorted(range(len(sizes)), key=lambda i: (-sizes[i], i)):
        load, i = heapq.heappop(heap)
        best_fit[i].append(c)
        heapq.heappush(heap, (load + sizes[c], i))
    round_robin = [list(range(i, len(sizes), len(workers))) for i in range(len(workers))]
    plans = [_improve(sizes, best_fit), _improve(sizes, round_robin)]
    groups = min(plans, key=lambda g: max(sum(sizes[c] for c in cs) for cs in g))
    return {w: sorted(g, key=lambda c: (-sizes[c], c)) for w, g in zip(workers, groups)}


def _improve(sizes: list[int], groups: list[list[int]], rounds: int = 100) -> list[list[int]]:
    """Move one cluster, or swap two, between the most loaded worker and another while that lowers the
    larger of the two loads (so the makespan never grows); returns the groups, changed in place."""
    for _ in range(rounds):
        loads = [sum(sizes[c] for c in g) for g in groups]
        top = max(range(len(groups)), key=lambda i: (loads[i], -i))
        best = None  # (new larger load of the pair, other worker, cluster out of top, cluster into top)
        for other in range(len(groups)):
            if other == top:
                continue
            for a in groups[top]:
                for b in [None, *groups[other]]:
                    delta = sizes[a] - (sizes[b] if b is not None else 0)
                    if delta <= 0:
                        continue
                    worst = max(loads[top] - delta, loads[other] + delta)
                    if worst < loads[top] and (best is None or worst < best[0]):
                        best = (worst, other, a, b)
        if best is None:
            break
        _, other, a, b = best
        groups[top].remove(a)
        groups[other].append(a)
        if b is not None:
            groups[other].remove(b)
            groups[top].append(b)
    return groups


def makespan(sizes: list[int], assignment: dict[str, list[int]]) -> int:
    """The largest total cost any worker gets."""
    return max((sum(sizes[c] for c in cs) for cs in assignment.values()), default=0)
