"""The Foxglove live view, for real: ``moped launch --foxglove`` on the embedded demo (stage processes, zenoh on
loopback, foxglove-sdk's WebSocket server) and a WebSocket client speaking ``foxglove.sdk.v1`` (the
``websockets`` package, not the SDK), which decodes every message with the schema the server advertised:
protobuf through google.protobuf from the advertised FileDescriptorSet, JSON through json.

The client must find each channel with its schema, get a message on every channel for every frame, each
stamped (and logged) at the frame's capture time, and transforms that are the sink's printed poses; a second
client that subscribes and never reads must not hold the graph up.
"""
import asyncio
import base64
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import websockets

from launcher.demo import ensure_demo
from launcher.graph import free_endpoint
from published_schemas import decode_view, stamp_ns
from test_graph import Launch

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "demo.mcap"
SUBPROTOCOL = "foxglove.sdk.v1"
CHANNELS = {"/moped/image": ("foxglove.CompressedImage", "protobuf"),
            "/moped/camera_calibration": ("foxglove.CameraCalibration", "protobuf"),
            "/moped/annotations": ("foxglove.ImageAnnotations", "protobuf"),
            "/moped/scene": ("foxglove.SceneUpdate", "protobuf"), "/tf": ("foxglove.FrameTransforms", "protobuf"),
            "/moped/timing": ("moped.FrameTiming", "jsonschema")}
MESSAGE_DATA = 0x01  # foxglove.sdk.v1 binary opcode: u8 op, u32 subscription id, u64 log time (ns), payload


def free_port() -> int:
    return int(free_endpoint("tcp/127.0.0.1:0").rsplit(":", 1)[1])


async def connect(port: int, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while True:
        try:
            return await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


async def advertised(ws) -> dict:
    """serverInfo, then the advertised channels by id."""
    info = json.loads(await ws.recv())
    assert info["op"] == "serverInfo" and ws.subprotocol == SUBPROTOCOL
    channels: dict = {}
    while len(channels) < len(CHANNELS):
        msg = json.loads(await asyncio.wait_for(ws.recv(), 30))
        if msg["op"] == "advertise":
            channels.update({c["id"]: c for c in msg["channels"]})
    return channels


async def watch(port: int, frames: int) -> tuple[dict, list]:
    """Connect a reading client and a stalled one; the reader's (channels, messages) until every frame's
    messages came or the server closed."""
    reader, stalled = await connect(port), await connect(port)
    channels = await advertised(reader)
    await advertised(stalled)
    subscribe = {"op": "subscribe", "subscriptions": [{"id": 100 + cid, "channelId": cid} for cid in channels]}
    await stalled.send(json.dumps(subscribe))  # and never reads again
    await reader.send(json.dumps(subscribe))
    got = []
    try:
        while len(got) < frames * len(CHANNELS):
            data = await asyncio.wait_for(reader.recv(), 120)
            if isinstance(data, bytes):
                op, sub, log_ns = struct.unpack_from("<BIQ", data)
                assert op == MESSAGE_DATA
                got.append((channels[sub - 100], log_ns, data[13:]))
    except websockets.ConnectionClosed:
        pass
    finally:
        await reader.close()
        stalled.transport.abort()
    return channels, got


def test_a_foxglove_client_gets_every_frame_on_every_channel_decoded_with_the_advertised_schemas():
    demo = ensure_demo()
    frames = len(list(demo.images.iterdir()))
    port = free_port()
    launch = Launch("--foxglove", f"127.0.0.1:{port}", "--foxglove-wait", "60")
    channels, got = asyncio.run(watch(port, frames))
    results = launch.results()
    assert len(results) == frames
    assert any(f"Foxglove live view on ws://127.0.0.1:{port}" in line for line in launch.stderr)

    # the advertised channels and schemas
    assert {c["topic"]: (c["schemaName"], c["schemaEncoding"]) for c in channels.values()} == CHANNELS
    for c in channels.values():
        assert c["encoding"] == ("protobuf" if c["schemaEncoding"] == "protobuf" else "json")
    schemas = {c["topic"]: base64.b64decode(c["schema"]) if c["schemaEncoding"] == "protobuf"
               else c["schema"].encode() for c in channels.values()}
    assert json.loads(schemas["/moped/timing"])["type"] == "object"

    # every message decoded with its channel's advertised schema; grouped by frame (its capture time)
    by_frame: dict[int, dict] = {}
    for channel, log_ns, payload in got:
        body = decode_view(channel["schemaName"], channel["schemaEncoding"], schemas[channel["topic"]],
                           channel["encoding"], payload)
        assert channel["topic"] not in by_frame.get(log_ns, {}), "one message per channel per frame"
        by_frame.setdefault(log_ns, {})[channel["topic"]] = body
    assert len(by_frame) == frames and all(set(v) == set(CHANNELS) for v in by_frame.values())
    for log_ns, views in by_frame.items():  # stamped with the capture time, which is also the log time
        stamps = [views["/moped/image"]["timestamp"], views["/moped/camera_calibration"]["timestamp"],
                  views["/moped/scene"]["deletions"][0]["timestamp"], views["/moped/annotations"]["timestamp"]]
        stamps += [t["timestamp"] for t in views["/tf"]["transforms"]]
        assert {stamp_ns(s) for s in stamps} == {log_ns}

    # the frames in order, as the sink printed them: the same images, objects and poses
    ordered = [by_frame[t] for t in sorted(by_frame)]
    assert [v["/moped/timing"]["frame_id"] for v in ordered] == list(range(frames))
    for views, result in zip(ordered, results):
        timing = views["/moped/timing"]
        assert timing["image"] == result["image"] and timing["by"] == result["by"]
        assert timing["objects"] == len(result["objects"]) and set(timing["timings_ms"]) == set(result["timings_ms"])
        transforms = views["/tf"]["transforms"]
        assert [t["child_frame_id"] for t in transforms] == [f"{o['model']}#{i}" for i, o in enumerate(result["objects"])]
        for t, obj in zip(transforms, result["objects"]):
            assert t["parent_frame_id"] == "camera"
            assert [t["translation"][k] for k in "xyz"] == pytest.approx(obj["t"], rel=0, abs=1e-12)
            assert [t["rotation"][k] for k in "xyzw"] == pytest.approx(obj["q"], rel=0, abs=1e-12)
        scene = views["/moped/scene"]["entities"]
        assert [e["frame_id"] for e in scene] == [t["child_frame_id"] for t in transforms]
        assert all(len(e["cubes"]) == 1 for e in scene)
        ann = views["/moped/annotations"]
        assert [len(p["points"]) for p in ann["points"]] == [24] * len(result["objects"])
        assert [t["text"].split()[0] for t in ann["texts"]] == [o["model"] for o in result["objects"]]
        calibration = views["/moped/camera_calibration"]
        assert (calibration["width"], calibration["height"]) == (demo.camera.width, demo.camera.height)
        assert calibration["K"] == pytest.approx(list(demo.camera.K.ravel()))
        image = cv2.imdecode(np.frombuffer(views["/moped/image"]["data"], np.uint8), cv2.IMREAD_COLOR)
        assert views["/moped/image"]["format"] == "jpeg"
        assert image.shape == (demo.camera.height, demo.camera.width, 3)


def by_capture_time(channels: dict, got: list) -> list[dict]:
    """The messages decoded with their advertised schemas, one dict of channel -> body per frame, in order."""
    schemas = {c["topic"]: base64.b64decode(c["schema"]) if c["schemaEncoding"] == "protobuf"
               else c["schema"].encode() for c in channels.values()}
    frames: dict[int, dict] = {}
    for channel, log_ns, payload in got:
        frames.setdefault(log_ns, {})[channel["topic"]] = decode_view(
            channel["schemaName"], channel["schemaEncoding"], schemas[channel["topic"]], channel["encoding"], payload)
    return [frames[t] for t in sorted(frames)]


def assert_poses(views: dict, objects: list) -> None:
    transforms = views["/tf"]["transforms"]
    assert [t["child_frame_id"].split("#")[0] for t in transforms] == [o["model"] for o in objects]
    for t, obj in zip(transforms, objects):
        assert [t["translation"][k] for k in "xyz"] == pytest.approx(obj["t"], rel=0, abs=1e-12)
        assert [t["rotation"][k] for k in "xyzw"] == pytest.approx(obj["q"], rel=0, abs=1e-12)


def test_moped_detect_foxglove_serves_each_images_result_as_it_is_detected():
    demo = ensure_demo()
    images = sorted(demo.images.iterdir())[:2]
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "launcher.cli", "detect", "--models", str(demo.models),
                             "--intrinsics", "700,700,320,240", "--json", "--foxglove", f"127.0.0.1:{port}",
                             "--foxglove-wait", "60", *map(str, images)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        channels, got = asyncio.run(watch(port, len(images)))
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    results = [json.loads(line) for line in out.splitlines()]
    frames = by_capture_time(channels, got)
    assert len(frames) == len(results) == 2 and all(set(f) == set(CHANNELS) for f in frames)
    for views, result in zip(frames, results):
        assert views["/moped/timing"]["image"] == result["image"]
        assert_poses(views, result["objects"])


def test_moped_replay_foxglove_serves_the_graphs_results_of_the_replayed_frames():
    demo = ensure_demo()
    launch = Launch("--source", "external", "--models", demo.models, "--intrinsics", "700,700,320,240")
    endpoint = launch.wait_ready()
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "launcher.cli", "replay", str(SAMPLE), "--connect", endpoint,
                             "--fast", "--topics", "moped/frames/*", "moped/control/end", "--foxglove",
                             f"127.0.0.1:{port}", "--foxglove-wait", "60"], cwd=ROOT, stderr=subprocess.PIPE,
                            text=True)
    try:
        channels, got = asyncio.run(watch(port, 3))
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    results = launch.results()
    frames = by_capture_time(channels, got)
    assert len(frames) == len(results) == 3 and all(set(f) == set(CHANNELS) for f in frames)
    for views, result in zip(frames, results):
        assert views["/moped/timing"]["image"] == result["image"]
        assert_poses(views, result["objects"])
        assert len(views["/moped/annotations"]["points"]) == len(result["objects"])  # the graph's models, fetched


def test_the_shipped_layout_shows_the_served_channels():
    """recordings/foxglove-layout.json (Foxglove's exported-layout form): every topic it names is a channel the
    view serves (and a recording holds), every panel of its tree is configured, and it shows each view."""
    layout = json.loads((ROOT / "recordings" / "foxglove-layout.json").read_text())

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])
    assert sorted(panels(layout["layout"])) == sorted(layout["configById"])
    named = set()
    for config in layout["configById"].values():
        image = config.get("imageMode", {})
        named |= {image[k] for k in ("imageTopic", "calibrationTopic") if k in image}
        named |= set(image.get("annotations", {})) | set(config.get("topics", {}))
        named |= {p["value"].split(".")[0] for p in config.get("paths", [])}
        named |= {config["topicPath"].split(".")[0]} if "topicPath" in config else set()
    assert named == set(CHANNELS) - {"/tf"}  # transforms need no topic: every panel reads them
