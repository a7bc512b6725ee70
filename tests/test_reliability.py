"""Probing the running graph from outside (issue 15), for real: stage processes, zenoh on loopback, no mocks.

Each test reproduces one finding of the probe (an orphaned stage, a models folder changed under the graph,
a forged end of stream, forged work, messages made to exhaust memory, a flood of idle connections, a router
that is not there) and checks the graph's answer: the right results, one line naming the fault, bounded
memory, a non-zero exit code where the run cannot go on.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import zenoh

from common.detect.clustering import Cluster
from common.detect.features import Features
from common.detect.matching import Matches
from common.detect.pipeline import Detection
from common.wire.messages import Detections, EndOfStream, Frame, MatchesMsg, Work, encode
from launcher.demo import ensure_demo
from launcher.graph import free_endpoint
from stages.node import Inbox, graph_info, session_config
from test_faults import repeated, stage_pid
from test_graph import ROOT, Launch, assert_same, graph_processes, in_process, wait_for_tokens

DEMO_CAMERA = ("--intrinsics", "700,700,320,240")
GHOST = re.compile(r"ignored a result: frame 10000000\d\d is not within 10000 frames")


def client(endpoint):
    session = zenoh.open(session_config("client", connect=[endpoint]))
    return session, graph_info(session)


def put(session, key, message, run, database):
    """Publish ``message`` stamped with ``run`` / ``database``, once a subscriber listens on ``key``."""
    publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                          reliability=zenoh.Reliability.RELIABLE)
    until = time.time() + 10
    while not publisher.matching_status.matching and time.time() < until:
        time.sleep(0.02)
    publisher.put(message if isinstance(message, bytes) else encode(message, run, database))
    publisher.undeclare()


def demo_run(tmp_path, times):
    """``moped launch`` on the demo's models and its images ``times`` over: (demo, images, launch)."""
    demo = ensure_demo()
    (tmp_path / "in").mkdir()
    images = repeated(sorted(demo.images.iterdir()), times, tmp_path / "in")
    launch = Launch("--models", str(demo.models), *DEMO_CAMERA, "--source", f"images:{tmp_path / 'in'}")
    return demo, images, launch


def external_graph():
    """A demo graph fed from outside, once ready, and a client session to it with the graph's GraphInfo:
    (demo, launch, endpoint, session, graph)."""
    demo = ensure_demo()
    launch = Launch("--source", "external", "--models", str(demo.models), *DEMO_CAMERA)
    endpoint = launch.wait_ready()
    session, graph = client(endpoint)
    return demo, launch, endpoint, session, graph


def put_frames(session, graph, images):
    """The images as frames 0.. of an external-source graph, stamped for ``graph``."""
    for i, path in enumerate(images):
        put(session, "moped/input/frames", Frame(i, str(path), "png", path.read_bytes()), graph.run_id,
            graph.database_hash)


def send_frames(session, graph, images):
    """``put_frames``, then the graph's end of stream."""
    put_frames(session, graph, images)
    put(session, "moped/control/end", EndOfStream(len(images)), graph.run_id, graph.database_hash)


def printed_results(launch, count, timeout=120):
    """Wait until the launch's sink has printed ``count`` frames (read from its stdout as they come)."""
    lines, deadline = [], time.time() + timeout
    while len(lines) < count:
        assert time.time() < deadline and launch.proc.poll() is None, "".join(launch.stderr)
        lines.append(json.loads(launch.proc.stdout.readline()))
    return lines


def rss_mib(pid, field="VmRSS") -> float:
    """The process's resident memory (``VmRSS``) or its peak (``VmHWM``), in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no {field} for {pid}")


# 1. A stage orphaned by a killed launcher joins the next graph.

def test_stages_die_within_a_second_of_their_launcher_killed_mid_frame(tmp_path):
    # A 4000x3000 frame keeps extraction inside SIFT for seconds; the launcher is killed meanwhile.
    rng = np.random.default_rng(0)
    big = cv2.resize(rng.integers(0, 255, (750, 1000), dtype=np.uint8), (4000, 3000), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(tmp_path / "big.jpg"), cv2.GaussianBlur(big, (0, 0), 2))
    demo = ensure_demo()
    launch = Launch("--models", str(demo.models), *DEMO_CAMERA, "--source", f"images:{tmp_path}/big.jpg")
    endpoint = launch.wait_listening()
    session = zenoh.open(session_config("client", connect=[endpoint]))
    sent = []
    session.declare_subscriber("moped/frames/*", lambda s: sent.append(time.time()))
    deadline = time.time() + 60
    while not sent:
        assert time.time() < deadline, "".join(launch.stderr)
        time.sleep(0.05)
    time.sleep(0.5)  # extraction is inside SIFT now
    stages = graph_processes(endpoint)
    assert len(stages) >= 9
    launch.proc.kill()
    killed = time.time()
    while [p for p in stages if Path(f"/proc/{p}").exists() and b"State:\tZ" not in Path(f"/proc/{p}/status").read_bytes()]:
        assert time.time() - killed < 1.0, f"stages outlived their launcher: {graph_processes(endpoint)}"
        time.sleep(0.02)
    session.close()
    print(f"every stage gone {time.time() - killed:.2f} s after kill -9 of the launcher")


def test_a_result_and_a_token_of_another_run_are_ignored_and_only_this_runs_frames_print():
    demo, launch, endpoint, session, graph = external_graph()
    images = sorted(demo.images.iterdir())[:3]
    try:
        # What an orphan of graph A does once it reconnects: its token, then its old result for frame 0.
        stale_token = session.liveliness().declare_token("moped/alive/a0a0a0a0a0a0a0a0/extraction")
        stale = Detections(0, "STALE-FRAME-FROM-GRAPH-A", [Detection("card11", np.zeros(3), np.ones(3), 9.0, 99)])
        put(session, "moped/detections", stale, "a0a0a0a0a0a0a0a0", graph.database_hash)
        send_frames(session, graph, images)
        results = launch.results()
        stale_token.undeclare()
    finally:
        session.close()
    assert [r["image"] for r in results] == [str(p) for p in images]
    assert_same(results, in_process(demo.models, demo.camera, images))
    assert any("Detections of another graph (run 'a0a0a0a0a0a0a0a0'" in line for line in launch.stderr)


# 2. Model indices drift when the models folder changes under a running graph.

def test_a_models_folder_changed_under_the_graph_changes_no_result(tmp_path):
    demo = ensure_demo()
    models = tmp_path / "models"
    shutil.copytree(demo.models, models)
    (tmp_path / "in").mkdir()
    images = repeated(sorted(demo.images.iterdir()), 3, tmp_path / "in")
    launch = Launch("--models", str(models), *DEMO_CAMERA, "--source", f"images:{tmp_path / 'in'}")
    endpoint = launch.wait_listening()
    first = printed_results(launch, 3)
    victim = sorted(models.iterdir())[0]
    victim.unlink()  # one model gone, and matching restarted: it must not load the folder again
    shutil.copy(sorted(models.iterdir())[0], models / "zz_extra.moped.npz")
    os.kill(stage_pid(endpoint, "matching"), signal.SIGKILL)
    os.kill(stage_pid(endpoint, "filtering"), signal.SIGKILL)
    results = first + launch.results()
    assert_same(results, in_process(demo.models, demo.camera, images))
    assert any("stage matching is live again" in line for line in launch.stderr)


def test_a_stage_with_another_model_database_refuses_to_join_in_one_line():
    demo = ensure_demo()
    spec = {"node": "matching", "stage": "matching", "endpoint": "tcp/127.0.0.1:9", "models": str(demo.models),
            "run": "0123456789abcdef", "database": "f" * 32}
    proc = subprocess.run([sys.executable, "-m", "stages.matching", "--spec", json.dumps(spec)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 4 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"moped[matching]: model database {demo.models} is ") and \
        lines[0].endswith("this graph's is ffffffffffff: refusing to join")


# 3. A forged EndOfStream ends a run early.

def test_forged_ends_of_stream_are_ignored_and_every_frame_is_printed(tmp_path):
    demo, images, launch = demo_run(tmp_path, 3)
    endpoint = launch.wait_listening()
    first = printed_results(launch, 3)
    session, graph = client(endpoint)
    try:
        put(session, "moped/control/end", EndOfStream(0), "", "")  # no run id at all
        put(session, "moped/control/end", EndOfStream(0), graph.run_id, graph.database_hash)  # not the source's
        put(session, "moped/control/end", EndOfStream(3, token="guess"), graph.run_id, graph.database_hash)
        results = first + launch.results()
    finally:
        session.close()
    assert [r["image"] for r in results] == [str(p) for p in images]
    assert_same(results, in_process(demo.models, demo.camera, images))
    ignored = [line for line in launch.stderr if "ignored an end of stream" in line]
    assert len(ignored) == 2 and all(line.endswith("not the source's\n") for line in ignored), "".join(launch.stderr)
    assert any("EndOfStream of another graph" in line for line in launch.stderr)


# 4. Forged work hangs every worker.

def test_forged_work_is_refused_or_given_up_at_its_deadline_and_every_frame_completes():
    demo, launch, endpoint, session, graph = external_graph()
    images = sorted(demo.images.iterdir())
    rng = np.random.default_rng(1)
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    clusters = [Cluster(i, 0, np.arange(400), rng.uniform(0, 640, (400, 2)).astype(np.float32),
                        rng.uniform(-0.1, 0.1, (400, 3)).astype(np.float32)) for i in range(3000)]
    gave_up = "moped[coarse.0]: frame 1000001: gave its coarse work up at the 0.5 s deadline"
    try:
        put_frames(session, graph, images)  # real frames in flight while the forged work comes
        for worker in ("coarse.0", "coarse.1"):
            absurd = Work(10**6, "coarse", 0, worker, K, {"iterations": 10**9, "confidence": 1 - 1e-12}, 0,
                          clusters[:1])
            put(session, f"moped/work/coarse/{worker}", absurd, graph.run_id, graph.database_hash)
        # In bounds, but 3000 clusters of noise: far more than the 0.5 s deadline it brings.
        heavy = Work(10**6 + 1, "coarse", 0, "coarse.0", K, {"iterations": 10000}, 0, clusters, deadline_s=0.5)
        put(session, "moped/work/coarse/coarse.0", heavy, graph.run_id, graph.database_hash)
        deadline = time.time() + 120  # the graph runs until its end of stream: the worker has time to say it
        while not any(gave_up in line for line in launch.stderr):
            assert time.time() < deadline and launch.proc.poll() is None, "".join(launch.stderr)
            time.sleep(0.1)
        put(session, "moped/control/end", EndOfStream(len(images)), graph.run_id, graph.database_hash)
        results = launch.results()
    finally:
        session.close()
    assert_same(results, in_process(demo.models, demo.camera, images))
    refused = [line for line in launch.stderr if "refused work for frame 1000000" in line]
    assert len(refused) == 2 and all("ransac iterations=1000000000 is outside [1, 10000]" in line for line in refused)


# 5, 11. Small (or huge) messages that exhaust memory.

def test_forged_matches_and_far_future_detections_leave_memory_bounded_and_results_unchanged():
    demo, launch, endpoint, session, graph = external_graph()
    images = sorted(demo.images.iterdir())[:2]
    pids = {name: stage_pid(endpoint, name) for name in ("clustering", "sink")}
    pids["launcher"] = launch.proc.pid
    clustering_before = rss_mib(pids["clustering"], "VmHWM")
    try:
        # 15,000 matches of one model, one per 50 px cell: mean shift's seeds x matches, held in blocks.
        xy = np.stack(np.meshgrid(np.arange(125) * 50.0, np.arange(120) * 50.0), -1).reshape(-1, 2)[:15000]
        n = len(xy)
        spread = MatchesMsg(10**6, "spread", Matches(np.arange(n, dtype=np.int32), np.arange(n, dtype=np.int64),
                                                     np.zeros(n, np.int32), xy.astype(np.float32),
                                                     np.zeros((n, 3), np.float32)),
                            Features(xy.astype(np.float32), np.zeros((n, 128), np.uint8)))
        planned = []
        session.declare_subscriber("moped/plan/coarse", lambda sample: planned.append(sample))
        put(session, "moped/matches", spread, graph.run_id, graph.database_hash)
        held = []
        for burst in range(2):  # twice twenty 20 MB results for frames that do not exist: 400 MB each if held
            for i in range(20 * burst, 20 * burst + 20):
                ghost = Detections(10**9 + i, "x" * (20 << 20), [])
                put(session, "moped/detections", ghost, graph.run_id, graph.database_hash)
            deadline = time.time() + 120
            while not planned or len([line for line in launch.stderr if GHOST.search(line)]) < 40 * (burst + 1):
                assert time.time() < deadline, "".join(launch.stderr)
                time.sleep(0.1)
            time.sleep(1.0)  # the sink and the launcher have decoded (and let go of) every ghost by now
            held.append({name: rss_mib(pids[name]) for name in ("sink", "launcher")})
        peak = rss_mib(pids["clustering"], "VmHWM")
        put(session, "moped/plan/fine", bytes(300 << 20), "", "")  # over the message size cap
        send_frames(session, graph, images)
        results = launch.results()
    finally:
        session.close()
    assert_same(results, in_process(demo.models, demo.camera, images))
    # Mean shift's peak stays far below the 5.2 GB of one (seeds x matches) matrix. Held, a burst of ghosts
    # would add 400 MiB to the sink and the launcher; the second adds well under half of that (what it adds
    # is the allocator's pool for 20 MB strings, which the first burst grew and the second mostly reuses).
    growth = {name: held[1][name] - held[0][name] for name in held[0]}
    print(f"clustering peak +{peak - clustering_before:.0f} MiB; held after each burst of ghosts: {held}")
    assert peak - clustering_before < 400 and max(growth.values()) < 200, (peak - clustering_before, held)
    ghosts = [line for line in launch.stderr if GHOST.search(line)]
    assert len(ghosts) == 80, "".join(launch.stderr)  # each ghost by the sink and by the launcher
    capped = [line for line in launch.stderr if "a message of 300 MiB exceeds the 256 MiB cap" in line]
    assert capped == ["moped[filtering]: dropped a message: topic moped/plan/fine: a message of 300 MiB exceeds "
                      "the 256 MiB cap\n"], "".join(launch.stderr)


# 6, 10, 11. Idle connections, an absent router, a nonsense endpoint.

def test_idle_connections_to_the_router_lock_out_neither_a_restarted_stage_nor_an_attached_worker(tmp_path):
    demo, images, launch = demo_run(tmp_path, 3)
    endpoint = launch.wait_listening()
    first = printed_results(launch, 2)
    host, port = endpoint.split("/")[1].rsplit(":", 1)
    idle = [socket.create_connection((host, int(port))) for _ in range(150)]
    try:
        os.kill(stage_pid(endpoint, "extraction"), signal.SIGKILL)
        worker = subprocess.Popen([sys.executable, "-m", "launcher.cli", "worker", "--connect", endpoint,
                                   "--id", "late"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
        results = first + launch.results()
    finally:
        for s in idle:
            s.close()
    worker.send_signal(signal.SIGTERM)
    _, worker_err = worker.communicate(timeout=30)
    assert_same(results, in_process(demo.models, demo.camera, images))
    assert any("stage extraction is live again" in line for line in launch.stderr)
    assert "Traceback" not in "".join(launch.stderr) + worker_err
    assert not any("cannot connect" in line for line in worker_err.splitlines()), worker_err


def test_an_absent_router_or_a_nonsense_endpoint_is_one_line_and_a_non_zero_exit():
    closed = free_endpoint("tcp/127.0.0.1:0")  # a port nothing listens on
    cases = [(["worker", "--connect", "nonsense"], "moped: error: --connect 'nonsense': not a zenoh endpoint"),
             (["worker", "--connect", closed, "--connect-wait", "1"],
              f"moped: error: cannot connect to {closed} within 1 s (is the graph running there?")]
    for args, start in cases:
        proc = subprocess.run([sys.executable, "-m", "launcher.cli", *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=60)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode != 0 and lines[-1].startswith(start), proc.stderr
        assert "Traceback" not in proc.stderr
    spec = {"node": "extraction", "stage": "extraction", "endpoint": closed, "run": "r", "options":
            {"connect_wait_s": 1}}
    proc = subprocess.run([sys.executable, "-m", "stages.extraction", "--spec", json.dumps(spec)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3 and proc.stderr.strip().splitlines() == [
        f"moped[extraction]: cannot connect to {closed} within 1 s (is the graph running there? does it need "
        f"--credentials?)"], proc.stderr


def test_an_image_file_removed_while_the_graph_runs_is_reported_dropped_by_the_source_and_the_rest_print(tmp_path):
    demo, images, launch = demo_run(tmp_path, 3)
    first = printed_results(launch, 1)
    images[-1].unlink()  # checked at launch, gone before the source reads it
    results = first + launch.results()
    assert_same(results, in_process(demo.models, demo.camera, images[:-1]))
    assert any(f"frame {len(images) - 1} ({images[-1]}) dropped by source: {images[-1]}: No such file" in line
               for line in launch.stderr), "".join(launch.stderr)


def test_an_inbox_holds_at_most_its_bytes_dropping_the_oldest_or_making_the_sender_wait():
    stopped = threading.Event()
    box = Inbox(max_items=100, max_bytes=1000, policy="drop-oldest", stopped=stopped)
    for i in range(5):
        box.put(i, 400)
    assert box.dropped == 3 and [box.get(0.01), box.get(0.01), box.get(0.01)] == [3, 4, None]
    box.put("huge", 5000)  # one message over the bound still fits an empty inbox
    assert box.get(0.01) == "huge"
    box = Inbox(max_items=100, max_bytes=1000, policy="backpressure", stopped=stopped)
    box.put(0, 400)
    box.put(1, 400)
    sender = threading.Thread(target=box.put, args=(2, 400))
    sender.start()
    sender.join(0.3)
    assert sender.is_alive()  # waits for room
    assert box.get(0.01) == 0
    sender.join(5)
    assert not sender.is_alive() and [box.get(0.01), box.get(0.01)] == [1, 2] and box.dropped == 0


def test_an_attached_worker_follows_its_endpoint_into_the_next_graph_and_does_its_work():
    endpoint = free_endpoint("tcp/127.0.0.1:0")
    demo = ensure_demo()
    first = Launch("--source", "external", "--models", str(demo.models), *DEMO_CAMERA, "--listen", endpoint)
    first.wait_ready()
    worker = subprocess.Popen([sys.executable, "-m", "launcher.cli", "worker", "--connect", endpoint, "--id", "late"],
                              cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        session = zenoh.open(session_config("client", connect=[endpoint]))
        wait_for_tokens(session, ["worker/coarse/late"])  # serving the first graph
        session.close()
        first.proc.terminate()
        first.proc.wait(30)
        second = Launch("--source", "external", "--models", str(demo.models), *DEMO_CAMERA, "--listen", endpoint)
        second.wait_ready()
        session, graph = client(endpoint)
        wait_for_tokens(session, ["worker/coarse/late"])  # the second graph's run, in its key
        images = sorted(demo.images.iterdir())
        send_frames(session, graph, images)
        results = second.results()
        session.close()
    finally:
        worker.send_signal(signal.SIGTERM)
        _, worker_err = worker.communicate(timeout=30)
    assert_same(results, in_process(demo.models, demo.camera, images))
    assert any("late" in r["by"]["coarse"] + r["by"]["fine"] for r in results)
    assert f"the graph at {endpoint} is a new run ({graph.run_id}): joined it" in worker_err, worker_err
