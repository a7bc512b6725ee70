"""Zenoh shared memory (stages/shared_memory.py): what a process publishes in each mode, the network for a
session without shared memory, and the graph's results identical in every mode (real processes, zenoh on
loopback). Correctness only, never time: bench/bench_fullsize.py measures what it buys."""
import hashlib
import json
import os

from bench.bench_fullsize import Echoes, objects_by_image
from bench.bench_soak import soak, soak_images
from bench.bench_graph import dataflow_file
from launcher.demo import ensure_demo
from stages.shared_memory import MIN_BYTES, POOL_MIN, SharedMemory
from test_graph import assert_same, in_process


def test_large_payloads_go_in_buffers_of_the_process_pool_and_the_rest_as_bytes():
    small, large = b"s" * (MIN_BYTES - 1), os.urandom(2 * MIN_BYTES)
    shm = SharedMemory("buffers", pool_bytes=5 * MIN_BYTES)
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
    grown = sized.payload(b"g" * (POOL_MIN // 2 + 1))  # over half of it: a new pool for three of that size
    assert type(grown).__name__ == "ZShmMut" and sized.pool_bytes == 3 * (POOL_MIN // 2 + 1)
    assert sized.sent == {"shared memory": 2, "bytes": 0}


def test_a_session_without_shared_memory_gets_the_buffers_over_the_network_with_the_same_bytes():
    """The router (shared memory on) forwards a publisher's buffers to a subscriber process with shared
    memory on as buffers, and to one with it off (as a process on another machine) as bytes over TCP."""
    echoes = Echoes(["buffers", "off"])
    try:
        payloads = [os.urandom(size) for size in (MIN_BYTES, 1 << 20, 3 << 20, 1 << 20, 6 << 20)]
        got = [echoes.send(data) for data in payloads]
        assert echoes.shm.sent == {"shared memory": len(payloads), "bytes": 0}
    finally:
        echoes.close()
    digests = [hashlib.sha256(p).hexdigest() for p in payloads]
    for mode, way in (("buffers", "shared memory"), ("off", "network")):
        assert [g[mode][1] for g in got] == digests
        assert [g[mode][2] for g in got] == [way] * len(payloads)
        assert [g[mode][3] for g in got] == [len(p) for p in payloads]


def test_the_graph_gives_identical_results_with_shared_memory_buffers_zenoh_and_off(tmp_path):
    """Raw frames (what a camera sends; 640x480x3 = 900 KiB each) through the real graph with two
    extraction processes, in each mode: every frame, the same detections as in process, and in buffers
    mode the frames reach extraction through shared memory, with off over the network."""
    images, camera = soak_images(tmp_path, 1.0)
    models = ensure_demo().models
    flow = dataflow_file(tmp_path / "dataflow.yaml", window=4, extractors=2)
    results, ways, want = {}, {}, in_process(models, camera, images)
    for mode in ("buffers", "zenoh", "off"):
        r = soak(len(images), images, camera, models, window=4, warmup=0, sample_every=100, report_every=1000,
                 dataflow=str(flow), raw=True, shared_memory=mode)
        assert r.exit_code == 0 and (r.completed, r.dropped) == (len(images), []), "\n".join(r.stderr)
        results[mode] = objects_by_image(r)
        ways[mode] = [line for line in r.stderr if "]: large messages (" in line]
        assert_same([r.first_printed[str(p)] for p in images], want)
    assert results["buffers"] == results["zenoh"] == results["off"]
    extraction = [w for w in ways["buffers"] if w.startswith("moped[extraction.")]
    assert len(extraction) == 2 and all(" 0 over the network" in w for w in extraction), ways["buffers"]
    received = sum(int(w.split("received ")[1].split()[0]) for w in extraction)
    assert received == len(images)  # every frame through shared memory
    off = [w for w in ways["off"] if w.startswith("moped[extraction.")]
    assert len(off) == 2 and all("received 0 through shared memory" in w for w in off), ways["off"]


def test_a_graph_without_shared_memory_sends_its_large_messages_as_bytes(tmp_path):
    """Processes that cannot make a pool (here a file size limit, which caps shared-memory segments too;
    /dev/shm full does the same) say so once each and send their large messages as bytes: the graph gives
    the same results as with shared memory off."""
    import resource
    import signal
    from test_refused_files import DEMO_CAMERA, moped

    def no_segments():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))

    demo = ensure_demo()
    args = ("launch", "--listen", "tcp/127.0.0.1:0", "--json", "--source", f"images:{demo.images}", "--models",
            demo.models, *DEMO_CAMERA, "--seed", "0")
    limited = moped(*args, "--shared-memory", "buffers", preexec_fn=no_segments, timeout=300)
    off = moped(*args, "--shared-memory", "off", timeout=300)
    assert limited.returncode == off.returncode == 0, limited.stderr
    def objects(done):
        return {r["image"]: r["objects"] for r in map(json.loads, done.stdout.splitlines())}
    assert objects(limited) == objects(off) and len(objects(off)) == len(list(demo.images.iterdir()))
    warned = [line for line in limited.stderr.splitlines() if "shared memory: no pool" in line]
    assert warned and all(line.endswith("large messages go as bytes") for line in warned), limited.stderr
    assert len({line.split("]")[0] for line in warned}) == len(warned)  # once per process
