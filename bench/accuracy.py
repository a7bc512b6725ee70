"""Accuracy on objects, sizes and views the defaults were never tuned on: ``moped bench accuracy``.

Every *world* is generated from one seed: a database of objects built through the project's own builders
(``build_planar_model``, ``build_box_model``, ``build_cylinder_model``) from textures nobody tuned on,
distractors that are not in the database, and cluttered scenes of them with exact ground truth
(``bench.scenes.render``). Two suites:

- ``cards``: 40 planar cards (faces of two generators, and look-alikes cut from one large picture, some
  overlapping), 20 distractors of the same kinds, 4 scenes at 1280x720 and 1600x1200; each card seen
  50-600 px wide (log-uniform; its width at its distance, face-on), tilted 0-70 degrees from the line of sight.
- ``objects``: 3 boxes and 3 cans of random sizes and artwork, 2 distractor boxes and a distractor can,
  distractor cards on the table, 4 scenes; upright or lying, seen from 0-60 degrees above, 0.3-1.0 m away.

Nuisances vary per scene: blur, noise, JPEG quality, light field, occluders.

Seeds below ``HELD_OUT_FROM`` are *tuning* seeds, the rest *held out*: parameters and methods are chosen
on the first, and the README reports the second.

Scoring is one to one, closest first (``bench.metrics.pair_one_to_one``). A card detection is correct when
its translation is within max(2 cm, 5% of the distance) and its rotation within 10 degrees; a box or can
within 1 cm and 3 degrees. Instances at least half visible count for recall; a correct detection of a less
visible one is not false. Every instance and detection is binned by its own pose: size (px), tilt (deg),
visibility, kind and resolution.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from common.detect.geometry import box_faces
from common.models.builders import build_box_model, build_cylinder_model, build_planar_model
from common.detect.config import DetectorConfig, ExtractionConfig
from common.detect.features import extract_features, to_gray
from common.detect.geometry import matrix_to_rvec, rvec_to_matrix
from common.models.database import Model, ModelDatabase
from common.detect.pipeline import Detection, Detector
from common.scenes.render import (Blob, Box, Cylinder, Placement, blob_surface, look_at, ray_blob,
                                 render_objects, sphere_directions)
from common.scenes.synthetic import card_texture

from .data import RESULTS, progress, pyplot
from .metrics import MIN_VISIBLE, TOLERANCE_M, TOLERANCE_REL, pair_one_to_one, rotation_error_deg
from .scenes import Card, Frame, Nuisance, Solid, camera_for, card_face, render

HELD_OUT_FROM = 1000
RESOLUTIONS = ((1280, 720), (1600, 1200))
SCENES_PER_WORLD = 4
CARD_MAX_DEG = 10.0
SOLID_MAX_M, SOLID_MAX_DEG = 0.01, 3.0
SIZE_BINS = (0, 60, 80, 120, 200, 400, 100_000)
TILT_BINS = (0, 20, 40, 50, 60, 70.01)
VISIBLE_BINS = (0.5, 0.75, 0.9, 1.0 + 1e-9)
FACE = (400, 300)  # card face pixels (the physical aspect too)


@dataclass
class World:
    """A database, what each model is (``kinds``: card, box or can; ``extent``: its largest size, m), scenes."""
    db: ModelDatabase
    kinds: dict[str, str]
    extent: dict[str, float]
    frames: list[Frame] = field(default_factory=list)


def is_held_out(seed: int) -> bool:
    return seed >= HELD_OUT_FROM


# --- cards -----------------------------------------------------------------------------------------------

def picture(seed: int, size: tuple[int, int] = (2400, 1200)) -> np.ndarray:
    """One large photo-like picture: card-like tiles under strokes and blobs that cross the tiles' borders,
    so crops of it look alike (same palette, same style) and neighbouring crops share content."""
    w, h = size
    rng = np.random.default_rng([seed, 31])
    img = np.zeros((h, w, 3), np.uint8)
    for y in range(0, h, FACE[1]):
        for x in range(0, w, FACE[0]):
            img[y:y + FACE[1], x:x + FACE[0]] = card_face(int(rng.integers(2_000_000, 3_000_000)))[:h - y, :w - x]
    for _ in range(40):
        p = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        q = (int(p[0] + rng.normal(0, w / 6)), int(p[1] + rng.normal(0, h / 6)))
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        if rng.random() < 0.5:
            cv2.line(img, p, q, colour, int(rng.integers(4, 14)), cv2.LINE_AA)
        else:
            cv2.ellipse(img, p, (int(rng.integers(20, 200)), int(rng.integers(20, 200))), float(rng.uniform(0, 180)),
                        0, 360, colour, int(rng.choice([-1, 6])), cv2.LINE_AA)
    return img


def crops(pic: np.ndarray, count: int, rng) -> list[np.ndarray]:
    """``count`` face-sized pieces cut from ``pic`` as with scissors: adjacent, sharing no pixel, with the
    same palette and the strokes that cross their borders."""
    h, w = pic.shape[:2]
    cols, rows = w // FACE[0], h // FACE[1]
    out = []
    for c in rng.permutation(cols * rows)[:count]:
        r, k = divmod(int(c), cols)
        out.append(np.ascontiguousarray(pic[r * FACE[1]:(r + 1) * FACE[1], k * FACE[0]:(k + 1) * FACE[0]]))
    return out


def card_faces(seed: int, count: int, rng) -> list[np.ndarray]:
    """``count`` card faces: 3/5 from ``bench.scenes.card_face``, 1/5 from ``common.scenes.synthetic.card_texture``
    (words, another style), 1/5 cut from one picture (look-alikes)."""
    n_pic = count // 5
    n_words = count // 5
    base = 10_000_000 + seed * 1000
    faces = [card_face(base + i) for i in range(count - n_pic - n_words)]
    faces += [card_texture(base + 500 + i, *FACE) for i in range(n_words)]
    faces += crops(picture(seed), n_pic, rng)
    return faces


def _tilted(rng, max_tilt_deg: float, line_of_sight: np.ndarray) -> np.ndarray:
    """A card rotation: any spin about its normal, then its normal turned by up to ``max_tilt_deg`` away from
    the line of sight (towards the camera)."""
    spin = rvec_to_matrix(np.array([0.0, 0.0, rng.uniform(0, 2 * np.pi)]))
    tilt = np.radians(rng.uniform(0, max_tilt_deg))
    axis = rng.uniform(0, 2 * np.pi)
    # face-on: the card's +z (its back) points along the line of sight; turn it about an axis across it
    los = line_of_sight / np.linalg.norm(line_of_sight)
    base = _frame_along(los)
    turn = rvec_to_matrix(tilt * (np.cos(axis) * base[:, 0] + np.sin(axis) * base[:, 1]))
    return matrix_to_rvec(turn @ base @ spin)


def _frame_along(z: np.ndarray) -> np.ndarray:
    """A rotation whose third column is ``z`` and whose second points as nearly image-down as it can."""
    y = np.array([0.0, 1.0, 0.0]) - z * z[1]
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


def card_world(seed: int, scenes: int = SCENES_PER_WORLD) -> World:
    rng = np.random.default_rng([seed, 41])
    faces = card_faces(seed, 60, rng)
    order = rng.permutation(60)
    db_faces, distractors = [faces[i] for i in order[:40]], [faces[i] for i in order[40:]]
    widths = rng.uniform(0.06, 0.22, 60)
    models = [build_planar_model(f, float(w), f"card{seed:04d}_{i:02d}") for i, (f, w) in enumerate(zip(db_faces, widths))]
    world = World(ModelDatabase(models), {m.name: "card" for m in models},
                  {m.name: float(w) for m, w in zip(models, widths)})
    for k in range(scenes):
        size = RESOLUTIONS[k % len(RESOLUTIONS)]
        camera = camera_for(size)
        srng = np.random.default_rng([seed, 43, k])
        picks = [("db", int(i)) for i in srng.choice(40, 10, replace=False)]
        picks += [("distractor", int(i)) for i in srng.choice(20, 5, replace=False)]
        cards = []
        for kind, i in picks:
            face, width = (db_faces[i], widths[i]) if kind == "db" else (distractors[i], widths[40 + i])
            px = float(np.exp(srng.uniform(np.log(50), np.log(600))))
            z = camera.fx * width / px
            u, v = srng.uniform(0.08, 0.92) * size[0], srng.uniform(0.08, 0.92) * size[1]
            tvec = z * np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
            cards.append(Card(i, float(width), _tilted(srng, 70.0, tvec), tvec,
                              models[i].name if kind == "db" else None, float(srng.uniform(0.7, 1.25)),
                              float(srng.uniform(-20, 20)), face))
        cards.sort(key=lambda c: -c.tvec[2])
        world.frames.append(render(cards, camera, seed * 100 + k, _nuisance(srng)))
    return world


def _nuisance(rng) -> Nuisance:
    return Nuisance(light=float(rng.uniform(0.1, 0.3)), blur=float(rng.uniform(0.4, 1.2)),
                    noise=float(rng.uniform(1.5, 4.0)), jpeg=int(rng.integers(70, 96)), occluders=int(rng.integers(2, 6)))


# --- boxes and cans --------------------------------------------------------------------------------------

def random_box(rng, face_seed: int) -> Box:
    size = tuple(float(v) for v in rng.uniform(0.06, 0.24, 3))
    faces = {}
    for j, (name, (_, _, _, extent)) in enumerate(box_faces(size).items()):
        if name == "BOTTOM" and rng.random() < 0.5:
            continue  # a face without artwork
        px = 400 / max(extent)
        faces[name] = card_face(face_seed + j, max(60, int(extent[0] * px)), max(60, int(extent[1] * px)))
    return Box(faces, size)


def random_can(rng, face_seed: int) -> Cylinder:
    """A can whose label is three card faces side by side (as densely printed as a card)."""
    radius, height = float(rng.uniform(0.025, 0.05)), float(rng.uniform(0.08, 0.18))
    wl = 900
    hl = max(60, int(wl * height / (2 * np.pi * radius)))
    label = np.hstack([card_face(face_seed + 10 * j, wl // 3, hl) for j in range(3)])
    return Cylinder(label, radius, height, tuple(int(v) for v in rng.integers(100, 230, 3)))


def random_blob(rng, face_seed: int) -> Blob:
    """An irregular lump 6-20 cm long, longer than wide (so its footprint has a heading): an ellipsoid with
    5-8 broad bumps and dents of 10-25% (concave parts that hide others), printed all over with eight card
    faces (equirectangular, as densely as a can's label)."""
    a = float(rng.uniform(0.035, 0.08))
    axes = (a, float(rng.uniform(0.03, 0.065)), max(0.03, a * float(rng.uniform(0.55, 0.8))))
    k = int(rng.integers(5, 9))
    directions = rng.normal(size=(k, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    amplitudes = rng.uniform(0.10, 0.25, k) * np.where(rng.random(k) < 0.4, -1.0, 1.0)
    bumps = np.column_stack([directions, amplitudes, rng.uniform(0.25, 0.6, k)])
    texture = np.vstack([np.hstack([card_face(face_seed + 4 * row + j, 300, 300) for j in range(4)]) for row in range(2)])
    return Blob(texture, axes, bumps)


def build_blob_model(blob: Blob, name: str, views: int = 36, px_per_m: float = 2000.0,
                     config: ExtractionConfig = ExtractionConfig()) -> Model:
    """The builder's model of a blob, in its true frame. There is no face image to build from, so SIFT (the
    detector's own extraction) runs on renders of the blob alone, on a black background, from ``views``
    directions all round, about ``px_per_m`` pixels per metre; each view keeps the features on the part of
    the surface whose direction from the centre is nearer to its own than to any other view's (as a can's
    views keep their sectors), so each spot gives one point, seen nearly head-on, at its exact 3D point
    (``ray_blob``)."""
    directions = sphere_directions(views)
    bound = blob.bound
    distance, f = 4.0 * bound, 4.0 * bound * px_per_m
    side = int(2.4 * f * bound / np.sqrt(distance ** 2 - bound ** 2)) + 16
    K = np.array([[f, 0, side / 2 - 0.5], [0, f, side / 2 - 0.5], [0, 0, 1.0]])
    backdrop = np.zeros((side, side, 3), np.uint8)
    points, descriptors = [], []
    for k, d in enumerate(directions):
        rvec, tvec = look_at(d * distance, np.zeros(3))
        image = render_objects(K, backdrop, [Placement(blob, rvec, tvec)], noise=0.0)
        features = extract_features(to_gray(image), config)
        R, t = rvec_to_matrix(rvec), np.asarray(tvec)
        rays = np.column_stack([(features.xy - K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]], np.ones(len(features))])
        hits, hit = ray_blob(-R.T @ t, rays @ R, blob)
        keep = hit & (np.argmax(hits @ directions.T, axis=1) == k)
        points.append(hits[keep].astype(np.float32))
        descriptors.append(features.descriptors[keep])
    if sum(len(p) for p in points) < 10:
        raise ValueError(f"blob model {name}: its renders have fewer than 10 SIFT features")
    surface = blob_surface(blob)
    return Model(name, np.concatenate(points), np.concatenate(descriptors), np.stack([surface.min(0), surface.max(0)]))


def build_solid(shape, name: str) -> Model:
    """The builder's model of a box, can or blob, in its true frame."""
    if isinstance(shape, Box):
        return build_box_model(shape.faces, shape.size, name)
    if isinstance(shape, Blob):
        return build_blob_model(shape, name)
    return build_cylinder_model(shape.label, shape.radius, shape.height, name)


def solid_pose(rng, shape, camera, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """An object standing upright (or, for a box, lying on a side; a blob upright is on its lowest point)
    with any heading, seen from 0-60 degrees above, anywhere in the central part of the frame."""
    heading = rvec_to_matrix(np.array([0.0, rng.uniform(0, 2 * np.pi), 0.0]))
    lying = np.eye(3)
    if isinstance(shape, Box) and rng.random() < 0.3:
        lying = rvec_to_matrix(np.array([np.pi / 2, 0, 0]) if rng.random() < 0.5 else np.array([0, 0, np.pi / 2]))
    elevation = rvec_to_matrix(np.array([np.radians(rng.uniform(0, 60)), 0.0, 0.0]))  # y (down) away from the camera
    roll = rvec_to_matrix(np.array([0.0, 0.0, np.radians(rng.normal(0, 6))]))
    u, v = rng.uniform(0.15, 0.85) * camera.width, rng.uniform(0.15, 0.85) * camera.height
    tvec = distance * np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
    tvec *= distance / np.linalg.norm(tvec)
    return matrix_to_rvec(roll @ elevation @ heading @ lying), tvec


def object_world(seed: int, scenes: int = SCENES_PER_WORLD) -> World:
    rng = np.random.default_rng([seed, 51])
    base = 20_000_000 + seed * 1000
    shapes = [random_box(rng, base + 10 * i) for i in range(5)] + [random_can(rng, base + 100 + i) for i in range(4)]
    db_shapes = shapes[:3] + shapes[5:8]
    distractors = shapes[3:5] + shapes[8:]
    names = [f"{'box' if isinstance(s, Box) else 'can'}{seed:04d}_{i}" for i, s in enumerate(db_shapes)]
    models = [build_solid(s, n) for s, n in zip(db_shapes, names)]
    world = World(ModelDatabase(models), {n: n[:3] for n in names},
                  {n: float(np.max(m.bbox[1] - m.bbox[0])) for n, m in zip(names, models)})
    world.frames = solid_frames(seed, db_shapes, names, distractors, scenes)
    return world


def solid_frames(seed: int, db_shapes: list, names: list[str], distractors: list, scenes: int) -> list[Frame]:
    """Cluttered scenes of 3-5 of the database's boxes and cans (``db_shapes``, named ``names``), two of the
    ``distractors`` and six distractor cards behind, at both resolutions."""
    frames = []
    for k in range(scenes):
        size = RESOLUTIONS[k % len(RESOLUTIONS)]
        camera = camera_for(size)
        srng = np.random.default_rng([seed, 53, k])
        count = int(srng.integers(min(3, len(db_shapes)), min(6, len(db_shapes) + 1)))
        picks = [(db_shapes[i], names[i]) for i in srng.choice(len(db_shapes), count, replace=False)]
        picks += [(distractors[i], None) for i in srng.choice(len(distractors), 2, replace=False)]
        solids = []
        for shape, name in picks:
            rvec, tvec = solid_pose(srng, shape, camera, float(srng.uniform(0.3, 1.0)))
            solids.append(Solid(Placement(shape, rvec, tvec), name))
        clutter = []
        for j in range(6):  # distractor cards on the table behind
            z = float(srng.uniform(0.9, 1.6))
            t = z * np.array([srng.uniform(-0.5, 0.5), srng.uniform(-0.3, 0.3), 1.0])
            clutter.append(Card(30_000_000 + seed * 100 + j, float(srng.uniform(0.08, 0.2)),
                                _tilted(srng, 50.0, t), t, None))
        clutter.sort(key=lambda c: -c.tvec[2])
        frames.append(render(clutter, camera, seed * 100 + 50 + k, _nuisance(srng), solids))
    return frames


SUITES = {"cards": card_world, "objects": object_world}


# --- scoring ---------------------------------------------------------------------------------------------

def view_tilt_deg(kind: str, rvec: np.ndarray, tvec: np.ndarray) -> float:
    """How obliquely the object is seen: a card's normal against the line of sight; a box's most face-on
    face; a can's side or a blob at its centre (the line of sight against the plane across its up axis)."""
    R = rvec_to_matrix(rvec)
    los = np.asarray(tvec, np.float64) / np.linalg.norm(tvec)
    if kind in ("can", "blob"):
        return float(np.degrees(np.arcsin(min(1.0, abs(float(R[:, 1] @ los))))))
    normals = [R[:, 2]] if kind == "card" else [R[:, i] for i in range(3)]
    return float(np.degrees(np.arccos(min(1.0, max(abs(float(n @ los)) for n in normals)))))


def size_px(extent: float, tvec: np.ndarray, f: float) -> float:
    """The object's largest size in pixels at its distance (a card's width seen face-on)."""
    return float(f * extent / np.linalg.norm(tvec))


def correct(kind: str):
    """The pairing rule of one kind (module docstring)."""
    if kind == "card":
        return lambda det, inst, err: (err < max(TOLERANCE_M, TOLERANCE_REL * float(np.linalg.norm(inst.tvec)))
                                       and rotation_error_deg(det, inst) < CARD_MAX_DEG)
    return lambda det, inst, err: err < SOLID_MAX_M and rotation_error_deg(det, inst) < SOLID_MAX_DEG


def score_frame(world: World, frame: Frame, detections: list[Detection], seed: int, index: int) -> dict:
    """Per instance and per detection: kind, size, tilt, visibility, outcome and pose errors."""
    f = frame.camera.fx
    rule = (lambda det, inst, err: correct(world.kinds[inst.model])(det, inst, err))
    pairs = pair_one_to_one(detections, frame.truth, rule)
    by_truth = {g: (err, d) for err, d, g in pairs}
    by_det = {d: g for _, d, g in pairs}
    res = f"{frame.camera.width}x{frame.camera.height}"
    instances = []
    for g, inst in enumerate(frame.truth):
        kind = world.kinds[inst.model]
        row = {"model": inst.model, "kind": kind, "resolution": res, "visible": inst.visible,
               "size_px": size_px(world.extent[inst.model], inst.tvec, f),
               "tilt_deg": view_tilt_deg(kind, inst.rvec, inst.tvec), "found": g in by_truth}
        if g in by_truth:
            err, d = by_truth[g]
            row.update(t_err_mm=err * 1000, r_err_deg=rotation_error_deg(detections[d], inst))
        instances.append(row)
    dets = []
    for d, det in enumerate(detections):
        kind = world.kinds[det.model]
        row = {"model": det.model, "kind": kind, "resolution": res, "correct": d in by_det,
               "visible": frame.truth[by_det[d]].visible if d in by_det else None,
               "size_px": size_px(world.extent[det.model], det.tvec, f),
               "tilt_deg": view_tilt_deg(kind, det.rvec, det.tvec), "score": float(det.score), "inliers": det.inliers}
        if d not in by_det:
            row["why"] = _why_false(frame, det)
        dets.append(row)
    return {"seed": seed, "scene": index, "instances": instances, "detections": dets}


def _why_false(frame: Frame, det: Detection) -> str:
    """What a false detection is: the right object badly posed (``pose``), or an absent one (``absent``)."""
    same = [inst for inst in frame.truth if inst.model == det.model]
    if not same:
        return "absent"
    inst = min(same, key=lambda i: float(np.linalg.norm(i.tvec - det.tvec)))
    err = float(np.linalg.norm(inst.tvec - det.tvec))
    return (f"pose: {err * 1000:.0f} mm, {rotation_error_deg(det, inst):.0f} deg from a "
            f"{inst.visible:.0%} visible instance")


def run_world(suite: str, seed: int, config: DetectorConfig = DetectorConfig(),
              scenes: int = SCENES_PER_WORLD) -> list[dict]:
    """Generate one world, detect in each scene with the given configuration, score every frame."""
    world = SUITES[suite](seed, scenes)
    detectors: dict[tuple, Detector] = {}
    out = []
    for k, frame in enumerate(world.frames):
        key = (frame.camera.width, frame.camera.height)
        if key not in detectors:
            detectors[key] = Detector(world.db, frame.camera, config)
        t0 = time.perf_counter()
        result = detectors[key].detect(frame.image)
        row = score_frame(world, frame, result.objects, seed, k)
        row["latency_ms"] = result.latency_ms
        row["wall_ms"] = (time.perf_counter() - t0) * 1000
        out.append(row)
    return out


# --- summaries -------------------------------------------------------------------------------------------

def _bin_label(edges, i, unit: str) -> str:
    lo, hi = edges[i], edges[i + 1]
    if i == len(edges) - 2 and hi > 1000:
        return f"over {lo:g}{unit}"
    return f"under {hi:g}{unit}" if i == 0 and lo == 0 else f"{lo:g}-{hi:.3g}{unit}"


def _bin(value, edges) -> int | None:
    if value is None:
        return None
    for i in range(len(edges) - 1):
        if edges[i] <= value < edges[i + 1]:
            return i
    return None


def tally(frames: list[dict], where=lambda row: True) -> dict:
    """Recall (instances at least half visible), precision and median pose errors of the rows ``where`` picks."""
    inst = [r for f in frames for r in f["instances"] if r["visible"] >= MIN_VISIBLE and where(r)]
    dets = [r for f in frames for r in f["detections"] if where(r)]
    found = [r for r in inst if r["found"]]
    med = (lambda v: float(np.median(v)) if v else None)
    return {"instances": len(inst), "found": len(found), "recall": len(found) / len(inst) if inst else None,
            "detections": len(dets), "false": sum(not r["correct"] for r in dets),
            "precision": sum(r["correct"] for r in dets) / len(dets) if dets else None,
            "t_err_mm": med([r["t_err_mm"] for r in found]), "r_err_deg": med([r["r_err_deg"] for r in found])}


def by_bins(frames, kind_filter, key, edges) -> list[tuple[str, dict]]:
    rows = []
    for i in range(len(edges) - 1):
        unit = " px" if key == "size_px" else " deg" if key == "tilt_deg" else ""
        rows.append((_bin_label(edges, i, unit),
                     tally(frames, lambda r, i=i: kind_filter(r) and _bin(r[key], edges) == i)))
    return rows


def targets(frames: list[dict]) -> list[dict]:
    """The issue's targets on these frames: recall and precision by kind and condition."""
    card = (lambda r: r["kind"] == "card")
    rows = [("planar cards, at least 80 px wide, tilt up to 60 deg", 0.9, 0.99,
             tally(frames, lambda r: card(r) and r["size_px"] >= 80 and r["tilt_deg"] <= 60)),
            ("planar cards, 60-80 px wide, tilt up to 60 deg", 0.6, 0.99,
             tally(frames, lambda r: card(r) and 60 <= r["size_px"] < 80 and r["tilt_deg"] <= 60)),
            ("boxes and cans, within 1 cm and 3 deg", 0.93, 0.98, tally(frames, lambda r: r["kind"] in ("box", "can")))]
    out = []
    for name, recall, precision, t in rows:
        if not t["instances"] and not t["detections"]:
            continue
        met = ((t["recall"] is None or t["recall"] >= recall) and (t["precision"] is None or t["precision"] >= precision))
        out.append({"condition": name, "recall_target": recall, "precision_target": precision, **t, "met": bool(met)})
    return out


def _fmt(v, digits=2):
    return "-" if v is None else f"{v:.{digits}f}"


def _table(title: str, rows: list[tuple[str, dict]]) -> list[str]:
    lines = [f"| {title} | found / instances | recall | false / detections | precision | t err mm | r err deg |",
             "|---|---|---|---|---|---|---|"]
    for label, t in rows:
        lines.append(f"| {label} | {t['found']}/{t['instances']} | {_fmt(t['recall'])} | {t['false']}/{t['detections']} "
                     f"| {_fmt(t['precision'], 3)} | {_fmt(t['t_err_mm'], 1)} | {_fmt(t['r_err_deg'], 1)} |")
    return lines


def report(frames: list[dict], seeds: dict, elapsed_s: float) -> str:
    """The markdown report: targets, then every breakdown."""
    lines = ["# Accuracy on unseen objects and views (`moped bench accuracy`)", "",
             f"Seeds: {', '.join(f'{s}: {v}' for s, v in seeds.items())} "
             f"({'held out' if all(is_held_out(x) for v in seeds.values() for x in v) else 'includes tuning seeds'}); "
             f"{len(frames)} scenes, {elapsed_s:.0f} s.", "",
             "## Targets", "", "| condition | recall (target) | precision (target) | met |", "|---|---|---|---|"]
    for t in targets(frames):
        lines.append(f"| {t['condition']} | {_fmt(t['recall'])} ({t['found']}/{t['instances']}; >= {t['recall_target']}) "
                     f"| {_fmt(t['precision'], 3)} ({t['detections'] - t['false']}/{t['detections']}; "
                     f">= {t['precision_target']}) | {'yes' if t['met'] else 'no'} |")
    kinds = sorted({r["kind"] for f in frames for r in f["instances"]})
    lines += ["", "## By kind", ""] + _table("kind", [(k, tally(frames, lambda r, k=k: r["kind"] == k)) for k in kinds])
    res = sorted({r["resolution"] for f in frames for r in f["instances"]})
    for k in kinds:
        pick = (lambda r, k=k: r["kind"] == k)
        lines += ["", f"## {k}: by size (largest extent in px at its distance)", ""] + _table("size", by_bins(frames, pick, "size_px", SIZE_BINS))
        lines += ["", f"## {k}: by tilt", ""] + _table("tilt", by_bins(frames, pick, "tilt_deg", TILT_BINS))
        lines += ["", f"## {k}: by visibility", ""] + _table("visible", by_bins(frames, pick, "visible", VISIBLE_BINS))
        lines += ["", f"## {k}: by resolution", ""] + _table(
            "resolution", [(r, tally(frames, lambda x, r=r, k=k: x["kind"] == k and x["resolution"] == r)) for r in res])
    false = [(f["seed"], f["scene"], d) for f in frames for d in f["detections"] if not d["correct"]]
    lines += ["", "(By visibility: a false detection has no instance, so it is counted in no visibility row.)"]
    lines += ["", f"## False detections ({len(false)})", ""]
    lines += [f"- seed {s} scene {k}: {d['model']} ({d['kind']}, {d['size_px']:.0f} px, {d['tilt_deg']:.0f} deg, "
              f"{d['inliers']} inliers): {d['why']}" for s, k, d in false[:60]]
    lat = [f["latency_ms"] for f in frames]
    lines += ["", f"Latency: median {np.median(lat):.0f} ms per scene (all steps)."]
    return "\n".join(lines) + "\n"


def plot(frames: list[dict], path: Path) -> bool:
    """Recall by size and by tilt for each kind, one figure."""
    plt = pyplot()
    if plt is None:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    kinds = sorted({r["kind"] for f in frames for r in f["instances"]})
    for key, edges, ax, label in (("size_px", SIZE_BINS, axes[0], "size (px)"), ("tilt_deg", TILT_BINS, axes[1], "tilt (deg)")):
        for k in kinds:
            rows = by_bins(frames, lambda r, k=k: r["kind"] == k, key, edges)
            xs = [i for i, (_, t) in enumerate(rows) if t["recall"] is not None]
            ax.plot(xs, [rows[i][1]["recall"] for i in xs], "o-", label=f"{k} recall")
            ps = [i for i, (_, t) in enumerate(rows) if t["precision"] is not None]
            ax.plot(ps, [rows[i][1]["precision"] for i in ps], "x--", label=f"{k} precision")
        ax.set_xticks(range(len(edges) - 1), [lbl for lbl, _ in by_bins(frames, lambda r: True, key, edges)],
                      rotation=20, fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("moped bench accuracy")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def parse_seeds(text: str) -> list[int]:
    """``"1000-1007"``, ``"3,5,9"`` or ``"held-out"`` / ``"tuning"`` (8 seeds each)."""
    if text == "held-out":
        return list(range(HELD_OUT_FROM, HELD_OUT_FROM + 8))
    if text == "tuning":
        return list(range(8))
    out = []
    for part in text.split(","):
        lo, sep, hi = part.partition("-")
        out += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
    return out


def run(suites: list[str], seeds: list[int], out: Path, config: DetectorConfig = DetectorConfig(),
        scenes: int = SCENES_PER_WORLD, jobs: int = 1) -> tuple[Path, list[dict]]:
    """Every (suite, seed) world, on ``jobs`` processes; writes accuracy.md, accuracy.json and accuracy.png
    into ``out``. The results do not depend on ``jobs``."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    worlds = [(s, seed) for s in suites for seed in seeds]
    results: dict[tuple, list[dict]] = {}
    if jobs > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed
        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(run_world, suite, seed, config, scenes): (suite, seed) for suite, seed in worlds}
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                progress(f"accuracy {len(results)}/{len(worlds)} worlds ({futures[future][0]} seed "
                         f"{futures[future][1]}), {time.perf_counter() - t0:.0f} s")
    else:
        for i, (suite, seed) in enumerate(worlds):
            progress(f"accuracy {suite} seed {seed} ({i + 1}/{len(worlds)}), {time.perf_counter() - t0:.0f} s")
            results[suite, seed] = run_world(suite, seed, config, scenes)
    frames = [f for w in worlds for f in results[w]]
    (out / "accuracy.json").write_text(json.dumps({"seeds": seeds, "suites": suites, "frames": frames,
                                                   "targets": targets(frames)}, indent=1, default=float))
    path = out / "accuracy.md"
    path.write_text(report(frames, {s: seeds for s in suites}, time.perf_counter() - t0))
    plot(frames, out / "accuracy.png")
    return path, frames


def cmd_accuracy(args) -> int:
    seeds = parse_seeds(args.seeds)
    suites = list(SUITES) if args.suite == "all" else [args.suite]
    config = DetectorConfig()
    if args.set:
        from common.detect.config import parse_set_options
        config = config.with_overrides(parse_set_options(args.set))
    out = Path(args.out) if args.out else RESULTS / ("accuracy" if all(is_held_out(s) for s in seeds) else "accuracy-tuning")
    path, _ = run(suites, seeds, out, config, args.scenes, args.jobs)
    print(path.read_text())
    return 0
