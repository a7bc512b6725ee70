"""Overlays: each detected object's projected 3D bounding box and name drawn on the image."""
from __future__ import annotations

import cv2
import numpy as np

from common.detect.camera import Camera, project_to_image
from common.models.database import ModelDatabase

_EDGES = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


def _colour(name: str) -> tuple[int, int, int]:
    h = sum(ord(c) * 131 ** i for i, c in enumerate(name)) % 180
    hsv = np.uint8([[[h, 220, 255]]])
    return tuple(int(v) for v in cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0])


def draw_detections(image: np.ndarray, objects, db: ModelDatabase, camera: Camera) -> np.ndarray:
    """A BGR copy of ``image`` with every object's box (projected with the camera's distortion) and name."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    for obj in objects:
        corners = db.models[db.index(obj.model)].bbox_corners()
        pts = np.round(project_to_image(camera, corners, obj.rvec, obj.tvec)).astype(np.int32)
        colour = _colour(obj.model)
        for a, b in _EDGES:
            cv2.line(out, tuple(pts[a]), tuple(pts[b]), colour, 2, cv2.LINE_AA)
        x, y = pts.min(axis=0)
        label = f"{obj.model} {obj.score:.0f}"
        cv2.putText(out, label, (int(x), max(int(y) - 6, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(out, label, (int(x), max(int(y) - 6, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2, cv2.LINE_AA)
    return out
