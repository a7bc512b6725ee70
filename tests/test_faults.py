"""Faults on a running graph (real processes, zenoh on loopback): a worker killed mid-run."""
import os
import signal
import time

import zenoh

from common.camera import load_camera
from real_data import CAMERA, IMAGES, MODELS, needs_real_data
from stages.node import session_config
from test_graph import Launch, assert_same, graph_processes, in_process, wait_for_tokens


@needs_real_data
def test_a_worker_killed_mid_run_has_its_clusters_reassigned_and_every_frame_completes(tmp_path):
    images = [tmp_path / f"{r}_{p.name}" for r in range(3) for p in sorted(IMAGES.glob("*.jpg"))]
    for link in images:
        link.symlink_to(IMAGES / link.name[2:])
    launch = Launch("--models", str(MODELS), "--camera", str(CAMERA), "--source", f"images:{tmp_path}")
    endpoint = launch.wait_listening()
    victim = None
    deadline = time.time() + 90
    while victim is None and time.time() < deadline:
        for pid in graph_processes(endpoint):
            if b'"node": "coarse.0"' in open(f"/proc/{pid}/cmdline", "rb").read():
                victim = pid
        time.sleep(0.1)
    assert victim, "".join(launch.stderr)
    # Freeze it as soon as it is live: the clusters it is then given stay unanswered (their frames stall)
    # until it is killed and its token goes; then they must go to the other worker.
    session = zenoh.open(session_config("client", connect=[endpoint]))
    try:
        wait_for_tokens(session, ["worker/coarse/coarse.0"])
        os.kill(victim, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(victim, signal.SIGKILL)
        results = launch.results()
    finally:
        session.close()
    assert_same(results, in_process(MODELS, load_camera(CAMERA), images))
    assert any("worker coarse.0 exited" in line for line in launch.stderr)
    assert any("worker coarse.0 left" in line and "reassigned to coarse.1" in line for line in launch.stderr), \
        "".join(launch.stderr)
