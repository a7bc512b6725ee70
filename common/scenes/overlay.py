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


def _bgr(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()


def _draw_model(out: np.ndarray, model, camera: Camera, rvec, tvec, label: str, points: bool = False) -> None:
    """Draw the model's box (and with ``points`` its points) at the pose, labelled, into ``out``."""
    colour = _colour(model.name)
    if points:
        for u, v in np.round(project_to_image(camera, model.points, rvec, tvec)).astype(np.int32):
            cv2.circle(out, (int(u), int(v)), 1, colour, -1)
    pts = np.round(project_to_image(camera, model.bbox_corners(), rvec, tvec)).astype(np.int32)
    for a, b in _EDGES:
        cv2.line(out, tuple(pts[a]), tuple(pts[b]), colour, 2, cv2.LINE_AA)
    x, y = pts.min(axis=0)
    cv2.putText(out, label, (int(x), max(int(y) - 6, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(out, label, (int(x), max(int(y) - 6, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2, cv2.LINE_AA)


def draw_detections(image: np.ndarray, objects, db: ModelDatabase, camera: Camera) -> np.ndarray:
    """A BGR copy of ``image`` with every object's box (projected with the camera's distortion) and name."""
    out = _bgr(image)
    for obj in objects:
        _draw_model(out, db.models[db.index(obj.model)], camera, obj.rvec, obj.tvec, f"{obj.model} {obj.score:.0f}")
    return out


def model_preview(photos: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], model, camera: Camera,
                  width: int = 640) -> np.ndarray:
    """The model's points and box drawn into photos it was built from, tiled two across, each ``width`` px
    wide: ``photos`` is (name, image, R, t) with R, t the model-to-camera pose. Shows at a glance whether
    the points sit on the object and the box around it."""
    tiles = []
    for name, image, R, t in photos:
        out = _bgr(image)
        _draw_model(out, model, camera, cv2.Rodrigues(np.asarray(R, np.float64))[0], np.asarray(t, np.float64),
                    name, points=True)
        tiles.append(cv2.resize(out, (width, round(out.shape[0] * width / out.shape[1])), interpolation=cv2.INTER_AREA))
    if len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    return np.vstack([np.hstack(tiles[i:i + 2]) for i in range(0, len(tiles), 2)])
