"""Access control on a running graph (real processes, zenoh on loopback): with a credentials file only its
users can join; a session without them cannot connect, so it can neither publish frames nor receive
results, while a logged-in client runs frames through the graph as usual."""
import subprocess
import sys
import threading

import pytest
import zenoh

from common.wire.access import AccessError, login, read_credentials
from common.wire.messages import Detections, EndOfStream, Frame, decode, encode
from launcher.demo import ensure_demo
from stages.node import graph_info, session_config
from test_graph import ROOT, Launch, assert_same, in_process
from test_reliability import put, put_frames


def credentials_file(path, text="robot:7f3a-graph-secret\noperator:op-secret\n"):
    path.write_text(text)
    path.chmod(0o600)
    return str(path)


def test_credentials_files_are_read_and_bad_ones_get_one_line(tmp_path):
    good = credentials_file(tmp_path / "good")
    assert read_credentials(good) == [("robot", "7f3a-graph-secret"), ("operator", "op-secret")]
    assert login(good) == ("robot", "7f3a-graph-secret") and login(good, "operator")[1] == "op-secret"
    for text, fault in (("", "no user:password line"), ("robot\n", "line 1: expected user:password"),
                        ("a:b\n:nouser\n", "line 2: expected user:password")):
        with pytest.raises(AccessError, match=fault):
            read_credentials(credentials_file(tmp_path / "bad", text))
    with pytest.raises(AccessError, match="no line for user 'nobody'"):
        login(good, "nobody")
    with pytest.raises(AccessError, match="cannot read"):
        read_credentials(tmp_path / "missing")


def test_only_configured_users_can_publish_frames_or_receive_results(tmp_path):
    demo = ensure_demo()
    secret = credentials_file(tmp_path / "graph.credentials")
    launch = Launch("--source", "external", "--credentials", secret, "--models", str(demo.models),
                    "--intrinsics", "700,700,320,240")
    endpoint = launch.wait_listening()
    wrong = credentials_file(tmp_path / "wrong", "robot:guessed\n")
    for creds in (None, wrong):  # a client that cannot log in has no session at all
        with pytest.raises(zenoh.ZError):
            zenoh.open(session_config("client", connect=[endpoint], credentials=creds)).close()
    # A peer opens on its own but is refused by the router: what it publishes goes nowhere, it hears nothing.
    intruder = zenoh.open(session_config("peer", connect=[endpoint]))
    overheard = []
    intruder.declare_subscriber("moped/**", lambda s: overheard.append(str(s.key_expr)))
    worker = subprocess.run([sys.executable, "-m", "launcher.cli", "worker", "--connect", endpoint,
                             "--connect-wait", "2"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert worker.returncode != 0
    assert worker.stderr.strip().splitlines()[-1] == f"moped: error: cannot connect to {endpoint} within 2 s " \
                                                     f"(is the graph running there? does it need --credentials?)"

    images = sorted(demo.images.iterdir())
    results: dict[int, Detections] = {}
    all_in = threading.Event()

    def on_detections(sample):
        msg = decode(sample.payload.to_bytes(), expect=Detections)
        results[msg.frame_id] = msg
        if len(results) == len(images):
            all_in.set()
    session = zenoh.open(session_config("client", connect=[endpoint], credentials=secret))
    try:
        session.declare_subscriber("moped/detections", on_detections)
        launch.wait_ready()
        graph = graph_info(session)
        intruder.put("moped/input/frames", encode(Frame(len(images), "intruder.png", "png", images[0].read_bytes())))
        put_frames(session, graph, images)  # once the router's subscribers are known, blocking, never dropped
        assert all_in.wait(120), "".join(launch.stderr)
        put(session, "moped/control/end", EndOfStream(len(images)), graph.run_id, graph.database_hash)
        printed = launch.results()
    finally:
        session.close()
        intruder.close()
    assert overheard == ["moped/input/frames"]  # its own frame only (zenoh delivers a session's puts locally)
    assert_same(printed, in_process(demo.models, demo.camera, images))
    assert sorted(results) == list(range(len(images)))
    assert not any("error" in line for line in launch.stderr), "".join(launch.stderr)


def test_no_unsafe_deserialisation_anywhere_in_the_code():
    """Everything read from outside (messages, models, YAML, recordings) goes through data-only parsers."""
    unsafe = ("import pickle", "from pickle", "allow_pickle=True", "yaml.load(", "yaml.unsafe_load", "marshal.",
              "shelve.", "eval(", "exec(")
    found = [f"{path.relative_to(ROOT)}: {word}" for folder in ("common", "stages", "launcher", "bench")
             for path in (ROOT / folder).rglob("*.py") for word in unsafe if word in path.read_text()]
    assert found == []
