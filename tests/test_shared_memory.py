"""Zenoh shared memory (stages/shared_memory.py): what a process publishes in each mode, the network for a
session without shared memory, and the graph's results identical in every mode (real processes, zenoh on
loopback). Correctness only, never time: bench/bench_fullsize.py measures what it buys."""
import hashlib
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from bench.bench_fullsize import objects_by_image
from bench.bench_soak import soak, soak_images
from bench.bench_graph import dataflow_file
from launcher.demo import ensure_demo
from launcher.graph import free_endpoint
from stages.node import session_config
from stages.shared_memory import MIN_BYTES, POOL_MIN, SharedMemory
from test_graph import assert_same, in_process

ROOT = Path(__file__).resolve().parents[1]


def test_large_payloads_go_in_buffers_of_the_process_pool_and_the_rest_as_bytes():
    small, large = b"s" * (MIN_BYTES - 1), os.urandom(MIN_BYTES)
    shm = SharedMemory("buffers", pool_bytes=4 * MIN_BYTES)
    assert shm.payload(small) is small
    held = [shm.payload(large) for _ in range(3)]  # the pool holds two; the third finds no room
    assert [type(p).__name__ for p in held] == ["ZShmMut", "ZShmMut", "bytes"]
    assert bytes(held[0]) == large and held[2] is large
    assert shm.sent == {"shared memory": 2, "bytes": 1}
    del held  # freed buffers are collected for the next payload
    assert type(shm.payload(large)).__name__ == "ZShmMut"
    for mode in ("zenoh", "off"):
        other = SharedMemory(mode)
        assert other.payload(large) is large and other.sent == {"shared memory": 0, "bytes": 1}
    sized = SharedMemory("buffers")  # no pool given: sized for three of its first large payload, at least 16 MiB
    sized.payload(large)
    assert sized.pool_bytes == POOL_MIN


SUBSCRIBER = """
import hashlib, json, sys
from stages.node import open_client
from stages.shared_memory import SharedMemory
shm = SharedMemory(sys.argv[2])
session = open_client(sys.argv[1], shared_memory=shm.mode)
def on_sample(sample):
    data = shm.received(sample.payload)
    way = "shared memory" if sample.payload.as_shm() is not None else "network"
    print(json.dumps([hashlib.sha256(data).hexdigest(), way]), flush=True)
sub = session.declare_subscriber("shm-test/data", on_sample)
token = session.liveliness().declare_token("shm-test/alive/" + sys.argv[2])
sys.stdin.read()
"""


def test_a_session_without_shared_memory_gets_the_buffers_over_the_network_with_the_same_bytes():
    """The router (shared memory on) forwards a publisher's buffers to a subscriber process with shared
    memory on as buffers, and to one with it off (as a process on another machine) as bytes over TCP."""
    endpoint = free_endpoint("tcp/127.0.0.1:0")
    router = zenoh.open(session_config("router", listen=[endpoint]))
    subs, lines = {}, {}
    try:
        alive = threading.Event()
        seen = set()

        def on_token(sample):
            seen.add(str(sample.key_expr).rsplit("/", 1)[-1])
            if seen == {"buffers", "off"}:
                alive.set()
        watch = router.liveliness().declare_subscriber("shm-test/alive/*", on_token, history=True)
        for mode in ("buffers", "off"):
            subs[mode] = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, mode], cwd=ROOT,
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert alive.wait(30)
        publisher = zenoh.open(session_config("client", connect=[endpoint]))
        shm = SharedMemory("buffers")
        pub = publisher.declare_publisher("shm-test/data", congestion_control=zenoh.CongestionControl.BLOCK,
                                          reliability=zenoh.Reliability.RELIABLE)
        time.sleep(0.5)  # the subscribers' declarations reach the publisher
        payloads = [os.urandom(size) for size in (MIN_BYTES, 1 << 20, 3 << 20, 1 << 20, 6 << 20)]
        for data in payloads:
            pub.put(shm.payload(data))
        assert shm.sent == {"shared memory": len(payloads), "bytes": 0}
        for mode, proc in subs.items():
            lines[mode] = [json.loads(proc.stdout.readline()) for _ in payloads]
        publisher.close()
        watch.undeclare()
    finally:
        for proc in subs.values():
            proc.stdin.close()
            proc.kill()
            proc.wait()
        router.close()
    digests = [hashlib.sha256(p).hexdigest() for p in payloads]
    assert [d for d, _ in lines["buffers"]] == digests and [d for d, _ in lines["off"]] == digests
    assert {w for _, w in lines["buffers"]} == {"shared memory"} and {w for _, w in lines["off"]} == {"network"}


def test_the_graph_gives_identical_results_with_shared_memory_buffers_zenoh_and_off(tmp_path):
    """Raw frames (what a camera sends; 640x480x3 = 900 KiB each) through the real graph with two
    extraction processes, in each mode: every frame, the same detections as in process, and in buffers
    mode the frames reach extraction through shared memory, with off over the network."""
    images, camera = soak_images(tmp_path, 1.0)
    models = ensure_demo().models
    flow = dataflow_file(tmp_path / "dataflow.yaml", window=4, extractors=2)
    results, ways = {}, {}
    for mode in ("buffers", "zenoh", "off"):
        r = soak(len(images), images, camera, models, window=4, warmup=0, sample_every=100, report_every=1000,
                 dataflow=str(flow), raw=True, shared_memory=mode)
        assert r.exit_code == 0 and (r.completed, r.dropped) == (len(images), []), "\n".join(r.stderr)
        results[mode] = objects_by_image(r)
        ways[mode] = [line for line in r.stderr if "]: large messages (" in line]
        assert_same([r.first_printed[str(p)] for p in images], in_process(models, camera, images))
    assert results["buffers"] == results["zenoh"] == results["off"]
    extraction = [w for w in ways["buffers"] if w.startswith("moped[extraction.")]
    assert len(extraction) == 2 and all(" 0 over the network" in w for w in extraction), ways["buffers"]
    received = sum(int(w.split("received ")[1].split()[0]) for w in extraction)
    assert received == len(images)  # every frame through shared memory
    off = [w for w in ways["off"] if w.startswith("moped[extraction.")]
    assert len(off) == 2 and all("received 0 through shared memory" in w for w in off), ways["off"]
