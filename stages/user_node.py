"""Nodes of your own in the MOPED graph, in the style of dora-rs's Python nodes.

A node listed in dataflow.yaml with a ``path`` is a Python file the launcher runs as ``python PATH ARGS`` (in
the dataflow file's folder, with the project on ``PYTHONPATH``)::

    from stages.user_node import Node

    node = Node()
    for event in node:
        if event.type == "INPUT" and event.input_id == "detections":
            node.send_output("count", len(event.value.objects), event.value.frame_id)

``Node()`` reads its configuration from ``MOPED_NODE_CONFIG`` (JSON, set by the launcher: endpoint,
prefix, run id, database hash, credentials, node id, ``inputs`` {name: key expression}, ``outputs`` {name:
key}), joins the graph as a client and announces its liveliness token once it is subscribed, so that the
launcher starts the source only when the node hears every frame. Iterating gives ``Event``s: ``"INPUT"``
with ``input_id`` (the input's name in the dataflow file), ``value`` (a message of the graph decodes as its
dataclass of common.wire.messages, e.g. Detections; what another node of your own sent as plain data arrives as
that data) and ``topic``; then one ``"STOP"`` when the graph stops the node (SIGTERM, Ctrl-C), after the
inputs that had arrived, which ends the iteration. A message that does not decode, or that is of another
run or model database, is one line on stderr and the iteration goes on. ``send_output(output_id, value)``
publishes a message of common.wire.messages as it is and anything else msgpack can carry (dicts with string keys,
lists, numbers, strings, bytes, None) as a ``UserData``; both carry the run id and database hash.

Each input waits in the node's inbox up to its ``queue_size`` (the long input form ``{source: node/output,
queue_size: N}``, else the node's ``queue_size``, 8 by default) messages; a full input blocks its publisher
(``queue_policy: backpressure``) or drops its oldest message (``drop-oldest``). A node that exits with code 0
is finished; one that dies is restarted by the launcher, like a stage. The session, inbox, decoding and
liveliness token are stages.node's.
"""
from __future__ import annotations

import collections
import dataclasses
import json
import os
from dataclasses import dataclass
from typing import Any

from common.wire.messages import MESSAGE_TYPES, MessageError, UserData
from stages import node as stage
from stages.node import INBOX_MAX_BYTES, Inbox, NodeSpec, die_with_parent, log

CONFIG_ENV = "MOPED_NODE_CONFIG"
INPUT, STOP = "INPUT", "STOP"


@dataclass
class Event:
    type: str  # INPUT or STOP
    input_id: str | None = None
    value: Any = None
    topic: str | None = None


class InputInbox(Inbox):
    """A node's inbox bounded per input (dora's ``queue_size`` per input), and by bytes as a whole. Its
    items are ``(topic, data, input_id)``."""

    def __init__(self, limits: dict[str, int], policy: str, stopped):
        super().__init__(max(1, sum(limits.values())), INBOX_MAX_BYTES, policy, stopped)
        self.limits = limits
        self.waiting: collections.Counter = collections.Counter()

    def _full(self, item, size: int) -> bool:
        return bool(self._items) and (self.waiting[item[2]] >= self.limits.get(item[2], 1)
                                      or self._bytes + size > self.max_bytes)

    def _oldest_to_drop(self, item) -> int:
        """The input's oldest message (the oldest of all, when it is the bytes that are full)."""
        return next((i for i, (it, _) in enumerate(self._items) if it[2] == item[2]), 0)

    def _counted(self, item, change: int) -> None:
        self.waiting[item[2]] += change


class Node:
    """A node of the user's own: iterate over it for its events, ``send_output`` to publish."""

    def __init__(self, config: dict | None = None):
        if config is None:
            text = os.environ.get(CONFIG_ENV)
            if not text:
                raise RuntimeError(f"{CONFIG_ENV} is not set: a node of your own runs under moped launch, listed "
                                   f"in the dataflow file with its 'path'")
            config = json.loads(text)
            die_with_parent()  # started by the launcher: it dies with it, like a stage
        self.id = config["node"]
        self.inputs: dict[str, str] = dict(config.get("inputs", {}))
        self.outputs: dict[str, str] = dict(config.get("outputs", {}))
        spec = NodeSpec(node=self.id, stage="user", endpoint=config["endpoint"], prefix=config.get("prefix", "moped/"),
                        queue_size=int(config.get("queue_size", 8)),
                        queue_policy=config.get("queue_policy", "backpressure"),
                        credentials=config.get("credentials", ""), run=config.get("run", ""),
                        database=config.get("database", ""))
        self._node = stage.Node(spec)
        sizes = config.get("queue_sizes", {})
        self._node.inbox = InputInbox({name: int(sizes.get(name, spec.queue_size)) for name in self.inputs},
                                      spec.queue_policy, self._node._stop)
        self._subscribers = [self._node.session.declare_subscriber(key, self._receiver(name))
                             for name, key in self.inputs.items()]
        self._node.announce()  # subscribed: the launcher may start the source
        self._closed = False

    def _receiver(self, input_id: str):
        def on_sample(sample) -> None:
            data = sample.payload.to_bytes()
            self._node.inbox.put((str(sample.key_expr), data, input_id), len(data))
        return on_sample

    @property
    def running(self) -> bool:
        return self._node.running

    def __iter__(self):
        inbox = self._node.inbox
        try:
            while self._node.running:
                event = self._event(inbox.get(timeout=0.2))
                if event is not None:
                    yield event
            while (item := inbox.get(timeout=0)) is not None:  # stopping: what had arrived still comes
                event = self._event(item)
                if event is not None:
                    yield event
            yield Event(STOP)
        finally:
            self.close()

    def _event(self, item) -> Event | None:
        if item is None:
            return None
        topic, data, input_id = item
        try:
            message = self._node.decode(data, topic)
        except MessageError as exc:
            log(self.id, f"input {input_id}: dropped a message: {exc}")
            return None
        return Event(INPUT, input_id, message.value if isinstance(message, UserData) else message, topic)

    def send_output(self, output_id: str, value, frame_id: int = -1) -> None:
        """Publish ``value`` on output ``output_id`` (listed under the node's ``outputs``)."""
        key = self.outputs.get(output_id)
        if key is None:
            raise ValueError(f"node {self.id} has no output {output_id!r} (its outputs: "
                             f"{', '.join(self.outputs) or 'none'}; list it under outputs in the dataflow file)")
        is_message = dataclasses.is_dataclass(value) and type(value) in MESSAGE_TYPES.values()
        try:
            self._node.put(key, value if is_message else UserData(value, frame_id))
        except TypeError as exc:
            raise TypeError(f"output {output_id}: {exc} (send msgpack data: dicts with string keys, lists, "
                            f"numbers, strings, bytes, None)") from None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._node.close()

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.close()
