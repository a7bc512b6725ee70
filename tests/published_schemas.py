"""Decoding Foxglove views with the schema that came with them (an mcap file's Schema record, a WebSocket
server's advertisement), not with the project's code: protobuf through google.protobuf's descriptor pool
built from the FileDescriptorSet as published, JSON through json."""
from __future__ import annotations

import json

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict

_CLASSES: dict[tuple[str, bytes], type] = {}


def protobuf_class(name: str, file_descriptor_set: bytes) -> type:
    """The message class ``name`` of a serialized FileDescriptorSet (a pool of its own per schema)."""
    key = (name, file_descriptor_set)
    if key not in _CLASSES:
        files = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set)
        pool = descriptor_pool.DescriptorPool()
        for f in files.file:
            pool.Add(f)
        _CLASSES[key] = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    return _CLASSES[key]


def decode_view(schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str,
                data: bytes) -> dict:
    """A view as a dict with the schema's field names (protobuf's names, not JSON's camelCase), byte fields
    as bytes; the protobuf message is parsed strictly (every byte must be accounted for)."""
    if message_encoding == "json":
        assert schema_encoding == "jsonschema"
        return json.loads(data)
    assert message_encoding == schema_encoding == "protobuf", (message_encoding, schema_encoding)
    cls = protobuf_class(schema_name, schema_data)
    message = cls.FromString(data)
    assert message.ByteSize() == len(data), f"{schema_name}: bytes the published schema does not name"
    out = MessageToDict(message, preserving_proto_field_name=True, always_print_fields_with_no_presence=True)
    if schema_name == "foxglove.CompressedImage":
        out["data"] = message.data
    return out


def stamp_ns(value) -> int:
    """A decoded google.protobuf.Timestamp (RFC 3339 text from MessageToDict) in nanoseconds."""
    from google.protobuf.timestamp_pb2 import Timestamp
    t = Timestamp()
    t.FromJsonString(value)
    return t.seconds * 1_000_000_000 + t.nanos
