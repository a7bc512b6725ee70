"""``moped launch`` and ``moped worker``: start the zenoh graph of stage processes, stream frames, print
results, stop cleanly.

The launcher opens the one listening zenoh router (``zenoh.listen`` of dataflow.yaml, loopback by
default); every stage process connects to it as a client (multicast scouting off). It waits for every
process's liveliness token, then starts the source; results are printed by the sink in frame order.
End of input, Ctrl-C or SIGTERM stop every process (SIGTERM, then SIGKILL after a grace period).
A node of the user's own (a ``path`` in dataflow.yaml) runs as ``python PATH ARGS`` beside the stages
(``user_node_command``, stages.user_node) and is waited for, restarted and stopped like them.

A stage process that dies is restarted (``Supervisor``), after a back-off that doubles with each restart
within a minute. Once it is live again the launcher says so on ``control/restarted``: the source then
sends its frames in flight again, or reports them dropped. A restarted source skips the frames already
finished; a restarted sink resumes after the last frame printed, given the results it missed, which the
launcher keeps until the sink has printed them.
"""
from __future__ import annotations

import dataclasses
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from common.detect.camera import Camera
from common.detect.config import ConfigError, DetectorConfig, parse_set_options
from common.wire.messages import (Detections, EndOfStream, FrameDropped, GraphInfo, MessageError, SinkProgress,
                             StageRestarted, decode, encode)
from common.models.database import ModelDatabase, database_hash, snapshot_database
from common.wire.topics import SCALABLE, Topics
from launcher.dataflow import USER_STAGE, Dataflow, DataflowError, NodeDef, load_dataflow
from stages.node import ConnectError, HeldResults, JoinError, NodeSpec, open_client, session_config
from stages.shared_memory import DEFAULT_MODE as DEFAULT_SHARED_MEMORY, MODES as SHARED_MEMORY_MODES
from stages.source import EXTERNAL

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATAFLOW = ROOT / "dataflow.yaml"
STAGE_MODULES = {"source": "stages.source", "extraction": "stages.extraction", "matching": "stages.matching",
                 "clustering": "stages.clustering", "coarse": "stages.worker", "merging": "stages.merging",
                 "fine": "stages.worker", "filtering": "stages.filtering", "sink": "stages.sink",
                 "viewer": "stages.viewer", "ros2": "stages.ros2"}
VIEWER = "viewer"  # the Foxglove live view's node (moped launch --foxglove), beside the sink


def log(text: str) -> None:
    sys.stderr.write(f"moped: {text}\n")  # one write: lines of processes sharing stderr never mix
    sys.stderr.flush()


def free_endpoint(endpoint: str) -> str:
    """``tcp/HOST:0`` with a free port filled in (zenoh needs the port to tell the children)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if port != "0":
        return endpoint
    with socket.socket() as s:
        s.bind((host.strip("[]"), 0))
        return f"{proto}/{host}:{s.getsockname()[1]}"


def user_node_command(spec: NodeSpec) -> tuple[list[str], str, dict]:
    """How a node of the user's own runs: ``python PATH ARGS`` in the dataflow file's folder, with its ``env``
    added, the project on ``PYTHONPATH`` and its configuration (JSON) in ``MOPED_NODE_CONFIG``."""
    from stages.user_node import CONFIG_ENV
    options = spec.options
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **options["env"]}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    env[CONFIG_ENV] = json.dumps({
        "endpoint": spec.endpoint, "prefix": spec.prefix, "run": spec.run, "database": spec.database,
        "credentials": spec.credentials, "node": spec.node, "inputs": options["inputs"],
        "outputs": options["outputs"], "queue_size": spec.queue_size, "queue_sizes": options["queue_sizes"],
        "queue_policy": spec.queue_policy})
    return [sys.executable, options["path"], *options["args"]], options["cwd"], env


class Graph:
    """The processes of one dataflow run, started from a validated Dataflow."""

    def __init__(self, flow: Dataflow, db: ModelDatabase, camera: Camera, config: dict, source: str,
                 as_json: bool = False, frames: int = 0, cv_threads: int = 1, record: str | None = None,
                 live_fps: float = 0.0, connect: str | None = None, foxglove: str | None = None,
                 foxglove_wait: float = 0.0, ros2: int | None = None, transport_report: bool = False):
        # One run id per launch, one database per run: every stage loads the launcher's snapshot of it and
        # every message names both, so neither a process of another graph nor a changed models folder can
        # slip into this run's results.
        self.run_id, self.database = secrets.token_hex(8), database_hash(db)
        # The source's end of stream carries a secret only the source and sink know (none from outside).
        self.end_token = "" if source == EXTERNAL else secrets.token_hex(8)
        self.model_names, self.models = db.names, str(snapshot_database(db, self.database))
        self.flow, self.camera, self.config = flow, camera, config
        self.source, self.as_json, self.frames, self.cv_threads = source, as_json, frames, cv_threads
        self.transport_report = transport_report
        self.record, self.recording, self.live_fps = record, None, live_fps
        self.foxglove, self.foxglove_wait = foxglove, foxglove_wait  # the live view's [HOST:]PORT, if any
        self._stopping = threading.Event()  # set by a signal while the graph starts (Graph.run)
        # The graph's router: its own, listening (``zenoh.listen``), or one already running that it joins.
        self.connect = connect
        self.ros2 = ros2  # a ROS 2 domain: the graph's results published as rmw_zenoh does (stages.ros2)
        self.endpoint = connect or free_endpoint(flow.listen)
        self.topics = Topics(flow.prefix, self.run_id)
        self.processes: dict[str, subprocess.Popen] = {}
        self.specs: dict[str, NodeSpec] = {}
        self.session = None
        self.progress = FrameProgress(self.topics, self.database)
        self._alive: set[str] = set()
        self._lock = threading.Lock()

    def spec(self, node_id: str, stage: str, queue_size: int, policy: str, **options) -> NodeSpec:
        deadlines = {p: self.flow.timeout_s(p) for p in ("coarse", "fine")}
        return NodeSpec(node_id, stage, self.endpoint, self.flow.prefix, queue_size, policy,
                        self.config, self.models, self.camera.to_dict(),
                        {"cv_threads": self.cv_threads, "deadlines": deadlines,
                         "shared_memory": self.flow.shared_memory, "transport_report": self.transport_report,
                         **options},
                        self.flow.credentials or "", self.run_id, self.database)

    def user_spec(self, node: NodeDef) -> NodeSpec:
        """A node of the user's own: its inputs' and outputs' key expressions, from the dataflow's wiring."""
        return NodeSpec(node=node.id, stage=USER_STAGE, endpoint=self.endpoint, prefix=self.flow.prefix,
                        queue_size=node.queue_size, queue_policy=node.queue_policy,
                        credentials=str(Path(self.flow.credentials).resolve()) if self.flow.credentials else "",
                        run=self.run_id, database=self.database,
                        options={"path": node.path, "args": node.args, "env": node.env,
                                 "cwd": self.flow.folder or str(ROOT), "inputs": self.flow.input_topics(node),
                                 "outputs": self.flow.output_topics(node),
                                 "queue_sizes": {k: node.input_queues.get(k, node.queue_size) for k in node.inputs}})

    def spawn(self, spec: NodeSpec) -> subprocess.Popen:
        if spec.stage == USER_STAGE:  # its stdout goes to stderr: the launcher's stdout is the sink's results
            cmd, cwd, env = user_node_command(spec)
            proc = subprocess.Popen(cmd, cwd=cwd, env=env, start_new_session=True, stdout=2)
        else:
            cmd = [sys.executable, "-m", STAGE_MODULES[spec.stage], "--spec", json.dumps(dataclasses.asdict(spec))]
            proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True)
        self.processes[spec.node], self.specs[spec.node] = proc, spec
        return proc

    def is_alive(self, node: str) -> bool:
        with self._lock:
            return node in self._alive

    def _on_token(self, sample) -> None:
        node = str(sample.key_expr)[len(self.topics.alive("")) + 1:]
        with self._lock:
            (self._alive.add if sample.kind == zenoh.SampleKind.PUT else self._alive.discard)(node)

    def wait_alive(self, nodes: list[str], timeout: float = 120.0) -> None:
        deadline = time.time() + timeout
        while True:
            with self._lock:
                missing = sorted(set(nodes) - self._alive)
            if not missing:
                return
            for name, proc in self.processes.items():
                if proc.poll() is not None:
                    raise RuntimeError(f"stage {name} exited with code {proc.returncode} while starting")
            if time.time() > deadline:
                raise RuntimeError(f"stages not live after {timeout:.0f} s: {', '.join(missing)}")
            if self._stopping.is_set():
                raise KeyboardInterrupt
            time.sleep(0.05)

    def start(self) -> subprocess.Popen:
        """Open the router (or join the one at ``connect``), start every stage, wait for them, start the
        source; returns the sink process."""
        if self.connect:
            try:
                self.session = open_client(self.connect, self.flow.credentials,
                                           shared_memory=self.flow.shared_memory)
            except ConnectError as exc:
                raise RuntimeError(str(exc)) from None
        else:
            try:
                self.session = zenoh.open(session_config("router", listen=[self.endpoint],
                                                         credentials=self.flow.credentials,
                                                         shared_memory=self.flow.shared_memory))
            except zenoh.ZError as exc:
                raise RuntimeError(f"cannot listen on {self.endpoint}: {str(exc).split(' at ')[0]} "
                                   f"(another graph running? use --listen tcp/127.0.0.1:0)") from None
        self._tokens = self.session.liveliness().declare_subscriber(self.topics.all_alive(), self._on_token,
                                                                    history=True)
        # A process attached from another machine needs no files: the graph serves the database's snapshot
        # (an archive, by its sha256, stages.serving), the camera, the configuration and the deadlines.
        from stages.serving import blob_sha, database_archive, serve_blobs
        archive = database_archive(Path(self.models))
        self.database_blob = blob_sha(archive)
        self._blobs = serve_blobs(self.session, self.topics, {self.database_blob: archive})
        deadlines = {p: self.flow.timeout_s(p) for p in ("coarse", "fine")}
        info = encode(GraphInfo(self.run_id, self.database, self.model_names, config=dict(self.config),
                                camera=self.camera.to_dict(), deadlines=deadlines, database_blob=self.database_blob),
                      self.run_id, self.database)
        self._info = self.session.declare_queryable(self.topics.graph,
                                                    lambda query: query.reply(query.key_expr, info))
        self.progress.follow(self.session)
        login = f" --credentials {self.flow.credentials}" if self.flow.credentials else ""
        joined = "joined the router at" if self.connect else "listening on"
        log(f"graph {joined} {self.endpoint} (run {self.run_id}, database {self.database[:12]}; "
            f"attach workers with: moped worker --connect {self.endpoint}{login})")
        if self.record:
            from launcher.recording import models_by_name, start_recording
            self.recording = start_recording(self.session, self.record, self.flow.prefix, [],
                                             models_by_name(self.models), self.camera)
        expected, sink = [], None
        for node in self.flow.nodes:
            if node.stage == "source":
                continue
            if node.path is not None:  # a node of the user's own
                self.spawn(self.user_spec(node))
                expected.append(node.id)
                continue
            for r in range(node.replicas):
                node_id = node.id if node.replicas == 1 else f"{node.id}.{r}"
                options = {"json": self.as_json, "end_token": self.end_token} if node.stage == "sink" else {}
                proc = self.spawn(self.spec(node_id, node.stage, node.queue_size, node.queue_policy, **options))
                expected.append(node_id)
                sink = proc if node.stage == "sink" else sink
        if self.foxglove:  # the live view: its own process, an inbox that drops the oldest (stages.viewer)
            self.spawn(self.spec(VIEWER, VIEWER, 1, "drop-oldest", foxglove=self.foxglove,
                                 wait_s=self.foxglove_wait))
            expected.append(VIEWER)
        if self.ros2 is not None:  # an observer too: its inbox drops its oldest rather than hold the graph up
            self.spawn(self.spec("ros2", "ros2", 4, "drop-oldest", domain=self.ros2))
            expected.append("ros2")
        self.wait_alive(expected, 120.0 + self.foxglove_wait)
        src = self.flow.node("source")
        self.spawn(self.spec(src.id, "source", src.queue_size, src.queue_policy, source=self.source,
                             end_token=self.end_token,
                             frames=self.frames, live_fps=self.live_fps,
                             frame_timeout_s=self.flow.timeout_s("source")))
        if self.source == EXTERNAL:  # the source relays what comes on input/frames
            self.wait_alive([src.id])
            log(f"graph ready, frames from outside on {self.topics.ingress} (e.g. moped replay FILE "
                f"--connect {self.endpoint})")
        return sink

    def stop(self, grace: float = 5.0) -> None:
        """SIGTERM every process, SIGKILL what is left after ``grace`` seconds, close the router. The workers
        go last, so that no scheduler sees its workers leave and reports frames it is giving up anyway."""
        workers = [n for n, spec in self.specs.items() if spec.stage in ("coarse", "fine")]
        self._terminate([n for n in self.processes if n not in workers], grace)
        self._terminate(workers, grace)
        recording, self.recording = self.recording, None
        try:
            if recording is not None:
                recording.close(settle_s=0.2)  # RecordingError when writing failed: the run fails with it
                log(f"recorded {recording.received} messages to {self.record}")
        finally:
            if self.session is not None:
                self.session.close()
                self.session = None

    def _terminate(self, names: list[str], grace: float) -> None:
        for name in names:
            if self.processes[name].poll() is None:
                self.processes[name].send_signal(signal.SIGTERM)
        deadline = time.time() + grace
        for name in names:
            try:
                self.processes[name].wait(max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                log(f"stage {name} did not stop in {grace:.0f} s: killed")
                self.processes[name].kill()
                self.processes[name].wait()

    def run(self) -> int:
        """Start, wait for the sink to print every frame (or a stop signal), stop. Exit code 0; a recording
        that fails stops the run, which raises its RecordingError."""
        stop = self._stopping
        previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            try:
                self.start()
            except KeyboardInterrupt:  # Ctrl-C or SIGTERM while starting: a clean stop all the same
                return 0
            supervisor = Supervisor(self)
            while not stop.is_set() and not supervisor.finished():
                supervisor.step()
                if self.recording is not None and self.recording.error:
                    break  # a run that can no longer be recorded stops; stop() raises the error
                stop.wait(0.1)
            return 0
        finally:
            try:
                self.stop()
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)


class FrameProgress:
    """What the launcher sees of the frames (on its router session): which are finished, how far the sink
    has printed, and the results the sink has not printed yet (to give a restarted sink)."""

    def __init__(self, topics: Topics, database: str):
        self.topics, self.database = topics, database
        self.finished_below = 0        # every frame before this one is finished ...
        self.finished: set[int] = set()  # ... and so are these, after it (bounded by the frames in flight)
        self.printed = 0
        self.unprinted = HeldResults()  # frame id -> (key, payload), for a restarted sink
        self.end: tuple[str, bytes] | None = None
        self._lock = threading.Lock()

    def follow(self, session: zenoh.Session) -> None:
        self._expect = {self.topics.detections: Detections, self.topics.dropped: FrameDropped,
                        self.topics.end: EndOfStream, self.topics.printed: SinkProgress}
        self._subs = [session.declare_subscriber(key, self._on_sample) for key in self._expect]

    def _on_sample(self, sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        try:
            msg = decode(payload, key, self._expect.get(key), self.topics.run, self.database)
        except MessageError as exc:
            if key == self.topics.printed:  # the launcher is its only reader
                log(f"dropped a message: {exc}")
            return  # the stages that consume the others log it
        with self._lock:
            if isinstance(msg, SinkProgress):
                self.printed = max(self.printed, msg.next_frame)
                for frame_id in self.unprinted.below(self.printed):
                    self.unprinted.pop(frame_id)
            elif key == self.topics.end:
                self.end = (key, payload)
            elif msg.frame_id >= self.finished_below + self.unprinted.horizon:
                log(f"ignored a result: frame {msg.frame_id} is not within {self.unprinted.horizon} frames of "
                    f"frame {self.finished_below}: not a frame of this run")
            else:
                self._finish(msg.frame_id)
                if msg.frame_id >= self.printed:
                    refused = self.unprinted.add(msg.frame_id, (key, payload), len(payload), self.printed)
                    if refused:
                        log(f"a result not kept for a restarted sink: {refused}")

    def _finish(self, frame_id: int) -> None:
        if frame_id >= self.finished_below:
            self.finished.add(frame_id)
        while self.finished_below in self.finished:
            self.finished.remove(self.finished_below)
            self.finished_below += 1

    def source_resume(self, window: int) -> dict:
        """Where a restarted source takes over: the frames finished, and the first id a live source uses."""
        with self._lock:
            last = max(self.finished, default=self.finished_below - 1)
            return {"below": self.finished_below, "done": sorted(self.finished), "next": last + 1 + window}

    def replay_to_sink(self, session: zenoh.Session) -> int:
        """Publish again the results the sink has not printed (and the end of stream); how many."""
        with self._lock:
            pending = self.unprinted.in_order() + ([self.end] if self.end else [])
        for key, payload in pending:
            session.put(key, payload)
        return len(pending)


class Supervisor:
    """Watches the stage processes of a running Graph and restarts any that dies, with back-off.

    The n-th restart of a node within ``WINDOW_S`` waits ``BACKOFF_S * 2**(n-1)`` (at most ``MAX_WAIT_S``);
    a node that dies ``MAX_RESTARTS`` times within ``WINDOW_S`` stops the graph. The graph is finished when
    the sink exits by itself, done."""

    BACKOFF_S, MAX_WAIT_S, WINDOW_S, MAX_RESTARTS = 0.5, 8.0, 60.0, 5

    def __init__(self, graph: Graph):
        self.graph = graph
        self.deaths: dict[str, list[float]] = {}
        self.due: dict[str, tuple[float, str]] = {}        # node -> (restart time, exit reason)
        self.starting: dict[str, tuple[str, int]] = {}     # node -> (exit reason, restart number), until live
        self.sink = next(n for n, spec in graph.specs.items() if spec.stage == "sink")
        self.source_done = False

    def finished(self) -> bool:
        return self.graph.processes[self.sink].poll() == 0 and self.sink not in self.due

    def step(self) -> None:
        now = time.time()
        for name, proc in list(self.graph.processes.items()):
            code = proc.poll()
            if code is None or name in self.due:
                continue
            spec = self.graph.specs[name]
            if code == 0 and spec.stage in ("source", "sink", USER_STAGE):  # done
                self.source_done |= spec.stage == "source"
                continue
            self._died(name, code, now)
        for name, (when, reason) in list(self.due.items()):
            if now >= when:
                del self.due[name]
                self._restart(name, reason)
        for name, (reason, n) in list(self.starting.items()):
            if self.graph.is_alive(name):
                del self.starting[name]
                self._announce(name, reason, n)

    def _died(self, name: str, code: int, now: float) -> None:
        reason = f"signal {-code}" if code < 0 else f"exit code {code}"
        self.starting.pop(name, None)
        deaths = [t for t in self.deaths.get(name, []) if now - t < self.WINDOW_S] + [now]
        self.deaths[name] = deaths
        if len(deaths) >= self.MAX_RESTARTS:
            raise RuntimeError(f"stage {name} died {len(deaths)} times in {self.WINDOW_S:g} s ({reason}); "
                               f"giving up")
        wait = min(self.BACKOFF_S * 2 ** (len(deaths) - 1), self.MAX_WAIT_S)
        log(f"stage {name} died ({reason}); restart {len(deaths)} in {wait:g} s")
        self.due[name] = (now + wait, reason)

    def _restart(self, name: str, reason: str) -> None:
        spec = self.graph.specs[name]
        options = dict(spec.options)
        if spec.stage == "source":
            options["resume"] = self.graph.progress.source_resume(spec.queue_size)
        elif spec.stage == "sink":
            options["resume_next"] = self.graph.progress.printed
        self.graph.spawn(dataclasses.replace(spec, options=options))
        self.starting[name] = (reason, len(self.deaths[name]))

    def _announce(self, name: str, reason: str, n: int) -> None:
        spec = self.graph.specs[name]
        log(f"stage {name} is live again (restart {n})")
        if spec.stage == USER_STAGE:
            return  # no stage waits on a node of the user's own
        if spec.stage == "sink":
            sent = self.graph.progress.replay_to_sink(self.graph.session)
            log(f"gave the restarted sink {sent} results it had not printed")
        elif spec.stage != "source" and spec.stage not in SCALABLE:  # their work was sent again already
            self.graph.session.put(self.graph.topics.restarted, encode(StageRestarted(name, spec.stage, reason, n),
                                                                       self.graph.run_id, self.graph.database))


def foxglove_address(args) -> str | None:
    """``--foxglove [HOST:]PORT`` checked (a port in use fails in one line, before any process starts)."""
    from launcher.cli import fail
    if not getattr(args, "foxglove", None):
        return None
    from stages.viewer import AddressError, check_address
    try:
        host, port = check_address(args.foxglove)
    except AddressError as exc:
        fail(str(exc))
    return f"{host}:{port}"


def add_foxglove_options(p, what: str = "the graph's frames and results") -> None:
    from stages.viewer import DEFAULT_ADDRESS
    p.add_argument("--foxglove", nargs="?", const=DEFAULT_ADDRESS, metavar="[HOST:]PORT",
                   help=f"serve {what} live to the Foxglove app (a WebSocket server, default {DEFAULT_ADDRESS}; "
                        f"connect to ws://HOST:PORT)")


def check_credentials(path: str | None) -> None:
    """Fail with one line when a given credentials file is unusable (before any process starts)."""
    from common.wire.access import AccessError, read_credentials
    from launcher.cli import fail
    if path:
        try:
            read_credentials(path)
        except AccessError as exc:
            fail(str(exc))


def cmd_launch(args) -> int:
    from launcher.cli import camera_from_args, fail
    from launcher.demo import ensure_demo
    try:
        flow = load_dataflow(args.dataflow or DEFAULT_DATAFLOW)
    except DataflowError as exc:
        fail(str(exc))
    if args.listen:
        flow.listen = args.listen
    if args.credentials:
        flow.credentials = args.credentials
    if args.shared_memory:
        flow.shared_memory = args.shared_memory
    check_credentials(flow.credentials)
    models, camera, source = args.models or flow.models, camera_from_args(args), args.source
    if camera is None and flow.camera:
        from common.detect.camera import CameraError, load_camera
        try:
            camera = load_camera(flow.camera, rectified=args.rectified or None)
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
    from common.models.database import ModelError, load_database
    try:
        db, errors = load_database(str(models))  # once per run: the stages load its snapshot
    except ModelError as exc:
        fail(str(exc))
    for line in errors:
        log(line)
    if not db.models:
        fail(f"model database {models}: no loadable models")
    overrides = {**flow.config, **parse_set_options(args.set)}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.matcher is not None:
        overrides["matching.mode"] = args.matcher
    try:
        DetectorConfig().with_overrides(overrides)  # reject a bad key here, before any process starts
    except ConfigError as exc:
        fail(f"{args.dataflow or DEFAULT_DATAFLOW}: config: {exc}")
    foxglove = foxglove_address(args)
    from common.recording.mcap_file import RecordingError
    try:
        graph = Graph(flow, db, camera, overrides, source, args.json, args.frames, args.cv_threads,
                      args.record, args.live_fps, args.connect, foxglove, args.foxglove_wait,
                      ros2=args.ros2, transport_report=args.transport_report)
        return graph.run()
    except (RuntimeError, RecordingError, ModelError) as exc:
        fail(str(exc))


ATTACHABLE = ("extraction", "matching", "coarse", "fine", "all")


def worker_stage(args) -> str:
    """The stage ``moped worker`` runs: ``--stage``, or ``--pass`` (the worker passes' older name; ``both``
    is one RANSAC/LM worker serving both passes, the default)."""
    from launcher.cli import fail
    if args.stage and args.passes and args.stage != args.passes:
        fail(f"--stage {args.stage} and --pass {args.passes} disagree: give one")
    return args.stage or args.passes or "both"


def cmd_worker(args) -> int:
    """Attach one process of a scalable stage to a running graph (on this machine or another): extraction,
    matching or a RANSAC/LM worker; ``all`` starts one of each (a worker serving both passes) and stops them
    together. The graph serves what each needs (database, camera, configuration), so nothing is copied."""
    from launcher.cli import fail
    stage = worker_stage(args)
    if stage == "all":
        return attach_all(args)
    worker_id = args.id or f"{socket.gethostname()}-{os.getpid()}"
    check_credentials(args.credentials)
    passes = ["coarse", "fine"] if stage == "both" else [stage]
    stage = "coarse" if stage == "both" else stage
    name = f"worker-{worker_id}" if stage in ("coarse", "fine") else f"{stage}-{worker_id}"
    spec = NodeSpec(name, stage, args.connect, args.prefix,
                    options={"worker_id": worker_id, "passes": passes, "cv_threads": args.cv_threads,
                             "connect_wait_s": args.connect_wait, "shared_memory": args.shared_memory},
                    credentials=args.credentials or "")
    import importlib
    import cv2
    cv2.setNumThreads(args.cv_threads)
    module = importlib.import_module(STAGE_MODULES[stage])
    log(f"{' and '.join(passes) if stage in ('coarse', 'fine') else stage} process {worker_id} attaching to "
        f"{args.connect}")
    try:
        module.run(spec)  # joins the graph running there: its run id, database, camera and configuration
    except (ConnectError, JoinError) as exc:
        fail(str(exc))
    return 0


def attach_all(args) -> int:
    """``moped worker --stage all``: one extraction, one matching and one worker process (both passes), each
    a ``moped worker`` of its own; a signal is passed on to them, and the exit code is the worst of theirs."""
    common = ["--connect", args.connect, "--prefix", args.prefix, "--connect-wait", str(args.connect_wait),
              "--cv-threads", str(args.cv_threads), "--shared-memory", args.shared_memory] + \
        (["--credentials", args.credentials] if args.credentials else [])
    children = []
    for stage in ("extraction", "matching", "both"):
        ids = ["--id", f"{args.id}-{stage}"] if args.id else []
        flag = ["--pass", "both"] if stage == "both" else ["--stage", stage]
        children.append(subprocess.Popen([sys.executable, "-m", "launcher.cli", "worker", *flag, *common, *ids]))

    def pass_on(sig, _frame):
        for child in children:
            if child.poll() is None:
                child.send_signal(sig)
    previous = {sig: signal.signal(sig, pass_on) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        codes = [child.wait() for child in children]
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return max(codes, key=abs)


def add_commands(sub) -> None:
    from launcher.cli import add_connect_options, add_detector_options
    p = sub.add_parser("launch", help="run the dataflow graph (no arguments: the embedded demo input)")
    p.add_argument("dataflow", nargs="?", help=f"dataflow file (default {DEFAULT_DATAFLOW.name})")
    p.add_argument("--source", help="images:DIR_OR_GLOB, video:FILE, camera:INDEX, mcap:FILE (a recording's "
                   "frames) or external (no source: frames come from moped replay)")
    p.add_argument("--record", metavar="OUT.mcap", help="record every message of the run to an mcap file")
    p.add_argument("--json", action="store_true", help="one JSON object per line per frame")
    p.add_argument("--frames", type=int, default=0, help="stop after N frames")
    p.add_argument("--live-fps", type=float, default=0.0, metavar="FPS",
                   help="treat the source as a live camera at FPS frames per second: when the graph is busy "
                        "the newest frame wins and older ones are reported dropped")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--listen", help="the router's endpoint, overriding dataflow.yaml (e.g. tcp/127.0.0.1:0)")
    where.add_argument("--connect", metavar="EP", help="join the zenoh router already running at EP (another "
                       "robot's, another graph's) instead of opening one; give each graph there its own prefix")
    p.add_argument("--credentials", metavar="FILE", help="user:password lines: only these users may join "
                   "(overrides zenoh.credentials of dataflow.yaml; see README, Access)")
    p.add_argument("--cv-threads", type=int, default=1,
                   help="OpenCV threads per stage process (1 suits pipelining; the cores for one frame at a time)")
    p.add_argument("--shared-memory", choices=SHARED_MEMORY_MODES, help="zenoh shared memory for large messages "
                   "between processes of one machine: buffers (default: each stage's own pool), zenoh (zenoh's "
                   "16 MiB pool) or off (TCP); overrides zenoh.shared_memory of dataflow.yaml")
    p.add_argument("--transport-report", action="store_true",
                   help="each stage says at its end how its large messages went (shared memory or the network)")
    p.add_argument("--ros2", nargs="?", type=int, const=0, default=None, metavar="DOMAIN",
                   help="publish images, camera info, TF and detections to ROS 2 as rmw_zenoh does, in ROS domain "
                        "DOMAIN (default 0); with --connect to an rmw_zenohd router, ROS 2 nodes subscribe directly")
    add_foxglove_options(p)
    p.add_argument("--foxglove-wait", type=float, default=0.0, metavar="S",
                   help="with --foxglove: hold the frames until a Foxglove client subscribes (at most S seconds)")
    add_detector_options(p, models_required=False)
    p.set_defaults(func=cmd_launch)
    p = sub.add_parser("worker", help="attach one more process of a scalable stage to a running graph")
    add_connect_options(p)
    p.add_argument("--stage", choices=ATTACHABLE, help="extraction, matching, a worker of the coarse or fine pass, "
                   "or all: one extraction, one matching and one worker of both passes (default: a worker of "
                   "both passes)")
    p.add_argument("--pass", dest="passes", choices=["coarse", "fine", "both"],
                   help="the worker passes to serve (an alias of --stage coarse|fine; both: one worker for both)")
    p.add_argument("--cv-threads", type=int, default=1, help="OpenCV threads of the process (default 1)")
    p.add_argument("--prefix", default="moped/")
    p.add_argument("--id", help="worker id (default HOST-PID)")
    p.add_argument("--shared-memory", choices=SHARED_MEMORY_MODES, default=DEFAULT_SHARED_MEMORY,
                   help="zenoh shared memory with the graph's processes on this machine (default buffers; "
                        "another machine's are reached over the network whatever it is)")
    p.set_defaults(func=cmd_worker)
