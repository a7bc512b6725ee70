"""Models built from photographs, on objects nobody tuned on: ``moped bench sfm``.

Every *world* is generated from one seed: two boxes, two cans and one blob (an irregular lump) with random
sizes and artwork (``bench.accuracy``'s generators). Each is photographed like a user would with a phone: 36
photos at 1280x720 around it at two heights, the object 150-260 px wide, standing on a floor in front of a
wall. Per object, seeded: the photos carry the focal length in EXIF (JPEG, like a phone: FocalLength and the
rounded FocalLengthIn35mmFilm) or nothing (PNG); the floor and wall are plain, or textured with other objects
standing around (cluttered).

Each box and can is built with ``build_sfm_model`` (``--scale-length``: its true bounding box's longest
edge, ``longest_extent``), each blob with ``--scale-points`` (``scale_pick``: two marks on it in a photo and
their true distance; its photos, taken from above, do not show its bottom, so its points' box is short) and
measured:

- the *tie*: the similarity that puts the model's points on the true surface (robust least squares,
  ``fit_to_surface``, with the print's matched points on theirs), started from the one the object's own
  print gives (``texture_tie``: the model's descriptors matched to the builder's model of the same print,
  which is in the true frame); its scale
  gives the scale error, its rotation and offset how far the model's frame is from the one the sfm
  builder should give the true object (``true_frame``; axes and origin: 2 mm, 0.5 degrees), and it maps
  true poses to the poses the sfm model should be found in. The spread of the per-photo rotations (built
  against true) is reported too: that is the photos' own pose noise;
- detection: the accuracy suite's cluttered object scenes of these objects (``bench.accuracy.solid_frames``),
  detected with the sfm models and, on the same frames, with the box, cylinder and blob builders' models of
  the same objects (``bench.accuracy.build_solid``); scored one to one at 1 cm and 3 degrees, each scene
  once for each of ``RANSAC_SEEDS`` RANSAC seeds (a marginal instance is found with some seeds and not
  others: with one seed, one instance in 18 moved recall by 0.06 between runs of unchanged models);
- build time.

Seeds below 1000 are for tuning, the rest held out (``bench.accuracy.HELD_OUT_FROM``).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.detect.camera import Camera
from common.detect.config import DetectorConfig
from common.detect.geometry import matrix_to_rvec, rotation_angle_deg, rvec_to_matrix
from common.models.database import ModelDatabase
from common.models.sfm import SfmError, build_sfm_model, footprint_heading
from common.detect.pipeline import Detector
from common.scenes.render import (Blob, Box, Cylinder, Plane, blob_field, blob_surface, box_window, orbit_poses,
                                  ray_blob, room_photo)
from common.scenes.synthetic import card_texture

from .accuracy import (HELD_OUT_FROM, build_solid, is_held_out, parse_seeds, random_blob, random_box,
                       random_can, score_frame, solid_frames, tally, World)
from .data import RESULTS, progress
from .scenes import Instance, card_face

PHOTOS = 36
PHOTO_SIZE = (1280, 720)
PHOTO_ROLL_DEG = 2.0  # a phone held by hand is not level: each photo's roll, one standard deviation
KINDS = ("box", "box", "can", "can")  # then one blob


@dataclass
class PhotoSet:
    """One object's photos (``folder``) and their true poses (R, t: object frame to camera), by file name."""
    name: str
    kind: str
    shape: Box | Cylinder | Blob
    folder: Path
    truth: dict
    camera: Camera
    exif: bool
    cluttered: bool
    objects: list  # (shape, rvec, position) in the scene: the object first, then what stands around it


def plain_texture(rng, size: int = 64) -> np.ndarray:
    """A featureless painted surface: one colour, a faint large-scale shading."""
    colour = rng.uniform(60, 220, 3)
    shade = cv2.resize(rng.uniform(0.93, 1.07, (3, 3)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    return np.clip(colour[None, None, :] * shade[..., None], 0, 255).astype(np.uint8)


def true_frame(shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame ``build_sfm_model`` should give the object standing upright (README, "The model's frame"),
    applied to its exact shape: the rows x, y, z of its axes and its origin in the object's true frame, and
    its bounding box's size along them. For a box and a can that is their own frame; for a blob, y down, x
    and z along its footprint's principal axes (``common.models.sfm.footprint_heading`` of dense surface
    samples; one of its four headings), the origin at the centre of its bounding box in those axes."""
    if isinstance(shape, Box):
        return np.eye(3), np.zeros(3), np.asarray(shape.size, np.float64)
    if isinstance(shape, Cylinder):
        return np.eye(3), np.zeros(3), np.array([2 * shape.radius, shape.height, 2 * shape.radius])
    p = blob_surface(shape)
    a = footprint_heading(p[:, [0, 2]], 0.0)
    axes = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    c = p @ axes.T
    lo, hi = c.min(0), c.max(0)
    return axes, axes.T @ ((lo + hi) / 2), hi - lo


def half_height(shape) -> float:
    """How far the object's lowest point (y down) lies below its origin: it stands on the floor there."""
    if isinstance(shape, Blob):
        return float(blob_surface(shape)[:, 1].max())
    return shape.size[1] / 2 if isinstance(shape, Box) else shape.height / 2


def longest_extent(shape) -> float:
    """The longest edge of the object's bounding box in ``true_frame`` (what ``--scale-length`` is given)."""
    return float(max(true_frame(shape)[2]))


def room(rng, floor_y: float, cluttered: bool, seed: int) -> list[Plane]:
    """A 6 m floor at y = ``floor_y`` and a 6 m wide wall 1.5-2.5 m behind the object (+z), plain or textured;
    a textured room also has a 1.2 m rug under the object, densely printed at 1 mm a pixel (``card_face``:
    the floor's large flat shapes, at 3.75 mm a pixel, gave too few points for its plane to be found)."""
    wall_z, height = float(rng.uniform(1.5, 2.5)), 3.0
    floor_tex = card_texture(seed, 1600, 1600) if cluttered else plain_texture(rng)
    wall_tex = card_texture(seed + 1, 1600, 800) if cluttered else plain_texture(rng)
    rug = [Plane(card_face(60_000_000 + seed, 1200, 1200), (0.0, floor_y, 0.0), (1.0, 0, 0), (0, 0, -1.0), (1.2, 1.2))]
    return ([Plane(floor_tex, (0.0, floor_y, 0.0), (1.0, 0, 0), (0, 0, -1.0), (6.0, 6.0))] + (rug if cluttered else [])
            + [Plane(wall_tex, (0.0, floor_y - height / 2, wall_z), (1.0, 0, 0), (0, 1.0, 0), (6.0, height))])


def neighbours(rng, floor_y: float, seed: int) -> list[tuple]:
    """Two or three other boxes and cans standing on the floor 0.25-0.5 m around the object."""
    out = []
    for j in range(int(rng.integers(2, 4))):
        shape = random_box(rng, seed + 10 * j) if j % 2 == 0 else random_can(rng, seed + 10 * j)
        a, r = rng.uniform(0, 2 * np.pi), rng.uniform(0.25, 0.5)
        position = (r * np.sin(a), floor_y - half_height(shape), r * np.cos(a))
        out.append((shape, np.array([0.0, rng.uniform(0, 2 * np.pi), 0.0]), position))
    return out


def write_photo(path: Path, image: np.ndarray, focal_mm: float | None, focal_35mm: int | None) -> None:
    """PNG without metadata, or a JPEG with a phone's EXIF focal length tags (written with Pillow)."""
    if focal_mm is None:
        cv2.imwrite(str(path), image)
        return
    from PIL import Image
    from PIL.ExifTags import IFD
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "MopedBench", "Phone"  # Make, Model
    ifd = exif.get_ifd(IFD.Exif)
    ifd[0x920A] = focal_mm  # FocalLength
    ifd[0xA405] = focal_35mm  # FocalLengthIn35mmFilm
    Image.fromarray(image[..., ::-1]).save(path, quality=92, exif=exif)


def photo_set(shape, kind: str, name: str, folder: Path, seed: int, exif: bool, cluttered: bool,
              count: int = PHOTOS) -> PhotoSet:
    """Photograph ``shape`` like a user: ``count`` photos around it at two heights (module notes)."""
    rng = np.random.default_rng([seed, 71])
    w, h = PHOTO_SIZE
    f = w / 2 / np.tan(np.radians(rng.uniform(55, 70)) / 2)
    camera = Camera(f, f, (w - 1) / 2, (h - 1) / 2, width=w, height=h)
    distance = f * longest_extent(shape) / rng.uniform(150, 260)
    floor_y = half_height(shape)
    planes = room(rng, floor_y, cluttered, seed * 10 + 3)
    objects = [(shape, np.zeros(3), (0.0, 0.0, 0.0))] + (neighbours(rng, floor_y, seed * 10 + 5) if cluttered else [])
    folder.mkdir(parents=True, exist_ok=True)
    sensor_mm = 6.4  # a phone's sensor width: only EXIF's focal length in mm depends on it
    truth = {}
    for i, (rvec, tvec) in enumerate(orbit_poses(count, distance, (20.0, 45.0), seed=seed, roll_deg=PHOTO_ROLL_DEG)):
        image = room_photo(camera.K, PHOTO_SIZE, rvec, tvec, planes, objects, seed=seed * 100 + i,
                           gain=float(rng.uniform(0.85, 1.15)))
        file = f"photo_{i:02d}.{'jpg' if exif else 'png'}"
        write_photo(folder / file, image, f * sensor_mm / w if exif else None,
                    int(round(f * 43.27 / np.hypot(w, h))) if exif else None)
        truth[file] = (rvec_to_matrix(rvec), np.asarray(tvec, np.float64))
    return PhotoSet(name, kind, shape, folder, truth, camera, exif, cluttered, objects)


def scale_pick(ps: PhotoSet, margin_px: int = 20, band_px: int = 30) -> str:
    """What a user gives as ``--scale-points`` for an object without edges or corners (a blob): in the first
    photo where nothing stands in front of them, two well-textured spots on the object far apart (as the
    build's error message asks), ``margin_px`` inside its outline (the depth search compares 15 x 15
    patches), and the true distance between the surface points they show (a tape measure between two marks
    on it). The spots: within ``band_px`` rows of the object's middle row, in the left and the right third
    of its width, the pixel of most texture both ways (``cv2.cornerMinEigenVal`` over 15 x 15)."""
    K, size = ps.camera.K, (ps.camera.width, ps.camera.height)
    for photo in sorted(ps.truth):
        R, t = ps.truth[photo]
        x0, y0, x1, y1 = box_window(K, R, t, (ps.shape.bound,) * 3, size)
        v, u = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        rays = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)], 1)
        points, hit = ray_blob(-R.T @ t, rays @ R, ps.shape)
        points = points.reshape(*u.shape, 3)
        inner = cv2.erode(hit.reshape(u.shape).astype(np.uint8), np.ones((2 * margin_px + 1,) * 2, np.uint8)) > 0
        rows = np.nonzero(inner.any(1))[0]
        if len(rows) == 0:
            continue
        middle = rows[len(rows) // 2]
        cols = np.nonzero(inner[middle])[0]
        gray = cv2.cvtColor(cv2.imread(str(ps.folder / photo)), cv2.COLOR_BGR2GRAY)
        texture = cv2.cornerMinEigenVal(gray, 15)[y0:y1, x0:x1]
        near = np.zeros_like(inner)
        near[max(middle - band_px, 0):middle + band_px + 1] = True
        third = (cols[-1] - cols[0]) / 3
        picks = []
        for lo, hi in ((cols[0], cols[0] + third), (cols[-1] - third, cols[-1])):
            where = inner & near & (np.arange(u.shape[1]) >= lo)[None] & (np.arange(u.shape[1]) <= hi)[None]
            r, c = np.unravel_index(int(np.argmax(np.where(where, texture, -1.0))), where.shape)
            picks.append((int(r), int(c)))
        rvec = matrix_to_rvec(R)
        alone = room_photo(K, size, rvec, t, [], ps.objects[:1], noise=0.0)
        seen = room_photo(K, size, rvec, t, [], ps.objects, noise=0.0)
        pixels = [(x0 + c, y0 + r) for r, c in picks]
        if any(np.any(alone[y - 8:y + 9, x - 8:x + 9] != seen[y - 8:y + 9, x - 8:x + 9]) for x, y in pixels):
            continue  # another object hides one of them here
        metres = float(np.linalg.norm(points[picks[0]] - points[picks[1]]))
        return f"{photo}:{pixels[0][0]},{pixels[0][1]}:{pixels[1][0]},{pixels[1][1]}:{metres:.6f}"
    raise ValueError(f"{ps.name}: no photo shows two points on it to pick")


def world_objects(seed: int) -> list[tuple[str, object]]:
    """The world's boxes and cans (``KINDS``), then its blob, drawn from a stream of its own."""
    rng = np.random.default_rng([seed, 73])
    base = 40_000_000 + seed * 1000
    # Face seeds 100 apart: a can's label takes face_seed + 0, 10, 20 and a box's faces face_seed + 0..5, so
    # objects 10 apart shared artwork (the two cans two thirds of their labels: look-alikes, found in each
    # other's place).
    return [(k, random_box(rng, base + 100 * i) if k == "box" else random_can(rng, base + 100 * i))
            for i, k in enumerate(KINDS)] + [("blob", random_blob(np.random.default_rng([seed, 74]), base + 500))]


def surface_distance(shape, p: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points (N, 3) in the object's true frame to its surface (negative inside)."""
    if isinstance(shape, Blob):  # f / |grad f|: exact on the surface, first order near it
        h = 1e-6
        gradient = np.stack([blob_field(shape, p + h * e) - blob_field(shape, p - h * e) for e in np.eye(3)], 1) / (2 * h)
        return blob_field(shape, p) / np.maximum(np.linalg.norm(gradient, axis=1), 1e-9)
    if isinstance(shape, Box):
        q = np.abs(p) - np.asarray(shape.size) / 2
    else:
        q = np.column_stack([np.hypot(p[:, 0], p[:, 2]) - shape.radius, np.abs(p[:, 1]) - shape.height / 2])
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def photo_rotations(built: dict, truth: dict) -> tuple[np.ndarray, float]:
    """Per photo, the rotation from the model frame to the true frame (its true rotation's inverse times its
    built one); their mean and the largest deviation from it (degrees). Unlike the photos' translations these
    do not depend on the focal length the reconstruction found."""
    As = [truth[n][0].T @ Rb for n, (Rb, _) in built.items()]
    U, _, Vt = np.linalg.svd(sum(As))
    A = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    return A, float(max(rotation_angle_deg(A, x) for x in As))


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity dst ~ s R src + b of least squares (Umeyama 1991): s, R, b."""
    ms, md = src.mean(0), dst.mean(0)
    U, S, Vt = np.linalg.svd((dst - md).T @ (src - ms) / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / ((src - ms) ** 2).sum(1).mean())
    return s, R, md - s * R @ ms


def texture_tie(model, truth_model, seed: int, tolerance: float = 0.003) -> tuple[np.ndarray, np.ndarray, tuple]:
    """The rotation and offset (A, b), x_true ~ A (s x) + b, that the object's own print gives: each sfm
    point's descriptors matched to the true model's (built from the same print in the true frame; ratio
    test), then a RANSAC similarity over the 3D pairs (inliers within ``tolerance`` m); and the pairs that
    agree (model points, true points). Unlike the photos' poses it fixes a can's turn about its axis as
    well as the rest."""
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(model.descriptors.astype(np.float32),
                                               truth_model.descriptors.astype(np.float32), k=2)
    good = [(m.queryIdx, m.trainIdx) for m, n in (p for p in pairs if len(p) == 2) if m.distance < 0.8 * n.distance]
    src = model.points[[q for q, _ in good]].astype(np.float64)
    dst = truth_model.points[[t for _, t in good]].astype(np.float64)
    rng, best = np.random.default_rng(seed), np.zeros(len(src), bool)
    for _ in range(1000):
        pick = rng.choice(len(src), 3, replace=False)
        if np.linalg.norm(np.cross(src[pick[1]] - src[pick[0]], src[pick[2]] - src[pick[0]])) < 1e-6:
            continue  # the same point twice (a point keeps several descriptors), or three in a line
        s, R, b = similarity(src[pick], dst[pick])
        inliers = np.linalg.norm(src @ (s * R).T + b - dst, axis=1) < tolerance
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < 6:
        raise ValueError(f"{model.name}: its print does not match the true model's ({best.sum()} pairs agree)")
    s, R, b = similarity(src[best], dst[best])
    return R, b, (src[best], dst[best])


def frame_error_deg(shape, A: np.ndarray) -> float:
    """How far (degrees) the model's axes are from ``true_frame``'s, given the rotation ``A`` from the
    model frame to the true frame: both have y down along the floor's normal, so for a box or a blob the
    nearest of its four headings about y counts, for a can (round about y) only the tilt of y."""
    if isinstance(shape, Cylinder):
        return float(np.degrees(np.arccos(min(1.0, abs(A[1, 1])))))
    axes = true_frame(shape)[0]
    return min(rotation_angle_deg(axes.T @ rvec_to_matrix(np.array([0.0, k * np.pi / 2, 0.0])), A) for k in range(4))


def fit_to_surface(shape, points: np.ndarray, A: np.ndarray, b0: np.ndarray, pairs: tuple) -> dict:
    """The similarity x_true = A' (s x) + b that best puts the model's points on the true surface and the
    print's matched points (``pairs``: model points, true points) on theirs (robust least squares, from the
    rotation ``A`` and offset ``b0``): its scale, rotation, offset and the points' distances to the surface
    after it. The surface alone leaves a can's turn about its axis free (seen: 3 degrees apart for two
    scales of one model); the pairs fix it."""
    from scipy.optimize import least_squares
    src, dst = pairs

    def transform(v, x):
        return (x * np.exp(v[6])) @ (rvec_to_matrix(v[:3]) @ A).T + v[3:6]

    fit = least_squares(lambda v: np.concatenate([surface_distance(shape, transform(v, points)),
                                                  (transform(v, src) - dst).ravel()]),
                        np.r_[np.zeros(3), b0, 0.0], loss="soft_l1", f_scale=0.001)
    d = np.abs(surface_distance(shape, transform(fit.x, points)))
    return {"scale": float(np.exp(fit.x[6])), "A": rvec_to_matrix(fit.x[:3]) @ A, "b": fit.x[3:6],
            "surface_mm_median": float(np.median(d) * 1000), "surface_mm_p90": float(np.percentile(d, 90) * 1000)}


def build_world(seed: int, root: Path) -> tuple[list[PhotoSet], list[dict], list]:
    """Photograph and build every object of the world; the photo sets, their measurements, the models."""
    rng = np.random.default_rng([seed, 75])
    sets, rows, models = [], [], []
    for i, (kind, shape) in enumerate(world_objects(seed)):
        name = f"sfm{seed:04d}_{i}_{kind}"
        choice = np.random.default_rng([seed, 76]) if kind == "blob" else rng  # the blob's own: the rest as before
        exif, cluttered = bool(choice.random() < 0.5), bool(choice.random() < 0.5)
        ps = photo_set(shape, kind, name, root / name, seed * 10 + i, exif, cluttered)
        progress(f"sfm seed {seed}: {name} ({'EXIF' if exif else 'no EXIF'}, {'cluttered' if cluttered else 'plain'}) "
                 "photographed, building")
        t0 = time.perf_counter()
        row = {"seed": seed, "name": name, "kind": kind, "exif": exif, "cluttered": cluttered,
               "true_extent_m": longest_extent(shape)}
        try:
            if kind == "blob":  # no box to measure: a known distance between two marks, as a user would
                row["scale_from"] = scale_pick(ps)
                result = build_sfm_model(ps.folder, name, scale_points=row["scale_from"], progress=lambda m: None)
            else:
                row["scale_from"] = f"--scale-length {longest_extent(shape):.4f}"
                result = build_sfm_model(ps.folder, name, scale_length=longest_extent(shape), progress=lambda m: None)
        except SfmError as exc:
            row.update(error=str(exc), build_s=time.perf_counter() - t0)
            rows.append(row)
            sets.append(ps)
            models.append(None)
            progress(f"sfm seed {seed}: {name} failed: {exc}")
            continue
        _, spread_deg = photo_rotations(result.poses, ps.truth)
        fit = fit_to_surface(shape, result.model.points, *texture_tie(result.model, build_solid(shape, name), seed))
        row.update(build_s=time.perf_counter() - t0, photos=len(result.poses), points=len(result.model.points),
                   scale_error=1.0 / fit["scale"] - 1.0, focal=result.focal, focal_error=result.focal / ps.camera.fx - 1.0,
                   spread_deg=spread_deg, surface_mm_median=fit["surface_mm_median"],
                   surface_mm_p90=fit["surface_mm_p90"], up_deg=float(np.degrees(np.arccos(min(1.0, abs(fit["A"][1, 1]))))),
                   frame_deg=frame_error_deg(shape, fit["A"]),
                   origin_mm=float(np.linalg.norm(fit["b"] - true_frame(shape)[1]) * 1000),
                   tie={"A": fit["A"].tolist(), "b": fit["b"].tolist()})
        progress(f"sfm seed {seed}: {name}: {row['build_s']:.0f} s, scale {row['scale_error']:+.2%}, "
                 f"surface {row['surface_mm_p90']:.1f} mm (90%), rotation spread {row['spread_deg']:.2f} deg, "
                 f"focal {row['focal_error']:+.2%}")
        rows.append(row)
        sets.append(ps)
        models.append(result.model)
    return sets, rows, models


def tied(inst: Instance, tie: dict) -> Instance:
    """The pose the sfm model should be found in where the object is at ``inst`` (through the tie)."""
    R, A, b = rvec_to_matrix(inst.rvec), np.array(tie["A"]), np.array(tie["b"])
    return Instance(inst.model, matrix_to_rvec(R @ A), R @ b + inst.tvec, inst.visible, inst.area_px)


RANSAC_SEEDS = 5  # each scene detected with RANSAC seeds 0-4


def detect_world(seed: int, sets: list[PhotoSet], rows: list[dict], models: list, scenes: int) -> dict:
    """The world's cluttered scenes, detected with the sfm models and with the builders' models, each
    scene with every RANSAC seed below ``RANSAC_SEEDS`` (scored rows carry ``ransac_seed``)."""
    ok = [i for i, m in enumerate(models) if m is not None]
    shapes, names = [sets[i].shape for i in ok], [sets[i].name for i in ok]
    rng = np.random.default_rng([seed, 77])
    distractors = [random_box(rng, 41_000_000 + seed * 100), random_can(rng, 41_000_000 + seed * 100 + 50)]
    frames = solid_frames(seed + 500_000, shapes, names, distractors, scenes)
    kinds = {n: sets[i].kind for i, n in zip(ok, names)}
    extent = {n: longest_extent(s) for n, s in zip(names, shapes)}
    ties = {sets[i].name: rows[i]["tie"] for i in ok}
    out = {}
    for label, db in (("sfm", ModelDatabase([models[i] for i in ok])),
                      ("builder", ModelDatabase([build_solid(s, n) for s, n in zip(shapes, names)]))):
        world = World(db, kinds, extent)
        detectors, scored = {}, []
        for k, frame in enumerate(frames):
            if label == "sfm":
                frame = type(frame)(frame.image, frame.camera, [tied(t, ties[t.model]) for t in frame.truth])
            for ransac_seed in range(RANSAC_SEEDS):
                key = (frame.camera.width, frame.camera.height, ransac_seed)
                detectors.setdefault(key, Detector(db, frame.camera, DetectorConfig(seed=ransac_seed)))
                row = score_frame(world, frame, detectors[key].detect(frame.image).objects, seed, k)
                scored.append({**row, "ransac_seed": ransac_seed})
        out[label] = scored
    return out


def run_seed(seed: int, root: Path, scenes: int) -> dict:
    sets, rows, models = build_world(seed, root / f"seed{seed}")
    return {"builds": rows, "frames": detect_world(seed, sets, rows, models, scenes)}


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def report(results: dict, elapsed_s: float) -> str:
    builds = [r for res in results.values() for r in res["builds"]]
    frames = {label: [f for res in results.values() for f in res["frames"][label]] for label in ("sfm", "builder")}
    done = [r for r in builds if "error" not in r]
    seeds = sorted(results)
    lines = ["# Models from photographs (`moped bench sfm`)", "",
             f"Seeds {', '.join(map(str, seeds))} ({'held out' if all(map(is_held_out, seeds)) else 'includes tuning seeds'}); "
             f"{len(builds)} objects, {PHOTOS} photos each at {PHOTO_SIZE[0]}x{PHOTO_SIZE[1]}; each scene detected "
             f"with {RANSAC_SEEDS} RANSAC seeds, every instance and detection counted once per seed; {elapsed_s:.0f} s.", "",
             "## Targets", "", "| measure | target | result | met |", "|---|---|---|---|"]
    scale = max((abs(r["scale_error"]) for r in done), default=None)
    surface_mm = max((r["surface_mm_p90"] for r in done), default=None)
    frame = {}  # worst origin and axes, per group of kinds
    for group, kinds in (("boxes and cans", ("box", "can")), ("blobs", ("blob",))):
        of_kind = [r for r in done if r["kind"] in kinds]
        frame[group] = (max((r["origin_mm"] for r in of_kind), default=None),
                        max((r["frame_deg"] for r in of_kind), default=None))
    build_s = max((r["build_s"] for r in builds), default=None)
    t = tally(frames["sfm"])
    rows = [("scale error (worst object)", "<= 1%", _fmt(scale, ".2%"), scale is not None and scale <= 0.01),
            ("frame consistent: one similarity puts the model's points on the true surface (worst object, 90% "
             "of its points within)", "2 mm", f"{_fmt(surface_mm, '.1f')} mm", surface_mm is not None and surface_mm <= 2),
            *((f"frame as specified, {group}: the model's origin and axes against the ones `true_frame` gives the "
               "true object (worst origin, worst axes)", "2 mm, 0.5 deg", f"{_fmt(mm, '.1f')} mm, {_fmt(deg, '.2f')} deg",
               mm is not None and mm <= 2 and deg <= 0.5) for group, (mm, deg) in frame.items()),
            ("detection recall at 1 cm / 3 deg", ">= 0.9", f"{_fmt(t['recall'], '.2f')} ({t['found']}/{t['instances']})",
             t["recall"] is not None and t["recall"] >= 0.9),
            ("detection precision", ">= 0.97", f"{_fmt(t['precision'], '.3f')} ({t['detections'] - t['false']}/{t['detections']})",
             t["precision"] is not None and t["precision"] >= 0.97),
            ("objects that built", "all", f"{len(done)}/{len(builds)}", len(done) == len(builds)),
            (f"build time, {PHOTOS} photos (worst)", "<= 180 s", f"{_fmt(build_s, '.0f')} s", build_s is not None and build_s <= 180)]
    lines += [f"| {a} | {b} | {c} | {'yes' if d else 'no'} |" for a, b, c, d in rows]
    b = tally(frames["builder"])
    lines += ["", "## Detection, sfm models against the builders' models of the same objects (same frames)", "",
              "| models | found / instances | recall | false / detections | precision | t err mm | r err deg |",
              "|---|---|---|---|---|---|---|"]
    for label, x in (("sfm", t), ("builders (box, cylinder, blob)", b)):
        lines.append(f"| {label} | {x['found']}/{x['instances']} | {_fmt(x['recall'], '.2f')} | {x['false']}/{x['detections']} "
                     f"| {_fmt(x['precision'], '.3f')} | {_fmt(x['t_err_mm'], '.1f')} | {_fmt(x['r_err_deg'], '.1f')} |")
    for kind, label in (("box", "boxes"), ("can", "cans"), ("blob", "blobs")):
        x = tally(frames["sfm"], lambda r, k=kind: r["kind"] == k)
        lines.append(f"| sfm, {label} only | {x['found']}/{x['instances']} | {_fmt(x['recall'], '.2f')} | "
                     f"{x['false']}/{x['detections']} | {_fmt(x['precision'], '.3f')} | {_fmt(x['t_err_mm'], '.1f')} | "
                     f"{_fmt(x['r_err_deg'], '.1f')} |")
    lines += ["", "## Every object", "",
              "| object | EXIF | background | scale from | photos | points | scale error | focal error | surface mm (90%) "
              "| origin mm | axes deg | up deg | photo rotation spread deg | build s |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in builds:
        scale_from = "--scale-points" if r.get("scale_from", "").count(":") == 3 else "--scale-length"
        if "error" in r:
            lines.append(f"| {r['name']} | {'yes' if r['exif'] else 'no'} | {'cluttered' if r['cluttered'] else 'plain'} "
                         f"| {scale_from} | failed: {r['error']} | | | | | | | | | {r['build_s']:.0f} |")
            continue
        lines.append(f"| {r['name']} | {'yes' if r['exif'] else 'no'} | {'cluttered' if r['cluttered'] else 'plain'} | "
                     f"{scale_from} | {r['photos']} | {r['points']} | {r['scale_error']:+.2%} | {r['focal_error']:+.2%} | "
                     f"{r['surface_mm_p90']:.1f} | {r['origin_mm']:.1f} | {r['frame_deg']:.2f} | {r['up_deg']:.2f} | {r['spread_deg']:.2f} | "
                     f"{r['build_s']:.0f} |")
    return "\n".join(lines) + "\n"


def cmd_sfm(args) -> int:
    import tempfile
    seeds = parse_seeds(args.seeds) if args.seeds not in ("held-out", "tuning") else (
        [HELD_OUT_FROM, HELD_OUT_FROM + 1] if args.seeds == "held-out" else [0, 1])
    out = Path(args.out) if args.out else RESULTS / ("sfm" if all(map(is_held_out, seeds)) else "sfm-tuning")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = {}
    with tempfile.TemporaryDirectory(prefix="moped-bench-sfm-") as work:
        for seed in seeds:
            results[seed] = run_seed(seed, Path(work), args.scenes)
    (out / "sfm.json").write_text(json.dumps(results, indent=1, default=float))
    path = out / "sfm.md"
    path.write_text(report(results, time.perf_counter() - t0))
    print(path.read_text())
    return 0
