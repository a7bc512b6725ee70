"""``moped record``, ``moped replay`` and ``moped trace info``: mcap recordings of a running graph
(common.recording holds the recorder, the reader and the replayer; ``moped launch --record`` records too)."""
from __future__ import annotations

import json
import math
import os
import select
import signal
import sys
import threading
from pathlib import Path

import zenoh

from common.camera import Camera
from common.recording import LiveRecording, Recorder, RecordingError, percentiles, replay, topic_filter, trace_info
from common.topics import Topics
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


def _open_client(endpoint: str, credentials: str | None) -> zenoh.Session:
    from common.access import AccessError
    from launcher.cli import fail
    try:
        return open_client(endpoint, credentials)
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
    session = _open_client(args.connect, args.credentials)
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
    session, viewer = _open_client(args.connect, args.credentials), None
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
    from common.recording import RecordingReader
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
    p = sub.add_parser("record", help="record a running graph's messages to an mcap file")
    p.add_argument("out", metavar="OUT.mcap")
    p.add_argument("--connect", default="tcp/127.0.0.1:7450", help="the graph's router endpoint")
    p.add_argument("--credentials", metavar="FILE", help="log in as this file's first user (the graph's file)")
    p.add_argument("--prefix", default="moped/")
    p.add_argument("--topics", nargs="+", default=[], metavar="PATTERN",
                   help="zenoh key expressions to record (default: PREFIX**)")
    p.add_argument("--models", help="model database, for the Foxglove boxes")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--camera", help="ROS camera_info YAML, for the Foxglove image annotations")
    cam.add_argument("--intrinsics", help="fx,fy,cx,cy (no distortion)")
    from launcher.cli import add_rectified_option
    add_rectified_option(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="publish a recording's messages into a running graph")
    p.add_argument("file", metavar="IN.mcap")
    p.add_argument("--connect", default="tcp/127.0.0.1:7450", help="the graph's router endpoint")
    p.add_argument("--credentials", metavar="FILE", help="log in as this file's first user (the graph's file)")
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
