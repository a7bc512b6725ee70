"""The Foxglove live view: a WebSocket server (foxglove-sdk) that serves each frame's views as the graph
makes them (common.recording.foxglove: image, camera calibration, projected boxes, 3D scene, transforms, timing), for
the Foxglove app to connect to (``ws://HOST:PORT``, protocol ``foxglove.sdk.v1``).

As a graph node (``moped launch --foxglove``), it is a process of its own beside the sink: it subscribes to
the frames (``frames/*``) and the detections, with an inbox that drops the oldest messages when the viewer
falls behind, so the pipeline never waits for it, and the sink's printing never waits for JPEG encoding or
a WebSocket client. The SDK's server keeps a bounded backlog per client and drops the oldest for a slow one.
Nothing is encoded while no client is subscribed. A viewer that dies is restarted like any stage.

``LiveViewer`` does the same on any zenoh session (``moped replay --foxglove``); ``FoxgloveServer`` alone
serves in-process results (``moped detect --foxglove``).
"""
from __future__ import annotations

import socket
import threading
import time

import foxglove
from foxglove.websocket import ServerListener

from common.recording.foxglove import CHANNELS, PROTOBUF, JSON, View, encode_view, message_views, schema_of
from common.wire.messages import Detections, Frame, MessageError, decode
from stages.node import Inbox, NodeSpec, log, stage_main

DEFAULT_ADDRESS = "127.0.0.1:8765"


class AddressError(ValueError):
    """A --foxglove address that cannot be served on; one line naming it."""


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (host 127.0.0.1 when left out) as (host, port); AddressError when malformed."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise AddressError(f"--foxglove '{text}': expected [HOST:]PORT, e.g. {DEFAULT_ADDRESS}")
    return host, int(port)


def check_address(text: str) -> tuple[str, int]:
    """The address, once a socket could bind it (so a port in use fails in one line before the graph starts)."""
    host, port = parse_address(text)
    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
    except OSError as exc:
        raise AddressError(f"--foxglove {host}:{port}: cannot listen there ({exc.strerror or exc})") from None
    return host, port


class _Subscriptions(ServerListener):
    """The clients' subscriptions (client id, channel id); ``last``: when the latest came (monotonic)."""

    def __init__(self):
        self.active: set[tuple[int, int]] = set()
        self.last = 0.0
        self._lock = threading.Lock()

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self.active.add((client.id, channel.id))
            self.last = time.monotonic()

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            self.active.discard((client.id, channel.id))

    def channels(self) -> int:
        with self._lock:
            return len({c for _, c in self.active})


class FoxgloveServer:
    """foxglove-sdk's WebSocket server with the views' channels (CHANNELS), in a context of its own: each
    channel advertises the schema the SDK publishes for its message type (protobuf), or the timing's JSON
    schema. ``publish`` logs a frame's views at its capture time; it never blocks."""

    def __init__(self, address: str = DEFAULT_ADDRESS, name: str = "moped-flow"):
        host, port = parse_address(address)
        self.context = foxglove.Context()
        self.channels = {}
        for topic in CHANNELS:
            schema_name, encoding, data = schema_of(topic)
            self.channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=schema_name, encoding=encoding, data=data),
                message_encoding=PROTOBUF if encoding == "protobuf" else JSON, context=self.context)
        self.subscriptions = _Subscriptions()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                server_listener=self.subscriptions)
        except Exception as exc:  # the SDK raises its own error types for a port in use
            raise AddressError(f"--foxglove {host}:{port}: cannot listen there ({exc})") from None
        self.host, self.port = host, self.server.port
        self.published = self.skipped = 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def watched(self) -> bool:
        """Whether a client is subscribed to any channel (else there is nothing to encode)."""
        return self.subscriptions.channels() > 0

    def wait_watched(self, timeout_s: float, running=lambda: True) -> bool:
        """Until a client has subscribed to every channel, or to some and then to no more for a second (the
        Foxglove app subscribes to what its panels show), or ``timeout_s`` passed."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and running():
            n = self.subscriptions.channels()
            if n >= len(self.channels) or (n and time.monotonic() - self.subscriptions.last > 1.0):
                return True
            time.sleep(0.05)
        return False

    def publish(self, stamp_ns: int, views: list[View]) -> None:
        for view in views:
            self.channels[view.topic].log(encode_view(view).data, log_time=stamp_ns)
        self.published += 1

    def show(self, message, models: dict | None, camera, default_ns: int | None = None) -> None:
        """Serve a Frame's or Detections' views (nothing while no client watches)."""
        if not self.watched():
            self.skipped += 1
            return
        stamp, views = message_views(message, models, camera, time.time_ns() if default_ns is None else default_ns)
        if views:
            self.publish(stamp, views)

    def stop(self, linger_s: float = 0.3) -> None:
        """Stop serving, after ``linger_s`` for what is queued to reach the clients."""
        if linger_s > 0 and self.watched():
            time.sleep(linger_s)
        self.server.stop()


def show_result(server: FoxgloveServer, frame_id: int, name: str, image, result, models: dict, camera,
                stamp_ns: int) -> None:
    """Serve one in-process result (``moped detect --foxglove``): the image as decoded, and its detections."""
    if not server.watched():
        server.skipped += 1
        return
    from common.recording.foxglove import detection_views, frame_views
    views = frame_views("raw", image.tobytes(), list(image.shape), camera, stamp_ns)
    views += detection_views(frame_id, name, result.objects, result.timings_ms, {}, stamp_ns, models, camera,
                             result.latency_ms)
    server.publish(stamp_ns, views)


class LiveViewer:
    """Serves what ``session`` receives of the graph under ``prefix`` (frames and detections, of any run):
    a bounded inbox that drops the oldest, and one thread that encodes and publishes."""

    def __init__(self, session, prefix: str, server: FoxgloveServer, models: dict | None, camera,
                 max_messages: int = 32):
        from common.wire.topics import Topics
        topics = Topics(prefix)
        self.server, self.models, self.camera = server, models, camera
        self._stop = threading.Event()
        self.inbox = Inbox(max_messages, 64 << 20, "drop-oldest", self._stop)
        self._thread = threading.Thread(target=self._loop, name="foxglove-viewer", daemon=True)
        self._thread.start()
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in (topics.frames("*"), topics.detections)]

    def _on_sample(self, sample) -> None:
        data = sample.payload.to_bytes()
        self.inbox.put((str(sample.key_expr), data), len(data))

    def _handle(self, item) -> None:
        topic, data = item
        try:
            message = decode(data, topic)
        except MessageError:
            return
        if isinstance(message, (Frame, Detections)):
            try:
                self.server.show(message, self.models, self.camera)
            except Exception as exc:  # the viewer goes on with the next message
                log("viewer", f"topic {topic}: not shown ({type(exc).__name__}: {exc})")

    def _loop(self) -> None:
        while not self._stop.is_set():
            item = self.inbox.get(0.2)
            if item is not None:
                self._handle(item)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._stop.set()
        self._thread.join()
        while (item := self.inbox.get(0)) is not None:  # what came before the end is still shown
            self._handle(item)
        self.server.stop()


def run(spec: NodeSpec) -> None:
    from stages.node import Node
    node = Node(spec)
    models = {m.name: m for m in spec.model_database(node.session).models}
    camera = spec.camera_model()
    try:
        server = FoxgloveServer(spec.options.get("foxglove", DEFAULT_ADDRESS))
    except AddressError as exc:
        log(spec.node, str(exc))
        node.close()
        raise SystemExit(3)
    log(spec.node, f"Foxglove live view on {server.url} (Foxglove app: Open connection, Foxglove WebSocket, "
                   f"{server.url})")
    node.subscribe(node.topics.frames("*"), Frame)
    node.subscribe(node.topics.detections, Detections)
    wait_s = float(spec.options.get("wait_s", 0.0))
    if wait_s > 0:
        log(spec.node, f"waiting up to {wait_s:g} s for a Foxglove client before the frames start")
        watched = server.wait_watched(wait_s, lambda: node.running)
        if node.running and not watched:
            log(spec.node, "no Foxglove client subscribed: starting anyway")
        elif node.running:
            time.sleep(0.2)  # the rest of its subscriptions, sent in the same breath
    node.announce()

    def show(topic: str, message) -> None:
        try:
            server.show(message, models, camera)
        except Exception as exc:  # never Node.handling's: that would report the frame dropped to the graph
            log(spec.node, f"topic {topic}: not shown ({type(exc).__name__}: {exc})")

    try:
        for topic, message in node:
            show(topic, message)
        while (item := node.inbox.get(0)) is not None:  # drain: the last frames' results still reach clients
            topic, data, expect = item
            try:
                show(topic, node.decode(data, topic, expect))
            except MessageError:
                pass
    finally:
        server.stop()


if __name__ == "__main__":
    stage_main(run)
