"""Pinhole camera intrinsics (OpenCV convention) and their loading from ROS camera_info YAML.

The camera matrix K is [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; ``dist`` holds OpenCV's distortion
coefficients (k1, k2, p1, p2[, k3...]), plumb_bob as ROS names it. Keypoints are undistorted once after
extraction (``undistort_points``), so every later step works with the pinhole model K alone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from .config import read_yaml


class CameraError(ValueError):
    """A camera file or intrinsics string that cannot be used."""


DIST_COUNTS = (0, 4, 5, 8, 12, 14)  # the numbers of distortion coefficients OpenCV takes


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

    def __post_init__(self):
        """CameraError for intrinsics OpenCV cannot use, here rather than in every frame's undistortion."""
        for name in ("fx", "fy", "cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise CameraError(f"camera_matrix: {name} is {getattr(self, name)}, not a finite number")
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError("focal lengths must be positive")
        if len(self.dist) not in DIST_COUNTS:
            raise CameraError(f"distortion_coefficients.data has {len(self.dist)} numbers, OpenCV takes "
                              f"{', '.join(map(str, DIST_COUNTS[:-1]))} or {DIST_COUNTS[-1]}")
        bad = [i for i, c in enumerate(self.dist) if not math.isfinite(c)]
        if bad:
            raise CameraError(f"distortion_coefficients.data[{bad[0]}] is {self.dist[bad[0]]}, not a finite number")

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
        """The camera of ``to_dict``'s mapping (as a stage's spec carries it); CameraError when it is unusable."""
        try:
            return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                       tuple(float(c) for c in d.get("dist", ())), int(d.get("width", 0)), int(d.get("height", 0)))
        except CameraError as exc:
            raise CameraError(f"camera {d}: {exc}") from None


def parse_intrinsics(text: str) -> Camera:
    """``"fx,fy,cx,cy"`` (as given to ``--intrinsics``) into a distortion-free Camera."""
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise CameraError(f"--intrinsics '{text}': expected four numbers fx,fy,cx,cy") from None
    try:
        return Camera(fx, fy, cx, cy)
    except CameraError as exc:
        raise CameraError(f"--intrinsics '{text}': {exc}") from None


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
    try:
        return Camera(k[0], k[4], k[2], k[5], dist, width, height)
    except CameraError as exc:
        raise CameraError(f"camera file {path}: {exc}") from None


def undistort_points(camera: Camera, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) with the lens distortion removed, still in pixels of K."""
    if not camera.is_distorted or len(points) == 0:
        return points
    out = cv2.undistortPoints(points.reshape(-1, 1, 2).astype(np.float64), camera.K, camera.dist_coeffs, P=camera.K)
    return out.reshape(-1, 2).astype(points.dtype)
