"""Pinhole camera intrinsics (OpenCV convention) and their loading from ROS camera_info YAML.

The camera matrix K is [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; ``dist`` holds OpenCV's distortion
coefficients (k1, k2, p1, p2[, k3...]), plumb_bob as ROS names it. Keypoints are undistorted once after
extraction (``undistort_points``), so every later step works with the pinhole model K alone.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from .config import read_yaml


class CameraError(ValueError):
    """A camera file or intrinsics string that cannot be used."""


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera. ``width``/``height`` are 0 when unknown."""
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()
    width: int = 0
    height: int = 0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.array(self.dist, dtype=np.float64)

    @property
    def is_distorted(self) -> bool:
        return any(abs(c) > 0.0 for c in self.dist)

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "dist": list(self.dist),
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                   tuple(float(c) for c in d.get("dist", ())), int(d.get("width", 0)), int(d.get("height", 0)))


def parse_intrinsics(text: str) -> Camera:
    """``"fx,fy,cx,cy"`` (as given to ``--intrinsics``) into a distortion-free Camera."""
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise CameraError(f"--intrinsics '{text}': expected four numbers fx,fy,cx,cy") from None
    if fx <= 0 or fy <= 0:
        raise CameraError(f"--intrinsics '{text}': focal lengths must be positive")
    return Camera(fx, fy, cx, cy)


def load_camera(path: str | Path) -> Camera:
    """Read a ROS camera_info YAML file (``camera_matrix``, optional ``distortion_coefficients``)."""
    path = Path(path)
    doc = read_yaml(path, CameraError, f"camera file {path}")
    if not isinstance(doc, dict):
        raise CameraError(f"camera file {path}: expected a camera_info mapping")
    matrix = doc.get("camera_matrix")
    data = matrix.get("data") if isinstance(matrix, dict) else None
    if not isinstance(data, list):
        raise CameraError(f"camera file {path}: missing field camera_matrix.data (9 numbers)")
    if len(data) != 9:
        raise CameraError(f"camera file {path}: camera_matrix.data has {len(data)} numbers, expected 9")
    dist_field = doc.get("distortion_coefficients")
    if dist_field is not None and not (isinstance(dist_field, dict) and isinstance(dist_field.get("data"), list)):
        raise CameraError(f"camera file {path}: missing field distortion_coefficients.data (a list of numbers)")
    try:
        k = [float(v) for v in data]
        dist = tuple(float(v) for v in (dist_field or {}).get("data", []))
        width, height = int(doc.get("image_width", 0)), int(doc.get("image_height", 0))
    except (TypeError, ValueError, AttributeError):
        raise CameraError(f"camera file {path}: non-numeric camera_matrix, distortion or image size") from None
    model = doc.get("distortion_model", "plumb_bob")
    if dist and model not in ("plumb_bob", "rational_polynomial"):
        raise CameraError(f"camera file {path}: unsupported distortion_model '{model}'")
    if k[0] <= 0 or k[4] <= 0:
        raise CameraError(f"camera file {path}: focal lengths must be positive")
    return Camera(k[0], k[4], k[2], k[5], dist, width, height)


def undistort_points(camera: Camera, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) with the lens distortion removed, still in pixels of K."""
    if not camera.is_distorted or len(points) == 0:
        return points
    out = cv2.undistortPoints(points.reshape(-1, 1, 2).astype(np.float64), camera.K, camera.dist_coeffs, P=camera.K)
    return out.reshape(-1, 2).astype(points.dtype)
