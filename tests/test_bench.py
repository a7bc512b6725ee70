"""The paper benchmarks' machinery: scene ground truth, scoring, and one tiny end-to-end run of every
benchmark (outputs exist and are well-formed; timings are never checked)."""
import json

import cv2
import numpy as np
import pytest

pytest.importorskip("matplotlib")

from bench.cli import run  # noqa: E402
from bench.metrics import score  # noqa: E402
from bench.paper import BENCHMARKS, Sizes  # noqa: E402
from bench.report import PLOTS  # noqa: E402
from bench.scenes import Card, Nuisance, camera_for, render  # noqa: E402
from common.detect.pipeline import Detection  # noqa: E402
from launcher.cli import build_parser  # noqa: E402

CLEAN = Nuisance(light=0, blur=0, noise=0, jpeg=0, occluders=0)


def test_visible_fraction_follows_the_painters_order_and_the_frame():
    camera = camera_for((640, 480))
    z = 0.5
    back = Card(0, 0.2, np.zeros(3), np.array([0.0, 0.0, z]), "back")
    # the front card (nearer, projecting to the same size) covers the back card's left half
    front_z = 0.45
    front = Card(1, 0.2 * front_z / z, np.zeros(3), np.array([-0.1 * front_z / z, 0.0, front_z]), "front")
    edge = Card(2, 0.2, np.zeros(3), np.array([0.29, 0.0, z]), "edge")  # centre near the right border
    frame = render([back, front, edge], camera, seed=0, nuisance=CLEAN)
    vis = {t.model: t.visible for t in frame.truth}
    assert vis["front"] == pytest.approx(1.0, abs=0.03)
    assert vis["back"] == pytest.approx(0.5, abs=0.05)
    assert 0.2 < vis["edge"] < 0.8


def test_a_small_card_is_drawn_where_its_pose_projects_each_of_its_marks():
    """A face-on card 73 px wide (its 400 x 300 face shrunk 146 x 110 before warping, the two sides by
    different factors): the centroids of 20 dark marks printed on it lie within 0.1 px of where OpenCV's
    ``projectPoints`` puts them (0.07 px at most: the shrinking's own resampling). One factor for both sides
    drew it 0.5% too tall, its marks up to 0.25 px off, and a face-on card then fits best tilted by degrees."""
    camera = camera_for((640, 480))
    face = np.full((300, 400, 3), 255, np.uint8)
    marks = [(u, v) for u in (45, 125, 200, 275, 355) for v in (40, 110, 190, 260)]
    for u, v in marks:
        face[v - 5:v + 6, u - 5:u + 6] = 0
    width = 0.12
    card = Card(0, width, np.zeros(3), np.array([0.0, 0.0, camera.fx * width / 73.0]), "marks", texture=face)
    gray = cv2.cvtColor(render([card], camera, seed=0, nuisance=CLEAN).image, cv2.COLOR_BGR2GRAY).astype(float)
    s = width / 400
    points = np.array([[(u + 0.5 - 200) * s, (v + 0.5 - 150) * s, 0.0] for u, v in marks])
    expected = cv2.projectPoints(points, np.zeros(3), card.tvec, camera.K, None)[0].reshape(-1, 2)
    for x, y in expected:
        x0, y0 = int(round(x)) - 4, int(round(y)) - 4
        dark = 255.0 - gray[y0:y0 + 9, x0:x0 + 9]
        yy, xx = np.mgrid[y0:y0 + 9, x0:x0 + 9]
        centroid = np.array([(dark * xx).sum(), (dark * yy).sum()]) / dark.sum()
        assert np.abs(centroid - (x, y)).max() < 0.1, (centroid, (x, y))


def test_score_pairs_one_to_one_within_the_tolerance():
    camera = camera_for((640, 480))
    cards = [Card(0, 0.2, np.zeros(3), np.array([-0.1, 0.0, 0.6]), "a"),
             Card(0, 0.2, np.zeros(3), np.array([0.1, 0.0, 0.6]), "a")]
    truth = render(cards, camera, seed=0, nuisance=CLEAN).truth
    near = Detection("a", np.zeros(3), np.array([-0.1, 0.0, 0.61]), 10.0, 20)
    twice = Detection("a", np.zeros(3), np.array([-0.1, 0.0, 0.62]), 9.0, 20)
    wrong = Detection("b", np.zeros(3), np.array([0.1, 0.0, 0.6]), 9.0, 20)
    s = score([near, twice, wrong], truth)
    assert (s.counted, s.found, s.detections, s.correct) == (2, 1, 3, 1)
    assert s.t_err_mm == [pytest.approx(10.0)]


def test_bench_command_is_registered():
    args = build_parser().parse_args(["bench", "all", "--quick", "--json"])
    assert args.benchmark == "all" and args.quick and args.json


def test_every_benchmark_runs_end_to_end_and_writes_its_report(tmp_path, capsys):
    tiny = Sizes(rotation_images=1, rotation_db=10, resolutions=[(500, 375)], scale_db=[5], scale_images=1,
                 scale_resolution=(500, 375), zoom_distances=[0.5], zoom_resolution=(700, 525), zoom_models=10,
                 movie_resolution=(640, 360), movie_frames=2, movie_db=10, movie_subset=1, real_modes=False,
                 repeats=1)
    report = run(list(BENCHMARKS), tiny, tmp_path, as_json=True, quick=True)
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {r["benchmark"] for r in lines} >= {"rotation", "scale", "zoom", "movie", "movie-modes",
                                               "movie-passes", "movie-threads"}
    for r in lines:
        assert {"benchmark", "mode", "db_models", "db_features", "resolution", "match_ms", "latency_ms", "recall",
                "precision"} <= set(r), r
        assert r["db_models"] > 0 and r["db_features"] > 0 and r["latency_ms"] > 0
        assert all(r[k] is None or 0.0 <= r[k] <= 1.0 for k in ("recall", "precision"))
    scale_modes = {r["mode"] for r in lines if r["benchmark"] == "scale"}
    assert scale_modes == {"moped k=4", "moped k=30", "moped k=90", "simple", "posesec", "brute"}
    assert {r["detector"] for r in lines if r["benchmark"] == "zoom"} == {"sift", "orb", "akaze"}
    text = report.read_text()
    assert "cores" in text and "## Targets" in text
    for heading in ("Rotation benchmark", "Fig. 5", "Zoom benchmark", "Table I", "Table II", "Fig. 6", "Fig. 9"):
        assert heading in text
    for name in (p for plots in PLOTS.values() for p in plots):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({name})" in text
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved["results"]) == set(BENCHMARKS) and saved["machine"]["cores"] >= 1


def test_startup_benchmark_times_a_cold_then_a_warm_matching_process_and_writes_its_report(tmp_path):
    from bench.bench_startup import measure, write_report
    result = measure([3], repeats=1)
    assert [(r["models"], r["repeat"]) for r in result["rows"]] == [(3, 0)]
    assert all(r["cold_s"] > 0 and r["warm_s"] > 0 and r["features"] > 0 for r in result["rows"])
    text = write_report(result, tmp_path).read_text()
    assert "| 3 |" in text and (tmp_path / "startup.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_scaling_benchmark_attached_processes_get_work_and_its_table_has_the_four_configurations(tmp_path):
    from bench.bench_scaling import CONFIGS, measure, write_report
    result = measure(frames=6, warmup=4, window=4, data="demo", rounds=1)
    assert result["dropped"] == [] and result["exit_code"] == 0
    by = {r["label"][0]: r["by"] for r in result["runs"]}
    assert "ex2" in by["b"]["extraction"] and "ex2" in by["c"]["extraction"], by
    assert "ma2" in by["c"]["matching"] and "ma2" in by["d"]["matching"], by
    assert set(by["a"]["extraction"]) == {"extraction"} and set(by["a"]["matching"]) == {"matching"}, by
    text = write_report(result, tmp_path).read_text()
    rows = [line.split(" | ")[0] for line in text.splitlines() if line.startswith("| ") and "**" in line]
    assert rows == [f"| {label}" for label, *_ in CONFIGS]
    assert "Where the limit is" in text and (tmp_path / "scaling.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
