"""Recordings of the dataflow: every zenoh message of the graph in an mcap file, and read back (live
recording and replay over zenoh are launcher.recording's).

Layout of a recording: one channel per topic (and message type) carrying the message's own msgpack bytes
(message encoding ``msgpack``, a schema ``moped/<Type>`` per type with a JSON-schema description), log time
= when the recorder received it, publish time = the sending stage's output stamp (``Plan.sent_at`` for
plans; the log time where a message has no stamps). A payload that is no valid message is still recorded,
schemaless (``application/octet-stream``). Beside them, Foxglove views (common.recording.foxglove): ``/moped/image``,
``/moped/camera_calibration``, ``/moped/annotations``, ``/moped/scene``, ``/tf`` (foxglove-sdk's messages,
protobuf, with the schemas the SDK publishes) and ``/moped/timing`` (JSON), stamped and logged at the frame's
capture time. Older recordings' JSON views read as they are (``TraceInfo.views``). Chunks are
zstd-compressed and finished at least once a second, so a recorder killed mid-run leaves every finished
chunk readable (``RecordingReader`` reads front to back and needs no summary).
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
import time
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from common.recording import foxglove
from common.detect.camera import Camera
from common.wire.messages import _DTYPES, MESSAGE_TYPES, SCHEMA_VERSION, MessageError, Plan, decode, fields

MSGPACK, RAW, JSON = "msgpack", "application/octet-stream", "json"
REPLAYABLE = (MSGPACK, RAW)
VIEW_TOPICS = foxglove.VIEW_TOPICS
IMAGE_TOPIC, ANNOTATIONS_TOPIC, SCENE_TOPIC, TF_TOPIC = (foxglove.IMAGE_TOPIC, foxglove.ANNOTATIONS_TOPIC,
                                                         foxglove.SCENE_TOPIC, foxglove.TF_TOPIC)
CALIBRATION_TOPIC, TIMING_TOPIC = foxglove.CALIBRATION_TOPIC, foxglove.TIMING_TOPIC
PIPELINE = ("source", "extract", "match", "cluster", "coarse", "merge", "fine", "filter")


class RecordingError(ValueError):
    """A recording that cannot be written or read; one line naming the file."""


_BYTES = {"description": "bytes (msgpack bin)"}
_PLAIN = {int: {"type": "integer"}, float: {"type": "number"}, str: {"type": "string"}, bytes: _BYTES,
          list: {"type": "array"}, dict: {"type": "object"}}
_ARRAY = {"type": "object", "description": "numpy array: raw little-endian bytes of dtype and shape",
          "properties": {"dtype": {"enum": sorted(_DTYPES)},
                         "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}}, "data": _BYTES},
          "required": ["dtype", "shape", "data"], "additionalProperties": False}


def _type_schema(tp) -> dict:
    """JSON-schema description of a field of type ``tp``, as common.wire.messages decodes it."""
    if tp is np.ndarray:
        return _ARRAY
    if dataclasses.is_dataclass(tp):
        known = fields(tp)
        return {"title": tp.__name__, "type": "object", "properties": {n: _type_schema(t) for n, t, _ in known},
                "required": [n for n, _, required in known if required], "additionalProperties": False}
    origin, args = typing.get_origin(tp) or tp, typing.get_args(tp)
    if origin is list and args:
        return {"type": "array", "items": _type_schema(args[0])}
    if origin is dict and args:
        return {"type": "object", "additionalProperties": _type_schema(args[1])}
    return _PLAIN.get(origin, {})  # {}: any value (UserData's)


def message_schema(cls: type) -> dict:
    """JSON-schema description of a message type's msgpack map (see common.wire.messages)."""
    out = _type_schema(cls)
    out["title"] = f"moped/{cls.__name__}"
    out["description"] = (cls.__doc__ or cls.__name__).strip().splitlines()[0]
    out["properties"] = {"schema": {"const": out["title"]}, "v": {"const": SCHEMA_VERSION}, "run": {"type": "string"},
                         "db": {"type": "string"}, **out["properties"]}
    out["required"] = ["schema", "v", "run", "db", *out["required"]]
    return out


def _seconds_ns(t: float) -> int:
    return int(round(t * 1e9))


def publish_ns(message, log_ns: int) -> int:
    """When the sending stage put the message out: its own output stamp, else ``log_ns``."""
    if isinstance(message, Plan) and message.sent_at:
        return _seconds_ns(message.sent_at)
    outs = [v[1] for v in getattr(message, "stamps", {}).values() if _is_stamp(v)]
    return _seconds_ns(max(outs)) if outs else log_ns


def _is_stamp(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(isinstance(t, (int, float)) for t in v)


class Recorder:
    """Writes messages to an mcap file. ``models`` (name -> Model) and ``camera`` give the Foxglove boxes;
    without them only the images and the object transforms are drawn.

    The recorder finishes the chunks itself (``flush_if_due``: by size or age) and writes each out whole,
    so that it knows which messages are in the file: ``saved`` of the ``added`` samples. When a write fails
    (a full disk), only the chunk in progress is lost; the file reads back like a killed recorder's."""

    def __init__(self, path: str | Path, models: dict | None = None, camera: Camera | None = None,
                 metadata: dict | None = None, flush_s: float = 1.0, chunk_size: int = 1 << 20):
        self.path = str(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"recording {self.path}: {exc.strerror or exc}") from None
        self._writer = Writer(self._file, chunk_size=sys.maxsize, compression=CompressionType.ZSTD)
        self.models, self.camera, self.flush_s, self.chunk_size = models or {}, camera, flush_s, chunk_size
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple, int] = {}
        self._sequence: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self.added = self.saved = self._pending = 0  # samples given, samples in the file; bytes in the chunk
        try:
            self._writer.start(library="moped-flow recorder")
            if metadata:
                self._writer.add_metadata("moped", {k: str(v) for k, v in metadata.items()})
            self._flush()  # now: a file that cannot be written (``/dev/full``) fails before the graph starts
        except OSError as exc:
            self.discard()
            raise RecordingError(f"recording {self.path}: {exc.strerror or exc}") from None

    def _channel(self, topic: str, schema: str, encoding: str, schema_data: dict | bytes | None,
                 schema_encoding: str = "jsonschema") -> int:
        key = (topic, schema, encoding)
        if key not in self._channels:
            schema_id = 0
            if schema:
                if schema not in self._schemas:
                    data = schema_data if isinstance(schema_data, bytes) else json.dumps(schema_data).encode()
                    self._schemas[schema] = self._writer.register_schema(schema, schema_encoding, data)
                schema_id = self._schemas[schema]
            self._channels[key] = self._writer.register_channel(topic, encoding, schema_id)
        return self._channels[key]

    def _write(self, topic: str, schema: str, encoding: str, schema_data, data: bytes, log_ns: int,
               pub_ns: int, schema_encoding: str = "jsonschema") -> None:
        channel = self._channel(topic, schema, encoding, schema_data, schema_encoding)
        seq = self._sequence[channel] = self._sequence.get(channel, 0) + 1
        self._writer.add_message(channel, log_time=log_ns, data=data, publish_time=pub_ns, sequence=seq)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self._pending += len(data)

    def _view(self, view: foxglove.View, stamp_ns: int) -> None:
        """A Foxglove view, stamped and logged at the frame's capture time (so that a player shows a frame's
        views with its image, not when the recorder got them)."""
        e = foxglove.encode_view(view)
        self._write(view.topic, e.schema_name, e.message_encoding, e.schema_data, e.data, stamp_ns, stamp_ns,
                    e.schema_encoding)

    def add(self, topic: str, payload: bytes, log_ns: int) -> None:
        """Record one zenoh sample, and its Foxglove views when it is a frame or detections."""
        self.added += 1
        try:
            message = decode(payload, topic)
        except MessageError:
            self._write(topic, "", RAW, None, payload, log_ns, log_ns)
            return
        cls = type(message)
        self._write(topic, f"moped/{cls.__name__}", MSGPACK, message_schema(cls), payload, log_ns,
                    publish_ns(message, log_ns))
        stamp, views = foxglove.message_views(message, self.models, self.camera, log_ns)
        for view in views:
            self._view(view, stamp)

    def flush_if_due(self) -> None:
        """Finish the open chunk and write it out once it holds ``chunk_size`` bytes or ``flush_s`` has passed
        since the last time."""
        if self._pending >= self.chunk_size or time.monotonic() - self._last_flush >= self.flush_s:
            self._flush()

    def _flush(self) -> None:
        self._writer.flush()  # the chunk, then the file's buffer: what ``saved`` counts is in the file
        self.saved, self._pending, self._last_flush = self.added, 0, time.monotonic()

    def close(self) -> None:
        self._flush()
        self._writer.finish()
        self._file.close()

    def discard(self) -> None:
        """Close the file after a failed write, as it is: the chunks written stay readable."""
        with contextlib.suppress(OSError):  # closing tries the failed write once more
            self._file.close()


@dataclass
class Recorded:
    topic: str
    schema: str
    encoding: str
    log_ns: int
    publish_ns: int
    data: bytes


class _ExactReads:
    """A file whose short read means its end: mcap's stream reader would otherwise parse a cut-off chunk."""

    def __init__(self, f):
        self._f = f

    def read(self, n: int) -> bytes:
        data = self._f.read(n)
        if len(data) < n:
            raise EndOfFile()
        return data


class RecordingReader:
    """The messages of a recording in file order, read front to back: a file cut short (no summary, a last
    chunk half written) gives every complete chunk and sets ``truncated``. Corrupt content raises
    RecordingError naming the file."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        self.truncated = False
        self.chunks = 0
        self.compression: set[str] = set()
        self.metadata: dict[str, dict] = {}

    def __iter__(self):
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"recording {self.path}: {exc.strerror or exc}") from None
        with f:
            if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:  # an empty file too: it is no recording cut short
                raise RecordingError(f"recording {self.path}: not an mcap file (bad magic)")
            f.seek(0)
            schemas: dict[int, Schema] = {}
            channels: dict[int, Channel] = {}
            records = StreamReader(_ExactReads(f), emit_chunks=True, validate_crcs=True).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    return
                except EndOfFile:
                    self.truncated = True
                    return
                except Exception as exc:  # mcap raises several types for a damaged file
                    raise RecordingError(f"recording {self.path}: corrupt after {self.chunks} chunks "
                                         f"({type(exc).__name__})") from None
                inner = [record]
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:  # decompression, CRC or record errors
                        raise RecordingError(f"recording {self.path}: corrupt chunk {self.chunks + 1} "
                                             f"({type(exc).__name__})") from None
                    self.chunks += 1
                    self.compression.add(record.compression or "none")
                for r in inner:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Metadata):
                        self.metadata[r.name] = dict(r.metadata)
                    elif isinstance(r, Message):
                        channel = channels.get(r.channel_id)
                        if channel is None:
                            raise RecordingError(f"recording {self.path}: message on undeclared channel "
                                                 f"{r.channel_id}")
                        schema = schemas.get(channel.schema_id)
                        yield Recorded(channel.topic, schema.name if schema else "", channel.message_encoding,
                                       r.log_time, r.publish_time, r.data)


@dataclass
class TraceInfo:
    """What ``moped trace info`` reports on a recording."""
    messages: dict  # (topic, schema, encoding) -> count
    start_ns: int
    end_ns: int
    latencies_ms: dict  # pipeline step -> per-frame latencies since the previous step's output
    busy_ms: dict  # pipeline step -> per-frame time inside the step (its stamps' out - in)
    end_to_end_ms: list
    chunks: int
    compression: set
    truncated: bool
    metadata: dict
    views: str = "none"  # the Foxglove views' kind (common.recording.foxglove.views_kind)


def trace_info(path: str) -> TraceInfo:
    """Message counts, time span and per-step latencies of a recording, from the stamps it carries."""
    reader = RecordingReader(path)
    counts: dict[tuple, int] = {}
    start = end = None
    frames: dict[int, dict] = {}
    view_encodings: dict[str, set] = {}
    for rec in reader:
        key = (rec.topic, rec.schema, rec.encoding)
        counts[key] = counts.get(key, 0) + 1
        if rec.topic in VIEW_TOPICS:
            view_encodings.setdefault(rec.topic, set()).add(rec.encoding)
        start = rec.log_ns if start is None else min(start, rec.log_ns)
        end = rec.log_ns if end is None else max(end, rec.log_ns)
        if rec.encoding == MSGPACK and rec.schema in ("moped/Detections", "moped/Hypotheses"):
            try:
                message = decode(rec.data, rec.topic, MESSAGE_TYPES[rec.schema[len("moped/"):]])
            except MessageError:
                continue
            frames.setdefault(message.frame_id, {}).update(
                {k: v for k, v in message.stamps.items() if _is_stamp(v)})
    latencies: dict[str, list] = {s: [] for s in PIPELINE[1:]}
    busy: dict[str, list] = {s: [] for s in PIPELINE[1:]}
    end_to_end = []
    for stamps in frames.values():
        steps: dict[str, list] = {}
        for name, (t_in, t_out) in stamps.items():
            steps.setdefault(name.split(":")[0], []).append((t_in, t_out))
        previous = None
        for step in PIPELINE:
            if step not in steps:
                continue
            out = max(t for _, t in steps[step])
            if previous is not None:
                latencies[step].append(1000 * (out - previous))
                busy[step].append(1000 * max(t_out - t_in for t_in, t_out in steps[step]))
            previous = out
        if "source" in steps and "filter" in steps:
            end_to_end.append(1000 * (max(t for _, t in steps["filter"]) - steps["source"][0][1]))
    return TraceInfo(counts, start or 0, end or 0, latencies, busy, end_to_end, reader.chunks, reader.compression,
                     reader.truncated, reader.metadata, foxglove.views_kind(view_encodings))


def percentiles(values: list, qs=(50, 90, 99)) -> list[float]:
    return [float(np.percentile(values, q)) for q in qs] + [float(max(values))] if values else []
