"""Every message of the dataflow, with its msgpack encoding (schema version ``SCHEMA_VERSION``).

A message is a dataclass; on the wire it is a msgpack map ``{"schema": "moped/<Type>", "v": 2, "run": RUN,
"db": HASH, ...fields}``: ``run`` is the graph's run id (a random token per launch) and ``db`` its model
database's content hash, so that a stage drops what another graph (an orphaned process, a stale worker) or
another database sent (``decode(..., run=, database=)``).
The steps' own dataclasses travel as they are, nested maps of their fields (``FeaturesMsg.features`` is
common.detect's ``Features``; ``Matches``, ``Cluster``, ``Hypothesis`` and ``Detection`` likewise): one set of
types in the process and between processes, encoded here, so that the steps import no msgpack.
numpy arrays travel as ``{"dtype", "shape", "data"}`` with raw little-endian bytes (descriptors as uint8,
points as float32, poses as float64: decoding gives back bit-identical arrays); images as JPEG/PNG bytes or
raw pixels with shape and dtype. No pickle: decoding follows each field's annotation, and ``decode`` raises
``MessageError`` with one line naming the topic, the field and the fault for anything else: an unknown or
missing field, a value of the wrong type, an array that does not fill its shape.
Every message carries its ``frame_id`` and ``stamps``: per stage, the wall-clock times it took the frame
in and sent it on; the messages that carry a frame down the pipeline also carry ``by``: per stage, the id of
the process that ran it (a list of worker ids for a RANSAC/LM pass).
"""
from __future__ import annotations

import dataclasses
import functools
import time
import typing
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from common.detect.clustering import Cluster
from common.detect.config import MAX_MESSAGE_BYTES
from common.detect.features import Features, ImageError, check_pixels, decode_image
from common.detect.matching import Matches
from common.detect.pipeline import Detection
from common.detect.pose import Hypothesis

SCHEMA_VERSION = 5  # 2: the steps' dataclasses nested as they are; Plan.sizes, Hypotheses.compute_ms gone;
                    # 3: MatchesMsg.features; 4: Cluster.prior; 5: Hypothesis.mirror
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
    shape: list = field(default_factory=list)  # checked by extraction, which reports a bad one dropped by name
    dtype: str = "uint8"
    stamps: dict = field(default_factory=dict)
    matcher: str = ""


def frame_image(frame: Frame, max_pixels: int) -> np.ndarray:
    """The decoded pixels of a Frame message; ImageError for one that is unusable or over ``max_pixels``."""
    if frame.encoding == "raw":
        shape = frame.shape
        if len(shape) not in (2, 3) or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0
                                                for s in shape):
            raise ImageError(f"{frame.name}: raw image shape {shape} is not (height, width[, channels]) "
                             f"of positive integers")
        check_pixels(shape[1], shape[0], frame.name, max_pixels)
        if frame.dtype != "uint8":
            raise ImageError(f"{frame.name}: raw pixels of {frame.dtype}, expected uint8")
        if len(frame.data) != int(np.prod(shape, dtype=np.int64)):
            raise ImageError(f"{frame.name}: {len(frame.data)} bytes of raw pixels do not fill shape {shape}")
        return np.frombuffer(frame.data, dtype=np.uint8).reshape(shape)
    return decode_image(frame.data, frame.name, max_pixels)


@dataclass
class FeaturesMsg:
    """A frame's features, on their way to the matching process the frame names."""
    frame_id: int
    name: str
    features: Features
    timings_ms: dict[str, float] = field(default_factory=dict)
    stamps: dict = field(default_factory=dict)
    by: dict = field(default_factory=dict)  # stage -> the process (or, for a worker pass, the list) that ran it


@dataclass
class MatchesMsg:
    """A frame's correspondences with the model database, and its features (the filtering stage's guided
    matching looks at all of them)."""
    frame_id: int
    name: str
    matches: Matches
    features: Features
    timings_ms: dict[str, float] = field(default_factory=dict)
    stamps: dict = field(default_factory=dict)
    by: dict = field(default_factory=dict)  # stage -> the process (or, for a worker pass, the list) that ran it


@dataclass
class Plan:
    """What one pass of pose estimation waits for: the frame's cluster ids, and which worker got which."""
    frame_id: int
    pass_name: str
    cluster_ids: list[int]
    assignment: dict[str, list[int]]
    timings_ms: dict[str, float] = field(default_factory=dict)
    stamps: dict = field(default_factory=dict)
    sent_at: float = 0.0
    by: dict = field(default_factory=dict)  # stage -> the process (or, for a worker pass, the list) that ran it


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
    clusters: list[Cluster]
    stamps: dict = field(default_factory=dict)
    deadline_s: float = 10.0  # the pass's deadline: the worker gives the work up after it (it is reassigned)


@dataclass
class Hypotheses:
    """A worker's results for the clusters it was given: ``results[i]`` are the hypotheses of
    ``cluster_ids[i]``."""
    frame_id: int
    pass_name: str
    worker: str
    cluster_ids: list[int]
    results: list[list[Hypothesis]]
    stamps: dict = field(default_factory=dict)


@dataclass
class Detections:
    frame_id: int
    name: str
    objects: list[Detection]
    timings_ms: dict[str, float] = field(default_factory=dict)
    stamps: dict = field(default_factory=dict)
    by: dict = field(default_factory=dict)  # stage -> the process (or, for a worker pass, the list) that ran it


@dataclass
class EndOfStream:
    """The source is done: ``frames`` were produced, of which ``dropped`` (ids) never entered the graph.
    ``token`` is the secret the launcher gave its source and sink, so that the sink knows the end is the
    source's (empty from an external source)."""
    frames: int
    dropped: list[int] = field(default_factory=list)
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


MESSAGE_TYPES = {cls.__name__: cls for cls in (Frame, FeaturesMsg, MatchesMsg, Plan, Work, Hypotheses, Detections,
                                               EndOfStream, FrameDropped, StageRestarted, SinkProgress,
                                               GraphInfo, UserData)}


@functools.cache
def fields(cls: type) -> tuple[tuple[str, Any, bool], ...]:
    """(name, type, required) of each field of a message or nested dataclass, its annotation resolved."""
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name], f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
                 for f in dataclasses.fields(cls))


def _to_wire(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        if value.dtype.name not in _DTYPES:
            raise TypeError(f"arrays of {value.dtype} are not part of the schema")
        a = np.ascontiguousarray(value, dtype=value.dtype.newbyteorder("<"))  # no copy when it already is
        return {"dtype": a.dtype.name, "shape": list(a.shape), "data": memoryview(a)}  # msgpack packs its bytes
    if dataclasses.is_dataclass(value):
        return {name: _to_wire(getattr(value, name)) for name, _, _ in fields(type(value))}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(message: Any, run: str = "", database: str = "") -> bytes:
    """msgpack bytes of a message dataclass, stamped with the graph's ``run`` id and ``database`` hash."""
    name = type(message).__name__
    if MESSAGE_TYPES.get(name) is not type(message):
        raise TypeError(f"{name} is not a message of the graph (common.wire.messages.MESSAGE_TYPES)")
    body = _to_wire(message)
    body["schema"] = f"moped/{name}"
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
        raise ValueError(f"{where}: expected an array (dtype, shape, data), got {type(value).__name__}")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype not in _DTYPES or not isinstance(shape, list) or not isinstance(data, bytes) \
            or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise ValueError(f"{where}: malformed array header")
    dt = np.dtype(dtype).newbyteorder("<")
    if len(data) != int(np.prod(shape, dtype=np.int64)) * dt.itemsize:
        raise ValueError(f"{where}: {len(data)} bytes do not fill shape {shape} of {dtype}")
    return np.frombuffer(data, dtype=dt).astype(np.dtype(dtype)).reshape(shape)


_PLAIN = {int: int, float: (int, float), str: str, bytes: bytes, list: list, dict: dict}


def _from_wire(tp: Any, value: Any, where: str) -> Any:
    """``value`` (decoded msgpack) as type ``tp``: a dataclass, an array, ``list[T]``, ``dict[str, T]``, a
    plain type or Any; ValueError naming ``where`` (the field's path) when it is not one."""
    if tp is np.ndarray:
        return _array(value, where)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a {tp.__name__} map, got {type(value).__name__}")
        known = fields(tp)
        unknown = set(value) - {name for name, _, _ in known}
        if unknown:
            raise ValueError(f"{where}: unknown field {sorted(unknown, key=str)[0]!r:.64}")
        missing = [name for name, _, required in known if required and name not in value]
        if missing:
            raise ValueError(f"{where}: missing field '{missing[0]}'")
        return tp(**{name: _from_wire(t, value[name], f"{where}.{name}") for name, t, _ in known if name in value})
    if tp is Any:
        return value
    origin, args = typing.get_origin(tp) or tp, typing.get_args(tp)
    expected = _PLAIN[origin]
    if not isinstance(value, expected) or isinstance(value, bool):
        raise ValueError(f"{where}: expected {getattr(origin, '__name__', origin)}, got {type(value).__name__}")
    if origin is list and args:
        return [_from_wire(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict and args:
        return {_from_wire(args[0], k, where): _from_wire(args[1], v, f"{where}[{k!r:.64}]") for k, v in value.items()}
    return float(value) if tp is float else value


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
        return _from_wire(cls, body, schema)
    except (ValueError, TypeError) as exc:
        raise MessageError(f"topic {topic}: {exc}") from None
