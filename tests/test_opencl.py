"""The OpenCL matcher (PoCL's CPU device here): the exact numpy brute force's answers, bit for bit."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from common.config import MatchingConfig
from common.features import Features, extract_features, read_image, to_gray
from common.matching import MatchIndex, exact_two_nearest, integer_rows, match_features
from common.models import Model, ModelDatabase, load_database
from common.opencl_matching import choose_device, list_devices
from real_data import CAMERA, IMAGES, MODELS, needs_real_data

DEVICES = list_devices()
needs_opencl = pytest.mark.skipif(
    not DEVICES, reason="no OpenCL platform or device (pip install pyopencl pocl-binary-distribution for PoCL)")
ONLY_POCL = all("Portable Computing Language" in name for _, name, _ in DEVICES)


def _synthetic():
    """Models of 0, 1, 2, 7, 37 and 300 rows, with duplicate rows (ties) and a zero descriptor; queries
    that are copies of rows, near copies and random, 45 of them (not a multiple of the kernel's 32)."""
    rng = np.random.default_rng(7)
    sizes = [0, 1, 2, 7, 37, 300]
    models = []
    for i, n in enumerate(sizes):
        desc = rng.integers(0, 256, (n, 128)).astype(np.uint8)
        if n >= 7:
            desc[3] = desc[1]          # a tie in every query's distances to this model
            desc[5] = 0
        models.append(Model(f"m{i}", np.zeros((n, 3)), desc))
    db = ModelDatabase(models)
    allrows = np.concatenate([m.descriptors for m in models])
    near = np.clip(allrows[[10, 50, 200]].astype(int) + rng.integers(-3, 4, (3, 128)), 0, 255)
    queries = np.vstack([allrows[[4, 9, 40, 100, 200]], near, rng.integers(0, 256, (36, 128)),
                         np.zeros((1, 128))]).astype(np.uint8)
    return db, queries


def _features(queries):
    return Features(np.zeros((len(queries), 2), np.float32), queries)


@needs_opencl
def test_opencl_equals_numpy_exact_two_nearest_on_a_synthetic_case():
    db, queries = _synthetic()
    opencl = MatchIndex(db, MatchingConfig(mode="opencl", threads=1))
    brute = MatchIndex(db, MatchingConfig(mode="brute", threads=1))
    assert opencl._opencl is not None
    rows, dists = opencl.two_nearest(queries)
    ref_rows, ref_dists = brute.two_nearest(queries)
    np.testing.assert_array_equal(rows, ref_rows)
    np.testing.assert_array_equal(dists, ref_dists)  # the same bits
    assert (rows[:, :2] == -1).all() and (rows[:, 2:] >= 0).all()
    assert list(rows[0, 3]) == [4, 6]                 # query 0 is row 4, tied with row 6: lower row first
    # the nearest two in float64 (2 - 2 q.d of unit vectors, zero vectors orthogonal to all), up to rounding
    unit = lambda x: x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1)
    true = 2 - 2 * unit(queries.astype(np.float64)) @ unit(np.concatenate([m.descriptors for m in db.models])
                                                          .astype(np.float64)).T
    for m, (a, b) in enumerate(zip(db.offsets[:-1], db.offsets[1:])):
        if b - a >= 2:
            best = np.sort(true[:, a:b], axis=1)[:, :2]
            np.testing.assert_allclose(dists[:, m], best, atol=2e-6)
    a = match_features(_features(queries), opencl)
    b = match_features(_features(queries), brute)
    assert len(a) > 0
    for name in ("query", "row", "model"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@needs_opencl
def test_device_choice_by_index_and_by_name():
    for index, name, device in DEVICES:
        assert choose_device(str(index))[0] == device
        assert choose_device(name.split(": ")[1].upper())[0] is not None
    device, reason = choose_device("no-such-device")
    assert device is None and "no OpenCL device matches 'no-such-device'" in reason


def test_unknown_device_falls_back_to_brute_with_one_warning_line(capfd):
    db, queries = _synthetic()
    index = MatchIndex(db, MatchingConfig(mode="opencl", opencl_device="no-such-device", threads=1))
    warning = capfd.readouterr().err.strip().splitlines()
    assert len(warning) == 1 and "matching with 'brute'" in warning[0]
    a = match_features(_features(queries), index)
    b = match_features(_features(queries), MatchIndex(db, MatchingConfig(mode="brute", threads=1)))
    np.testing.assert_array_equal(a.row, b.row)
    np.testing.assert_array_equal(a.query, b.query)


@pytest.fixture(scope="module")
def real():
    db, _ = load_database(MODELS)
    return db, {p.name: extract_features(to_gray(read_image(str(p)))) for p in sorted(IMAGES.glob("*.jpg"))}


@needs_opencl
@needs_real_data
def test_opencl_equals_numpy_exact_on_the_real_frames(real):
    db, features = real
    index = MatchIndex(db, MatchingConfig(mode="opencl"))
    db_rows, db_inv = integer_rows(np.concatenate([m.descriptors for m in db.models]))
    for name, f in features.items():
        rows, dists = index.two_nearest(f.descriptors)
        ref_rows, ref_dists = exact_two_nearest(*integer_rows(f.descriptors), db_rows, db_inv, db.offsets)
        np.testing.assert_array_equal(rows, ref_rows, err_msg=name)
        np.testing.assert_array_equal(dists, ref_dists, err_msg=name)


def _detect(matcher, env=None):
    out = subprocess.run([sys.executable, "-m", "launcher.cli", "detect", "--models", str(MODELS),
                          "--camera", str(CAMERA), "--json", "--matcher", matcher,
                          *map(str, sorted(IMAGES.glob("*.jpg")))],
                         capture_output=True, text=True, env={**os.environ, **(env or {})})
    assert out.returncode == 0, out.stderr
    return [(r["image"], r["objects"]) for r in map(json.loads, out.stdout.splitlines())], out.stderr


@pytest.fixture(scope="module")
def brute_detections():
    return _detect("brute")[0]


@needs_opencl
@needs_real_data
def test_detect_with_opencl_gives_the_detections_of_brute(brute_detections):
    opencl, stderr = _detect("opencl")
    assert stderr == ""
    assert len(opencl) == 6 and sum(len(objects) for _, objects in opencl) >= 50
    assert opencl == brute_detections


@needs_real_data
@pytest.mark.skipif(not ONLY_POCL, reason="hiding the devices needs PoCL to be the only OpenCL platform")
def test_detect_without_an_opencl_device_warns_once_and_matches_as_brute(brute_detections):
    fallback, stderr = _detect("opencl", env={"POCL_DEVICES": "none"})
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "no OpenCL device found" in lines[0] and "'brute'" in lines[0]
    assert fallback == brute_detections
