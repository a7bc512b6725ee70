"""Object models from photographs: multi-view structure from motion with COLMAP (pycolmap).

OpenCV SIFT (the detector's own features; with ``masks``, only those on the object) goes into a COLMAP
database; COLMAP matches every pair of photos, verifies them geometrically and reconstructs incrementally
with bundle adjustment; a photo whose points reproject far worse than the others' was registered in the
wrong place, and is left out (``drop_misregistered``). All photos share one camera, held fixed while
mapping (an object a few hundred pixels wide barely constrains the focal length, and refining it while
mapping lost photos, measured):
a calibrated camera (the detector's own camera_info) as it is; else the focal length the photos' EXIF tags
give (``exif_focal_px``); else a guess that a final bundle adjustment refines (self-calibration,
``self_calibrate``: weak for small objects on plain backgrounds, see the README).

From the reconstruction, ``build_sfm_model`` keeps the points seen in at least ``min_views`` photos,
each with up to ``descriptors_per_point`` of its views' descriptors (spanning how it looks from every
side), drops the background and puts the points in the object's frame, metric:

- background: the floor and walls (``background_planes``: dominant planes with every camera and every
  other point on one side; a face of the object has the rest of the object behind it), then the connected
  group of points where the photos look (``object_mask``): other objects and stray points fall away.
- y points down: along the floor's normal, away from the cameras (without a floor: the direction most
  nearly perpendicular to every photo's image-right axis, ``photos_down``, then square to the object's own
  upright sides where it has them: a can's cylinder axis or a box's side faces, ``upright_sides_down``);
  z and x lie along the sides of
  the smallest rectangle around the points' footprint, z the side pointing most nearly away from the first
  photo's camera, x = y cross z. So the identity rotation shows the object about as the first photo does,
  upright.
- origin at the centre of the object's bounding box in those axes: the points' box (a round footprint's
  around the circle its side points lie on, ``round_footprint``), its top (and, without
  a floor, its bottom) moved out to where the footprint's outline lies on an edge in the photos
  (``outline_height``: texture stops short of the rims, a plain top has no features), the bottom on the floor.
  An object with neither a floor found under it nor upright sides (a lump on a featureless floor, whose
  bottom and widest parts photos from above never see) takes its axes and box from its visual hull instead
  (``visual_hull``: the grid cells inside its GrabCut silhouette in every photo).
- scale: ``scale_length`` is the true length of the longest bounding-box edge, or ArUco markers of known
  side printed beside the object (triangulated from every photo that sees them), or two pixels picked on
  the object in one photo and their true distance (``scale_points``: each put on its pixel's ray, inside the
  object's box, at the depth where its surroundings look alike in the nearest other photos, ``picked_point``).
"""
from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from common.detect.camera import Camera
from common.detect.config import ExtractionConfig
from common.detect.features import Features, extract_features, quietly, read_image, to_gray
from common.detect.geometry import box_corners, rvec_to_matrix
from common.models.database import Model

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")


class SfmError(ValueError):
    """Photographs that do not give a model; the message says why in one line."""


@dataclass(frozen=True)
class SfmOptions:
    """Model building parameters: track length and reprojection error kept, matching and plane fitting.

    ``plane_tolerance`` is relative to the median camera-to-object distance (0.004 at 0.5 m: 2 mm);
    points within 3 tolerances of the plane are background. ``object_gap`` (also relative to that
    distance) joins the object's points into one group; the objects around it stand farther apart.
    ``silhouette_reach``: how far (times the points' height) above and below its points the object's top
    and bottom are looked for in the photos (``outline_height``; 0: the points' box as it is).
    ``visual_hull``: an object with neither a floor found under it nor upright sides (a lump on a
    featureless floor) takes its box from its silhouettes (``visual_hull``) instead.
    ``min_pair_inliers`` and ``min_pose_inliers`` are COLMAP's thresholds for starting a model and adding
    a photo, lowered for photos with a few hundred features each. A photo whose points' median reprojection
    error exceeds ``misregistered_factor`` times the photos' median is left out (``drop_misregistered``; 0:
    none is). The bounding box spans each axis from its
    ``quantile`` to its ``1 - quantile`` point (stray points beyond it, e.g. at the silhouette, are dropped).
    """
    min_views: int = 3
    max_error: float = 1.0
    verification_trials: int = 500
    plane_tolerance: float = 0.004
    object_gap: float = 0.06
    min_pair_inliers: int = 40
    min_pose_inliers: int = 15
    misregistered_factor: float = 2.0
    descriptors_per_point: int = 4
    quantile: float = 0.01
    silhouette_reach: float = 0.25
    visual_hull: bool = True
    seed: int = 0
    extraction: ExtractionConfig = field(default_factory=ExtractionConfig)


@dataclass
class SfmResult:
    """A built model, the poses (R, t: model frame to camera frame, metres) of the photos it came from and
    the camera they were reconstructed with (OpenCV's pixel convention)."""
    model: Model
    poses: dict[str, tuple[np.ndarray, np.ndarray]]
    focal: float
    scale: float
    camera: Camera


def stderr_progress(message: str) -> None:
    print(f"moped: sfm: {message}", file=sys.stderr, flush=True)


def list_photos(directory: str | Path) -> list[str]:
    """Names of the photos in a folder, sorted."""
    directory = Path(directory)
    if not directory.is_dir():
        raise SfmError(f"{directory}: not a folder of photos")
    return sorted(p.name for p in directory.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)


def colmap_params(values) -> str:
    """Camera parameters as COLMAP's comma-separated text (plain floats: numpy's repr is not a number)."""
    return ",".join(repr(float(v)) for v in values)


def colmap_camera(camera: Camera) -> tuple[str, str]:
    """A calibrated camera as COLMAP's model name and parameters (its pixel centres are at +0.5)."""
    fx, fy, cx, cy = camera.raw or (camera.fx, camera.fy, camera.cx, camera.cy)  # the photos' own K
    params = [fx, fy, cx + 0.5, cy + 0.5]
    if not camera.is_distorted:
        return "PINHOLE", colmap_params(params)
    dist = list(camera.dist) + [0.0] * (8 - len(camera.dist))
    if len(camera.dist) <= 4:
        return "OPENCV", colmap_params(params + dist[:4])
    return "FULL_OPENCV", colmap_params(params + dist[:8])


PHONE_FOCAL_35MM = 26.0  # a phone's main camera, 35 mm-equivalent (24-28 mm): the guess without EXIF
FOCAL_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # EXIF FocalPlaneResolutionUnit: inch, cm, mm, um


def exif_focal_px(path: Path) -> tuple[float, str] | None:
    """The focal length in pixels that a photo's EXIF tags give, and which tags gave it, or None.

    FocalLength (mm) with FocalPlaneXResolution (pixels per unit of the sensor, scaled to the photo's width
    by PixelXDimension) is exact; FocalLengthIn35mmFilm (whole millimetres, what phones write) is converted
    by the diagonal, as CIPA DC-008 defines it (43.27 mm), so it is good to about 2%."""
    from PIL import Image, UnidentifiedImageError
    try:
        with Image.open(path) as image:
            (w, h), tags = image.size, image.getexif().get_ifd(0x8769)
    except (OSError, UnidentifiedImageError, SyntaxError):
        return None
    focal_mm, x_res, pixels_x = tags.get(0x920A), tags.get(0xA20E), tags.get(0xA002)
    unit_mm = FOCAL_PLANE_UNIT_MM.get(int(tags.get(0xA210, 2)))
    if focal_mm and x_res and unit_mm:
        scale = w / float(pixels_x) if pixels_x else 1.0
        return float(focal_mm) * float(x_res) / unit_mm * scale, "EXIF FocalLength and FocalPlaneXResolution"
    focal_35 = tags.get(0xA405)
    if focal_35:
        return float(focal_35) * float(np.hypot(w, h)) / 43.27, "EXIF FocalLengthIn35mmFilm"
    return None


def photo_camera(photo_dir: Path, names: list[str], camera: Camera | None,
                 progress: Callable[[str], None]) -> tuple[str, str, bool]:
    """One camera for all the photos, as COLMAP's model name and parameters, and whether its focal length
    is to be refined (self-calibration): ``camera`` when given; else the focal length that the photos'
    EXIF tags agree on; else a phone's main camera (``PHONE_FOCAL_35MM``) as the guess that bundle
    adjustment refines."""
    if camera is not None:
        progress(f"camera: calibrated, fx {camera.fx:.1f} px (held fixed)")
        return (*colmap_camera(camera), False)
    h, w = to_gray(read_image(str(photo_dir / names[0]))).shape
    found = [exif_focal_px(photo_dir / n) for n in names]
    focals = [f for f, _ in filter(None, found)]
    if len(focals) == len(names) and max(focals) - min(focals) < 0.005 * max(focals):
        focal = float(np.median(focals))
        progress(f"camera: focal {focal:.1f} px from {found[0][1]} (held fixed)")
        return "SIMPLE_PINHOLE", colmap_params((focal, w / 2, h / 2)), False
    if focals:
        progress(f"camera: EXIF focal lengths on {len(focals)} of {len(names)} photos, "
                 f"{min(focals):.0f}-{max(focals):.0f} px, not one camera: self-calibrating")
    else:
        progress("camera: no EXIF focal length: self-calibrating")
    return "SIMPLE_PINHOLE", colmap_params((PHONE_FOCAL_35MM * np.hypot(w, h) / 43.27, w / 2, h / 2)), True


def write_database(db_path: Path, photo_dir: Path, names: list[str], camera_model: str, camera_params: str,
                   config: ExtractionConfig, masks: Path | None, progress: Callable[[str], None]) -> dict[int, Features]:
    """A COLMAP database of the photos, all taken by one camera, with OpenCV SIFT; features by image id.
    With ``masks``, only the features on a mask's non-zero pixels are kept (the mask of photo ``a.jpg``
    is ``a.jpg.png`` or ``a.png`` there)."""
    import pycolmap
    pycolmap.Database.open(db_path).close()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model, reader.camera_params = camera_model, camera_params
    pycolmap.import_images(db_path, photo_dir, pycolmap.CameraMode.SINGLE, image_names=names, options=reader)
    features = {}
    with pycolmap.Database.open(db_path) as db:
        images = db.read_all_images()
        for i, image in enumerate(images):
            gray = to_gray(read_image(str(photo_dir / image.name)))
            f = extract_features(gray, config)
            if masks is not None:
                mask = read_mask(masks, image.name)
                if mask.shape != gray.shape:
                    raise SfmError(f"{masks}: the mask of {image.name} is {mask.shape[1]}x{mask.shape[0]}, "
                                   f"the photo {gray.shape[1]}x{gray.shape[0]}")
                f = masked(f, mask)
            db.write_keypoints(image.image_id, (f.xy + 0.5).astype(np.float32))  # COLMAP: pixel centres at +0.5
            db.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT,
                                                                             f.descriptors))
            features[image.image_id] = f
            progress(f"features {i + 1}/{len(images)}: {image.name}, {len(f)} keypoints")
    return features


def read_mask(masks: Path, name: str) -> np.ndarray:
    """The mask of one photo (non-zero: the object), or SfmError naming what is missing."""
    for candidate in (masks / f"{name}.png", masks / f"{Path(name).stem}.png"):
        if candidate.is_file():
            mask = cv2.imread(str(candidate), cv2.IMREAD_GRAYSCALE)
            if mask is None:
                raise SfmError(f"{candidate}: not an image")
            return mask
    raise SfmError(f"{masks}: no mask for {name} ({name}.png or {Path(name).stem}.png)")


def masked(features: Features, mask: np.ndarray) -> Features:
    """The features on the mask's non-zero pixels (the mask is the photo's size)."""
    xy = np.clip(np.rint(features.xy).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
    keep = mask[xy[:, 1], xy[:, 0]] > 0
    return Features(features.xy[keep], features.descriptors[keep])


def match_photos(db_path: Path, options: SfmOptions, progress: Callable[[str], None]) -> int:
    """Match every pair of photos and verify the matches geometrically; returns the verified pairs."""
    import pycolmap
    with pycolmap.Database.open(db_path) as db:
        n = db.num_images()
    progress(f"matching {n * (n - 1) // 2} photo pairs")
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.max_num_trials = options.verification_trials
    verification.ransac.random_seed = options.seed
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1  # as mapping: the matcher's thread pool was the one part left threaded, and a
    # rebuild under CI's load once gave 3115 points, not 3111 (not reproduced since); 1.2 s more for 30 photos
    pycolmap.match_exhaustive(db_path, matching_options=matching, verification_options=verification)
    with pycolmap.Database.open(db_path) as db:
        pairs = db.num_verified_image_pairs()
    progress(f"{pairs} pairs matched")
    return pairs


def reconstruct(db_path: Path, photo_dir: Path, out_dir: Path, refine_focal: bool, options: SfmOptions,
                progress: Callable[[str], None]):
    """COLMAP's incremental reconstruction with the camera held fixed (an object a few hundred pixels
    wide barely constrains the focal length: refining it while mapping loses photos, measured), then with
    ``refine_focal`` a global bundle adjustment that refines it (self-calibration). The one model, or
    SfmError when the photos do not give one."""
    import pycolmap
    with pycolmap.Database.open(db_path) as db:
        n = db.num_images()
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.random_seed = options.seed
    pipeline.num_threads = 1  # reproducible: threaded mapping gave 1098 and 1309 points from one photo set; as fast
    pipeline.min_model_size = 3
    # a small object in each photo gives a few hundred features, not COLMAP's usual thousands
    pipeline.mapper.init_min_num_inliers = options.min_pair_inliers
    pipeline.mapper.abs_pose_min_num_inliers = options.min_pose_inliers
    pipeline.mapper.init_min_tri_angle = 8.0
    pipeline.ba_refine_focal_length = pipeline.ba_refine_extra_params = False
    pipeline.mapper.abs_pose_refine_focal_length = pipeline.mapper.abs_pose_refine_extra_params = False
    registered = [0]

    def on_register(first: bool):
        registered[0] = 2 if first else registered[0] + 1
        progress(f"mapping: registered {registered[0]}/{n} photos")

    recs = pycolmap.incremental_mapping(db_path, photo_dir, out_dir, pipeline,
                                        initial_image_pair_callback=lambda: on_register(True),
                                        next_image_callback=lambda: on_register(False))
    if not recs:
        raise SfmError(f"the {n} photos do not reconstruct: too few matches between them "
                       "(photograph a textured object, 10-20 degrees apart)")
    best = max(recs.values(), key=lambda r: r.num_reg_images())
    names = {im.name for im in best.images.values() if im.has_pose}
    others = [{im.name for im in r.images.values() if im.has_pose} - names for r in recs.values() if r is not best]
    apart = [len(o) for o in others if len(o) >= max(3, n // 5)]
    if apart:
        raise SfmError(f"the photos form {1 + len(apart)} disconnected models ({len(names)}, "
                       f"{', '.join(map(str, apart))} photos): add photos between them")
    if len(names) < max(3, n // 2):
        with pycolmap.Database.open(db_path) as db:
            left = sorted(im.name for im in db.read_all_images() if im.name not in names)
        raise SfmError(f"only {len(names)} of {n} photos reconstruct; left out: {', '.join(left)}")
    best = drop_misregistered(best, options.misregistered_factor, max(3, n // 2), progress)
    return self_calibrate(best, progress) if refine_focal else best


def photo_errors(rec) -> dict[str, float]:
    """Each registered photo's median reprojection error (px) over the points it sees."""
    errors = {}
    for image in rec.images.values():
        seen = [p for p in image.points2D if p.has_point3D()] if image.has_pose else []
        if seen:
            uv = np.array([image.project_point(rec.points3D[p.point3D_id].xyz) for p in seen])
            errors[image.name] = float(np.median(np.linalg.norm(uv - np.array([p.xy for p in seen]), axis=1)))
    return errors


def misregistered(errors: dict[str, float], factor: float) -> list[str]:
    """The photos whose median reprojection error (``photo_errors``) is over ``factor`` times the photos'
    median of them, sorted."""
    if not errors or factor <= 0:
        return []
    typical = float(np.median(list(errors.values())))
    return sorted(name for name, e in errors.items() if e > factor * typical)


def drop_misregistered(rec, factor: float, keep_at_least: int, progress: Callable[[str], None]):
    """The reconstruction without the photos registered in the wrong place (``misregistered``), bundle-
    adjusted again with the camera as it is. A small object seen nearly affinely, with nothing behind it to
    pose the photos by, fixes each photo's rotation weakly: on a 6 cm can against a plain floor three photos
    registered 15-20 degrees and 18-28 cm from their place on the orbit, their points reprojecting 1.0-1.5 px
    off (median) where the other photos' did 0.3-0.8 px, and bent the whole model (the others 1-8 degrees
    off, the scale 1.1%). Without them (and a fourth, 7.8 degrees off) the rest came to within 3.3 degrees.
    Nothing is dropped when fewer than ``keep_at_least`` photos would be left."""
    errors = photo_errors(rec)
    bad = misregistered(errors, factor)
    if not bad or len(errors) - len(bad) < keep_at_least:
        return rec
    typical = float(np.median(list(errors.values())))
    progress(f"mapping: left out {', '.join(bad)}: their points reproject "
             f"{', '.join(f'{errors[b]:.2f}' for b in bad)} px off (median), the photos' median is {typical:.2f} px")
    for frame_id in [image.frame_id for image in rec.images.values() if image.name in bad]:
        rec.deregister_frame(frame_id)
    bundle_adjust(rec, refine_focal=False)
    return rec


def bundle_adjust(rec, refine_focal: bool) -> None:
    """COLMAP's global bundle adjustment of ``rec`` in place, the camera's focal length refined or held, on
    one thread (reproducible: threaded, one photo set's scale varied by 1.2% between runs) and silent."""
    import pycolmap
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = refine_focal
    ba.refine_extra_params = ba.refine_principal_point = False
    ba.print_summary = False  # COLMAP's report goes to stderr whatever its log level
    ba.ceres.solver_options.num_threads = 1
    level = pycolmap.logging.minloglevel
    quietly(pycolmap.bundle_adjustment, rec, ba)  # it sets COLMAP's log level back to INFO, and logs
    pycolmap.logging.minloglevel = level


def self_calibrate(rec, progress: Callable[[str], None], start: tuple[float, float] = (0.85, 1.15),
                   agree: float = 0.02):
    """Refine the one camera's focal length by bundle adjustment, started from ``start`` x the mapped one;
    keep the result only when both starts end within ``agree`` of each other. An object a few hundred
    pixels wide seen from all round is nearly an affine view: its photos can leave the focal length
    undetermined (measured: refined 120% off), and then the mapped guess is kept and said."""
    import pycolmap
    camera_id = next(iter(rec.cameras))
    mapped = rec.cameras[camera_id].mean_focal_length()
    tries = []
    for factor in start:
        trial = pycolmap.Reconstruction(rec)
        camera = trial.cameras[camera_id]
        camera.params = [p * factor if i in camera.focal_length_idxs() else p for i, p in enumerate(camera.params)]
        trial.cameras[camera_id] = camera
        bundle_adjust(trial, refine_focal=True)
        tries.append((trial.compute_mean_reprojection_error(), trial.cameras[camera_id].mean_focal_length(), trial))
    focals = [f for _, f, _ in tries]
    if abs(focals[0] - focals[1]) > agree * np.mean(focals):
        progress(f"camera: the photos do not determine the focal length (refined to {focals[0]:.0f} and "
                 f"{focals[1]:.0f} px from two starts): kept the guess, {mapped:.0f} px; give --camera or "
                 "photos with EXIF for a metric model")
        return rec
    best = min(tries, key=lambda x: x[0])
    progress(f"camera: self-calibrated focal {best[1]:.1f} px")
    return best[2]


def spread_subset(rows: np.ndarray, count: int) -> list[int]:
    """Up to ``count`` rows that span the set: its medoid (the row with the smallest summed distance to
    the others), then each time the row farthest from those chosen (farthest-point sampling)."""
    x = rows.astype(np.float32)
    d = np.sqrt(np.maximum(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1), 0))
    chosen = [int(np.argmin(d.sum(1)))]
    while len(chosen) < min(count, len(rows)):
        chosen.append(int(np.argmax(d[chosen].min(0))))
    return chosen


def track_points(rec, features: dict[int, Features], min_views: int, max_error: float,
                 per_point: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """Points (N, 3) seen in ``min_views`` photos or more within ``max_error`` px, and for each up to
    ``per_point`` of its views' SIFT descriptors (uint8 rows), chosen to span how it looks from every side
    (``spread_subset``)."""
    xyz, desc = [], []
    for point in rec.points3D.values():
        elements = point.track.elements
        if len(elements) < min_views or point.error > max_error:
            continue
        rows = np.stack([features[e.image_id].descriptors[e.point2D_idx] for e in elements])
        xyz.append(point.xyz)
        desc.append(rows[spread_subset(rows, per_point)])
    return np.array(xyz).reshape(-1, 3), desc


def camera_poses(rec) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World-to-camera (R, t) of each registered photo, by name."""
    out = {}
    for image in rec.images.values():
        if image.has_pose:
            m = image.cam_from_world().matrix()
            out[image.name] = (m[:, :3].copy(), m[:, 3].copy())
    return out


def fit_plane(xyz: np.ndarray, tolerance: float, seed: int,
              iterations: int = 500) -> tuple[np.ndarray, float, np.ndarray]:
    """RANSAC plane n . x + d = 0 (unit n) with the most points within ``tolerance``, refined on them
    by least squares; returns n, d and the inlier mask."""
    rng = np.random.default_rng(seed)
    best = np.zeros(len(xyz), bool)
    for _ in range(iterations):
        a, b, c = xyz[rng.choice(len(xyz), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        inliers = np.abs((xyz - a) @ n) < tolerance
        if inliers.sum() > best.sum():
            best = inliers
    centre = xyz[best].mean(0)
    n = np.linalg.svd(xyz[best] - centre)[2][2]
    inliers = np.abs((xyz - centre) @ n) < tolerance
    return n, float(-n @ centre), inliers


def background_planes(xyz: np.ndarray, centres: np.ndarray, tolerance: float, seed: int,
                      tries: int = 6) -> list[tuple[np.ndarray, float]]:
    """The floor and walls: dominant planes (5% of the points or more, found one after another) with every
    camera on one side and the other points on the cameras' side too. A face of the object fails that test
    (the rest of the object lies behind it, or cameras see it from both sides). Returns (n, d) per plane,
    n pointing away from the cameras."""
    planes = []
    keep = np.ones(len(xyz), bool)    # not on or behind a background plane found so far
    search = keep.copy()              # not yet part of any plane tried
    for k in range(tries):
        idx = np.flatnonzero(search)
        if len(idx) < max(30, 0.05 * len(xyz)):
            break
        n, d, _ = fit_plane(xyz[idx], tolerance, seed + k)
        inliers = np.abs(xyz @ n + d) < tolerance
        if (inliers & search).sum() < 0.05 * len(xyz):
            break
        side = centres @ n + d
        if side[0] > 0:
            n, d, side = -n, -d, -side
        behind = keep & ~inliers & (xyz @ n + d > 3 * tolerance)
        if np.all(side < 0) and behind.sum() <= 0.03 * (keep & ~inliers).sum():
            planes.append((n, d))
            keep &= xyz @ n + d < -3 * tolerance
        search &= keep & ~inliers
    return planes


def plane_basis(n: np.ndarray) -> np.ndarray:
    """Two unit vectors (rows) spanning the plane with unit normal ``n``."""
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1)])


def floor_plane(xyz: np.ndarray, plane: tuple[np.ndarray, float], object_points: np.ndarray,
                tolerance: float) -> tuple[np.ndarray, float]:
    """``plane`` found again (``fit_plane``, a quarter of ``tolerance``) among its points within
    ``tolerance`` that do not lie over the object's footprint (its points' convex hull on the plane,
    widened by 3 tolerances): the floor cannot be seen under the object, and the lowest few millimetres
    of this and other objects, within the tolerance, lift and tilt a plane fitted to all of them
    (measured: 5 mm at a box), while the floor's own points agree closely."""
    n, d = plane
    flat = (xyz @ plane_basis(n).T).astype(np.float32)
    hull = cv2.convexHull(flat[object_points])
    on = np.flatnonzero(np.abs(xyz @ n + d) < tolerance)
    outside = [cv2.pointPolygonTest(hull, (float(u), float(v)), True) < -3 * tolerance for u, v in flat[on]]
    candidates = on[np.array(outside, bool)]
    if len(candidates) < 30:
        return plane
    m, _, inliers = fit_plane(xyz[candidates], tolerance / 4, seed=0)  # the floor's own points agree closely
    c = xyz[candidates[inliers]].mean(0)
    m = m if m @ n > 0 else -m
    return m, float(-m @ c)


def photos_down(poses: dict) -> np.ndarray:
    """The world's down direction (unit) that photos held upright give (poses {name: (R, t)}, world to
    camera): each photo's image-right axis is then level whatever its elevation, so down is the direction
    most nearly perpendicular to all of them (the least eigenvector of the sum of their outer products),
    signed like the photos' mean image-down. The mean image-down itself leans toward the photos taken from
    higher up or more often from one side (0.03-0.7 degrees on the benchmark's orbits of level photos). A
    phone's roll tilts the image-right axis, and this estimate follows it a little more than the mean does
    (by 2 cos^2 of the elevation: 2-degree rolls over 36 photos leave it about 0.6 degrees off). The mean is
    kept when the photos' image-right axes span no plane (all taken facing one way)."""
    rights = np.array([R[0] for R, _ in poses.values()])
    mean_down = np.mean([R[1] for R, _ in poses.values()], axis=0)
    w, v = np.linalg.eigh(rights.T @ rights)
    if w[1] < 0.1 * w[2]:
        return mean_down / np.linalg.norm(mean_down)
    return v[:, 0] * np.sign(v[:, 0] @ mean_down)


def viewed_centre(poses: dict) -> np.ndarray:
    """The point nearest to every photo's optical axis (least squares): where the photos look."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for R, t in poses.values():
        axis, eye = R[2], -R.T @ t
        P = np.eye(3) - np.outer(axis, axis)
        A += P
        b += P @ eye
    return np.linalg.solve(A, b)


def object_mask(xyz: np.ndarray, planes: list, centre: np.ndarray, tolerance: float, gap: float) -> np.ndarray:
    """The object's points: on the cameras' side of every background plane (by 3 tolerances), and of those
    the connected group (points closer than ``gap`` join) nearest to where the photos look, ``centre``;
    other objects around it and stray points form groups of their own."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree
    keep = np.ones(len(xyz), bool)
    for n, d in planes:
        keep &= xyz @ n + d < -3 * tolerance
    idx = np.flatnonzero(keep)
    if len(idx) < 3:
        return keep
    pairs = cKDTree(xyz[idx]).query_pairs(gap, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(idx), len(idx)))
    _, label = connected_components(graph, directed=False)
    near = np.linalg.norm(xyz[idx] - centre, axis=1)
    nearest = {}
    for lab, r in zip(label, near):
        nearest[lab] = min(nearest.get(lab, np.inf), r)
    counts = np.bincount(label)
    pick = min(nearest, key=lambda lab: (nearest[lab] - gap * np.log(counts[lab]), lab))
    out = np.zeros(len(xyz), bool)
    out[idx[label == pick]] = True
    return out


def footprint_angle(uv: np.ndarray, quantile: float) -> float:
    """The angle (radians, 0 to pi/2) of the rectangle of least area around the 2D points ``uv`` (N, 2),
    each side spanning its ``quantile`` to ``1 - quantile`` range (so stray points do not tilt it)."""
    angles = np.radians(np.arange(0.0, 90.0, 0.25))
    areas = []
    for a in angles:
        c = uv @ np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        lo, hi = np.quantile(c, [quantile, 1 - quantile], axis=0)
        areas.append(np.prod(hi - lo))
    return float(angles[int(np.argmin(areas))])


def footprint_outline_star(uv: np.ndarray, quantile: float, sectors: int = 36) -> np.ndarray:
    """The outline of the 2D points ``uv`` (N, 2), robust to stray points and to where the points are dense:
    around their median, in each of ``sectors`` equal sectors, the point at the ``1 - quantile`` quantile of
    the points' distances there (sectors without points are left out); (M, 2), in order around."""
    d = uv - np.median(uv, axis=0)
    angle, radius = np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1])
    sector = np.minimum(((angle + np.pi) / (2 * np.pi) * sectors).astype(int), sectors - 1)
    vertices = []
    for k in range(sectors):
        inside = np.nonzero(sector == k)[0]
        if len(inside):
            order = inside[np.argsort(radius[inside], kind="stable")]
            vertices.append(uv[order[int((1 - quantile) * (len(order) - 1))]])
    return np.array(vertices)


def footprint_heading(uv: np.ndarray, quantile: float, rectangular: float = 0.9) -> float:
    """The heading (radians) of the footprint of the 2D points ``uv`` (N, 2): the sides of its smallest
    rectangle (``footprint_angle``) when its outline (``footprint_outline_star``) fills at least
    ``rectangular`` of that rectangle, as a box standing on a face does (an ellipse fills pi / 4 of it); else
    the principal axes of the outline's area (its second moments). The smallest rectangle around a rounded
    lump turns with its bumps: on five of the benchmark's eight blobs it lay 15-27 degrees from those axes,
    while the axes of the outline of the lump's upper 80% (what photos from above show) were the whole's."""
    outline = footprint_outline_star(uv, quantile).astype(np.float32)
    hull = cv2.convexHull(outline)
    _, (w, h), _ = cv2.minAreaRect(hull)
    if len(outline) < 3 or cv2.contourArea(hull) >= rectangular * w * h:
        return footprint_angle(uv, quantile)
    m = cv2.moments(outline)
    return float(0.5 * np.arctan2(2 * m["mu11"], m["mu20"] - m["mu02"]))


def object_axes(xyz: np.ndarray, down: np.ndarray, view: np.ndarray, quantile: float) -> np.ndarray:
    """Rows x, y, z of the object frame in world coordinates: y = ``down``; z along one of the footprint's
    headings (``footprint_heading``), the one nearest to the first photo's viewing direction ``view``."""
    y = down / np.linalg.norm(down)
    e1, e2 = plane_basis(y)
    a = footprint_heading(np.column_stack([xyz @ e1, xyz @ e2]), quantile)
    side = np.cos(a) * e1 + np.sin(a) * e2
    candidates = [side, -side, np.cross(y, side), -np.cross(y, side)]
    z = max(candidates, key=lambda c: float(c @ view))
    return np.stack([np.cross(y, z), y, z])


def side_position(c: np.ndarray, edge: float, band: float) -> float:
    """Where the object's side is, from the points' coordinates ``c`` along one axis and their quantile
    ``edge`` there: the densest place within ``band`` of it (a Gaussian kernel density's mode, the kernel a
    quarter of the band). A flat face's points pile up at the face and a curved side's at its extreme,
    while their noise spreads them both ways, so the quantile itself lies outside by about the noise."""
    near = c[np.abs(c - edge) < 2 * band]
    grid = np.linspace(edge - band, edge + band, 81)
    density = np.exp(-0.5 * ((grid[:, None] - near[None, :]) / (band / 4)) ** 2).sum(1)
    return float(grid[int(np.argmax(density))])


def round_footprint(uv: np.ndarray, tolerance: float) -> tuple[np.ndarray, float] | None:
    """The circle (centre, radius) the 2D points ``uv`` (N, 2) of an upright round side lie on, or None
    when they do not: 90% of them within ``tolerance`` of it, over at least half the turn. Any arc fixes a
    circle's centre, while the points' extremes miss a side where the print gives no points (measured: a
    can's box 3.3-3.7 mm off centre). A box's side points lie 0 to 41% of its half side off any circle."""
    from scipy.optimize import least_squares
    if len(uv) < 20:
        return None
    A = np.column_stack([2 * uv, np.ones(len(uv))])  # |p - c|^2 = r^2, linear in (c, r^2 - |c|^2) (Kasa)
    (cx, cy, k), *_ = np.linalg.lstsq(A, (uv ** 2).sum(1), rcond=None)
    start = np.array([cx, cy, np.sqrt(max(k + cx * cx + cy * cy, 1e-12))])
    fit = least_squares(lambda v: np.linalg.norm(uv - v[:2], axis=1) - v[2], start, loss="soft_l1",
                        f_scale=tolerance / 2)
    centre, radius = fit.x[:2], abs(fit.x[2])
    d = uv - centre
    turn = np.histogram(np.arctan2(d[:, 1], d[:, 0]), bins=12, range=(-np.pi, np.pi))[0] > 0
    if np.percentile(np.abs(np.linalg.norm(d, axis=1) - radius), 90) > tolerance or turn.sum() < 6:
        return None
    return centre, float(radius)


def side_band(c: np.ndarray, lo: np.ndarray, hi: np.ndarray, margin: float = 0.1) -> np.ndarray:
    """Which points (``c``: coordinates in the object axes, y down) lie on the object's sides: lower than
    its top ``lo[1]`` and higher than its bottom ``hi[1]`` by more than ``margin`` of its height."""
    h = hi[1] - lo[1]
    return (c[:, 1] > lo[1] + margin * h) & (c[:, 1] < hi[1] - margin * h)


def cylinder_axis(c: np.ndarray, circle: tuple[np.ndarray, float], tolerance: float) -> np.ndarray | None:
    """The axis (unit, in the object axes) of the cylinder the side points ``c`` lie on (least squares of
    their distance to it, from the upright ``circle`` (x, z centre, radius)), or None when they lie farther
    than ``tolerance / 2`` from it (rms)."""
    from scipy.optimize import least_squares
    mid = float(np.mean(c[:, 1]))

    def radial(v):
        q = (c - [v[2], mid, v[3]]) @ rvec_to_matrix(np.array([v[0], 0.0, v[1]]))
        return np.hypot(q[:, 0], q[:, 2]) - v[4]

    fit = least_squares(radial, [0.0, 0.0, *circle[0], circle[1]], loss="soft_l1", f_scale=tolerance / 2)
    if np.sqrt(np.mean(fit.fun ** 2)) > tolerance / 2:
        return None
    return rvec_to_matrix(np.array([fit.x[0], 0.0, fit.x[1]])) @ np.array([0.0, 1.0, 0.0])


def face_normals(c: np.ndarray, lo: np.ndarray, hi: np.ndarray, tolerance: float) -> np.ndarray | None:
    """The normals (rows, in the object axes) of the flat side faces at the box's sides x = lo, hi and
    z = lo, hi: a plane through the side points within ``2 tolerance`` of each and away from its edges,
    or None when any face with 30 such points is not flat (rms over ``tolerance / 2``) or no face along x
    or none along z has them."""
    side, normals, along = side_band(c, lo, hi), [], set()
    for k, other in ((0, 2), (2, 0)):
        span = hi[other] - lo[other]
        inner = side & (c[:, other] > lo[other] + 0.1 * span) & (c[:, other] < hi[other] - 0.1 * span)
        for edge in (lo[k], hi[k]):
            q = c[inner & (np.abs(c[:, k] - edge) < 2 * tolerance)]
            if len(q) < 30:
                continue
            w, v = np.linalg.eigh(np.cov(q.T))
            if np.sqrt(w[0]) > tolerance / 2:
                return None
            normals.append(v[:, 0])
            along.add(k)
    return np.array(normals) if along == {0, 2} else None


def upright_sides_down(xyz: np.ndarray, axes: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                       tolerance: float) -> tuple[np.ndarray, str] | None:
    """The down direction (unit, world) square to the object's own upright sides, and which sides gave it:
    a round object's cylinder axis (``cylinder_axis``), or the direction square to a box's side faces
    (``face_normals``); None when the sides are neither, or are more than 5 degrees (more than a hand's
    roll) off the current ``axes[1]``. A cylinder's axis or a face's plane is fitted to hundreds of
    points, while the photos' roll leaves their down up to 1.5 degrees off (measured on a plain floor)."""
    c = xyz @ axes.T
    side = side_band(c, lo, hi)
    circle = round_footprint(c[side][:, [0, 2]], tolerance)
    if circle is not None:
        axis, source = cylinder_axis(c[side], circle, tolerance), "the cylinder's axis"
    else:
        normals, source = face_normals(c, lo, hi, tolerance), "square to the side faces"
        axis = None if normals is None else np.linalg.eigh(normals.T @ normals)[1][:, 0]
    if axis is None or abs(axis[1]) < np.cos(np.radians(5.0)):
        return None
    return axes.T @ (axis * np.sign(axis[1])), source


def bounding_box(xyz: np.ndarray, axes: np.ndarray, plane, quantile: float,
                 band: float) -> tuple[np.ndarray, np.ndarray]:
    """The points' bounding box in the object axes (min, max corners): its sides along x and z where the
    points pile up near their ``quantile`` and ``1 - quantile`` points (``side_position``), or around the
    circle the side's points lie on when it is round (``round_footprint`` of the ``side_band``); the top
    at the ``quantile`` point, the bottom on the plane when there is one."""
    c = xyz @ axes.T
    lo, hi = np.quantile(c, [quantile, 1 - quantile], axis=0)
    for k in (0, 2):
        lo[k], hi[k] = side_position(c[:, k], lo[k], band), side_position(c[:, k], hi[k], band)
    circle = round_footprint(c[side_band(c, lo, hi)][:, [0, 2]], band / 2)
    if circle is not None:
        (lo[0], lo[2]), (hi[0], hi[2]) = circle[0] - circle[1], circle[0] + circle[1]
    if plane is not None:  # the plane's height along y, at the points' centre
        centre = xyz.mean(0)
        hi[1] = centre @ axes[1] - (centre @ plane[0] + plane[1]) / (axes[1] @ plane[0])
    return lo, hi


def footprint_outline(xyz: np.ndarray, axes: np.ndarray, count: int = 160) -> np.ndarray:
    """``count`` points evenly spaced along the convex hull of the points' footprint, as (x, z) in the object
    axes: the outline of the object's top face if it is a prism standing on the floor."""
    uv = (xyz @ axes[[0, 2]].T).astype(np.float32)
    hull = cv2.convexHull(uv).reshape(-1, 2).astype(np.float64)
    edges = np.roll(hull, -1, axis=0) - hull
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(edges, axis=1))]
    s = np.linspace(0.0, arc[-1], count, endpoint=False)
    k = np.searchsorted(arc, s, side="right") - 1
    return hull[k] + edges[k] * ((s - arc[k]) / np.maximum(arc[k + 1] - arc[k], 1e-12))[:, None]


def image_gradient(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The x and y gradient (Sobel) of the image smoothed by a 1 px Gaussian."""
    blurred = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    return cv2.Sobel(blurred, cv2.CV_32F, 1, 0), cv2.Sobel(blurred, cv2.CV_32F, 0, 1)


def outline_edge_profile(gradient: tuple[np.ndarray, np.ndarray], project: Callable[[np.ndarray], np.ndarray],
                         outline: np.ndarray, axes: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """For each height (along the object's y axis, in the world's units), the mean image gradient across
    the outline lifted to that height and projected into the photo (``project``: world points (N, 3) to
    pixels (N, 2), NaN where not in front of the camera); NaN where the outline leaves the photo."""
    gx, gy = gradient
    n, m = len(heights), len(outline)
    local = np.zeros((n, m, 3))
    local[..., 0], local[..., 1], local[..., 2] = outline[None, :, 0], heights[:, None], outline[None, :, 1]
    uv = project(local.reshape(-1, 3) @ axes).reshape(n, m, 2)
    tangent = np.roll(uv, -1, axis=1) - np.roll(uv, 1, axis=1)
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], -1)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
    h, w = gx.shape
    inside = np.all(np.isfinite(uv), -1) & (uv[..., 0] >= 1) & (uv[..., 0] < w - 2) & (uv[..., 1] >= 1) & (uv[..., 1] < h - 2)
    maps = np.where(inside[..., None], uv, -10.0).astype(np.float32)
    sx = cv2.remap(gx, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)
    sy = cv2.remap(gy, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)
    across = np.abs(sx * normal[..., 0] + sy * normal[..., 1])
    profile = np.where(inside, across, 0.0).sum(1) / np.maximum(inside.sum(1), 1)
    return np.where(inside.all(1), profile, np.nan)


def offset_outline(outline: np.ndarray, distance: float) -> np.ndarray:
    """A closed convex outline (N, 2), counter- or clockwise, moved ``distance`` outward along its normals."""
    tangent = np.roll(outline, -1, axis=0) - np.roll(outline, 1, axis=0)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], 1) / np.maximum(np.linalg.norm(tangent, axis=1), 1e-12)[:, None]
    normal *= np.sign(((outline - outline.mean(0)) * normal).sum(1))[:, None]
    return outline + distance * normal


def outline_height(views: list[tuple[tuple, Callable]], xyz: np.ndarray, axes: np.ndarray,
                   heights: np.ndarray, offsets: np.ndarray = np.zeros(1)) -> tuple[float, int]:
    """Of candidate ``heights`` (along the object's y axis), the one where the object's top or bottom face
    is, from its outline in the photos: texture rarely reaches an object's rims, and a plain top has no
    features at all, so the points stop short of them. In each photo the footprint's outline, lifted to the
    right height, lies on an edge (the face against the sides, the background or the floor); each photo's
    profile, divided by its median, is summed and the best candidate wins. The points' outline lies outside
    the object's by about their noise; a top rim, seen all round, still matches at its height, but a bottom
    rim, seen only at its front, then matches too high. So the outline is tried moved outward by each of
    ``offsets`` (world units, negative inward; ``offset_outline``) and the best pair of offset and height
    wins. Returns the height and how many photos voted (none: the first candidate)."""
    base = footprint_outline(xyz, axes)
    best, height, used = -np.inf, float(heights[0]), 0
    for offset in offsets:
        outline = offset_outline(base, float(offset))
        total, voted = np.zeros(len(heights)), 0
        for gradient, project in views:
            profile = outline_edge_profile(gradient, project, outline, axes, heights)
            if not np.all(np.isfinite(profile)) or np.median(profile) <= 0:
                continue
            total += profile / np.median(profile)
            voted += 1
        k = int(np.argmax(total))
        if voted and total[k] / voted > best:
            best, height, used = total[k] / voted, float(heights[k]), voted
    return height, used


def photo_projections(rec) -> list[tuple[str, Callable[[np.ndarray], np.ndarray]]]:
    """Each reconstructed photo's name and its projection of world points (N, 3) to OpenCV pixels (N, 2;
    NaN behind the camera)."""
    out = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        m, camera = image.cam_from_world().matrix(), rec.cameras[image.camera_id]

        def project(points, m=m, camera=camera):
            cam = points @ m[:, :3].T + m[:, 3]
            uv = np.asarray(camera.img_from_cam(np.where(cam[:, 2:] > 1e-9, cam, [0.0, 0.0, 1.0])), np.float64) - 0.5
            uv[cam[:, 2] <= 1e-9] = np.nan
            return uv
        out.append((image.name, project))
    return out


def photo_views(rec, photo_dir: Path) -> list[tuple[tuple, Callable]]:
    """Each reconstructed photo's ``image_gradient`` and its projection of world points to OpenCV pixels."""
    return [(image_gradient(to_gray(read_image(str(photo_dir / name)))), project)
            for name, project in photo_projections(rec)]


def silhouette(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The object's pixels in ``image`` (a crop around it), from its points' pixels ``uv`` (N, 2) there:
    GrabCut (C. Rother, V. Kolmogorov, A. Blake, "GrabCut", SIGGRAPH 2004) started from the points' convex
    hull as probably the object, that hull shrunk by 4 px as surely the object, the crop's border as surely
    not. On a featureless floor and wall the object's outline is a clear colour edge."""
    mask = np.full(image.shape[:2], cv2.GC_PR_BGD, np.uint8)
    hull = cv2.convexHull(uv.astype(np.float32)).astype(np.int32)
    cv2.fillConvexPoly(mask, hull, cv2.GC_PR_FGD)
    sure = np.zeros_like(mask)
    cv2.fillConvexPoly(sure, hull, 1)
    mask[cv2.erode(sure, np.ones((9, 9), np.uint8)) > 0] = cv2.GC_FGD
    mask[:2], mask[-2:], mask[:, :2], mask[:, -2:] = cv2.GC_BGD, cv2.GC_BGD, cv2.GC_BGD, cv2.GC_BGD
    colour = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    cv2.setRNGSeed(0)  # GrabCut's colour models start from k-means on OpenCV's global RNG: the same each time
    cv2.grabCut(colour, mask, None, np.zeros((1, 65)), np.zeros((1, 65)), 4, cv2.GC_INIT_WITH_MASK)
    return (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)


def visual_hull(projections: list, photo_dir: Path, xyz: np.ndarray, axes: np.ndarray, lo: np.ndarray,
                hi: np.ndarray, cells: int = 100) -> tuple[np.ndarray, float]:
    """The visual hull of the object (A. Laurentini, "The visual hull concept for silhouette-based image
    understanding", PAMI 1994): centres (M, 3, world) of the cells of a grid, ``cells`` across the largest
    side of the points' box ``lo``-``hi`` (object ``axes``), that lie inside the object's ``silhouette`` in
    every photo that sees them. The grid reaches half that side beyond the box each way: a lump's widest
    parts and its bottom, hidden from photos taken from above, lie outside its points' box, and the
    silhouettes still bound them. Carved coarse (4 times the cell) first, then fine around what is left.
    Returns the cells' centres and the cell's side (world units)."""
    size = float(np.max(hi - lo))
    outer_lo, outer_hi = lo - size / 2, hi + size / 2
    corners = box_corners(np.stack([outer_lo, outer_hi])) @ axes
    masks = []
    for name, project in projections:
        uv = project(corners)
        if not np.all(np.isfinite(uv)):
            continue
        image = read_image(str(photo_dir / name))
        x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 1, [image.shape[1], image.shape[0]])
        points = project(xyz) - [x0, y0]
        points = points[np.all((points >= 0) & (points < [x1 - x0, y1 - y0]), axis=1)]
        if len(points) >= 3:
            masks.append((project, (x0, y0), silhouette(image[y0:y1, x0:x1], points)))

    def carve(box_lo: np.ndarray, box_hi: np.ndarray, step: float) -> np.ndarray:
        ticks = [np.arange(a, b + step / 2, step) for a, b in zip(box_lo, box_hi)]
        at = np.stack(np.meshgrid(*ticks, indexing="ij"), -1).reshape(-1, 3) @ axes
        for project, origin, mask in masks:
            px = np.rint(project(at) - origin)
            seen = np.all(np.isfinite(px) & (px >= 0) & (px < mask.shape[::-1]), axis=1)
            keep = ~seen  # beyond the photo: no evidence either way
            keep[seen] = mask[px[seen, 1].astype(int), px[seen, 0].astype(int)]
            at = at[keep]
        return at

    step = size / cells
    coarse = carve(outer_lo, outer_hi, 4 * step) @ axes.T
    if len(coarse) == 0:
        return coarse, step
    return carve(coarse.min(0) - 4 * step, coarse.max(0) + 4 * step, step), step


def parse_marker_spec(spec: str) -> tuple[int, float]:
    """``"DICT_4X4_50:0.04"`` (an OpenCV ArUco dictionary and the markers' black side in metres)."""
    name, sep, side = spec.partition(":")
    dictionary = getattr(cv2.aruco, name.strip(), None)
    try:
        length = float(side)
    except ValueError:
        length = 0.0
    if not sep or not isinstance(dictionary, int) or length <= 0:
        raise SfmError(f"--marker '{spec}': expected DICTIONARY:SIDE, e.g. DICT_4X4_50:0.04 (side in metres)")
    return dictionary, length


def marker_side_length(rec, photo_dir: Path, dictionary: int) -> float:
    """The median side of the ArUco markers seen in the photos, triangulated in reconstruction units."""
    import pycolmap
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize, params.relativeCornerRefinmentWinSize = 8, 0.6  # measured: least biased
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dictionary), params)
    seen: dict[int, list] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        corners, ids, _ = detector.detectMarkers(to_gray(read_image(str(photo_dir / image.name))))
        for c, marker_id in zip(corners, [] if ids is None else ids.ravel()):
            rays = rec.cameras[image.camera_id].cam_ray_from_img(c.reshape(4, 2).astype(np.float64) + 0.5)
            seen.setdefault(int(marker_id), []).append((image.cam_from_world().matrix(), rays))
    sides = []
    for views in seen.values():
        if len(views) < 2:
            continue
        corners = [pycolmap.triangulate_multi_view_point([m for m, _ in views], np.array([r[k] for _, r in views]))
                   for k in range(4)]
        if any(c is None for c in corners):
            continue
        corners = np.array(corners).reshape(4, 3)
        sides += list(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1))
    if not sides:
        raise SfmError("no ArUco marker of that dictionary is seen in two reconstructed photos")
    return float(np.median(sides))


SCALE_POINTS_FORM = ("PHOTO:X1,Y1:X2,Y2:METRES, e.g. photo_03.jpg:412,230:705,241:0.15 (two pixels in that photo, "
                     "as an image viewer gives them, and their true distance in metres)")


@dataclass(frozen=True)
class ScalePoints:
    """Two pixels (OpenCV's convention: x right, y down, pixel centres at whole numbers) picked on the object
    in one photo, and their true distance in metres (``--scale-points``)."""
    photo: str
    a: tuple[float, float]
    b: tuple[float, float]
    metres: float

    def describe(self) -> str:
        """How the scale was given, for the model's ``source``."""
        metres = f"{self.metres:.3f}" if float(f"{self.metres:.3f}") == self.metres else f"{self.metres:g}"
        a, b = (",".join(f"{v:g}" for v in uv) for uv in (self.a, self.b))
        return f"--scale-points {self.photo}: {metres} m between ({a}) and ({b})"


def parse_scale_points_spec(spec: str) -> ScalePoints:
    """``"photo_03.jpg:412,230:705,241:0.15"``: a photo's name, two of its pixels and their true distance
    in metres (the photo's name may itself hold colons: the last three fields are the numbers)."""
    fields = spec.rsplit(":", 3)
    try:
        if len(fields) != 4 or not fields[0].strip():
            raise ValueError
        photo = fields[0].strip()
        a, b = (tuple(float(v) for v in f.split(",")) for f in fields[1:3])
        metres = float(fields[3])
        if len(a) != 2 or len(b) != 2 or not np.all(np.isfinite(a + b)) or not np.isfinite(metres):
            raise ValueError
    except ValueError:
        raise SfmError(f"--scale-points '{spec}': expected {SCALE_POINTS_FORM}") from None
    if metres <= 0:
        raise SfmError(f"--scale-points '{spec}': the distance must be positive metres, got {fields[3].strip()}")
    if a == b:
        raise SfmError(f"--scale-points '{spec}': the two pixels are the same; pick two pixels apart on the object")
    return ScalePoints(photo, a, b, metres)


def check_scale_points(points: ScalePoints, photo_dir: Path, names: list[str]) -> None:
    """Before reconstructing: the photo is in the folder and both pixels lie inside it (one-line SfmError)."""
    if points.photo not in names:
        raise SfmError(f"--scale-points: {points.photo} is not among the {len(names)} photos in {photo_dir} "
                       f"({', '.join(names[:3])}{', ...' if len(names) > 3 else ''})")
    h, w = to_gray(read_image(str(photo_dir / points.photo))).shape
    for uv in (points.a, points.b):
        if not (-0.5 <= uv[0] < w - 0.5 and -0.5 <= uv[1] < h - 0.5):
            raise SfmError(f"--scale-points: pixel ({uv[0]:g},{uv[1]:g}) is outside {points.photo} "
                           f"({w} x {h} pixels: x 0-{w - 1}, y 0-{h - 1})")


def patch_offsets(radius: int, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """A square patch's pixel offsets (P, 2) and their Gaussian weights (P,), summing to 1."""
    ys, xs = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    weights = np.exp(-(xs ** 2 + ys ** 2) / (2.0 * sigma ** 2)).ravel()
    return np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64), weights / weights.sum()


def weighted_zncc(ref: np.ndarray, patches: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted zero-mean normalised cross-correlation of a patch (P,) with each of ``patches`` (..., P):
    1 alike, 0 unrelated (and 0 where either is plain); NaN pixels (outside a photo) make it NaN."""
    def normalised(x):
        d = x - (x * weights).sum(-1, keepdims=True)
        norm = np.sqrt((d * d * weights).sum(-1, keepdims=True))
        return np.where(norm > 1.0, d / np.maximum(norm, 1.0), 0.0)  # grey levels: under 1 is plain
    score = (normalised(patches) * normalised(ref) * weights).sum(-1)
    return np.where(np.isfinite(patches).all(-1), score, np.nan)


def ray_span(origin: np.ndarray, direction: np.ndarray, box: tuple) -> tuple[float, float] | None:
    """Where ``origin + s * direction`` lies inside the object's box (``axes``, ``lo``, ``hi``: the
    reconstruction's points ``x`` have box coordinates ``axes @ x``), grown by 2% of its longest side."""
    axes, lo, hi = box
    grow = 0.02 * float(np.max(np.asarray(hi) - lo))
    o, d = axes @ origin, axes @ direction
    with np.errstate(divide="ignore", invalid="ignore"):
        s1, s2 = (lo - grow - o) / d, (hi + grow - o) / d
    inside = (o >= lo - grow) & (o <= hi + grow)  # along an axis the ray runs parallel to
    s1, s2 = np.where(d == 0, np.where(inside, -np.inf, np.inf), s1), np.where(d == 0, np.inf, s2)
    near, far = float(np.max(np.minimum(s1, s2))), float(np.min(np.maximum(s1, s2)))
    return (max(near, 1e-9), far) if near < far and far > 0 else None


PICK_VIEWS, PICK_BEST, PICK_MIN_MATCH, PICK_MAX_ANGLE = 6, 4, 0.3, 40.0


def picked_point(rec, gray: Callable[[str], np.ndarray], image, uv: tuple[float, float], box: tuple,
                 radius: int = 7, sigma: float = 3.0, step: float = 0.5) -> np.ndarray:
    """The point (reconstruction coordinates) of the object under pixel ``uv`` (OpenCV's convention) of a
    registered photo: on that pixel's ray, at the depth inside the object's box (``ray_span``) where the
    pixel's surroundings look most alike in the nearest other photos. A plane sweep: a Gaussian-weighted
    15 x 15 patch, warped through planes facing the camera and tilted 40 degrees eight ways, scored by
    ``weighted_zncc`` in the ``PICK_VIEWS`` photos taken 5-40 degrees away, at each depth the mean of the
    ``PICK_BEST`` best (a photo where the point is hidden does not count); under ``PICK_MIN_MATCH`` it is
    refused. Measured on the box test's reconstruction, the 262 pairs of box corners joined by an edge in
    every photo that sees both: the median depth of the reconstructed points seen around each pixel (tried
    first) answered 30 pairs (at a corner there are seldom 3 points within 40 px), 12% off at the median;
    this sweep answers 220, 0.5% off at the median, and on the 103 edges seen square-on 0.3% (97% within 2%)."""
    m = image.cam_from_world().matrix()
    R, t, camera = m[:, :3], m[:, 3], rec.cameras[image.camera_id]
    w, h = camera.width, camera.height
    where = f"pixel ({uv[0]:g},{uv[1]:g}) in {image.name}"
    if not (-0.5 <= uv[0] < w - 0.5 and -0.5 <= uv[1] < h - 0.5):
        raise SfmError(f"--scale-points: {where} is outside the photo ({w} x {h} pixels)")
    offsets, weights = patch_offsets(radius, sigma)
    pixels = np.asarray(uv, np.float64) + np.vstack([[0.0, 0.0], offsets])
    rays = np.asarray(camera.cam_ray_from_img(pixels + 0.5), np.float64)  # COLMAP: pixel centres at +0.5
    rays = rays / rays[:, 2:]  # depth 1 along each
    ray, rays = rays[0], rays[1:]
    centre = -R.T @ t
    span = ray_span(centre, R.T @ ray, box)
    if span is None:
        raise SfmError(f"--scale-points: {where} is not on the object: its ray misses the object's box")
    axes, lo, hi = box
    middle = axes.T @ ((np.asarray(lo) + hi) / 2)
    others = []
    for other in rec.images.values():
        if other.has_pose and other.image_id != image.image_id:
            o = other.cam_from_world().matrix()
            u, v = centre - middle, -o[:, :3].T @ o[:, 3] - middle
            angle = float(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))
            if 5.0 < angle < PICK_MAX_ANGLE:
                others.append((angle, other.name, o[:, :3] @ R.T, o[:, 3] - o[:, :3] @ R.T @ t,
                               rec.cameras[other.camera_id]))
    others = sorted(others, key=lambda x: x[0])[:PICK_VIEWS]
    if len(others) < 2:
        raise SfmError(f"--scale-points: fewer than 2 other photos see the object from within "
                       f"{PICK_MAX_ANGLE:g} degrees of {image.name}: pick the pixels in another photo")
    ref = cv2.getRectSubPix(gray(image.name), (2 * radius + 1, 2 * radius + 1),
                            (float(uv[0]), float(uv[1]))).astype(np.float64).ravel()
    ends = [np.asarray(cam.img_from_cam(np.array([Rr @ (ray * s) + tr for s in span])), np.float64)
            for _, _, Rr, tr, cam in others]
    count = int(np.clip(np.ceil(max(np.linalg.norm(e[0] - e[1]) for e in ends) / step), 8, 2000))
    depths = 1.0 / np.linspace(1.0 / span[0], 1.0 / span[1], count)  # even steps along the other photos' lines
    tilt = np.radians(40.0)
    normals = [np.array([0.0, 0.0, -1.0])] + [np.array([np.sin(tilt) * np.cos(a), np.sin(tilt) * np.sin(a),
                                                         -np.cos(tilt)]) for a in np.radians(np.arange(0, 360, 45))]
    best = np.full(count, -np.inf)
    for normal in normals:
        along = (normal @ ray) / (rays @ normal)  # each patch pixel's depth on the plane, per unit depth
        if np.any(along <= 0):
            continue
        scores = []
        for _, name, Rr, tr, cam in others:
            points = (depths[:, None, None] * (along[:, None] * rays)[None]) @ Rr.T + tr  # (D, P, 3)
            front = points[..., 2] > 1e-9
            uvs = np.asarray(cam.img_from_cam(np.where(front[..., None], points, [0.0, 0.0, 1.0]).reshape(-1, 3)),
                             np.float64).reshape(count, -1, 2) - 0.5
            uvs[~front] = -1e6
            patches = cv2.remap(gray(name), uvs[..., 0].astype(np.float32), uvs[..., 1].astype(np.float32),
                                cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
            scores.append(np.nan_to_num(weighted_zncc(ref, patches.astype(np.float64), weights), nan=-1.0))
        scores = np.sort(np.array(scores), axis=0)[::-1][:PICK_BEST].mean(0)
        best = np.maximum(best, scores)
    k = int(np.argmax(best))
    if best[k] < PICK_MIN_MATCH:
        raise SfmError(f"--scale-points: {where} is not found on the object in the other photos (best match "
                       f"{best[k]:.2f}, need {PICK_MIN_MATCH:g}): pick a sharp corner or a textured spot, "
                       "not a plain area")
    inverse = 1.0 / depths
    if 0 < k < count - 1:  # a parabola through the best depth and its neighbours
        a, b, c = best[k - 1:k + 2]
        if a - 2 * b + c < 0:
            inverse = inverse.copy()
            inverse[k] += 0.5 * (a - c) / (a - 2 * b + c) * (inverse[k + 1] - inverse[k])
    return R.T @ (ray / inverse[k] - t)


def picked_distance(rec, photo_dir: str | Path, photo: str, uv_a: tuple[float, float], uv_b: tuple[float, float],
                    box: tuple) -> float:
    """The distance, in reconstruction units, between the object's points under two pixels of one
    reconstructed photo (``picked_point``; ``box``: the object's box as ``ray_span`` takes it), or
    SfmError naming the photo or the pixel that gives none."""
    image = next((im for im in rec.images.values() if im.name == photo), None)
    if image is None or not image.has_pose:
        raise SfmError(f"--scale-points: {photo} is not among the reconstructed photos: pick the pixels in "
                       "another photo")
    grays: dict[str, np.ndarray] = {}

    def gray(name: str) -> np.ndarray:
        if name not in grays:
            grays[name] = to_gray(read_image(str(Path(photo_dir) / name))).astype(np.float32)
        return grays[name]
    a, b = (picked_point(rec, gray, image, uv, box) for uv in (uv_a, uv_b))
    return float(np.linalg.norm(a - b))


def to_model_frame(poses: dict, xyz: np.ndarray, axes: np.ndarray, origin: np.ndarray, scale: float):
    """Points and camera poses moved from the reconstruction's world into the scaled object frame."""
    points = scale * (xyz - origin) @ axes.T
    moved = {name: (R @ axes.T, scale * (R @ origin + t)) for name, (R, t) in poses.items()}
    return points, moved


def reconstruction_camera(rec, given: Camera | None) -> Camera:
    """The camera the photos were reconstructed with: the calibrated one as given, else COLMAP's pinhole
    (its pixel centres at +0.5) in OpenCV's convention."""
    if given is not None:
        return given
    c = next(iter(rec.cameras.values()))
    return Camera(c.focal_length_x, c.focal_length_y, c.principal_point_x - 0.5, c.principal_point_y - 0.5,
                  width=c.width, height=c.height)


def build_sfm_model(photo_dir: str | Path, name: str, scale_length: float | None = None, marker: str | None = None,
                    camera: Camera | None = None, masks: str | Path | None = None,
                    options: SfmOptions = SfmOptions(),
                    progress: Callable[[str], None] = stderr_progress,
                    scale_points: str | None = None) -> SfmResult:
    """A model of the object in a folder of 20-60 photographs taken around it (see the module's notes);
    ``camera``: the calibrated camera that took them all (else EXIF or self-calibration). The scale: one
    of ``scale_length`` (metres), ``marker`` (``parse_marker_spec``) and ``scale_points``
    (``parse_scale_points_spec``)."""
    import pycolmap
    if sum(v is not None for v in (scale_length, marker, scale_points)) != 1:
        raise SfmError("give the scale: either the longest bounding-box edge's length, an ArUco marker spec "
                       "or two pixels picked on the object and their distance")
    if scale_length is not None and scale_length <= 0:
        raise SfmError(f"scale length must be positive, got {scale_length}")
    dictionary, marker_side = parse_marker_spec(marker) if marker else (None, None)
    picked = parse_scale_points_spec(scale_points) if scale_points is not None else None
    photo_dir = Path(photo_dir)
    masks = None if masks is None else Path(masks)
    if masks is not None and not masks.is_dir():
        raise SfmError(f"{masks}: not a folder of masks")
    names = list_photos(photo_dir)
    if len(names) < 3:
        raise SfmError(f"{photo_dir}: {len(names)} photos, need at least 3 (20-60 around the object are best)")
    if picked is not None:
        check_scale_points(picked, photo_dir, names)
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3  # COLMAP says nothing (but fatal errors): progress and errors come from here
    try:
        with tempfile.TemporaryDirectory(prefix="moped-sfm-") as work:
            db_path = Path(work) / "database.db"
            model, params, refine_focal = photo_camera(photo_dir, names, camera, progress)
            features = write_database(db_path, photo_dir, names, model, params, options.extraction, masks, progress)
            match_photos(db_path, options, progress)
            rec = reconstruct(db_path, photo_dir, Path(work), refine_focal, options, progress)
    finally:
        pycolmap.logging.minloglevel = level
    poses = camera_poses(rec)
    missing = sorted(set(names) - set(poses))
    if missing:
        progress(f"{len(missing)} photos not reconstructed: {', '.join(missing)}")
    xyz, desc = track_points(rec, features, options.min_views, options.max_error, options.descriptors_per_point)
    centres = np.array([-R.T @ t for R, t in poses.values()])
    looked_at = viewed_centre(poses)
    distance = float(np.median(np.linalg.norm(centres - looked_at, axis=1)))
    tolerance = options.plane_tolerance * distance
    planes = background_planes(xyz, centres, tolerance, options.seed)
    keep = object_mask(xyz, planes, looked_at, tolerance, options.object_gap * distance)
    photo_down = photos_down(poses)
    plane = max(planes, key=lambda p: float(p[0] @ photo_down), default=None)  # the floor, not a wall
    if plane is not None and plane[0] @ photo_down < 0.5 * np.linalg.norm(photo_down):
        plane = None
    if keep.sum() < 10:
        raise SfmError(f"only {int(keep.sum())} object points reconstruct (need 10): photograph a textured object")
    if plane is not None:
        plane = floor_plane(xyz, plane, keep, tolerance)
    xyz, desc = xyz[keep], [d for d, k in zip(desc, keep) if k]
    first = poses[min(poses)]
    down = plane[0] if plane is not None else photo_down
    axes = object_axes(xyz, down, first[0][2], options.quantile)
    lo, hi = bounding_box(xyz, axes, plane, options.quantile, 2 * tolerance)
    upright = None
    for _ in range(0 if plane is not None else 2):  # no floor: the object's upright sides, where it has them
        sides = upright_sides_down(xyz, axes, lo, hi, tolerance)
        if sides is None:
            break
        down, upright = sides
        axes = object_axes(xyz, down, first[0][2], options.quantile)
        lo, hi = bounding_box(xyz, axes, plane, options.quantile, 2 * tolerance)
    if upright is not None:
        progress(f"up: {upright}, {np.degrees(np.arccos(min(1.0, float(down @ photo_down)))):.2f} deg from "
                 "the photos' upright")
    hull = None
    if plane is None and upright is None and options.visual_hull:
        hull, step = visual_hull(photo_projections(rec), photo_dir, xyz, axes, lo, hi)
        c, ch = xyz @ axes.T, hull @ axes.T
        held = float(np.mean(np.all((c > ch.min(0) - step - tolerance) & (c < ch.max(0) + step + tolerance), axis=1))) \
            if len(hull) else 0.0
        if held < 0.98:
            progress(f"silhouettes: the visual hull leaves out {1 - held:.0%} of the points; their box is kept")
            hull = None
        else:
            axes = object_axes(hull, down, first[0][2], options.quantile)
            ch = hull @ axes.T
            lo, hi = ch.min(0) - step / 2, ch.max(0) + step / 2
            progress(f"silhouettes: no floor and no upright sides, the box is the visual hull's "
                     f"({len(hull)} cells)")
    inside = np.all((xyz @ axes.T > lo - tolerance) & (xyz @ axes.T < hi + tolerance), axis=1)
    xyz, desc = xyz[inside], [d for d, k in zip(desc, inside) if k]
    if options.silhouette_reach > 0 and hull is None:
        views, reach = photo_views(rec, photo_dir), options.silhouette_reach * (hi[1] - lo[1])
        top, voted = outline_height(views, xyz, axes, np.linspace(lo[1], lo[1] - reach, 121))
        bottom = hi[1] if plane is not None else outline_height(  # offsets: the points' noise is within the tolerance
            views, xyz, axes, np.linspace(hi[1], hi[1] + reach, 121), tolerance * np.linspace(-1.0, 0.5, 7))[0]
        progress(f"silhouette: top {(lo[1] - top) / (hi[1] - lo[1]):.1%} of the points' height above their highest"
                 + ("" if plane is not None else f", bottom {(bottom - hi[1]) / (hi[1] - lo[1]):.1%} below their lowest")
                 + f", from the outline in {voted} photos")
        lo, hi = np.r_[lo[0], top, lo[2]], np.r_[hi[0], bottom, hi[2]]
    origin = axes.T @ ((lo + hi) / 2)
    if scale_length is not None:
        scale = scale_length / float(np.max(hi - lo))
    elif picked is not None:
        units = picked_distance(rec, photo_dir, picked.photo, picked.a, picked.b, (axes, lo, hi))
        scale = picked.metres / units
        progress(f"scale: the picked pixels' points are {units:.4g} reconstruction units apart, "
                 f"{picked.metres:g} m")
    else:
        scale = marker_side / marker_side_length(rec, photo_dir, dictionary)
    points, moved = to_model_frame(poses, xyz, axes, origin, scale)
    points, desc = np.repeat(points, [len(d) for d in desc], axis=0), np.concatenate(desc)
    half = scale * (hi - lo) / 2
    focal = float(np.mean([c.mean_focal_length() for c in rec.cameras.values()]))
    box = " x ".join(f"{2 * v:.3f}" for v in half)
    progress(f"cleaning: {len(xyz)} object points ({len(points)} descriptors) from {len(poses)} photos "
             f"({'floor removed' if plane else 'no floor found'}, {len(planes)} background planes), box {box} m")
    given = (f"--scale-length {scale_length:g} m, the box's longest edge" if scale_length is not None
             else picked.describe() if picked is not None else f"--marker {marker}")
    source = (f"sfm: {len(poses)} of {len(names)} photos, focal {focal:.1f} px; scale {scale:.6g} m per "
              f"reconstruction unit from {given}; box {box} m")
    return SfmResult(Model(name, points, desc, np.stack([-half, half]), source), moved, focal, scale,
                     reconstruction_camera(rec, camera))
