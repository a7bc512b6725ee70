"""Pipeline variants the paper compares against MOPED's own: single-pass pose estimation (Fig. 6) and
binary-descriptor detectors (ORB, AKAZE) in place of SIFT (Table I).

Both run the project's steps 3-7 (``common/``) unchanged; only the composition or steps 1-2 differ.
"""
from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np

from common.detect.camera import Camera
from common.detect.clustering import cluster_matches
from common.detect.config import INDEX_SEED, DetectorConfig
from common.detect.features import extract_features, to_gray
from common.detect.geometry import box_corners
from common.detect.matching import Matches, match_features
from common.detect.merging import filter_poses, merge_clusters
from common.detect.pipeline import DetectionResult, Detector, name_detections, to_detections
from common.detect.pose import estimate_poses
from common.models.builders import card_points

_FLANN_LSH = 6


def single_pass(detector: Detector, image: np.ndarray) -> DetectionResult:
    """Steps 1-3, one RANSAC + LM pass with the fine pass's settings (iterations, LM iterations, error bound,
    inliers) and the coarse pass's objects per cluster, then pose filtering: no merging, no second pass."""
    cfg, K = detector.config, detector.camera.K
    one = dataclasses.replace(cfg.fine, max_objects=cfg.coarse.max_objects)
    t = [time.perf_counter()]
    features = extract_features(to_gray(image), cfg.extraction, detector.camera)
    t.append(time.perf_counter())
    matches = match_features(features, detector.index)
    t.append(time.perf_counter())
    clusters = cluster_matches(matches, cfg.clustering)
    t.append(time.perf_counter())
    poses = estimate_poses(clusters, K, one, cfg.seed, pass_index=0, pool=detector.pool)
    t.append(time.perf_counter())
    final = filter_poses(matches, poses, K, cfg.filter, detector.corners)
    objects = to_detections(detector.db, matches, final, K, cfg.fine.max_error_sq)
    t.append(time.perf_counter())
    steps = ("extract", "match", "cluster", "pose", "filter")
    return DetectionResult(objects, {s: (b - a) * 1000 for s, a, b in zip(steps, t, t[1:])},
                           {"features": len(features), "matches": len(matches), "clusters": len(clusters)})


def make_binary_feature(kind: str, frame: bool):
    """OpenCV's ORB (the fastest in the pip build) or AKAZE; ORB keeps up to 16000 keypoints per frame (about
    SIFT's count on the far Zoom board) and 1000 per card face."""
    if kind == "orb":
        return cv2.ORB_create(nfeatures=16000 if frame else 1000, scaleFactor=1.2, nlevels=8)
    if kind == "akaze":
        return cv2.xfeatures2d.AKAZE_create()
    raise ValueError(f"unknown detector '{kind}'")


class BinaryDetector:
    """Planar-card detector with ORB or AKAZE features: models built from the same card faces as the SIFT
    database, matching by FLANN LSH (2-NN, Lowe's ratio test on Hamming distances, as ``simple``), then the
    project's steps 3-7 with the same configuration."""

    def __init__(self, kind: str, faces: list[tuple[str, np.ndarray, float]], camera: Camera,
                 config: DetectorConfig = DetectorConfig(), ratio: float = 0.8):
        self.kind, self.camera, self.config, self.ratio = kind, camera, config, ratio
        self.frame_feature = make_binary_feature(kind, frame=True)
        face_feature = make_binary_feature(kind, frame=False)
        self.names, points, descs, rows, self.corners = [], [], [], [], []
        for i, (name, face, width) in enumerate(faces):
            kps, desc = face_feature.detectAndCompute(to_gray(face), None)
            xyz, bbox = card_points(np.array([k.pt for k in kps], np.float64), face.shape, width)
            self.names.append(name)
            points.append(xyz)
            descs.append(desc)
            rows.append(np.full(len(xyz), i, np.int32))
            self.corners.append(box_corners(bbox))
        self.points = np.concatenate(points)
        self.descriptors = np.concatenate(descs)
        self.model_of_row = np.concatenate(rows)
        cv2.setRNGSeed(INDEX_SEED)
        self.index = cv2.flann_Index(self.descriptors, dict(algorithm=_FLANN_LSH, table_number=6, key_size=12,
                                                            multi_probe_level=1))

    @property
    def features(self) -> int:
        return len(self.descriptors)

    def detect(self, image: np.ndarray) -> DetectionResult:
        cfg, K = self.config, self.camera.K
        t = [time.perf_counter()]
        kps, desc = self.frame_feature.detectAndCompute(to_gray(image), None)
        t.append(time.perf_counter())
        if desc is None or not kps:
            return DetectionResult([], {"extract": (t[1] - t[0]) * 1000}, {"features": 0, "matches": 0})
        xy = np.array([k.pt for k in kps], np.float32)
        rows, dists = self.index.knnSearch(desc, 2, params=dict(checks=64))
        ok = (rows[:, 1] >= 0) & (dists[:, 0] < self.ratio * dists[:, 1])
        qi = np.nonzero(ok)[0]
        r = rows[qi, 0].astype(np.int64)
        model = self.model_of_row[r]
        order = np.lexsort((qi, model))
        qi, r, model = qi[order].astype(np.int32), r[order], model[order]
        matches = Matches(qi, r, model, xy[qi], self.points[r])
        t.append(time.perf_counter())
        clusters = cluster_matches(matches, cfg.clustering)
        coarse = estimate_poses(clusters, K, cfg.coarse, cfg.seed, pass_index=0)
        merged = merge_clusters(matches, coarse, K, cfg.merge)
        fine = estimate_poses(merged, K, cfg.fine, cfg.seed, pass_index=1)
        final = filter_poses(matches, fine, K, cfg.filter, self.corners)
        objects = name_detections(self.names, matches, final, K, cfg.fine.max_error_sq)
        t.append(time.perf_counter())
        return DetectionResult(objects, {s: (b - a) * 1000 for s, a, b in zip(("extract", "match", "pose"), t, t[1:])},
                               {"features": len(kps), "matches": len(matches)})
