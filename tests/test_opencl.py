"""The exact matchers: OpenCL (PoCL's CPU device here) gives the numpy exact path's answers bit for bit, the
exact k nearest are those of a full sort, and the ``moped`` rule on them finds what ``moped`` finds."""
import collections
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from common.detect.config import MatchingConfig
from common.detect.features import Features, extract_features, read_image, to_gray
from common.detect.matching import (MatchIndex, exact_nearest_per_model, exact_two_nearest, global_top_k, integer_rows,
                             match_features)
from common.models.database import Model, ModelDatabase, load_database
from common.detect.opencl_matching import OpenCLMatcher, choose_device, list_devices
from real_data import CAMERA, IMAGES, MODELS, needs_real_data

DEVICES = list_devices()
has_device = pytest.mark.skipif(
    not DEVICES, reason="no OpenCL platform or device (pip install pyopencl pocl-binary-distribution for PoCL)")


def _build_problem() -> str | None:
    """Why the default device cannot run the matcher (None when it can)."""
    device, reason = choose_device("")
    if device is None:
        return reason
    return OpenCLMatcher(device, np.zeros((1, 128), np.float32), np.ones(1, np.float32), np.array([0, 1])).build_problem()


BUILD_PROBLEM = _build_problem()
needs_opencl = pytest.mark.skipif(BUILD_PROBLEM is not None, reason=f"{BUILD_PROBLEM}")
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
    # the kernel at NB = 2 against a plain per-model sort of the same float32 distances
    ref = _sorted_per_model(queries, db, 2)
    for m, (a, b) in enumerate(zip(db.offsets[:-1], db.offsets[1:])):
        if b - a >= 2:
            np.testing.assert_array_equal(rows[:, m], ref[0][:, m])
            np.testing.assert_array_equal(dists[:, m], ref[1][:, m])


def _distances(queries, db):
    """The float32 distance matrix, formed as ``exact_nearest_per_model`` forms it, in one piece."""
    q, iq = integer_rows(queries)
    r, ir = integer_rows(np.concatenate([m.descriptors for m in db.models]))
    return np.maximum(2.0 - 2.0 * ((q @ r.T) * iq[:, None]) * ir, 0.0).astype(np.float32)


def _by_distance_then_row(d):
    """Column order of each row of ``d`` by (distance, column): a full sort."""
    cols = np.broadcast_to(np.arange(d.shape[1]), d.shape)
    return np.lexsort((cols, d), axis=1)


def _sorted_per_model(queries, db, n):
    """Each model's n nearest (Q, M, n) by a full sort, -1 / inf past its rows."""
    d = _distances(queries, db)
    rows = np.full((len(queries), len(db.models), n), -1, np.int64)
    dists = np.full(rows.shape, np.inf, np.float32)
    for m, (a, b) in enumerate(zip(db.offsets[:-1], db.offsets[1:])):
        order = _by_distance_then_row(d[:, a:b])[:, :n]
        rows[:, m, :order.shape[1]] = order + a
        dists[:, m, :order.shape[1]] = np.take_along_axis(d[:, a:b], order, axis=1)
    return rows, dists


def test_exact_nearest_per_model_and_global_top_k_are_those_of_a_full_sort():
    db, queries = _synthetic()
    d = _distances(queries, db)
    q, iq = integer_rows(queries)
    r, ir = integer_rows(np.concatenate([m.descriptors for m in db.models]))
    for n in (1, 2, 4, 9):
        rows, dists = exact_nearest_per_model(q, iq, r, ir, db.offsets, n)
        ref_rows, ref_dists = _sorted_per_model(queries, db, n)
        np.testing.assert_array_equal(rows, ref_rows)
        np.testing.assert_array_equal(dists, ref_dists)
        top_rows, top_dists = global_top_k(rows, dists, n)
        order = _by_distance_then_row(d)[:, :n]
        np.testing.assert_array_equal(top_rows, order)
        np.testing.assert_array_equal(top_dists, np.take_along_axis(d, order, axis=1))
    assert list(exact_nearest_per_model(q, iq, r, ir, db.offsets, 4)[0][0, 1]) == [0, -1, -1, -1]  # a 1-row model
    index = MatchIndex(db, MatchingConfig(mode="exact", threads=1))
    np.testing.assert_array_equal(index.exact_knn(queries, 4)[0], _by_distance_then_row(d)[:, :4])


@needs_opencl
@pytest.mark.parametrize("k", [2, 4, 9])
def test_opencl_equals_numpy_exact_on_a_synthetic_case(k):
    """Ties, models of 0 and 1 rows (fewer than k), a zero descriptor: the same rows and bits."""
    db, queries = _synthetic()
    opencl = MatchIndex(db, MatchingConfig(mode="opencl", k=k, threads=1))
    exact = MatchIndex(db, MatchingConfig(mode="exact", k=k, threads=1))
    assert opencl._opencl is not None and exact._opencl is None
    for a, b in zip(opencl.nearest_per_model(queries, k), exact.nearest_per_model(queries, k)):
        np.testing.assert_array_equal(a, b)
    rows, dists = opencl.exact_knn(queries, k)
    ref_rows, ref_dists = exact.exact_knn(queries, k)
    np.testing.assert_array_equal(rows, ref_rows)
    np.testing.assert_array_equal(dists, ref_dists)
    a = match_features(_features(queries), opencl)
    b = match_features(_features(queries), exact)
    assert len(a) > 0
    for name in ("query", "row", "model"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@has_device
def test_device_choice_by_index_and_by_name():
    for index, name, device in DEVICES:
        assert choose_device(str(index))[0] == device
        assert choose_device(name.split(": ")[1].upper())[0] is not None
    device, reason = choose_device("no-such-device")
    assert device is None and "no OpenCL device matches 'no-such-device'" in reason


def test_unknown_device_falls_back_to_exact_with_one_warning_line(capfd):
    db, queries = _synthetic()
    index = MatchIndex(db, MatchingConfig(mode="opencl", opencl_device="no-such-device", threads=1))
    warning = capfd.readouterr().err.strip().splitlines()
    assert len(warning) == 1 and "matching with 'exact'" in warning[0]
    a = match_features(_features(queries), index)
    b = match_features(_features(queries), MatchIndex(db, MatchingConfig(mode="exact", threads=1)))
    np.testing.assert_array_equal(a.row, b.row)
    np.testing.assert_array_equal(a.query, b.query)


@pytest.fixture(scope="module")
def real():
    db, _ = load_database(MODELS)
    return db, {p.name: extract_features(to_gray(read_image(str(p)))) for p in sorted(IMAGES.glob("*.jpg"))}


@needs_opencl
@needs_real_data
def test_opencl_equals_numpy_exact_on_the_real_frames(real):
    """The k = 4 neighbours (the ``exact`` rule's) and the two nearest per model (``brute``'s, NB = 2)."""
    db, features = real
    index = MatchIndex(db, MatchingConfig(mode="opencl"))
    exact = MatchIndex(db, MatchingConfig(mode="exact"))
    db_rows, db_inv = integer_rows(np.concatenate([m.descriptors for m in db.models]))
    for name, f in features.items():
        rows, dists = index.exact_knn(f.descriptors, 4)
        ref_rows, ref_dists = exact.exact_knn(f.descriptors, 4)
        np.testing.assert_array_equal(rows, ref_rows, err_msg=name)
        np.testing.assert_array_equal(dists, ref_dists, err_msg=name)
        rows, dists = index.two_nearest(f.descriptors)
        ref_rows, ref_dists = exact_two_nearest(*integer_rows(f.descriptors), db_rows, db_inv, db.offsets)
        np.testing.assert_array_equal(rows, ref_rows, err_msg=name)
        np.testing.assert_array_equal(dists, ref_dists, err_msg=name)


@needs_real_data
def test_exact_k_nearest_on_a_real_frame_are_those_of_a_full_sort(real):
    db, features = real
    queries = next(iter(features.values())).descriptors[::12]  # ~300 queries x 20k rows
    rows, dists = MatchIndex(db, MatchingConfig(mode="exact")).exact_knn(queries, 4)
    d = _distances(queries, db)
    order = _by_distance_then_row(d)[:, :4]
    np.testing.assert_array_equal(rows, order)
    np.testing.assert_array_equal(dists, np.take_along_axis(d, order, axis=1))


def _detect(matcher, env=None):
    out = subprocess.run([sys.executable, "-m", "launcher.cli", "detect", "--models", str(MODELS),
                          "--camera", str(CAMERA), "--json", "--matcher", matcher,
                          *map(str, sorted(IMAGES.glob("*.jpg")))],
                         capture_output=True, text=True, env={**os.environ, **(env or {})})
    assert out.returncode == 0, out.stderr
    return [(r["image"], r["objects"]) for r in map(json.loads, out.stdout.splitlines())], out.stderr


@pytest.fixture(scope="module")
def exact_detections():
    return _detect("exact")[0]


@needs_opencl
@needs_real_data
def test_detect_with_opencl_gives_the_detections_of_exact(exact_detections):
    opencl, stderr = _detect("opencl")
    assert stderr == ""
    assert len(opencl) == 6 and sum(len(objects) for _, objects in opencl) >= 50
    assert opencl == exact_detections


@needs_real_data
@pytest.mark.skipif(not ONLY_POCL, reason="hiding the devices needs PoCL to be the only OpenCL platform")
def test_detect_without_an_opencl_device_warns_once_and_matches_as_exact(exact_detections):
    fallback, stderr = _detect("opencl", env={"POCL_DEVICES": "none"})
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "no OpenCL device found" in lines[0] and "'exact'" in lines[0]
    assert fallback == exact_detections


@needs_real_data
def test_the_exact_rule_finds_every_instance_moped_finds(exact_detections):
    """The ``moped`` rule on the exact k nearest finds, in every frame, each model at least as often as on
    the HNSW graph's approximate ones (measured: the same detections; ``brute``'s per-model rule misses 5
    of the 55 clearly visible instances)."""
    moped = dict(_detect("moped")[0])
    for image, objects in exact_detections:
        exact = collections.Counter(o["model"] for o in objects)
        fewer = {m: (n, exact[m]) for m, n in collections.Counter(o["model"] for o in moped[image]).items()
                 if exact[m] < n}
        assert fewer == {}, image


@has_device
@pytest.mark.skipif(BUILD_PROBLEM is None, reason="the default OpenCL device builds the kernel here")
def test_a_device_that_cannot_build_the_kernel_falls_back_to_exact_with_one_warning_line(capfd):
    db, queries = _synthetic()
    index = MatchIndex(db, MatchingConfig(mode="opencl", threads=1))
    warning = capfd.readouterr().err.strip().splitlines()
    assert index._opencl is None
    assert len(warning) == 1 and "cannot build the matching kernel" in warning[0] and "'exact'" in warning[0]
    a = match_features(_features(queries), index)
    b = match_features(_features(queries), MatchIndex(db, MatchingConfig(mode="exact", threads=1)))
    np.testing.assert_array_equal(a.row, b.row)
    np.testing.assert_array_equal(a.query, b.query)
