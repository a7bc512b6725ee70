"""Model builders: object models made from images of their faces: planar cards, boxes, cylinders (cans).

Each face (or each render of a can's label) is described as seen head-on and, by default, as seen
obliquely too: ``view_features`` adds the SIFT features of simulated tilted views (ASIFT's affine view
simulation), so that a face seen at 50-70 degrees, where SIFT's own invariance ends, still has model
features that look like it.
"""
from __future__ import annotations

from itertools import chain

import cv2
import numpy as np

from common.detect.config import ExtractionConfig
from common.detect.features import Features, extract_features, to_gray
from common.detect.geometry import BOX_FACE_NAMES, box_faces, resized_to_source, rvec_to_matrix
from common.models.database import Face, Model
from common.scenes.render import Cylinder, Placement, look_at, ray_cylinder, render_objects  # render draws in this module's frames

# Simulated tilts t = 1 / cos(theta): 45 and 60 degrees; longitudes every 72 / t degrees (ASIFT's sampling).
VIEW_TILTS = (2 ** 0.5, 2.0)
# Simulated distances: the face head-on at these scales, as a camera far away samples it.
VIEW_SCALES = (0.5, 0.25)


def tilted_views(gray: np.ndarray, tilts: tuple[float, ...] = VIEW_TILTS):
    """Simulated oblique views of a flat image: for each tilt t and longitude phi, the image turned by phi,
    blurred across by 0.8 sqrt(t^2 - 1) px against aliasing and squeezed across by 1/t (ASIFT's views).

    Yields (view, valid, back): the view, the mask of its pixels that are all image (eroded, so that no
    descriptor sees the border), and the 2 x 3 affine map from view pixels back to ``gray``'s.
    References: J.-M. Morel, G. Yu, "ASIFT: a new framework for fully affine invariant image
    comparison", SIAM J. Imaging Sciences 2009."""
    h, w = gray.shape[:2]
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    for t in tilts:
        sigma = 0.8 * np.sqrt(t * t - 1)
        taps = 2 * int(np.ceil(3 * sigma)) + 1
        for phi in np.arange(0.0, 180.0, 72.0 / t):
            c, s = np.cos(np.radians(phi)), np.sin(np.radians(phi))
            turned = corners @ np.array([[c, -s], [s, c]]).T
            lo, hi = turned.min(axis=0), turned.max(axis=0)
            size = (int(np.ceil(hi[0] - lo[0])), int(np.ceil(hi[1] - lo[1])))
            turn = np.array([[c, -s, -lo[0] - 0.5], [s, c, -lo[1] - 0.5]])
            view = cv2.warpAffine(gray, turn, size, flags=cv2.INTER_LINEAR, borderValue=0)
            valid = cv2.warpAffine(np.full((h, w), 255, np.uint8), turn, size, flags=cv2.INTER_NEAREST)
            view = cv2.GaussianBlur(view, (taps, 1), sigmaX=sigma, sigmaY=0.1)
            squeezed = (max(1, int(round(size[0] / t))), size[1])
            view = cv2.resize(view, squeezed, interpolation=cv2.INTER_LINEAR)
            valid = cv2.resize(valid, squeezed, interpolation=cv2.INTER_NEAREST)
            valid = cv2.erode(valid, np.ones((9, 9), np.uint8)) > 0
            fx = squeezed[0] / size[0]  # resize: x' = (x + 0.5) fx - 0.5
            squeeze = np.array([[fx, 0, 0.5 * fx - 0.5], [0, 1, 0], [0, 0, 1]])
            forward = squeeze @ np.vstack([turn, [0, 0, 1]])
            yield view, valid, cv2.invertAffineTransform(forward[:2])


def scaled_views(gray: np.ndarray, scales: tuple[float, ...] = VIEW_SCALES):
    """The image head-on at each scale (area-averaged, as a far camera's pixels average it); yields (view,
    valid, back) like ``tilted_views``."""
    h, w = gray.shape[:2]
    for s in scales:
        size = (max(8, int(round(w * s))), max(8, int(round(h * s))))
        view = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        yield view, np.ones(view.shape[:2], bool), resized_to_source(view.shape, gray.shape)[:2]


def view_features(gray: np.ndarray, config: ExtractionConfig = ExtractionConfig(),
                  tilts: tuple[float, ...] = VIEW_TILTS, scales: tuple[float, ...] = VIEW_SCALES,
                  snap_px: float = 2.0) -> Features:
    """SIFT features of ``gray`` head-on, plus those of its simulated oblique views (``tilted_views``) and
    distant views (``scaled_views``), mapped back into ``gray``'s pixels. A view's keypoint within
    ``snap_px`` view pixels of a head-on keypoint is the same spot seen another way: it takes that
    keypoint's position exactly, so matching knows the descriptors for one point
    (``MatchingConfig.same_point_m``)."""
    from scipy.spatial import cKDTree
    head_on = extract_features(gray, config)
    if not (tilts or scales) or len(head_on) == 0:
        return head_on
    xy, desc = [head_on.xy], [head_on.descriptors]
    tree = cKDTree(head_on.xy)
    h, w = gray.shape[:2]
    for view, valid, back in chain(tilted_views(gray, tilts), scaled_views(gray, scales)):
        f = extract_features(view, config)
        if len(f) == 0:
            continue
        ij = np.rint(f.xy).astype(int)
        ok = valid[np.clip(ij[:, 1], 0, view.shape[0] - 1), np.clip(ij[:, 0], 0, view.shape[1] - 1)]
        p = f.xy[ok] @ back[:, :2].T + back[:, 2]
        inside = (p[:, 0] > -0.5) & (p[:, 0] < w - 0.5) & (p[:, 1] > -0.5) & (p[:, 1] < h - 0.5)
        p, d = p[inside], f.descriptors[ok][inside]
        dist, nearest = tree.query(p)
        p = np.where((dist <= snap_px * np.sqrt(abs(np.linalg.det(back[:, :2]))))[:, None], head_on.xy[nearest], p)
        xy.append(p.astype(np.float32))
        desc.append(d)
    return Features(np.concatenate(xy), np.concatenate(desc))


def card_points(xy: np.ndarray, shape: tuple, width: float) -> tuple[np.ndarray, np.ndarray]:
    """3D points (N, 3) float32 of face-image pixels ``xy`` on a flat card ``width`` metres wide whose face
    image has ``shape``, and the card's bounding box (2, 3).

    Card frame: origin at the card centre, x right along the image, y down the image, z = 0 on the card,
    so identity rotation with translation (0, 0, d) shows the card upright, facing the camera.
    """
    h, w = shape[:2]
    scale = width / w
    xyz = np.zeros((len(xy), 3), np.float32)
    xyz[:, 0] = (xy[:, 0] + 0.5 - w / 2.0) * scale  # OpenCV: pixel centres at integers
    xyz[:, 1] = (xy[:, 1] + 0.5 - h / 2.0) * scale
    half = np.array([width / 2.0, h * scale / 2.0, 0.0], np.float32)
    return xyz, np.stack([-half, half])


def build_planar_model(image: np.ndarray, width: float, name: str,
                       config: ExtractionConfig = ExtractionConfig(), tilts: tuple[float, ...] = VIEW_TILTS) -> Model:
    """A flat card of ``width`` metres whose front face is ``image`` (height = width x aspect), in
    ``card_points``' frame."""
    if width <= 0:
        raise ValueError(f"planar model {name}: width must be positive, got {width}")
    gray = to_gray(image)
    features = view_features(gray, config, tilts)
    if len(features) < 10:
        raise ValueError(f"planar model {name}: the image has only {len(features)} SIFT features (need 10)")
    xyz, bbox = card_points(features.xy, gray.shape, width)
    front = np.tile(np.array([0.0, 0.0, -1.0], np.float32), (len(xyz), 1))  # the face looks along -z
    return Model(name, xyz, features.descriptors, bbox, normals=front, faces=[card_face_of(gray, width)])


def card_face_of(gray: np.ndarray, width: float) -> Face:
    """The printed face of ``card_points``' card: its image and the mapping of its pixels onto the card."""
    h, w = gray.shape[:2]
    s = width / w
    return Face.shrunk(gray, np.array([[s, 0.0, (0.5 - w / 2.0) * s], [0.0, s, (0.5 - h / 2.0) * s], [0.0, 0.0, 0.0]]))


def face_points(xy: np.ndarray, shape: tuple, centre: np.ndarray, right: np.ndarray, down: np.ndarray,
                extent: tuple) -> np.ndarray:
    """3D points (N, 3) of face-image pixels ``xy`` (OpenCV: pixel centres at integers); the image spans the face."""
    h, w = shape[:2]
    a = ((xy[:, 0:1] + 0.5) / w - 0.5) * extent[0]
    b = ((xy[:, 1:2] + 0.5) / h - 0.5) * extent[1]
    return (centre[None, :] + a * right[None, :] + b * down[None, :]).astype(np.float32)


def to_face_aspect(image: np.ndarray, extent: tuple) -> np.ndarray:
    """The face image resampled to the face's true aspect (same pixels per metre on both axes), keeping its width."""
    h, w = image.shape[:2]
    rows = max(1, int(round(w * extent[1] / extent[0])))
    return image if abs(rows - h) <= 1 else cv2.resize(image, (w, rows), interpolation=cv2.INTER_AREA)


def build_box_model(faces: dict, size: tuple, name: str, config: ExtractionConfig = ExtractionConfig(),
                    tilts: tuple[float, ...] = VIEW_TILTS) -> Model:
    """A box of ``size`` (W, H, D) metres from images of its faces (``{"FRONT": image, ...}``; None: no image).

    Each image spans its whole face, seen from outside, laid out as ``box_faces`` says.
    """
    if len(size) != 3 or min(size) <= 0:
        raise ValueError(f"box model {name}: size must be three positive lengths W,H,D, got {size}")
    unknown = set(faces) - set(BOX_FACE_NAMES)
    if unknown:
        raise ValueError(f"box model {name}: unknown faces {', '.join(sorted(unknown))}")
    points, descriptors, normals = [], [], []
    for face, (centre, right, down, extent) in box_faces(size).items():
        if faces.get(face) is None:
            continue
        gray = to_face_aspect(to_gray(faces[face]), extent)
        features = view_features(gray, config, tilts)
        points.append(face_points(features.xy, gray.shape, centre, right, down, extent))
        descriptors.append(features.descriptors)
        normals.append(np.tile(centre / np.linalg.norm(centre), (len(features), 1)))  # centre: on the face's axis
    if not points or sum(len(p) for p in points) < 10:
        raise ValueError(f"box model {name}: the face images have fewer than 10 SIFT features")
    half = np.asarray(size, np.float32) / 2
    return Model(name, np.concatenate(points), np.concatenate(descriptors), np.stack([-half, half]),
                 normals=np.concatenate(normals))


def label_point(u: np.ndarray, v: np.ndarray, label_shape: tuple, radius: float, height: float) -> np.ndarray:
    """3D points (N, 3) of label pixels (u, v) on a can: column u at angle a = 2 pi (u + 0.5) / Wl - pi,
    point (R sin a, y, -R cos a), row 0 at the top (y = -H/2)."""
    hl, wl = label_shape[:2]
    a = 2 * np.pi * (np.asarray(u, np.float64) + 0.5) / wl - np.pi
    y = ((np.asarray(v, np.float64) + 0.5) / hl - 0.5) * height
    return np.stack([radius * np.sin(a), y, -radius * np.cos(a)], axis=1).astype(np.float32)


def label_views(label: np.ndarray, radius: float, height: float, views: int):
    """Renders of the can's label from ``views`` directions around it, at the label's own resolution.

    Yields (image, K, rvec, tvec, angle) per view; view k looks at angle -pi + 2 pi (k + 0.5) / views.
    """
    hl, wl = label.shape[:2]
    f = 1000.0
    dist = f * 2 * np.pi * radius / wl  # so one label pixel is about one image pixel at the front
    size = (int(2.4 * radius * f / dist) + 40, int(1.15 * height * f / dist) + 40)
    K = np.array([[f, 0, size[0] / 2 - 0.5], [0, f, size[1] / 2 - 0.5], [0, 0, 1]])
    backdrop = np.zeros((size[1], size[0], 3), np.uint8)
    can = Cylinder(label, radius, height)
    for k in range(views):
        angle = -np.pi + 2 * np.pi * (k + 0.5) / views
        normal = np.array([np.sin(angle), 0.0, -np.cos(angle)])
        rvec, tvec = look_at(normal * (radius + dist), np.zeros(3))
        yield render_objects(K, backdrop, [Placement(can, rvec, tvec)], noise=0.0), K, rvec, tvec, angle


def build_cylinder_model(label: np.ndarray, radius: float, height: float, name: str, views: int = 10,
                         config: ExtractionConfig = ExtractionConfig(), tilts: tuple[float, ...] = VIEW_TILTS) -> Model:
    """A can of ``radius`` and ``height`` metres whose side is ``label`` (its width spans the circumference).

    Model frame: origin at the centre, y along the axis (y = -H/2 the top, the label's first row), the
    label's centre facing -z; see ``label_point``. SIFT runs on ``views`` renders of the can around its
    axis; each keeps the features of its own angular sector (2 pi / views wide), so each spot of the label
    gives one point, described as seen nearly head-on.
    """
    if radius <= 0 or height <= 0:
        raise ValueError(f"cylinder model {name}: radius and height must be positive, got {radius}, {height}")
    points, descriptors = [], []
    for image, K, rvec, tvec, angle in label_views(label, radius, height, views):
        features = view_features(to_gray(image), config, tilts)
        R, t = rvec_to_matrix(rvec), np.asarray(tvec)
        rays = np.column_stack([(features.xy - K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]], np.ones(len(features))])
        hits, code = ray_cylinder(-R.T @ t, rays @ R, radius, height)
        offset = np.angle(np.exp(1j * (np.arctan2(hits[:, 0], -hits[:, 2]) - angle)))
        keep = (code == 1) & (np.abs(offset) < np.pi / views)
        points.append(hits[keep].astype(np.float32))
        descriptors.append(features.descriptors[keep])
    if sum(len(p) for p in points) < 10:
        raise ValueError(f"cylinder model {name}: the label has fewer than 10 SIFT features")
    half = np.array([radius, height / 2, radius], np.float32)
    xyz = np.concatenate(points)
    radial = xyz * [1.0, 0.0, 1.0] / radius  # the side's outward normal
    return Model(name, xyz, np.concatenate(descriptors), np.stack([-half, half]), normals=radial)
