"""``dataflow.yaml``: the graph's stages, replicas, queues, parameters and zenoh endpoint, validated.

The file follows dora-rs's ``dataflow.yml`` where it fits: a ``nodes:`` list, each node with an ``id``,
``inputs: {name: node/output}``, ``outputs``, ``queue_size`` and a ``queue_policy`` (``backpressure`` or
``drop-oldest``), plus ``stage`` (which MOPED step it runs; defaults to the id) and ``replicas`` (for the
stages that scale out: extraction, matching, coarse and fine). Unknown keys, values of the wrong type and
impossible graphs (a cycle, an input nobody produces, a stage missing or wired to the wrong producer) are
rejected with one line naming the key.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common.config import read_yaml

# stage -> (its inputs as {name: producing stage/output}, its outputs)
STAGES: dict[str, tuple[dict[str, str], list[str]]] = {
    "source": ({}, ["frames"]),
    "extraction": ({"frames": "source/frames"}, ["features"]),
    "matching": ({"features": "extraction/features"}, ["matches"]),
    "clustering": ({"matches": "matching/matches"}, ["clusters"]),
    "coarse": ({"clusters": "clustering/clusters"}, ["hypotheses"]),
    "merging": ({"matches": "matching/matches", "hypotheses": "coarse/hypotheses"}, ["clusters"]),
    "fine": ({"clusters": "merging/clusters"}, ["hypotheses"]),
    "filtering": ({"matches": "matching/matches", "hypotheses": "fine/hypotheses"}, ["detections"]),
    "sink": ({"detections": "filtering/detections"}, []),
}
SCALABLE = {"extraction", "matching", "coarse", "fine"}
QUEUE_POLICIES = ("backpressure", "drop-oldest")
TOP_KEYS = {"zenoh", "models", "camera", "config", "nodes"}
ZENOH_KEYS = {"listen", "prefix", "credentials"}
NODE_KEYS = {"id", "stage", "replicas", "inputs", "outputs", "queue_size", "queue_policy", "timeout_s"}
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


@dataclass
class Dataflow:
    nodes: list[NodeDef]
    listen: str = "tcp/127.0.0.1:7447"
    prefix: str = "moped/"
    models: str | None = None
    camera: str | None = None
    config: dict = field(default_factory=dict)
    credentials: str | None = None  # a user:password file (common.access): only its users may join

    def node(self, stage: str) -> NodeDef:
        return next(n for n in self.nodes if n.stage == stage)

    def timeout_s(self, stage: str) -> float:
        """The node's ``timeout_s``, or the default for its stage."""
        value = self.node(stage).timeout_s
        return TIMEOUTS[stage] if value is None else float(value)


def _unknown(keys, allowed, where: str) -> None:
    extra = sorted(set(keys) - allowed)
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
    nodes = [_parse_node(n, f"{name}: nodes[{i}]") for i, n in enumerate(raw_nodes)]
    _check_graph(nodes, name)

    def path(value):
        return None if value is None else str((base / value) if base and not Path(value).is_absolute() else value)

    return Dataflow(nodes, _text(zen, "listen", f"{name}: zenoh", "tcp/127.0.0.1:7447"),
                    _prefix(_text(zen, "prefix", f"{name}: zenoh", "moped/"), f"{name}: zenoh"),
                    path(_text(doc, "models", name)), path(_text(doc, "camera", name)), config,
                    path(_text(zen, "credentials", f"{name}: zenoh")))


def _parse_node(raw, where: str) -> NodeDef:
    if not isinstance(raw, dict) or not isinstance(raw.get("id"), str):
        raise DataflowError(f"{where}: a node needs an 'id' (a string)")
    where = f"{where} ({raw['id']})"
    _unknown(raw, NODE_KEYS, where)
    node = NodeDef(id=raw["id"], stage=_text(raw, "stage", where, raw["id"]),
                   replicas=raw.get("replicas", 1), inputs=raw.get("inputs") or {},
                   outputs=raw.get("outputs") or [], queue_size=raw.get("queue_size", 8),
                   queue_policy=raw.get("queue_policy", "backpressure"), timeout_s=raw.get("timeout_s"))
    if node.stage not in STAGES:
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


def load_dataflow(path: str | Path) -> Dataflow:
    path = Path(path)
    return parse_dataflow(read_yaml(path, DataflowError, str(path)), str(path), path.parent)
