"""``dataflow.yaml``: the graph's stages, replicas, queues, parameters and zenoh endpoint, validated.

The file follows dora-rs's ``dataflow.yml`` where it fits: a ``nodes:`` list, each node with an ``id``,
``inputs: {name: node/output}``, ``outputs``, ``queue_size`` and a ``queue_policy`` (``backpressure`` or
``drop-oldest``), plus ``stage`` (which MOPED step it runs; defaults to the id) and ``replicas`` (for the
stages that scale out: extraction, matching, coarse and fine). Unknown keys, values of the wrong type and
impossible graphs (a cycle, an input nobody produces, a stage missing or wired to the wrong producer) are
rejected with one line naming the key.

Each input names the output it reads, ``node_id/output`` (or dora's long form ``{source: node_id/output,
queue_size: N}``), and that output's zenoh key expression is what the reading process subscribes to
(``output_topic``): a stage's output is its topic of ``common.wire.topics`` (the point-to-point ones, frames and
features, as a wildcard over their processes), the output ``o`` of a node of the user's own is
``PREFIX/nodes/<id>/<o>``. A node of the user's own has a ``path`` (a Python file, relative to the dataflow
file), optional ``args`` (a list of strings, or one string split as a shell would) and ``env`` (a mapping of
strings); the launcher runs it as ``python PATH ARGS`` in the dataflow file's folder (stages.user_node).
"""
from __future__ import annotations

import math
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common.detect.config import read_yaml
from common.wire.topics import SCALABLE, Topics
from stages.shared_memory import DEFAULT_MODE, SharedMemoryError, check_mode

# stage -> (its inputs as {name: producing stage/output}, its outputs)
STAGES: dict[str, tuple[dict[str, str], list[str]]] = {
    "source": ({}, ["frames"]),
    "extraction": ({"frames": "source/frames"}, ["features"]),
    "matching": ({"features": "extraction/features"}, ["matches"]),
    "clustering": ({"matches": "matching/matches"}, ["clusters"]),
    "coarse": ({"clusters": "clustering/clusters"}, ["hypotheses"]),
    "merging": ({"matches": "matching/matches", "hypotheses": "coarse/hypotheses"}, ["clusters"]),
    "fine": ({"clusters": "merging/clusters"}, ["hypotheses"]),
    "filtering": ({"matches": "matching/matches", "hypotheses": "fine/hypotheses", "frames": "source/frames"},
                  ["detections"]),
    "sink": ({"detections": "filtering/detections"}, []),
}
QUEUE_POLICIES = ("backpressure", "drop-oldest")
TOP_KEYS = {"zenoh", "models", "camera", "config", "nodes"}
ZENOH_KEYS = {"listen", "prefix", "credentials", "shared_memory"}
NODE_KEYS = {"id", "stage", "replicas", "inputs", "outputs", "queue_size", "queue_policy", "timeout_s"}
# a node of the user's own (it has a 'path'): its keys, and those of an input's long form
USER_STAGE = "user"
USER_NODE_KEYS = {"id", "path", "args", "env", "inputs", "outputs", "queue_size", "queue_policy"}
INPUT_KEYS = {"source", "queue_size"}
NAME = re.compile(r"[A-Za-z0-9_-]+")  # a user node's id and output names: one chunk of a zenoh key
# (stage, output) -> its topic (common.wire.topics); frames and features go point to point, read with a wildcard
OUTPUT_TOPICS = {("source", "frames"): lambda t: t.frames("*"),
                 ("extraction", "features"): lambda t: t.features("*"),
                 ("matching", "matches"): lambda t: t.matches,
                 ("clustering", "clusters"): lambda t: t.plan("coarse"),
                 ("coarse", "hypotheses"): lambda t: t.hypotheses("coarse"),
                 ("merging", "clusters"): lambda t: t.plan("fine"),
                 ("fine", "hypotheses"): lambda t: t.hypotheses("fine"),
                 ("filtering", "detections"): lambda t: t.detections}
# what a node's timeout_s bounds: the source gives up a frame with no result, a scheduler gives a worker's
# unanswered clusters to other workers
TIMEOUTS = {"source": 60.0, "coarse": 10.0, "fine": 10.0}


class DataflowError(ValueError):
    """A dataflow file that cannot describe a MOPED graph; one line naming the file and the key."""


@dataclass
class NodeDef:
    id: str
    stage: str
    replicas: int = 1
    inputs: dict = field(default_factory=dict)
    outputs: list = field(default_factory=list)
    queue_size: int = 8
    queue_policy: str = "backpressure"
    timeout_s: float | None = None
    path: str | None = None  # a node of the user's own: its Python file (absolute), ARGS and environment
    args: list = field(default_factory=list)
    env: dict = field(default_factory=dict)
    input_queues: dict = field(default_factory=dict)  # input name -> queue_size (dora's long input form)


def output_topic(node: NodeDef, output: str, prefix: str = "moped/") -> str:
    """The zenoh key expression that ``node``'s ``output`` is published on (what its readers subscribe to)."""
    topics = Topics(prefix)
    if node.path is not None:
        return topics.node_output(node.id, output)
    return OUTPUT_TOPICS[(node.stage, output)](topics)


@dataclass
class Dataflow:
    nodes: list[NodeDef]
    listen: str = "tcp/127.0.0.1:7450"
    prefix: str = "moped/"
    models: str | None = None
    camera: str | None = None
    config: dict = field(default_factory=dict)
    credentials: str | None = None  # a user:password file (common.wire.access): only its users may join
    folder: str = ""  # the dataflow file's folder (absolute): where the user's own nodes run
    shared_memory: str = DEFAULT_MODE  # stages.shared_memory's mode: buffers, zenoh or off

    def node(self, stage: str) -> NodeDef:
        return next(n for n in self.nodes if n.stage == stage)

    def user_nodes(self) -> list[NodeDef]:
        return [n for n in self.nodes if n.path is not None]

    def topic(self, ref: str) -> str:
        """The key expression of ``ref``, an output ``node_id/output`` of this graph."""
        producer, _, output = ref.partition("/")
        return output_topic(next(n for n in self.nodes if n.id == producer), output, self.prefix)

    def input_topics(self, node: NodeDef) -> dict[str, str]:
        return {name: self.topic(ref) for name, ref in node.inputs.items()}

    def output_topics(self, node: NodeDef) -> dict[str, str]:
        return {name: output_topic(node, name, self.prefix) for name in node.outputs}

    def timeout_s(self, stage: str) -> float:
        """The node's ``timeout_s``, or the default for its stage."""
        value = self.node(stage).timeout_s
        return TIMEOUTS[stage] if value is None else float(value)


def _unknown(keys, allowed, where: str) -> None:
    extra = sorted(str(k) for k in set(keys) - allowed)
    if extra:
        raise DataflowError(f"{where}: unknown key '{extra[0]}' (allowed: {', '.join(sorted(allowed))})")


def _text(mapping: dict, key: str, where: str, default: str | None = None) -> str | None:
    """``mapping[key]``, which must be a string; ``default`` when it is absent or null."""
    value = mapping.get(key)
    if value is None:
        return default
    if not isinstance(value, str):
        raise DataflowError(f"{where}: '{key}' must be a string, got {type(value).__name__}")
    return value


def _prefix(value: str, where: str) -> str:
    """The topic prefix: every topic is PREFIX/name, so it must be a zenoh key without wildcards."""
    try:
        zenoh.KeyExpr(value.rstrip("/"))
    except zenoh.ZError:
        raise DataflowError(f"{where}: 'prefix' {value!r} is not a zenoh key prefix (chunks of text between "
                            f"single slashes, no # or ?)") from None
    if "*" in value or "$" in value:
        raise DataflowError(f"{where}: 'prefix' {value!r} is not a zenoh key prefix (no wildcards * or $)")
    return value


def parse_dataflow(doc, name: str = "dataflow.yaml", base: Path | None = None) -> Dataflow:
    """Validate a parsed YAML document; relative ``models``/``camera`` paths are taken from ``base``."""
    if not isinstance(doc, dict):
        raise DataflowError(f"{name}: expected a mapping with a 'nodes' list")
    _unknown(doc, TOP_KEYS, name)
    zen = doc.get("zenoh") or {}
    if not isinstance(zen, dict):
        raise DataflowError(f"{name}: 'zenoh' must be a mapping")
    _unknown(zen, ZENOH_KEYS, f"{name}: zenoh")
    config = doc.get("config") or {}
    if not isinstance(config, dict) or not all(isinstance(k, str) for k in config):
        raise DataflowError(f"{name}: 'config' must be a mapping of DetectorConfig sections")
    raw_nodes = doc.get("nodes")
    if not isinstance(raw_nodes, list) or not raw_nodes:
        raise DataflowError(f"{name}: 'nodes' must be a non-empty list")
    folder = Path(base or ".").resolve()
    nodes = [_parse_node(n, f"{name}: nodes[{i}]", folder) for i, n in enumerate(raw_nodes)]
    _check_graph(nodes, name)

    def path(value):
        return None if value is None else str((base / value) if base and not Path(value).is_absolute() else value)

    try:
        shared_memory = check_mode(_text(zen, "shared_memory", f"{name}: zenoh", DEFAULT_MODE),
                                   f"{name}: zenoh: 'shared_memory'")
    except SharedMemoryError as exc:
        raise DataflowError(str(exc)) from None
    return Dataflow(nodes, _text(zen, "listen", f"{name}: zenoh", "tcp/127.0.0.1:7450"),
                    _prefix(_text(zen, "prefix", f"{name}: zenoh", "moped/"), f"{name}: zenoh"),
                    path(_text(doc, "models", name)), path(_text(doc, "camera", name)), config,
                    path(_text(zen, "credentials", f"{name}: zenoh")), str(folder), shared_memory)


def _inputs(raw, where: str, user: bool) -> tuple[dict, dict]:
    """A node's inputs as {name: 'node/output'} and {name: queue_size} (from dora's long form)."""
    if not isinstance(raw, dict):
        return raw, {}
    inputs, queues = {}, {}
    for key, value in raw.items():
        if isinstance(value, dict) and isinstance(key, str):
            _unknown(value, INPUT_KEYS, f"{where}: inputs.{key}")
            if not isinstance(value.get("source"), str):
                raise DataflowError(f"{where}: inputs.{key}: 'source' must be a 'node/output' string")
            if "queue_size" in value:
                size = value["queue_size"]
                if not isinstance(size, int) or isinstance(size, bool) or size < 1:
                    raise DataflowError(f"{where}: inputs.{key}: 'queue_size' must be a positive integer")
                if not user:
                    raise DataflowError(f"{where}: inputs.{key}: 'queue_size' is for the inputs of a node of your "
                                        f"own (a stage's inbox is bounded by its node's queue_size)")
                queues[key] = size
            value = value["source"]
        inputs[key] = value
    return inputs, queues


def _user_node(raw: dict, where: str, folder: Path) -> NodeDef:
    """A node of the user's own: ``path`` (a Python file, relative to the dataflow file), ``args``, ``env``."""
    _unknown(raw, USER_NODE_KEYS, where)
    if not NAME.fullmatch(raw["id"]):
        raise DataflowError(f"{where}: the id of a node of your own must be letters, digits, _ and - only")
    path = _text(raw, "path", where)
    if path is None or not (folder / path).is_file():
        raise DataflowError(f"{where}: 'path' {path!r} is not a file (relative to the dataflow file's folder)")
    args = raw.get("args") or []
    if isinstance(args, str):
        try:
            args = shlex.split(args)
        except ValueError as exc:
            raise DataflowError(f"{where}: 'args': {exc}") from None
    if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
        raise DataflowError(f"{where}: 'args' must be a list of strings or a string")
    env = raw.get("env") or {}
    if not isinstance(env, dict) or not all(isinstance(v, str) for v in [*env, *env.values()]):
        raise DataflowError(f"{where}: 'env' must be a mapping of names to strings (quote numbers)")
    inputs, queues = _inputs(raw.get("inputs") or {}, where, True)
    node = NodeDef(id=raw["id"], stage=USER_STAGE, inputs=inputs, outputs=raw.get("outputs") or [],
                   queue_size=raw.get("queue_size", 8), queue_policy=raw.get("queue_policy", "backpressure"),
                   path=str((folder / path).resolve()), args=args, env=env, input_queues=queues)
    return node


def _parse_node(raw, where: str, folder: Path) -> NodeDef:
    if not isinstance(raw, dict) or not isinstance(raw.get("id"), str):
        raise DataflowError(f"{where}: a node needs an 'id' (a string)")
    where = f"{where} ({raw['id']})"
    if "path" in raw:
        node = _user_node(raw, where, folder)
    else:
        own = sorted(set(raw) & (USER_NODE_KEYS - NODE_KEYS))
        if own:
            raise DataflowError(f"{where}: '{own[0]}' is for a node of your own, which needs a 'path'")
        _unknown(raw, NODE_KEYS, where)
        node = NodeDef(id=raw["id"], stage=_text(raw, "stage", where, raw["id"]),
                       replicas=raw.get("replicas", 1), inputs=_inputs(raw.get("inputs") or {}, where, False)[0],
                       outputs=raw.get("outputs") or [], queue_size=raw.get("queue_size", 8),
                       queue_policy=raw.get("queue_policy", "backpressure"), timeout_s=raw.get("timeout_s"))
    if node.stage not in STAGES and node.path is None:
        raise DataflowError(f"{where}: unknown stage '{node.stage}' (one of {', '.join(STAGES)})")
    if not isinstance(node.replicas, int) or isinstance(node.replicas, bool) or node.replicas < 1:
        raise DataflowError(f"{where}: 'replicas' must be a positive integer")
    if node.replicas > 1 and node.stage not in SCALABLE:
        raise DataflowError(f"{where}: 'replicas' > 1 only for {', '.join(sorted(SCALABLE))}")
    if not isinstance(node.queue_size, int) or isinstance(node.queue_size, bool) or node.queue_size < 1:
        raise DataflowError(f"{where}: 'queue_size' must be a positive integer")
    if node.queue_policy not in QUEUE_POLICIES:
        raise DataflowError(f"{where}: 'queue_policy' must be one of {', '.join(QUEUE_POLICIES)}")
    if node.timeout_s is not None and (node.stage not in TIMEOUTS or isinstance(node.timeout_s, bool)
                                       or not isinstance(node.timeout_s, (int, float))
                                       or not 0 < node.timeout_s < math.inf):  # NaN fails this too
        raise DataflowError(f"{where}: 'timeout_s' must be a finite positive number (seconds), for "
                            f"{', '.join(TIMEOUTS)} only")
    if not isinstance(node.inputs, dict) or not isinstance(node.outputs, list) or not all(
            isinstance(v, str) for v in [*node.inputs, *node.inputs.values(), *node.outputs]):
        raise DataflowError(f"{where}: 'inputs' must be a mapping of names to 'node/output' strings and "
                            f"'outputs' a list of names")
    bad = next((o for o in node.outputs if node.path is not None and not NAME.fullmatch(o)), None)
    if bad is not None:
        raise DataflowError(f"{where}: output {bad!r}: a name of letters, digits, _ and - only")
    return node


def _check_graph(nodes: list[NodeDef], name: str) -> None:
    by_id = {}
    for n in nodes:
        if n.id in by_id:
            raise DataflowError(f"{name}: node id '{n.id}' appears twice")
        by_id[n.id] = n
    for n in nodes:
        for key, ref in n.inputs.items():
            producer, _, output = str(ref).partition("/")
            if producer not in by_id or output not in by_id[producer].outputs:
                raise DataflowError(f"{name}: {n.id}.inputs.{key}: '{ref}' is produced by no node")
    # A cycle anywhere makes the graph impossible (depth-first search, colouring nodes).
    colour: dict[str, int] = {}

    def visit(node_id: str, trail: list[str]) -> None:
        colour[node_id] = 1
        for ref in by_id[node_id].inputs.values():
            producer = str(ref).partition("/")[0]
            if colour.get(producer) == 1:
                raise DataflowError(f"{name}: cycle {' -> '.join([*trail, node_id, producer])}")
            if producer not in colour:
                visit(producer, [*trail, node_id])
        colour[node_id] = 2

    for n in nodes:
        if n.id not in colour:
            visit(n.id, [])
    stages = {}
    for n in nodes:
        if n.path is not None:
            continue
        if n.stage in stages:
            raise DataflowError(f"{name}: stage '{n.stage}' appears twice ({stages[n.stage]}, {n.id}); "
                                f"use 'replicas' to scale it")
        stages[n.stage] = n.id
    for stage, (inputs, outputs) in STAGES.items():
        if stage not in stages:
            raise DataflowError(f"{name}: no node runs stage '{stage}'")
        node = by_id[stages[stage]]
        for key, ref in inputs.items():
            want_stage, _, want_output = ref.partition("/")
            got = node.inputs.get(key)
            producer = str(got).partition("/")[0] if got else None
            if got is None or by_id[producer].stage != want_stage or str(got).partition("/")[2] != want_output:
                raise DataflowError(f"{name}: {node.id}.inputs.{key} must come from the {want_stage} "
                                    f"stage's '{want_output}'")
        missing = set(outputs) - set(node.outputs)
        if missing:
            raise DataflowError(f"{name}: {node.id}.outputs must list '{sorted(missing)[0]}'")
        # a stage reads and publishes its own topics only: anything more would wire nothing
        extra = sorted(set(node.inputs) - set(inputs))
        if extra:
            raise DataflowError(f"{name}: {node.id}.inputs.{extra[0]}: the {stage} stage reads only "
                                f"{', '.join(inputs) or 'no inputs'}")
        extra = sorted(set(node.outputs) - set(outputs))
        if extra:
            raise DataflowError(f"{name}: {node.id}.outputs: the {stage} stage publishes only "
                                f"{', '.join(outputs) or 'nothing'}, not '{extra[0]}'")


def load_dataflow(path: str | Path) -> Dataflow:
    path = Path(path)
    return parse_dataflow(read_yaml(path, DataflowError, str(path)), str(path), path.parent)
