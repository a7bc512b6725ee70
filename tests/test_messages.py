"""Message schemas: exact round trips, and one-line errors naming the field for garbage (property-based)."""
import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from common.detect.clustering import Cluster
from common.detect.features import Features
from common.detect.matching import Matches
from common.detect.pipeline import Detection
from common.detect.pose import Hypothesis
from common.wire.messages import (MESSAGE_TYPES, SCHEMA_VERSION, Detections, EndOfStream, FeaturesMsg, Frame,
                                  GraphInfo, Hypotheses, MatchesMsg, MessageError, Plan, SinkProgress, UserData, Work,
                                  decode, encode)

rng = np.random.default_rng(0)
SAMPLES = [
    Frame(3, "a.jpg", "jpeg", b"\xff\xd8jpeg", [], "uint8", {"source": [1.0, 2.0]}),
    FeaturesMsg(3, "a.jpg", Features(rng.random((5, 2), dtype=np.float32),
                                     rng.integers(0, 255, (5, 128), dtype=np.uint8)), {"extract": 1.5}),
    MatchesMsg(3, "a.jpg", Matches(np.arange(4, dtype=np.int32), np.arange(4, dtype=np.int64), np.zeros(4, np.int32),
                                   rng.random((4, 2), dtype=np.float32), rng.random((4, 3), dtype=np.float32)),
               Features(rng.random((4, 2), dtype=np.float32), rng.integers(0, 255, (4, 128), dtype=np.uint8))),
    Plan(3, "coarse", [0, 1], {"w0": [0], "w1": [1]}, {"cluster": 2.0}, sent_at=5.0),
    Work(3, "fine", 1, "w0", np.eye(3), {"iterations": 100}, 7,
         [Cluster(0, 2, np.arange(3, dtype=np.int64), rng.random((3, 2), dtype=np.float32),
                  rng.random((3, 3), dtype=np.float32))]),
    Hypotheses(3, "coarse", "w0", [0, 1], [[Hypothesis(2, rng.random(3), rng.random(3),
                                                       np.arange(7, dtype=np.int64), 4.5)],
                                           [Hypothesis(1, rng.random(3), rng.random(3), np.arange(9, dtype=np.int64),
                                                       mirror=rng.random(6))]]),
    Detections(3, "a.jpg", [Detection("coke", rng.random(3), rng.random(3), 12.5, 9)], {"filter": 1.0}),
    EndOfStream(6, [2]),
    SinkProgress(4),
    GraphInfo("r" * 16, "d" * 64, ["coke"], config={"seed": 1}),
    UserData({"count": 2, "names": ["a"]}, 3),
]


def same(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    return type(a) is type(b) and a == b


def wire(message) -> dict:
    return msgpack.unpackb(encode(message))


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(message):
    assert same(decode(encode(message), "t"), message)


def test_the_steps_own_types_travel_as_they_are():
    features, matches, work, hypotheses, detections = (decode(encode(SAMPLES[i]), "t") for i in (1, 2, 4, 5, 6))
    assert type(features.features) is Features and type(matches.matches) is Matches
    assert [type(c) for c in work.clusters] == [Cluster] and type(hypotheses.results[0][0]) is Hypothesis
    assert type(detections.objects[0]) is Detection and hypotheses.results[0][0].score == 4.5


def test_unknown_schema_version_and_wrong_type_are_named():
    body = wire(SAMPLES[0])
    body["v"] = 99
    with pytest.raises(MessageError,
                       match=rf"^topic moped/frames/0: moped/Frame schema version 99, this build reads {SCHEMA_VERSION}$"):
        decode(msgpack.packb(body), "moped/frames/0")
    with pytest.raises(MessageError, match="expected Frame, got EndOfStream"):
        decode(encode(SAMPLES[7]), "moped/frames/0", expect=Frame)


def test_a_message_of_the_previous_schema_version_is_refused_in_one_line():
    old = msgpack.packb({"schema": "moped/SinkProgress", "v": SCHEMA_VERSION - 1, "next_frame": 3, "bogus": "x"})
    with pytest.raises(MessageError, match=rf"^topic moped/control/printed: moped/SinkProgress schema version "
                                           rf"{SCHEMA_VERSION - 1}, this build reads {SCHEMA_VERSION}$"):
        decode(old, "moped/control/printed")


def test_an_unknown_field_is_refused_naming_the_schema_and_the_field():
    body = {"schema": "moped/SinkProgress", "v": SCHEMA_VERSION, "next_frame": 3, "bogus": "x"}
    with pytest.raises(MessageError, match=r"^topic moped/control/printed: moped/SinkProgress: unknown field "
                                           r"'bogus'$"):
        decode(msgpack.packb(body), "moped/control/printed")
    body = wire(SAMPLES[4])
    body["clusters"][0]["weight"] = 1.0
    with pytest.raises(MessageError, match=r"^topic t: moped/Work.clusters\[0\]: unknown field 'weight'$"):
        decode(msgpack.packb(body), "t")


def test_a_missing_field_is_named():
    body = wire(SAMPLES[1])
    del body["features"]["descriptors"]
    with pytest.raises(MessageError, match=r"^topic t: moped/FeaturesMsg.features: missing field 'descriptors'$"):
        decode(msgpack.packb(body), "t")


def _field_paths(obj, path: str, keys: tuple = ()):
    """(path, keys) of every field of a message, nested dataclasses' fields included."""
    for f in dataclasses.fields(obj):
        value, here, at = getattr(obj, f.name), f"{path}.{f.name}", (*keys, f.name)
        yield here, at
        if dataclasses.is_dataclass(value):
            yield from _field_paths(value, here, at)
        for i, item in enumerate(value if isinstance(value, list) else ()):
            for j, inner in enumerate(item if isinstance(item, list) else [item]):
                if dataclasses.is_dataclass(inner):
                    index = f"[{i}][{j}]" if isinstance(item, list) else f"[{i}]"
                    yield from _field_paths(inner, here + index, (*at, i, j) if isinstance(item, list) else (*at, i))


WRONG_TYPE_CASES = [(m, path, keys) for m in SAMPLES for path, keys in _field_paths(m, f"moped/{type(m).__name__}")
                    if path != "moped/UserData.value"]  # any value is UserData's


@pytest.mark.parametrize("message,path,keys", WRONG_TYPE_CASES, ids=[c[1] for c in WRONG_TYPE_CASES])
def test_a_field_of_the_wrong_type_is_refused_naming_it(message, path, keys):
    body = wire(message)
    inner = body
    for key in keys[:-1]:
        inner = inner[key]
    inner[keys[-1]] = None  # of no field's type
    with pytest.raises(MessageError) as exc:
        decode(msgpack.packb(body), "t")
    text = str(exc.value)
    assert text.startswith(f"topic t: {path}: expected ") and text.endswith(", got NoneType"), text


def test_a_bool_is_not_a_number_and_a_wrong_element_is_named():
    body = wire(SAMPLES[3])
    body["frame_id"] = True
    with pytest.raises(MessageError, match=r"^topic t: moped/Plan.frame_id: expected int, got bool$"):
        decode(msgpack.packb(body), "t")
    body = wire(SAMPLES[3])
    body["cluster_ids"] = [0, "1"]
    with pytest.raises(MessageError, match=r"^topic t: moped/Plan.cluster_ids\[1\]: expected int, got str$"):
        decode(msgpack.packb(body), "t")


def test_array_that_does_not_fill_its_shape_is_rejected():
    body = wire(SAMPLES[1])
    body["features"]["xy"]["shape"] = [50, 2]
    with pytest.raises(MessageError, match=r"^topic t: moped/FeaturesMsg.features.xy: 40 bytes do not fill shape"):
        decode(msgpack.packb(body), "t")


def test_only_messages_of_the_graph_are_encoded():
    with pytest.raises(TypeError, match="Features is not a message of the graph"):
        encode(SAMPLES[1].features)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_decode_silently_or_crash(data):
    with pytest.raises(MessageError) as exc:
        decode(data, "t")
    assert "\n" not in str(exc.value) and str(exc.value).startswith("topic t:")


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(range(len(SAMPLES))), st.data())
def test_truncated_messages_never_decode_and_corrupted_ones_decode_only_to_well_typed_messages(i, data):
    raw = bytearray(encode(SAMPLES[i]))
    cut = data.draw(st.integers(0, len(raw) - 1))
    with pytest.raises(MessageError) as exc:
        decode(bytes(raw[:cut]), "t")
    assert "\n" not in str(exc.value)
    for f in data.draw(st.lists(st.integers(0, len(raw) - 1), min_size=1, max_size=4)):
        raw[f] ^= 0xFF
    try:
        message = decode(bytes(raw), "t")
    except MessageError as exc:
        assert "\n" not in str(exc)
    else:  # a flip inside a value's bytes: a message of valid types, which round-trips exactly
        assert same(decode(encode(message), "t"), message)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(sorted(MESSAGE_TYPES)), st.data())
def test_well_formed_msgpack_with_unknown_fields_is_rejected_naming_one(name, data):
    known = {f.name for f in dataclasses.fields(MESSAGE_TYPES[name])} | {"schema", "v", "run", "db"}
    fields = data.draw(st.dictionaries(st.text(max_size=8).filter(lambda k: k not in known),
                                       st.one_of(st.integers(-2**31, 2**31), st.text(max_size=5), st.binary(max_size=5),
                                                 st.lists(st.integers(-9, 9), max_size=3)), min_size=1, max_size=6))
    body = {**fields, "schema": f"moped/{name}", "v": SCHEMA_VERSION}
    with pytest.raises(MessageError) as exc:
        decode(msgpack.packb(body), "t")
    assert "\n" not in str(exc.value) and str(exc.value).startswith(f"topic t: moped/{name}: unknown field ")
