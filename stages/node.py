"""What every stage process shares: its zenoh session, inbox, liveliness token and event loop.

A stage is a small loop over incoming events, as dora-rs's Python nodes are: ``node.subscribe`` topics, then
``for topic, message in node:`` gives each decoded message, the stage handles it inside
``with node.handling(topic, message):`` and publishes its result with ``node.put``. A message that does not
decode, or that the stage fails on, is logged as one line naming the topic and the fault, and the loop goes
on; so is a message of another graph run or model database (``NodeSpec.run``, ``NodeSpec.database``), which
is dropped. SIGTERM or SIGINT ends the loop cleanly (``node.stop()`` too); a stage the launcher started dies
with it (a parent-death signal), even inside a long step.

The inbox holds ``queue_size`` frames' worth of messages (a frame brings a stage up to
``INBOX_MESSAGES_PER_FRAME`` messages: matches, a plan, one result per worker), and at most
``INBOX_MAX_BYTES`` of them: with ``backpressure`` a full
inbox blocks zenoh's delivery and so the publisher (publishers block rather than drop); with
``drop-oldest`` the oldest waiting message is dropped and counted. The source's window of frames in flight
bounds what the whole graph holds.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import collections
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common.wire.access import login
from common.detect.camera import Camera
from common.detect.config import DetectorConfig
from common.wire.messages import FrameDropped, Hypotheses, MatchesMsg, MessageError, Plan, Work, decode, encode
from common.detect.scheduler import assign_clusters
from common.wire.topics import Topics
from stages.shared_memory import DEFAULT_MODE, SharedMemory, configure as configure_shared_memory


INBOX_MESSAGES_PER_FRAME = 16
INBOX_MAX_BYTES = 256 << 20  # what an inbox holds at most (a flood of large messages waits in zenoh instead)


ROUTER_ACCEPT_PENDING, ROUTER_ACCEPT_TIMEOUT_MS = 512, 2000


def session_config(mode: str, listen: list[str] = (), connect: list[str] = (),
                   credentials: str | None = None, shared_memory: str = DEFAULT_MODE) -> zenoh.Config:
    """A zenoh configuration with multicast scouting off: processes find each other only through the
    endpoints given (the launcher's listening router on loopback, by default). With a ``credentials``
    file (common.wire.access), a router admits only its users and a client logs in as its first.
    ``shared_memory``: stages.shared_memory's mode (``off``: none in this session)."""
    conf = zenoh.Config()
    configure_shared_memory(conf, shared_memory)
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # A lost link (a cable pulled, a host gone: no FIN, TCP keeps retransmitting for minutes) is noticed
    # only by the lease: each end announces its lease and the other end closes the session after that
    # long without receiving anything (keep-alives included); the router then drops the session's
    # liveliness tokens, so a worker's unanswered clusters go to the other workers (WorkerPool). zenoh's
    # 10 s default would hold them that long; 3 s still leaves ample margin on a loaded machine: zenoh
    # sends the keep-alives from its own threads, not Python's, and times only the wait on the socket,
    # not the time a callback blocks (a full inbox, a recorder) - so backpressure never expires a lease.
    conf.insert_json5("transport/link/tx/lease", "3000")
    conf.insert_json5("transport/link/tx/keep_alive", "4")  # keep-alives per lease (750 ms), zenoh's default
    # A client whose session closed reconnects by itself, forever, retrying with connect/retry's period
    # (its subscribers and tokens are declared again, so a worker rejoins as it was). zenoh's default
    # backs off 1 s, 2 s, 4 s; a flat 1 s brings a worker back within a second of its link's return.
    # (zenoh tries the first connection once; open_client retries it with back-off.)
    conf.insert_json5("connect/retry", "{period_init_ms: 1000, period_max_ms: 1000, period_increase_factor: 2}")
    if mode == "router":
        # A connection counts as pending until its zenoh handshake completes. zenoh's defaults (100 pending,
        # 10 s each) let 100 idle TCP connections refuse every new session for 10 s; 512 pending for 2 s
        # each (the handshake takes milliseconds on a LAN) keeps the graph joinable, and clients retry with
        # back-off (open_client) for what remains. 512 stays well under the usual 1024 open-file limit.
        conf.insert_json5("transport/unicast/accept_pending", str(ROUTER_ACCEPT_PENDING))
        conf.insert_json5("transport/unicast/accept_timeout", str(ROUTER_ACCEPT_TIMEOUT_MS))
    if credentials:
        user, password = login(credentials)
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        if mode == "router":
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(Path(credentials).resolve())))
    return conf


class ConnectError(RuntimeError):
    """A router that cannot be reached (or refuses the login); one line naming the endpoint."""


class JoinError(RuntimeError):
    """A process that must not join this graph (another model database); one line saying why."""


ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/(\[[0-9a-fA-F:.]+\]|[\w.-]+):\d{1,5}")
CONNECT_WAIT_S = 30.0


def check_endpoint(endpoint: str) -> None:
    """ConnectError unless ``endpoint`` has the form of a zenoh endpoint, e.g. ``tcp/127.0.0.1:7450``."""
    if not ENDPOINT.fullmatch(endpoint):
        raise ConnectError(f"--connect '{endpoint}': not a zenoh endpoint (expected PROTO/HOST:PORT, "
                           f"e.g. tcp/127.0.0.1:7450)")


def open_client(endpoint: str, credentials: str | None = None, wait_s: float = CONNECT_WAIT_S,
                shared_memory: str = DEFAULT_MODE) -> zenoh.Session:
    """A client session to the router at ``endpoint``, retrying with back-off (0.25 s doubling to 4 s) for
    up to ``wait_s``: a router that is restarting, or busy refusing a flood of idle connections, is waited
    for. ConnectError (one line) when it never answers."""
    check_endpoint(endpoint)
    deadline, pause = time.time() + wait_s, 0.25
    while True:
        try:
            return zenoh.open(session_config("client", connect=[endpoint], credentials=credentials,
                                             shared_memory=shared_memory))
        except zenoh.ZError:
            if time.time() + pause > deadline:
                hint = " with those credentials (is the graph running there?)" if credentials else \
                    " (is the graph running there? does it need --credentials?)"
                raise ConnectError(f"cannot connect to {endpoint} within {wait_s:g} s{hint}") from None
        time.sleep(pause)
        pause = min(pause * 2, 4.0)


def graph_info(session: zenoh.Session, prefix: str = "moped/", wait_s: float = 10.0):
    """The running graph's GraphInfo (run id, database hash), asked of its launcher; ConnectError when no
    graph answers under ``prefix`` within ``wait_s``."""
    from common.wire.messages import GraphInfo
    key = Topics(prefix).graph
    deadline = time.time() + wait_s
    while time.time() < deadline:
        for reply in session.get(key, timeout=min(2.0, wait_s)):
            if reply.ok is not None:
                try:
                    return decode(reply.ok.payload.to_bytes(), key, GraphInfo)
                except MessageError as exc:
                    raise ConnectError(f"graph at {key}: {exc}") from None
        time.sleep(0.2)
    raise ConnectError(f"no graph answered on {key} within {wait_s:g} s (is moped launch running with "
                       f"prefix {prefix}?)")


def log(node: str, text: str) -> None:
    sys.stderr.write(f"moped[{node}]: {text}\n")  # one write: lines of processes sharing stderr never mix
    sys.stderr.flush()


@dataclass
class NodeSpec:
    """How the launcher (or ``moped worker``) configures one stage process; travels as JSON."""
    node: str
    stage: str
    endpoint: str
    prefix: str = "moped/"
    queue_size: int = 8
    queue_policy: str = "backpressure"
    config: dict = field(default_factory=dict)
    models: str = ""
    camera: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)
    credentials: str = ""  # a credentials file's path (common.wire.access), when the graph needs a login
    run: str = ""  # the graph's run id: every message sent carries it, every message of another run is dropped
    database: str = ""  # the model database's content hash (common.models.database.database_hash), likewise

    def detector_config(self) -> DetectorConfig:
        return DetectorConfig().with_overrides(self.config)

    def model_database(self, session: zenoh.Session | None = None):
        """The run's model database (the launcher's snapshot; a process attached from outside, with no
        ``models``, fetches it through ``session`` from the graph: stages.serving.fetch_database); JoinError
        when its content hash is not the run's: a process with another database must not join, or its model
        indices would name other models."""
        from common.models.database import ModelError, database_hash, load_database
        models = self.models
        if not models and session is not None:
            from stages.serving import fetch_database
            models = str(fetch_database(session, Topics(self.prefix), self.database,
                                        self.options.get("database_blob", "")))
        try:
            db, errors = load_database(models)
        except ModelError as exc:
            raise JoinError(str(exc)) from None
        found = database_hash(db)
        if errors or found != self.database:
            raise JoinError(f"model database {models} is {found[:12]}, this graph's is {self.database[:12]}"
                            f"{f' ({errors[0]})' if errors else ''}: refusing to join")
        return db

    def camera_model(self) -> Camera:
        return Camera.from_dict(self.camera)


class Inbox:
    """A stage's queue of undecoded messages, bounded by count and by bytes (one message larger than the
    byte bound still fits an empty inbox). Full, ``put`` blocks (``backpressure``: zenoh's delivery and so
    the publisher wait) or drops the oldest messages, counted (``drop-oldest``)."""

    def __init__(self, max_items: int, max_bytes: int, policy: str, stopped: threading.Event):
        self.max_items, self.max_bytes, self.policy, self._stopped = max_items, max_bytes, policy, stopped
        self._items: collections.deque = collections.deque()
        self._bytes = 0
        self._cv = threading.Condition()
        self.dropped = 0

    def _full(self, item, size: int) -> bool:
        return bool(self._items) and (len(self._items) >= self.max_items or self._bytes + size > self.max_bytes)

    def _oldest_to_drop(self, item) -> int:
        """Where the message to drop for ``item`` waits (``drop-oldest``): the oldest."""
        return 0

    def _counted(self, item, change: int) -> None:
        """Called with +1 as ``item`` comes in, -1 as it leaves (for subclasses that bound parts of it)."""

    def put(self, item, size: int) -> None:
        with self._cv:
            while self._full(item, size):
                if self.policy == "drop-oldest":
                    at = self._oldest_to_drop(item)
                    old, old_size = self._items[at]
                    del self._items[at]
                    self._bytes -= old_size
                    self._counted(old, -1)
                    self.dropped += 1
                elif self._stopped.is_set():
                    return
                else:
                    self._cv.wait(0.2)
            self._items.append((item, size))
            self._bytes += size
            self._counted(item, +1)
            self._cv.notify_all()

    def get(self, timeout: float):
        """The oldest message, or None after ``timeout`` seconds without one."""
        with self._cv:
            if not self._items:
                self._cv.wait(timeout)
            if not self._items:
                return None
            item, size = self._items.popleft()
            self._bytes -= size
            self._counted(item, -1)
            self._cv.notify_all()
            return item


class Node:
    """One stage process's connection to the graph."""

    def __init__(self, spec: NodeSpec):
        self.spec = spec
        self.shared_memory = SharedMemory(spec.options.get("shared_memory", DEFAULT_MODE),
                                          warn=lambda line: log(spec.node, line))
        self.session = open_client(spec.endpoint, spec.credentials or None,
                                   float(spec.options.get("connect_wait_s", CONNECT_WAIT_S)), self.shared_memory.mode)
        joined = not spec.run
        if joined:  # started outside the launcher (moped worker): join the graph that is running
            info = graph_info(self.session, spec.prefix)
            spec.run, spec.database = info.run_id, info.database_hash
            # and what the graph serves, so that nothing is copied here (stages.serving)
            spec.config = spec.config or dict(info.config)
            spec.camera = spec.camera or dict(info.camera)
            if not spec.options.get("deadlines") and info.deadlines:
                spec.options["deadlines"] = dict(info.deadlines)
            spec.options["database_blob"] = info.database_blob
        self.topics = Topics(spec.prefix, spec.run)
        self._stop = threading.Event()
        self.inbox = Inbox(max(1, spec.queue_size) * INBOX_MESSAGES_PER_FRAME, INBOX_MAX_BYTES, spec.queue_policy,
                           self._stop)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._publish_lock = threading.Lock()
        self._subscribers: list = []
        self._tokens: list = []  # (key, token)
        self._parent = os.getppid()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self._stop.set())
        if joined:
            threading.Thread(target=self._follow_graph, daemon=True).start()

    FOLLOW_S = 2.0

    def _follow_graph(self) -> None:
        """A process that joined from outside follows the graph at its endpoint: when another graph (a new
        run, its launcher started again) answers there, it joins that one, in one line, instead of serving
        a run that has ended."""
        while self.running:
            time.sleep(self.FOLLOW_S)
            if not self.running:  # stopped (its session closed, or closing) meanwhile
                return
            try:
                info = graph_info(self.session, self.spec.prefix, wait_s=1.0)
            except ConnectError:
                continue  # no graph there now (between two runs, or the link is down)
            if info.run_id != self.spec.run:
                self._rejoin(info)

    def _rejoin(self, info) -> None:
        spec = self.spec
        if spec.stage in ("extraction", "matching") and (info.database_hash, info.config, info.camera) != \
                (spec.database, spec.config, spec.camera):
            # its search index or its SIFT settings are of the old run: it cannot serve this one
            log(spec.node, f"the graph at {spec.endpoint} is a new run ({info.run_id}) with another model "
                           f"database, camera or configuration: leaving (start it again to join that one)")
            self.stop()
            return
        old = self.topics.alive("")
        self.spec.run, self.spec.database = info.run_id, info.database_hash
        self.topics = Topics(self.spec.prefix, info.run_id)
        tokens, self._tokens = self._tokens, []
        for key, token in tokens:
            token.undeclare()
            self.announce(key.replace(old, self.topics.alive(""), 1))
        log(self.spec.node, f"the graph at {self.spec.endpoint} is a new run ({info.run_id}): joined it")

    def subscribe(self, key: str, expect: type | None = None) -> None:
        """Deliver messages on ``key`` (a key expression) to the loop, decoded as ``expect``."""
        def on_sample(sample: zenoh.Sample) -> None:
            data = self.shared_memory.received(sample.payload)
            self.inbox.put((str(sample.key_expr), data, expect), len(data))
        self._subscribers.append(self.session.declare_subscriber(key, on_sample))

    def announce(self, key: str | None = None) -> None:
        """Declare a liveliness token (the node's own by default): the launcher and schedulers watch them."""
        key = key or self.topics.alive(self.spec.node)
        self._tokens.append((key, self.session.liveliness().declare_token(key)))

    def put(self, key: str, message) -> None:
        """Publish ``message`` on ``key`` (from any thread), blocking rather than dropping when congested."""
        with self._publish_lock:
            if key not in self._publishers:
                self._publishers[key] = self.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            publisher = self._publishers[key]
        publisher.put(self.shared_memory.payload(encode(message, self.spec.run, self.spec.database)))

    def decode(self, data: bytes, topic: str, expect: type | None = None):
        """The message in ``data`` if it is of this graph's run and database (else MessageError)."""
        return decode(data, topic, expect, self.spec.run, self.spec.database)

    @property
    def running(self) -> bool:
        return not self._stop.is_set() and os.getppid() == self._parent

    def stop(self) -> None:
        self._stop.set()

    def __iter__(self):
        """``(topic, message)`` for each decoded message until stopped; then the session closes. A message that
        does not decode (or is another run's or database's) is one line, and the next one comes."""
        try:
            while self.running:
                item = self.inbox.get(timeout=0.2)
                if item is None:
                    continue
                topic, data, expect = item
                try:
                    message = self.decode(data, topic, expect)
                except MessageError as exc:
                    log(self.spec.node, f"dropped a message: {exc}")
                    continue
                yield topic, message
        finally:
            self.close()

    @contextlib.contextmanager
    def handling(self, topic: str, message):
        """Handle one message inside: a stage survives any single bad input. A failure is one line naming the
        topic and the fault, and the frame the message was about is reported dropped (it will not complete)."""
        try:
            yield
        except Exception as exc:
            fault = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            log(self.spec.node, f"topic {topic}: {fault}")
            frame_id = getattr(message, "frame_id", -1)
            if isinstance(frame_id, int) and frame_id >= 0:
                self.put(self.topics.dropped, FrameDropped(frame_id, getattr(message, "name", ""), self.spec.stage,
                                                           fault))

    def close(self) -> None:
        if self.inbox.dropped:
            log(self.spec.node, f"dropped {self.inbox.dropped} queued messages (queue_policy drop-oldest)")
        ways = self.shared_memory.summary() if self.spec.options.get("transport_report") else None
        if ways:
            log(self.spec.node, ways)
        for _, token in self._tokens:
            token.undeclare()
        self._tokens.clear()
        self.session.close()


class LiveSet:
    """The ids of one scalable stage's live processes (common.wire.topics.SCALABLE), from their liveliness tokens
    ``alive/<run>/worker/<stage>/<id>``. ``on_leave(id)`` is called when a token goes: the process died, was
    killed, left (Ctrl-C undeclares it at once) or lost its link (the router notices within the lease);
    ``on_join(id)`` when one appears."""

    def __init__(self, node: Node, stage: str, on_leave=None, on_join=None):
        self.stage, self._on_leave, self._on_join = stage, on_leave, on_join
        self._ids: set[str] = set()
        self._lock = threading.Lock()
        self._sub = node.session.liveliness().declare_subscriber(node.topics.workers_alive(stage), self._on_token,
                                                                 history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        process = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            joined = sample.kind == zenoh.SampleKind.PUT
            (self._ids.add if joined else self._ids.discard)(process)
        callback = self._on_join if joined else self._on_leave
        if callback is not None:
            callback(process)

    def ids(self) -> set[str]:
        with self._lock:
            return set(self._ids)


class WorkerPool:
    """The live RANSAC/LM workers of one pass, from their liveliness tokens, and the dispatch of a frame's
    clusters to them with best-fit decreasing (common.detect.scheduler).

    Work sent and not yet answered is remembered. When a worker's token disappears (it died, or its link
    did), or it has not answered within ``deadline_s`` (hung, with its token still live), its unanswered
    clusters are dispatched again to the other live workers; a worker that missed a deadline gets no new
    work until it answers again. Each cluster's RANSAC is seeded by the cluster alone, so the frame's
    result is the same as if nothing had happened.
    """

    def __init__(self, node: Node, pass_name: str):
        self.node, self.pass_name = node, pass_name
        self.deadline_s = float(node.spec.options.get("deadlines", {}).get(pass_name, 10.0))
        self.late: set[str] = set()  # workers that missed a deadline and have not answered since
        self.outstanding: dict[tuple, tuple[Work, float]] = {}  # (frame, worker, cluster ids) -> (work, sent at)
        self._lock = threading.Lock()
        self._results = node.session.declare_subscriber(node.topics.hypotheses(pass_name), self._on_result)
        self.waiting: list[Work] = []  # work orphaned while no worker of the pass was live
        self.live = LiveSet(node, pass_name, self._on_leave, self._on_join)
        threading.Thread(target=self._watch_deadlines, daemon=True).start()

    def _on_result(self, sample: zenoh.Sample) -> None:
        try:
            msg = self.node.decode(sample.payload.to_bytes(), str(sample.key_expr), Hypotheses)
        except MessageError:
            return  # the collector that consumes these logs it
        with self._lock:
            self.outstanding.pop((msg.frame_id, msg.worker, tuple(msg.cluster_ids)), None)
            self.late.discard(msg.worker)

    def _on_leave(self, worker: str) -> None:
        with self._lock:
            self.late.discard(worker)
            orphaned = [self.outstanding.pop(key)[0] for key in list(self.outstanding) if key[1] == worker]
        if orphaned:  # not on zenoh's delivery thread: waiting for a live worker must not block it
            threading.Thread(target=self._reassign, args=(worker, orphaned, "left"), daemon=True).start()

    def _on_join(self, worker: str) -> None:
        with self._lock:
            waiting, self.waiting = self.waiting, []
        if waiting:  # not on zenoh's delivery thread
            threading.Thread(target=self._reassign, args=(None, waiting, f"waited for a worker ({worker} joined)"),
                             daemon=True).start()

    def _watch_deadlines(self) -> None:
        while self.node.running:
            time.sleep(min(0.2, self.deadline_s / 4))
            now = time.time()
            with self._lock:
                overdue = [key for key, (_, sent) in self.outstanding.items() if now - sent > self.deadline_s]
                by_worker: dict[str, list] = {}
                for key in overdue:
                    by_worker.setdefault(key[1], []).append(self.outstanding.pop(key)[0])
                    self.late.add(key[1])
            for worker, orphaned in by_worker.items():
                self._reassign(worker, orphaned, f"gave no result in {self.deadline_s:g} s")

    def _reassign(self, gone: str | None, orphaned: list, why: str) -> None:
        """Dispatch ``orphaned`` work (of worker ``gone``, or work that waited) to the other live workers; with
        none live, it waits (``waiting``) and goes to the next worker whose token appears."""
        if not self.node.running:  # the graph is stopping: its workers leave with it
            return
        said = f"worker {gone} {why}" if gone else why
        for i, work in enumerate(orphaned):
            workers = [w for w in self.workers(wait_s=0) if w != gone] or self.workers(wait_s=0)
            if not workers:
                with self._lock:
                    self.waiting.extend(orphaned[i:])
                log(self.node.spec.node, f"frame {work.frame_id}: {said} and no {self.pass_name} worker is live: "
                                         f"{sum(len(w.clusters) for w in orphaned[i:])} clusters wait for one")
                joined = self.live.ids()
                if joined:  # one joined meanwhile, before its arrival could see them waiting
                    self._on_join(min(joined))
                return
            plan = assign_clusters([len(c.idx) for c in work.clusters], workers)
            log(self.node.spec.node, f"frame {work.frame_id}: {said}; {len(work.clusters)} "
                                     f"{self.pass_name} clusters reassigned to {', '.join(w for w in plan if plan[w])}")
            for worker, idx in plan.items():
                if idx:
                    self._send(Work(work.frame_id, work.pass_name, work.pass_index, worker, work.K, work.ransac,
                                    work.seed, [work.clusters[i] for i in idx], work.stamps, self.deadline_s))

    def _send(self, work: Work) -> None:
        with self._lock:
            self.outstanding[(work.frame_id, work.worker, tuple(c.id for c in work.clusters))] = (work, time.time())
        self.node.put(self.node.topics.work(self.pass_name, work.worker), work)

    def workers(self, wait_s: float = 30.0) -> list[str]:
        """The live workers (those not late, when there are any), waiting up to ``wait_s`` for a first one."""
        deadline = time.time() + wait_s
        while True:
            ids = self.live.ids()
            with self._lock:
                live = sorted(ids - self.late) or sorted(ids)
            if live or time.time() > deadline or not self.node.running:
                return live
            time.sleep(0.05)

    def dispatch(self, frame_id: int, clusters: list, K, ransac: dict, seed: int, pass_index: int,
                 timings_ms: dict, stamps: dict, by: dict) -> None:
        """Publish the frame's plan (so the collector knows what to wait for), then each worker's work."""
        workers = self.workers() if clusters else []
        if clusters and not workers:
            raise RuntimeError(f"frame {frame_id}: no live {self.pass_name} worker")
        assignment = assign_clusters([c.size for c in clusters], workers) if clusters else {}
        plan = Plan(frame_id, self.pass_name, [c.id for c in clusters],
                    {w: [clusters[i].id for i in idx] for w, idx in assignment.items()}, timings_ms, stamps,
                    sent_at=time.time(), by=by)
        self.node.put(self.node.topics.plan(self.pass_name), plan)
        for worker, idx in assignment.items():
            if idx:
                self._send(Work(frame_id, self.pass_name, pass_index, worker, K, ransac, seed,
                                [clusters[i] for i in idx], stamps, self.deadline_s))


def die_with_parent() -> None:
    """Have the kernel SIGKILL this process when its parent (the launcher) dies, however it dies: a stage
    orphaned by ``kill -9`` of its launcher must not finish a long handler and then join the next graph on
    the same endpoint. Linux only (prctl PR_SET_PDEATHSIG); elsewhere ``Node.running`` polls the parent."""
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)


class HeldResults:
    """Frame results held until they can be used (printed in order, given to a restarted sink), bounded:
    only frame ids in [``base``, ``base + horizon``) are taken (a result further ahead is of no frame the
    source can have sent), and at most ``max_bytes`` in all. ``add`` says why it refused, in one line."""

    HORIZON, MAX_BYTES = 10_000, 256 << 20

    def __init__(self, horizon: int = HORIZON, max_bytes: int = MAX_BYTES):
        self.horizon, self.max_bytes = horizon, max_bytes
        self.items: dict[int, tuple[object, int]] = {}
        self.bytes = 0

    def add(self, frame_id: int, item, size: int, base: int) -> str | None:
        """Hold ``item`` (``size`` bytes) for ``frame_id`` unless one is held already; the reason if refused."""
        if frame_id in self.items:
            return None
        if not base <= frame_id < base + self.horizon:
            return f"frame {frame_id} is not within {self.horizon} frames of frame {base}: not a frame of this run"
        if self.bytes + size > self.max_bytes:
            return f"{self.bytes / 2**20:.0f} MiB of results are held already (at most {self.max_bytes >> 20} MiB)"
        self.items[frame_id] = (item, size)
        self.bytes += size
        return None

    def pop(self, frame_id: int):
        item, size = self.items.pop(frame_id)
        self.bytes -= size
        return item

    def __contains__(self, frame_id: int) -> bool:
        return frame_id in self.items

    def below(self, frame_id: int) -> list[int]:
        return [f for f in self.items if f < frame_id]

    def in_order(self) -> list:
        """The items held, by frame id."""
        return [self.items[f][0] for f in sorted(self.items)]


def stage_main(run) -> None:
    """Entry point of ``python -m stages.<stage> --spec JSON``: build the spec, run the stage; a router
    that cannot be reached is one line and exit code 3, a process refusing to join (JoinError) exit code 4."""
    die_with_parent()
    parser = argparse.ArgumentParser()
    parser.add_argument("--spec", required=True, help="the node's NodeSpec as JSON")
    spec = NodeSpec(**json.loads(parser.parse_args().spec))
    import cv2
    cv2.setNumThreads(int(spec.options.get("cv_threads", 1)))
    try:
        run(spec)
    except ConnectError as exc:
        log(spec.node, str(exc))
        sys.exit(3)
    except JoinError as exc:
        log(spec.node, str(exc))
        sys.exit(4)


class PassCollector:
    """Gathers, per frame, the matches, the plan of one pose-estimation pass and every worker's results;
    ``add`` returns the frame's complete state once nothing is missing (messages may come in any order).

    A frame still incomplete after ``STALE_S`` is forgotten (late results of a worker whose clusters were
    reassigned, or a frame whose source has long reported it dropped), so the state held stays bounded."""

    STALE_S = 120.0

    def __init__(self, node: Node, pass_name: str):
        self.node = node
        self.frames: dict[int, dict] = {}
        self._kinds = {MatchesMsg: "matches", Plan: "plan", Hypotheses: "results"}
        node.subscribe(node.topics.matches, MatchesMsg)
        node.subscribe(node.topics.plan(pass_name), Plan)
        node.subscribe(node.topics.hypotheses(pass_name), Hypotheses)

    def add(self, message) -> dict | None:
        kind = self._kinds[type(message)]
        now = time.time()
        stale = [fid for fid, st in self.frames.items() if now - st["since"] > self.STALE_S]
        for fid in stale:
            del self.frames[fid]
        if stale:
            log(self.node.spec.node, f"forgot {len(stale)} incomplete frames after {self.STALE_S:g} s: "
                                     f"{', '.join(map(str, stale[:10]))}")
        state = self.frames.setdefault(message.frame_id, {"results": {}, "by": {}, "since": now})
        if kind == "results":
            for cid, hyps in zip(message.cluster_ids, message.results):
                state["results"][cid] = hyps
                state["by"][cid] = message.worker
        else:
            state[kind] = message
        if "matches" in state and "plan" in state and set(state["plan"].cluster_ids) <= set(state["results"]):
            return self.frames.pop(message.frame_id)
        return None

    @staticmethod
    def pass_ms(state: dict, now: float) -> float:
        """The pass's wall time: from its plan's sending until ``now`` (0 for a frame without clusters)."""
        plan = state["plan"]
        return (now - plan.sent_at) * 1000 if plan.cluster_ids else 0.0

    @staticmethod
    def workers(state: dict) -> list:
        """The workers whose results the frame used (for ``by``), sorted."""
        return sorted({state["by"][cid] for cid in state["plan"].cluster_ids})

    @staticmethod
    def hypotheses(state: dict) -> list:
        """The pass's hypotheses in cluster order, as the in-process pipeline lists them."""
        return [h for cid in state["plan"].cluster_ids for h in state["results"][cid]]
