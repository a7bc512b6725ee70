"""Synthetic scenes of planar cards with known poses: test inputs, the demo input and benchmarks.

Everything is generated from a seed (nothing downloaded): ``card_texture`` draws a unique feature-rich
card face (text in several fonts, shapes, gradients, noise); ``render_scene`` projects cards with given
poses into a camera image over a cluttered background, in the planar builder's model frame (origin at the
card centre, x right, y down, z = 0 on the card).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.detect.geometry import rvec_to_matrix

_FONTS = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
          cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX, cv2.FONT_HERSHEY_PLAIN]
_WORDS = ["RICE", "SOUP", "TEA", "Juice", "MOPED", "robot", "Kitchen", "organic", "pilaf", "cocoa",
          "Pasta", "BEANS", "milk", "Oats", "honey", "salt", "Coffee", "lemon", "grain", "spice"]


def card_texture(seed: int, width: int = 480, height: int = 360) -> np.ndarray:
    """A unique, feature-rich BGR card face for ``seed``."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    c0, c1 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    a = rng.uniform(0, 2 * np.pi)
    g = (np.cos(a) * xx / width + np.sin(a) * yy / height + 1.0) / 2.0
    img = (c0[None, None, :] * (1 - g[..., None]) + c1[None, None, :] * g[..., None]).astype(np.uint8)
    for _ in range(rng.integers(12, 20)):
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        kind = rng.integers(0, 3)
        p = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        if kind == 0:
            cv2.circle(img, p, int(rng.integers(5, height // 4)), colour, int(rng.choice([-1, 2, 4])), cv2.LINE_AA)
        elif kind == 1:
            q = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.rectangle(img, p, q, colour, int(rng.choice([-1, 3])))
        else:
            pts = rng.integers(0, [width, height], (int(rng.integers(3, 7)), 2)).astype(np.int32)
            cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
    for _ in range(rng.integers(6, 11)):
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        text = " ".join(rng.choice(_WORDS, int(rng.integers(1, 3))))
        cv2.putText(img, text, (int(rng.integers(0, width * 2 // 3)), int(rng.integers(20, height))),
                    int(rng.choice(_FONTS)), float(rng.uniform(0.6, 1.8)), colour, int(rng.integers(1, 4)),
                    cv2.LINE_AA)
    noise = rng.normal(0, 6, img.shape)
    return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)


@dataclass
class CardPlacement:
    """One card in a scene: its texture, its width (m) and its pose (rvec, tvec) in the camera frame."""
    texture: np.ndarray
    width: float
    rvec: np.ndarray
    tvec: np.ndarray
    name: str = ""


def card_homography(K: np.ndarray, placement: CardPlacement) -> np.ndarray:
    """The homography taking texture pixels to image pixels (OpenCV pixel centres at integers)."""
    h, w = placement.texture.shape[:2]
    s = placement.width / w
    A = np.array([[s, 0, (0.5 - w / 2) * s], [0, s, (0.5 - h / 2) * s], [0, 0, 1.0]])
    R = rvec_to_matrix(placement.rvec)
    P = np.column_stack([R[:, 0], R[:, 1], np.asarray(placement.tvec, np.float64)])
    return K @ P @ A


def background(seed: int, width: int, height: int) -> np.ndarray:
    """A smooth, low-texture table-like background (few SIFT features, none like the cards')."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(60, 200, (6, 8, 3)).astype(np.float32)
    img = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)


def render_scene(K: np.ndarray, size: tuple[int, int], cards: list[CardPlacement], seed: int = 0,
                 noise: float = 2.0, backdrop: np.ndarray | None = None) -> np.ndarray:
    """A BGR image of ``size`` (width, height) with the cards drawn far to near over a background."""
    width, height = size
    img = backdrop.copy() if backdrop is not None else background(seed, width, height)
    for card in sorted(cards, key=lambda c: -float(c.tvec[2])):
        H = card_homography(K, card)
        warped = cv2.warpPerspective(card.texture, H, (width, height), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.full(card.texture.shape[:2], 255, np.uint8), H, (width, height),
                                   flags=cv2.INTER_LINEAR)
        alpha = (mask.astype(np.float32) / 255.0)[..., None]
        img = (img * (1 - alpha) + warped * alpha).astype(np.uint8)
    if noise > 0:
        rng = np.random.default_rng(seed + 1)
        img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    return img
