"""Step 3, keypoint clustering: mean shift of each model's matches in image space.

Spatially close matches of one model are likely to come from the same instance, so each cluster is
searched for objects on its own (and on its own worker) in the coarse pass.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.detect.config import ClusteringConfig
from common.detect.matching import Matches


@dataclass
class Cluster:
    """A group of matches of one model: ``idx`` into the frame's Matches, with their image points ``xy``
    and object points ``xyz``. ``id`` is stable for a given input (it seeds the cluster's RANSAC).
    ``prior`` (1, 6: rvec, tvec) is the pose a merged cluster was gathered by (step 5), (0, 6) for none."""
    id: int
    model: int
    idx: np.ndarray
    xy: np.ndarray
    xyz: np.ndarray
    prior: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))

    @property
    def size(self) -> int:
        return len(self.idx)


def mean_shift(points: np.ndarray, radius: float, merge_radius: float, max_iterations: int = 100,
               tol: float = 0.5) -> np.ndarray:
    """Flat-kernel mean shift; returns a cluster label (0..C-1) for every point.

    Seeds (one per occupied cell of a grid of ``radius / 4`` cells, at the mean of its points) climb to
    modes of the point density within ``radius``; modes closer than ``merge_radius`` are merged, the
    densest first, and every point takes the label of the mode nearest to it.

    Reference: D. Comaniciu and P. Meer, "Mean shift: a robust approach toward feature space analysis",
    IEEE PAMI 2002 (grid seeding as in scikit-learn's ``bin_seeding``).
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros(0, np.int64)
    cell = np.floor(pts / (radius / 4.0)).astype(np.int64)
    cell -= cell.min(axis=0)
    # One key per cell, in (x, y) lexicographic order, like np.unique over rows but much cheaper.
    _, inverse = np.unique(cell[:, 0] * (cell[:, 1].max() + 1) + cell[:, 1], return_inverse=True)
    counts = np.bincount(inverse).astype(np.float64)
    modes = np.stack([np.bincount(inverse, pts[:, d]) for d in range(2)], axis=1) / counts[:, None]
    window = _window(pts, radius)
    homogeneous = np.hstack([pts, np.ones((len(pts), 1))])
    active = np.arange(len(modes))
    for _ in range(max_iterations):
        new = np.empty((len(active), 2))
        for rows in _blocks(len(active), len(pts)):  # seeds x points in bounded blocks: memory stays flat
            sums = window(modes[active[rows]]).astype(np.float64) @ homogeneous  # sum of x, sum of y, count
            new[rows] = sums[:, :2] / np.maximum(sums[:, 2:], 1.0)
        step = new - modes[active]
        moved = np.einsum("ij,ij->i", step, step) > tol * tol
        modes[active] = new
        active = active[moved]
        if len(active) == 0:
            break
    density = np.concatenate([np.count_nonzero(window(modes[rows]), axis=1)
                              for rows in _blocks(len(modes), len(pts))])
    order = np.lexsort((np.arange(len(modes)), -density))
    ranked = modes[order]
    taken = np.zeros(len(order), bool)
    centres = []
    for rows in _blocks(len(ranked), len(ranked)):
        near = _sq_dists(ranked[rows], ranked) <= merge_radius ** 2
        for j in range(rows.start, rows.stop):  # densest first; a mode near an accepted centre is merged into it
            if not taken[j]:
                centres.append(j)
                taken |= near[j - rows.start]
    labels = np.empty(len(pts), np.int64)
    for rows in _blocks(len(pts), len(centres)):
        labels[rows] = np.argmin(_sq_dists(pts[rows], ranked[centres]), axis=1)
    return labels


BLOCK_ELEMENTS = 1 << 22  # 4 M entries of a (rows, columns) matrix: 32 MB as float64


def _blocks(rows: int, columns: int):
    """Slices of ``rows`` such that each block of a (rows, columns) matrix holds about BLOCK_ELEMENTS."""
    step = max(1, BLOCK_ELEMENTS // max(columns, 1))
    return [slice(a, min(a + step, rows)) for a in range(0, rows, step)]


def _window(pts: np.ndarray, radius: float):
    """A function of seeds (S, 2) giving which of ``pts`` lie within ``radius`` of each: (S, N) bool.

    |s - p|^2 <= r^2 is tested as 2 s.p - |p|^2 >= |s|^2 - r^2, one matrix product with the lifted points.
    """
    lifted = np.vstack([2.0 * pts.T, -np.einsum("ij,ij->i", pts, pts)])

    def within(seeds: np.ndarray) -> np.ndarray:
        g = np.hstack([seeds, np.ones((len(seeds), 1))]) @ lifted
        return g >= (np.einsum("ij,ij->i", seeds, seeds) - radius * radius)[:, None]

    return within


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances between the rows of a (n, d) and b (m, d)."""
    return np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :] - 2.0 * (a @ b.T)


def cluster_matches(matches: Matches, config: ClusteringConfig = ClusteringConfig()) -> list[Cluster]:
    """Mean-shift clusters of each model's matches, dropping clusters under ``config.min_points``.

    Clusters come ordered by model, then by decreasing size, and are numbered in that order.
    """
    clusters: list[Cluster] = []
    models, starts = np.unique(matches.model, return_index=True)
    ends = np.append(starts[1:], len(matches))
    for model, a, b in zip(models, starts, ends):
        if b - a < config.min_points:
            continue
        labels = mean_shift(matches.xy[a:b], config.radius, config.merge_radius, config.max_iterations)
        groups = [np.nonzero(labels == lab)[0] + a for lab in range(labels.max() + 1)]
        groups = [g for g in groups if len(g) >= config.min_points]
        groups.sort(key=lambda g: (-len(g), int(g[0])))
        for g in groups:
            clusters.append(Cluster(len(clusters), int(model), g, matches.xy[g], matches.xyz[g]))
    return clusters
