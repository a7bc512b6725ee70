"""Recording and replay, for real: ``moped launch --record``, ``moped record``, ``moped replay`` and
``--source mcap:`` on stage processes and zenoh sessions on loopback, files read back with mcap's reader.

A recording must hold every message of a run, replay to the same detections (from its frames, or from a
mid-pipeline topic), survive its recorder being killed, and carry Foxglove views that decode with the schemas
foxglove-sdk publishes (stored in the file); recordings with the older JSON views stay readable.
"""
import base64
import functools
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest
import zenoh
from mcap.reader import NonSeekingReader, make_reader

from common.detect.geometry import quaternion_to_matrix, rotation_angle_deg
from common.wire.messages import SCHEMA_VERSION, Detections, decode
from common.recording.mcap_file import MSGPACK, RecordingReader, message_schema, trace_info
from launcher.cli import main
from launcher.demo import ensure_demo
from launcher.graph import free_endpoint
from stages.node import session_config
from real_data import CAMERA, IMAGES, MODELS, needs_real_data
from test_graph import Launch, assert_same, in_process_images

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "demo.mcap"
DEMO_CAMERA = ["--intrinsics", "700,700,320,240"]


def moped(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launcher.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, **kw)


def recorded(path, schema: str) -> list:
    return [decode(r.data, r.topic) for r in RecordingReader(path) if r.schema == schema]


def detection_json(msg: Detections) -> list[dict]:
    return [o.to_json() for o in msg.objects]


def objects(results) -> list:
    return [r["objects"] for r in results]


def replay_into_fresh_graph(recording, *replay_args, graph_args=()):
    """A graph without a source, fed by ``moped replay``; its printed results."""
    launch = Launch("--source", "external", *graph_args)
    endpoint = launch.wait_ready()
    done = moped("replay", recording, "--connect", endpoint, *replay_args)
    assert done.returncode == 0, done.stderr
    return launch.results()


def many_demo_frames(directory: Path, copies: int) -> Path:
    demo = ensure_demo()
    directory.mkdir()
    for k in range(copies):
        for f in sorted(demo.images.iterdir()):
            os.symlink(f, directory / f"r{k:02d}_{f.name}")
    return directory


def test_every_message_of_a_40_frame_run_at_full_speed_is_recorded(tmp_path, capsys):
    demo = ensure_demo()
    frames = many_demo_frames(tmp_path / "frames", 5)
    out = tmp_path / "run.mcap"
    results = Launch("--source", f"images:{frames}", "--models", demo.models, *DEMO_CAMERA,
                     "--record", out).results()
    n = len(results)
    assert n == 40
    reader = RecordingReader(out)
    counts = Counter(r.topic for r in reader)
    assert reader.chunks > 1 and reader.compression == {"zstd"} and not reader.truncated
    for topic in ("frames/extraction", "features/matching", "matches", "plan/coarse", "plan/fine", "detections"):
        assert counts[f"moped/{topic}"] == n, topic
    assert counts["moped/control/end"] == 1
    for pass_name in ("coarse", "fine"):  # one Work and one Hypotheses per worker a plan gave clusters to
        plans = recorded(out, "moped/Plan")
        expected = sum(1 for p in plans if p.pass_name == pass_name for ids in p.assignment.values() if ids)
        assert sum(c for t, c in counts.items() if t.startswith(f"moped/work/{pass_name}/")) == expected > 0
        assert counts[f"moped/hypotheses/{pass_name}"] == expected
    for topic in ("/moped/image", "/moped/camera_calibration", "/moped/annotations", "/moped/scene", "/tf",
                  "/moped/timing"):  # the Foxglove views: one message per frame on each
        assert counts[topic] == n, topic
    detections = sorted(recorded(out, "moped/Detections"), key=lambda d: d.frame_id)
    assert [detection_json(d) for d in detections] == objects(results)
    for r in RecordingReader(out):  # publish time: the sender's output stamp, before the recorder got it
        if r.schema == "moped/Plan":
            assert r.publish_ns == round(decode(r.data).sent_at * 1e9) <= r.log_ns
    assert main(["trace", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "moped/frames/extraction" in text and "complete" in text
    for stage in ("extract", "match", "cluster", "coarse", "merge", "fine", "filter", "end-to-end"):
        assert any(line.split()[:2] == [stage, str(n)] for line in text.splitlines()), stage


@needs_real_data
def test_real_frames_replay_to_identical_detections_from_the_frames_and_from_mid_pipeline(tmp_path):
    real = ("--models", MODELS, "--camera", CAMERA)
    out = tmp_path / "real.mcap"
    first = Launch("--source", f"images:{IMAGES}", *real, "--record", out).results()
    assert len(first) == 6 and all(r["objects"] for r in first)
    assert [detection_json(d) for d in sorted(recorded(out, "moped/Detections"), key=lambda d: d.frame_id)] \
        == objects(first)
    from_frames = replay_into_fresh_graph(out, "--fast", "--topics", "moped/frames/*", "moped/control/end",
                                          graph_args=real)
    assert [r["image"] for r in from_frames] == [r["image"] for r in first]
    assert objects(from_frames) == objects(first)
    # matches re-drive clustering -> coarse -> merging -> fine -> filtering -> sink, at twice the recorded pace
    from_matches = replay_into_fresh_graph(out, "--rate", "2", "--topics", "moped/matches", "moped/control/end",
                                           graph_args=real)
    assert [r["image"] for r in from_matches] == [r["image"] for r in first]
    assert objects(from_matches) == objects(first)


def test_a_recorder_killed_mid_run_leaves_every_complete_chunk_readable(tmp_path):
    demo = ensure_demo()
    frames = many_demo_frames(tmp_path / "frames", 13)
    out = tmp_path / "killed.mcap"
    launch = Launch("--source", f"images:{frames}", "--models", demo.models, *DEMO_CAMERA)
    endpoint = launch.wait_listening()
    recorder = subprocess.Popen([sys.executable, "-m", "launcher.cli", "record", out, "--connect", endpoint],
                                cwd=ROOT, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while (not out.exists() or out.stat().st_size < 3 << 20) and time.time() < deadline:
        time.sleep(0.05)
    recorder.send_signal(signal.SIGKILL)
    recorder.wait(10)
    results = launch.results()  # the graph does not notice its recorder's death
    assert len(results) == 104
    reader = RecordingReader(out)
    ours = list(reader)
    assert reader.truncated and reader.chunks >= 1
    theirs = []  # mcap's own streaming reader, up to where the cut-off file makes it fail
    with open(out, "rb") as f:
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                theirs.append((channel.topic, message.log_time, message.data))
        except Exception:
            pass
    assert [(r.topic, r.log_ns, r.data) for r in ours] == theirs
    frame_ids = [decode(r.data).frame_id for r in ours if r.topic == "moped/frames/extraction"]
    assert frame_ids and frame_ids == list(range(frame_ids[0], frame_ids[0] + len(frame_ids)))
    assert 0 < len([r for r in ours if r.topic == "moped/detections"]) < 104
    assert all(decode(r.data) is not None for r in ours if r.encoding == MSGPACK)


@functools.cache
def detect_recorded_frames(path) -> list:
    """The recording's frames, in frame order, detected in process with the demo's models and camera (once:
    two tests compare with it)."""
    from common.detect.features import decode_image
    frames = sorted(recorded(path, "moped/Frame"), key=lambda f: f.frame_id)
    demo = ensure_demo()
    return in_process_images(demo.models, demo.camera, [decode_image(f.data, f.name) for f in frames])


def assert_close_to_recorded(results, path, t_rel: float = 0.01, r_tol_deg: float = 2.0):
    """The recorded detections, made by this code on another machine: the same objects, each position within
    ``t_rel`` of its distance and each rotation within ``r_tol_deg`` degrees. SIFT's and faiss' vector code
    differ between CPUs (AVX-512 and AVX2), so their floats, and the detections after them, are not bit-equal
    across machines (measured: a card 0.58 m away 2.8 mm deeper, 0.4 degrees)."""
    want = [detection_json(d) for d in sorted(recorded(path, "moped/Detections"), key=lambda d: d.frame_id)]
    got = objects(results)
    assert [[o["model"] for o in f] for f in got] == [[o["model"] for o in f] for f in want]
    for g, w in ((g, w) for gf, wf in zip(got, want) for g, w in zip(gf, wf)):
        assert np.linalg.norm(np.subtract(g["t"], w["t"])) < t_rel * np.linalg.norm(w["t"]), (g, w)
        assert rotation_angle_deg(quaternion_to_matrix(g["q"]), quaternion_to_matrix(w["q"])) < r_tol_deg, (g, w)


def test_the_sample_recording_replays_to_the_in_process_detections_of_its_frames_and_near_its_recorded_ones():
    demo = ensure_demo()
    results = Launch("--source", f"mcap:{SAMPLE}", "--models", demo.models, *DEMO_CAMERA).results()
    detections = sorted(recorded(SAMPLE, "moped/Detections"), key=lambda d: d.frame_id)
    assert len(results) == len(detections) == 3
    assert [r["image"] for r in results] == [d.name for d in detections]
    assert_same(results, detect_recorded_frames(SAMPLE))
    assert_close_to_recorded(results, SAMPLE)


VIEW_TYPES = {"/moped/image": "foxglove.CompressedImage", "/moped/camera_calibration": "foxglove.CameraCalibration",
              "/moped/annotations": "foxglove.ImageAnnotations", "/moped/scene": "foxglove.SceneUpdate",
              "/tf": "foxglove.FrameTransforms", "/moped/timing": "moped.FrameTiming"}


def test_foxglove_channels_decode_with_the_sdks_published_schemas():
    import foxglove.messages
    from published_schemas import decode_view, stamp_ns
    by_topic: dict[str, list] = {}
    with open(SAMPLE, "rb") as f:  # a complete file: mcap's indexed reader, through the summary
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.topic in VIEW_TYPES:
                assert schema.name == VIEW_TYPES[channel.topic]
                if schema.name.startswith("foxglove."):  # the schema stored is the one foxglove-sdk publishes
                    published = getattr(foxglove.messages, schema.name.split(".")[1]).get_schema()
                    assert (schema.encoding, channel.message_encoding) == ("protobuf", "protobuf")
                    assert (schema.encoding, schema.data) == (published.encoding, published.data)
                body = decode_view(schema.name, schema.encoding, schema.data, channel.message_encoding, message.data)
                assert message.log_time == message.publish_time  # logged at the frame's capture time
                by_topic.setdefault(channel.topic, []).append((body, message.log_time))
            else:
                assert channel.message_encoding == MSGPACK and schema.encoding == "jsonschema"
                assert json.loads(schema.data) == message_schema(type(decode(message.data)))
    detections = sorted(recorded(SAMPLE, "moped/Detections"), key=lambda d: d.frame_id)
    captured = [round(d.stamps["source"][0] * 1e9) for d in detections]
    assert set(by_topic) == set(VIEW_TYPES)
    for topic, items in by_topic.items():  # one message per frame on every channel, at that frame's capture time
        assert [t for _, t in items] == captured, topic
        if topic != "/moped/timing":
            stamps = [b.get("timestamp") or b.get("transforms", [{}])[0].get("timestamp") or
                      b["deletions"][0]["timestamp"] for b, _ in items]
            assert [stamp_ns(s) for s in stamps] == captured, topic
    camera = json.loads(recorded_metadata(SAMPLE)["camera"])
    for (image, _), (calibration, _), (ann, _), det in zip(by_topic["/moped/image"],
                                                           by_topic["/moped/camera_calibration"],
                                                           by_topic["/moped/annotations"], detections):
        pixels = cv2.imdecode(np.frombuffer(image["data"], np.uint8), cv2.IMREAD_COLOR)
        assert image["format"] == "jpeg" and image["frame_id"] == "camera" and pixels.shape == (480, 640, 3)
        assert (calibration["width"], calibration["height"], calibration["frame_id"]) == (640, 480, "camera")
        assert calibration["K"] == [camera["fx"], 0, camera["cx"], 0, camera["fy"], camera["cy"], 0, 0, 1]
        assert calibration["P"] == [camera["fx"], 0, camera["cx"], 0, 0, camera["fy"], camera["cy"], 0, 0, 0, 1, 0]
        assert [len(p["points"]) for p in ann["points"]] == [24] * len(det.objects)
        assert {p["type"] for p in ann["points"]} == {"LINE_LIST"}
        assert [t["text"].split()[0] for t in ann["texts"]] == [o.model for o in det.objects]
        assert all(0 <= p["x"] <= 640 and 0 <= p["y"] <= 480 for a in ann["points"] for p in a["points"])
    scenes = [body for body, _ in by_topic["/moped/scene"]]
    assert [len(s["entities"]) for s in scenes] == [len(d.objects) for d in detections]
    assert all(len(e["cubes"]) == 1 and e["frame_locked"] for s in scenes for e in s["entities"])
    assert all(s["deletions"][0]["type"] == "ALL" for s in scenes)
    for (tf, _), scene, det in zip(by_topic["/tf"], scenes, detections):
        transforms = tf["transforms"]
        assert [t["child_frame_id"] for t in transforms] == [e["frame_id"] for e in scene["entities"]]
        assert {t["parent_frame_id"] for t in transforms} <= {"camera"}
        for t, obj in zip(transforms, detection_json(det)):
            np.testing.assert_allclose([t["translation"][k] for k in "xyz"], obj["t"], rtol=0, atol=1e-12)
            np.testing.assert_allclose([t["rotation"][k] for k in "xyzw"], obj["q"], rtol=0, atol=1e-12)
    for (timing, _), det in zip(by_topic["/moped/timing"], detections):
        assert timing["frame_id"] == det.frame_id and timing["by"] == det.by
        assert set(timing["timings_ms"]) == set(det.timings_ms) and timing["latency_ms"] > 0


def recorded_metadata(path) -> dict:
    reader = RecordingReader(path)
    for _ in reader:
        pass
    return reader.metadata["moped"]


def copy_dataflow_messages(writer, change=lambda data: data):
    """Write the sample recording's dataflow messages (msgpack) into ``writer``, each's bytes ``change``d;
    yield each (schema name, mcap message) as it is written."""
    channels: dict = {}
    with open(SAMPLE, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding != MSGPACK:
                continue
            if channel.topic not in channels:
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.topic] = writer.register_channel(channel.topic, MSGPACK, sid)
            writer.add_message(channels[channel.topic], message.log_time, change(message.data), message.publish_time)
            yield schema.name, message


def test_an_older_recording_with_json_views_stays_readable(tmp_path, capsys):
    """A recording of an earlier build (Foxglove views as JSON with Foxglove's JSON schemas): trace info says
    so, and its frames still drive a graph to their in-process detections, near the recorded ones."""
    from mcap.writer import Writer
    old = tmp_path / "old.mcap"
    with open(old, "wb") as out:
        writer = Writer(out)
        writer.start()
        image_schema = writer.register_schema("foxglove.CompressedImage", "jsonschema",
                                              json.dumps({"title": "foxglove.CompressedImage",
                                                          "type": "object"}).encode())
        image_channel = writer.register_channel("/moped/image", "json", image_schema)
        for schema_name, message in copy_dataflow_messages(writer):
            if schema_name == "moped/Frame":
                msg = decode(message.data)
                t = round(msg.stamps["source"][0] * 1e9)
                body = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "camera",
                        "data": base64.b64encode(msg.data).decode(), "format": msg.encoding}
                writer.add_message(image_channel, message.log_time, json.dumps(body).encode(), t)
        writer.finish()
    assert trace_info(str(old)).views == "json (older recording)"
    assert trace_info(str(SAMPLE)).views == "protobuf (foxglove-sdk)"
    assert main(["trace", "info", str(old)]) == 0
    text = capsys.readouterr().out
    assert "foxglove views: json (older recording)" in text and "/moped/image" in text
    demo = ensure_demo()
    results = Launch("--source", f"mcap:{old}", "--models", demo.models, *DEMO_CAMERA).results()
    assert_same(results, detect_recorded_frames(SAMPLE))
    assert_close_to_recorded(results, SAMPLE)


def test_a_recording_of_the_previous_schema_version_is_refused_in_one_line(tmp_path, capsys):
    """A recording whose messages are of the previous schema version (an older build's): ``--source mcap:``
    and ``moped replay`` refuse it in one line naming the file, the topic and the versions; replay sends
    nothing."""
    from mcap.writer import Writer
    old = tmp_path / "previous.mcap"

    def version_1(data: bytes) -> bytes:
        return msgpack.packb({**msgpack.unpackb(data), "v": SCHEMA_VERSION - 1}, use_bin_type=True)

    with open(old, "wb") as out:
        writer = Writer(out)
        writer.start()
        for _ in copy_dataflow_messages(writer, version_1):
            pass
        writer.finish()
    said = (f"recording {old}: topic moped/frames/extraction: moped/Frame schema version {SCHEMA_VERSION - 1}, "
            f"this build reads {SCHEMA_VERSION}")
    with pytest.raises(SystemExit) as exc:
        main(["launch", "--listen", "tcp/127.0.0.1:0", "--source", f"mcap:{old}", "--models", "x", *DEMO_CAMERA])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err == f"moped: error: --source mcap: {said}\n"
    endpoint = free_endpoint("tcp/127.0.0.1:0")
    router = zenoh.open(session_config("router", listen=[endpoint]))
    try:
        received = []
        subscriber = router.declare_subscriber("moped/**", received.append)
        done = moped("replay", old, "--connect", endpoint)
        subscriber.undeclare()
    finally:
        router.close()
    assert done.returncode == 2 and done.stderr.strip().splitlines()[-1] == f"moped: error: {said}", done.stderr
    assert received == []


def test_bad_input_gets_one_line_naming_it(tmp_path, capsys):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all" * 10)
    corrupt = tmp_path / "corrupt.mcap"
    data = bytearray(SAMPLE.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside the first chunk's compressed data
    corrupt.write_bytes(bytes(data))
    cases = [(["trace", "info", str(garbage)], f"recording {garbage}: not an mcap file"),
             (["trace", "info", str(corrupt)], f"recording {corrupt}: corrupt chunk 1"),
             (["replay", str(tmp_path / "missing.mcap")], "no such file"),
             (["launch", "--source", f"mcap:{garbage}", "--models", "x", *DEMO_CAMERA], str(garbage)),
             (["record", str(tmp_path / "x.mcap"), "--topics", "a//b"], "--topics 'a//b': not a zenoh key"),
             (["record", str(tmp_path / "x.mcap"), "--connect", "tcp/127.0.0.1:1", "--connect-wait", "1"],
              "cannot connect to tcp/127.0.0.1:1 within 1 s")]
    for argv, text in cases:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and text in err and len(err.strip().splitlines()) == 1, (argv, err)
    with open(SAMPLE, "rb") as f:
        second_chunk = make_reader(f).get_summary().chunk_indexes[1].chunk_start_offset
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SAMPLE.read_bytes()[:second_chunk + 1000])
    info = trace_info(str(cut))
    assert info.truncated and info.chunks == 1 and sum(info.messages.values()) > 0
