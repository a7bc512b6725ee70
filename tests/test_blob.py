"""The irregular object of ``moped bench sfm`` (``common.scenes.render.Blob``): its ray cast lands on its surface
at the pixel it was cast through and returns the first hit of a surface that rays can leave and re-enter; the
builder's model of it (``bench.accuracy.build_solid``: SIFT on renders, each keypoint at its exact 3D point)
finds it in a new cluttered scene within the benchmark's 1 cm and 3 degrees; the sfm benchmark's frame of a
blob follows the README's convention."""
import cv2
import numpy as np
import pytest

from bench.accuracy import build_solid, random_blob, solid_pose
from bench.metrics import rotation_error_deg
from bench.scenes import Nuisance, Solid, camera_for, render
from bench.sfm import frame_error_deg, surface_distance, true_frame
from common.detect.geometry import rvec_to_matrix
from common.detect.pipeline import Detector
from common.models.database import ModelDatabase
from common.models.sfm import footprint_heading
from common.scenes.render import Placement, blob_field, blob_surface, look_at, ray_blob

BLOB = random_blob(np.random.default_rng(2), 123)
K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1.0]])


def camera_rays(eye) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A camera at ``eye`` (model frame) looking at the blob: its (R, t) and the model-frame rays of every
    pixel of a 640 x 480 image, and those pixels."""
    rvec, tvec = look_at(np.asarray(eye, float), np.zeros(3))
    R = rvec_to_matrix(rvec)
    v, u = np.mgrid[0:480, 0:640].astype(np.float64)
    pixels = np.column_stack([u.ravel(), v.ravel()])
    rays = np.column_stack([(pixels - K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]], np.ones(len(pixels))])
    return R, tvec, rays @ R, pixels


def test_ray_hits_lie_on_the_surface_and_project_back_to_their_pixels():
    R, t, dirs, pixels = camera_rays((0.15, -0.2, -0.3))
    points, hit = ray_blob(-R.T @ t, dirs, BLOB)
    assert 5000 < hit.sum() < len(hit) / 2
    assert np.abs(blob_field(BLOB, points[hit])).max() < 1e-6
    cam = points[hit] @ R.T + t
    uv = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
    assert np.abs(uv - pixels[hit]).max() < 1e-6


def test_the_blob_is_not_convex_and_each_ray_returns_its_first_hit():
    """Rays along chords between surface points that leave the blob go in, out and in again; where the first
    part crossed is 1 cm long or more (ray_blob samples each ray every few millimetres), ray_blob's hit is
    the first entry that dense sampling finds."""
    p = blob_surface(BLOB, 2000)
    i, j = np.random.default_rng(0).integers(0, len(p), (2, 4000))
    outside = blob_field(BLOB, (p[i] + p[j]) / 2) > 1e-4
    assert outside.mean() > 0.002
    a, b = p[i[outside]], p[j[outside]]
    dirs = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    s = np.linspace(0.0, 0.6, 6000)
    checked = 0
    for o, d in zip(a - 0.3 * dirs, dirs):  # from 30 cm before the first point, outside the blob
        inside = blob_field(BLOB, o + s[:, None] * d) < 0
        entries, exits = np.flatnonzero(np.diff(inside.astype(int)) == 1), np.flatnonzero(np.diff(inside.astype(int)) == -1)
        assert len(entries) >= 2  # in, out, in again
        if s[exits[0]] - s[entries[0]] < 0.01:
            continue
        point, hit = ray_blob(o, d[None, :], BLOB)
        assert hit[0] and abs(np.linalg.norm(point[0] - o) - s[entries[0] + 1]) < s[1] - s[0]
        checked += 1
    assert checked >= 5


def test_surface_distance_is_the_distance_near_the_surface():
    p = blob_surface(BLOB, 500)
    normal = p / np.linalg.norm(p, axis=1, keepdims=True)
    assert np.abs(surface_distance(BLOB, p)).max() < 1e-9
    d = surface_distance(BLOB, p * (1 + 0.002 / np.linalg.norm(p, axis=1, keepdims=True)))  # 2 mm out along the ray
    assert np.all(d > 0) and np.all(d <= 0.002 + 1e-6) and np.median(d) > 0.0015
    assert np.all(surface_distance(BLOB, p - 0.002 * normal) < 0)


def footprint_axes(uv: np.ndarray, cell: float = 5e-4) -> tuple[float, float]:
    """The principal axis (degrees) of the area the 2D points ``uv`` cover and its width across over its
    length (the square root of its second moments' ratio), from its pixels: the points drawn into a grid of
    ``cell`` metres, closed and filled."""
    ij = np.rint((uv - uv.min(0)) / cell).astype(int) + 5
    grid = np.zeros(ij.max(0)[::-1] + 6, np.uint8)
    grid[ij[:, 1], ij[:, 0]] = 255
    grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8))
    contours, _ = cv2.findContours(grid, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    y, x = np.nonzero(cv2.drawContours(np.zeros_like(grid), contours, -1, 255, -1))
    x, y = x - x.mean(), y - y.mean()
    m = np.array([[np.mean(x * x), np.mean(x * y)], [np.mean(x * y), np.mean(y * y)]])
    ev = np.linalg.eigvalsh(m)
    return float(np.degrees(0.5 * np.arctan2(2 * m[0, 1], m[0, 0] - m[1, 1]))), float(np.sqrt(ev[0] / ev[1]))


def test_true_frame_is_the_footprints_principal_axes_and_the_boxs_centre():
    axes, origin, size = true_frame(BLOB)
    c = (blob_surface(BLOB) - origin) @ axes.T
    assert np.allclose(axes[1], [0, 1, 0]) and np.allclose(axes @ axes.T, np.eye(3))
    assert np.allclose(c.min(0), -size / 2, atol=1e-9) and np.allclose(c.max(0), size / 2, atol=1e-9)
    off = footprint_axes(c[:, [0, 2]])[0] % 90  # the footprint's principal axes are x and z
    assert min(off, 90 - off) < 0.5
    # a model frame off by a quarter turn about y is as good; one turned 2 degrees more is 2 degrees off
    quarter = rvec_to_matrix(np.array([0.0, np.pi / 2, 0.0]))
    assert frame_error_deg(BLOB, axes.T @ quarter) == pytest.approx(0.0, abs=1e-6)
    assert frame_error_deg(BLOB, axes.T @ quarter @ rvec_to_matrix(np.array([0.0, np.radians(2), 0.0]))) == pytest.approx(2.0)


def test_a_lumps_heading_is_its_footprints_axes_from_its_upper_part_and_a_boxs_its_sides():
    """What photos from above show of a lump (its upper 80%, a tenth of its surface, noisy) gives the
    heading of its whole footprint within a degree when the footprint has one (at most 0.85 as wide as
    long: a round one has none); a rectangular footprint keeps its sides even when it is nearly square."""
    rng = np.random.default_rng(0)
    elongated = 0
    for seed in range(8):
        p = blob_surface(random_blob(np.random.default_rng(seed), 1000 + seed))
        whole = np.degrees(footprint_heading(p[:, [0, 2]], 0.0))
        top = p[(p[:, 1] < p[:, 1].min() + 0.8 * np.ptp(p[:, 1])) & (rng.random(len(p)) < 0.1)]
        seen = np.degrees(footprint_heading(top[:, [0, 2]] + rng.normal(0, 7e-4, (len(top), 2)), 0.01))
        if footprint_axes(p[:, [0, 2]])[1] <= 0.85:
            elongated += 1
            assert min(abs(whole - seen) % 90, 90 - abs(whole - seen) % 90) < 1.0, seed
    assert elongated >= 6
    for w, d in ((0.1, 0.2), (0.1, 0.104), (0.06, 0.24)):  # points on a box's four sides, turned 17 degrees
        t, side = rng.uniform(0, 1, 4000), rng.integers(0, 4, 4000)
        x = np.where(side < 2, (t - 0.5) * w, np.where(side == 2, -w / 2, w / 2))
        z = np.where(side < 2, np.where(side == 0, -d / 2, d / 2), (t - 0.5) * d)
        a = np.radians(17.0)
        uv = np.column_stack([x, z]) @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
        heading = np.degrees(footprint_heading(uv + rng.normal(0, 7e-4, uv.shape), 0.01))
        assert min(abs(heading - 17.0) % 90, 90 - abs(heading - 17.0) % 90) < 0.5, (w, d, heading)


def test_the_builders_blob_model_finds_it_in_new_cluttered_scenes():
    model = build_solid(BLOB, "blob")
    assert len(model.points) > 500
    assert np.abs(blob_field(BLOB, model.points.astype(np.float64))).max() < 1e-5
    camera = camera_for((1280, 720))
    detector = Detector(ModelDatabase([model]), camera)
    for k in range(3):
        rng = np.random.default_rng([k, 9])
        rvec, tvec = solid_pose(rng, BLOB, camera, float(rng.uniform(0.3, 0.7)))
        frame = render([], camera, k, Nuisance(), [Solid(Placement(BLOB, rvec, tvec), "blob")])
        truth = frame.truth[0]
        found = [d for d in detector.detect(frame.image).objects
                 if np.linalg.norm(d.tvec - truth.tvec) < 0.01 and rotation_error_deg(d, truth) < 3.0]
        assert len(found) == 1, k
