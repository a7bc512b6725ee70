"""Models from photographs (structure from motion): a textured box and a can, each photographed 30 times
on a table, built with ``build_sfm_model`` and found in new scenes as accurately as the box and cylinder
builders' models of the same objects.

The sfm model's frame is its own (centred on its points' bounding box, y along the table's normal): it is
tied to the truth's frame once, by the rigid transform that best maps the photos' poses in the model frame
onto their true poses (no scale: the model's metric scale is under test too).
"""
import re

import cv2
import numpy as np
import pytest

from common.detect.geometry import BOX_FACE_NAMES
from common.models.builders import build_box_model, build_cylinder_model
from common.detect.camera import Camera
from common.detect.geometry import rvec_to_matrix
from common.models.database import ModelDatabase
from common.detect.pipeline import Detector
from common.scenes.render import Box, Cylinder, Placement, orbit_poses, render_objects, table_texture, tabletop_photo
from common.detect.features import Features
from common.models.sfm import (SfmError, background_planes, bounding_box, build_sfm_model, exif_focal_px,
                               image_gradient, masked, misregistered, outline_height, parse_scale_points_spec,
                               photos_down, picked_distance, round_footprint, upright_sides_down)
from common.scenes.synthetic import background, card_texture
from launcher.cli import main
from test_builders import pose_errors, scene_poses

CAMERA = Camera(800.0, 800.0, 319.5, 239.5, width=640, height=480)
SIZE = (0.16, 0.12, 0.08)
RADIUS, HEIGHT = 0.033, 0.12
MARKERS = ((0, (0.17, 0.17)), (1, (-0.17, 0.17)), (2, (-0.17, -0.17)), (3, (0.17, -0.17)))


def write_jpeg_with_exif(path, image: np.ndarray, tags: dict) -> None:
    """A JPEG carrying the given EXIF sub-IFD tags (Pillow writes them)."""
    from PIL import Image
    from PIL.ExifTags import IFD
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "TestMake", "TestModel"
    for tag, value in tags.items():
        exif.get_ifd(IFD.Exif)[tag] = value
    Image.fromarray(image[..., ::-1]).save(path, quality=95, exif=exif)


# CAMERA's 800 px as a camera would write it: a 4 mm lens on a sensor of 2000 pixels per cm
EXACT_EXIF = {0x920A: 4.0, 0xA20E: 2000.0, 0xA20F: 2000.0, 0xA210: 3}


def photograph(directory, shape, distance: float, floor_y: float, marker_side: float, exif: dict | None = None) -> dict:
    """30 photos around ``shape`` standing on a table with four ArUco markers (JPEGs with ``exif`` tags, or
    PNGs); their true poses by name."""
    directory.mkdir()
    table = table_texture(99, 1000, 0.5, MARKERS, marker_side)
    poses = {}
    for i, (rvec, tvec) in enumerate(orbit_poses(30, distance, seed=1)):
        name = f"photo_{i:02d}.{'jpg' if exif else 'png'}"
        image = tabletop_photo(CAMERA.K, (640, 480), Placement(shape, rvec, tvec), table, 0.5, floor_y, seed=i)
        if exif:
            write_jpeg_with_exif(directory / name, image, exif)
        else:
            cv2.imwrite(str(directory / name), image)
        poses[name] = (rvec_to_matrix(rvec), tvec)
    return poses


def model_to_truth(built: dict, truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """The rigid transform (A, b), x_truth = A x_model + b, best mapping the photos' model-frame poses
    onto their true poses (rotation from the summed relative rotations, translation from the centres)."""
    U, _, Vt = np.linalg.svd(sum(truth[n][0].T @ R for n, (R, _) in built.items()))
    A = U @ Vt
    centres = np.array([-R.T @ t for R, t in built.values()])
    true_centres = np.array([-truth[n][0].T @ truth[n][1] for n in built])
    return A, (true_centres - centres @ A.T).mean(0)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Both objects, their sfm builds (box: EXIF focal length, --scale-length; can: known camera, markers)
    with their frames tied to the truth, and their builds from their own images."""
    faces = {name: card_texture(10 + i, 480, 360) for i, name in enumerate(BOX_FACE_NAMES)}
    box, can = Box(faces, SIZE), Cylinder(card_texture(6, 480, 270), RADIUS, HEIGHT)
    root = tmp_path_factory.mktemp("sfm")
    box_truth = photograph(root / "box", box, 0.45, SIZE[1] / 2, 0.04, exif=EXACT_EXIF)
    can_truth = photograph(root / "can", can, 0.40, HEIGHT / 2, 0.06)
    messages = []
    box_sfm = build_sfm_model(root / "box", "box", scale_length=max(SIZE), progress=messages.append)
    can_sfm = build_sfm_model(root / "can", "can", marker="DICT_4X4_50:0.06", camera=CAMERA, progress=messages.append)
    return {"box": (box, box_sfm, model_to_truth(box_sfm.poses, box_truth), build_box_model(faces, SIZE, "box")),
            "can": (can, can_sfm, model_to_truth(can_sfm.poses, can_truth),
                    build_cylinder_model(can.label, RADIUS, HEIGHT, "can")),
            "messages": messages, "root": root, "box_truth": box_truth}


def test_every_photo_reconstructs_with_progress_shown(built):
    for name in ("box", "can"):
        assert len(built[name][1].poses) == 30
    assert any(m.startswith("features 30/30") for m in built["messages"])
    assert any(m.startswith("mapping: registered 30/30 photos") for m in built["messages"])


def test_the_same_photos_build_the_same_model_twice(built):
    again = build_sfm_model(built["root"] / "box", "box", scale_length=max(SIZE), progress=lambda m: None)
    first = built["box"][1]
    assert np.array_equal(again.model.points, first.model.points)
    assert np.array_equal(again.model.descriptors, first.model.descriptors)
    assert again.scale == first.scale and again.focal == first.focal


def test_the_box_photos_exif_focal_length_is_used_and_held(built):
    assert "camera: focal 800.0 px from EXIF FocalLength and FocalPlaneXResolution (held fixed)" in built["messages"]
    assert built["box"][1].focal == pytest.approx(800.0, rel=1e-9)


def test_exif_focal_length_agrees_with_colmaps_own_reader(tmp_path):
    """A phone's rounded 35 mm equivalent, read by us and by COLMAP's image reader (an independent
    implementation); the exact tags give the exact focal length."""
    import pycolmap
    image = card_texture(3, 640, 480)
    write_jpeg_with_exif(tmp_path / "phone.jpg", image, {0x920A: 4.0, 0xA405: 43})
    ours, source = exif_focal_px(tmp_path / "phone.jpg")
    assert source == "EXIF FocalLengthIn35mmFilm"
    assert ours == pytest.approx(pycolmap.Bitmap.read(str(tmp_path / "phone.jpg"), False).exif_focal_length(), rel=1e-6)
    assert ours == pytest.approx(43 * 800 / 43.27, rel=1e-9)  # the 640x480 diagonal is 800 px
    write_jpeg_with_exif(tmp_path / "exact.jpg", image, EXACT_EXIF)
    assert exif_focal_px(tmp_path / "exact.jpg") == (pytest.approx(800.0), "EXIF FocalLength and FocalPlaneXResolution")
    cv2.imwrite(str(tmp_path / "plain.png"), image)
    assert exif_focal_px(tmp_path / "plain.png") is None


def test_masks_keep_only_the_features_on_the_object():
    features = Features(np.array([[10.2, 10.0], [50.0, 40.6], [99.4, 79.0]], np.float32), np.arange(384).reshape(3, 128))
    mask = np.zeros((80, 100), np.uint8)
    mask[30:60, 40:70] = 255
    kept = masked(features, mask)
    assert kept.xy.tolist() == [[50.0, 40.599998474121094]] and kept.descriptors[0, 0] == 128


def test_down_from_level_photos_is_exact_where_their_mean_image_down_leans_and_rolls_average_out():
    """Without a floor the model's y comes from the photos (``photos_down``): taken level, a third of an
    orbit (mean image-down several degrees off) gives it exactly; a hand-held phone's 2-degree rolls over
    36 photos all round leave it within 1.5 degrees (about 0.6 expected)."""
    def from_down_deg(v):
        return float(np.degrees(np.arccos(min(1.0, float(v @ [0.0, 1.0, 0.0]) / np.linalg.norm(v)))))

    def named(poses):
        return {f"p{i}": (rvec_to_matrix(r), t) for i, (r, t) in enumerate(poses)}

    third = named(orbit_poses(36, 0.5, (20.0, 60.0), seed=4)[:12])
    assert from_down_deg(np.mean([R[1] for R, _ in third.values()], axis=0)) > 3.0
    assert from_down_deg(photos_down(third)) < 1e-6
    rolled = named(orbit_poses(36, 0.5, (20.0, 45.0), seed=5, roll_deg=2.0))
    assert from_down_deg(photos_down(rolled)) < 1.5


def test_a_box_top_is_not_taken_for_the_floor_but_the_floor_is():
    """Points on a box's large top face, its sides and the floor, seen from cameras above (y down): the
    floor is background (everything else on the cameras' side), the top face is not (the sides are below it)."""
    rng = np.random.default_rng(0)
    top = np.column_stack([rng.uniform(-0.1, 0.1, 400), np.full(400, -0.05), rng.uniform(-0.1, 0.1, 400)])
    side = np.column_stack([np.full(150, 0.1), rng.uniform(-0.05, 0.05, 150), rng.uniform(-0.1, 0.1, 150)])
    floor = np.column_stack([rng.uniform(-0.5, 0.5, 300), np.full(300, 0.05), rng.uniform(-0.5, 0.5, 300)])
    cameras = np.column_stack([np.cos(np.arange(12)), np.full(12, -0.4), np.sin(np.arange(12))]) * 0.5
    assert background_planes(np.vstack([top, side]), cameras, 0.002, seed=0) == []
    planes = background_planes(np.vstack([top, side, floor]), cameras, 0.002, seed=0)
    assert len(planes) == 1 and planes[0][0][1] > 0.999 and planes[0][1] == pytest.approx(-0.05, abs=1e-3)


def test_sfm_frame_is_upright_and_metric(built):
    """y of the model frame is the truth's y (the table's normal, down); the bounding box is the object's
    to 3%, the can's too, although its label has no features close to its top rim (its top comes from
    the outline in the photos); the origin is within a few millimetres of the truth's."""
    for name, size in (("box", SIZE), ("can", (2 * RADIUS, HEIGHT, 2 * RADIUS))):
        _, result, (A, b), _ = built[name]
        assert A[1, 1] > np.cos(np.radians(1.0)), name
        ratio = np.sort(result.model.bbox[1] - result.model.bbox[0]) / np.sort(size)
        assert np.all(ratio < 1.03) and np.all(ratio > 0.97), (name, ratio)
        assert np.linalg.norm(b) < 0.003, (name, b)
        assert len(result.model.points) > 150
        repeats = np.unique(result.model.points, axis=0, return_counts=True)[1]
        assert repeats.max() > 1  # points keep several views' descriptors


@pytest.mark.parametrize("name", ["box", "can"])
def test_sfm_and_direct_models_find_the_object_within_1cm_and_3deg(built, name):
    """The same new scenes for both models: the sfm model (compared through the frame tie) and the box or
    cylinder builder's (its frame is the truth's)."""
    shape, result, (A, b), direct = built[name]
    poses = scene_poses(6, 7, (-10, 50), (0.35, 0.55)) if name == "box" else scene_poses(6, 7, (-10, 35), (0.3, 0.45))
    sfm_detector, direct_detector = Detector(ModelDatabase([result.model]), CAMERA), Detector(ModelDatabase([direct]),
                                                                                            CAMERA)
    for i, (rvec, tvec) in enumerate(poses):
        image = render_objects(CAMERA.K, background(50 + i, 640, 480), [Placement(shape, rvec, tvec)], seed=i)
        R = rvec_to_matrix(rvec)
        dt, dr = pose_errors(sfm_detector.detect(image).objects, name, R @ A, R @ b + tvec)
        assert dt < 0.01 and dr < 3.0, ("sfm", i, dt, dr)
        dt, dr = pose_errors(direct_detector.detect(image).objects, name, R, tvec)
        assert dt < 0.01 and dr < 3.0, ("direct", i, dt, dr)


def test_photos_that_do_not_reconstruct_get_one_line_errors(tmp_path, capfd):
    unrelated = tmp_path / "unrelated"
    unrelated.mkdir()
    for i in range(5):
        cv2.imwrite(str(unrelated / f"{i}.png"), card_texture(70 + i, 640, 480))
    with pytest.raises(SfmError, match=r"(do not reconstruct: too few matches|only [0-2] of 5 photos reconstruct; "
                                       r"left out: (\d\.png, ){2,}\d\.png$)"):
        build_sfm_model(unrelated, "x", scale_length=0.1, progress=lambda m: None)
    two = tmp_path / "two"
    two.mkdir()
    for j in range(2):  # two objects, six photos each, nothing in common
        faces = {n: card_texture(40 + 6 * j + i, 480, 360) for i, n in enumerate(BOX_FACE_NAMES)}
        for i, (rvec, tvec) in enumerate(orbit_poses(30, 0.45, seed=j)[:6]):
            cv2.imwrite(str(two / f"{j}_{i}.png"), render_objects(CAMERA.K, background(i, 640, 480),
                                                                  [Placement(Box(faces, SIZE), rvec, tvec)], seed=i))
    capfd.readouterr()
    with pytest.raises(SystemExit):
        main(["model", "build", "sfm", str(two), "--name", "x", "--out", str(tmp_path), "--scale-length", "0.16"])
    err = capfd.readouterr().err.strip().splitlines()
    assert "disconnected models" in err[-1] and err[-1].startswith("moped: error:")
    assert not any(line.startswith(("I2", "E2", "W2")) for line in err)  # no COLMAP log lines


def test_marker_spec_and_scale_are_checked(built):
    with pytest.raises(SfmError, match="DICTIONARY:SIDE"):
        build_sfm_model(built["root"] / "box", "x", marker="DICT_NOPE:0.05")
    with pytest.raises(SfmError, match="either"):
        build_sfm_model(built["root"] / "box", "x")


def test_cli_build_records_its_scale_and_draws_a_preview(built, tmp_path, capsys):
    """``model build sfm`` writes the model and a preview of it drawn into four photos; ``model show``
    prints the box and how the scale was set."""
    out = tmp_path / "models"
    assert main(["model", "build", "sfm", str(built["root"] / "box"), "--name", "cli_box", "--out", str(out),
                 "--scale-length", "0.16"]) == 0
    preview = cv2.imread(str(out / "cli_box.preview.png"))
    assert preview.shape == (960, 1280, 3)  # 2 x 2 photos of 640 x 480
    photo = cv2.imread(str(built["root"] / "box" / "photo_00.jpg"))
    assert np.abs(preview[:480, :640].astype(int) - photo).mean() > 1.0  # the points and box are drawn on it
    capsys.readouterr()
    assert main(["model", "show", "cli_box", "--models", str(out), "--out", str(tmp_path / "show.png")]) == 0
    line = capsys.readouterr().out
    dims = sorted(float(v) for v in re.search(r"box ([\d.]+) x ([\d.]+) x ([\d.]+) m", line).groups())
    assert dims[-1] == 0.16 and np.allclose(dims, sorted(SIZE), rtol=0.03), line
    assert "from --scale-length 0.16 m, the box's longest edge" in line and "30 of 30 photos" in line


def test_a_self_calibrating_build_writes_only_its_own_progress_to_stderr(built, tmp_path, capfd):
    """Photos without EXIF are self-calibrated by COLMAP's bundle adjustment, which turns COLMAP's logging
    back on as it starts: none of its log lines reach the terminal, only the build's own progress."""
    plain = tmp_path / "plain"
    plain.mkdir()
    for path in sorted((built["root"] / "box").iterdir()):
        cv2.imwrite(str(plain / f"{path.stem}.png"), cv2.imread(str(path)))  # the pixels, without the EXIF
    capfd.readouterr()
    assert main(["model", "build", "sfm", str(plain), "--name", "plain_box", "--out", str(tmp_path / "models"),
                 "--scale-length", "0.16"]) == 0
    err = capfd.readouterr().err.splitlines()
    assert any("self-calibrated focal" in line or "do not determine the focal length" in line for line in err)
    assert err and [line for line in err if not line.startswith("moped: ")] == []


def can_views(photo, elevation_deg=(25.0, 45.0)) -> list:
    """Twelve photos of a can 0.4 m away (``photo(rvec, tvec, i)`` renders one), as ``outline_height`` takes them."""
    views = []
    for i, (rvec, tvec) in enumerate(orbit_poses(12, 0.4, elevation_deg, seed=2)):
        image = photo(rvec, tvec, i)
        R, t = rvec_to_matrix(rvec), np.asarray(tvec, np.float64)

        def project(points, R=R, t=t):
            cam = points @ R.T + t
            return cam[:, :2] / cam[:, 2:] * [CAMERA.fx, CAMERA.fy] + [CAMERA.cx, CAMERA.cy]
        views.append((image_gradient(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)), project))
    return views


def label_points(noise_m: float) -> np.ndarray:
    """400 points on a can's label up to 8 mm from its rims (as SIFT's keypoints stop short of them), their
    distance from the axis off by ``noise_m`` (one standard deviation)."""
    rng = np.random.default_rng(0)
    angle, y = rng.uniform(0, 2 * np.pi, 400), rng.uniform(-HEIGHT / 2 + 0.008, HEIGHT / 2 - 0.008, 400)
    r = RADIUS + rng.normal(0.0, noise_m, 400)
    return np.column_stack([r * np.cos(angle), y, r * np.sin(angle)])


def test_a_cans_top_is_found_from_its_outline_where_its_points_stop_short():
    """The outline of the footprint, lifted to the right height, lies on the rim in every photo, so the top
    comes out at the rim, not at the highest points, within a millimetre; and the bottom likewise."""
    can = Cylinder(card_texture(6, 480, 270), RADIUS, HEIGHT)
    views = can_views(lambda rvec, tvec, i: render_objects(CAMERA.K, background(80 + i, 640, 480),
                                                           [Placement(can, rvec, tvec)], seed=i))
    xyz = label_points(0.0)
    y = xyz[:, 1]
    top, voted = outline_height(views, xyz, np.eye(3), np.linspace(y.min(), y.min() - 0.03, 121))
    bottom, _ = outline_height(views, xyz, np.eye(3), np.linspace(y.max(), y.max() + 0.03, 121))
    assert voted == 12
    assert abs(top + HEIGHT / 2) < 0.001 and abs(bottom - HEIGHT / 2) < 0.001, (top, bottom, y.min(), y.max())


def test_a_cans_bottom_on_a_plain_floor_is_found_at_its_rim_where_its_points_are_noisy():
    """Points 1 mm noisy about the axis: their outline lies outside the can's, and the bottom rim, which
    photos from above see only at its front against a plain floor, then matches more than a millimetre too
    high (1.3 mm). With the outline also tried moved in and out (``offsets``, as ``build_sfm_model`` tries
    them 0.4 m away), the best pair finds the bottom rim within 0.7 mm (steps of 0.25 mm)."""
    can = Cylinder(card_texture(6, 480, 270), RADIUS, HEIGHT)
    floor = np.full((64, 64, 3), 150, np.uint8)
    views = can_views(lambda rvec, tvec, i: tabletop_photo(CAMERA.K, (640, 480), Placement(can, rvec, tvec), floor,
                                                           1.0, HEIGHT / 2, seed=i), (20.0, 45.0))
    xyz = label_points(0.001)
    bottoms = np.linspace(xyz[:, 1].max(), xyz[:, 1].max() + 0.03, 121)
    assert outline_height(views, xyz, np.eye(3), bottoms)[0] - HEIGHT / 2 < -0.0012
    bottom, _ = outline_height(views, xyz, np.eye(3), bottoms, 0.004 * 0.4 * np.linspace(-1.0, 0.5, 7))
    assert abs(bottom - HEIGHT / 2) < 0.0007, bottom


def test_a_cans_box_is_centred_on_its_axis_where_a_sector_of_its_label_gives_no_points():
    """A can's label without points over 100 degrees (a plain sector of its print): the extremes of its
    points miss that side by millimetres, the circle they lie on does not, and the box is centred on the
    axis within 0.3 mm. A box's side points lie on no circle."""
    xyz = label_points(0.0007)
    angle = np.arctan2(xyz[:, 2], xyz[:, 0])
    xyz = xyz[(angle < 0.3) | (angle > 0.3 + np.radians(100))] + [0.01, 0.0, -0.02]
    lo, hi = bounding_box(xyz, np.eye(3), None, 0.01, 0.004)
    assert np.linalg.norm((lo + hi)[[0, 2]] / 2 - [0.01, -0.02]) < 0.0003, (lo, hi)
    assert np.all(np.abs(hi - lo)[[0, 2]] - 2 * RADIUS < 0.0005)
    extremes = np.quantile(xyz, [0.01, 0.99], axis=0).mean(0)[[0, 2]]
    assert np.linalg.norm(extremes - [0.01, -0.02]) > 0.002
    rng = np.random.default_rng(1)
    footprint = rng.uniform(-1, 1, (800, 2)) * [0.04, 0.03]  # a 80 x 60 mm box: its sides x = +-40, z = +-30 mm
    side = rng.integers(0, 4, 800)
    footprint[side == 0, 0], footprint[side == 1, 0], footprint[side == 2, 1], footprint[side == 3, 1] = 0.04, -0.04, 0.03, -0.03
    assert round_footprint(footprint + rng.normal(0, 0.0005, footprint.shape), 0.002) is None


def upright_points(shape: str, tilt_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """2000 points, 0.5 mm noisy, on a can's side and top or a box's four sides and top, or on a rounded
    blob (an ellipsoid's upper three quarters), its up axis tilted ``tilt_deg`` from y; and its true down."""
    rng = np.random.default_rng(2)
    if shape == "can":
        a, y = rng.uniform(0, 2 * np.pi, 1500), rng.uniform(-HEIGHT / 2, HEIGHT / 2, 1500)
        r, b = RADIUS * np.sqrt(rng.uniform(0, 1, 500)), rng.uniform(0, 2 * np.pi, 500)
        p = np.vstack([np.column_stack([RADIUS * np.cos(a), y, RADIUS * np.sin(a)]),
                       np.column_stack([r * np.cos(b), np.full(500, -HEIGHT / 2), r * np.sin(b)])])
    elif shape == "box":
        p = rng.uniform(-1, 1, (2000, 3)) * np.array(SIZE) / 2
        face = rng.integers(0, 5, 2000)
        for k, axis in enumerate((0, 0, 2, 2)):
            p[face == k, axis] = (-1) ** k * SIZE[axis] / 2
        p[face == 4, 1] = -SIZE[1] / 2
    else:
        v = rng.normal(size=(2000, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        p = v[v[:, 1] < 0.5] * [0.05, 0.04, 0.06]
    R = rvec_to_matrix(np.radians([tilt_deg, 0.0, tilt_deg / 2]))
    return (p + rng.normal(0, 0.0005, p.shape)) @ R.T, R[:, 1]


@pytest.mark.parametrize("shape", ["can", "box"])
def test_an_upright_cans_axis_or_boxs_faces_give_down_within_0_1_deg_where_the_photos_leave_it_1_5_off(shape):
    """No floor, and the photos' down 1.5 degrees off: ``upright_sides_down`` gives the object's own down
    from its cylinder or its side faces, within 0.1 degree; a rounded blob's sides give none."""
    xyz, down = upright_points(shape, 1.5)
    lo, hi = bounding_box(xyz, np.eye(3), None, 0.01, 0.004)
    found, _ = upright_sides_down(xyz, np.eye(3), lo, hi, 0.002)
    assert np.degrees(np.arccos(min(1.0, found @ down))) < 0.1
    blob = upright_points("blob", 1.5)[0]
    lo, hi = bounding_box(blob, np.eye(3), None, 0.01, 0.004)
    assert upright_sides_down(blob, np.eye(3), lo, hi, 0.002) is None


# the box's longest edge (0.16 m, along x): its top front one, from the top front left to the top front right corner
TOP_FRONT_LEFT, TOP_FRONT_RIGHT = np.array([-0.08, -0.06, -0.04]), np.array([0.08, -0.06, -0.04])


def pixel_of(point: np.ndarray, pose: tuple) -> tuple[int, int]:
    """Where a point of the object frame lies in a photo taken from ``pose`` (R, t), in whole pixels, as
    someone picking it in an image viewer would give it."""
    p = CAMERA.K @ (pose[0] @ point + pose[1])
    return tuple(int(v) for v in np.rint(p[:2] / p[2]))


def true_reconstruction(truth: dict, leave_out: tuple = ()):
    """A COLMAP reconstruction of the photos at their true poses, taken with CAMERA (no points: picking
    uses the photos themselves)."""
    import pycolmap
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=640, height=480, camera_id=1,
                                                    params=[CAMERA.fx, CAMERA.fy, CAMERA.cx + 0.5, CAMERA.cy + 0.5]))
    for i, (name, (R, t)) in enumerate(sorted(truth.items())):
        if name not in leave_out:
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
                                             pycolmap.Rigid3d(np.column_stack([R, t])))
    return rec


def test_picking_a_box_edges_ends_gives_its_length_within_1pct_at_the_true_poses(built):
    """The depth of each picked pixel comes from the photos (plane sweep inside the object's box): the
    ends of the box's top front edge, picked in three photos from 0, 36 and 84 degrees round, give 0.16 m."""
    truth, box = built["box_truth"], (np.eye(3), -np.array(SIZE) / 2, np.array(SIZE) / 2)
    rec = true_reconstruction(truth)
    for name in ("photo_00.jpg", "photo_03.jpg", "photo_07.jpg"):
        a, b = pixel_of(TOP_FRONT_LEFT, truth[name]), pixel_of(TOP_FRONT_RIGHT, truth[name])
        distance = picked_distance(rec, built["root"] / "box", name, a, b, box)
        assert distance == pytest.approx(0.16, rel=0.01), (name, a, b, distance)


def test_cli_scale_points_give_the_box_within_2pct_and_show_records_them(built, tmp_path, capsys):
    """``--scale-points``: the ends of the box's 0.16 m edge, picked in photo_00: the model's box is the
    object's to 2% (its scale, then, too), and ``model show`` says how the scale was given."""
    a, b = (pixel_of(p, built["box_truth"]["photo_00.jpg"]) for p in (TOP_FRONT_LEFT, TOP_FRONT_RIGHT))
    spec = f"photo_00.jpg:{a[0]},{a[1]}:{b[0]},{b[1]}:0.16"
    out = tmp_path / "models"
    assert main(["model", "build", "sfm", str(built["root"] / "box"), "--name", "pts_box", "--out", str(out),
                 "--scale-points", spec]) == 0
    capsys.readouterr()
    assert main(["model", "show", "pts_box", "--models", str(out), "--out", str(tmp_path / "show.png")]) == 0
    line = capsys.readouterr().out
    dims = sorted(float(v) for v in re.search(r"box ([\d.]+) x ([\d.]+) x ([\d.]+) m", line).groups())
    assert np.allclose(dims, sorted(SIZE), rtol=0.02), line
    assert f"from --scale-points photo_00.jpg: 0.160 m between ({a[0]},{a[1]}) and ({b[0]},{b[1]})" in line, line


def test_scale_points_that_do_not_parse_or_miss_the_photos_are_refused_naming_them_before_reconstructing(built):
    box_dir, messages = built["root"] / "box", []
    for spec, says in (("photo_00.jpg:139,162:500:0.16", "expected PHOTO:X1,Y1:X2,Y2:METRES, e.g."),
                       ("photo_00.jpg:139,162:500,162", "expected PHOTO:X1,Y1:X2,Y2:METRES, e.g."),
                       ("photo_00.jpg:a,162:500,162:0.16", "expected PHOTO:X1,Y1:X2,Y2:METRES, e.g."),
                       ("photo_00.jpg:139,162:500,162:-0.16", "the distance must be positive metres, got -0.16"),
                       ("photo_00.jpg:139,162:139,162:0.16", "the two pixels are the same")):
        with pytest.raises(SfmError) as error:
            build_sfm_model(box_dir, "x", scale_points=spec, progress=messages.append)
        assert f"--scale-points '{spec}': {says}" in str(error.value)
    with pytest.raises(SfmError, match=r"--scale-points: nope\.jpg is not among the 30 photos in .*box"):
        build_sfm_model(box_dir, "x", scale_points="nope.jpg:139,162:500,162:0.16", progress=messages.append)
    with pytest.raises(SfmError, match=r"pixel \(700,162\) is outside photo_00\.jpg \(640 x 480 pixels"):
        build_sfm_model(box_dir, "x", scale_points="photo_00.jpg:139,162:700,162:0.16", progress=messages.append)
    assert messages == []  # refused before any photo was matched
    assert parse_scale_points_spec("a:b.jpg:1.5,2:3,4:0.2").photo == "a:b.jpg"  # a name with a colon


def test_a_pixel_off_the_object_or_a_photo_not_reconstructed_is_refused_naming_it(built):
    truth, box = built["box_truth"], (np.eye(3), -np.array(SIZE) / 2, np.array(SIZE) / 2)
    rec, photos = true_reconstruction(truth, leave_out=("photo_05.jpg",)), built["root"] / "box"
    corner = pixel_of(TOP_FRONT_RIGHT, truth["photo_00.jpg"])
    with pytest.raises(SfmError, match=r"--scale-points: pixel \(20,20\) in photo_00\.jpg is not on the object"):
        picked_distance(rec, photos, "photo_00.jpg", (20, 20), corner, box)  # the backdrop, far from the box
    with pytest.raises(SfmError, match=r"--scale-points: photo_05\.jpg is not among the reconstructed photos"):
        picked_distance(rec, photos, "photo_05.jpg", (300, 200), (400, 200), box)
    with pytest.raises(SfmError, match=r"pixel \(640,100\) in photo_00\.jpg is outside the photo"):
        picked_distance(rec, photos, "photo_00.jpg", corner, (640, 100), box)


def test_only_photos_whose_points_reproject_over_twice_the_photos_median_are_misregistered():
    """Medians like those of a plain-floor can's photos as built (tuning seed 1, can 3: most 0.3-0.6 px, and
    0.8-1.5 px for the four registered 8-20 degrees off their place): those four stand out, and none does
    in a set without them."""
    errors = {f"photo_{i:02d}.jpg": e for i, e in enumerate(
        [0.36, 0.41, 0.38, 0.35, 1.14, 0.44, 1.02, 0.55, 0.54, 0.39, 0.60, 0.37, 0.33, 0.36, 0.34, 0.40])}
    errors["photo_16.jpg"], errors["photo_17.jpg"] = 0.85, 1.49
    assert misregistered(errors, 2.0) == ["photo_04.jpg", "photo_06.jpg", "photo_16.jpg", "photo_17.jpg"]
    good = {name: e for name, e in errors.items() if e < 0.7}
    assert misregistered(good, 2.0) == []
    assert misregistered(errors, 0.0) == []


def test_a_lumps_visual_hull_on_a_plain_floor_spans_its_whole_box_where_its_points_miss_the_bottom_and_repeats(tmp_path):
    """A lump standing on a featureless floor, photographed from 20-45 degrees above: the points photos
    see (its upper 70%) leave its box's bottom 25 mm short; its visual hull from GrabCut silhouettes spans
    the true box within two cells (1.6 mm here; measured 0.4-1.2 mm) on every side, and the same cells
    again however OpenCV's global RNG, which GrabCut draws from, stands."""
    from bench.accuracy import random_blob
    from common.models.sfm import visual_hull
    from common.scenes.render import Plane, blob_surface, room_photo
    blob = random_blob(np.random.default_rng(3), 500)
    surface = blob_surface(blob)
    true_lo, true_hi = surface.min(0), surface.max(0)
    floor = Plane(np.full((64, 64, 3), 140, np.uint8), (0.0, float(true_hi[1]), 0.0), (1.0, 0, 0), (0, 0, -1.0), (4.0, 4.0))
    projections = []
    for i, (rvec, tvec) in enumerate(orbit_poses(16, 0.5, (20.0, 45.0), seed=4)):
        cv2.imwrite(str(tmp_path / f"p{i:02d}.png"), room_photo(CAMERA.K, (640, 480), rvec, tvec, [floor],
                                                                [(blob, np.zeros(3), np.zeros(3))], seed=i))
        R, t = rvec_to_matrix(rvec), np.asarray(tvec, np.float64)

        def project(points, R=R, t=t):
            cam = points @ R.T + t
            return cam[:, :2] / cam[:, 2:] * [CAMERA.fx, CAMERA.fy] + [CAMERA.cx, CAMERA.cy]
        projections.append((f"p{i:02d}.png", project))
    seen = surface[surface[:, 1] < true_lo[1] + 0.7 * (true_hi[1] - true_lo[1])]
    lo, hi = seen.min(0), seen.max(0)
    cells, step = visual_hull(projections, tmp_path, seen, np.eye(3), lo, hi)
    cv2.kmeans(np.random.default_rng(0).random((50, 3), dtype=np.float32), 3, None,  # OpenCV's global RNG moved on
               (cv2.TERM_CRITERIA_MAX_ITER, 5, 0), 2, cv2.KMEANS_RANDOM_CENTERS)
    assert np.array_equal(visual_hull(projections, tmp_path, seen, np.eye(3), lo, hi)[0], cells)
    assert true_hi[1] - hi[1] > 0.01
    assert np.all(np.abs(cells.min(0) - step / 2 - true_lo) < 2 * step), (cells.min(0), true_lo, step)
    assert np.all(np.abs(cells.max(0) + step / 2 - true_hi) < 2 * step), (cells.max(0), true_hi, step)
