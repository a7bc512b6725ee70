"""The seven MOPED steps in one process: ``Detector.detect(image)``.

The zenoh stages (``stages/``) call the very same step functions, one per process; this module is the
reference composition and what ``moped detect`` runs.
"""
from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from common.detect.appearance import resolve_plane_poses
from common.detect.camera import Camera
from common.detect.clustering import cluster_matches
from common.detect.config import DetectorConfig
from common.detect.features import Features, extract_features, to_gray
from common.detect.geometry import matrix_to_quaternion, reprojection_errors_sq, rvec_to_matrix
from common.detect.matching import MatchIndex, Matches, match_features
from common.detect.merging import filter_poses, merge_clusters
from common.models.database import ModelDatabase
from common.detect.pose import Hypothesis, estimate_poses
from common.detect.verification import verify_poses

STEPS = ("extract", "match", "cluster", "coarse", "merge", "fine", "filter")


@dataclass
class Detection:
    """One recognised object instance: (R, t) take model points into the OpenCV camera frame (metres)."""
    model: str
    rvec: np.ndarray
    tvec: np.ndarray
    score: float
    inliers: int

    @property
    def quaternion(self) -> np.ndarray:
        """Rotation as (x, y, z, w), scalar last."""
        return matrix_to_quaternion(rvec_to_matrix(self.rvec))

    def to_json(self) -> dict:
        return {"model": self.model, "t": [float(v) for v in self.tvec],
                "q": [float(v) for v in self.quaternion], "score": float(self.score), "inliers": int(self.inliers)}


@dataclass
class DetectionResult:
    """Objects found in one image, with the time each step took (ms) and the correspondence counts."""
    objects: list[Detection]
    timings_ms: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def latency_ms(self) -> float:
        return sum(self.timings_ms.values())


def format_result(image: str, objects: list[Detection], timings_ms: dict, latency_ms: float,
                  as_json: bool, by: dict | None = None) -> str:
    """One image's result: the original MOPED's text form, or exactly one JSON line (with ``by``, which
    process ran each stage, when the graph made it)."""
    if as_json:
        line = {"image": image, "objects": [o.to_json() for o in objects], "latency_ms": round(latency_ms, 3),
                "timings_ms": {k: round(v, 3) for k, v in timings_ms.items()}}
        return json.dumps(line if by is None else {**line, "by": by})
    lines = [f"{image}: Found {len(objects)} objects"]
    for o in objects:
        t, q = o.tvec, o.quaternion
        lines.append(f"  {o.model}  translation [{t[0]:.6g} {t[1]:.6g} {t[2]:.6g}]  "
                     f"quaternion [{q[0]:.6g} {q[1]:.6g} {q[2]:.6g} {q[3]:.6g}]  score {o.score:.2f}")
    return "\n".join(lines)


def name_detections(names: list[str], matches: Matches, hypotheses: list[Hypothesis], K: np.ndarray,
                    inlier_error_sq: float) -> list[Detection]:
    """Final hypotheses as detections named ``names[model]``; ``inliers`` counts support under the fine
    pass's error bound."""
    out = []
    for h in hypotheses:
        err = reprojection_errors_sq(K, h.rvec, h.tvec, matches.xyz[h.support], matches.xy[h.support])
        out.append(Detection(names[h.model], h.rvec, h.tvec, h.score, int(np.sum(err < inlier_error_sq))))
    return out


def to_detections(db: ModelDatabase, matches: Matches, hypotheses: list[Hypothesis], K: np.ndarray,
                  inlier_error_sq: float) -> list[Detection]:
    """``name_detections`` with the database's model names."""
    return name_detections(db.names, matches, hypotheses, K, inlier_error_sq)


def final_objects(db: ModelDatabase, features: Features, matches: Matches, fine: list[Hypothesis],
                  camera: Camera, config: DetectorConfig, corners: list[np.ndarray],
                  gray: np.ndarray | None) -> list[Detection]:
    """Step 7 on the fine pass's hypotheses: ``resolve_plane_poses`` (on the frame's grayscale image
    ``gray``; None drops every two-fold ambiguous plane), ``filter_poses``, then ``verify_poses`` (which
    leaves the poses aligned on a face as they are, and weighs what the face's pixels know of them), as
    detections (the in-process pipeline and the filtering stage both end a frame here)."""
    K = camera.K
    fine, faces = resolve_plane_poses(fine, db, matches, gray, camera, config.fine)
    final = filter_poses(matches, fine, K, config.filter, corners)
    on_face = [(h, f) for h, f in zip(fine, faces) if f is not None]
    known = [next((f for a, f in on_face if h.model == a.model and np.array_equal(h.rvec, a.rvec)
                   and np.array_equal(h.tvec, a.tvec)), None) for h in final]  # filtering copies the poses it keeps
    verified, final = verify_poses(features, db, matches, final, K, config.fine, config.verification,
                                   config.matching.same_point_m, known)
    return to_detections(db, verified, final, K, config.fine.max_error_sq)


class Detector:
    """Recognition and pose estimation of every instance of the database's models in an image."""

    def __init__(self, db: ModelDatabase, camera: Camera, config: DetectorConfig = DetectorConfig()):
        self.db = db
        self.camera = camera
        self.config = config
        self.index = MatchIndex(db, config.matching)
        self.corners = [m.bbox_corners() for m in db.models]
        self.pool = ThreadPoolExecutor(config.threads) if config.threads > 1 else None

    def detect(self, image: np.ndarray) -> DetectionResult:
        """Run the seven steps on one decoded image (grayscale or BGR)."""
        cfg, K = self.config, self.camera.K
        timings: dict[str, float] = {}
        clock = time.perf_counter()

        def lap(step: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timings[step] = (now - clock) * 1000.0
            clock = now

        gray = to_gray(image)
        features = extract_features(gray, cfg.extraction, self.camera)
        lap("extract")
        matches = match_features(features, self.index)
        lap("match")
        clusters = cluster_matches(matches, cfg.clustering)
        lap("cluster")
        coarse = estimate_poses(clusters, K, cfg.coarse, cfg.seed, pass_index=0, pool=self.pool)
        lap("coarse")
        merged = merge_clusters(matches, coarse, K, cfg.merge)
        lap("merge")
        fine = estimate_poses(merged, K, cfg.fine, cfg.seed, pass_index=1, pool=self.pool)
        lap("fine")
        objects = final_objects(self.db, features, matches, fine, self.camera, cfg, self.corners, gray)
        lap("filter")
        counts = {"features": len(features), "matches": len(matches),
                  "clustered": int(sum(c.size for c in clusters)), "clusters": len(clusters),
                  "coarse": len(coarse), "merged": len(merged), "final_matches": int(sum(o.inliers for o in objects))}
        return DetectionResult(objects, timings, counts)
