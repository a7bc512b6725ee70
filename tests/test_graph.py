"""The zenoh graph, for real: stage processes and zenoh sessions on loopback, no mocks.

The graph must give the same detections as the in-process pipeline (same functions, same seed), accept a
worker attached at run time, survive garbage on a topic, and leave no process behind on Ctrl-C.
"""
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import yaml
import zenoh

from common.detect.camera import load_camera
from common.detect.features import read_image
from common.detect.geometry import quaternion_to_matrix
from common.models.database import load_database
from common.detect.pipeline import Detector
from launcher.demo import ensure_demo
from launcher.graph import free_endpoint
from real_data import CAMERA, IMAGES, MODELS, needs_real_data
from stages.node import graph_info, session_config

ROOT = Path(__file__).resolve().parents[1]


class Launch:
    """``moped launch`` in a subprocess; ``endpoint`` is read from its stderr once the graph listens.
    A launch still running when its test ends is stopped (``stop_all``, from conftest)."""

    started: list["Launch"] = []

    def __init__(self, *args):
        Launch.started.append(self)
        self.proc = subprocess.Popen([sys.executable, "-m", "launcher.cli", "launch", "--listen", "tcp/127.0.0.1:0",
                                      "--json", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        self.stderr: list[str] = []
        self.endpoint = None
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read_stderr, daemon=True)
        self._reader.start()

    def _read_stderr(self):
        for line in self.proc.stderr:
            self.stderr.append(line)
            if "graph listening on " in line:
                self.endpoint = line.split("graph listening on ")[1].split()[0]
                self._ready.set()

    @classmethod
    def stop_all(cls):
        for launch in cls.started:
            if launch.proc.poll() is None:
                launch.proc.terminate()
                try:
                    launch.proc.wait(15)
                except subprocess.TimeoutExpired:
                    launch.proc.kill()
        cls.started.clear()

    def wait_listening(self, timeout=60):
        assert self._ready.wait(timeout), "".join(self.stderr)
        return self.endpoint

    def wait_ready(self, timeout=120):
        """The endpoint, once an external-source graph says every stage is up ("graph ready"): frames sent
        before then can reach a stage whose next stage is still loading (e.g. building its search index)."""
        endpoint = self.wait_listening(timeout)
        deadline = time.time() + timeout
        while not any("graph ready" in line for line in self.stderr):
            assert time.time() < deadline and self.proc.poll() is None, "".join(self.stderr)
            time.sleep(0.05)
        return endpoint

    def results(self, timeout=300):
        out = self.proc.stdout.read()
        self.proc.wait(timeout)
        self._reader.join(10)
        assert self.proc.returncode == 0, "".join(self.stderr)
        return [json.loads(line) for line in out.splitlines()]


def wait_for_tokens(session, names, timeout=60):
    """Block until the liveliness tokens of the named nodes of the running graph (its run) are up."""
    seen = set()
    run = graph_info(session).run_id
    session.liveliness().declare_subscriber(f"moped/alive/{run}/**", lambda s: seen.add(str(s.key_expr)),
                                            history=True)
    deadline = time.time() + timeout
    while not all(f"moped/alive/{run}/{n}" in seen for n in names):
        assert time.time() < deadline, f"not live: {names}, seen {sorted(seen)}"
        time.sleep(0.05)


REFERENCE: dict = {}  # the in-process detections already made in this test run, by what they depend on


def files_state(path) -> tuple:
    """What a file, or a folder's files, are now (names, sizes, modification times)."""
    path = Path(path)
    files = sorted(path.rglob("*")) if path.is_dir() else [path]
    return tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files if f.is_file())


def in_process(models, camera, images, seed=0):
    """The in-process detections of image files. Each file is detected once in a test run, however many
    names link to it and however many tests compare with it, as long as it and the models are unchanged:
    detection keeps no state from frame to frame (``test_soak`` asserts it)."""
    given = (files_state(models), repr(camera), seed)
    keys = [given + files_state(Path(p).resolve()) for p in images]
    todo = list(dict.fromkeys(k for k in keys if k not in REFERENCE))
    if todo:
        REFERENCE.update(zip(todo, in_process_images(models, camera, [read_image(k[-1][0]) for k in todo], seed)))
    return [REFERENCE[k] for k in keys]


def in_process_images(models, camera, images, seed=0):
    db, _ = load_database(models)
    detector = Detector(db, camera, __import__("common.detect.config", fromlist=["DetectorConfig"]).DetectorConfig(seed=seed))
    return [detector.detect(image).objects for image in images]


def assert_same(graph_results, reference):
    assert len(graph_results) == len(reference)
    for got, want in zip(graph_results, reference):
        assert [o["model"] for o in got["objects"]] == [o.model for o in want]
        for g, w in zip(got["objects"], want):
            np.testing.assert_allclose(g["t"], w.tvec, atol=1e-6)
            np.testing.assert_allclose(quaternion_to_matrix(g["q"]), quaternion_to_matrix(w.quaternion), atol=1e-6)
            assert g["inliers"] == w.inliers and abs(g["score"] - w.score) < 1e-6


def test_default_launch_runs_the_embedded_demo_like_the_in_process_pipeline_and_names_who_ran_each_stage():
    demo = ensure_demo()
    results = Launch().results()
    frames = sorted(demo.images.iterdir())
    assert [r["image"] for r in results] == [str(p) for p in frames]
    assert all(len(r["objects"]) == 3 for r in results)
    assert_same(results, in_process(demo.models, demo.camera, frames))
    # Which process ran each stage: the shipped graph's nodes, two coarse workers sharing the clusters.
    assert all({k: v for k, v in r["by"].items() if k not in ("coarse", "fine")} == {
        "extraction": "extraction", "matching": "matching", "clustering": "clustering", "merging": "merging",
        "filtering": "filtering"} for r in results)
    assert {w for r in results for w in r["by"]["coarse"]} == {"coarse.0", "coarse.1"}
    assert all(r["by"]["fine"] == ["fine"] for r in results)


@needs_real_data
def test_real_frames_through_the_graph_equal_in_process_with_an_attached_worker_and_garbage(tmp_path):
    # The six frames three times over, so that the run outlasts the attached worker's start.
    images = [tmp_path / f"{r}_{p.name}" for r in range(3) for p in sorted(IMAGES.glob("*.jpg"))]
    for link in images:
        link.symlink_to(IMAGES / link.name[2:])
    launch = Launch("--models", str(MODELS), "--camera", str(CAMERA), "--seed", "3",
                    "--source", f"images:{tmp_path}")
    endpoint = launch.wait_listening()
    seen_workers = set()
    session = zenoh.open(session_config("client", connect=[endpoint]))
    try:
        session.declare_subscriber("moped/hypotheses/**", lambda s: seen_workers.add(
            __import__("common.wire.messages", fromlist=["decode"]).decode(s.payload.to_bytes()).worker))
        worker = subprocess.Popen([sys.executable, "-m", "launcher.cli", "worker", "--connect", endpoint,
                                   "--id", "attached"], cwd=ROOT, stderr=subprocess.DEVNULL)
        wait_for_tokens(session, ["clustering", "merging", "filtering", "worker/coarse/attached"])
        session.put("moped/matches", b"\x93garbage that is not a message")
        results = launch.results()
    finally:
        session.close()
    worker.send_signal(signal.SIGTERM)
    worker.wait(10)
    assert_same(results, in_process(MODELS, load_camera(CAMERA), images, seed=3))
    assert "attached" in seen_workers and {"coarse.0", "coarse.1"} & seen_workers
    assert any("attached" in r["by"]["coarse"] + r["by"]["fine"] for r in results)  # the result lines say so
    garbage = [line for line in launch.stderr if "topic moped/matches" in line]
    assert garbage and all("not msgpack" in line or "not a message" in line for line in garbage)


def small_tilted_cards(tmp_path):
    """Three planar models (the builder's, with their faces) and a 1280x720 PNG of them 62-80 px wide, tilted
    15-55 degrees, whose keypoints leave two of them two-fold ambiguous: (models, images, camera, cards)."""
    import cv2
    from bench.scenes import Card, Nuisance, card_face, render
    from common.detect.camera import Camera
    from common.models.builders import build_planar_model
    from common.models.database import write_native_model
    camera, width, rng = Camera(1000.0, 1000.0, 640.0, 360.0, width=1280, height=720), 0.1, np.random.default_rng(3)
    models, images = tmp_path / "models", tmp_path / "images"
    images.mkdir()
    cards = []
    for i, seed in enumerate((7, 8, 9)):
        write_native_model(build_planar_model(card_face(seed), width, f"card{seed}"), models)
        z = camera.fx * width / rng.uniform(62, 80)
        u, v = 250 + 390 * i + rng.uniform(-50, 50), rng.uniform(200, 520)
        tvec = z * np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
        tilt, axis = np.radians(rng.uniform(15, 55)), rng.uniform(0, 2 * np.pi)
        rvec = tilt * np.array([np.cos(axis), np.sin(axis), 0.0]) + np.array([0.0, 0.0, rng.uniform(-0.5, 0.5)])
        cards.append(Card(seed, width, rvec, tvec, f"card{seed}", 1.0, 0.0, card_face(seed)))
    frame = render(cards, camera, 3, Nuisance(light=0.15, blur=0.8, noise=2.5, jpeg=90, occluders=0))
    cv2.imwrite(str(images / "cards.png"), frame.image)
    return models, images, camera, cards


def test_small_cards_left_two_poses_by_their_keypoints_are_decided_by_their_faces_alike_in_the_graph(tmp_path):
    """The fine pass hands on both poses of the ambiguous cards, the filtering stage decides them on the
    frame's pixels (it reads the frames the source sends): the graph reports what the in-process pipeline
    does, and the decided cards at their true poses."""
    from common.detect.clustering import cluster_matches
    from common.detect.features import extract_features, to_gray
    from common.detect.geometry import rotation_angle_deg, rvec_to_matrix
    from common.detect.matching import match_features
    from common.detect.merging import merge_clusters
    from common.detect.pose import estimate_poses
    models, images, camera, cards = small_tilted_cards(tmp_path)
    db, _ = load_database(models)
    detector, gray = Detector(db, camera), to_gray(read_image(images / "cards.png"))
    cfg, K = detector.config, camera.K
    matches = match_features(extract_features(gray, cfg.extraction, camera), detector.index)
    coarse = estimate_poses(cluster_matches(matches, cfg.clustering), K, cfg.coarse, cfg.seed, 0)
    fine = estimate_poses(merge_clusters(matches, coarse, K, cfg.merge), K, cfg.fine, cfg.seed, 1)
    ambiguous = {db.names[h.model] for h in fine if len(h.mirror)}
    assert len(ambiguous) >= 2
    reference = in_process(models, camera, [images / "cards.png"])
    truth = {c.model: c for c in cards}
    decided = [o for o in reference[0] if o.model in ambiguous]
    assert len(decided) >= 2 and all(
        rotation_angle_deg(rvec_to_matrix(o.rvec), rvec_to_matrix(truth[o.model].rvec)) < 3.0
        and np.linalg.norm(o.tvec - truth[o.model].tvec) < 0.02 for o in decided)
    launch = Launch("--models", str(models), "--intrinsics", "1000,1000,640,360", "--source", f"images:{images}")
    assert_same(launch.results(), reference)


def graph_processes(endpoint):
    """PIDs of processes whose command line names the graph's endpoint (the stages)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if endpoint.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


@needs_real_data
def test_ctrl_c_stops_every_process_and_exits_zero():
    launch = Launch("--models", str(MODELS), "--camera", str(CAMERA), "--source", f"images:{IMAGES}/*.jpg")
    endpoint = launch.wait_listening()
    deadline = time.time() + 60
    while len(graph_processes(endpoint)) < 9 and time.time() < deadline:
        time.sleep(0.2)
    assert len(graph_processes(endpoint)) >= 9
    time.sleep(1.0)
    launch.proc.send_signal(signal.SIGINT)
    launch.proc.communicate(timeout=30)
    assert launch.proc.returncode == 0
    time.sleep(0.5)
    assert graph_processes(endpoint) == []


def test_two_graphs_join_one_running_router_under_their_own_prefixes_and_each_equals_in_process(tmp_path):
    demo = ensure_demo()
    endpoint = free_endpoint("tcp/127.0.0.1:0")
    router = zenoh.open(session_config("router", listen=[endpoint]))  # another robot's router, say
    doc = yaml.safe_load((ROOT / "dataflow.yaml").read_text())
    doc.setdefault("zenoh", {})["prefix"] = "other/"
    (tmp_path / "other.yaml").write_text(yaml.safe_dump(doc))
    frames = sorted(demo.images.iterdir())
    try:
        runs = [subprocess.Popen([sys.executable, "-m", "launcher.cli", "launch", *flow, "--connect", endpoint,
                                  "--json", "--models", str(demo.models), "--intrinsics", "700,700,320,240",
                                  "--source", f"images:{demo.images}"], cwd=ROOT, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
                for flow in ([], [str(tmp_path / "other.yaml")])]
        outputs = [run.communicate(timeout=300) for run in runs]
    finally:
        router.close()
    reference = in_process(demo.models, demo.camera, frames)
    for run, (out, err) in zip(runs, outputs):
        assert run.returncode == 0, err
        assert f"graph joined the router at {endpoint}" in err
        assert "another graph" not in err, err  # the prefixes keep the two graphs' messages apart
        assert_same([json.loads(line) for line in out.splitlines()], reference)
