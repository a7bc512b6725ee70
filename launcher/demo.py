"""The embedded default input: a short synthetic sequence of planar cards, made here, nothing downloaded.

Three card models (``moped model build planar`` on generated textures) and eight frames of a camera sliding
past the cards, written once to a cache folder (``$XDG_CACHE_HOME/moped-flow/demo-v3``, else ``~/.cache``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.models.builders import build_planar_model
from common.detect.camera import Camera
from common.models.database import cache_dir, write_native_model
from common.scenes.synthetic import CardPlacement, card_texture, render_scene

VERSION = "demo-v3"  # v2: models with simulated oblique views; v3: with their faces
CAMERA = Camera(700.0, 700.0, 320.0, 240.0, width=640, height=480)
CARDS = [  # (texture seed, width m, rvec, position on the table plane)
    (11, 0.16, (0.35, 0.15, 0.05), (-0.12, -0.02, 0.62)),
    (12, 0.14, (-0.25, -0.2, -0.1), (0.10, -0.04, 0.58)),
    (13, 0.15, (0.3, -0.1, 0.2), (0.0, 0.10, 0.66)),
]
FRAMES = 8


@dataclass
class Demo:
    models: Path
    images: Path
    camera: Camera


def demo_dir() -> Path:
    return cache_dir() / VERSION


def ensure_demo(root: Path | None = None) -> Demo:
    """The demo's models and frames, generated on first use (deterministic: same files every time)."""
    root = root or demo_dir()
    models, images = root / "models", root / "images"
    done = root / "complete"
    if not done.exists():
        models.mkdir(parents=True, exist_ok=True)
        images.mkdir(parents=True, exist_ok=True)
        textures = [card_texture(seed, 480, 360) for seed, *_ in CARDS]
        for i, texture in enumerate(textures):
            write_native_model(build_planar_model(texture, CARDS[i][1], f"card{CARDS[i][0]}"), models)
        for k in range(FRAMES):
            shift = np.array([0.03 * (k - FRAMES / 2) / FRAMES * 2, 0.0, 0.0])
            cards = [CardPlacement(t, w, np.array(r), np.array(p) - shift) for t, (_, w, r, p) in zip(textures, CARDS)]
            image = render_scene(CAMERA.K, (CAMERA.width, CAMERA.height), cards, seed=k)
            cv2.imwrite(str(images / f"frame_{k:03d}.png"), image)
        done.write_text("ok\n")
    return Demo(models, images, CAMERA)
