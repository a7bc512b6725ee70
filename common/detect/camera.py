"""Pinhole camera intrinsics (OpenCV convention) and their loading from ROS camera_info YAML.

The camera matrix K is [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; ``dist`` holds OpenCV's distortion
coefficients (k1, k2, p1, p2[, k3...]), plumb_bob as ROS names it. Keypoints are undistorted once after
extraction (``undistort_points``), so every later step works with the pinhole model K alone.

ROS's camera_info (sensor_msgs/CameraInfo) describes the raw image (K, D) and the rectified one (R, P): the
rectified image (``image_rect``) is already undistorted and its intrinsics are P's left 3x3. ``load_camera``
gives the Camera of the stream a file says it describes (``rectified: true``, or ``rectified=True``):

- the raw stream with R the identity (every monocular camera): K and D (undistorted into K, as ever);
- the raw stream of a stereo camera (R not the identity): D, then R, then P: the keypoints land where they
  are in that camera's rectified image, whose pinhole model (P's left 3x3) every later step uses; ``raw`` and
  ``rotation`` keep K and R for the undistortion and for drawing on the raw image (``project_to_image``);
- the rectified stream: P's left 3x3, no distortion.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from common.detect.config import read_yaml


class CameraError(ValueError):
    """A camera file or intrinsics string that cannot be used."""


DIST_COUNTS = (0, 4, 5, 8, 12, 14)  # the numbers of distortion coefficients OpenCV takes


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera. ``fx``, ``fy``, ``cx``, ``cy``: the pinhole model of the undistorted keypoints
    (``K``, what every step after extraction uses); ``dist``: the distortion of the image as it comes.
    ``raw`` (fx, fy, cx, cy) and ``rotation`` (R, 9 numbers row-major) only for a stereo camera's raw stream:
    its K and its rectification R (empty: K is the pinhole model and R the identity). ``width``/``height``
    are 0 when unknown."""
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()
    width: int = 0
    height: int = 0
    raw: tuple[float, ...] = ()
    rotation: tuple[float, ...] = ()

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
        if len(self.raw) not in (0, 4) or len(self.rotation) not in (0, 9) or bool(self.raw) != bool(self.rotation):
            raise CameraError("raw (fx, fy, cx, cy) and rotation (9 numbers) go together, or neither")
        if not all(math.isfinite(v) for v in self.raw + self.rotation):
            raise CameraError("raw and rotation must be finite numbers")
        if self.raw and (self.raw[0] <= 0 or self.raw[1] <= 0):
            raise CameraError("focal lengths must be positive")
        if self.rotation and not is_rotation(np.reshape(self.rotation, (3, 3))):
            raise CameraError(f"rectification_matrix {list(self.rotation)} is not a rotation")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def raw_K(self) -> np.ndarray:
        """The camera matrix of the image as it comes (K, unless a stereo raw stream's ``raw`` differs)."""
        if not self.raw:
            return self.K
        fx, fy, cx, cy = self.raw
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def R(self) -> np.ndarray:
        return np.reshape(np.array(self.rotation, np.float64), (3, 3)) if self.rotation else np.eye(3)

    @property
    def P(self) -> np.ndarray:
        """ROS's projection matrix [K | 0] of the pinhole model (a stereo pair's Tx, Ty not kept)."""
        return np.hstack([self.K, np.zeros((3, 1))])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.array(self.dist, dtype=np.float64)

    @property
    def is_distorted(self) -> bool:
        return any(abs(c) > 0.0 for c in self.dist)

    @property
    def rectifies(self) -> bool:
        """Whether keypoints need mapping into the pinhole model (distortion, or a stereo rectification)."""
        return self.is_distorted or bool(self.rotation)

    def to_dict(self) -> dict:
        out = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "dist": list(self.dist),
               "width": self.width, "height": self.height}
        if self.rotation:
            out.update(raw=list(self.raw), rotation=list(self.rotation))
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        """The camera of ``to_dict``'s mapping (as a stage's spec carries it); CameraError when it is unusable."""
        try:
            return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                       tuple(float(c) for c in d.get("dist", ())), int(d.get("width", 0)), int(d.get("height", 0)),
                       tuple(float(c) for c in d.get("raw", ())), tuple(float(c) for c in d.get("rotation", ())))
        except CameraError as exc:
            raise CameraError(f"camera {d}: {exc}") from None


def is_rotation(R: np.ndarray, tol: float = 1e-3) -> bool:
    """A proper rotation to ``tol`` (calibration files print R to a few digits)."""
    return bool(np.all(np.abs(R @ R.T - np.eye(3)) < tol) and abs(np.linalg.det(R) - 1.0) < tol)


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


# The two forms of a camera_info in YAML: the calibration file that camera_calibration writes and
# camera_info_manager reads (``camera_matrix: {rows, cols, data}``, ...), and the message as ``ros2 topic echo``
# prints it (``k: [...]``, ...; ROS 1's ``rostopic echo`` upper-case ``K``). Per field: its names, its size.
_FIELDS = {"K": ("camera_matrix", "k", 9, (3, 3)), "D": ("distortion_coefficients", "d", None, None),
           "R": ("rectification_matrix", "r", 9, (3, 3)), "P": ("projection_matrix", "p", 12, (3, 4))}
_K_NAMES = {0: "fx", 2: "cx", 4: "fy", 5: "cy"}
_K_ZEROS, _P_ZEROS = {1: 0.0, 3: 0.0, 6: 0.0, 7: 0.0, 8: 1.0}, {1: 0.0, 4: 0.0, 8: 0.0, 9: 0.0, 10: 1.0, 11: 0.0}


class _CameraInfo:
    """One camera_info document, read field by field; every fault a CameraError naming the file and the key."""

    def __init__(self, path: Path, doc: dict):
        self.path, self.doc = path, doc
        message_keys = [k for k in ("k", "K") if k in doc]
        if "camera_matrix" in doc and message_keys:
            self.fail(f"both camera_matrix and {message_keys[0]}: one camera_info form, not both")
        self.message = bool(message_keys)
        self.upper = message_keys == ["K"]

    def fail(self, text: str):
        raise CameraError(f"camera file {self.path}: {text}")

    def key(self, field: str) -> str:
        """The field's name in this file's form (its data, for a calibration file)."""
        calibration, message, _, _ = _FIELDS[field]
        return (field if self.upper else message) if self.message else f"{calibration}.data"

    def numbers(self, field: str, required: bool = False) -> list[float] | None:
        """The field's numbers (None when absent), its count and finiteness checked."""
        calibration, message, count, shape = _FIELDS[field]
        name = self.key(field)
        if self.message:
            data = self.doc.get(field if self.upper else message)
        else:
            block = self.doc.get(calibration)
            data = block.get("data") if isinstance(block, dict) else None
            if block is not None and not isinstance(data, list) or block is None and required:
                what = f"({count} numbers" if count else "(a list of numbers"
                hint = "; or k, as ros2 topic echo prints it" if field == "K" else ""
                self.fail(f"missing field {name} {what}{hint})")
            if isinstance(block, dict) and shape is not None and (block.get("rows"), block.get("cols")) not in \
                    ((None, None), shape):
                self.fail(f"{calibration} is {block.get('rows')} x {block.get('cols')}, expected "
                          f"{shape[0]} x {shape[1]}")
        if data is None:
            if required:
                self.fail(f"missing field {name} ({count} numbers)")
            return None
        if not isinstance(data, list):
            self.fail(f"{name} is {type(data).__name__}, expected a list of {count or 'distortion'} numbers")
        if count is not None and len(data) != count:
            self.fail(f"{name} has {len(data)} numbers, expected {count}")
        values = []
        for i, v in enumerate(data):
            if isinstance(v, bool) or not isinstance(v, (int, float, str)):
                self.fail(f"{name}[{i}] is non-numeric ({v!r})")
            try:
                values.append(float(v))
            except ValueError:
                self.fail(f"{name}[{i}] is non-numeric ({v!r})")
            if not math.isfinite(values[-1]):
                label = f"camera_matrix: {_K_NAMES[i]}" if field == "K" and not self.message and i in _K_NAMES \
                    else f"{name}[{i}]"
                self.fail(f"{label} is {values[-1]}, not a finite number")
        return values

    def integer(self, *names: str) -> int:
        """The first of ``names`` present, a whole number >= 0 (0 when none is)."""
        for name in names:
            if name in self.doc:
                v = self.doc[name]
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    self.fail(f"{name} is {v!r}, expected a whole number >= 0")
                return v
        return 0

    def check_matrix(self, field: str, values: list[float], fixed: dict) -> None:
        wrong = [i for i, v in fixed.items() if v != values[i]]
        if wrong:
            layout = "[fx 0 cx 0 fy cy 0 0 1]" if field == "K" else "[fx' 0 cx' Tx 0 fy' cy' Ty 0 0 1 0]"
            self.fail(f"{self.key(field)}[{wrong[0]}] is {values[wrong[0]]}, expected {fixed[wrong[0]]} "
                      f"(a pinhole matrix {layout}, no skew)")

    def check_window(self, width: int, height: int) -> None:
        """Binning and a region of interest change the intrinsics: only the full image's are taken."""
        for name in ("binning_x", "binning_y"):
            if self.integer(name) > 1:
                self.fail(f"{name} is {self.doc[name]}: a binned image's camera_info is not supported "
                          f"(give the full-resolution camera's)")
        roi = self.doc.get("roi")
        if roi is None:
            return
        if not isinstance(roi, dict):
            self.fail(f"roi is {type(roi).__name__}, expected a mapping")
        window = tuple(roi.get(k, 0) for k in ("x_offset", "y_offset", "width", "height"))
        if window not in ((0, 0, 0, 0), (0, 0, width, height)):
            self.fail(f"roi {dict(zip(('x_offset', 'y_offset', 'width', 'height'), window))}: a region of "
                      f"interest's camera_info is not supported (give the full image's)")


def load_camera(path: str | Path, rectified: bool | None = None) -> Camera:
    """Read a ROS camera_info YAML file: the calibration-file form (``camera_matrix``, optional
    ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``) or the message as
    ``ros2 topic echo --once`` prints it (``k``, ``d``, ``r``, ``p``, ``height``, ``width``; its ``header``,
    ``binning`` and ``roi`` at their defaults). The Camera is that of the raw stream, or of the rectified one
    when the file says ``rectified: true`` or ``rectified`` is True (see the module's docstring)."""
    path = Path(path)
    docs = read_yaml(path, CameraError, f"camera file {path}", documents=True)
    if len(docs) > 1:
        raise CameraError(f"camera file {path}: {len(docs)} YAML documents, expected one camera_info "
                          f"(ros2 topic echo --once prints one)")
    if not docs or not isinstance(docs[0], dict):
        raise CameraError(f"camera file {path}: expected a camera_info mapping")
    info = _CameraInfo(path, docs[0])
    in_file = info.doc.get("rectified", False)
    if not isinstance(in_file, bool):
        info.fail(f"rectified is {in_file!r}, expected true or false")
    rectified = in_file if rectified is None else bool(rectified or in_file)
    k = info.numbers("K", required=True)
    dist = tuple(info.numbers("D") or ())
    r, p = info.numbers("R"), info.numbers("P")
    width = info.integer("width", "image_width") if info.message else info.integer("image_width")
    height = info.integer("height", "image_height") if info.message else info.integer("image_height")
    info.check_window(width, height)
    if not any(k):
        info.fail(f"{info.key('K')} is all zero: an uncalibrated camera (ROS leaves K zero then)")
    info.check_matrix("K", k, _K_ZEROS)
    if p is not None and not any(p):
        p = None  # an uncalibrated camera's P is zero: nothing to use
    if p is not None:
        info.check_matrix("P", p, _P_ZEROS)
    if r is not None and not any(r):
        r = None  # some drivers leave R zero for a monocular camera
    rotation = np.reshape(r, (3, 3)) if r is not None else np.eye(3)
    if not is_rotation(rotation):
        info.fail(f"{info.key('R')} is not a rotation (R R^T is not the identity, or det R is not 1)")
    try:
        if rectified:
            if p is None:
                info.fail(f"rectified: the rectified stream's intrinsics are {info.key('P')}'s, which is missing")
            return Camera(p[0], p[5], p[2], p[6], (), width, height)
        model = info.doc.get("distortion_model", "plumb_bob")
        if any(dist) and model not in ("plumb_bob", "rational_polynomial"):
            info.fail(f"unsupported distortion_model '{model}' (plumb_bob and rational_polynomial are; "
                      f"the rectified stream, rectified: true, needs none)")
        if len(dist) not in DIST_COUNTS:
            info.fail(f"{info.key('D')} has {len(dist)} numbers, OpenCV takes "
                      f"{', '.join(map(str, DIST_COUNTS[:-1]))} or {DIST_COUNTS[-1]}")
        if np.allclose(rotation, np.eye(3), atol=1e-9):
            return Camera(k[0], k[4], k[2], k[5], dist, width, height)
        if p is None:
            info.fail(f"{info.key('R')} is a stereo rectification, but {info.key('P')} (its target) is missing")
        return Camera(p[0], p[5], p[2], p[6], dist, width, height, (k[0], k[4], k[2], k[5]),
                      tuple(float(v) for v in rotation.ravel()))
    except CameraError as exc:
        if str(exc).startswith(f"camera file {path}: "):
            raise
        raise CameraError(f"camera file {path}: {exc}") from None


def undistort_points(camera: Camera, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of the image as it comes mapped into the pinhole model K: the lens distortion
    removed and, for a stereo raw stream, rotated by R into the rectified image (cv2.undistortPoints with R
    and P = K)."""
    if not camera.rectifies or len(points) == 0:
        return points
    pts = points.reshape(-1, 1, 2).astype(np.float64)
    if camera.rotation:
        out = cv2.undistortPoints(pts, camera.raw_K, camera.dist_coeffs, R=camera.R, P=camera.K)
    else:
        out = cv2.undistortPoints(pts, camera.K, camera.dist_coeffs, P=camera.K)
    return out.reshape(-1, 2).astype(points.dtype)


def project_to_image(camera: Camera, points: np.ndarray, rvec, tvec) -> np.ndarray:
    """Model points (N, 3) under the pose (rvec, tvec: model to the pinhole model's camera frame) projected into
    the image as it comes, distortion included (N, 2): what overlays draw. For a stereo raw stream the pose
    is in the rectified frame and is turned back by R^T first."""
    rvec, tvec = np.asarray(rvec, np.float64).reshape(3), np.asarray(tvec, np.float64).reshape(3)
    if camera.rotation:
        Rt = camera.R.T
        rvec = cv2.Rodrigues(Rt @ cv2.Rodrigues(rvec)[0])[0].reshape(3)
        tvec = Rt @ tvec
    px, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 3), rvec, tvec, camera.raw_K,
                              camera.dist_coeffs)
    return px.reshape(-1, 2)


def pinhole_crop(camera: Camera, image: np.ndarray, x0: int, y0: int, x1: int,
                 y1: int) -> tuple[np.ndarray, np.ndarray]:
    """The pinhole model's view (what ``K`` images) of pixels [x0, x1) x [y0, y1), sampled from ``image`` as it
    comes, and which of them the image holds (uint8 0/1): the image's own pixels when it needs no rectifying."""
    if not camera.rectifies:
        crop = image[y0:y1, x0:x1]
        return crop, np.ones(crop.shape[:2], np.uint8)
    u, v = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1).reshape(-1, 3)
    raw = project_to_image(camera, rays, np.zeros(3), np.zeros(3)).reshape(u.shape + (2,)).astype(np.float32)
    crop = cv2.remap(image, raw[..., 0], raw[..., 1], cv2.INTER_LINEAR)
    held = cv2.remap(np.ones(image.shape[:2], np.uint8), raw[..., 0], raw[..., 1], cv2.INTER_NEAREST,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return crop, held
