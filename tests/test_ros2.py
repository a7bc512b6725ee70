"""ROS 2, for real: ``moped export ros2`` on a recorded demo run, read back with rosbags' own reader and mcap's
ROS 2 decoder; ``moped launch --ros2`` joined to a running router (as to an rmw_zenohd), watched by a zenoh
subscriber on rmw_zenoh's key pattern, its payloads decoded by mcap_ros2's CDR decoder from .msg definitions
written out here (not the code that wrote them). All on loopback, no mocks.
"""
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from common.detect.geometry import quaternion_to_matrix
from common.wire.messages import Detections, Frame, decode
from common.models.database import load_database
from common.recording.mcap_file import RecordingReader
from launcher.demo import ensure_demo
from launcher.graph import free_endpoint
from stages.node import session_config
from test_graph import Launch

ROOT = Path(__file__).resolve().parents[1]
SEP = "\n" + "=" * 80 + "\n"

# The ROS 2 (Jazzy) definitions of the four types, as their packages publish them (comments left out).
TIME, HEADER = "int32 sec\nuint32 nanosec\n", "builtin_interfaces/Time stamp\nstring frame_id\n"
POINT = VECTOR = "float64 x\nfloat64 y\nfloat64 z\n"
QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
POSE = "Point position\nQuaternion orientation\n"
DEFS = {
    "std_msgs/Header": HEADER, "builtin_interfaces/Time": TIME, "geometry_msgs/Point": POINT,
    "geometry_msgs/Vector3": VECTOR, "geometry_msgs/Quaternion": QUATERNION, "geometry_msgs/Pose": POSE,
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    "sensor_msgs/RegionOfInterest": "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    "vision_msgs/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/ObjectHypothesisWithPose": "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/Detection3D": "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox3D bbox\n"
                               "string id\n",
}
TOPICS = {  # topic -> (type, its own definition, the types it uses)
    "/moped/image/compressed": ("sensor_msgs/msg/CompressedImage", "std_msgs/Header header\nstring format\n"
                                "uint8[] data\n", ["std_msgs/Header", "builtin_interfaces/Time"]),
    "/moped/camera_info": ("sensor_msgs/msg/CameraInfo", "std_msgs/Header header\nuint32 height\nuint32 width\n"
                           "string distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\n"
                           "uint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
                           ["std_msgs/Header", "builtin_interfaces/Time", "sensor_msgs/RegionOfInterest"]),
    "/tf": ("tf2_msgs/msg/TFMessage", "geometry_msgs/TransformStamped[] transforms\n",
            ["geometry_msgs/TransformStamped", "std_msgs/Header", "builtin_interfaces/Time",
             "geometry_msgs/Transform", "geometry_msgs/Vector3", "geometry_msgs/Quaternion"]),
    "/moped/detections": ("vision_msgs/msg/Detection3DArray", "std_msgs/Header header\nDetection3D[] detections\n",
                          ["vision_msgs/Detection3D", "std_msgs/Header", "builtin_interfaces/Time",
                           "vision_msgs/ObjectHypothesisWithPose", "vision_msgs/ObjectHypothesis",
                           "geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose", "geometry_msgs/Point",
                           "geometry_msgs/Quaternion", "vision_msgs/BoundingBox3D", "geometry_msgs/Vector3"]),
}
# REP-2016 hashes of the sensor and tf types, as published for ROS 2 Jazzy (rmw_zenoh's keys carry them)
KNOWN_HASHES = {"sensor_msgs/msg/CompressedImage":
                "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a",
                "sensor_msgs/msg/CameraInfo": "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
                "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"}


def decoders() -> dict:
    """topic -> a CDR decoder built by mcap_ros2 from the definitions above."""
    out = {}
    for topic, (msgtype, own, used) in TOPICS.items():
        text = own + "".join(f"{SEP}MSG: {name}\n{DEFS[name]}" for name in used)
        out[topic] = DecoderFactory().decoder_for(
            "cdr", Schema(id=0, name=msgtype, encoding="ros2msg", data=text.encode()))
    return out


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def xyz(v) -> list:
    return [v.x, v.y, v.z]


def xyzw(q) -> list:
    return [q.x, q.y, q.z, q.w]


def assert_same_pose(t, q, want_t, want_q):
    np.testing.assert_allclose(t, want_t, atol=1e-9)
    np.testing.assert_allclose(quaternion_to_matrix(q), quaternion_to_matrix(want_q), atol=1e-9)


def check_frame(dets, tf, objects, boxes):
    """A Detection3DArray and a TFMessage against the sink's objects of that frame (its JSON)."""
    assert [d.results[0].hypothesis.class_id for d in dets.detections] == [o["model"] for o in objects]
    assert [t.child_frame_id for t in tf.transforms] == [f"{o['model']}#{i}" for i, o in enumerate(objects)]
    assert {d.header.frame_id for d in dets.detections} | {t.header.frame_id for t in tf.transforms} == {"camera"}
    assert {stamp_ns(d.header) for d in dets.detections} | {stamp_ns(t.header) for t in tf.transforms} \
        <= {stamp_ns(dets.header)}
    for d, t, o in zip(dets.detections, tf.transforms, objects):
        (result,) = d.results
        assert result.hypothesis.score == pytest.approx(o["score"], abs=1e-9) and d.id == t.child_frame_id
        assert_same_pose(xyz(result.pose.pose.position), xyzw(result.pose.pose.orientation), o["t"], o["q"])
        assert_same_pose(xyz(t.transform.translation), xyzw(t.transform.rotation), o["t"], o["q"])
        lo, hi = boxes[o["model"]]
        R = quaternion_to_matrix(o["q"])
        np.testing.assert_allclose(xyz(d.bbox.size), hi - lo, atol=1e-9)
        np.testing.assert_allclose(xyz(d.bbox.center.position), R @ ((lo + hi) / 2) + o["t"], atol=1e-9)


def demo_boxes() -> dict:
    db, _ = load_database(ensure_demo().models)
    return {m.name: np.asarray(m.bbox, np.float64) for m in db.models}


def test_a_recorded_run_exports_to_a_rosbag2_that_reads_back_to_the_recordings_detections(tmp_path):
    out, bag = tmp_path / "run.mcap", tmp_path / "bag"
    results = Launch("--frames", "3", "--record", out).results()
    assert len(results) == 3
    done = subprocess.run([sys.executable, "-m", "launcher.cli", "export", "ros2", out, bag, "--models",
                           ensure_demo().models], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "exported 3 frames and 3 detection arrays" in done.stderr
    recorded = [decode(r.data, r.topic) for r in RecordingReader(out) if r.schema in ("moped/Frame",
                                                                                      "moped/Detections")]
    frames = {m.frame_id: m for m in recorded if isinstance(m, Frame)}
    dets = {m.frame_id: m for m in recorded if isinstance(m, Detections)}
    capture = {i: round(f.stamps["source"][0] * 1e9) for i, f in frames.items()}

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["version"] == 9
    assert all((bag / p).is_file() for p in meta["relative_file_paths"])
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert set(topics) == set(TOPICS) and all(t["message_count"] == 3 for t in topics.values())
    for name, t in topics.items():
        assert t["topic_metadata"]["type"] == TOPICS[name][0] and t["topic_metadata"]["serialization_format"] == "cdr"
        assert KNOWN_HASHES.get(TOPICS[name][0], t["topic_metadata"]["type_description_hash"]) \
            == t["topic_metadata"]["type_description_hash"]

    from rosbags.rosbag2 import Reader
    decode_cdr = decoders()
    got: dict = {topic: [] for topic in TOPICS}
    with Reader(bag) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {k: v[0] for k, v in TOPICS.items()}
        for connection, timestamp, raw in reader.messages():
            message = decode_cdr[connection.topic](raw)
            assert timestamp == stamp_ns(message.header if connection.topic != "/tf" else message.transforms[0].header)
            got[connection.topic].append(message)
    by_stamp = {topic: {stamp_ns(m.header if topic != "/tf" else m.transforms[0].header): m for m in ms}
                for topic, ms in got.items()}
    boxes = demo_boxes()
    for (frame_id, frame), result in zip(sorted(frames.items()), results):
        stamp = capture[frame_id]
        image, info = by_stamp["/moped/image/compressed"][stamp], by_stamp["/moped/camera_info"][stamp]
        assert image.format == frame.encoding and bytes(image.data) == frame.data
        assert (info.width, info.height, list(info.k)) == (640, 480, [700, 0, 320, 0, 700, 240, 0, 0, 1])
        assert info.distortion_model == "plumb_bob" and list(info.d) == [0.0] * 5
        objects = [{"model": o.model, "score": o.score, "t": list(o.tvec), "q": r["q"]}
                   for o, r in zip(dets[frame_id].objects, result["objects"])]
        assert objects == [{k: r[k] for k in ("model", "score", "t", "q")} for r in result["objects"]]
        check_frame(by_stamp["/moped/detections"][stamp], by_stamp["/tf"][stamp], objects, boxes)
    # without --models the boxes come from the run's database snapshot in the cache: the same bag
    again = subprocess.run([sys.executable, "-m", "launcher.cli", "export", "ros2", out, tmp_path / "again"],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "size zero" not in again.stderr, again.stderr
    with Reader(bag) as first, Reader(tmp_path / "again") as second:
        assert [m[1:] for m in first.messages()] == [m[1:] for m in second.messages()]


def test_the_launchers_default_port_is_not_rmw_zenohds():
    from launcher.cli import build_parser
    from launcher.dataflow import Dataflow, load_dataflow
    ours = "tcp/127.0.0.1:7450"  # rmw_zenohd listens on 7447: both run on one robot
    assert load_dataflow(ROOT / "dataflow.yaml").listen == ours
    assert Dataflow.__dataclass_fields__["listen"].default == ours
    parser = build_parser()
    for argv in (["worker"], ["record", "x.mcap"], ["replay", "x.mcap"]):
        assert parser.parse_args(argv).connect == ours, argv
    assert parser.parse_args(["launch", "--ros2"]).ros2 == 0 and parser.parse_args(["launch"]).ros2 is None
    assert parser.parse_args(["launch", "--ros2", "7"]).ros2 == 7


def test_bad_export_input_gets_one_line(tmp_path):
    (tmp_path / "exists").mkdir()
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file" * 8)
    cases = [([tmp_path / "missing.mcap", tmp_path / "a"], "no such file"),
             ([ROOT / "recordings" / "demo.mcap", tmp_path / "exists"], "exists already"),
             ([garbage, tmp_path / "b"], "not an mcap file")]
    for args, text in cases:
        done = subprocess.run([sys.executable, "-m", "launcher.cli", "export", "ros2", *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and text in done.stderr and len(done.stderr.strip().splitlines()) == 1, \
            done.stderr


def test_launch_ros2_publishes_as_rmw_zenoh_to_a_subscriber_on_a_router_it_joins():
    endpoint = free_endpoint("tcp/127.0.0.1:0")
    router = zenoh.open(session_config("router", listen=[endpoint]))  # stands in for rmw_zenohd
    listener = zenoh.open(session_config("client", connect=[endpoint]))
    samples, tokens = [], []
    listener.declare_subscriber("0/**", lambda s: samples.append(
        (str(s.key_expr), s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else b"",
         time.time_ns())))
    listener.liveliness().declare_subscriber("@ros2_lv/0/**", lambda s: tokens.append(
        (s.kind == zenoh.SampleKind.PUT, str(s.key_expr))), history=True)
    started = time.time_ns()
    try:
        run = subprocess.run([sys.executable, "-m", "launcher.cli", "launch", "--connect", endpoint, "--ros2",
                              "--json", "--frames", "3"], cwd=ROOT, capture_output=True, text=True, timeout=180)
        deadline = time.monotonic() + 10.0  # the router forwards the last samples after the graph exits
        while time.monotonic() < deadline and (len(samples) < 3 * len(TOPICS) or
                                               sum(alive for alive, _ in tokens) > sum(not a for a, _ in tokens)):
            time.sleep(0.05)
    finally:
        listener.close()
        router.close()
    assert run.returncode == 0, run.stderr
    results = [json.loads(line) for line in run.stdout.splitlines()]
    assert len(results) == 3 and all(r["objects"] for r in results)

    # liveliness: one node, four publishers, rmw_zenoh's key layout; all gone when the graph stops
    put = [k for alive, k in tokens if alive]
    assert sorted(put) == sorted({k for alive, k in tokens if not alive})
    (node,) = [k for k in put if "/NN/" in k]
    parts = node.split("/")
    assert len(parts) == 9 and parts[:2] == ["@ros2_lv", "0"] and parts[3:] == ["0", "0", "NN", "%", "%", "moped"]
    zid = parts[2]
    publishers = {}
    for key in put:
        if key == node:
            continue
        p = key.split("/")
        assert len(p) == 13 and p[:4] == ["@ros2_lv", "0", zid, "0"] and p[5:9] == ["MP", "%", "%", "moped"]
        publishers[p[9].replace("%", "/")] = p
    assert set(publishers) == set(TOPICS) and len({p[4] for p in publishers.values()}) == 4
    for topic, p in publishers.items():
        package, _, name = TOPICS[topic][0].split("/")
        assert p[10] == f"{package}::msg::dds_::{name}_" and p[11].startswith("RIHS01_") and len(p[11]) == 71
        assert p[11] == KNOWN_HASHES.get(TOPICS[topic][0], p[11])
        assert p[12] == ("::,100:,:,:,," if topic == "/tf" else "::,10:,:,:,,")

    # data: <domain>/<topic>/<type>/<hash>, each sample with its 33-byte attachment
    decode_cdr = decoders()
    by_topic: dict = {topic: [] for topic in TOPICS}
    for key, payload, attachment, received in samples:
        topic = next(t for t, p in publishers.items() if key == f"0/{t.strip('/')}/{p[10]}/{p[11]}")
        assert len(attachment) == 33
        sequence, source_ns, gid_length = struct.unpack_from("<qqB", attachment)
        assert gid_length == 16 and started <= source_ns <= received
        by_topic[topic].append((sequence, source_ns, attachment[17:], decode_cdr[topic](payload)))
    gids = set()
    for topic, got in by_topic.items():
        assert [s for s, _, _, _ in got] == list(range(1, 4)), topic  # from 1, one more per sample, none lost
        assert [t for _, t, _, _ in got] == sorted(t for _, t, _, _ in got)
        assert len({g for _, _, g, _ in got}) == 1
        gids |= {got[0][2]}
        import xxhash  # rmw_zenoh_cpp's GID: XXH3-128 of the publisher's liveliness key, low half first
        key = "/".join(publishers[topic])
        assert got[0][2] == xxhash.xxh3_128_intdigest(key.encode()).to_bytes(16, "little")
    assert len(gids) == 4

    messages = {topic: [m for _, _, _, m in got] for topic, got in by_topic.items()}
    images = messages["/moped/image/compressed"]
    stamps = [stamp_ns(m.header) for m in images]
    assert stamps == sorted(stamps) and [stamp_ns(m.header) for m in messages["/moped/camera_info"]] == stamps
    for image, result in zip(images, results):
        assert image.format == "png" and bytes(image.data) == Path(result["image"]).read_bytes()
    info = messages["/moped/camera_info"][0]
    assert (info.width, info.height, list(info.k)) == (640, 480, [700, 0, 320, 0, 700, 240, 0, 0, 1])
    dets = {stamp_ns(m.header): m for m in messages["/moped/detections"]}
    tfs = {stamp_ns(m.transforms[0].header): m for m in messages["/tf"]}
    assert set(dets) == set(tfs) == set(stamps)
    boxes = demo_boxes()
    for stamp, result in zip(stamps, results):  # the sink prints in frame order, the frames' stamps increase
        check_frame(dets[stamp], tfs[stamp], result["objects"], boxes)
