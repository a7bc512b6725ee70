"""Model builders: object models made from images of their faces (planar cards so far)."""
from __future__ import annotations

import numpy as np

from .config import ExtractionConfig
from .features import extract_features, to_gray
from .models import Model


def build_planar_model(image: np.ndarray, width: float, name: str,
                       config: ExtractionConfig = ExtractionConfig()) -> Model:
    """A flat card of ``width`` metres whose front face is ``image`` (height = width x aspect).

    Model frame: origin at the card centre, x right along the image, y down the image, z = 0 on the card,
    so identity rotation with translation (0, 0, d) shows the card upright, facing the camera.
    """
    if width <= 0:
        raise ValueError(f"planar model {name}: width must be positive, got {width}")
    gray = to_gray(image)
    h, w = gray.shape
    scale = width / w
    features = extract_features(gray, config)
    if len(features) < 10:
        raise ValueError(f"planar model {name}: the image has only {len(features)} SIFT features (need 10)")
    xyz = np.zeros((len(features), 3), np.float32)
    xyz[:, 0] = (features.xy[:, 0] + 0.5 - w / 2.0) * scale  # OpenCV: pixel centres at integers
    xyz[:, 1] = (features.xy[:, 1] + 0.5 - h / 2.0) * scale
    half = np.array([width / 2.0, h * scale / 2.0, 0.0], np.float32)
    return Model(name, xyz, features.descriptors, np.stack([-half, half]))
