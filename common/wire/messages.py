"""Every message of the dataflow, with its msgpack encoding (schema version ``SCHEMA_VERSION``).

A message is a dataclass; on the wire it is a msgpack map ``{"schema": "moped/<Type>", "v": 1, "run": RUN,
"db": HASH, ...fields}``: ``run`` is the graph's run id (a random token per launch) and ``db`` its model
database's content hash, so that a stage drops what another graph (an orphaned process, a stale worker) or
another database sent (``decode(..., run=, database=)``).
numpy arrays travel as ``{"dtype", "shape", "data"}`` with raw little-endian bytes (descriptors as uint8,
points as float32, poses as float64: decoding gives back bit-identical arrays); images as JPEG/PNG bytes or
raw pixels with shape and dtype. No pickle: only maps, lists, numbers, strings and bytes are decoded, and
``decode`` raises ``MessageError`` with one line naming the topic and the fault for anything else.
Every message carries its ``frame_id`` and ``stamps``: per stage, the wall-clock times it took the frame
in and sent it on; the messages that carry a frame down the pipeline also carry ``by``: per stage, the id of
the process that ran it (a list of worker ids for a RANSAC/LM pass).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from common.detect.config import MAX_MESSAGE_BYTES

SCHEMA_VERSION = 1
_DTYPES = {"uint8", "int32", "int64", "float32", "float64"}


class MessageError(ValueError):
    """A message that cannot be decoded; the text is one line naming the topic and the fault."""


def stamp(stamps: dict, stage: str, start: float) -> dict:
    """``stamps`` plus this stage's [in, out] wall-clock times (seconds since the epoch)."""
    return {**stamps, stage: [start, time.time()]}


@dataclass
class Frame:
    """An input image: ``data`` is JPEG/PNG bytes (``encoding`` "jpeg"/"png") or raw pixels ("raw", with
    ``shape`` and ``dtype``). ``name`` says where it came from (a path, ``camera:0#17``). ``matcher`` is the
    matching process its features go to (the source chooses it)."""
    frame_id: int
    name: str
    encoding: str
    data: bytes
    shape: list = field(default_factory=list)
    dtype: str = "uint8"
    stamps: dict = field(default_factory=dict)
    matcher: str = ""


@dataclass
class FeaturesMsg:
    frame_id: int
    name: str
    xy: np.ndarray
    descriptors: np.ndarray
    timings_ms: dict = field(default_factory=dict)
    stamps: dict = field(default_factory=dict)
    by: dict = field(default_factory=dict)  # stage -> the process (or, for a worker pass, the list) that ran it


@dataclass
class MatchesMsg:
    frame_id: int
    name: str
    query: np.ndarray
    row: np.ndarray
    model: np.ndarray
    xy: np.ndarray
    xyz: np.ndarray
    timings_ms: dict = field(default_factory=dict)
    stamps: dict = field(default_factory=dict)
    by: dict = field(default_factory=dict)  # stage -> the process (or, for a worker pass, the list) that ran it


@dataclass
class Plan:
    """What one pass of pose estimation waits for: the frame's cluster ids and sizes, and who got which."""
    frame_id: int
    pass_name: str
    cluster_ids: list
    sizes: list
    assignment: dict
    timings_ms: dict = field(default_factory=dict)
    stamps: dict = field(default_factory=dict)
    sent_at: float = 0.0
    by: dict = field(default_factory=dict)  # stage -> the process (or, for a worker pass, the list) that ran it


@dataclass
class ClusterData:
    """One cluster on the wire (see common.detect.clustering.Cluster)."""
    id: int
    model: int
    idx: np.ndarray
    xy: np.ndarray
    xyz: np.ndarray


@dataclass
class Work:
    """Clusters for one worker, with everything needed to process them (camera matrix ``K``, the pass's
    RANSAC parameters and seed), so that a worker attached at run time needs no configuration."""
    frame_id: int
    pass_name: str
    pass_index: int
    worker: str
    K: np.ndarray
    ransac: dict
    seed: int
    clusters: list  # of ClusterData
    stamps: dict = field(default_factory=dict)
    deadline_s: float = 10.0  # the pass's deadline: the worker gives the work up after it (it is reassigned)


@dataclass
class HypothesisData:
    model: int
    rvec: np.ndarray
    tvec: np.ndarray
    support: np.ndarray
    score: float = 0.0


@dataclass
class Hypotheses:
    """A worker's results for the clusters it was given: ``results[i]`` are the hypotheses of
    ``cluster_ids[i]``."""
    frame_id: int
    pass_name: str
    worker: str
    cluster_ids: list
    results: list  # of lists of HypothesisData
    compute_ms: float = 0.0
    stamps: dict = field(default_factory=dict)


@dataclass
class DetectionData:
    model: str
    rvec: np.ndarray
    tvec: np.ndarray
    score: float
    inliers: int


@dataclass
class Detections:
    frame_id: int
    name: str
    objects: list  # of DetectionData
    timings_ms: dict = field(default_factory=dict)
    stamps: dict = field(default_factory=dict)
    by: dict = field(default_factory=dict)  # stage -> the process (or, for a worker pass, the list) that ran it


@dataclass
class EndOfStream:
    """The source is done: ``frames`` were produced, of which ``dropped`` (ids) never entered the graph.
    ``token`` is the secret the launcher gave its source and sink, so that the sink knows the end is the
    source's (empty from an external source)."""
    frames: int
    dropped: list = field(default_factory=list)
    frame_id: int = -1
    stamps: dict = field(default_factory=dict)
    token: str = ""


@dataclass
class FrameDropped:
    """A frame that will not complete: which stage gave it up and why (one line)."""
    frame_id: int
    name: str
    stage: str
    reason: str
    stamps: dict = field(default_factory=dict)


@dataclass
class StageRestarted:
    """The launcher restarted ``node`` (a ``stage`` process) after it exited with ``reason``; it is live
    again. The source sends its frames in flight once more (they may have been lost in the dead process)."""
    node: str
    stage: str
    reason: str
    restart: int
    frame_id: int = -1
    stamps: dict = field(default_factory=dict)


@dataclass
class SinkProgress:
    """The sink has printed every frame before ``next_frame``: a restarted sink resumes there."""
    next_frame: int
    frame_id: int = -1
    stamps: dict = field(default_factory=dict)


@dataclass
class GraphInfo:
    """What the launcher serves on ``graph`` (a queryable) to processes that join from outside: the run id
    and database hash every message must carry, and the database's model names; and what a stage needs so
    that it needs no files (stages.serving): the DetectorConfig overrides (the seed included), the camera
    (Camera.to_dict), the passes' deadlines and the sha256 of the database's archive (a blob on
    ``graph/blob/``)."""
    run_id: str
    database_hash: str
    models: list
    frame_id: int = -1
    stamps: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    camera: dict = field(default_factory=dict)
    deadlines: dict = field(default_factory=dict)
    database_blob: str = ""


@dataclass
class UserData:
    """Data a node of the user's own sends that is not a message of the graph (stages.user_node).
    ``value`` is any msgpack data: maps with string keys, lists, numbers, strings, bytes, None (numpy arrays
    travel as in every message and arrive as their ``{"dtype", "shape", "data"}`` maps)."""
    value: Any
    frame_id: int = -1
    stamps: dict = field(default_factory=dict)


MESSAGE_TYPES = {cls.__name__: cls for cls in (Frame, FeaturesMsg, MatchesMsg, Plan, ClusterData, Work,
                                               HypothesisData, Hypotheses, DetectionData, Detections,
                                               EndOfStream, FrameDropped, StageRestarted, SinkProgress,
                                               GraphInfo, UserData)}
_NESTED = {("Work", "clusters"): ClusterData, ("Hypotheses", "results"): HypothesisData,
           ("Detections", "objects"): DetectionData}


def _to_wire(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        if a.dtype.name not in _DTYPES:
            raise TypeError(f"arrays of {a.dtype} are not part of the schema")
        return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.astype(a.dtype.newbyteorder("<")).tobytes()}
    if dataclasses.is_dataclass(value):
        return {f.name: _to_wire(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(message: Any, run: str = "", database: str = "") -> bytes:
    """msgpack bytes of a message dataclass, stamped with the graph's ``run`` id and ``database`` hash."""
    body = _to_wire(message)
    body["schema"] = f"moped/{type(message).__name__}"
    body["v"] = SCHEMA_VERSION
    body["run"], body["db"] = run, database
    return msgpack.packb(body, use_bin_type=True)


# Messages that hold no model index: valid against any database.
DATABASE_FREE = {"Frame", "FeaturesMsg", "EndOfStream", "FrameDropped", "StageRestarted", "SinkProgress"}


def restamp(data: bytes, run: str, database: str) -> bytes:
    """A recorded message's bytes re-stamped for another graph (a recording replayed into a new one): its
    ``run`` id, and its ``database`` when the message holds no model index (DATABASE_FREE). Matches or
    hypotheses keep the database they were made with, so a graph with another database refuses them.
    Anything that is not a message map is returned as it is (the receiving stage names the fault)."""
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True, max_bin_len=MAX_MESSAGE_BYTES)
    except Exception:  # msgpack raises several types for garbage
        return data
    if not isinstance(body, dict) or not isinstance(body.get("schema"), str):
        return data
    body["run"] = run
    if body["schema"][len("moped/"):] in DATABASE_FREE:
        body["db"] = database
    return msgpack.packb(body, use_bin_type=True)


def _array(value: Any, where: str) -> np.ndarray:
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise ValueError(f"{where}: expected an array")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype not in _DTYPES or not isinstance(shape, list) or not isinstance(data, bytes) \
            or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise ValueError(f"{where}: malformed array header")
    dt = np.dtype(dtype).newbyteorder("<")
    if len(data) != int(np.prod(shape, dtype=np.int64)) * dt.itemsize:
        raise ValueError(f"{where}: {len(data)} bytes do not fill shape {shape} of {dtype}")
    return np.frombuffer(data, dtype=dt).astype(np.dtype(dtype)).reshape(shape)


def _from_wire(cls: type, body: Any, where: str) -> Any:
    if not isinstance(body, dict):
        raise ValueError(f"{where}: expected a map")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in body:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ValueError(f"{where}: missing field '{f.name}'")
            continue
        value, path = body[f.name], f"{where}.{f.name}"
        nested = _NESTED.get((cls.__name__, f.name))
        if f.type == "np.ndarray":
            value = _array(value, path)
        elif nested is not None:
            if not isinstance(value, list):
                raise ValueError(f"{path}: expected a list")
            if cls is Hypotheses:
                value = [[_from_wire(nested, h, path) for h in _list(r, path)] for r in value]
            else:
                value = [_from_wire(nested, v, path) for v in value]
        else:
            value = _check_plain(value, f.type, path)
        kwargs[f.name] = value
    return cls(**kwargs)


def _list(value: Any, where: str) -> list:
    if not isinstance(value, list):
        raise ValueError(f"{where}: expected a list")
    return value


_PLAIN = {"int": int, "float": (int, float), "str": str, "bytes": bytes, "list": list, "dict": dict}


def _check_plain(value: Any, type_name: str, where: str) -> Any:
    expected = _PLAIN.get(type_name)
    if expected is not None and (not isinstance(value, expected) or isinstance(value, bool)):
        raise ValueError(f"{where}: expected {type_name}, got {type(value).__name__}")
    return float(value) if type_name == "float" else value


def decode(data: bytes, topic: str = "?", expect: type | None = None, run: str | None = None,
           database: str | None = None) -> Any:
    """The message in ``data``; MessageError (one line, naming ``topic``) when it is not a valid one, or
    when ``run`` / ``database`` are given and the message names another run or database."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError(f"topic {topic}: a message of {len(data) / 2**20:.0f} MiB exceeds the "
                           f"{MAX_MESSAGE_BYTES >> 20} MiB cap")
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True, max_bin_len=MAX_MESSAGE_BYTES)
    except Exception as exc:  # msgpack raises several types for garbage
        raise MessageError(f"topic {topic}: not msgpack ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise MessageError(f"topic {topic}: not a message map")
    schema, version = body.pop("schema", None), body.pop("v", None)
    sender_run, sender_db = body.pop("run", ""), body.pop("db", "")
    cls = MESSAGE_TYPES.get(schema[len("moped/"):]) if isinstance(schema, str) and schema.startswith("moped/") else None
    if cls is None:
        raise MessageError(f"topic {topic}: unknown schema {schema!r}")
    if version != SCHEMA_VERSION:
        raise MessageError(f"topic {topic}: {schema} schema version {version!r}, this build reads {SCHEMA_VERSION}")
    if expect is not None and cls is not expect:
        raise MessageError(f"topic {topic}: expected {expect.__name__}, got {cls.__name__}")
    if run is not None and sender_run != run:
        raise MessageError(f"topic {topic}: {cls.__name__} of another graph (run {str(sender_run)[:16]!r}, "
                           f"this graph's is {run!r})")
    if database is not None and sender_db != database:
        raise MessageError(f"topic {topic}: {cls.__name__} made with another model database "
                           f"({str(sender_db)[:16]!r}, this graph's is {database!r})")
    try:
        return _from_wire(cls, body, cls.__name__)
    except (ValueError, TypeError) as exc:
        raise MessageError(f"topic {topic}: {exc}") from None
