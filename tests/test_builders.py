"""Box and cylinder (can) builders: their frame conventions, detection of what they build, the CLI."""
import cv2
import numpy as np
import pytest

from common.detect.geometry import BOX_FACE_NAMES, box_faces
from common.models.builders import build_box_model, build_cylinder_model, label_point
from common.detect.camera import Camera
from common.detect.geometry import project_points, rotation_angle_deg, rvec_to_matrix
from common.models.database import ModelDatabase, read_model
from common.detect.pipeline import Detector
from common.scenes.render import Box, Cylinder, Placement, look_at, render_objects
from common.scenes.synthetic import CardPlacement, background, card_texture, render_scene
from launcher.cli import main

CAMERA = Camera(800.0, 800.0, 319.5, 239.5, width=640, height=480)
SIZE = (0.16, 0.12, 0.08)
RADIUS, HEIGHT = 0.033, 0.12


@pytest.fixture(scope="module")
def objects():
    faces = {name: card_texture(10 + i, 480, 360) for i, name in enumerate(BOX_FACE_NAMES)}
    label = card_texture(6, 480, 270)
    return Box(faces, SIZE), Cylinder(label, RADIUS, HEIGHT)


def test_each_box_face_is_seen_from_outside_upright_like_a_card(objects):
    """The box net: a camera facing a face from outside, image-up against the face's 'down', sees the
    face image as it sees a planar card with that image at the same distance."""
    box, _ = objects
    black = np.zeros((480, 640, 3), np.uint8)
    for name, (centre, right, down, extent) in box_faces(SIZE).items():
        rvec, tvec = look_at(centre + np.cross(down, right) * 0.5, centre, up=-down)
        seen = render_objects(CAMERA.K, black, [Placement(box, rvec, tvec)], noise=0)
        texture = cv2.resize(box.faces[name], (480, int(round(480 * extent[1] / extent[0]))))
        card = CardPlacement(texture, extent[0], np.zeros(3), np.array([0, 0, 0.5]))
        card = render_scene(CAMERA.K, (640, 480), [card], backdrop=black, noise=0)
        assert np.abs(seen.astype(int) - card.astype(int)).mean() < 1.0, name


def test_label_centre_faces_the_camera_and_reads_left_to_right(objects):
    """label_point's convention, checked against the renderer: projected label pixels show their colour."""
    _, can = objects
    label = np.zeros((270, 480, 3), np.uint8)
    label[:, :, 2] = np.linspace(0, 255, 480)[None, :]  # red grows with the column
    label[:, :, 1] = np.linspace(0, 255, 270)[:, None]  # green grows with the row
    placement = Placement(Cylinder(label, RADIUS, HEIGHT), np.zeros(3), np.array([0, 0, 0.4]))
    image = render_objects(CAMERA.K, np.zeros((480, 640, 3), np.uint8), [placement], noise=0)
    u, v = np.meshgrid(np.arange(150, 330, 20), np.arange(20, 250, 40))
    uv, z = project_points(CAMERA.K, placement.rvec, placement.tvec,
                           label_point(u.ravel(), v.ravel(), label.shape, RADIUS, HEIGHT))
    seen = image[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    assert np.all(z < 0.4)  # the middle of the label is the near side
    assert np.abs(seen[:, 2].astype(int) - label[v.ravel(), u.ravel(), 2]).max() <= 3
    assert np.abs(seen[:, 1].astype(int) - label[v.ravel(), u.ravel(), 1]).max() <= 3
    assert abs(int(image[240, 320, 2]) - 128) <= 3  # label centre at the image centre


def scene_poses(count: int, seed: int, elevations: tuple, distances: tuple) -> list:
    """Object poses in front of the camera: seen from around and above, at the given distances."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(count):
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(*elevations))
        eye = rng.uniform(*distances) * np.array([np.sin(az) * np.cos(el), -np.sin(el), -np.cos(az) * np.cos(el)])
        rvec, tvec = look_at(eye, np.zeros(3), up=(rng.uniform(-0.3, 0.3), -1.0, 0.0))
        poses.append((rvec, tvec + np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03), 0.0])))
    return poses


def pose_errors(detections: list, name: str, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) errors of the one detection of ``name``."""
    found = [o for o in detections if o.model == name]
    assert len(found) == 1, [o.model for o in detections]
    return float(np.linalg.norm(found[0].tvec - t)), rotation_angle_deg(rvec_to_matrix(found[0].rvec), R)


def test_box_and_can_built_from_their_images_are_found_together_within_1cm_and_3deg(objects):
    box, can = objects
    db = ModelDatabase([build_box_model(box.faces, SIZE, "cereal"), build_cylinder_model(can.label, RADIUS, HEIGHT,
                                                                                         "soup")])
    detector = Detector(db, CAMERA)
    for i, ((rb, tb), (rc, tc)) in enumerate(zip(scene_poses(3, 1, (0, 45), (0.45, 0.55)),
                                                 scene_poses(3, 2, (0, 30), (0.35, 0.45)))):
        tb, tc = tb + [0.07, 0, 0.05], tc - [0.06, 0, 0]  # side by side, the box further away
        image = render_objects(CAMERA.K, background(i, 640, 480),
                               [Placement(box, rb, tb), Placement(can, rc, tc)], seed=i)
        objects_found = detector.detect(image).objects
        for name, rvec, tvec in (("cereal", rb, tb), ("soup", rc, tc)):
            dt, dr = pose_errors(objects_found, name, rvec_to_matrix(rvec), tvec)
            assert dt < 0.01 and dr < 3.0, (i, name, dt, dr)


def test_build_show_and_export_from_the_command_line(objects, tmp_path, capsys):
    box, can = objects
    paths = []
    for name in BOX_FACE_NAMES[:5]:  # no BOTTOM image
        paths.append(str(tmp_path / f"{name}.png"))
        cv2.imwrite(paths[-1], box.faces[name])
    cv2.imwrite(str(tmp_path / "label.png"), can.label)
    models = tmp_path / "models"
    assert main(["model", "build", "box", "--faces", ",".join(paths + ["-"]), "--size", "0.16,0.12,0.08",
                 "--name", "cereal", "--out", str(models)]) == 0
    assert main(["model", "build", "cylinder", "--label", str(tmp_path / "label.png"), "--radius", "0.033",
                 "--height", "0.12", "--name", "soup", "--out", str(models)]) == 0
    cereal = read_model(models / "cereal.moped.npz")
    assert np.allclose(cereal.bbox, [[-0.08, -0.06, -0.04], [0.08, 0.06, 0.04]])
    assert cereal.points[:, 1].max() < 0.06  # BOTTOM had no image: no point on it
    assert main(["model", "show", "soup", "--models", str(models), "--out", str(tmp_path / "soup.png")]) == 0
    sheet = cv2.imread(str(tmp_path / "soup.png"))
    assert sheet is not None and (sheet < 200).any()
    out = tmp_path / "soup.moped.xml"
    assert main(["model", "export", "soup", "--models", str(models), "--format", "moped-xml", "--out", str(out)]) == 0
    soup, back = read_model(models / "soup.moped.npz"), read_model(out)
    assert back.name == "soup"
    assert np.array_equal(back.descriptors, soup.descriptors)
    assert np.abs(back.points - soup.points).max() < 1e-6
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["model", "build", "box", "--faces", ",".join(paths), "--size", "0.16,0.12,0.08",
              "--name", "x", "--out", str(models)])
    assert capsys.readouterr().err.strip().count("\n") == 0
    with pytest.raises(SystemExit):
        main(["model", "export", "missing", "--models", str(models), "--out", str(out)])
    assert "no model named 'missing'" in capsys.readouterr().err



def fine_render(draw, K: np.ndarray, size: tuple[int, int], placement, backdrop: float, s: int = 9):
    """What a camera's pixels record and what one ray a pixel sees: ``draw`` at ``s`` (odd) rays a pixel
    side over the backdrop, then each pixel's mean of its s x s rays (numpy block means, not the renderer's
    filtering) and its centre ray alone."""
    fine = K.astype(np.float64).copy()
    fine[:2, :2] *= s
    fine[:2, 2] = s * (K[:2, 2] + 0.5) - 0.5
    colour, alpha = draw(fine, (s * size[0], s * size[1]), placement)
    seen = colour * alpha[..., None] + backdrop * (1 - alpha[..., None])
    return seen.reshape(size[1], s, size[0], s, 3).mean(axis=(1, 3)), seen[s // 2::s, s // 2::s]


def test_artwork_finer_than_the_pixels_renders_as_each_pixels_area_mean_not_as_stripes():
    """A label and box faces printed in one-texel stripes, seen about two to four times minified: each pixel
    holds the mean over its area (as a camera's does) within a few grey levels, where one ray a pixel sees
    stripes up to 255 levels off (aliasing, whose patterns move with the viewpoint)."""
    from common.scenes.render import render_box, render_cylinder
    stripes = np.zeros((300, 900, 3), np.uint8)
    stripes[:, ::2] = 255
    K, size = CAMERA.K, (CAMERA.width, CAMERA.height)
    rvec, tvec = look_at(np.array([0.0, -0.25, -0.5]), np.zeros(3))
    for shape, draw in ((Cylinder(stripes, 0.04, 0.1), render_cylinder),
                        (Box({name: stripes for name in BOX_FACE_NAMES}, (0.1, 0.08, 0.06)), render_box)):
        placement = Placement(shape, rvec, tvec)
        area_mean, centre_ray = fine_render(draw, K, size, placement, 90.0)
        rendered = render_objects(K, np.full((size[1], size[0], 3), 90, np.uint8), [placement], noise=0)
        inside = cv2.erode((draw(K, size, placement)[1] > 0.99).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        assert inside.sum() > 2000, type(shape).__name__
        off, aliased = np.abs(rendered[inside] - area_mean[inside]), np.abs(centre_ray[inside] - area_mean[inside])
        assert np.median(off) < 4.0 and np.percentile(off, 95) < 16.0, type(shape).__name__
        assert np.percentile(aliased, 95) > 60.0, type(shape).__name__
