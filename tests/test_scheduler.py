"""Best-fit decreasing cluster assignment: completeness, the 4/3 bound, never worse than round-robin."""
import itertools

import numpy as np
import pytest

from common.detect.scheduler import assign_clusters, makespan


def optimum(sizes, m):
    best = None
    for labels in itertools.product(range(m), repeat=len(sizes)):
        loads = [0] * m
        for s, w in zip(sizes, labels):
            loads[w] += s
        best = max(loads) if best is None else min(best, max(loads))
    return best


def round_robin(sizes, workers):
    return {w: list(range(i, len(sizes), len(workers))) for i, w in enumerate(workers)}


@pytest.mark.parametrize("seed", range(60))
def test_every_cluster_once_within_four_thirds_of_optimum_and_no_worse_than_round_robin(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 4))
    sizes = [int(s) for s in rng.integers(7, 400, int(rng.integers(1, 9)))]
    workers = [f"w{i}" for i in range(m)]
    plan = assign_clusters(sizes, workers)
    assert sorted(c for cs in plan.values() for c in cs) == list(range(len(sizes)))
    opt = optimum(sizes, m)
    assert makespan(sizes, plan) <= (4 / 3 - 1 / (3 * m)) * opt + 1e-9
    assert makespan(sizes, plan) <= makespan(sizes, round_robin(sizes, workers))


def test_largest_clusters_spread_first_and_same_input_same_plan():
    plan = assign_clusters([10, 300, 200, 100], ["a", "b"])
    assert plan == {"a": [1, 0], "b": [2, 3]}
    assert assign_clusters([10, 300, 200, 100], ["a", "b"]) == plan


def test_no_workers_is_an_error():
    with pytest.raises(ValueError, match="no live workers"):
        assign_clusters([5], [])
