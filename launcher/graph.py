"""``moped launch`` and ``moped worker``: start the zenoh graph of stage processes, stream frames, print
results, stop cleanly.

The launcher opens the one listening zenoh router (``zenoh.listen`` of dataflow.yaml, loopback by
default); every stage process connects to it as a client (multicast scouting off). It waits for every
process's liveliness token, then starts the source; results are printed by the sink in frame order.
End of input, Ctrl-C or SIGTERM stop every process (SIGTERM, then SIGKILL after a grace period).
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from common.camera import Camera
from common.config import ConfigError, DetectorConfig, parse_set_options
from common.topics import Topics
from launcher.dataflow import Dataflow, DataflowError, load_dataflow
from stages.node import NodeSpec, session_config
from stages.source import EXTERNAL

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATAFLOW = ROOT / "dataflow.yaml"
STAGE_MODULES = {"source": "stages.source", "extraction": "stages.extraction", "matching": "stages.matching",
                 "clustering": "stages.clustering", "coarse": "stages.worker", "merging": "stages.merging",
                 "fine": "stages.worker", "filtering": "stages.filtering", "sink": "stages.sink"}


def log(text: str) -> None:
    print(f"moped: {text}", file=sys.stderr, flush=True)


def free_endpoint(endpoint: str) -> str:
    """``tcp/HOST:0`` with a free port filled in (zenoh needs the port to tell the children)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if port != "0":
        return endpoint
    with socket.socket() as s:
        s.bind((host.strip("[]"), 0))
        return f"{proto}/{host}:{s.getsockname()[1]}"


class Graph:
    """The processes of one dataflow run, started from a validated Dataflow."""

    def __init__(self, flow: Dataflow, models: str, camera: Camera, config: dict, source: str,
                 as_json: bool = False, frames: int = 0, cv_threads: int = 1, record: str | None = None):
        self.flow, self.models, self.camera, self.config = flow, models, camera, config
        self.source, self.as_json, self.frames, self.cv_threads = source, as_json, frames, cv_threads
        self.record, self.recording = record, None
        self.endpoint = free_endpoint(flow.listen)
        self.topics = Topics(flow.prefix)
        self.processes: list[tuple[str, subprocess.Popen]] = []
        self.worker_nodes = {n.id for n in flow.nodes if n.stage in ("coarse", "fine")}
        self.session = None
        self._alive: set[str] = set()
        self._lock = threading.Lock()

    def spec(self, node_id: str, stage: str, replica: int, queue_size: int, policy: str, **options) -> NodeSpec:
        replicas = {n.stage: n.replicas for n in self.flow.nodes}
        return NodeSpec(node_id, stage, self.endpoint, self.flow.prefix, replica, replicas, queue_size, policy,
                        self.config, self.models, self.camera.to_dict(), {"cv_threads": self.cv_threads, **options})

    def spawn(self, spec: NodeSpec) -> subprocess.Popen:
        cmd = [sys.executable, "-m", STAGE_MODULES[spec.stage], "--spec", json.dumps(dataclasses.asdict(spec))]
        proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True)
        self.processes.append((spec.node, proc))
        return proc

    def _on_token(self, sample) -> None:
        node = str(sample.key_expr)[len(self.topics.alive("")):]
        with self._lock:
            (self._alive.add if sample.kind == zenoh.SampleKind.PUT else self._alive.discard)(node)

    def wait_alive(self, nodes: list[str], timeout: float = 120.0) -> None:
        deadline = time.time() + timeout
        while True:
            with self._lock:
                missing = sorted(set(nodes) - self._alive)
            if not missing:
                return
            for name, proc in self.processes:
                if proc.poll() is not None:
                    raise RuntimeError(f"stage {name} exited with code {proc.returncode} while starting")
            if time.time() > deadline:
                raise RuntimeError(f"stages not live after {timeout:.0f} s: {', '.join(missing)}")
            time.sleep(0.05)

    def start(self) -> subprocess.Popen:
        """Open the router, start every stage, wait for them, start the source; returns the sink process."""
        try:
            self.session = zenoh.open(session_config("router", listen=[self.endpoint]))
        except zenoh.ZError as exc:
            raise RuntimeError(f"cannot listen on {self.endpoint}: {str(exc).split(' at ')[0]} "
                               f"(another graph running? use --listen tcp/127.0.0.1:0)") from None
        self._tokens = self.session.liveliness().declare_subscriber(self.topics.all_alive(), self._on_token,
                                                                    history=True)
        log(f"graph listening on {self.endpoint} (attach workers with: moped worker --connect {self.endpoint})")
        if self.record:
            from launcher.recording import models_by_name, start_recording
            self.recording = start_recording(self.session, self.record, self.flow.prefix, [],
                                             models_by_name(self.models), self.camera)
        expected, sink = [], None
        for node in self.flow.nodes:
            if node.stage == "source":
                continue
            for r in range(node.replicas):
                node_id = node.id if node.replicas == 1 else f"{node.id}.{r}"
                options = {"json": self.as_json} if node.stage == "sink" else {}
                proc = self.spawn(self.spec(node_id, node.stage, r, node.queue_size, node.queue_policy, **options))
                expected.append(node_id)
                sink = proc if node.stage == "sink" else sink
        self.wait_alive(expected)
        if self.source == EXTERNAL:
            log(f"graph ready, frames from outside (e.g. moped replay FILE --connect {self.endpoint})")
            return sink
        src = self.flow.node("source")
        self.spawn(self.spec(src.id, "source", 0, src.queue_size, src.queue_policy, source=self.source,
                             frames=self.frames))
        return sink

    def stop(self, grace: float = 5.0) -> None:
        """SIGTERM every process, SIGKILL what is left after ``grace`` seconds, close the router."""
        for _, proc in self.processes:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.time() + grace
        for name, proc in self.processes:
            try:
                proc.wait(max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                log(f"stage {name} did not stop in {grace:.0f} s: killed")
                proc.kill()
                proc.wait()
        if self.recording is not None:
            from common.recording import RecordingError
            try:
                self.recording.close(settle_s=0.2)
                log(f"recorded {self.recording.received} messages to {self.record}")
            except RecordingError as exc:
                log(f"error: {exc}")
            self.recording = None
        if self.session is not None:
            self.session.close()
            self.session = None

    def run(self) -> int:
        """Start, wait for the sink to print every frame (or a stop signal), stop. Exit code 0."""
        stop = threading.Event()
        previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            sink = self.start()
            workers_gone: set[str] = set()
            while not stop.is_set() and sink.poll() is None:
                for name, proc in self.processes:
                    if proc.poll() in (None, 0) or name in workers_gone:
                        continue
                    if name.split(".")[0] not in self.worker_nodes:
                        raise RuntimeError(f"stage {name} exited with code {proc.returncode}")
                    workers_gone.add(name)  # its clusters go to the other workers (stages.node.WorkerPool)
                    log(f"worker {name} exited with code {proc.returncode}")
                stop.wait(0.1)
            return 0
        finally:
            self.stop()
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def cmd_launch(args) -> int:
    from launcher.cli import camera_from_args, fail
    from launcher.demo import ensure_demo
    try:
        flow = load_dataflow(args.dataflow or DEFAULT_DATAFLOW)
    except DataflowError as exc:
        fail(str(exc))
    if args.listen:
        flow.listen = args.listen
    models, camera, source = args.models or flow.models, camera_from_args(args), args.source
    if camera is None and flow.camera:
        from common.camera import CameraError, load_camera
        try:
            camera = load_camera(flow.camera)
        except CameraError as exc:
            fail(str(exc))
    if models is None and source is None:
        demo = ensure_demo()
        log(f"embedded demo input: {demo.images} (models {demo.models})")
        models, camera, source = str(demo.models), camera or demo.camera, f"images:{demo.images}"
    missing = [name for name, value in (("--models", models), ("--camera or --intrinsics", camera),
                                        ("--source", source)) if value is None]
    if missing:
        fail(f"launch needs {', '.join(missing)} (or none of them, for the embedded demo)")
    from stages.source import SourceError, check_source
    try:
        check_source(source)
    except SourceError as exc:
        fail(str(exc))
    overrides = {**flow.config, **parse_set_options(args.set)}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.matcher is not None:
        overrides["matching.mode"] = args.matcher
    try:
        DetectorConfig().with_overrides(overrides)  # reject a bad key here, before any process starts
    except ConfigError as exc:
        fail(f"{args.dataflow or DEFAULT_DATAFLOW}: config: {exc}")
    from common.recording import RecordingError
    try:
        graph = Graph(flow, str(models), camera, overrides, source, args.json, args.frames, args.cv_threads,
                      args.record)
        return graph.run()
    except (RuntimeError, RecordingError) as exc:
        fail(str(exc))


def cmd_worker(args) -> int:
    """Attach one RANSAC/LM worker to a running graph (on this machine or another)."""
    passes = ["coarse", "fine"] if args.passes == "both" else [args.passes]
    worker_id = args.id or f"{socket.gethostname()}-{os.getpid()}"
    spec = NodeSpec(f"worker-{worker_id}", "coarse", args.connect, args.prefix,
                    options={"worker_id": worker_id, "passes": passes, "cv_threads": 1})
    from stages import worker
    log(f"worker {worker_id} serving {', '.join(passes)} on {args.connect}")
    worker.run(spec)
    return 0


def add_commands(sub) -> None:
    from launcher.cli import add_detector_options
    p = sub.add_parser("launch", help="run the dataflow graph (no arguments: the embedded demo input)")
    p.add_argument("dataflow", nargs="?", help=f"dataflow file (default {DEFAULT_DATAFLOW.name})")
    p.add_argument("--source", help="images:DIR_OR_GLOB, video:FILE, camera:INDEX, mcap:FILE (a recording's "
                   "frames) or external (no source: frames come from moped replay)")
    p.add_argument("--record", metavar="OUT.mcap", help="record every message of the run to an mcap file")
    p.add_argument("--json", action="store_true", help="one JSON object per line per frame")
    p.add_argument("--frames", type=int, default=0, help="stop after N frames")
    p.add_argument("--listen", help="the router's endpoint, overriding dataflow.yaml (e.g. tcp/127.0.0.1:0)")
    p.add_argument("--cv-threads", type=int, default=1,
                   help="OpenCV threads per stage process (1 suits pipelining; the cores for one frame at a time)")
    add_detector_options(p, models_required=False)
    p.set_defaults(func=cmd_launch)
    p = sub.add_parser("worker", help="attach one more RANSAC/LM worker to a running graph")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the graph's router endpoint")
    p.add_argument("--pass", dest="passes", choices=["coarse", "fine", "both"], default="both")
    p.add_argument("--prefix", default="moped/")
    p.add_argument("--id", help="worker id (default HOST-PID)")
    p.set_defaults(func=cmd_worker)
