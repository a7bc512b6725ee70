"""Steps 4 and 6, coarse and fine object detection: RANSAC + Levenberg-Marquardt on one cluster.

MOPED's original drew 5- or 6-point samples and ran LM from a random initial pose on each. Here OpenCV's
RANSAC solves each sample with the minimal AP3P solver (Ke and Roumeliotis, CVPR 2017; a 4th point picks
among its solutions); the winner's consensus gets a pose from SQPnP and is then optimised locally: LM on the
consensus, the consensus under the refined pose, and again (``consensus_refine``). Up to ``config.max_objects`` objects are taken from one
cluster, removing each one's points before the next. Why not OpenCV's USAC loop, nor RANSAC's own final
pose: README, "Parameters".
"""
from __future__ import annotations

import time
from concurrent.futures import Executor
from dataclasses import dataclass, field

import cv2
import numpy as np

from common.detect.clustering import Cluster
from common.detect.config import RansacConfig
from common.detect.geometry import (point_keys, reprojection_errors_sq, rotation_angle_deg, rvec_angle_deg,
                                    rvec_to_matrix)


@dataclass
class Hypothesis:
    """A pose of one model instance: (rvec, tvec) takes object points into the camera frame.
    ``support`` indexes the frame's Matches; ``score`` is filled in by the merging steps. ``mirror``
    (6,: rvec, tvec) is set when the support is a plane that fits this pose and that one about equally
    well (``ambiguous_mirror``): step 7 then picks one by the plane's appearance, or neither."""
    model: int
    rvec: np.ndarray
    tvec: np.ndarray
    support: np.ndarray
    score: float = 0.0
    mirror: np.ndarray = field(default_factory=lambda: np.zeros(0))


def ransac_seed(seed: int, pass_index: int, cluster_id: int, attempt: int) -> int:
    """The seed of one RANSAC run: a function of the user's seed and the cluster alone, so that any worker,
    in any process, draws the same samples for the same cluster. (OpenCV's RANSAC draws from a fixed RNG
    state; the run's points are shuffled by this seed.)"""
    h = (seed * 1_000_003 + pass_index * 10_007 + cluster_id * 101 + attempt) & 0x7FFFFFFF
    return h or 1


def ransac_iterations(n: int, config: RansacConfig, sample: int = 4) -> int:
    """RANSAC's stopping rule at the smallest inlier ratio that can still make a hypothesis: with ``n``
    points of which at least ``min_inliers`` are inliers, the draws of ``sample`` points that find an
    all-inlier one with ``confidence``; at most ``iterations``. A small cluster needs a handful of draws."""
    w = min(1.0, config.min_inliers / max(n, 1))
    if w >= 1.0:
        return 1
    need = np.log(1.0 - config.confidence) / np.log1p(-(w ** sample))
    return int(max(1, min(config.iterations, np.ceil(need))))


def refine_pose(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt minimisation of the reprojection error from (rvec, tvec)."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, 1e-6)
    rvec, tvec = cv2.solvePnPRefineLM(xyz.astype(np.float64), xy.astype(np.float64), K, None,
                                      rvec.reshape(3, 1).copy(), tvec.reshape(3, 1).copy(), criteria=criteria)
    return rvec.reshape(3), tvec.reshape(3)


def consensus_refine(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, candidates: np.ndarray, inliers: np.ndarray,
                     rvec: np.ndarray, tvec: np.ndarray, config: RansacConfig,
                     widths: tuple[float, ...] = (2.0,), rounds: int = 4):
    """Local optimisation of a RANSAC winner: LM on its consensus, then the consensus under the refined
    pose, again and again. The first rounds take in points up to ``widths`` times the error bound, so that
    a pose from a minimal sample of noisy points, or one caught in a nearby wrong minimum, is pulled by
    every point near it; the last ``rounds`` use the bound itself, until the consensus stops changing
    (after K. Lebeda, J. Matas, O. Chum, "Fixing the locally optimized RANSAC", BMVC 2012).
    Returns (rvec, tvec, consensus) or None when fewer than 4 points remain."""
    if len(inliers) < 4:
        return None
    for width in widths + (1.0,) * rounds:
        rvec, tvec = refine_pose(xyz[inliers], xy[inliers], K, rvec, tvec, config.lm_iterations)
        err = reprojection_errors_sq(K, rvec, tvec, xyz[candidates], xy[candidates])
        consensus = candidates[err < width * config.max_error_sq]
        if len(consensus) < 4:
            return None
        if width == 1.0 and np.array_equal(consensus, inliers):
            break
        inliers = consensus
    return rvec, tvec, consensus


def distinct_points(xy: np.ndarray) -> int:
    """How many distinct image positions ``xy`` holds (``geometry.point_keys``)."""
    return len(np.unique(point_keys(xy)))


def one_per_position(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, rvec: np.ndarray,
                     tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``xyz``, ``xy`` with one correspondence per distinct image position (``geometry.point_keys``): of
    those sharing a keypoint's position, the one nearest its reprojection under ``rvec``, ``tvec``. A
    keypoint SIFT describes at two orientations is one measurement of where that point is; counted twice,
    it would halve a statistic's variance for nothing."""
    order = np.argsort(reprojection_errors_sq(K, rvec, tvec, xyz, xy), kind="stable")
    _, first = np.unique(point_keys(xy[order]), return_index=True)
    keep = np.sort(order[first])
    return xyz[keep], xy[keep]


def is_planar(xyz: np.ndarray, tolerance: float = 0.01) -> bool:
    """Whether points (N, 3) lie on one plane: their thinnest spread under ``tolerance`` of their widest."""
    if len(xyz) < 4:
        return False
    s = np.linalg.svd(xyz - xyz.mean(axis=0), compute_uv=False)
    return bool(s[2] <= tolerance * s[0])


def other_plane_pose(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, candidates: np.ndarray, refined: tuple,
                     config: RansacConfig) -> tuple:
    """The better of a plane's two poses. A plane seen small or far is two-fold ambiguous: two poses, one
    tilted each way about the line of sight, project it almost alike, and LM keeps whichever RANSAC's sample
    fell near. When the consensus is planar, both of IPPE's solutions (T. Collins, A. Bartoli, "Infinitesimal
    plane-based pose estimation", IJCV 2014) are optimised locally as the winner was, and the one of lowest
    truncated cost over the cluster's points (MSAC) wins."""
    rvec, tvec, inl = refined
    if not is_planar(xyz[inl]):
        return refined
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(xyz[inl], xy[inl], K, None, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return refined
    best, best_cost = refined, msac_cost(xyz[candidates], xy[candidates], K, rvec, tvec, config.max_error_sq)
    for r, t in zip(rvecs[:n], tvecs[:n]):
        other = consensus_refine(xyz, xy, K, candidates, inl, r.reshape(3), t.reshape(3), config)
        if other is None or other[1][2] <= 0:
            continue
        cost = msac_cost(xyz[candidates], xy[candidates], K, other[0], other[1], config.max_error_sq)
        if cost < best_cost:
            best, best_cost = other, cost
    return best


def pose_uncertainty(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, rvec: np.ndarray,
                     tvec: np.ndarray, information: np.ndarray | None = None) -> tuple[float, float]:
    """How well the points ``xyz`` -> ``xy`` determine the pose ``rvec``, ``tvec`` optimised on them:
    (position sigma in metres, rotation sigma in degrees), each the standard deviation along the worst
    direction of the pose's covariance to first order, sigma^2 (J^T J)^-1 (J: the reprojection's Jacobian
    in (rvec, tvec); sigma^2: the residuals' sum of squares over their 2N - 6 degrees of freedom, which
    counts the consensus points near the error bound in full, as their pull on the pose does; R. Hartley,
    A. Zisserman, "Multiple View Geometry", 2nd ed., sections 5.1-5.2). Few points on a small patch leave
    the depth along the line of sight, or a rotation, free within the noise: the pose then fits its points
    and is still centimetres off. Each keypoint position counts once (``one_per_position``). ``information``
    (6, 6, in rvec and tvec steps) is what an independent measurement of the same pose knows of it (a
    face's pixels, ``appearance.FaceAlignment.information``): the inverse covariances add."""
    xyz, xy = one_per_position(xyz, xy, K, rvec, tvec)
    proj, J = cv2.projectPoints(xyz.astype(np.float64), np.asarray(rvec, np.float64).reshape(3, 1),
                                np.asarray(tvec, np.float64).reshape(3, 1), K, None)
    J = J[:, :6]
    residuals = (proj.reshape(-1, 2) - xy).ravel()
    variance = float(residuals @ residuals) / max(len(residuals) - 6, 1)
    if information is None:
        cov = variance * np.linalg.pinv(J.T @ J)
    else:
        cov = np.linalg.pinv(J.T @ J / max(variance, 1e-12) + information)
    position = float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:])[-1], 0.0)))
    rotation = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3])[-1], 0.0))))
    return position, rotation


def plane_ambiguity(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                    config: RansacConfig) -> tuple[float, float]:
    """How well the points ``xyz`` -> ``xy`` (the consensus of the pose ``rvec``, ``tvec``, optimised on
    them) tell a plane's two poses apart: (evidence, angle). The mirror is whichever of IPPE's two
    solutions, refined by LM on the points, ends farthest from the pose; ``angle`` (degrees) is the
    rotation between the two, ``evidence`` the mirror's cost (``msac_cost``) less the pose's over the noise
    variance: twice the log-likelihood ratio of the two under Gaussian noise. (inf, 0) when the points
    are not planar or LM from both solutions comes back to the pose (the mirror is no minimum). Each
    keypoint position counts once (``one_per_position``)."""
    return plane_mirror(xyz, xy, K, rvec, tvec, config)[:2]


def plane_mirror(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                 config: RansacConfig) -> tuple[float, float, np.ndarray | None]:
    """``plane_ambiguity``'s (evidence, angle) and the mirror pose (6,: rvec, tvec; None where there is
    none)."""
    xyz, xy = one_per_position(xyz, xy, K, rvec, tvec)
    if not is_planar(xyz) or len(xyz) < 7:
        return float("inf"), 0.0, None
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(xyz, xy, K, None, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return float("inf"), 0.0, None
    R = rvec_to_matrix(rvec)
    mirrors = []
    for r, t in zip(rvecs[:n], tvecs[:n]):
        r, t = refine_pose(xyz, xy, K, r.reshape(3), t.reshape(3), config.lm_iterations)
        if t[2] > 0:
            mirrors.append((rotation_angle_deg(R, rvec_to_matrix(r)), r, t))
    if not mirrors or max(m[0] for m in mirrors) < 1.0:
        return float("inf"), 0.0, None  # both solutions lead back to the pose: no mirror minimum
    angle, r, t = max(mirrors, key=lambda m: m[0])
    mirror = np.concatenate([r, t])
    return _evidence(xyz, xy, K, rvec, tvec, mirror, config.max_error_sq), angle, mirror


def keypoint_evidence(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, pose: np.ndarray, other: np.ndarray,
                      config: RansacConfig) -> float:
    """How much better the points ``xyz`` -> ``xy`` fit ``pose`` than ``other`` (each (6,): rvec, tvec):
    ``plane_ambiguity``'s evidence, for a given pair of poses (positive when ``pose`` fits better)."""
    rvec, tvec = np.asarray(pose[:3], np.float64), np.asarray(pose[3:], np.float64)
    xyz, xy = one_per_position(xyz, xy, K, rvec, tvec)
    return _evidence(xyz, xy, K, rvec, tvec, np.asarray(other, np.float64), config.max_error_sq)


def _evidence(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
              other: np.ndarray, max_error_sq: float) -> float:
    """``other``'s (6,) MSAC cost less the pose's, over the noise variance of the pose's residuals."""
    own = msac_cost(xyz, xy, K, rvec, tvec, max_error_sq)
    # The noise variance of the pose's residuals over their 2N - 6 degrees of freedom (as in
    # ``pose_uncertainty``); at least (0.2 px)^2, SIFT's own precision. Not their median: keypoints' errors
    # are heavy-tailed and partly shared (a blob matched at two scales, the same shift in every view of a
    # small tilted card), and a variance the tail does not widen let the few far points decide with evidence
    # of 15-100 for a mirror pose 35-81 degrees off; nor over all 2N residuals (too high by 2N / (2N - 6)).
    variance = max(own / max(2 * len(xyz) - 6, 1), 0.04)
    return (msac_cost(xyz, xy, K, other[:3], other[3:], max_error_sq) - own) / variance


def msac_cost(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
              max_error_sq: float) -> float:
    """Squared reprojection errors truncated at ``max_error_sq``, summed (P. Torr, A. Zisserman, "MLESAC",
    CVIU 2000): a pose's cost on a set of points, lower is better; outliers count the bound."""
    return float(np.sum(np.minimum(reprojection_errors_sq(K, rvec, tvec, xyz, xy), max_error_sq)))


def ambiguous_mirror(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                     config: RansacConfig) -> np.ndarray | None:
    """The mirror pose (6,: rvec, tvec) of a planar consensus that cannot tell its pose from it: the
    mirror is a second minimum (``plane_mirror``), less than ``min_evidence`` less likely; None otherwise.
    However near the mirror: a plane nearly face-on has its two poses a few degrees either side of its
    true one, and the keypoints' choice can then be further from it than the two are apart."""
    evidence, _, mirror = plane_mirror(xyz, xy, K, rvec, tvec, config)
    return mirror if evidence < config.min_evidence else None


def prior_refine(xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, candidates: np.ndarray, prior: np.ndarray,
                 config: RansacConfig):
    """``consensus_refine`` started from the pose ``prior`` (rvec, tvec) and its consensus among
    ``candidates``; None when fewer than 4 of them are consistent with it."""
    rvec, tvec = prior[:3].astype(np.float64), prior[3:].astype(np.float64)
    err = reprojection_errors_sq(K, rvec, tvec, xyz[candidates], xy[candidates])
    inliers = candidates[err < config.max_error_sq]
    if len(inliers) < 4:
        return None
    return consensus_refine(xyz, xy, K, candidates, inliers, rvec, tvec, config)


def near_pose(refined: tuple, prior: np.ndarray, max_deg: float = 2.0, max_relative: float = 0.01) -> bool:
    """Whether a refined pose (rvec, tvec, consensus) lies within ``max_deg`` and ``max_relative`` of its
    distance of the pose ``prior`` (rvec, tvec): LM from either ends in the same minimum, so the prior
    need not be refined again (on the real frames that is most clusters: 12 ms a frame otherwise)."""
    rvec, tvec = refined[0], refined[1]
    return (rvec_angle_deg(rvec, prior[:3]) < max_deg
            and float(np.linalg.norm(tvec - prior[3:])) < max_relative * float(np.linalg.norm(prior[3:])))


def better_of(a, b, xyz: np.ndarray, xy: np.ndarray, K: np.ndarray, max_error_sq: float):
    """Of two refined poses (rvec, tvec, consensus; either may be None), the one of lower ``msac_cost`` on
    the points ``xyz`` -> ``xy`` (``a`` on a tie)."""
    if a is None or b is None:
        return a if b is None else b
    return b if msac_cost(xyz, xy, K, b[0], b[1], max_error_sq) < msac_cost(xyz, xy, K, a[0], a[1], max_error_sq) else a


class DeadlineExceeded(RuntimeError):
    """The work went past its deadline (``stop_at``) and was given up."""


def estimate_cluster_poses(cluster: Cluster, K: np.ndarray, config: RansacConfig, seed: int = 0,
                           pass_index: int = 0, stop_at: float = float("inf")) -> list[Hypothesis]:
    """Object instances in one cluster: up to ``max_objects`` poses, each with at least ``min_inliers``
    correspondences under ``max_error_sq``; deterministic for a given (cluster, seed).

    A merged cluster's first object also starts from the pose the cluster was gathered by (``prior_refine``),
    and the better of that and RANSAC's pose is kept (``better_of``): RANSAC keeps the sample with the most
    inliers, and on a can's merged cluster that was a pose 31 mm off along the line of sight with 46,
    where the coarse pose, refined, had 45 and the lower cost, 2 mm from the truth.

    DeadlineExceeded when ``time.monotonic()`` passes ``stop_at`` between two objects' searches (a worker's
    deadline: by then its scheduler has given the cluster to another worker)."""
    xyz = cluster.xyz.astype(np.float64)
    xy = cluster.xy.astype(np.float64)
    remaining = np.arange(cluster.size)
    found: list[Hypothesis] = []
    for attempt in range(config.max_objects):
        if len(remaining) < max(config.min_inliers, 6):
            break
        if time.monotonic() > stop_at:
            raise DeadlineExceeded(f"cluster {cluster.id}: past the deadline after {attempt} of "
                                   f"{config.max_objects} searches")
        order = np.random.default_rng(ransac_seed(seed, pass_index, cluster.id, attempt)).permutation(remaining)
        try:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                xyz[order], xy[order], K, None, iterationsCount=ransac_iterations(len(order), config),
                reprojectionError=float(np.sqrt(config.max_error_sq)), confidence=config.confidence,
                flags=cv2.SOLVEPNP_AP3P)
        except cv2.error:
            break
        if not ok or inliers is None or len(inliers) < max(4, config.min_inliers - 2):
            break  # refinement takes in a point or two, hardly ever more (README, "Parameters")
        inl = np.sort(order[inliers.reshape(-1)])
        try:  # RANSAC's own pose (EPnP on its consensus) can be far off for flat objects: SQPnP instead
            _, rvec, tvec = cv2.solvePnP(xyz[inl], xy[inl], K, None, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:  # a degenerate consensus (e.g. repeated points): keep RANSAC's pose
            pass
        refined = consensus_refine(xyz, xy, K, remaining, inl, rvec, tvec, config)
        if attempt == 0 and len(cluster.prior) and not (refined is not None and near_pose(refined, cluster.prior[0])):
            refined = better_of(refined, prior_refine(xyz, xy, K, remaining, cluster.prior[0], config),
                                xyz[remaining], xy[remaining], K, config.max_error_sq)
        if refined is None:
            break
        refined = other_plane_pose(xyz, xy, K, remaining, refined, config)
        rvec, tvec, inl = refined
        if distinct_points(xy[inl]) < config.min_inliers or tvec[2] <= 0:
            break
        mirror = ambiguous_mirror(xyz[inl], xy[inl], K, rvec, tvec, config) if config.min_evidence > 0 else None
        found.append(Hypothesis(cluster.model, rvec, tvec, cluster.idx[inl],
                                mirror=np.zeros(0) if mirror is None else mirror))
        remaining = np.setdiff1d(remaining, inl, assume_unique=True)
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
