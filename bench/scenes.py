"""Seeded synthetic benchmark scenes with ground truth: Rotation, Zoom and a moving-camera movie.

Nothing is downloaded. ``card_face`` draws a unique card face (random letter strings in several fonts,
shapes, gradients, a blurred photo-like patch, noise); ``render`` draws cards in painter's order over a
cluttered backdrop and renders an instance-id mask in the same order, from which each instance's visible
fraction (visible pixels / projected area, parts outside the frame count as hidden) is read. Nuisances:
per-card lighting, a global light field, occluding blobs, distractor cards that are not in the
database, blur, noise and JPEG compression.
"""
from __future__ import annotations

import string
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from common.models.builders import build_planar_model
from common.detect.camera import Camera
from common.detect.geometry import matrix_to_rvec, resized_to_source, rvec_to_matrix
from common.models.database import Model, ModelDatabase
from common.scenes.render import Placement, render_solid
from common.scenes.synthetic import CardPlacement, background, card_homography

TEXTURE_SIZE = (400, 300)
DISTRACTOR_SEED = 1_000_000  # distractor faces are drawn from seeds far from the database's
_FONTS = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX,
          cv2.FONT_HERSHEY_SCRIPT_SIMPLEX, cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_COMPLEX_SMALL]
_LETTERS = np.array(list(string.ascii_letters + string.digits))
OCCLUDER_ID = 65535


def _colour(rng) -> tuple[int, int, int]:
    return tuple(int(v) for v in rng.integers(0, 256, 3))


def _photo_patch(rng, w: int, h: int) -> np.ndarray:
    """Photo-like clutter: many overlapping blobs at several scales, slightly blurred."""
    patch = np.full((h, w, 3), rng.integers(0, 256, 3), np.uint8)
    for _ in range(int(rng.integers(25, 45))):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(3, max(4, w // 4))), int(rng.integers(3, max(4, h // 4))))
        cv2.ellipse(patch, centre, axes, float(rng.uniform(0, 180)), 0, 360, _colour(rng), -1, cv2.LINE_AA)
    return cv2.GaussianBlur(patch, (0, 0), 0.8)


@lru_cache(maxsize=512)
def card_face(seed: int, width: int = TEXTURE_SIZE[0], height: int = TEXTURE_SIZE[1]) -> np.ndarray:
    """A unique, feature-rich BGR card face for ``seed`` (read-only, cached): bold structure at every scale,
    so that a card still has features when it is seen 5x smaller than the model's image."""
    rng = np.random.default_rng([seed, 7])
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    a = rng.uniform(0, 2 * np.pi)
    g = ((np.cos(a) * xx / width + np.sin(a) * yy / height + 1.0) / 2.0)[..., None]
    img = (rng.uniform(0, 255, 3) * (1 - g) + rng.uniform(0, 255, 3) * g).astype(np.uint8)
    for _ in range(2):
        pw, ph = int(rng.integers(width // 4, width // 2)), int(rng.integers(height // 4, height // 2))
        px, py = int(rng.integers(0, width - pw)), int(rng.integers(0, height - ph))
        img[py:py + ph, px:px + pw] = _photo_patch(rng, pw, ph)
    for _ in range(int(rng.integers(18, 28))):
        colour, kind = _colour(rng), int(rng.integers(0, 5))
        p = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        q = (int(np.clip(p[0] + rng.normal(0, width / 5), 0, width)),
             int(np.clip(p[1] + rng.normal(0, height / 5), 0, height)))
        if kind == 0:
            cv2.circle(img, p, int(rng.integers(5, height // 6)), colour, int(rng.choice([-1, 3, 6])), cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, p, q, colour, int(rng.choice([-1, 4])))
        elif kind == 2:
            pts = (np.array(p) + rng.normal(0, width / 8, (int(rng.integers(3, 7)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
        elif kind == 3:
            cv2.line(img, p, q, colour, int(rng.integers(3, 8)), cv2.LINE_AA)
        else:
            cv2.ellipse(img, p, (int(rng.integers(8, width // 6)), int(rng.integers(8, height // 6))),
                        float(rng.uniform(0, 180)), 0, float(rng.uniform(90, 360)), colour, int(rng.integers(3, 7)),
                        cv2.LINE_AA)
    for _ in range(int(rng.integers(8, 13))):  # random strings: no word is shared between two faces
        text = "".join(rng.choice(_LETTERS, int(rng.integers(2, 7))))
        font = int(rng.choice(_FONTS)) | (cv2.FONT_ITALIC if rng.random() < 0.25 else 0)
        dark = rng.random() < 0.5
        colour = tuple(int(v) for v in (rng.integers(0, 70, 3) if dark else rng.integers(185, 256, 3)))
        cv2.putText(img, text, (int(rng.integers(-20, width * 2 // 3)), int(rng.integers(20, height + 10))), font,
                    float(rng.uniform(0.8, 2.4)), colour, int(rng.integers(2, 6)), cv2.LINE_AA)
    out = np.clip(img.astype(np.float32) + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=512)
def card_model(seed: int, width: float) -> Model:
    """The planar model of card ``seed`` (name ``card{seed:04d}``), ``width`` metres wide."""
    return build_planar_model(card_face(seed), width, f"card{seed:04d}")


def card_width(seed: int) -> float:
    """Each model's own physical width (m): varied card sizes, 8 to 20 cm."""
    return float(np.random.default_rng([seed, 11]).uniform(0.08, 0.20))


def card_database(n: int, width: float | None = None) -> ModelDatabase:
    """The first ``n`` card models (seeds 0..n-1), each of its own width or all of ``width``."""
    return ModelDatabase([card_model(s, width or card_width(s)) for s in range(n)])


def camera_for(size: tuple[int, int], hfov_deg: float = 60.0) -> Camera:
    """A distortion-free camera of ``size`` (width, height) and horizontal field of view."""
    w, h = size
    f = (w / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return Camera(f, f, (w - 1) / 2.0, (h - 1) / 2.0, width=w, height=h)


@dataclass
class Card:
    """One card instance: face seed, width (m), pose in the camera frame, lighting; ``model`` is None for a
    distractor (not in the database)."""
    seed: int
    width: float
    rvec: np.ndarray
    tvec: np.ndarray
    model: str | None
    gain: float = 1.0
    bias: float = 0.0
    texture: np.ndarray | None = None  # the face; None: ``card_face(seed)``

    def face(self) -> np.ndarray:
        return card_face(self.seed) if self.texture is None else self.texture


@dataclass
class Nuisance:
    """Image degradations applied after rendering."""
    light: float = 0.25       # amplitude of the smooth global light field
    blur: float = 0.7         # Gaussian sigma, px (lens and motion)
    noise: float = 3.0        # Gaussian sigma, grey levels
    jpeg: int = 85            # JPEG quality, 0 = none
    occluders: int = 3        # opaque blobs drawn over the scene


@dataclass
class Instance:
    """Ground truth of one database card in one image."""
    model: str
    rvec: np.ndarray
    tvec: np.ndarray
    visible: float
    area_px: float


@dataclass
class Frame:
    image: np.ndarray
    camera: Camera
    truth: list[Instance] = field(default_factory=list)


def _corners(K: np.ndarray, card: Card) -> np.ndarray | None:
    h, w = card.face().shape[:2]
    half = np.array([card.width / 2, card.width * h / w / 2])
    local = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64) * np.array([*half, 0])
    Xc = local @ rvec_to_matrix(card.rvec).T + np.asarray(card.tvec, np.float64)
    if np.any(Xc[:, 2] < 0.05):
        return None
    uv = Xc @ K.T
    return uv[:, :2] / uv[:, 2:]


def _draw_card(img: np.ndarray, ids: np.ndarray, K: np.ndarray, card: Card, ident: int) -> float:
    """Paint one card (prefiltered to its projected size) and its id; returns its projected area (px)."""
    uv = _corners(K, card)
    if uv is None:
        return 0.0
    area = float(abs(cv2.contourArea(uv.astype(np.float32))))
    H, W = ids.shape
    x0, y0 = np.floor(uv.min(0)).astype(int)
    x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 <= x0 or y1 <= y0 or area < 4:
        return area
    face = full = card.face()
    scale = np.sqrt(area / (face.shape[0] * face.shape[1]))
    if scale < 0.5:  # a camera integrates over its pixels: shrink the face first instead of aliasing it
        f = min(1.0, 2.0 * scale)
        face = cv2.resize(face, (max(2, round(face.shape[1] * f)), max(2, round(face.shape[0] * f))),
                          interpolation=cv2.INTER_AREA)
    # each side by its own factor: one for both drew a small card up to 0.5% too tall or too wide for its
    # pose (a face-on card then looks tilted by several degrees)
    A = resized_to_source(face.shape[:2], full.shape[:2])
    placement = CardPlacement(full, card.width, card.rvec, card.tvec)
    H_roi = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ card_homography(K, placement) @ A
    size = (x1 - x0, y1 - y0)
    lit = np.clip(face.astype(np.float32) * card.gain + card.bias, 0, 255)
    warped = cv2.warpPerspective(lit, H_roi, size, flags=cv2.INTER_LINEAR)
    alpha = cv2.warpPerspective(np.ones(face.shape[:2], np.float32), H_roi, size, flags=cv2.INTER_LINEAR)
    roi = img[y0:y1, x0:x1]
    roi[:] = roi * (1 - alpha[..., None]) + warped * alpha[..., None]
    ids[y0:y1, x0:x1][alpha > 0.5] = ident
    return area


def backdrop(seed: int, size: tuple[int, int]) -> np.ndarray:
    """A table-like background with blurred, low-contrast clutter (few features, none like the cards')."""
    w, h = size
    rng = np.random.default_rng([seed, 3])
    img = background(seed, w, h).astype(np.float32)
    layer = np.zeros_like(img)
    for _ in range(12):
        cv2.ellipse(layer, (int(rng.integers(0, w)), int(rng.integers(0, h))),
                    (int(rng.integers(w // 30 + 2, w // 6 + 3)), int(rng.integers(h // 30 + 2, h // 6 + 3))),
                    float(rng.uniform(0, 180)), 0, 360, [float(v) for v in rng.uniform(-40, 40, 3)], -1)
    return img + cv2.GaussianBlur(layer, (0, 0), max(2.0, w / 150))


@dataclass
class Solid:
    """One box, can or blob (``common.scenes.render`` shapes) in a scene; ``model`` is None for a distractor."""
    placement: Placement
    model: str | None


def _draw_solid(img: np.ndarray, ids: np.ndarray, K: np.ndarray, solid: Solid, ident: int) -> float:
    """Paint one box, can or blob and its id; returns its projected area in the frame (px)."""
    size = (ids.shape[1], ids.shape[0])
    colour, alpha = render_solid(K, size, solid.placement)
    img[:] = img * (1 - alpha[..., None]) + colour * alpha[..., None]
    ids[alpha > 0.5] = ident
    return float(np.count_nonzero(alpha > 0.5))


def render(cards: list[Card], camera: Camera, seed: int, nuisance: Nuisance = Nuisance(),
           solids: list[Solid] = ()) -> Frame:
    """Draw ``cards`` in list order (painter's order: later cards cover earlier ones), then ``solids`` far to
    near, then occluders and the nuisances; the ground truth holds every database card that projects into
    the frame, then every database solid (its visible fraction counts only the part inside the frame)."""
    K, size = camera.K, (camera.width, camera.height)
    rng = np.random.default_rng([seed, 5])
    img = backdrop(seed, size)
    ids = np.zeros((size[1], size[0]), np.uint16)
    areas = [_draw_card(img, ids, K, c, i + 1) for i, c in enumerate(cards)]
    solids = sorted(solids, key=lambda s: -float(np.linalg.norm(s.placement.tvec)))
    areas += [_draw_solid(img, ids, K, s, len(cards) + i + 1) for i, s in enumerate(solids)]
    w, h = size
    for _ in range(nuisance.occluders):
        pts = rng.normal([rng.uniform(0, w), rng.uniform(0, h)], [w / 18, h / 18], (7, 2)).astype(np.int32)
        hull = cv2.convexHull(pts)
        cv2.fillConvexPoly(img, hull, [float(v) for v in rng.uniform(40, 220, 3)], cv2.LINE_AA)
        cv2.fillConvexPoly(ids, hull, OCCLUDER_ID)
    if nuisance.light > 0:
        field_small = rng.uniform(1 - nuisance.light, 1 + nuisance.light, (3, 4)).astype(np.float32)
        img *= cv2.resize(field_small, size, interpolation=cv2.INTER_CUBIC)[..., None]
    if nuisance.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), nuisance.blur)
    if nuisance.noise > 0:
        img += rng.normal(0, nuisance.noise, img.shape).astype(np.float32)
    image = np.clip(img, 0, 255).astype(np.uint8)
    if nuisance.jpeg:
        image = cv2.imdecode(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, nuisance.jpeg])[1],
                             cv2.IMREAD_COLOR)
    counts = np.bincount(ids.ravel(), minlength=len(areas) + 1)
    poses = [(c.model, c.rvec, c.tvec) for c in cards] + [(s.model, s.placement.rvec, s.placement.tvec) for s in solids]
    truth = [Instance(model, np.asarray(rvec, float), np.asarray(tvec, float),
                      min(1.0, float(counts[i + 1] / a)) if a > 0 else 0.0, a)
             for i, ((model, rvec, tvec), a) in enumerate(zip(poses, areas)) if model is not None and counts[i + 1] > 0]
    return Frame(image, camera, truth)


def _rotation(rng, max_tilt_deg: float) -> np.ndarray:
    """A card orientation: any in-plane angle, then a tilt of up to ``max_tilt_deg`` about an in-plane axis."""
    spin = matrix_to_rvec(cv2.Rodrigues(np.array([0, 0, rng.uniform(0, 2 * np.pi)]))[0])
    axis_angle = rng.uniform(0, 2 * np.pi)
    tilt = np.radians(rng.uniform(0, max_tilt_deg)) * np.array([np.cos(axis_angle), np.sin(axis_angle), 0])
    return matrix_to_rvec(rvec_to_matrix(tilt) @ rvec_to_matrix(spin))


def _lighting(rng) -> tuple[float, float]:
    return float(rng.uniform(0.7, 1.25)), float(rng.uniform(-20, 20))


def rotation_cards(seed: int, instances: int, models: list[int], distractors: int = 10,
                   width_px: tuple[float, float] = (90.0, 260.0)) -> list[Card]:
    """A Rotation-benchmark pile: ``instances`` cards of the given model seeds (each used at least once when
    there are enough instances) and distractors, each at the depth where it looks ``width_px`` wide in a
    frame 1000 px wide (the same at any resolution), any in-plane angle, tilted up to 35 degrees (SIFT
    fails beyond ~40), anywhere in view; far cards drawn first. More instances make a deeper pile, not smaller cards."""
    rng = np.random.default_rng([seed, 1])
    chosen = list(models) + list(rng.choice(models, max(0, instances - len(models))))
    chosen = [int(s) for s in rng.permutation(chosen[:instances])]
    t = np.tan(np.radians(30.0))
    cards = []
    for s in chosen + [DISTRACTOR_SEED + seed * 1000 + j for j in range(distractors)]:
        width = card_width(s) if s < DISTRACTOR_SEED else float(rng.uniform(0.08, 0.2))
        z = width * 500.0 / t / rng.uniform(*width_px)  # f = 500 / t px at 1000 px width
        tvec = np.array([rng.uniform(-0.95, 0.95) * z * t, rng.uniform(-0.95, 0.95) * z * t * 0.75, z])
        gain, bias = _lighting(rng)
        cards.append(Card(s, width, _rotation(rng, 35.0), tvec, f"card{s:04d}" if s < DISTRACTOR_SEED else None,
                          gain, bias))
    return sorted(cards, key=lambda c: -c.tvec[2])


ZOOM_GRID = (16, 10)
ZOOM_CARD_WIDTH = 0.072
ZOOM_PITCH = (0.0795, 0.0955)


def zoom_cards(distance: float, models: int = 80, seed: int = 0, tilt_deg: float = 8.0) -> list[Card]:
    """The Zoom board: 160 cards (``models`` faces, each used 160 / models times, shuffled) on a 16 x 10
    grid facing a camera on the board's axis at ``distance`` m, the board tilted by ``tilt_deg``."""
    rng = np.random.default_rng([seed, 2])
    cols, rows = ZOOM_GRID
    faces = rng.permutation(np.resize(np.arange(models), cols * rows))
    board = rvec_to_matrix(np.array([np.radians(tilt_deg), np.radians(tilt_deg / 2), 0.0]))
    cards = []
    for i, s in enumerate(faces):
        r, c = divmod(i, cols)
        local = np.array([(c - (cols - 1) / 2) * ZOOM_PITCH[0], (r - (rows - 1) / 2) * ZOOM_PITCH[1], 0.0])
        spin = cv2.Rodrigues(np.array([0, 0, rng.normal(0, 0.05)]))[0]
        gain, bias = _lighting(rng)
        cards.append(Card(int(s), ZOOM_CARD_WIDTH, matrix_to_rvec(board @ spin),
                          board @ local + np.array([0, 0, distance]), f"card{int(s):04d}", gain, bias))
    return cards


@dataclass
class Table:
    """The movie's table: cards lying on the plane z = 0 of the table frame, in stacking order."""
    cards: list[tuple[int, float, np.ndarray, np.ndarray, str | None]]  # seed, width, R, centre, model


def movie_table(seed: int, models: int, instances: int = 60, distractors: int = 8,
                size: tuple[float, float] = (1.2, 0.8)) -> Table:
    """A cluttered table: ``instances`` database cards (some repeated, some overlapping) and distractors."""
    rng = np.random.default_rng([seed, 4])
    faces = list(range(models)) + list(rng.integers(0, models, max(0, instances - models)))
    faces = [int(f) for f in faces[:instances]] + [DISTRACTOR_SEED + 500 + j for j in range(distractors)]
    cards = []
    for s in rng.permutation(faces):
        R = cv2.Rodrigues(np.array([0, 0, rng.uniform(0, 2 * np.pi)]))[0] @ np.diag([1.0, -1.0, -1.0])  # face up
        centre = np.array([rng.uniform(-0.5, 0.5) * size[0], rng.uniform(-0.5, 0.5) * size[1], 0.0])
        width = card_width(int(s)) if s < DISTRACTOR_SEED else 0.14
        cards.append((int(s), width, R, centre, f"card{int(s):04d}" if s < DISTRACTOR_SEED else None))
    return Table(cards)


def movie_pose(i: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The camera's smooth path over the table: world-to-camera (R, t) of frame ``i`` (table frame: z up)."""
    s = 2 * np.pi * i / max(frames, 1)
    eye = np.array([0.35 * np.sin(s), 0.22 * np.sin(2 * s), 0.95 + 0.35 * np.cos(3 * s)])  # 0.6 to 1.3 m high
    target = np.array([0.15 * np.sin(s + 0.6), 0.1 * np.cos(s), 0.0])
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])  # rows: camera x, y, z in the table frame
    return R, -R @ eye


def movie_frame(table: Table, i: int, frames: int, camera: Camera, seed: int) -> Frame:
    """Frame ``i`` of the movie: the table seen from ``movie_pose``, lighting drifting slowly, one blob
    (a hand) passing over it."""
    R, t = movie_pose(i, frames)
    drift = 1.0 + 0.15 * np.sin(2 * np.pi * i / max(frames, 1) * 2)
    cards = [Card(s, w, matrix_to_rvec(R @ Rc), R @ c + t + 0.0005 * k * R[:, 2], m, drift, 0.0)
             for k, (s, w, Rc, c, m) in enumerate(table.cards)]
    return render(cards, camera, seed * 100_003 + i, Nuisance(occluders=1 + (i // 10) % 2))
