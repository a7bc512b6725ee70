"""Bad input, for real: stage processes and zenoh sessions on loopback, no mocks.

One graph run (``moped launch --source external`` on the demo's models plus one malformed model file): while
it runs, a client session publishes to every topic of common/wire/topics.py truncated msgpack, random bytes and a
well-formed message of an unknown schema version, and among the demo's frames it sends frames that are no
usable image (a corrupt JPEG, zero-byte files, raw pixels of the wrong shape, size, dtype or channels). The
good frames' detections must equal the in-process pipeline's, each bad frame must be reported dropped with
its reason, every fault must give exactly one stderr line (per process that reads the topic) naming the
topic or input and the fault, and no process may die. Then the launch-time inputs: camera files with missing
fields, dataflow files with an unknown key or a cycle, model files with bad arrays: one line each.
(Decoder fuzzing is in test_messages.py, model files one by one in test_models.py, dataflow validation in
test_dataflow.py.)
"""
from __future__ import annotations

import copy
import re
import shutil
import threading
import time
from collections import Counter
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest
import yaml
import zenoh

from bench.bench_soak import graph_processes
from common.detect.camera import Camera
from common.detect.clustering import Cluster
from common.detect.features import Features
from common.detect.matching import Matches
from common.detect.pipeline import Detection
from common.detect.pose import Hypothesis
from common.wire.messages import (Detections, EndOfStream, FeaturesMsg, Frame, FrameDropped, Hypotheses, MatchesMsg,
                             MessageError, Plan, SCHEMA_VERSION, Work, decode, encode)
from common.models.database import load_database, read_model, ModelError
from common.wire.topics import Topics
from launcher.cli import main
from launcher.demo import ensure_demo
from launcher.graph import DEFAULT_DATAFLOW
from stages.node import graph_info, session_config
from test_graph import Launch, assert_same, in_process

TOPICS = Topics()
rng = np.random.default_rng(7)
_A = rng.random((4, 2), dtype=np.float32)
# A well-formed message for each kind of topic (truncated, or sent with a schema version from the future).
SAMPLES = {
    "frames": Frame(900, "x.png", "png", b"\x89PNG\r\n\x1a\n" + bytes(40)),
    "input": Frame(900, "x.png", "png", b"\x89PNG\r\n\x1a\n" + bytes(40)),
    "features": FeaturesMsg(900, "x.png", Features(_A, np.zeros((4, 128), np.uint8))),
    "matches": MatchesMsg(900, "x.png", Matches(np.arange(4, dtype=np.int32), np.arange(4, dtype=np.int64),
                                                np.zeros(4, np.int32), _A, rng.random((4, 3), dtype=np.float32)),
                          Features(_A, np.zeros((4, 128), np.uint8))),
    "plan": Plan(900, "coarse", [0], {"coarse.0": [0]}),
    "work": Work(900, "coarse", 0, "coarse.0", np.eye(3), {"iterations": 10}, 0,
                 [Cluster(0, 0, np.arange(4, dtype=np.int64), _A, rng.random((4, 3), dtype=np.float32))]),
    "hypotheses": Hypotheses(900, "coarse", "coarse.0", [0], [[Hypothesis(0, np.zeros(3), np.ones(3),
                                                                          np.arange(4, dtype=np.int64))]]),
    "detections": Detections(900, "x.png", [Detection("card11", np.zeros(3), np.ones(3), 1.0, 9)]),
    "control": FrameDropped(900, "x.png", "test", "a sample"),
    "end": EndOfStream(900),
}


def graph_topics() -> dict[str, list[str]]:
    """Every data topic of the shipped graph (all of common/wire/topics.py but the liveliness tokens) -> the
    processes that decode what arrives on it and so must log each undecodable message once."""
    flow = yaml.safe_load(DEFAULT_DATAFLOW.read_text())
    replicas = {n["id"]: n.get("replicas", 1) for n in flow["nodes"]}
    workers = {p: [p if replicas[p] == 1 else f"{p}.{r}" for r in range(replicas[p])] for p in ("coarse", "fine")}
    readers = {TOPICS.ingress: ["source"], TOPICS.frames("extraction"): ["extraction", "filtering"],
               TOPICS.features("matching"): ["matching"],
               TOPICS.matches: ["clustering", "merging", "filtering"],
               TOPICS.plan("coarse"): ["merging"], TOPICS.plan("fine"): ["filtering"],
               TOPICS.hypotheses("coarse"): ["merging"], TOPICS.hypotheses("fine"): ["filtering"],
               TOPICS.detections: ["sink"], TOPICS.end: ["sink"], TOPICS.dropped: ["sink"],
               TOPICS.printed: ["launcher"]}
    for p, ids in workers.items():
        readers.update({TOPICS.work(p, w): [w] for w in ids})
    # Any other topic the Topics class names (e.g. control topics added later): read by processes not in
    # this table; those are checked for one line per fault at most, and for not dying.
    for name in dir(Topics):
        value = getattr(TOPICS, name) if isinstance(getattr(Topics, name), property) else None
        if isinstance(value, str) and "*" not in value and not value.startswith(TOPICS.alive("")):
            readers.setdefault(value, None)
    return readers


def sample_for(topic: str):
    part = topic[len(TOPICS.prefix):].split("/")[0]
    return SAMPLES["end" if topic == TOPICS.end else part if part in SAMPLES else "control"]


def faults_for(topic: str) -> list[tuple[str, bytes]]:
    """(what, payload): truncated msgpack, random bytes, a well-formed message of an unknown schema version."""
    good = encode(sample_for(topic))
    body = msgpack.unpackb(good)
    body["v"] = SCHEMA_VERSION + 1
    return [("truncated msgpack", good[:len(good) // 2]), ("random bytes", rng.bytes(48)),
            ("unknown schema version", msgpack.packb(body, use_bin_type=True))]


def bad_frames(demo_png: bytes) -> list[tuple[Frame, str]]:
    """Frames that are no usable image, and a word of the fault their drop reason must name."""
    return [
        (Frame(0, "corrupt.jpg", "jpeg", b"\xff\xd8\xff\xe0 this is not really a jpeg"), "not a decodable image"),
        (Frame(0, "half.png", "png", demo_png[:len(demo_png) // 2]), "not a decodable image"),
        (Frame(0, "empty.jpg", "jpeg", b""), "empty file"),
        (Frame(0, "empty.raw", "raw", b"", [0, 0]), "positive integers"),
        (Frame(0, "short.raw", "raw", bytes(1000), [480, 640, 3]), "do not fill shape"),
        (Frame(0, "flat.raw", "raw", bytes(640 * 480 * 3), [640 * 480 * 3]), "not (height, width"),
        (Frame(0, "fivechannel.raw", "raw", bytes(4 * 4 * 5), [4, 4, 5]), "expected 1, 3 or 4 channels"),
        (Frame(0, "words.raw", "raw", bytes(16), ["4", "4"]), "positive integers"),
        (Frame(0, "float.raw", "raw", bytes(4 * 4 * 4), [4, 4], "float32"), "float32"),
    ]


def stage_lines(stderr: list[str]) -> list[tuple[str, str]]:
    """(process, text) of every stderr record: ``moped[node]: text`` from a stage, ``moped: text`` from the
    launcher. Records are split where one begins, not only at newlines (a safeguard: the processes share
    one pipe, and each writes a line in one call)."""
    out = []
    for record in re.split(r"(?=moped(?:\[[^\]\s]+\])?: )", "".join(stderr)):
        record = record.strip()
        if not record:
            continue
        m = re.match(r"^moped(?:\[([^\]]+)\])?: (.*)$", record, re.S)
        out.append((m.group(1) or "launcher", m.group(2)) if m else ("?", record))
    return out


def test_garbage_on_every_topic_and_bad_frames_give_one_line_each_and_the_graph_keeps_running(tmp_path):
    demo = ensure_demo()
    models = tmp_path / "models"
    shutil.copytree(demo.models, models)
    np.savez(models / "nan.moped.npz", format_version=np.int32(1), name=np.array("nan"),
             points=np.full((3, 3), np.nan, np.float32), descriptors=np.zeros((3, 128), np.uint8),
             bbox=np.zeros((2, 3), np.float32))
    _, model_errors = load_database(models)
    assert len(model_errors) == 1 and "nan.moped.npz" in model_errors[0] and "finite" in model_errors[0]

    images = sorted(demo.images.iterdir())
    pngs = [p.read_bytes() for p in images]
    raw0 = cv2.imread(str(images[0]))
    good = [(p.name, Frame(0, str(p), "png", data)) for p, data in zip(images, pngs)]
    good.insert(4, ("raw pixels of " + images[0].name, Frame(0, "raw:" + images[0].name, "raw", raw0.tobytes(),
                                                             list(raw0.shape))))
    bad = bad_frames(pngs[0])
    # frame ids in order: four good frames, the bad ones, the raw good one and four more good ones
    plan = [("good", f) for _, f in good[:4]] + [("bad", f) for f, _ in bad] + [("good", f) for _, f in good[4:]]
    for frame_id, (_, frame) in enumerate(plan):
        frame.frame_id = frame_id
    readers = graph_topics()

    launch = Launch("--source", "external", "--models", str(models), "--intrinsics", "700,700,320,240")
    endpoint = launch.wait_ready()
    session = zenoh.open(session_config("client", connect=[endpoint]))
    graph = graph_info(session)  # good messages carry the graph's run id and database hash
    finished: dict[int, object] = {}
    cond = threading.Condition()

    def on_result(sample):
        try:
            msg = decode(sample.payload.to_bytes(), str(sample.key_expr))
        except MessageError:
            return
        with cond:
            if isinstance(msg, (Detections, FrameDropped)) and 0 <= msg.frame_id < len(plan):
                finished.setdefault(msg.frame_id, msg)
                cond.notify_all()

    publishers = {}

    def put(topic: str, payload: bytes) -> None:
        if topic not in publishers:
            publishers[topic] = session.declare_publisher(topic, congestion_control=zenoh.CongestionControl.BLOCK,
                                                          reliability=zenoh.Reliability.RELIABLE)
            until = time.time() + 10
            while readers.get(topic) and not publishers[topic].matching_status.matching and time.time() < until:
                time.sleep(0.02)
        publishers[topic].put(payload)

    def send_frames(frames):
        for frame in frames:
            with cond:
                assert cond.wait_for(lambda: frame.frame_id - len(finished) < 4, 60), "graph stalled"
            put(TOPICS.ingress, encode(frame, graph.run_id, graph.database_hash))

    try:
        session.declare_subscriber(TOPICS.detections, on_result)
        session.declare_subscriber(TOPICS.dropped, on_result)
        pids = graph_processes(launch.proc.pid)
        send_frames([f for _, f in plan[:4]])
        faults = {topic: faults_for(topic) for topic in readers}  # while the first frames are in flight
        for topic, cases in faults.items():
            for _, payload in cases:
                put(topic, payload)
        send_frames([f for _, f in plan[4:]])
        with cond:
            assert cond.wait_for(lambda: len(finished) == len(plan), 120), (sorted(finished), "".join(launch.stderr))
        time.sleep(0.5)  # the last garbage is logged by now (it was sent before the last frames)
        gone = [name for name, pid in pids.items() if not Path(f"/proc/{pid}").exists()]
        assert not gone, f"died: {gone}\n" + "".join(launch.stderr)
        put(TOPICS.end, encode(EndOfStream(len(plan)), graph.run_id, graph.database_hash))
        results = launch.results()
    finally:
        session.close()
        if launch.proc.poll() is None:
            launch.proc.kill()

    # The good frames: exactly the in-process pipeline's detections (the malformed model left out).
    camera = Camera(700.0, 700.0, 320.0, 240.0)
    reference = in_process(models, camera, images)
    assert [r["image"] for r in results] == [f.name for kind, f in plan if kind == "good"]
    assert_same(results, reference[:4] + reference[:1] + reference[4:])
    assert all(len(r["objects"]) == 3 for r in results)

    # Each bad frame: dropped by extraction, the reason naming the frame and the fault.
    expected = Counter()
    for frame, fault in bad:
        msg = finished[frame.frame_id]
        assert isinstance(msg, FrameDropped) and msg.stage == "extraction", msg
        assert msg.reason.startswith(f"{frame.name}: ") and fault in msg.reason and "\n" not in msg.reason, msg
        expected[("extraction", f"frame {frame.frame_id}: {msg.reason}")] += 1
        expected[("sink", f"frame {frame.frame_id} ({frame.name}) dropped by extraction: {msg.reason}")] += 1
    # The malformed model: one line, from the launcher, which loads the database once for the run.
    expected[("launcher", model_errors[0])] += 1
    # Each fault on a topic: one line per process that reads the topic, naming the topic and the fault.
    unlisted = Counter()
    for topic, cases in faults.items():
        for what, payload in cases:
            with pytest.raises(MessageError) as info:
                decode(payload, topic)
            text = str(info.value)
            assert text.startswith(f"topic {topic}: ") and "\n" not in text
            if what == "unknown schema version":
                assert f"schema version {SCHEMA_VERSION + 1}, this build reads {SCHEMA_VERSION}" in text
            for process in readers[topic] or []:
                expected[(process, f"dropped a message: {text}")] += 1
            if readers[topic] is None:
                unlisted[text] += 1

    lines = stage_lines(launch.stderr)
    got = Counter(lines)
    info = {("launcher", t) for p, t in lines if p == "launcher" and t.startswith(("graph listening on", "graph ready"))}
    missing = expected - got
    extra = [(p, t) for p, t in got.elements() if (p, t) not in expected and (p, t) not in info]
    # Topics only other processes read (not in the table above): at most one line per fault and process.
    extra = [(p, t) for p, t in extra if not any(t.endswith(u) and got[(p, t)] <= unlisted[u] for u in unlisted)]
    assert not missing, f"missing lines: {sorted(missing)}\nstderr:\n" + "".join(launch.stderr)
    assert not extra, f"lines not accounted for (a fault logged twice, a traceback, a stage that died?): {extra}"
    print(f"bad inputs in the graph run: {sum(len(c) for c in faults.values())} messages on {len(faults)} topics, "
          f"{len(bad)} bad frames, 1 malformed model file")


# Launch-time inputs: each refused with one line naming the file and the field, before any process starts.

CAMERA_FILES = {
    "nomatrix.yaml": ("image_width: 640\nimage_height: 480\ndistortion_model: plumb_bob\n",
                      "missing field camera_matrix.data"),
    "nodata.yaml": ("camera_matrix: {rows: 3, cols: 3}\n", "missing field camera_matrix.data"),
    "eight.yaml": ("camera_matrix: {rows: 3, cols: 3, data: [700, 0, 320, 0, 700, 240, 0, 0]}\n",
                   "camera_matrix.data has 8 numbers, expected 9"),
    "nodist.yaml": ("camera_matrix: {rows: 3, cols: 3, data: [700, 0, 320, 0, 700, 240, 0, 0, 1]}\n"
                    "distortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5}\n",
                    "missing field distortion_coefficients.data"),
    "empty.yaml": ("", "expected a camera_info mapping"),
    "words.yaml": ("camera_matrix: {data: [a, 0, 320, 0, 700, 240, 0, 0, 1]}\n", "non-numeric"),
}


def one_error_line(capsys, argv) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("moped: error: "), (argv, err)
    return err[0]


@pytest.mark.parametrize("name", sorted(CAMERA_FILES))
def test_camera_file_with_missing_fields_is_named_by_launch_and_detect(tmp_path, capsys, name):
    text, fault = CAMERA_FILES[name]
    camera = tmp_path / name
    camera.write_text(text)
    demo = ensure_demo()
    image = str(sorted(demo.images.iterdir())[0])
    flow = yaml.safe_load(DEFAULT_DATAFLOW.read_text())
    flow["camera"] = str(camera)
    (tmp_path / "flow.yaml").write_text(yaml.safe_dump(flow))
    for argv in (["detect", "--models", str(demo.models), "--camera", str(camera), image],
                 ["launch", "--models", str(demo.models), "--camera", str(camera), "--source", f"images:{image}"],
                 ["launch", str(tmp_path / "flow.yaml"), "--models", str(demo.models), "--source", f"images:{image}"]):
        line = one_error_line(capsys, argv)
        assert str(camera) in line and fault in line, (argv, line)


def node(doc, node_id):
    return next(n for n in doc["nodes"] if n["id"] == node_id)


@pytest.mark.parametrize("edit, fault", [
    (lambda d: d.update(colour="red"), "unknown key 'colour'"),
    (lambda d: node(d, "coarse").update(replica=3), "nodes[4] (coarse): unknown key 'replica'"),
    (lambda d: node(d, "extraction")["inputs"].update(loop="matching/matches"), "cycle"),
    (lambda d: d["config"].update({"matching.kk": 3}), "matching.kk"),
], ids=["unknown-key", "unknown-node-key", "cycle", "unknown-config-key"])
def test_dataflow_with_an_unknown_key_or_a_cycle_is_refused_by_launch_in_one_line(tmp_path, capsys, edit, fault):
    doc = yaml.safe_load(DEFAULT_DATAFLOW.read_text())
    edit(doc)
    flow = tmp_path / "flow.yaml"
    flow.write_text(yaml.safe_dump(copy.deepcopy(doc)))
    demo = ensure_demo()
    line = one_error_line(capsys, ["launch", str(flow), "--models", str(demo.models), "--intrinsics",
                                   "700,700,320,240", "--source", f"images:{demo.images}"])
    assert str(flow) in line and fault in line, line


@pytest.mark.parametrize("points, fault", [
    (np.full((3, 3), np.inf, np.float32), "finite"),
    (np.zeros((6, 2), np.float32), "(N, 3)"),  # 12 numbers, which reshape to 4 points without the check
    (np.array(["a", "b", "c"]), "(N, 3)"),
])
def test_native_model_with_bad_points_is_named_and_the_others_still_load(tmp_path, points, fault):
    np.savez(tmp_path / "bad.moped.npz", format_version=np.int32(1), name=np.array("bad"), points=points,
             descriptors=np.zeros((4 if len(points) == 6 else 3, 128), np.uint8), bbox=np.zeros((2, 3), np.float32))
    shutil.copytree(ensure_demo().models, tmp_path, dirs_exist_ok=True)
    with pytest.raises(ModelError, match=re.escape(fault)):
        read_model(tmp_path / "bad.moped.npz")
    db, errors = load_database(tmp_path)
    assert len(db.models) == 3 and len(errors) == 1 and "bad.moped.npz" in errors[0] and "\n" not in errors[0]


def test_work_whose_cluster_prior_is_not_a_pose_is_refused_in_one_line_naming_the_cluster():
    from stages.worker import check_work
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    points = np.zeros((5, 2), np.float32), np.zeros((5, 3), np.float32)
    good = Cluster(3, 0, np.arange(5), *points, np.zeros((1, 6)))
    assert check_work(Work(1, "fine", 1, "fine.0", K, {}, 0, [good])).iterations > 0
    for prior in (np.zeros((1, 5)), np.full((1, 6), np.nan), np.zeros((2, 6))):
        bad = Cluster(3, 0, np.arange(5), *points, prior)
        with pytest.raises(ValueError, match=r"^cluster 3: prior pose \(\d, \d\) is not \(0, 6\) or a finite \(1, 6\)$"):
            check_work(Work(1, "fine", 1, "fine.0", K, {}, 0, [bad]))
