"""`moped detect` on the real MOPED frames: what a person sees, the published poses, the original's output."""
import collections
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from common.detect.camera import load_camera
from common.detect.config import DetectorConfig
from common.detect.features import read_image
from common.detect.geometry import quaternion_to_matrix, rotation_angle_deg, rvec_to_matrix
from common.models.database import load_database
from common.detect.pipeline import Detector
from real_data import (ABSENT, AT_MOST, CAMERA, CLEARLY_VISIBLE, IMAGES, MODELS, PUBLISHED_0002,
                       needs_real_data, read_original_detections)

pytestmark = needs_real_data

# Differences from original-detections.tsv, each explained (image, model, original's t rounded to cm).
# The original's own pose search is unseeded; these are its weakest reports (scores 6-7 of a scale where
# real objects here score 9-190): a second rice_tuscan at the hand-held box's edge and one on the
# juicebox, in image_0004, which no person sees as separate boxes; and the kettle in image_0004, which the
# hand-held box hides but for its handle (the original scored it 20 there, against 128-158 when in view).
# Then what the issue lets either side report or not: the tomato soup can on top of the stack in images
# 3-6, partly hidden there (the original scored it 12-17, against 25-28 for the can in front); found with
# most RANSAC seeds (README, "Results on the real frames").
ORIGINAL_ONLY = {("image_0004.jpg", "rice_tuscan", (0.13, 0.01, 0.58)),
                 ("image_0004.jpg", "rice_tuscan", (-0.03, 0.05, 0.59)),
                 ("image_0004.jpg", "teakettle", (0.09, 0.0, 0.77)),
                 *(("image_000%d.jpg" % i, "tomatosoup", t) for i, t in
                   ((3, (0.0, -0.05, 0.68)), (4, (0.0, -0.05, 0.68)), (5, (-0.0, -0.04, 0.68)),
                    (6, (0.0, -0.05, 0.68))))}


@pytest.fixture(scope="module")
def detections():
    db, errors = load_database(MODELS)
    assert errors == []
    # MOPED_REAL_SEED=N runs every check below with RANSAC seed N (README, "Results on the real frames")
    config = DetectorConfig(seed=int(os.environ.get("MOPED_REAL_SEED", "0")))
    detector = Detector(db, load_camera(CAMERA), config)
    return {p.name: detector.detect(read_image(str(p))).objects for p in sorted(IMAGES.glob("*.jpg"))}


@pytest.mark.parametrize("image", sorted(CLEARLY_VISIBLE))
def test_every_clearly_visible_instance_is_found(detections, image):
    found = collections.Counter(o.model for o in detections[image])
    missing = {m: n - found[m] for m, n in CLEARLY_VISIBLE[image].items() if found[m] < n}
    assert missing == {}


@pytest.mark.parametrize("image", sorted(CLEARLY_VISIBLE))
def test_no_model_more_often_than_the_frame_holds_it_and_no_absent_model(detections, image):
    found = collections.Counter(o.model for o in detections[image])
    assert not set(found) & ABSENT
    too_many = {m: n for m, n in found.items() if n > AT_MOST[image].get(m, 0)}
    assert too_many == {}


@pytest.mark.parametrize("image", sorted(CLEARLY_VISIBLE))
def test_no_instance_is_reported_twice(detections, image):
    objs = detections[image]
    for i, a in enumerate(objs):
        for b in objs[i + 1:]:
            if a.model == b.model:
                assert np.linalg.norm(a.tvec - b.tvec) > 0.05, (a.model, a.tvec, b.tvec)


def test_published_example_poses_on_image_0002_within_5mm(detections):
    for model, t, q in PUBLISHED_0002:
        candidates = [o for o in detections["image_0002.jpg"] if o.model == model]
        best = min(candidates, key=lambda o: np.linalg.norm(o.tvec - t))
        assert np.linalg.norm(best.tvec - t) < 0.005, model
        assert rotation_angle_deg(rvec_to_matrix(best.rvec), quaternion_to_matrix(q)) < 5.0, model


def test_every_original_detection_is_found_unless_explained(detections):
    """Each object the original C++ library reported is found at the same place (within 5 cm: weak detections of the small cylinder and the juice box differ most in depth), except the
    explained ORIGINAL_ONLY, which may be found or not (the hidden kettle is, with some RANSAC seeds);
    every one of ours the original did not report is a partly hidden instance allowed by AT_MOST (checked
    above)."""
    unmatched = set()
    for image, objects in read_original_detections().items():
        ours = list(range(len(detections[image])))
        for model, t, q, score in sorted(objects, key=lambda o: -o[3]):
            near = [i for i in ours if detections[image][i].model == model
                    and np.linalg.norm(detections[image][i].tvec - t) < 0.05]
            if near:
                ours.remove(near[0])
            else:
                unmatched.add((image, model, tuple(round(v, 2) for v in t)))
    assert unmatched <= ORIGINAL_ONLY


def test_detect_cli_json_lines_and_a_corrupt_image(tmp_path):
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"\xff\xd8\xff\xe0 this is not really a jpeg")
    images = [str(IMAGES / "image_0002.jpg"), str(corrupt), str(tmp_path / "missing.jpg"),
              str(IMAGES / "image_0001.jpg")]
    out = subprocess.run([sys.executable, "-m", "launcher.cli", "detect", "--models", str(MODELS),
                          "--camera", str(CAMERA), "--json", "--seed", "0", "--overlay", str(tmp_path / "ov"),
                          *images], capture_output=True, text=True)
    assert out.returncode == 1
    errors = out.stderr.strip().splitlines()
    assert len(errors) == 2 and "corrupt.jpg" in errors[0] and "missing.jpg" in errors[1]
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 2
    results = [json.loads(line) for line in lines]
    assert [r["image"] for r in results] == [images[0], images[3]]
    for r in results:
        assert set(r) == {"image", "objects", "latency_ms", "timings_ms"}
        assert set(r["timings_ms"]) == {"extract", "match", "cluster", "coarse", "merge", "fine", "filter"}
        for o in r["objects"]:
            assert set(o) == {"model", "t", "q", "score", "inliers"}
            assert abs(np.linalg.norm(o["q"]) - 1) < 1e-6 and o["q"][3] >= 0 and o["inliers"] >= 7
    tuscan = [o for o in results[0]["objects"] if o["model"] == "rice_tuscan"]
    assert any(np.linalg.norm(np.subtract(o["t"], PUBLISHED_0002[0][1])) < 0.005 for o in tuscan)
    assert sorted(p.name for p in (tmp_path / "ov").iterdir()) == ["image_0001.png", "image_0002.png"]


def test_detect_cli_text_output_reads_like_the_original():
    out = subprocess.run([sys.executable, "-m", "launcher.cli", "detect", "--models", str(MODELS),
                          "--intrinsics", "1000,1000,640,360", str(IMAGES / "image_0002.jpg")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    n = int(lines[0].split("Found ")[1].split()[0])
    assert n == len(lines) - 1 and n >= 10
    assert all("translation [" in line and "quaternion [" in line and "score" in line for line in lines[1:])
