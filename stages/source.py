"""The frame source: images, a video file or a camera -> Frame messages, round-robin over extraction
replicas. File inputs wait for the graph (at most ``queue_size`` frames in flight, nothing dropped); a live
camera drops the frame it cannot send (so the newest frame wins) and counts it."""
from __future__ import annotations

import glob
import threading
import time
from pathlib import Path

import cv2

from common.messages import EndOfStream, Frame, MessageError, decode
from stages.node import Node, NodeSpec, log, stage_main

IMAGE_SUFFIXES = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}
EXTERNAL = "external"  # no source process: frames come from outside the graph (``moped replay``)


class SourceError(ValueError):
    """A --source SPEC that names nothing usable."""


def parse_source(spec: str) -> tuple[str, str]:
    if spec == EXTERNAL:
        return EXTERNAL, ""
    kind, sep, arg = spec.partition(":")
    if not sep or kind not in ("images", "video", "camera", "mcap") or not arg:
        raise SourceError(f"--source '{spec}': expected images:DIR_OR_GLOB, video:FILE, camera:INDEX, mcap:FILE "
                          f"or {EXTERNAL}")
    return kind, arg


def mcap_frames(path: str):
    """The Frame messages of a recording, in recorded order."""
    from common.recording import MSGPACK, RecordingError, RecordingReader
    try:
        for rec in RecordingReader(path):
            if rec.encoding == MSGPACK and rec.schema == "moped/Frame":
                yield decode(rec.data, rec.topic, Frame)
    except (RecordingError, MessageError) as exc:
        raise SourceError(f"--source mcap: {exc}") from None


def check_source(spec: str) -> None:
    """SourceError (one line) for a --source that is malformed or, for a recording, unreadable or frameless."""
    kind, arg = parse_source(spec)
    if kind == "mcap" and next(mcap_frames(arg), None) is None:
        raise SourceError(f"--source mcap: recording {arg}: no moped/Frame messages")


def image_files(arg: str) -> list[str]:
    path = Path(arg)
    files = sorted(str(p) for p in path.iterdir() if p.is_file()) if path.is_dir() else sorted(glob.glob(arg))
    files = [f for f in files if Path(f).suffix.lower() in IMAGE_SUFFIXES]
    if not files:
        raise SourceError(f"--source images:{arg}: no .jpg/.jpeg/.png files")
    return files


def frames(spec: str):
    """(name, encoding, data, shape) of each input frame; images travel as their file's bytes."""
    kind, arg = parse_source(spec)
    if kind == "images":
        for f in image_files(arg):
            yield f, IMAGE_SUFFIXES[Path(f).suffix.lower()], Path(f).read_bytes(), []
        return
    if kind == "mcap":
        for frame in mcap_frames(arg):
            yield frame.name, frame.encoding, frame.data, frame.shape
        return
    capture = cv2.VideoCapture(int(arg) if kind == "camera" else arg)
    if not capture.isOpened():
        raise SourceError(f"--source {spec}: cannot open")
    n = 0
    while True:
        ok, image = capture.read()
        if not ok:
            break
        yield f"{spec}#{n}", "raw", image.tobytes(), list(image.shape)
        n += 1
    capture.release()


def run(spec: NodeSpec) -> None:
    node = Node(spec)
    extractors = spec.replicas.get("extraction", 1)
    limit = int(spec.options.get("frames", 0))
    live = spec.options["source"].startswith("camera:")
    done: set[int] = set()
    lock = threading.Condition()

    def on_done(sample) -> None:
        try:
            frame_id = decode(sample.payload.to_bytes(), str(sample.key_expr)).frame_id
        except MessageError:
            return
        with lock:
            done.add(frame_id)
            lock.notify_all()

    node.session.declare_subscriber(node.topics.detections, on_done)
    node.session.declare_subscriber(node.topics.dropped, on_done)
    node.announce()
    sent, dropped = 0, []
    for frame_id, (name, encoding, data, shape) in enumerate(frames(spec.options["source"])):
        if limit and frame_id >= limit or not node.running:
            break
        with lock:
            while sent - len(done) >= spec.queue_size and not live and node.running:
                lock.wait(0.2)
            full = sent - len(done) >= spec.queue_size
        if live and full:
            dropped.append(frame_id)
            continue
        now = time.time()
        node.put(node.topics.frames(frame_id % extractors),
                 Frame(frame_id, name, encoding, data, shape, "uint8", {"source": [now, now]}))
        sent += 1
    total = sent + len(dropped)
    if dropped:
        log(spec.node, f"dropped {len(dropped)} of {total} live frames (graph busy)")
    node.put(node.topics.end, EndOfStream(total, dropped))
    node.close()


if __name__ == "__main__":
    stage_main(run)
