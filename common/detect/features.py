"""Step 1, feature extraction: SIFT keypoints and descriptors of a grayscale image."""
from __future__ import annotations

import io
import os
import re
import stat
import sys
import tempfile
import threading
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from PIL import Image

from common.detect.camera import Camera, undistort_points
from common.detect.config import MAX_MESSAGE_BYTES, ExtractionConfig

MAX_IMAGE_BYTES = MAX_MESSAGE_BYTES  # an image file larger than a message could carry is refused unread
Image.MAX_IMAGE_PIXELS = None  # Pillow only reads headers here; extraction.max_pixels is the cap (check_pixels)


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


def check_pixels(width: int, height: int, name: str, max_pixels: int) -> None:
    """ImageError naming ``name`` when a width x height image has more than ``max_pixels`` (checked before
    decoding: a 97 KB PNG can declare 10000 x 10000 pixels, and SIFT on it takes gigabytes)."""
    if width * height > max_pixels:
        raise ImageError(f"{name}: {width} x {height} = {width * height} pixels exceeds "
                         f"extraction.max_pixels={max_pixels}")


def header_size(data: bytes, name: str) -> tuple[int, int]:
    """(width, height) that encoded image bytes declare, read from their header without decoding the pixels."""
    try:
        with Image.open(io.BytesIO(data)) as image:
            return image.size
    except (OSError, ValueError, EOFError):
        raise ImageError(f"{name}: not a decodable image (no image header that Pillow reads)") from None


def decode_image(data: bytes, name: str = "image", max_pixels: int = ExtractionConfig.max_pixels) -> np.ndarray:
    """Decode JPEG/PNG bytes to a BGR image; raises ImageError naming ``name`` when they do not decode or
    declare more than ``max_pixels``."""
    if not data:
        raise ImageError(f"{name}: empty file")
    check_pixels(*header_size(data, name), name, max_pixels)
    image, said = quietly(cv2.imdecode, np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ImageError(f"{name}: not a decodable image" + (f" ({said})" if said else ""))
    if said:  # decoded, but the codec found the data corrupt or cut short (e.g. the rest of a JPEG left grey)
        raise ImageError(f"{name}: corrupt image data ({said})")
    return image


_STDERR_LOCK = threading.Lock()


def quietly(call, *args):
    """``call(*args)`` (cv2.imdecode, cv2.VideoCapture, COLMAP's bundle adjustment), with what native code
    writes to stderr meanwhile (libjpeg's "Corrupt JPEG data" warnings, libpng's errors, FFmpeg's, OpenCV's and
    COLMAP's own log lines) captured instead and returned as one line, so that a bad input is reported once,
    by its caller, naming it."""
    with _STDERR_LOCK, tempfile.TemporaryFile() as captured:
        sys.stderr.flush()
        saved = os.dup(2)
        try:
            os.dup2(captured.fileno(), 2)
            result = call(*args)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode("utf-8", "replace")
    lines = [re.sub(r"^\[\w+:[\d@.]+\] global \S+ ", "", line.strip()) for line in text.splitlines() if line.strip()]
    return result, "; ".join(lines)[:300]


def check_image_file(info: os.stat_result, path) -> None:
    """ImageError naming ``path`` unless ``info`` (its stat) is a regular file of at most MAX_IMAGE_BYTES:
    /dev/zero never ends, a FIFO blocks and a huge file fills memory, so these are refused unread."""
    if not stat.S_ISREG(info.st_mode):
        raise ImageError(f"{path}: not a regular file")
    if info.st_size > MAX_IMAGE_BYTES:
        raise ImageError(f"{path}: {info.st_size} bytes, over the {MAX_IMAGE_BYTES >> 20} MiB cap on an image file")


def read_image_file(path) -> bytes:
    """An image file's bytes, once ``check_image_file`` passes (on the opened file: no race with a swap)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO opens without waiting for a writer
    except OSError as exc:
        raise ImageError(f"{path}: {exc.strerror or exc}") from None
    with open(fd, "rb") as f:
        check_image_file(os.fstat(fd), path)
        return f.read()


def read_image(path, max_pixels: int = ExtractionConfig.max_pixels) -> np.ndarray:
    """The decoded image file at ``path`` (``decode_image``, after ``read_image_file``'s checks)."""
    return decode_image(read_image_file(path), str(path), max_pixels)


def extract_features(gray: np.ndarray, config: ExtractionConfig = ExtractionConfig(),
                     camera: Camera | None = None) -> Features:
    """SIFT on a grayscale image; keypoints are mapped into ``camera``'s pinhole model when the image needs it
    (``undistort_points``: its distortion, a stereo raw stream's rectification; a rectified stream's not).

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
