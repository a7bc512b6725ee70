"""Steps 4 and 6, coarse and fine object detection: RANSAC + Levenberg-Marquardt on one cluster.

MOPED's original drew 5- or 6-point samples and ran LM from a random initial pose on each; here each
RANSAC sample is solved by OpenCV's minimal P3P solver inside its seeded USAC loop and the best
hypothesis is refined by LM (``cv2.solvePnPRefineLM``) on its consistent points. Up to
``config.max_objects`` objects are taken from one cluster, removing each one's points before the next.
"""
from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass

import cv2
import numpy as np

from .clustering import Cluster
from .config import RansacConfig
from .geometry import reprojection_errors_sq


@dataclass
class Hypothesis:
    """A pose of one model instance: (rvec, tvec) takes object points into the camera frame.
    ``support`` indexes the frame's Matches; ``score`` is filled in by the merging steps."""
    model: int
    rvec: np.ndarray
    tvec: np.ndarray
    support: np.ndarray
    score: float = 0.0


def ransac_seed(seed: int, pass_index: int, cluster_id: int, attempt: int) -> int:
    """The RNG state of one RANSAC run: a function of the user's seed and the cluster alone, so that any
    worker, in any process, draws the same samples for the same cluster."""
    h = (seed * 1_000_003 + pass_index * 10_007 + cluster_id * 101 + attempt) & 0x7FFFFFFF
    return h or 1


def _usac_params(config: RansacConfig, state: int) -> cv2.UsacParams:
    p = cv2.UsacParams()
    p.threshold = float(np.sqrt(config.max_error_sq))
    p.confidence = config.confidence
    p.maxIterations = config.iterations
    p.randomGeneratorState = state
    p.sampler = cv2.SAMPLING_UNIFORM
    p.score = cv2.SCORE_METHOD_MSAC
    p.loMethod = cv2.LOCAL_OPTIM_NULL
    return p


def refine_pose(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt minimisation of the reprojection error from (rvec, tvec)."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, 1e-10)
    rvec, tvec = cv2.solvePnPRefineLM(xyz.astype(np.float64), xy.astype(np.float64), K, None,
                                      rvec.reshape(3, 1).copy(), tvec.reshape(3, 1).copy(), criteria=criteria)
    return rvec.reshape(3), tvec.reshape(3)


def estimate_cluster_poses(cluster: Cluster, K: np.ndarray, config: RansacConfig, seed: int = 0,
                           pass_index: int = 0) -> list[Hypothesis]:
    """Object instances in one cluster: up to ``max_objects`` poses, each with at least ``min_inliers``
    correspondences under ``max_error_sq``; deterministic for a given (cluster, seed)."""
    xyz = cluster.xyz.astype(np.float64)
    xy = cluster.xy.astype(np.float64)
    remaining = np.arange(cluster.size)
    found: list[Hypothesis] = []
    for attempt in range(config.max_objects):
        if len(remaining) < max(config.min_inliers, 6):
            break
        params = _usac_params(config, ransac_seed(seed, pass_index, cluster.id, attempt))
        try:
            ok, _, rvec, tvec, inliers = cv2.solvePnPRansac(xyz[remaining], xy[remaining], K, None, params=params)
        except cv2.error:
            break
        if not ok or inliers is None or len(inliers) < config.min_inliers:
            break
        inl = remaining[inliers.reshape(-1)]
        rvec, tvec = refine_pose(xyz[inl], xy[inl], K, rvec, tvec, config.lm_iterations)
        err = reprojection_errors_sq(K, rvec, tvec, xyz[remaining], xy[remaining])
        consistent = err < config.max_error_sq
        inl = remaining[consistent]
        if len(inl) < config.min_inliers or tvec[2] <= 0:
            break
        found.append(Hypothesis(cluster.model, rvec, tvec, cluster.idx[inl]))
        remaining = remaining[~consistent]
    return found


def estimate_poses(clusters: list[Cluster], K: np.ndarray, config: RansacConfig, seed: int = 0,
                   pass_index: int = 0, pool: Executor | None = None) -> list[Hypothesis]:
    """``estimate_cluster_poses`` over every cluster, results in cluster order.

    With a thread ``pool`` the clusters are submitted largest first (OpenCV releases the GIL), which is
    the greedy longest-first balance; seeding per cluster keeps the result independent of the threads.
    """
    if pool is None:
        return [h for c in clusters for h in estimate_cluster_poses(c, K, config, seed, pass_index)]
    order = sorted(range(len(clusters)), key=lambda i: -clusters[i].size)
    futures = {i: pool.submit(estimate_cluster_poses, clusters[i], K, config, seed, pass_index) for i in order}
    return [h for i in range(len(clusters)) for h in futures[i].result()]
