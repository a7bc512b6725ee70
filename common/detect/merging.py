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

from common.detect.clustering import Cluster
from common.detect.config import MergeConfig
from common.detect.geometry import point_keys, project_points, reprojection_errors_sq
from common.detect.matching import Matches
from common.detect.pose import Hypothesis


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
    """Step 5: new clusters, one per surviving coarse hypothesis, holding every match consistent with it
    and that hypothesis' pose (``Cluster.prior``)."""
    merged = assign_matches(matches, hypotheses, K, config)
    return [Cluster(i, h.model, h.support, matches.xy[h.support], matches.xyz[h.support],
                    np.concatenate([h.rvec, h.tvec]).astype(np.float64).reshape(1, 6))
            for i, h in enumerate(merged)]


def silhouette(K: np.ndarray, h: Hypothesis, corners: np.ndarray) -> np.ndarray | None:
    """The convex hull (H, 2) of the hypothesis' projected bounding box; None if it reaches behind the camera."""
    proj, z = project_points(K, h.rvec, h.tvec, corners)
    if np.any(z <= 0):
        return None
    return cv2.convexHull(proj.astype(np.float32)).reshape(-1, 2).astype(np.float64)


def coverage(K: np.ndarray, h: Hypothesis, corners: np.ndarray, uv: np.ndarray) -> float:
    """Area of the convex hull of the support points ``uv`` over the area of the hypothesis' silhouette."""
    hull = silhouette(K, h, corners)
    if hull is None or len(uv) < 3:
        return 0.0
    support = cv2.contourArea(cv2.convexHull(uv.astype(np.float32)))
    return float(support / max(cv2.contourArea(hull.astype(np.float32)), 1e-9))


def inside_silhouette(K: np.ndarray, h: Hypothesis, corners: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Which image points ``uv`` lie inside the hypothesis' silhouette."""
    hull = silhouette(K, h, corners)
    out = np.zeros(len(uv), bool)
    if hull is None:
        return out
    lo, hi = hull.min(axis=0), hull.max(axis=0)
    near = np.nonzero(np.all((uv >= lo) & (uv <= hi), axis=1))[0]  # the hull's bounding box first: cheap
    edges = np.roll(hull, -1, axis=0) - hull
    rel = uv[near, None, :] - hull[None, :, :]
    cross = edges[None, :, 0] * rel[:, :, 1] - edges[None, :, 1] * rel[:, :, 0]
    out[near] = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
    return out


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


def drop_shared(matches: Matches, hypotheses: list[Hypothesis], min_points: int) -> list[Hypothesis]:
    """Drop a hypothesis left with fewer than ``min_points`` image points of its own once every stronger
    hypothesis (of any model) has claimed its points: one image point shows one object, so a weak object
    supported by the points of a stronger one is a look-alike of it, not a second object. Points, not
    features: SIFT gives one keypoint several descriptors (one per orientation), which are one piece of
    evidence."""
    points = point_keys(matches.xy)
    claimed = np.zeros(0, np.int64)
    kept = []
    for h in sorted(hypotheses, key=lambda h: -h.score):
        own = np.unique(points[h.support])
        if np.count_nonzero(~np.isin(own, claimed)) >= min_points:
            kept.append(h)
            claimed = np.union1d(claimed, own)
    return [h for h in hypotheses if any(h is k for k in kept)]


def filter_poses(matches: Matches, hypotheses: list[Hypothesis], K: np.ndarray,
                 config: MergeConfig, corners: list[np.ndarray] | None = None) -> list[Hypothesis]:
    """Step 7: the final objects, after duplicate hypotheses of one instance are merged away and look-alikes
    living on a stronger object's image features are dropped; given the models' bounding-box ``corners``,
    hypotheses whose support covers too little of their silhouette, or lies inside a stronger one's
    silhouette, are dropped too."""
    final = assign_matches(matches, hypotheses, K, config)
    if corners is not None:
        final = [h for h in final
                 if coverage(K, h, corners[h.model], matches.xy[h.support].astype(np.float64)) >= config.min_coverage]
    final = drop_shared(matches, final, config.min_points)
    if corners is None or config.max_inside >= 1.0:
        return final
    return drop_explained(matches, final, K, corners, config.max_inside)
