"""Scoring detections against ground truth: recall, precision, translation and rotation errors.

A detection is correct when its model is the instance's and its translation is within
``max(TOLERANCE_M, TOLERANCE_REL x distance)`` of the instance's (2 cm or 5% of the camera distance,
whichever is larger). Detections and instances are paired one to one, closest first. Instances at least
``MIN_VISIBLE`` visible count for recall; a detection paired with a less visible instance is still correct.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.detect.geometry import rotation_angle_deg, rvec_to_matrix
from common.detect.pipeline import Detection

from .scenes import Instance

TOLERANCE_M = 0.02
TOLERANCE_REL = 0.05
MIN_VISIBLE = 0.5


@dataclass
class Score:
    """Counts and errors summed over frames."""
    counted: int = 0          # instances at least MIN_VISIBLE visible
    found: int = 0            # of those, paired with a detection
    detections: int = 0
    correct: int = 0          # detections paired with any instance
    t_err_mm: list[float] = field(default_factory=list)
    r_err_deg: list[float] = field(default_factory=list)

    @property
    def recall(self) -> float:
        return self.found / self.counted if self.counted else float("nan")

    @property
    def precision(self) -> float:
        return self.correct / self.detections if self.detections else 1.0

    def add(self, other: "Score") -> None:
        self.counted += other.counted
        self.found += other.found
        self.detections += other.detections
        self.correct += other.correct
        self.t_err_mm += other.t_err_mm
        self.r_err_deg += other.r_err_deg

    def summary(self) -> dict:
        med = (lambda v: float(np.median(v)) if v else float("nan"))
        return {"recall": self.recall, "precision": self.precision, "instances": self.counted,
                "found": self.found, "detections": self.detections, "correct": self.correct,
                "t_err_mm": med(self.t_err_mm), "r_err_deg": med(self.r_err_deg)}


def pair_one_to_one(detections: list[Detection], truth: list[Instance], within) -> list[tuple[float, int, int]]:
    """(translation error m, detection index, instance index) of the pairs, closest first, each detection and
    instance used once; ``within(detection, instance, t_err_m)`` says whether a same-model pair may pair."""
    pairs = []
    for d, det in enumerate(detections):
        for g, inst in enumerate(truth):
            if det.model != inst.model:
                continue
            err = float(np.linalg.norm(np.asarray(det.tvec) - inst.tvec))
            if within(det, inst, err):
                pairs.append((err, d, g))
    used_d, used_g, out = set(), set(), []
    for err, d, g in sorted(pairs):
        if d not in used_d and g not in used_g:
            used_d.add(d)
            used_g.add(g)
            out.append((err, d, g))
    return out


def rotation_error_deg(det: Detection, inst: Instance) -> float:
    return rotation_angle_deg(rvec_to_matrix(det.rvec), rvec_to_matrix(inst.rvec))


def score(detections: list[Detection], truth: list[Instance]) -> Score:
    """Pair detections with instances (closest first, within the tolerance) and count."""
    near = (lambda det, inst, err: err < max(TOLERANCE_M, TOLERANCE_REL * float(np.linalg.norm(inst.tvec))))
    out = Score(counted=sum(i.visible >= MIN_VISIBLE for i in truth), detections=len(detections))
    for err, d, g in pair_one_to_one(detections, truth, near):
        out.correct += 1
        if truth[g].visible >= MIN_VISIBLE:
            out.found += 1
            out.t_err_mm.append(err * 1000)
            out.r_err_deg.append(rotation_error_deg(detections[d], truth[g]))
    return out
