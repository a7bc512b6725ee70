"""``moped record``, ``moped replay`` and ``moped trace info``: mcap recordings of a running graph, and their
zenoh side: ``LiveRecording`` (what a session receives, into a Recorder; ``moped launch --record`` uses it too)
and ``replay`` (a recording's messages published again). The file format is common.recording.mcap_file's."""
from __future__ import annotations

import json
import math
import os
import queue
import select
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from common.detect.camera import Camera
from common.recording.mcap_file import (MSGPACK, REPLAYABLE, Recorded, Recorder, RecordingError, RecordingReader,
                                        percentiles, trace_info)
from common.wire.messages import GraphInfo, MessageError, decode, restamp
from common.wire.topics import Topics
from stages.node import ConnectError, graph_info, open_client


def log(text: str) -> None:
    sys.stderr.write(f"moped: {text}\n")
    sys.stderr.flush()


def models_by_name(path: str) -> dict:
    """The models of a database folder by name (for the Foxglove boxes)."""
    from launcher.cli import load_models_or_fail
    return {m.name: m for m in load_models_or_fail(path).models}


def start_recording(session: zenoh.Session, out: str, prefix: str, topics: list[str], models: dict | None,
                    camera: Camera | None) -> LiveRecording:
    """Record ``topics`` (default: everything under ``prefix``) of ``session`` to ``out``."""
    keys = list(topics) or [Topics(prefix).everything]
    topic_filter(keys)
    metadata = {"prefix": prefix, "topics": " ".join(keys)}
    if camera is not None:
        metadata["camera"] = json.dumps(camera.to_dict())
    return LiveRecording(session, keys, Recorder(out, models, camera, metadata))


def _open_client(args) -> zenoh.Session:
    """The client session to the graph that ``add_connect_options``' arguments name, or one line and exit 2."""
    from common.wire.access import AccessError
    from launcher.cli import fail
    try:
        return open_client(args.connect, args.credentials, args.connect_wait)
    except (AccessError, ConnectError) as exc:
        fail(str(exc))


def _until_signal():
    """An Event set by SIGINT or SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def wait_to_start(stop: threading.Event) -> bool:
    """``--start-paused``: wait for Enter on stdin (a terminal user's key) or SIGUSR1 (a script's), True then;
    False on Ctrl-C or SIGTERM. Stdin at its end (``< /dev/null``, a service) leaves SIGUSR1 alone."""
    go = threading.Event()
    signal.signal(signal.SIGUSR1, lambda *_: go.set())
    try:
        fd = sys.stdin.fileno() if sys.stdin is not None else -1
    except (OSError, ValueError):
        fd = -1
    log(f"paused: press Enter to start (or kill -USR1 {os.getpid()})" if fd >= 0 else
        f"paused: kill -USR1 {os.getpid()} to start (no stdin to press Enter on)")
    while not go.is_set() and not stop.is_set():
        if fd < 0:
            go.wait(0.1)
            continue
        try:
            ready = select.select([fd], [], [], 0.1)[0]
            data = os.read(fd, 4096) if ready else None
        except OSError:
            data = b""
        if data:
            go.set()
        elif data == b"":  # the end of stdin: no Enter will come
            fd = -1
    return go.is_set() and not stop.is_set()


def cmd_record(args) -> int:
    from launcher.cli import camera_from_args, fail
    camera = camera_from_args(args)
    models = models_by_name(args.models) if args.models else None
    try:
        topic_filter(args.topics)
    except RecordingError as exc:
        fail(str(exc))
    stop = _until_signal()
    session = _open_client(args)
    try:
        try:
            live = start_recording(session, args.out, args.prefix, args.topics, models, camera)
        except RecordingError as exc:
            fail(str(exc))
        log(f"recording {', '.join(args.topics) or Topics(args.prefix).everything} from {args.connect} "
            f"to {args.out} (Ctrl-C to stop)")
        while not stop.wait(0.2) and live.error is None:  # a failed write ends the recording at once
            pass
        try:
            live.close()
        except RecordingError as exc:
            fail(str(exc))
    finally:
        session.close()
    counts = live.recorder.counts
    log(f"recorded {live.received} messages ({sum(counts.values())} with the Foxglove views) on "
        f"{len(counts)} topics to {args.out}")
    return 0


def cmd_replay(args) -> int:
    from launcher.cli import fail
    if not (math.isfinite(args.rate) and args.rate > 0):
        fail(f"--rate {args.rate}: must be a positive number")
    if not (math.isfinite(args.start) and args.start >= 0):
        fail(f"--start-offset {args.start}: must be a number of seconds >= 0")
    try:
        topic_filter(args.topics)
        topic_filter(args.exclude_topics, "--exclude-topics")
    except RecordingError as exc:
        fail(str(exc))
    if not Path(args.file).is_file():
        fail(f"recording {args.file}: no such file")
    stop = _until_signal()
    session, viewer = _open_client(args), None
    try:
        try:
            graph = graph_info(session, args.prefix, wait_s=3.0)
        except ConnectError:
            graph = None
            log(f"no graph answered on {args.prefix}graph: publishing the messages as recorded")
        viewer = replay_viewer(args, session, graph)
        n = replay(args.file, session, args.topics, args.rate, args.fast, args.loop, args.start, args.prefix,
                   running=lambda: not stop.is_set(), graph=graph, exclude=args.exclude_topics) \
            if not args.start_paused or wait_to_start(stop) else 0
    except RecordingError as exc:
        fail(str(exc))
    finally:
        if viewer is not None:
            viewer.close()
        session.close()
    log(f"replayed {n} messages from {args.file}")
    return 0


def replay_viewer(args, session: zenoh.Session, graph):
    """``moped replay --foxglove``: a Foxglove live view of what the replay brings about on the session (the
    graph's frames and results, or the recorded ones where no graph runs); boxes with the graph's database
    and camera, else ``--models`` and the recording's camera. None without the flag."""
    from launcher.graph import foxglove_address
    address = foxglove_address(args)
    if address is None:
        return None
    from common.recording.mcap_file import RecordingReader
    from stages.viewer import FoxgloveServer, LiveViewer
    camera, models = None, None
    if graph is not None and graph.camera:
        camera = Camera.from_dict(graph.camera)
        from stages.serving import fetch_database
        from stages.node import JoinError
        try:
            models = models_by_name(str(fetch_database(session, Topics(args.prefix), graph.database_hash,
                                                       graph.database_blob)))
        except (JoinError, ConnectError) as exc:
            log(f"Foxglove view without boxes: {exc}")
    else:
        reader = RecordingReader(args.file)
        for _ in reader:  # the recorder's metadata comes before its first message
            break
        if "camera" in reader.metadata.get("moped", {}):
            camera = Camera.from_dict(json.loads(reader.metadata["moped"]["camera"]))
    if args.models:
        models = models_by_name(args.models)
    server = FoxgloveServer(address)
    log(f"Foxglove live view on {server.url}")
    if args.foxglove_wait > 0 and not server.wait_watched(args.foxglove_wait):
        log("no Foxglove client subscribed: replaying anyway")
    return LiveViewer(session, args.prefix, server, models, camera)


def cmd_trace_info(args) -> int:
    from launcher.cli import fail
    try:
        info = trace_info(args.file)
    except RecordingError as exc:
        fail(str(exc))
    state = "truncated: no summary, read up to the last complete chunk" if info.truncated else "complete"
    print(f"{args.file}: {Path(args.file).stat().st_size} bytes, {info.chunks} chunks "
          f"({', '.join(sorted(info.compression)) or 'unchunked'}), {state}")
    print(f"duration {(info.end_ns - info.start_ns) / 1e9:.3f} s, {sum(info.messages.values())} messages")
    print(f"foxglove views: {info.views}")
    for name, values in info.metadata.items():
        print(f"metadata {name}: " + ", ".join(f"{k}={v}" for k, v in sorted(values.items())))
    print(f"\n{'topic':<32} {'type':<28} {'encoding':<10} {'messages':>8}")
    for (topic, schema, encoding), n in sorted(info.messages.items()):
        print(f"{topic:<32} {schema or '-':<28} {encoding:<10} {n:>8}")
    print("\nper-stage latency (ms; from the previous stage's output to this stage's, from the recorded stamps)")
    print(f"{'stage':<12} {'frames':>6} {'p50':>8} {'p90':>8} {'p99':>8} {'max':>8} {'busy p50':>9}")
    rows = [(s, v, info.busy_ms[s]) for s, v in info.latencies_ms.items()] + [("end-to-end", info.end_to_end_ms, [])]
    for stage, values, busy in rows:
        if values:
            p = percentiles(values)
            b = f"{percentiles(busy)[0]:>9.2f}" if busy else f"{'':>9}"
            print(f"{stage:<12} {len(values):>6} {p[0]:>8.2f} {p[1]:>8.2f} {p[2]:>8.2f} {p[3]:>8.2f} {b}")
    return 0


def add_commands(sub) -> None:
    from launcher.cli import add_connect_options, add_rectified_option
    p = sub.add_parser("record", help="record a running graph's messages to an mcap file")
    p.add_argument("out", metavar="OUT.mcap")
    add_connect_options(p)
    p.add_argument("--prefix", default="moped/")
    p.add_argument("--topics", nargs="+", default=[], metavar="PATTERN",
                   help="zenoh key expressions to record (default: PREFIX**)")
    p.add_argument("--models", help="model database, for the Foxglove boxes")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--camera", help="ROS camera_info YAML, for the Foxglove image annotations")
    cam.add_argument("--intrinsics", help="fx,fy,cx,cy (no distortion)")
    add_rectified_option(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="publish a recording's messages into a running graph")
    p.add_argument("file", metavar="IN.mcap")
    add_connect_options(p)
    p.add_argument("--prefix", default="moped/", help="the graph's topic prefix (where it reports finished frames)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("-r", "--rate", type=float, default=1.0,
                      help="speed factor over the recorded timing (2: twice as fast)")
    pace.add_argument("--fast", action="store_true",
                      help="as fast as the graph finishes frames (a few in flight), not the recorded timing")
    p.add_argument("-l", "--loop", action="store_true", help="start over at the end, until Ctrl-C")
    p.add_argument("--start-offset", "--start", dest="start", type=float, default=0.0, metavar="SECONDS",
                   help="skip the recording's first SECONDS (from its first message)")
    p.add_argument("--topics", nargs="+", default=[], metavar="PATTERN",
                   help="replay only topics matching these zenoh key expressions (as recorded)")
    p.add_argument("--exclude-topics", nargs="+", default=[], metavar="PATTERN",
                   help="leave out topics matching these zenoh key expressions (after --topics)")
    p.add_argument("--start-paused", action="store_true",
                   help="connect, then wait: Enter on the terminal (or SIGUSR1, from a script) starts the replay")
    from launcher.graph import add_foxglove_options
    add_foxglove_options(p, "the replayed frames and the graph's results")
    p.add_argument("--foxglove-wait", type=float, default=0.0, metavar="S",
                   help="with --foxglove: start once a Foxglove client subscribes (at most S seconds)")
    p.add_argument("--models", help="model database, for the Foxglove boxes (default: the running graph's)")
    p.set_defaults(func=cmd_replay)

    trace = sub.add_parser("trace", help="look into recordings").add_subparsers(dest="trace_command", required=True)
    p = trace.add_parser("info", help="topics, message counts, duration, per-stage latency percentiles")
    p.add_argument("file", metavar="FILE")
    p.set_defaults(func=cmd_trace_info)


class LiveRecording:
    """Records what a zenoh session receives on ``keys`` until ``close``: samples queue up in zenoh's callback
    (a full queue blocks it, so the graph waits rather than a message being lost) and one thread writes."""

    def __init__(self, session: zenoh.Session, keys: list[str], recorder: Recorder, queue_size: int = 4096):
        self.recorder = recorder
        self.received = 0
        self.error: str | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._last = time.monotonic()
        self._thread = threading.Thread(target=self._write_loop, name="recorder", daemon=True)
        self._thread.start()
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in keys]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._queue.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        self._last = time.monotonic()
        self.received += 1

    def _write_loop(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=self.recorder.flush_s)
            except queue.Empty:
                item = ()
            if item is None:
                return
            if self.error is not None:
                continue  # keep draining, so that zenoh's callback never blocks for good
            try:
                if item:
                    self.recorder.add(*item)
                self.recorder.flush_if_due()
            except OSError as exc:
                self._fail(exc.strerror or str(exc))
            except Exception as exc:  # whatever goes wrong, the graph must not wait on a dead writer
                self._fail(f"{type(exc).__name__}: {exc}")

    def _fail(self, fault: str) -> None:
        """Stop writing (the file as it is); ``error`` says why, and how many messages the file keeps."""
        self.recorder.discard()
        self.error = (f"recording {self.recorder.path}: {fault}; the file keeps the first {self.recorder.saved} "
                      f"messages")

    def close(self, settle_s: float = 0.0) -> None:
        """Stop once nothing has arrived for ``settle_s`` (at most 10 x that), write what is queued, finish the
        file. RecordingError if writing failed."""
        deadline = time.monotonic() + 10 * settle_s
        while time.monotonic() - self._last < settle_s and time.monotonic() < deadline:
            time.sleep(0.02)
        for sub in self._subs:
            sub.undeclare()
        self._queue.put(None)
        self._thread.join()
        if self.error is None:
            try:
                self.recorder.close()
            except OSError as exc:
                self._fail(exc.strerror or str(exc))
        if self.error is not None:
            raise RecordingError(self.error)


def topic_filter(patterns: list[str], flag: str = "--topics"):
    """A predicate over topics: matches one of the zenoh key expressions ``patterns`` (all when empty); a
    pattern that is no key expression is a RecordingError naming ``flag``."""
    keys = []
    for p in patterns:
        try:
            keys.append(zenoh.KeyExpr(p))
        except zenoh.ZError:
            raise RecordingError(f"{flag} '{p}': not a zenoh key expression") from None
    return lambda topic: not keys or any(k.intersects(zenoh.KeyExpr(topic)) for k in keys)


def _frame_id(rec: Recorded, path: str) -> int | None:
    """The frame of a recorded message (None for a schemaless payload); RecordingError for a message this
    build does not read (one of another schema version): every stage would drop it."""
    if rec.encoding != MSGPACK:
        return None
    try:
        return decode(rec.data, rec.topic).frame_id
    except MessageError as exc:
        raise RecordingError(f"recording {path}: {exc}") from None


class _Completions:
    """Frames the graph has finished (detections or dropped): what paces a --fast replay and ends a replay."""

    def __init__(self, session: zenoh.Session, prefix: str):
        self.done: set[int] = set()
        self.cond = threading.Condition()
        topics = Topics(prefix)
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in (topics.detections, topics.dropped)]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            frame_id = decode(sample.payload.to_bytes(), str(sample.key_expr)).frame_id
        except MessageError:
            return
        with self.cond:
            self.done.add(frame_id)
            self.cond.notify_all()

    def wait(self, sent: set[int], window: int, stall_s: float, running, strict: bool = True) -> None:
        """Until fewer than ``window`` of ``sent`` are unfinished; after ``stall_s`` without progress,
        RecordingError (``strict``) or return."""
        with self.cond:
            last, progress = len(self.done), time.monotonic()
            while len(sent - self.done) >= max(window, 1) and running():
                self.cond.wait(0.2)
                if len(self.done) != last:
                    last, progress = len(self.done), time.monotonic()
                elif time.monotonic() - progress > stall_s:
                    if not strict:
                        return
                    raise RecordingError(f"replay: no frame finished in {stall_s:.0f} s (is a graph that runs "
                                         f"downstream of the replayed topics connected?)")

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def replay(path: str, session: zenoh.Session, patterns: list[str] = (), rate: float = 1.0, fast: bool = False,
           loop: bool = False, start_s: float = 0.0, prefix: str = "moped/", window: int = 4,
           stall_s: float = 60.0, match_s: float = 10.0, linger_s: float = 5.0, running=lambda: True,
           graph: GraphInfo | None = None, exclude: list[str] = ()) -> int:
    """Publish a recording's dataflow messages (not its Foxglove views) on their topics (those matching
    ``patterns``, all when empty, less those matching ``exclude``), from ``start_s`` seconds in (after the
    recording's first message): at their recorded pace divided by ``rate``, or with ``fast`` as soon as fewer
    than ``window`` frames are unfinished in the graph. Publishers block rather than drop; a topic's first
    message waits up to ``match_s`` for a subscriber. Returns the messages published.

    At the end it waits for the graph to finish the frames it sent (``--fast``: RecordingError after
    ``stall_s`` without progress; otherwise up to ``linger_s`` without progress), and lingers a moment:
    a zenoh session closed right after a put can lose that put on its way to some subscribers.
    Into a running ``graph``, every message is re-stamped with its run id and database (else the graph's
    stages drop them as another run's), and frames go to its ``input/frames``."""
    wanted = topic_filter(list(patterns))
    unwanted = topic_filter(list(exclude), "--exclude-topics") if exclude else (lambda topic: False)
    completions, ingress = _Completions(session, prefix), Topics(prefix).ingress
    publishers: dict[str, zenoh.Publisher] = {}
    published, start_ns = 0, int(start_s * 1e9)
    try:
        while True:
            first_ns = t0_ns = None
            sent: set[int] = set()
            wall0 = time.monotonic()
            for rec in RecordingReader(path):
                if not running():
                    return published
                first_ns = rec.log_ns if first_ns is None else first_ns
                if rec.encoding not in REPLAYABLE or not wanted(rec.topic) or unwanted(rec.topic) \
                        or rec.log_ns - first_ns < start_ns:
                    continue
                frame_id = _frame_id(rec, path)
                if frame_id is not None and frame_id >= 0 and frame_id not in sent:
                    if fast:
                        completions.wait(sent, window, stall_s, running)
                    sent.add(frame_id)
                if not fast:
                    t0_ns = rec.log_ns if t0_ns is None else t0_ns
                    delay = wall0 + (rec.log_ns - t0_ns) / 1e9 / rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                # into a running graph, frames enter by its source (which picks the processes for them)
                topic = ingress if graph is not None and rec.schema == "moped/Frame" else rec.topic
                if topic not in publishers:
                    publishers[topic] = session.declare_publisher(
                        topic, congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE)
                    deadline = time.monotonic() + match_s
                    while not publishers[topic].matching_status.matching and time.monotonic() < deadline:
                        time.sleep(0.02)
                publishers[topic].put(rec.data if graph is None or rec.encoding != MSGPACK
                                      else restamp(rec.data, graph.run_id, graph.database_hash))
                published += 1
            completions.wait(sent, 1, stall_s if fast else linger_s, running, strict=fast)
            with completions.cond:
                completions.done.clear()
            if not loop or not running():
                return published
    finally:
        time.sleep(0.2)
        completions.close()
        for pub in publishers.values():
            pub.undeclare()
