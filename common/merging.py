"""Steps 5 and 7, cluster merging and pose filtering: matches re-assigned to pose hypotheses by reprojection.

One object can be split over several clusters, and one instance can be found twice. Both are resolved by
the same rule: every match of a model is projected under every hypothesis of that model; a match whose
squared reprojection error is under ``max_error_sq`` supports that hypothesis and adds 1 / (err^2 + 1) to
its score; each match then goes to the supported hypothesis of highest score. A duplicate loses its matches
to the better hypothesis of the same instance and is dropped (fewer than ``min_points`` matches or a score
under ``min_score``); the survivors' matches are the merged clusters (step 5) or the final objects (step 7).
"""
from __future__ import annotations

import cv2
import numpy as np

from .clustering import Cluster
from .config import MergeConfig
from .geometry import project_points, reprojection_errors_sq
from .matching import Matches
from .pose import Hypothesis


def assign_matches(matches: Matches, hypotheses: list[Hypothesis], K: np.ndarray,
                   config: MergeConfig, rounds: int = 3) -> list[Hypothesis]:
    """Hypotheses with their support and score recomputed from all the frame's matches; weak ones dropped.

    Repeats the assignment (up to ``rounds`` times) while dropping a hypothesis frees matches for others.
    Output order: by model, then decreasing score.
    """
    out: list[Hypothesis] = []
    by_model: dict[int, list[Hypothesis]] = {}
    for h in hypotheses:
        by_model.setdefault(h.model, []).append(h)
    for model in sorted(by_model):
        idx = np.nonzero(matches.model == model)[0]
        hyps = by_model[model]
        err = np.stack([reprojection_errors_sq(K, h.rvec, h.tvec, matches.xyz[idx], matches.xy[idx]) for h in hyps])
        alive = np.ones(len(hyps), bool)
        for _ in range(rounds):
            consistent = (err < config.max_error_sq) & alive[:, None]
            contrib = np.where(consistent, 1.0 / (err + 1.0), 0.0)
            total = contrib.sum(axis=1)
            # Each match goes to the consistent hypothesis of highest total score (ties: lowest index).
            owner = np.argmax(np.where(consistent, total[:, None], -np.inf), axis=0)
            owned = (np.arange(len(hyps))[:, None] == owner[None, :]) & consistent
            counts = owned.sum(axis=1)
            scores = np.where(owned, contrib, 0.0).sum(axis=1)
            keep = alive & (counts >= config.min_points) & (scores >= config.min_score)
            if np.array_equal(keep, alive):
                break
            alive = keep
        survivors = [Hypothesis(h.model, h.rvec, h.tvec, idx[owned[j]], float(scores[j]))
                     for j, h in enumerate(hyps) if keep[j]]
        survivors.sort(key=lambda h: -h.score)
        out.extend(survivors)
    return out


def merge_clusters(matches: Matches, hypotheses: list[Hypothesis], K: np.ndarray,
                   config: MergeConfig) -> list[Cluster]:
    """Step 5: new clusters, one per surviving coarse hypothesis, holding every match consistent with it."""
    merged = assign_matches(matches, hypotheses, K, config)
    return [Cluster(i, h.model, h.support, matches.xy[h.support], matches.xyz[h.support])
            for i, h in enumerate(merged)]


def inside_silhouette(K: np.ndarray, h: Hypothesis, corners: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Which image points ``uv`` lie inside the convex hull of the hypothesis' projected bounding box."""
    proj, z = project_points(K, h.rvec, h.tvec, corners)
    if np.any(z <= 0):
        return np.zeros(len(uv), bool)
    hull = cv2.convexHull(proj.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    edges = np.roll(hull, -1, axis=0) - hull
    rel = uv[:, None, :] - hull[None, :, :]
    cross = edges[None, :, 0] * rel[:, :, 1] - edges[None, :, 1] * rel[:, :, 0]
    return np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)


def drop_explained(matches: Matches, hypotheses: list[Hypothesis], K: np.ndarray, corners: list[np.ndarray],
                   max_inside: float) -> list[Hypothesis]:
    """Drop a hypothesis when more than ``max_inside`` of its matches fall inside the silhouette of a
    higher-scoring hypothesis of the same model: two instances of one model cannot both show there, so
    the weaker is a mirror of the stronger's repeated texture, not a second object."""
    kept: list[Hypothesis] = []
    for h in sorted(hypotheses, key=lambda h: (h.model, -h.score)):
        uv = matches.xy[h.support].astype(np.float64)
        if not any(k.model == h.model and inside_silhouette(K, k, corners[h.model], uv).mean() > max_inside
                   for k in kept):
            kept.append(h)
    return kept


def filter_poses(matches: Matches, hypotheses: list[Hypothesis], K: np.ndarray,
                 config: MergeConfig, corners: list[np.ndarray] | None = None) -> list[Hypothesis]:
    """Step 7: the final objects, after duplicate hypotheses of one instance are merged away and weaker
    hypotheses inside a stronger one's silhouette (given the models' bounding-box ``corners``) dropped."""
    final = assign_matches(matches, hypotheses, K, config)
    if corners is None or config.max_inside >= 1.0:
        return final
    return drop_explained(matches, final, K, corners, config.max_inside)
