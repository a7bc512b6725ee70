"""camera_info as ROS writes it (issue 17): the calibration file (``camera_matrix``, ``distortion_coefficients``,
``rectification_matrix``, ``projection_matrix``) and the message as ``ros2 topic echo --once`` prints it (``k``,
``d``, ``r``, ``p``; ROS 1's upper-case ``K``...), for the raw stream and the rectified one (``image_rect``:
P's intrinsics, no distortion: never undistorted twice), and a stereo camera's raw stream (D, then R, then P).
The fixtures in ``tests/camera_info/`` are one monocular camera and one stereo pair's left camera in each form.
"""
import json
import re

import cv2
import numpy as np
import pytest

from common.detect.camera import Camera, CameraError, load_camera, project_to_image, undistort_points
from common.detect.config import DetectorConfig
from common.detect.features import extract_features, read_image, to_gray
from common.models.database import load_database
from common.detect.pipeline import Detector
from launcher.cli import main
from launcher.demo import ensure_demo
from test_graph import Launch, assert_same, in_process

FIXTURES = __import__("pathlib").Path(__file__).resolve().parent / "camera_info"
MONO = ["mono_calibration.yaml", "mono_echo.yaml", "mono_rostopic.yaml"]
STEREO = ["stereo_left_calibration.yaml", "stereo_left_echo.yaml"]
K = np.array([[523.4, 0.0, 318.2], [0.0, 524.9, 243.7], [0.0, 0.0, 1.0]])
D = (-0.291, 0.0854, 0.00061, -0.00042, 0.0)
R1 = np.array([0.999579489, -0.008783023, -0.027635189, 0.008727582, 0.999959654, -0.002126159,
               0.027652748, 0.001884076, 0.999615814]).reshape(3, 3)
P1 = np.array([[498.858711, 0.0, 339.070679], [0.0, 498.858711, 242.804371], [0.0, 0.0, 1.0]])


def with_key(tmp_path, name: str, line: str):
    """A copy of a fixture with ``line`` first (not last: ros2 topic echo's ``---`` ends the document)."""
    out = tmp_path / name
    out.write_text(line + "\n" + (FIXTURES / name).read_text())
    return out


def test_every_form_of_a_monocular_camera_info_gives_the_same_camera_raw_and_rectified(tmp_path):
    raw = [load_camera(FIXTURES / name) for name in MONO]
    assert raw == [Camera(523.4, 524.9, 318.2, 243.7, D, 640, 480)] * 3  # the raw stream: K and D
    np.testing.assert_array_equal(raw[0].K, K)
    rectified = Camera(460.420169, 491.041519, 317.405527, 244.574036, (), 640, 480)  # image_rect: P, no D
    assert [load_camera(FIXTURES / name, rectified=True) for name in MONO] == [rectified] * 3
    assert [load_camera(with_key(tmp_path, name, "rectified: true")) for name in MONO] == [rectified] * 3
    assert [load_camera(with_key(tmp_path, name, "rectified: false")) for name in MONO] == raw
    assert not rectified.rectifies and raw[0].rectifies


def test_every_form_of_a_stereo_cameras_camera_info_gives_the_same_camera_and_round_trips():
    cams = [load_camera(FIXTURES / name) for name in STEREO]
    assert cams[0] == cams[1]
    cam = cams[0]
    np.testing.assert_array_equal(cam.K, P1)  # what every step after extraction works in: P's left 3x3
    np.testing.assert_array_equal(cam.raw_K, K)
    np.testing.assert_array_equal(cam.R, R1)
    assert cam.dist == D and Camera.from_dict(json.loads(json.dumps(cam.to_dict()))) == cam
    rectified = [load_camera(FIXTURES / name, rectified=True) for name in STEREO]
    assert rectified == [Camera(*P1[[0, 1, 0, 1], [0, 1, 2, 2]], (), 640, 480)] * 2
    assert set(load_camera(FIXTURES / MONO[0]).to_dict()) == {"fx", "fy", "cx", "cy", "dist", "width", "height"}


def _points(n=60, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.35, 0.35, (n, 2)), np.full(n, 1.0)]) * rng.uniform(0.5, 2.0, (n, 1))


def test_keypoints_of_each_stream_land_where_its_pinhole_model_projects_them():
    X = _points()  # in the raw camera's frame
    raw_px = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.array(D))[0].reshape(-1, 2)
    mono = load_camera(FIXTURES / "mono_echo.yaml")  # monocular raw: undistorted into K
    ideal = (X @ K.T)[:, :2] / X[:, 2:]
    np.testing.assert_allclose(undistort_points(mono, raw_px), ideal, atol=2e-3)
    stereo = load_camera(FIXTURES / "stereo_left_echo.yaml")  # stereo raw: D, then R, then P
    Xr = X @ R1.T
    np.testing.assert_allclose(undistort_points(stereo, raw_px), (Xr @ P1.T)[:, :2] / Xr[:, 2:], atol=2e-3)
    # and back: a pose in the rectified frame drawn on the raw image (overlays) lands on the raw pixels
    np.testing.assert_allclose(project_to_image(stereo, X, cv2.Rodrigues(R1)[0], np.zeros(3)), raw_px, atol=1e-6)
    np.testing.assert_allclose(project_to_image(mono, X, np.zeros(3), np.zeros(3)), raw_px, atol=1e-9)
    rectified = load_camera(FIXTURES / "mono_echo.yaml", rectified=True)  # already rectified: left alone
    assert undistort_points(rectified, raw_px) is raw_px


def test_a_rectified_streams_keypoints_are_not_undistorted(tmp_path):
    gray = to_gray(read_image(sorted(ensure_demo().images.iterdir())[0]))
    plain = extract_features(gray)
    for camera in (load_camera(FIXTURES / "mono_echo.yaml", rectified=True),
                   load_camera(with_key(tmp_path, "mono_calibration.yaml", "rectified: true")),
                   load_camera(FIXTURES / "stereo_left_calibration.yaml", rectified=True)):
        np.testing.assert_array_equal(extract_features(gray, camera=camera).xy, plain.xy)  # the raw coordinates
    moved = extract_features(gray, camera=load_camera(FIXTURES / "mono_echo.yaml")).xy - plain.xy
    assert np.abs(moved).max() > 5.0  # the raw stream's are undistorted


def _demo_camera_info(tmp_path, extra: str = "") -> str:
    """A camera_info whose rectified intrinsics (P) are the demo's camera, its raw K and D something else."""
    path = tmp_path / f"demo_camera_info{len(list(tmp_path.iterdir()))}.yaml"
    path.write_text(extra + (FIXTURES / "mono_echo.yaml").read_text()
                    .replace("- 460.420169\n", "- 700.0\n").replace("- 317.405527\n", "- 320.0\n")
                    .replace("- 491.041519\n", "- 700.0\n").replace("- 244.574036\n", "- 240.0\n"))
    return str(path)


def _detect(capsys, *args) -> list:
    images = [str(p) for p in sorted(ensure_demo().images.iterdir())[:2]]
    assert main(["detect", "--json", "--models", str(ensure_demo().models), *args, *images]) == 0
    return [json.loads(line)["objects"] for line in capsys.readouterr().out.splitlines()]


def test_moped_detect_on_a_rectified_stream_takes_p_and_no_distortion(tmp_path, capsys):
    camera_info = _demo_camera_info(tmp_path)
    reference = _detect(capsys, "--intrinsics", "700,700,320,240")
    assert all(reference)
    assert _detect(capsys, "--camera", camera_info, "--rectified") == reference
    assert _detect(capsys, "--camera", _demo_camera_info(tmp_path, "rectified: true\n")) == reference
    assert _detect(capsys, "--camera", camera_info) != reference  # read as the raw stream: K and D


STEREO_RAW = """# a stereo pair's left camera whose rectified image is the demo's camera (700, 700, 320, 240)
height: 480
width: 640
distortion_model: plumb_bob
d: [-0.2, 0.05, 0.001, -0.0005, 0.0]
k: [680.0, 0.0, 325.0, 0.0, 690.0, 236.0, 0.0, 0.0, 1.0]
r: {r}
p: [700.0, 0.0, 320.0, 0.0, 0.0, 700.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


def test_a_stereo_cameras_raw_stream_gives_the_poses_of_its_rectified_image_in_process_and_in_the_graph(tmp_path):
    demo = ensure_demo()
    rotation = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
    path = tmp_path / "stereo.yaml"
    path.write_text(STEREO_RAW.format(r=json.dumps([round(float(v), 12) for v in rotation.ravel()])))
    stereo = load_camera(path)
    assert stereo.K.tolist() == demo.camera.K.tolist() and stereo.rotation
    # the raw stream of the demo's frames: each raw pixel takes the rectified image's pixel it maps to
    grid = np.stack(np.meshgrid(np.arange(640, dtype=np.float32), np.arange(480, dtype=np.float32)), -1)
    rect = undistort_points(stereo, grid.reshape(-1, 2)).reshape(480, 640, 2)
    raw_dir = tmp_path / "raw"
    raw_dir.mkdir()
    frames = sorted(demo.images.iterdir())[:3]
    for f in frames:
        cv2.imwrite(str(raw_dir / f.name), cv2.remap(read_image(f), rect[..., 0], rect[..., 1], cv2.INTER_LINEAR))
    db, _ = load_database(str(demo.models))
    on_rectified = [Detector(db, demo.camera, DetectorConfig()).detect(read_image(f)).objects for f in frames]
    on_raw = in_process(demo.models, stereo, sorted(raw_dir.iterdir()))
    ignoring_r = in_process(demo.models, Camera(680.0, 690.0, 325.0, 236.0, stereo.dist), sorted(raw_dir.iterdir()))
    for want, got, naive in zip(on_rectified, on_raw, ignoring_r):
        assert [o.model for o in got] == [o.model for o in want] == [o.model for o in naive] and want
        worst = max(np.abs(np.subtract(g.tvec, w.tvec)).max() for g, w in zip(got, want))
        # resampled, not identical pixels: within 1% of the distance (measured 0.8-4.8 mm at 0.6 m, the worst
        # on an AVX2 machine, over the 4 mm that held where this test was written), where ignoring R is 13.7 mm off
        assert all(np.linalg.norm(np.subtract(g.tvec, w.tvec)) < 0.01 * np.linalg.norm(w.tvec) for g, w in zip(got, want))
        assert max(np.abs(np.subtract(n.tvec, w.tvec)).max() for n, w in zip(naive, want)) > 2 * worst
    # the graph's extraction process gets the camera (raw K and R too) from the launcher
    results = Launch("--source", f"images:{raw_dir}", "--models", demo.models, "--camera", path).results()
    assert_same(results, on_raw)


MALFORMED = [  # (fixture, text replaced, its replacement, what the one line says after "camera file PATH: ")
    ("mono_echo.yaml", "- 1.0\n- 0.0\nbinning_x", "- 1.0\nbinning_x", "p has 11 numbers, expected 12"),
    ("mono_calibration.yaml", "0.0, 1.0, 0.0]\n", "0.0, 1.0]\n", "projection_matrix.data has 11 numbers, expected 12"),
    ("mono_calibration.yaml", "  rows: 3\n  cols: 4\n", "  rows: 3\n  cols: 3\n",
     "projection_matrix is 3 x 3, expected 3 x 4"),
    ("mono_echo.yaml", "- 524.9\n", "- .nan\n", "k[4] is nan, not a finite number"),
    ("mono_echo.yaml", "- 491.041519\n", "- .inf\n", "p[5] is inf, not a finite number"),
    ("mono_echo.yaml", "- 0.0854\n", "- -.inf\n", "d[1] is -inf, not a finite number"),
    ("mono_rostopic.yaml", "P: [460.420169,", "P: [.nan,", "P[0] is nan, not a finite number"),
    ("mono_calibration.yaml", "data: [523.4,", "data: [.nan,", "camera_matrix: fx is nan, not a finite number"),
    ("mono_calibration.yaml", "data: [1.0, 0.0, 0.0, 0.0, 1.0,", "data: [1.0, 0.0, 0.0, 0.0, .nan,",
     "rectification_matrix.data[4] is nan, not a finite number"),
    ("stereo_left_echo.yaml", "- 0.999579489\n", "- 0.9\n", "r is not a rotation"),
    ("mono_echo.yaml", "- 1.0\n- 0.0\nbinning_x", "- 0.0\n- 0.0\nbinning_x", "p[10] is 0.0, expected 1.0"),
    ("mono_echo.yaml", "- 0.0\n- 524.9\n", "- 2.0\n- 524.9\n", "k[3] is 2.0, expected 0.0"),
    ("mono_echo.yaml", "d:\n- -0.291\n- 0.0854\n- 0.00061\n- -0.00042\n- 0.0\n", "d: 5\n",
     "d is int, expected a list of distortion numbers"),
    ("mono_echo.yaml", "- 0.0854\n", "- a\n", "d[1] is non-numeric ('a')"),
    ("mono_echo.yaml", "binning_x: 0", "binning_x: 2", "binning_x is 2: a binned image's camera_info"),
    ("mono_echo.yaml", "  width: 0\n", "  width: 320\n", "roi {'x_offset': 0, 'y_offset': 0, 'width': 320"),
    ("mono_echo.yaml", "height: 480\n", "height: -480\n", "height is -480, expected a whole number"),
    ("mono_echo.yaml", "---\n", "---\nheight: 480\n", "2 YAML documents, expected one camera_info"),
    ("mono_echo.yaml", "height: 480\n", "height: 480\nrectified: 'yes'\n", "rectified is 'yes', expected true or"),
    ("mono_echo.yaml", "height: 480\n", "height: 480\ncamera_matrix: {data: [1]}\n", "both camera_matrix and k"),
    ("mono_echo.yaml", "distortion_model: plumb_bob", "distortion_model: equidistant",
     "unsupported distortion_model 'equidistant'"),
]


@pytest.mark.parametrize("fixture, old, new, fault", MALFORMED, ids=[m[3].split(" is")[0][:40] for m in MALFORMED])
def test_a_malformed_camera_info_is_one_line_naming_the_file_and_the_key(tmp_path, fixture, old, new, fault):
    text = (FIXTURES / fixture).read_text()
    assert old in text
    path = tmp_path / fixture
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(CameraError) as exc:
        load_camera(path)
    assert str(exc.value).startswith(f"camera file {path}: ") and fault in str(exc.value), str(exc.value)
    assert "\n" not in str(exc.value)


def test_more_faults_that_only_a_camera_info_can_have(tmp_path):
    def fault(text: str, **kw) -> str:
        path = tmp_path / "cam.yaml"
        path.write_text(text)
        with pytest.raises(CameraError) as exc:
            load_camera(path, **kw)
        assert str(exc.value).startswith(f"camera file {path}: ") and "\n" not in str(exc.value)
        return str(exc.value)
    calibration = (FIXTURES / "mono_calibration.yaml").read_text()
    without_p = calibration[:calibration.index("projection_matrix")]
    assert "projection_matrix.data's, which is missing" in fault(without_p, rectified=True)
    stereo = (FIXTURES / "stereo_left_calibration.yaml").read_text()
    assert "rectification_matrix.data is a stereo rectification, but projection_matrix.data" in \
        fault(stereo[:stereo.index("projection_matrix")])
    zero_k = re.sub(r"k:\n(- .*\n){9}", "k: [0, 0, 0, 0, 0, 0, 0, 0, 0]\n", (FIXTURES / "mono_echo.yaml").read_text())
    assert "k is all zero: an uncalibrated camera" in fault(zero_k)
    assert "missing field camera_matrix.data (9 numbers; or k, as ros2 topic echo prints it)" in fault("height: 4\n")


def test_an_all_zero_r_or_p_is_taken_as_absent(tmp_path):
    """Some drivers leave R (and an uncalibrated P) zero: the raw stream's K and D stand."""
    text = re.sub(r"r:\n(- .*\n){9}", "r: [0, 0, 0, 0, 0, 0, 0, 0, 0]\n", (FIXTURES / "mono_echo.yaml").read_text())
    text = re.sub(r"p:\n(- .*\n){12}", "p: [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]\n", text)
    (tmp_path / "zero.yaml").write_text(text)
    assert load_camera(tmp_path / "zero.yaml") == load_camera(FIXTURES / "mono_echo.yaml")


def test_the_cli_refuses_a_malformed_camera_info_in_one_line_and_rectified_with_intrinsics(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text((FIXTURES / "mono_echo.yaml").read_text().replace("- 1.0\n- 0.0\nbinning_x", "- 1.0\nbinning_x"))
    image = str(sorted(ensure_demo().images.iterdir())[0])
    for argv, text in ((["--camera", str(bad)], f"camera file {bad}: p has 11 numbers, expected 12"),
                       (["--intrinsics", "700,700,320,240", "--rectified"], "--rectified applies to a --camera")):
        with pytest.raises(SystemExit) as exc:
            main(["detect", "--models", str(ensure_demo().models), *argv, image])
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and text in err[0], err


def test_the_files_rectified_key_stands_without_the_flag(tmp_path):
    assert load_camera(FIXTURES / "mono_echo.yaml", rectified=False) == load_camera(FIXTURES / "mono_echo.yaml")
    assert load_camera(with_key(tmp_path, "mono_echo.yaml", "rectified: true"), rectified=False).dist == ()
