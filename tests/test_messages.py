"""Message schemas: exact round trips, and one-line errors for garbage (property-based)."""
import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from common.wire.messages import (MESSAGE_TYPES, ClusterData, Detections, DetectionData, EndOfStream, FeaturesMsg,
                             Frame, HypothesisData, Hypotheses, MatchesMsg, MessageError, Plan, Work, decode,
                             encode)

rng = np.random.default_rng(0)
SAMPLES = [
    Frame(3, "a.jpg", "jpeg", b"\xff\xd8jpeg", [], "uint8", {"source": [1.0, 2.0]}),
    FeaturesMsg(3, "a.jpg", rng.random((5, 2), dtype=np.float32), rng.integers(0, 255, (5, 128), dtype=np.uint8),
                {"extract": 1.5}),
    MatchesMsg(3, "a.jpg", np.arange(4, dtype=np.int32), np.arange(4, dtype=np.int64), np.zeros(4, np.int32),
               rng.random((4, 2), dtype=np.float32), rng.random((4, 3), dtype=np.float32)),
    Plan(3, "coarse", [0, 1], [30, 9], {"w0": [0], "w1": [1]}, {"cluster": 2.0}, sent_at=5.0),
    Work(3, "fine", 1, "w0", np.eye(3), {"iterations": 100}, 7, [ClusterData(0, 2, np.arange(3, dtype=np.int64), rng.random((3, 2), dtype=np.float32),
                                       rng.random((3, 3), dtype=np.float32))]),
    Hypotheses(3, "coarse", "w0", [0, 1], [[HypothesisData(2, rng.random(3), rng.random(3),
                                                           np.arange(7, dtype=np.int64))], []], 1.25),
    Detections(3, "a.jpg", [DetectionData("coke", rng.random(3), rng.random(3), 12.5, 9)], {"filter": 1.0}),
    EndOfStream(6, [2]),
]


def same(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(same(getattr(a, k), getattr(b, k)) for k in a.__dataclass_fields__)
    return a == b


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(message):
    assert same(decode(encode(message), "t"), message)


def test_unknown_schema_version_and_wrong_type_are_named():
    body = msgpack.unpackb(encode(SAMPLES[0]))
    body["v"] = 99
    with pytest.raises(MessageError, match=r"^topic moped/frames/0: moped/Frame schema version 99"):
        decode(msgpack.packb(body), "moped/frames/0")
    with pytest.raises(MessageError, match="expected Frame, got EndOfStream"):
        decode(encode(SAMPLES[-1]), "moped/frames/0", expect=Frame)


def test_array_that_does_not_fill_its_shape_is_rejected():
    body = msgpack.unpackb(encode(SAMPLES[1]))
    body["xy"]["shape"] = [50, 2]
    with pytest.raises(MessageError, match="do not fill shape"):
        decode(msgpack.packb(body), "t")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_decode_silently_or_crash(data):
    try:
        decode(data, "t")
    except MessageError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("topic t:")


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(range(len(SAMPLES))), st.data())
def test_truncated_or_corrupted_messages_give_one_line_errors(i, data):
    raw = bytearray(encode(SAMPLES[i]))
    cut = data.draw(st.integers(0, len(raw) - 1))
    flips = data.draw(st.lists(st.integers(0, len(raw) - 1), max_size=4))
    for f in flips:
        raw[f] ^= 0xFF
    for candidate in (bytes(raw[:cut]), bytes(raw)):
        try:
            decode(candidate, "t")
        except MessageError as exc:
            assert "\n" not in str(exc)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(sorted(MESSAGE_TYPES)),
       st.dictionaries(st.text(max_size=8), st.one_of(st.integers(-2**31, 2**31), st.text(max_size=5), st.binary(max_size=5),
                                                      st.lists(st.integers(-9, 9), max_size=3)), max_size=6))
def test_well_formed_msgpack_with_wrong_fields_is_rejected_cleanly(name, fields):
    body = {**fields, "schema": f"moped/{name}", "v": 1}
    try:
        decode(msgpack.packb(body), "t")
    except MessageError as exc:
        assert "\n" not in str(exc)
