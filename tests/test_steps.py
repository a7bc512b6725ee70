"""Unit tests of each step on inputs with known answers (no real data needed)."""
import numpy as np
import pytest

from common.models.builders import build_planar_model
from common.detect.camera import Camera, parse_intrinsics, undistort_points, load_camera, CameraError
from common.detect.clustering import mean_shift, cluster_matches
from common.detect.config import DetectorConfig, ConfigError, MatchingConfig
from common.detect.features import Features, extract_features
from common.detect.geometry import (matrix_to_quaternion, quaternion_to_matrix, rotation_angle_deg, rvec_to_matrix,
                             project_points)
from common.detect.matching import MatchIndex, Matches, match_features
from common.detect.merging import assign_matches, drop_shared, filter_poses
from common.models.database import Model, ModelDatabase
from common.detect.pipeline import Detector
from common.detect import pose
from common.detect.pose import Hypothesis
from common.scenes.synthetic import CardPlacement, card_texture, render_scene

CAMERA = Camera(800.0, 800.0, 320.0, 240.0, width=640, height=480)


@pytest.fixture(scope="module")
def cards():
    textures = [card_texture(seed, 640, 480) for seed in range(3)]
    db = ModelDatabase([build_planar_model(t, 0.2, f"card{i}") for i, t in enumerate(textures)])
    return textures, db


def test_planar_card_with_known_pose_is_recovered_within_1mm_and_half_a_degree(cards):
    textures, db = cards
    truth = CardPlacement(textures[1], 0.2, np.array([0.25, -0.35, 0.1]), np.array([0.02, -0.01, 0.45]))
    image = render_scene(CAMERA.K, (640, 480), [truth], seed=4)
    result = Detector(db, CAMERA).detect(image)
    assert [o.model for o in result.objects] == ["card1"]
    found = result.objects[0]
    assert np.linalg.norm(found.tvec - truth.tvec) < 1e-3
    assert rotation_angle_deg(rvec_to_matrix(found.rvec), rvec_to_matrix(truth.rvec)) < 0.5


def test_identity_rotation_shows_the_card_upright_facing_the_camera(cards):
    """The planar model frame: x right along the image, y down, so the card's top-left texture corner
    projects up-left of its centre."""
    textures, db = cards
    model = db.models[0]
    uv, z = project_points(CAMERA.K, np.zeros(3), np.array([0, 0, 0.5]), model.bbox_corners())
    lo = uv[np.argmin(uv.sum(1))]
    assert np.all(z > 0) and lo[0] < 320 and lo[1] < 240
    image = render_scene(CAMERA.K, (640, 480), [CardPlacement(textures[0], 0.2, np.zeros(3),
                                                              np.array([0.0, 0.0, 0.5]))], seed=1)
    for seed in range(5):  # and no look-alike of another card on its features, whatever the RANSAC samples
        found = Detector(db, CAMERA, DetectorConfig(seed=seed)).detect(image).objects
        assert [o.model for o in found] == ["card0"], seed
        assert rotation_angle_deg(rvec_to_matrix(found[0].rvec), np.eye(3)) < 0.5


def test_mean_shift_separates_two_known_blobs():
    rng = np.random.default_rng(0)
    a = rng.normal([200, 200], 25, (60, 2))
    b = rng.normal([900, 500], 25, (40, 2))
    labels = mean_shift(np.vstack([a, b]), radius=200, merge_radius=20)
    assert len(set(labels[:60])) == 1 and len(set(labels[60:])) == 1
    assert labels[0] != labels[60]


def _reference_mean_shift(points, radius, merge_radius, max_iterations=100, tol=0.5):
    """The flat-kernel mean shift of ``mean_shift``'s docstring, one seed and one point at a time."""
    cells = {}
    for p in points:
        cells.setdefault(tuple(np.floor(p / (radius / 4.0)).astype(int)), []).append(p)
    modes = []
    for key in sorted(cells):
        mode = np.mean(cells[key], axis=0)
        for _ in range(max_iterations):
            new = np.mean([p for p in points if np.sum((p - mode) ** 2) <= radius ** 2], axis=0)
            moved = np.sum((new - mode) ** 2) > tol * tol
            mode = new
            if not moved:
                break
        modes.append(mode)
    density = [sum(np.sum((p - m) ** 2) <= radius ** 2 for p in points) for m in modes]
    centres = []
    for i in sorted(range(len(modes)), key=lambda i: (-density[i], i)):
        if all(np.sum((c - modes[i]) ** 2) > merge_radius ** 2 for c in centres):
            centres.append(modes[i])
    return np.array([np.argmin([np.sum((p - c) ** 2) for c in centres]) for p in points])


def test_mean_shift_labels_equal_a_one_point_at_a_time_reference():
    rng = np.random.default_rng(4)
    for _ in range(20):
        blobs = [rng.normal(rng.uniform(0, 1200, 2), rng.uniform(5, 120), (int(rng.integers(1, 60)), 2))
                 for _ in range(int(rng.integers(1, 4)))]
        points = np.vstack(blobs)
        np.testing.assert_array_equal(mean_shift(points, 200, 20), _reference_mean_shift(points, 200, 20))


def test_cluster_matches_drops_small_clusters_and_keeps_models_apart():
    rng = np.random.default_rng(1)
    xy = np.vstack([rng.normal([300, 300], 10, (20, 2)), rng.normal([300, 300], 10, (20, 2)),
                    rng.normal([1000, 300], 10, (3, 2))]).astype(np.float32)
    model = np.array([0] * 20 + [1] * 23, np.int32)
    matches = Matches(np.arange(43, dtype=np.int32), np.arange(43), model, xy, np.zeros((43, 3), np.float32))
    clusters = cluster_matches(matches, DetectorConfig().clustering)
    assert [(c.model, c.size) for c in clusters] == [(0, 20), (1, 20)]
    assert [c.id for c in clusters] == [0, 1]


def _unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _db_from_rows(rows_per_model):
    """A database whose descriptors are given as float rows (scaled to uint8 storage)."""
    models = []
    for i, rows in enumerate(rows_per_model):
        rows = np.asarray(rows, np.float32)
        models.append(Model(f"m{i}", np.zeros((len(rows), 3)), np.rint(_unit(rows) * 255).astype(np.uint8)))
    return ModelDatabase(models)


@pytest.mark.parametrize("mode", ["moped", "simple", "posesec", "brute", "exact"])
def test_ratio_test_rejects_an_ambiguous_match_and_keeps_a_distinctive_one(mode):
    rng = np.random.default_rng(2)
    base = rng.uniform(0, 1, (6, 128)).astype(np.float32)
    q_unique, q_ambiguous = base[0], base[1]
    # two points of model 0 equally near the second query: its nearest two are indistinguishable
    offset = rng.normal(0, 0.05, 128)
    twins = np.stack([q_ambiguous + offset, q_ambiguous - offset])
    far = rng.uniform(0, 1, (20, 128))
    db = _db_from_rows([np.vstack([q_unique + rng.normal(0, 0.01, 128), twins, far[:10]]), far[10:]])
    feats = Features(np.zeros((2, 2), np.float32), np.rint(_unit(np.stack([q_unique, q_ambiguous])) * 255)
                     .astype(np.uint8))
    index = MatchIndex(db, MatchingConfig(mode=mode, checks=256, threads=1))
    matches = match_features(feats, index)
    assert list(zip(matches.query, matches.model)) == [(0, 0)]
    assert matches.row[0] == 0


def test_moped_k_ann_falls_back_to_the_next_neighbour_of_another_model():
    """With one neighbour of model 0 in the list, its ratio test uses the next neighbour (model 1)."""
    rng = np.random.default_rng(3)
    q = rng.uniform(0, 1, 128)
    close, mid = q + rng.normal(0, 0.01, 128), q + rng.normal(0, 0.08, 128)
    db = _db_from_rows([[close, rng.uniform(0, 1, 128)], [mid, mid + rng.normal(0, 0.005, 128)]])
    feats = Features(np.zeros((1, 2), np.float32), np.rint(_unit(q[None]) * 255).astype(np.uint8))
    index = MatchIndex(db, MatchingConfig(mode="moped", k=2, checks=256, threads=1))
    matches = match_features(feats, index)
    assert list(matches.model) == [0]
    # the same query against a nearly-equal neighbour of another model is ambiguous: rejected
    db2 = _db_from_rows([[close, rng.uniform(0, 1, 128)], [close + rng.normal(0, 0.002, 128), mid]])
    assert len(match_features(feats, MatchIndex(db2, MatchingConfig(mode="moped", k=2, threads=1)))) == 0


def test_brute_and_moped_agree_on_clear_matches(cards):
    textures, db = cards
    image = render_scene(CAMERA.K, (640, 480), [CardPlacement(textures[2], 0.2, np.array([0.1, 0.2, 0.0]),
                                                              np.array([0.0, 0.0, 0.5]))], seed=2)
    results = {mode: Detector(db, CAMERA, DetectorConfig().with_overrides({"matching.mode": mode})).detect(image)
               for mode in ("moped", "simple", "posesec", "brute", "exact")}
    for mode, result in results.items():
        assert [o.model for o in result.objects] == ["card2"], mode
        np.testing.assert_allclose(result.objects[0].tvec, results["brute"].objects[0].tvec, atol=1e-3)


def _card_points(n=60, seed=0):
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(-0.1, 0.1, (n, 2)), np.zeros(n)]).astype(np.float32)
    return xyz


def test_pose_filter_merges_two_hypotheses_of_one_instance():
    xyz = _card_points()
    rvec, tvec = np.array([0.1, 0.2, 0.0]), np.array([0.0, 0.0, 0.5])
    uv, _ = project_points(CAMERA.K, rvec, tvec, xyz)
    n = len(xyz)
    matches = Matches(np.arange(n, dtype=np.int32), np.arange(n), np.zeros(n, np.int32),
                      uv.astype(np.float32), xyz)
    a = Hypothesis(0, rvec, tvec, np.arange(0, 40))
    b = Hypothesis(0, rvec + 0.002, tvec + np.array([0.001, 0, 0]), np.arange(20, 60))
    merged = filter_poses(matches, [a, b], CAMERA.K, DetectorConfig().filter)
    assert len(merged) == 1
    assert sorted(merged[0].support) == list(range(60))
    np.testing.assert_allclose(merged[0].tvec, tvec)


def test_a_look_alike_living_on_a_stronger_objects_features_is_dropped_and_a_separate_one_kept():
    # The same 30 image features matched to model 0 (the object there) and to model 1 (a look-alike), and 20
    # more features matched to model 1 alone elsewhere in the image (a second, real object).
    xyz = _card_points(30)
    uv, _ = project_points(CAMERA.K, np.zeros(3), np.array([0.0, 0.0, 0.5]), xyz)
    query = np.concatenate([np.arange(30), np.arange(30), np.arange(30, 50)]).astype(np.int32)
    model = np.repeat(np.array([0, 1, 1], np.int32), [30, 30, 20])
    matches = Matches(query, np.arange(80), model, np.vstack([uv, uv, uv[:20] + 200]).astype(np.float32),
                      np.vstack([xyz, xyz, xyz[:20]]))
    strong = Hypothesis(0, np.zeros(3), np.zeros(3), np.arange(30), 30.0)
    look_alike = Hypothesis(1, np.zeros(3), np.zeros(3), np.arange(30, 60), 12.0)
    separate = Hypothesis(1, np.zeros(3), np.zeros(3), np.arange(60, 80), 10.0)
    assert drop_shared(matches, [strong, look_alike, separate], min_points=5) == [strong, separate]


def test_assignment_keeps_two_separate_instances():
    xyz = _card_points(40)
    n = len(xyz)
    t1, t2 = np.array([-0.15, 0, 0.6]), np.array([0.15, 0, 0.6])
    uv = np.vstack([project_points(CAMERA.K, np.zeros(3), t, xyz)[0] for t in (t1, t2)])
    matches = Matches(np.arange(2 * n, dtype=np.int32), np.arange(2 * n), np.zeros(2 * n, np.int32),
                      uv.astype(np.float32), np.vstack([xyz, xyz]))
    hyps = [Hypothesis(0, np.zeros(3), t1, np.arange(n)), Hypothesis(0, np.zeros(3), t2, np.arange(n, 2 * n))]
    out = assign_matches(matches, hyps, CAMERA.K, DetectorConfig().merge)
    assert sorted(len(h.support) for h in out) == [n, n]


def test_same_seed_same_samples_and_poses_and_another_seed_other_samples_of_the_same_points(cards, monkeypatch):
    textures, db = cards
    image = render_scene(CAMERA.K, (640, 480), [
        CardPlacement(textures[0], 0.2, np.array([0.3, 0.1, 0.0]), np.array([-0.12, 0.0, 0.6])),
        CardPlacement(textures[1], 0.2, np.array([-0.2, 0.3, 0.1]), np.array([0.12, 0.02, 0.65]))], seed=3)
    ransac, drawn = pose.cv2.solvePnPRansac, []

    def recorded(xyz, xy, *args, **kwargs):  # the points in the order RANSAC draws its samples from
        drawn[-1].append(xy.copy())
        return ransac(xyz, xy, *args, **kwargs)

    monkeypatch.setattr(pose.cv2, "solvePnPRansac", recorded)
    runs = []
    for seed in (7, 7, 8):  # on one thread: the clusters in one order
        drawn.append([])
        runs.append(Detector(db, CAMERA, DetectorConfig(seed=seed, threads=1)).detect(image).objects)
    (a, b, c), (draws_a, draws_b, draws_c) = runs, drawn
    assert [o.model for o in a] == [o.model for o in b] == [o.model for o in c] == ["card0", "card1"]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.tvec, y.tvec)
        np.testing.assert_array_equal(x.rvec, y.rvec)
    assert len(draws_a) == len(draws_b) > 0 and all(np.array_equal(x, y) for x, y in zip(draws_a, draws_b))
    first_a, first_c = draws_a[0], draws_c[0]
    assert not np.array_equal(first_a, first_c)
    np.testing.assert_array_equal(np.unique(first_a, axis=0), np.unique(first_c, axis=0))


def test_quaternion_round_trip_and_convention():
    R = rvec_to_matrix(np.array([0.3, -1.2, 0.5]))
    q = matrix_to_quaternion(R)
    assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion(rvec_to_matrix([0, 0, np.pi / 2])),
                               [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_camera_files_and_intrinsics(tmp_path):
    good = tmp_path / "cam.yaml"
    good.write_text("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: "
                    "[500, 0, 320, 0, 510, 240, 0, 0, 1]}\ndistortion_model: plumb_bob\n"
                    "distortion_coefficients: {rows: 1, cols: 5, data: [-0.2, 0.05, 0, 0, 0]}\n")
    cam = load_camera(good)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width) == (500, 510, 320, 240, 640) and cam.is_distorted
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 640\ndistortion_model: plumb_bob\n")
    with pytest.raises(CameraError, match=r"bad.yaml: missing field camera_matrix.data"):
        load_camera(bad)
    with pytest.raises(CameraError, match="four numbers"):
        parse_intrinsics("1,2,3")
    assert parse_intrinsics("1000,1000,640,360").K[0, 2] == 640


def test_undistorted_keypoints_follow_the_pinhole_model():
    import cv2
    cam = Camera(500, 500, 320, 240, (-0.25, 0.08, 0.001, -0.001, 0.0))
    X = np.column_stack([np.random.default_rng(0).uniform(-0.2, 0.2, (30, 2)), np.full(30, 1.0)])
    distorted, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    ideal, _ = project_points(cam.K, np.zeros(3), np.zeros(3), X)
    np.testing.assert_allclose(undistort_points(cam, distorted.reshape(-1, 2)), ideal, atol=1e-3)


def test_config_overrides_and_rejections():
    cfg = DetectorConfig().with_overrides({"matching": {"k": "30"}, "coarse.iterations": 600, "seed": "3"})
    assert (cfg.matching.k, cfg.coarse.iterations, cfg.seed) == (30, 600, 3)
    assert DetectorConfig().fine.iterations == 100 and DetectorConfig().fine.lm_iterations == 500
    with pytest.raises(ConfigError, match="matching.kk"):
        DetectorConfig().with_overrides({"matching.kk": 3})
    with pytest.raises(ConfigError, match="unknown matcher mode 'fast'"):
        DetectorConfig().with_overrides({"matching.mode": "fast"})


def test_thread_count_does_not_change_the_poses(cards):
    textures, db = cards
    image = render_scene(CAMERA.K, (640, 480), [
        CardPlacement(textures[0], 0.2, np.array([0.2, 0.1, 0.0]), np.array([-0.12, 0.0, 0.6])),
        CardPlacement(textures[2], 0.2, np.array([-0.1, 0.3, 0.1]), np.array([0.12, 0.02, 0.65]))], seed=5)
    runs = [Detector(db, CAMERA, DetectorConfig(threads=n).with_overrides({"matching.threads": n})).detect(image)
            for n in (1, 2)]
    assert [o.model for o in runs[0].objects] == [o.model for o in runs[1].objects] == ["card0", "card2"]
    for a, b in zip(runs[0].objects, runs[1].objects):
        np.testing.assert_array_equal(a.tvec, b.tvec)
        np.testing.assert_array_equal(a.rvec, b.rvec)


def test_the_search_index_is_cached_by_content_and_a_cached_or_rebuilt_one_matches_identically(cards, tmp_path,
                                                                                               monkeypatch):
    import faiss
    import common.detect.matching as matching
    textures, db = cards
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    image = render_scene(CAMERA.K, (640, 480), [CardPlacement(textures[1], 0.2, np.array([0.2, -0.1, 0.1]),
                                                              np.array([0.0, 0.0, 0.6]))], seed=3)
    features = extract_features(image)

    def fresh_matches():
        monkeypatch.setattr(matching, "_GRAPHS", {})  # as a new process: nothing in memory
        m = match_features(features, MatchIndex(db, MatchingConfig()))
        return m.query, m.row
    built = fresh_matches()
    cached = list((tmp_path / "moped-flow" / "indexes").glob("hnsw-*"))
    assert len(cached) == 1 and len(built[0]) > 50
    with monkeypatch.context() as patch:
        patch.setattr(faiss, "IndexHNSWSQ", lambda *a: pytest.fail("built again although cached"))
        loaded = fresh_matches()
    assert all(np.array_equal(a, b) for a, b in zip(built, loaded))
    cached[0].write_bytes(b"not an index")  # a damaged cache is built again and replaced
    rebuilt = fresh_matches()
    assert all(np.array_equal(a, b) for a, b in zip(built, rebuilt))
    assert cached[0].stat().st_size > 1000


def test_the_fine_pass_keeps_its_clusters_coarse_pose_where_ransacs_pose_has_more_inliers_but_a_higher_cost():
    """A merged cluster of 40 points exact under the true pose and 50 that a pose 10 cm off explains only to
    1.2 px each (within the 2.24 px bound): RANSAC keeps the pose with the most inliers, the wrong one (MSAC
    cost 268-269 against 250), while the true pose, started from as the cluster's coarse pose (refined, so
    within a pixel), costs less and is kept, on three draws of the points."""
    from common.detect.clustering import Cluster
    from common.detect.config import RansacConfig
    from common.detect.geometry import project_points
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    true_r, true_t = np.array([0.3, -0.2, 0.1]), np.array([0.0, 0.0, 0.6])
    wrong_r, wrong_t = np.array([0.1, 0.25, -0.1]), np.array([0.05, 0.02, 0.68])
    config = RansacConfig(iterations=100, lm_iterations=500, max_objects=1, min_inliers=8, max_error_sq=5.0)
    for draw in range(3):
        rng = np.random.default_rng(draw)
        xyz = rng.uniform(-0.06, 0.06, (90, 3))
        xy = np.empty((90, 2))
        xy[:40] = project_points(K, true_r, true_t, xyz[:40])[0]
        angle = rng.uniform(0, 2 * np.pi, 50)
        xy[40:] = project_points(K, wrong_r, wrong_t, xyz[40:])[0] + 1.2 * np.column_stack([np.cos(angle), np.sin(angle)])
        plain = Cluster(0, 0, np.arange(90), xy.astype(np.float32), xyz.astype(np.float32))
        seeded = Cluster(0, 0, np.arange(90), plain.xy, plain.xyz, np.r_[true_r + 0.001, true_t + 0.0005][None])
        (without,), (kept,) = pose.estimate_poses([plain], K, config, 0, 1), pose.estimate_poses([seeded], K, config, 0, 1)
        assert np.linalg.norm(without.tvec - wrong_t) < 0.005 and len(without.support) == 50
        assert np.linalg.norm(kept.tvec - true_t) < 1e-5 and sorted(kept.support.tolist()) == list(range(40))
