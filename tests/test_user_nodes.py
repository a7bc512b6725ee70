"""Nodes of your own (dora-style): dataflow.yaml wires them, the launcher runs, restarts and stops them.

Parsing and topic resolution on their own; then one real graph (real zenoh on loopback, real processes) with
the example node stages/examples/nearest_object.py and a node that crashes once, whose outputs a client
of the test's own router hears.
"""
import copy
import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh

from common.wire.messages import UserData, decode
from launcher.dataflow import DataflowError, load_dataflow, parse_dataflow
from launcher.demo import ensure_demo
from launcher.graph import DEFAULT_DATAFLOW, free_endpoint, user_node_command
from stages.node import NodeSpec, session_config
from stages.user_node import CONFIG_ENV, InputInbox

ROOT = Path(__file__).resolve().parents[1]
DEMO_CAMERA = ("--intrinsics", "700,700,320,240")
EXAMPLE = ROOT / "stages" / "examples" / "nearest_object.py"
NEAREST = {"id": "nearest", "path": "nearest.py", "args": "--max-distance 100",
           "inputs": {"detections": {"source": "filtering/detections", "queue_size": 16}}, "outputs": ["nearest"]}


@pytest.fixture
def doc():
    return yaml.safe_load(DEFAULT_DATAFLOW.read_text())


def with_nodes(doc, *nodes):
    out = copy.deepcopy(doc)
    out["nodes"].extend(copy.deepcopy(list(nodes)))
    return out


def parse(doc, folder):
    return parse_dataflow(doc, "flow.yaml", folder)


def test_a_node_of_your_own_is_parsed_with_its_path_args_env_and_long_inputs(doc, tmp_path):
    (tmp_path / "nearest.py").write_text("")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "log.py").write_text("")
    logger = {"id": "log-1", "path": "sub/log.py", "args": ["a b", "--c"], "env": {"LEVEL": "3"},
              "inputs": {"near": "nearest/nearest", "dets": {"source": "filtering/detections"}}}
    flow = parse(with_nodes(doc, NEAREST, logger), tmp_path)
    near, log = flow.nodes[-2:]
    assert near.path == str(tmp_path / "nearest.py") and near.args == ["--max-distance", "100"]
    assert near.inputs == {"detections": "filtering/detections"} and near.input_queues == {"detections": 16}
    assert log.path == str(tmp_path / "sub" / "log.py") and log.args == ["a b", "--c"] and log.env == {"LEVEL": "3"}
    assert log.inputs == {"near": "nearest/nearest", "dets": "filtering/detections"} and log.input_queues == {}
    assert flow.folder == str(tmp_path) and [n.id for n in flow.user_nodes()] == ["nearest", "log-1"]
    # the long form for a stage's input, without a queue_size, is the short form
    doc["nodes"][2]["inputs"] = {"features": {"source": "extraction/features"}}
    assert parse(doc, tmp_path).node("matching").inputs == {"features": "extraction/features"}


def test_topics_follow_from_the_outputs_read(doc, tmp_path):
    (tmp_path / "nearest.py").write_text("")
    logger = {"id": "logger", "path": "nearest.py",
              "inputs": {"near": "nearest/nearest", "frames": "source/frames", "features": "extraction/features",
                         "matches": "matching/matches", "coarse": "clustering/clusters",
                         "coarse_h": "coarse/hypotheses", "fine": "merging/clusters", "fine_h": "fine/hypotheses",
                         "detections": "filtering/detections"}}
    doc["zenoh"]["prefix"] = "robot1/"
    flow = parse(with_nodes(doc, NEAREST, logger), tmp_path)
    assert flow.input_topics(flow.nodes[-1]) == {
        "near": "robot1/nodes/nearest/nearest", "frames": "robot1/frames/*", "features": "robot1/features/*",
        "matches": "robot1/matches", "coarse": "robot1/plan/coarse", "coarse_h": "robot1/hypotheses/coarse",
        "fine": "robot1/plan/fine", "fine_h": "robot1/hypotheses/fine", "detections": "robot1/detections"}
    assert flow.output_topics(flow.nodes[-2]) == {"nearest": "robot1/nodes/nearest/nearest"}
    assert flow.topic("filtering/detections") == "robot1/detections"
    # the stages' own wiring resolves to the topics they use
    assert flow.input_topics(flow.node("merging")) == {"matches": "robot1/matches",
                                                        "hypotheses": "robot1/hypotheses/coarse"}


@pytest.mark.parametrize("node, message", [
    ({**NEAREST, "replicas": 2}, r"nodes\[9\] \(nearest\): unknown key 'replicas'"),
    ({**NEAREST, "inputs": {"detections": {"source": "filtering/detections", "queue": 3}}},
     r"\(nearest\): inputs.detections: unknown key 'queue' \(allowed: queue_size, source\)"),
    ({**NEAREST, "inputs": {"detections": {"queue_size": 3}}}, "inputs.detections: 'source' must be"),
    ({**NEAREST, "inputs": {"detections": {"source": "filtering/detections", "queue_size": 0}}},
     "'queue_size' must be a positive integer"),
    ({**NEAREST, "inputs": {"detections": "filtering/nearest"}},
     "nearest.inputs.detections: 'filtering/nearest' is produced by no node"),
    ({**NEAREST, "inputs": {"self": "nearest/farthest"}}, "'nearest/farthest' is produced by no node"),
    ({**NEAREST, "inputs": {"self": "nearest/nearest"}}, "cycle nearest -> nearest"),
    ({**NEAREST, "path": "missing.py"}, "'path' 'missing.py' is not a file"),
    ({**NEAREST, "id": "near/est"}, "letters, digits, _ and - only"),
    ({**NEAREST, "outputs": ["a*"]}, r"output 'a\*': a name of letters"),
    ({**NEAREST, "args": 3}, "'args' must be a list of strings or a string"),
    ({**NEAREST, "args": "'unclosed"}, "'args': No closing quotation"),
    ({**NEAREST, "env": {"N": 3}}, "'env' must be a mapping of names to strings"),
    ({"id": "nearest", "inputs": {"d": "filtering/detections"}, "args": ["x"]},
     r"'args' is for a node of your own, which needs a 'path'"),
])
def test_bad_nodes_of_your_own_are_refused_in_one_line(doc, tmp_path, node, message):
    (tmp_path / "nearest.py").write_text("")
    with pytest.raises(DataflowError, match=message) as info:
        parse(with_nodes(doc, node), tmp_path)
    assert "\n" not in str(info.value) and str(info.value).startswith("flow.yaml")


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["nodes"][2]["inputs"].update(features={"source": "extraction/features", "queue_size": 2}),
     r"\(matching\): inputs.features: 'queue_size' is for the inputs of a node of your own"),
    (lambda d: d["nodes"][2]["inputs"].update(features={"source": "extraction/features", "size": 2}),
     "inputs.features: unknown key 'size'"),
    (lambda d: d["nodes"][8]["inputs"].update(near="nearest/nearest"),
     "sink.inputs.near: the sink stage reads only detections"),
    (lambda d: d["nodes"][2]["outputs"].append("extra"),
     "matching.outputs: the matching stage publishes only matches, not 'extra'"),
    (lambda d: d["nodes"][8]["inputs"].update(detections="nearest/nearest"),
     "sink.inputs.detections must come from the filtering stage"),
])
def test_stages_still_take_only_their_own_wiring(doc, tmp_path, edit, message):
    (tmp_path / "nearest.py").write_text("")
    bad = with_nodes(doc, NEAREST)
    edit(bad)
    with pytest.raises(DataflowError, match=message):
        parse(bad, tmp_path)


def test_the_launcher_runs_a_node_as_python_path_args_in_the_dataflow_folder():
    spec = NodeSpec(node="nearest", stage="user", endpoint="tcp/127.0.0.1:7450", prefix="moped/", queue_size=4,
                    credentials="/abs/graph.credentials", run="r1", database="d1",
                    options={"path": "/flows/nearest.py", "args": ["--max-distance", "2"], "env": {"LEVEL": "3"},
                             "cwd": "/flows", "inputs": {"detections": "moped/detections"},
                             "outputs": {"nearest": "moped/nodes/nearest/nearest"}, "queue_sizes": {"detections": 16}})
    cmd, cwd, env = user_node_command(spec)
    assert cmd == [sys.executable, "/flows/nearest.py", "--max-distance", "2"] and cwd == "/flows"
    assert env["LEVEL"] == "3" and env["PYTHONPATH"].split(":")[0] == str(ROOT)
    assert json.loads(env[CONFIG_ENV]) == {
        "endpoint": "tcp/127.0.0.1:7450", "prefix": "moped/", "run": "r1", "database": "d1",
        "credentials": "/abs/graph.credentials", "node": "nearest", "inputs": {"detections": "moped/detections"},
        "outputs": {"nearest": "moped/nodes/nearest/nearest"}, "queue_size": 4, "queue_sizes": {"detections": 16},
        "queue_policy": "backpressure"}


def test_each_input_is_bounded_by_its_own_queue_size():
    inbox = InputInbox({"a": 2, "b": 1}, "drop-oldest", threading.Event())
    for i in range(4):
        inbox.put(("t", b"a%d" % i, "a"), 2)
    inbox.put(("t", b"b0", "b"), 2)
    inbox.put(("t", b"b1", "b"), 2)
    assert [inbox.get(0)[1] for _ in range(3)] == [b"a2", b"a3", b"b1"] and inbox.get(0) is None
    assert inbox.dropped == 3


CRASHY = '''\
import json, os
from pathlib import Path
from stages.user_node import Node

node = Node()
mark = Path(os.environ["CRASH_MARK"])  # relative: in the dataflow file's folder
print("crashy started", flush=True)
restarted = mark.exists()
for event in node:
    if event.type == "INPUT" and not restarted:  # the first frame: crash
        mark.write_text(type(event.value).__name__)
        os._exit(3)
    if event.type == "INPUT" and event.input_id == "near":  # restarted: one value, then done (exit code 0)
        Path("near.json").write_text(json.dumps(event.value))
        break
'''


def nearest_of(line):
    objects = sorted(line["objects"], key=lambda o: float(np.linalg.norm(o["t"])))
    return (objects[0]["model"], float(np.linalg.norm(objects[0]["t"]))) if objects else (None, None)


def test_the_example_node_hears_every_frame_and_a_crashed_node_is_restarted(tmp_path):
    demo = ensure_demo()
    images = tmp_path / "images"  # the demo's frames three times over: the run outlasts the restart
    images.mkdir()
    for r in range(3):
        for frame in sorted(demo.images.iterdir()):
            (images / f"{r}_{frame.name}").symlink_to(frame)
    shutil.copy(EXAMPLE, tmp_path / "nearest.py")
    (tmp_path / "crashy.py").write_text(CRASHY)
    crashy = {"id": "crashy", "path": "crashy.py", "env": {"CRASH_MARK": "crashed"},
              "inputs": {"frames": "source/frames", "near": "nearest/nearest"}}
    flow = tmp_path / "flow.yaml"
    flow.write_text(yaml.safe_dump(with_nodes(yaml.safe_load(DEFAULT_DATAFLOW.read_text()), NEAREST, crashy)))
    assert [n.id for n in load_dataflow(flow).user_nodes()] == ["nearest", "crashy"]
    endpoint = free_endpoint("tcp/127.0.0.1:0")
    router = zenoh.open(session_config("router", listen=[endpoint]))  # the test's client is there first
    heard, live = [], threading.Event()
    try:
        router.declare_subscriber("moped/nodes/nearest/nearest", lambda s: heard.append(
            decode(s.payload.to_bytes(), str(s.key_expr), UserData)))
        router.liveliness().declare_subscriber("moped/alive/**", lambda s: str(s.key_expr).endswith("/nearest")
                                               and live.set())
        launch = subprocess.Popen([sys.executable, "-m", "launcher.cli", "launch", str(flow), "--connect", endpoint,
                                   "--json", "--models", str(demo.models), *DEMO_CAMERA, "--source", f"images:{images}"],
                                  cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert live.wait(60), "the nearest node never announced itself"
        router.put("moped/detections", b"\x93not a message")  # subscribed before its token: it hears this
        out, err = launch.communicate(timeout=120)
    finally:
        router.close()
    assert launch.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]  # the nodes' prints went to stderr
    assert len(lines) == 24 and all(line["objects"] for line in lines)
    published = {msg.value["image"]: msg for msg in heard}
    assert sorted(published) == sorted(line["image"] for line in lines) and len(heard) == 24
    for line in lines:
        msg = published[line["image"]]
        model, distance = nearest_of(line)
        assert msg.value["model"] == model and msg.value["distance"] == pytest.approx(distance, abs=1e-12)
        assert msg.frame_id == msg.value["frame_id"]
    # the crashy node crashed on its first frame, was restarted once, read the nearest node's output as plain
    # data and finished by itself (exit code 0: not restarted)
    assert (tmp_path / "crashed").read_text() == "Frame"
    assert "moped: stage crashy died (exit code 3); restart 1 in 0.5 s" in err
    assert "restart 2" not in err and err.count("crashy started") == 2
    assert set(json.loads((tmp_path / "near.json").read_text())) == {"frame_id", "image", "model", "distance"}
    assert "moped[nearest]: input detections: dropped a message: topic moped/detections: not msgpack" in err
