"""The end of step 7, verification: each final pose looks for more of its object's points, is refitted on
them, and is dropped when its points still leave it undetermined.

Matching (step 2) tests every keypoint against the whole database; a small or distant object's keypoints
often fail there (a near rival elsewhere in the database), and the few that pass fix its depth along the
line of sight only to a few percent. Once a pose is known, the rivals that matter are few: guided matching
(R. Hartley, A. Zisserman, "Multiple View Geometry", 2nd ed., section 11.3; ORB-SLAM's search by projection)
projects the model under the pose and gives each image keypoint the model point of nearest descriptor among
those facing the camera and projecting within the fine pass's error bound of it, when it passes the ratio
test against the next different point there and is no farther in descriptor space than the farthest match
the pose was found with. The pose is then refitted on its old and new points (``pose.consensus_refine``,
the same bound), and kept when ``pose.pose_uncertainty`` leaves its position within
``max_position_sigma`` of its distance. A pose aligned on its face's pixels (step 7's
``appearance.resolve_plane_poses``) is judged by its points and its pixels together, their information
matrices added (``appearance.FaceAlignment.information``): the pixels fix it where a few keypoints on a
patch of the face do not (a 98 px card 58 degrees from face-on, 11 keypoints on a 15 px patch, its face
aligned 1.1% of its distance off: its keypoints alone left it free by 3.1% and dropped it).

Where the models know their surface normals (the builders' models), a point on a surface the pose turns
away from the camera cannot be seen: such a match is no evidence for the pose, and the pose is refitted
without it before its uncertainty is judged (a single wrong match on a box's far side can otherwise pin an
undetermined pose 30 degrees off).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from common.detect.config import RansacConfig, VerificationConfig
from common.detect.features import Features
from common.detect.geometry import facing_camera, project_points, reprojection_errors_sq
from common.detect.matching import Matches
from common.detect.pose import Hypothesis, consensus_refine, distinct_points, pose_uncertainty
from common.models.database import ModelDatabase, normalized_descriptors

if TYPE_CHECKING:  # scipy.spatial takes ~260 ms to import, in every stage process: it is imported when used
    from scipy.spatial import cKDTree

PAIR_CHUNK = 65_536  # pairs whose descriptor distances are computed at once (65k x 128 floats: 32 MiB)


def descriptor_distances_sq(a: np.ndarray, b: np.ndarray, rows_a: np.ndarray, rows_b: np.ndarray) -> np.ndarray:
    """Squared distances between unit rows ``a[rows_a[i]]`` and ``b[rows_b[i]]``, pair by pair."""
    out = np.empty(len(rows_a), np.float32)
    for s in range(0, len(rows_a), PAIR_CHUNK):
        ia, ib = rows_a[s:s + PAIR_CHUNK], rows_b[s:s + PAIR_CHUNK]
        out[s:s + PAIR_CHUNK] = 2.0 - 2.0 * np.einsum("ij,ij->i", a[ia], b[ib])
    return np.maximum(out, 0.0)


def guided_matches(keypoints: cKDTree, unit: np.ndarray, db: ModelDatabase, h: Hypothesis, K: np.ndarray,
                   matched: np.ndarray, max_distance_sq: float, radius: float, ratio: float,
                   same_point_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences found by projecting model ``h.model`` under ``h``'s pose: (feature indices, database
    rows). ``keypoints`` is the tree of the frame's keypoints, ``unit`` their descriptors as unit rows;
    keypoints where ``matched`` is set are left out. A keypoint takes the model point of nearest descriptor
    among those facing the camera (``geometry.facing_camera``) and projecting within ``radius`` px, when its
    squared distance is at most ``max_distance_sq`` and ``ratio`` times that of the next point there more
    than ``same_point_m`` from it."""
    none = np.zeros(0, np.int64), np.zeros(0, np.int64)
    start, stop = int(db.offsets[h.model]), int(db.offsets[h.model + 1])
    uv, z = project_points(K, h.rvec, h.tvec, db.points[start:stop])
    seen = facing_camera(h.rvec, h.tvec, db.points[start:stop], db.normals[start:stop])
    front = np.nonzero((z > 0) & seen)[0]
    if len(front) == 0:
        return none
    from scipy.spatial import cKDTree
    pairs = keypoints.sparse_distance_matrix(cKDTree(uv[front]), radius, output_type="ndarray")
    query = pairs["i"].astype(np.int64)
    keep = ~matched[query]
    query, row = query[keep], start + front[pairs["j"][keep].astype(np.int64)]
    if len(query) == 0:
        return none
    dist = descriptor_distances_sq(unit, db.descriptors, query, row)
    order = np.lexsort((row, dist, query))  # by keypoint, then distance (ties: lower row)
    query, row, dist = query[order], row[order], dist[order]
    first = np.r_[True, query[1:] != query[:-1]]
    group = np.cumsum(first) - 1
    best = np.nonzero(first)[0]
    far = np.nonzero(np.sum((db.points[row] - db.points[row[best[group]]]) ** 2, axis=1) > same_point_m ** 2)[0]
    groups, at = np.unique(group[far], return_index=True)  # each keypoint's nearest different point
    second = np.full(len(best), np.inf, np.float32)
    second[groups] = dist[far[at]]
    ok = (dist[best] <= max_distance_sq) & (dist[best] <= ratio * second)
    return query[best[ok]], row[best[ok]]


def verify_pose(h: Hypothesis, frame: "GuidedSearch", db: ModelDatabase, matches: Matches,
                K: np.ndarray, fine: RansacConfig, config: VerificationConfig,
                same_point_m: float, face: np.ndarray | None = None) -> tuple[Hypothesis, np.ndarray, np.ndarray] | None:
    """One hypothesis verified (``verify_poses``): (the refitted hypothesis, its guided matches' feature
    indices and database rows), or None when it is dropped. The hypothesis' support is its own matches.
    Only a pose its own inliers leave freer than ``config.guided_above`` of its distance looks for more
    points: one determined better than that moves within its noise (and costs 1-2 ms a pose). A pose
    aligned on its face's pixels (``face``: what they know of it, ``FaceAlignment.information``) is given
    its guided matches but not refitted, and judged by its points and its pixels together."""
    rvec, tvec, support, fixed = h.rvec, h.tvec, h.support, face is not None
    seen = facing_camera(rvec, tvec, matches.xyz[support], db.normals[matches.row[support]])
    support = support[seen]  # not the matches on surfaces turned away
    if not (fixed or seen.all()):  # refit on the rest
        err = reprojection_errors_sq(K, rvec, tvec, matches.xyz[support], matches.xy[support])
        refined = consensus_refine(matches.xyz.astype(np.float64), matches.xy.astype(np.float64), K, support,
                                   support[err < fine.max_error_sq], rvec, tvec, fine, widths=(), rounds=1)
        if refined is None or distinct_points(matches.xy[refined[2]]) < fine.min_inliers:
            return None
        rvec, tvec, _ = refined
    err = reprojection_errors_sq(K, rvec, tvec, matches.xyz[support], matches.xy[support])
    inliers = support[err < fine.max_error_sq]
    xyz, xy = matches.xyz[inliers].astype(np.float64), matches.xy[inliers].astype(np.float64)
    query = row = np.zeros(0, np.int64)
    position, _ = pose_uncertainty(xyz, xy, K, rvec, tvec, face)
    if config.guided and len(inliers) and position > config.guided_above * float(np.linalg.norm(tvec)):
        features, (keypoints, unit) = frame.features, frame.get()
        own = descriptor_distances_sq(unit, db.descriptors, matches.query[inliers], matches.row[inliers])
        matched = np.zeros(len(features), bool)
        matched[matches.query[inliers]] = True
        query, row = guided_matches(keypoints, unit, db, h, K, matched, float(own.max()),
                                    float(np.sqrt(fine.max_error_sq)), config.ratio, same_point_m)
        xyz = np.concatenate([xyz, db.points[row]]).astype(np.float64)
        xy = np.concatenate([xy, features.xy[query]]).astype(np.float64)
        everything = np.arange(len(xyz))  # all within the bound already: one LM, then the consensus
        refined = (rvec, tvec, everything) if fixed else consensus_refine(
            xyz, xy, K, everything, everything, rvec, tvec, fine, widths=(), rounds=1)
        if refined is None:
            return None
        rvec, tvec, consensus = refined
        guided = consensus[consensus >= len(inliers)] - len(inliers)
        query, row, xyz, xy = query[guided], row[guided], xyz[consensus], xy[consensus]
        position, _ = pose_uncertainty(xyz, xy, K, rvec, tvec, face)
    if 0 < config.max_position_sigma * float(np.linalg.norm(tvec)) < position:
        return None
    return Hypothesis(h.model, rvec, tvec, support, h.score), query, row


class GuidedSearch:
    """The frame's keypoint tree and unit descriptors, made on first use (most frames need neither)."""

    def __init__(self, features: Features):
        self.features, self._made = features, None

    def get(self) -> tuple[cKDTree, np.ndarray]:
        if self._made is None:
            from scipy.spatial import cKDTree
            self._made = cKDTree(self.features.xy), normalized_descriptors(self.features.descriptors)
        return self._made


def verify_poses(features: Features, db: ModelDatabase, matches: Matches, hypotheses: list[Hypothesis],
                 K: np.ndarray, fine: RansacConfig, config: VerificationConfig,
                 same_point_m: float, faces: list[np.ndarray | None] | None = None) -> tuple[Matches, list[Hypothesis]]:
    """Each final hypothesis with guided matches added (``guided_matches``; off when ``config.guided`` is
    false), refitted unless aligned on a face (``faces``: what its pixels know of each pose, or None), and
    kept when determined (``verify_pose``). Returns the frame's
    matches with the guided ones appended (each kept hypothesis' ``support`` indexes them) and the kept
    hypotheses, in their order. (A thread pool over the hypotheses was measured no faster: most of the work
    holds the GIL.)"""
    args = (GuidedSearch(features), db, matches, K, fine, config, same_point_m)
    faces = faces or [None] * len(hypotheses)
    kept, queries, rows, count = [], [matches.query], [matches.row], len(matches)
    for result in (verify_pose(h, *args, f) for h, f in zip(hypotheses, faces)):
        if result is None:
            continue
        h, query, row = result
        h.support = np.concatenate([h.support, count + np.arange(len(query))])
        kept.append(h)
        queries.append(query)
        rows.append(row)
        count += len(query)
    if count == len(matches):
        return matches, kept
    query, row = np.concatenate(queries), np.concatenate(rows)
    added = slice(len(matches), None)
    return Matches(query, row, db.model_of_row[row].astype(matches.model.dtype),
                   np.concatenate([matches.xy, features.xy[query[added]]]).astype(np.float32),
                   np.concatenate([matches.xyz, db.points[row[added]]]).astype(np.float32)), kept
