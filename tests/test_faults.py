"""Faults on a running graph (real processes, zenoh on loopback): workers killed or hung, every stage type
killed in turn, a live source faster than the graph. Every frame must complete with the fault-free result
or be reported dropped with its reason; none may be lost silently."""
import os
import re
import signal
import threading
import time
from pathlib import Path

import yaml
import zenoh

from common.detect.camera import load_camera
from common.wire.messages import decode
from launcher.demo import ensure_demo
from real_data import CAMERA, IMAGES, MODELS, needs_real_data
from stages.node import session_config
from test_graph import ROOT, Launch, assert_same, graph_processes, in_process, wait_for_tokens

DROPPED = re.compile(r"frame (\d+) \((.*?)\) dropped by (\w+): (.+)")


def repeated(images, times, folder):
    """Symlinks ``NN_name`` to each image, ``times`` over, in order."""
    links = [folder / f"{r:02d}_{p.name}" for r in range(times) for p in images]
    for link, target in zip(links, [p for _ in range(times) for p in images]):
        link.symlink_to(target)
    return links


def dataflow_with(tmp_path, **node_settings):
    """dataflow.yaml with some nodes' settings changed, e.g. coarse={"timeout_s": 2}."""
    doc = yaml.safe_load((ROOT / "dataflow.yaml").read_text())
    for node in doc["nodes"]:
        node.update(node_settings.get(node["id"], {}))
    path = tmp_path / "dataflow.yaml"
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def stage_pid(endpoint, node, timeout=60):
    deadline = time.time() + timeout
    while time.time() < deadline:
        for pid in graph_processes(endpoint):
            try:
                if f'"node": "{node}"'.encode() in Path(f"/proc/{pid}/cmdline").read_bytes():
                    return pid
            except OSError:
                pass
        time.sleep(0.05)
    raise AssertionError(f"no process for {node}")


def results_with_worker_signalled(launch, worker, sig):
    """The run's results, ``sig`` sent to ``worker`` the moment a coarse plan gives it clusters (before
    its work is sent)."""
    endpoint = launch.wait_listening()
    victim = stage_pid(endpoint, worker)
    given = threading.Event()

    def on_plan(sample):
        if decode(sample.payload.to_bytes()).assignment.get(worker) and not given.is_set():
            os.kill(victim, sig)
            given.set()
    session = zenoh.open(session_config("client", connect=[endpoint]))
    try:
        session.declare_subscriber("moped/plan/coarse", on_plan)
        assert given.wait(120), "".join(launch.stderr)
        return launch.results()
    finally:
        session.close()


def by_image(results, reference, images):
    """The in-process reference of each printed result, found by its image's name."""
    want = {str(p): ref for p, ref in zip(images, reference)}
    return [want[r["image"]] for r in results]


@needs_real_data
def test_a_worker_killed_mid_run_has_its_clusters_reassigned_and_every_frame_completes(tmp_path):
    images = repeated(sorted(IMAGES.glob("*.jpg")), 3, tmp_path)
    launch = Launch("--models", str(MODELS), "--camera", str(CAMERA), "--source", f"images:{tmp_path}")
    # Killed as soon as it is given clusters: they stay unanswered, its token goes with it, and they must
    # go to the other worker.
    results = results_with_worker_signalled(launch, "coarse.0", signal.SIGKILL)
    assert_same(results, in_process(MODELS, load_camera(CAMERA), images))
    assert any("stage coarse.0 died (signal 9)" in line for line in launch.stderr)
    assert any("worker coarse.0 left" in line and "reassigned to coarse.1" in line for line in launch.stderr), \
        "".join(launch.stderr)


def demo_with_worker_signalled(tmp_path, times, coarse, worker, sig):
    """The demo's images ``times`` over through a graph with the coarse node's settings ``coarse``, ``sig``
    sent to ``worker`` when it is first given clusters; asserts the results are the in-process pipeline's
    and returns the launch."""
    demo = ensure_demo()
    (tmp_path / "in").mkdir()
    images = repeated(sorted(demo.images.iterdir()), times, tmp_path / "in")
    launch = Launch(dataflow_with(tmp_path, coarse=coarse), "--models", str(demo.models),
                    "--intrinsics", "700,700,320,240", "--source", f"images:{tmp_path / 'in'}")
    results = results_with_worker_signalled(launch, worker, sig)
    assert_same(results, in_process(demo.models, demo.camera, images))
    return launch


def test_a_hung_worker_with_a_live_token_has_its_clusters_reassigned_after_the_deadline(tmp_path):
    # SIGSTOP freezes the worker the moment it is given clusters; its token stays live until its session's
    # lease (3 s) runs out, so the 1 s deadline is what must move its clusters.
    launch = demo_with_worker_signalled(tmp_path, 3, {"timeout_s": 1}, "coarse.0", signal.SIGSTOP)
    late = [line for line in launch.stderr if "worker coarse.0 gave no result in 1 s" in line]
    assert late and all("reassigned to coarse.1" in line for line in late), "".join(launch.stderr)


def test_the_clusters_of_the_only_worker_killed_wait_for_its_restart_and_every_frame_completes(tmp_path):
    # No other coarse worker: its unanswered clusters wait, and go to the restarted worker when it joins.
    launch = demo_with_worker_signalled(tmp_path, 2, {"replicas": 1}, "coarse", signal.SIGKILL)
    stderr = "".join(launch.stderr)
    assert "worker coarse left and no coarse worker is live" in stderr and "clusters wait for one" in stderr, stderr
    assert any("waited for a worker (coarse joined)" in line and "reassigned to coarse" in line
               for line in launch.stderr), stderr
    assert "dropped" not in stderr, stderr


STAGES_IN_TURN = ["extraction", "matching", "clustering", "coarse.0", "merging", "fine", "filtering", "sink",
                  "source"]


def test_each_stage_type_killed_in_turn_restarts_and_all_120_frames_print_once_with_the_fault_free_result(tmp_path):
    demo = ensure_demo()
    (tmp_path / "in").mkdir()
    images = repeated(sorted(demo.images.iterdir()), 15, tmp_path / "in")
    assert len(images) == 120
    launch = Launch("--models", str(demo.models), "--intrinsics", "700,700,320,240",
                    "--source", f"images:{tmp_path / 'in'}")
    endpoint = launch.wait_listening()
    finished: set[int] = set()
    session = zenoh.open(session_config("client", connect=[endpoint]))
    try:
        for key in ("moped/detections", "moped/control/dropped"):
            session.declare_subscriber(key, lambda s: finished.add(decode(s.payload.to_bytes()).frame_id))
        wait_for_tokens(session, ["source"])
        for node in STAGES_IN_TURN:
            before = len(finished)
            deadline = time.time() + 60
            while len(finished) < before + 5:  # the graph makes progress between kills
                assert time.time() < deadline, f"no progress before killing {node}: " + "".join(launch.stderr)
                time.sleep(0.05)
            os.kill(stage_pid(endpoint, node), signal.SIGKILL)
            deadline = time.time() + 60
            while not any(f"stage {node} is live again" in line for line in launch.stderr):
                assert time.time() < deadline, f"{node} not restarted: " + "".join(launch.stderr)
                time.sleep(0.05)
        results = launch.results()
    finally:
        session.close()
    dropped = [line for line in launch.stderr if DROPPED.search(line)]
    assert dropped == []  # a frame in flight at a kill is sent again (the source retries twice) and finishes
    assert sorted(images.index(Path(r["image"])) for r in results) == list(range(len(images))), \
        "".join(launch.stderr)
    assert_same(results, by_image(results, in_process(demo.models, demo.camera, images), images))
    for node in STAGES_IN_TURN:
        assert any(f"stage {node} died (signal 9); restart 1 in 0.5 s" in line for line in launch.stderr)
    print(f"{len(STAGES_IN_TURN)} processes killed, {len(results)} of {len(images)} frames printed once, none dropped")


def test_a_live_source_faster_than_the_graph_drops_older_frames_and_the_newest_wins(tmp_path):
    demo = ensure_demo()
    (tmp_path / "in").mkdir()
    images = repeated(sorted(demo.images.iterdir()), 5, tmp_path / "in")
    launch = Launch("--models", str(demo.models), "--intrinsics", "700,700,320,240", "--live-fps", "200",
                    "--source", f"images:{tmp_path / 'in'}")
    results = launch.results()
    dropped = {int(m.group(1)): m.group(4) for line in launch.stderr if (m := DROPPED.search(line))}
    printed = [images.index(Path(r["image"])) for r in results]
    assert printed == sorted(printed) and not set(printed) & set(dropped)
    assert sorted(printed + list(dropped)) == list(range(len(images)))
    assert dropped and set(dropped.values()) == {"graph busy: a newer frame came first"}
    assert printed[-1] == len(images) - 1  # the newest frame is never the one dropped
    assert_same(results, by_image(results, in_process(demo.models, demo.camera, images), images))
    print(f"live source at 200 fps: {len(images)} frames, {len(results)} completed, {len(dropped)} dropped")
