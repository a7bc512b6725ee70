"""Extraction and matching processes attached to a running graph (real processes, zenoh on loopback).

`moped worker --stage extraction|matching` joins by liveliness; the source gives each frame to the live
extraction and matching processes with the least outstanding work. Shown: attached processes get work
(the `by` of the printed results names them), one killed with SIGKILL and one leaving with Ctrl-C while
each holds frames have those frames sent again through the others, no frame is lost and every result
equals the in-process pipeline's.
"""
import os
import signal
import subprocess
import sys
import threading
import time


from common.wire.messages import MatchesMsg, decode
from test_graph import ROOT, assert_same, in_process, wait_for_tokens
from test_reliability import external_graph, printed_results, send_frames


def attach(endpoint, stage, process_id):
    return subprocess.Popen([sys.executable, "-m", "launcher.cli", "worker", "--connect", endpoint,
                             "--stage", stage, "--id", process_id], cwd=ROOT, stderr=subprocess.PIPE, text=True)


class MatchedBy:
    """Which extraction and matching process each frame's matches came from, as they arrive."""

    def __init__(self, session):
        self.frames: dict[str, set[int]] = {}
        self.cond = threading.Condition()
        session.declare_subscriber("moped/matches", self._on_matches)

    def _on_matches(self, sample):
        msg = decode(sample.payload.to_bytes(), expect=MatchesMsg)
        with self.cond:
            for process in (msg.by["extraction"], msg.by["matching"]):
                self.frames.setdefault(process, set()).add(msg.frame_id)
            self.cond.notify_all()

    def wait(self, process, count, timeout=120):
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.frames.get(process, ())) >= count, timeout), \
                (process, self.frames)


def leave_holding_frames(proc, sig):
    """Stop ``proc`` (SIGSTOP) so that the frames sent to it wait unanswered, then send ``sig`` (and SIGCONT,
    so that a Ctrl-C is acted on): the process leaves while it holds frames."""
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(1.0)
    os.kill(proc.pid, sig)
    os.kill(proc.pid, signal.SIGCONT)
    proc.wait(30)


def test_attached_extraction_and_matching_get_work_and_a_killed_or_interrupted_one_loses_no_frame():
    demo, launch, endpoint, session, graph = external_graph()
    images = sorted(demo.images.iterdir()) * 5
    extraction, matching = attach(endpoint, "extraction", "ex2"), attach(endpoint, "matching", "ma2")
    try:
        wait_for_tokens(session, ["worker/extraction/ex2", "worker/matching/ma2"])
        matched = MatchedBy(session)
        sender = threading.Thread(target=send_frames, args=(session, graph, images))
        sender.start()
        matched.wait("ex2", 3)
        leave_holding_frames(extraction, signal.SIGKILL)
        matched.wait("ma2", len(matched.frames["ma2"]) + 3)
        leave_holding_frames(matching, signal.SIGINT)
        sender.join(60)
        results = printed_results(launch, len(images))
    finally:
        for proc in (extraction, matching):
            if proc.poll() is None:
                proc.kill()
        session.close()
    stderr = "".join(launch.stderr)
    assert matching.returncode == 0, matching.stderr.read()  # Ctrl-C: a clean exit
    assert_same(results, in_process(demo.models, demo.camera, images))
    by = [(r["by"]["extraction"], r["by"]["matching"]) for r in results]
    assert {"ex2", "extraction"} <= {e for e, _ in by} and {"ma2", "matching"} <= {m for _, m in by}, by
    print("".join(line for line in launch.stderr if " left: frames " in line), f"{len(results)} frames printed")
    for process in ("ex2", "ma2"):  # each left holding frames, which were sent again at once
        assert f"moped[source]: {process} left: frames " in stderr, stderr
    assert "dropped" not in stderr, stderr
