"""Step 1, feature extraction: SIFT keypoints and descriptors of a grayscale image."""
from __future__ import annotations

import os
import re
import sys
import tempfile
import threading
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from .camera import Camera, undistort_points
from .config import ExtractionConfig


class ImageError(ValueError):
    """An image that cannot be decoded or used."""


@dataclass
class Features:
    """Keypoints of one image: ``xy`` (N, 2) float32 pixels (distortion removed), ``descriptors`` (N, 128) uint8."""
    xy: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.xy)


@lru_cache(maxsize=8)
def _sift(config: ExtractionConfig):
    return cv2.SIFT_create(nfeatures=config.nfeatures, nOctaveLayers=config.n_octave_layers,
                           contrastThreshold=config.contrast_threshold, edgeThreshold=config.edge_threshold,
                           sigma=config.sigma, enable_precise_upscale=config.precise_upscale)


def to_gray(image: np.ndarray) -> np.ndarray:
    """A uint8 grayscale view of a decoded image (gray, BGR or BGRA)."""
    if image is None or image.size == 0 or image.ndim not in (2, 3):
        raise ImageError("empty image or wrong shape")
    if image.dtype != np.uint8:
        raise ImageError(f"expected 8-bit pixels, got {image.dtype}")
    if image.ndim == 3:
        if image.shape[2] == 1:
            return image[:, :, 0]
        if image.shape[2] not in (3, 4):
            raise ImageError(f"expected 1, 3 or 4 channels, got {image.shape[2]}")
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return image


def decode_image(data: bytes, name: str = "image") -> np.ndarray:
    """Decode JPEG/PNG bytes to a BGR image; raises ImageError naming ``name`` when they do not decode."""
    if not data:
        raise ImageError(f"{name}: empty file")
    image, said = _imdecode_quietly(data)
    if image is None:
        raise ImageError(f"{name}: not a decodable image" + (f" ({said})" if said else ""))
    if said:  # decoded, but the codec found the data corrupt or cut short (e.g. the rest of a JPEG left grey)
        raise ImageError(f"{name}: corrupt image data ({said})")
    return image


_DECODE_LOCK = threading.Lock()


def _imdecode_quietly(data: bytes) -> tuple[np.ndarray | None, str]:
    """cv2.imdecode, with what the codecs write to stderr while decoding (libjpeg's "Corrupt JPEG data"
    warnings, libpng's errors, OpenCV's own log lines) captured instead and returned as one line, so that a
    bad image is reported once, by its caller, naming it."""
    with _DECODE_LOCK, tempfile.TemporaryFile() as captured:
        sys.stderr.flush()
        saved = os.dup(2)
        try:
            os.dup2(captured.fileno(), 2)
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode("utf-8", "replace")
    lines = [re.sub(r"^\[\w+:[\d@.]+\] global \S+ ", "", line.strip()) for line in text.splitlines() if line.strip()]
    return image, "; ".join(lines)[:300]


def read_image(path: str) -> np.ndarray:
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise ImageError(f"{path}: {exc.strerror or exc}") from None
    return decode_image(data, str(path))


def extract_features(gray: np.ndarray, config: ExtractionConfig = ExtractionConfig(),
                     camera: Camera | None = None) -> Features:
    """SIFT on a grayscale image; keypoints are undistorted with ``camera`` when it has distortion.

    References: D. G. Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 2004.
    """
    gray = to_gray(gray)
    keypoints, descriptors = _sift(config).detectAndCompute(gray, None)
    if descriptors is None or not keypoints:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8))
    xy = np.array([kp.pt for kp in keypoints], dtype=np.float32)
    if camera is not None:
        xy = undistort_points(camera, xy)
    return Features(xy, np.ascontiguousarray(np.clip(descriptors, 0, 255).astype(np.uint8)))
