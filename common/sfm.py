"""Object models from photographs: multi-view structure from motion with COLMAP (pycolmap).

OpenCV SIFT (the detector's own features) goes into a COLMAP database; COLMAP matches every pair of
photos, verifies them geometrically and reconstructs incrementally with bundle adjustment. The focal
length comes from the photos' EXIF data when they have it, otherwise from COLMAP's self-calibration
(bundle adjustment refines it, starting at 1.2 x the larger image side); a calibrated camera (the
detector's own camera_info) is used as it is, and is the most accurate.

From the reconstruction, ``build_sfm_model`` keeps the points seen in at least ``min_views`` photos,
each with its track's medoid descriptor, drops the background (the dominant plane the object stands
on, when every camera is on one side of it, and anything below or far from the rest), puts the points
in the object's frame and makes them metric:

- y points down: along the table plane's normal, away from the cameras (without a plane: the photos'
  mean image-down direction); z and x lie along the sides of the smallest rectangle around the points'
  footprint, z the side pointing most nearly away from the first photo's camera, x = y cross z. So the
  identity rotation shows the object about as the first photo does, upright.
- origin at the centre of the points' bounding box in those axes, the box reaching down to the plane.
- scale: ``scale_length`` is the true length of the longest bounding-box edge, or ArUco markers of known
  side printed beside the object (triangulated from every photo that sees them).
"""
from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from .camera import Camera
from .config import ExtractionConfig
from .features import Features, extract_features, read_image, to_gray
from .models import Model

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")


class SfmError(ValueError):
    """Photographs that do not give a model; the message says why in one line."""


@dataclass(frozen=True)
class SfmOptions:
    """Model building parameters: track length and reprojection error kept, matching and plane fitting.

    ``plane_tolerance`` is relative to the median camera-to-object distance (0.004 at 0.5 m: 2 mm);
    points within 3 tolerances of the plane are background. The bounding box spans each axis from its
    ``quantile`` to its ``1 - quantile`` point (stray points beyond it, e.g. at the silhouette, are dropped).
    """
    min_views: int = 3
    max_error: float = 1.0
    verification_trials: int = 500
    plane_tolerance: float = 0.004
    quantile: float = 0.01
    seed: int = 0
    extraction: ExtractionConfig = field(default_factory=ExtractionConfig)


@dataclass
class SfmResult:
    """A built model and the poses (R, t: model frame to camera frame, metres) of the photos it came from."""
    model: Model
    poses: dict[str, tuple[np.ndarray, np.ndarray]]
    focal: float
    scale: float


def stderr_progress(message: str) -> None:
    print(f"moped: sfm: {message}", file=sys.stderr, flush=True)


def list_photos(directory: str | Path) -> list[str]:
    """Names of the photos in a folder, sorted."""
    directory = Path(directory)
    if not directory.is_dir():
        raise SfmError(f"{directory}: not a folder of photos")
    return sorted(p.name for p in directory.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)


def colmap_camera(camera: Camera) -> tuple[str, str]:
    """A calibrated camera as COLMAP's model name and parameters (its pixel centres are at +0.5)."""
    params = [camera.fx, camera.fy, camera.cx + 0.5, camera.cy + 0.5]
    if not camera.is_distorted:
        return "PINHOLE", ",".join(map(repr, params))
    dist = list(camera.dist) + [0.0] * (8 - len(camera.dist))
    if len(camera.dist) <= 4:
        return "OPENCV", ",".join(map(repr, params + dist[:4]))
    return "FULL_OPENCV", ",".join(map(repr, params + dist[:8]))


def write_database(db_path: Path, photo_dir: Path, names: list[str], camera: Camera | None,
                   config: ExtractionConfig, progress: Callable[[str], None]) -> dict[int, Features]:
    """A COLMAP database of the photos with OpenCV SIFT; features by image id. The cameras are
    ``camera`` (one for all photos) or else from EXIF, or guessed, one per image size and EXIF focal."""
    import pycolmap
    pycolmap.Database.open(db_path).close()
    reader = pycolmap.ImageReaderOptions()
    if camera is not None:
        reader.camera_model, reader.camera_params = colmap_camera(camera)
    mode = pycolmap.CameraMode.AUTO if camera is None else pycolmap.CameraMode.SINGLE
    pycolmap.import_images(db_path, photo_dir, mode, image_names=names, options=reader)
    features = {}
    with pycolmap.Database.open(db_path) as db:
        images = db.read_all_images()
        for i, image in enumerate(images):
            f = extract_features(to_gray(read_image(str(photo_dir / image.name))), config)
            db.write_keypoints(image.image_id, (f.xy + 0.5).astype(np.float32))  # COLMAP: pixel centres at +0.5
            db.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT,
                                                                             f.descriptors))
            features[image.image_id] = f
            progress(f"features {i + 1}/{len(images)}: {image.name}, {len(f)} keypoints")
    return features


def match_photos(db_path: Path, options: SfmOptions, progress: Callable[[str], None]) -> int:
    """Match every pair of photos and verify the matches geometrically; returns the verified pairs."""
    import pycolmap
    with pycolmap.Database.open(db_path) as db:
        n = db.num_images()
    progress(f"matching {n * (n - 1) // 2} photo pairs")
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.max_num_trials = options.verification_trials
    verification.ransac.random_seed = options.seed
    pycolmap.match_exhaustive(db_path, verification_options=verification)
    with pycolmap.Database.open(db_path) as db:
        pairs = db.num_verified_image_pairs()
    progress(f"{pairs} pairs matched")
    return pairs


def reconstruct(db_path: Path, photo_dir: Path, out_dir: Path, calibrated: bool, options: SfmOptions,
                progress: Callable[[str], None]):
    """COLMAP's incremental reconstruction (intrinsics held fixed when ``calibrated``); the one model,
    or SfmError when the photos do not give one."""
    import pycolmap
    with pycolmap.Database.open(db_path) as db:
        n = db.num_images()
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.random_seed = options.seed
    pipeline.min_model_size = 3
    if calibrated:
        pipeline.ba_refine_focal_length = pipeline.ba_refine_extra_params = False
        pipeline.mapper.abs_pose_refine_focal_length = pipeline.mapper.abs_pose_refine_extra_params = False
    registered = [0]

    def on_register(count: int):
        registered[0] += count
        progress(f"registered {registered[0]} photos")

    recs = pycolmap.incremental_mapping(db_path, photo_dir, out_dir, pipeline,
                                        initial_image_pair_callback=lambda: on_register(2),
                                        next_image_callback=lambda: on_register(1))
    sizes = sorted((r.num_reg_images() for r in recs.values()), reverse=True)
    if not sizes:
        raise SfmError(f"the {n} photos do not reconstruct: too few matches between them "
                       "(photograph a textured object, 10-20 degrees apart)")
    if len(sizes) > 1 and sizes[1] >= max(3, n // 5):
        raise SfmError(f"the photos form {len(sizes)} disconnected models ({', '.join(map(str, sizes))} photos): "
                       "add photos between them")
    if sizes[0] < max(3, n // 2):
        raise SfmError(f"only {sizes[0]} of {n} photos reconstruct: too few matches between the others")
    return max(recs.values(), key=lambda r: r.num_reg_images())


def medoid(rows: np.ndarray) -> int:
    """Index of the row with the smallest summed distance to the others."""
    x = rows.astype(np.float32)
    d = np.sqrt(np.maximum(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1), 0))
    return int(np.argmin(d.sum(1)))


def track_points(rec, features: dict[int, Features], min_views: int, max_error: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) seen in ``min_views`` photos or more within ``max_error`` px, and their tracks'
    medoid SIFT descriptors (N, 128) uint8."""
    xyz, desc = [], []
    for point in rec.points3D.values():
        elements = point.track.elements
        if len(elements) < min_views or point.error > max_error:
            continue
        rows = np.stack([features[e.image_id].descriptors[e.point2D_idx] for e in elements])
        xyz.append(point.xyz)
        desc.append(rows[medoid(rows)])
    if not xyz:
        return np.zeros((0, 3)), np.zeros((0, 128), np.uint8)
    return np.array(xyz), np.array(desc, np.uint8)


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


def background_plane(xyz: np.ndarray, centres: np.ndarray, tolerance: float, seed: int):
    """The plane the object stands on: the dominant plane (a fifth of the points or more) with every
    camera on one side. Returns (n, d) with n pointing away from the cameras, or None."""
    if len(xyz) < 20:
        return None
    n, d, inliers = fit_plane(xyz, tolerance, seed)
    side = centres @ n + d
    if inliers.mean() < 0.2 or not (np.all(side < 0) or np.all(side > 0)):
        return None
    return (n, d) if side[0] < 0 else (-n, -d)


def object_mask(xyz: np.ndarray, plane, tolerance: float) -> np.ndarray:
    """The object's points: above the plane by 3 tolerances (when there is one), and not far from the
    rest (within 3 x the median distance from the median point)."""
    keep = np.ones(len(xyz), bool) if plane is None else (xyz @ plane[0] + plane[1]) < -3 * tolerance
    if keep.sum() < 3:
        return keep
    r = np.linalg.norm(xyz - np.median(xyz[keep], axis=0), axis=1)
    return keep & (r < 3 * np.median(r[keep]))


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


def object_axes(xyz: np.ndarray, down: np.ndarray, view: np.ndarray, quantile: float) -> np.ndarray:
    """Rows x, y, z of the object frame in world coordinates: y = ``down``; z along a side of the points'
    smallest footprint rectangle, the one nearest to the first photo's viewing direction ``view``."""
    y = down / np.linalg.norm(down)
    e1 = np.cross(y, [1.0, 0, 0] if abs(y[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(y, e1)
    a = footprint_angle(np.column_stack([xyz @ e1, xyz @ e2]), quantile)
    side = np.cos(a) * e1 + np.sin(a) * e2
    candidates = [side, -side, np.cross(y, side), -np.cross(y, side)]
    z = max(candidates, key=lambda c: float(c @ view))
    return np.stack([np.cross(y, z), y, z])


def bounding_box(xyz: np.ndarray, axes: np.ndarray, plane, quantile: float) -> tuple[np.ndarray, np.ndarray]:
    """The points' bounding box in the object axes (min, max corners; each side from the ``quantile`` to
    the ``1 - quantile`` point), reaching down to the plane when there is one."""
    lo, hi = np.quantile(xyz @ axes.T, [quantile, 1 - quantile], axis=0)
    if plane is not None:  # the plane's height along y, at the points' centre
        centre = xyz.mean(0)
        hi[1] = centre @ axes[1] - (centre @ plane[0] + plane[1]) / (axes[1] @ plane[0])
    return lo, hi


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


def to_model_frame(poses: dict, xyz: np.ndarray, axes: np.ndarray, origin: np.ndarray, scale: float):
    """Points and camera poses moved from the reconstruction's world into the scaled object frame."""
    points = scale * (xyz - origin) @ axes.T
    moved = {name: (R @ axes.T, scale * (R @ origin + t)) for name, (R, t) in poses.items()}
    return points, moved


def build_sfm_model(photo_dir: str | Path, name: str, scale_length: float | None = None, marker: str | None = None,
                    camera: Camera | None = None, options: SfmOptions = SfmOptions(),
                    progress: Callable[[str], None] = stderr_progress) -> SfmResult:
    """A model of the object in a folder of 20-60 photographs taken around it (see the module's notes);
    ``camera``: the calibrated camera that took them all (else EXIF or self-calibration)."""
    import pycolmap
    if (scale_length is None) == (marker is None):
        raise SfmError("give the scale: either the longest bounding-box edge's length or an ArUco marker spec")
    if scale_length is not None and scale_length <= 0:
        raise SfmError(f"scale length must be positive, got {scale_length}")
    dictionary, marker_side = parse_marker_spec(marker) if marker else (None, None)
    photo_dir = Path(photo_dir)
    names = list_photos(photo_dir)
    if len(names) < 3:
        raise SfmError(f"{photo_dir}: {len(names)} photos, need at least 3 (20-60 around the object are best)")
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3  # COLMAP says nothing (but fatal errors): progress and errors come from here
    try:
        with tempfile.TemporaryDirectory(prefix="moped-sfm-") as work:
            db_path = Path(work) / "database.db"
            features = write_database(db_path, photo_dir, names, camera, options.extraction, progress)
            match_photos(db_path, options, progress)
            rec = reconstruct(db_path, photo_dir, Path(work), camera is not None, options, progress)
    finally:
        pycolmap.logging.minloglevel = level
    poses = camera_poses(rec)
    missing = sorted(set(names) - set(poses))
    if missing:
        progress(f"{len(missing)} photos not reconstructed: {', '.join(missing)}")
    xyz, desc = track_points(rec, features, options.min_views, options.max_error)
    centres = np.array([-R.T @ t for R, t in poses.values()])
    distance = float(np.median(np.linalg.norm(centres - np.median(xyz, 0), axis=1))) if len(xyz) else 1.0
    tolerance = options.plane_tolerance * distance
    plane = background_plane(xyz, centres, tolerance, options.seed)
    keep = object_mask(xyz, plane, tolerance)
    if keep.sum() < 10:
        raise SfmError(f"only {int(keep.sum())} object points reconstruct (need 10): photograph a textured object")
    xyz, desc = xyz[keep], desc[keep]
    first = poses[min(poses)]
    down = plane[0] if plane is not None else np.mean([R[1] for R, _ in poses.values()], axis=0)
    axes = object_axes(xyz, down, first[0][2], options.quantile)
    lo, hi = bounding_box(xyz, axes, plane, options.quantile)
    inside = np.all((xyz @ axes.T > lo - tolerance) & (xyz @ axes.T < hi + tolerance), axis=1)
    xyz, desc = xyz[inside], desc[inside]
    origin = axes.T @ ((lo + hi) / 2)
    scale = (scale_length / float(np.max(hi - lo)) if scale_length is not None
             else marker_side / marker_side_length(rec, photo_dir, dictionary))
    points, moved = to_model_frame(poses, xyz, axes, origin, scale)
    half = scale * (hi - lo) / 2
    focal = float(np.mean([c.mean_focal_length() for c in rec.cameras.values()]))
    progress(f"{len(points)} object points from {len(poses)} photos ({'plane removed' if plane else 'no plane'}), "
             f"box {' x '.join(f'{2 * v:.3f}' for v in half)} m")
    return SfmResult(Model(name, points, desc, np.stack([-half, half])), moved, focal, scale)
