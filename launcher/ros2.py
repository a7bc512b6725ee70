"""``moped export ros2 IN.mcap OUT_DIR``: a recording's frames and detections as a rosbag2 (mcap storage, cdr
serialization, ``metadata.yaml`` beside it) that ``ros2 bag play`` plays; the topics and messages are
common.recording.ros2's. Written with rosbags' Writer (rosbag2 metadata version 9, ROS 2 Jazzy's; ``--bag-version 8``
for Iron's), with its typestore's definitions and RIHS01 type hashes.

Each frame's image (and camera info) and each frame's TF and detections are stamped, in their headers and as
the bag's timestamps, with the frame's capture time: playback shows them together. A frame sent twice in the
recording (after a stage restart) is exported once; so are its detections.

The camera: ``--camera``/``--intrinsics``, else the one the recording holds (its ``moped`` metadata), else no
camera_info topic. The boxes: the models of ``--models DIR``, else the run's database snapshot in this user's
cache (named by the detections' database hash), else boxes of size zero (one line says so).
"""
from __future__ import annotations

import itertools
import json
import shutil
import sys
import time
from pathlib import Path

import msgpack

from common.recording import ros2
from common.detect.camera import Camera, CameraError
from common.wire.messages import Detections, Frame, MessageError, decode
from common.recording.mcap_file import MSGPACK, RecordingError, RecordingReader


class ExportError(ValueError):
    """An export that cannot be done; one line naming the file."""


def log(text: str) -> None:
    sys.stderr.write(f"moped: {text}\n")
    sys.stderr.flush()


def _qos(depth: int):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE, QosDurability.VOLATILE, zero, zero,
               QosLiveliness.AUTOMATIC, zero, False)


def _database_of(data: bytes) -> str:
    try:
        body = msgpack.unpackb(data, raw=False)
    except Exception:  # msgpack raises several types for garbage; decode() has passed it already
        return ""
    return body.get("db", "") if isinstance(body, dict) and isinstance(body.get("db"), str) else ""


def _snapshot_boxes(database: str) -> dict | None:
    """The boxes of the run's database snapshot in this user's cache, when it is there."""
    from common.models.database import ModelError, cache_dir, load_database
    folder = cache_dir() / "databases" / database
    if not database or not folder.is_dir():
        return None
    try:
        db, _ = load_database(folder)
    except ModelError:
        return None
    return ros2.model_boxes(db.models)


def _recorded_camera(metadata: dict) -> Camera | None:
    text = metadata.get("moped", {}).get("camera")
    if not text:
        return None
    try:
        return Camera.from_dict(json.loads(text))
    except (ValueError, KeyError, TypeError, CameraError):
        return None


def _total_frames(path: str) -> int:
    """The recording's frame count from its summary (0 when it has none: a recorder killed mid-run)."""
    from mcap.reader import make_reader
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # no summary, or a damaged one: the count is only for progress
        return 0
    if summary is None or summary.statistics is None:
        return 0
    counts = summary.statistics.channel_message_counts
    return sum(n for cid, n in counts.items() if cid in summary.channels
               and summary.schemas.get(summary.channels[cid].schema_id) is not None
               and summary.schemas[summary.channels[cid].schema_id].name == "moped/Frame"
               and not summary.channels[cid].topic.endswith("input/frames"))


class _Progress:
    """A line on stderr at most every ``every_s`` seconds: frames done (of how many, when known)."""

    def __init__(self, total: int, every_s: float = 2.0):
        self.total, self.every_s, self.last = total, every_s, time.monotonic()

    def tick(self, done: int) -> None:
        if time.monotonic() - self.last >= self.every_s:
            self.last = time.monotonic()
            log(f"export: {done}/{self.total} frames" if self.total else f"export: {done} frames")


def export_ros2(path: str, out: str, camera: Camera | None = None, boxes: dict | None = None, version: int = 9,
                progress: bool = True) -> dict:
    """Write the rosbag2 ``out`` from the recording ``path``; the messages written per topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
    if not Path(path).is_file():
        raise ExportError(f"recording {path}: no such file")
    if Path(out).exists():
        raise ExportError(f"{out}: exists already (rosbag2 writes a new folder)")
    reader = RecordingReader(path)
    records = iter(reader)
    first = next(records, None)  # not an mcap file: RecordingError here, before the bag's folder is made
    store = ros2.typestore()
    try:
        writer = Writer(out, version=version, storage_plugin=StoragePlugin.MCAP)
        writer.open()
    except (WriterError, OSError) as exc:
        raise ExportError(f"{out}: {exc}") from None
    counts = {topic: 0 for topic in ros2.TOPICS}
    connections: dict = {}
    frames_seen: set[int] = set()
    detections_seen: set[int] = set()
    size: tuple[int, int] = (0, 0)
    ticker = _Progress(_total_frames(path) if progress else 0)
    warned = set()

    def write(topic: str, message, stamp_ns: int) -> None:
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, ros2.TOPICS[topic], typestore=store,
                                                       offered_qos_profiles=[_qos(ros2.DEPTHS[topic])])
        writer.write(connections[topic], stamp_ns, ros2.serialize(message))
        counts[topic] += 1

    try:
        for rec in itertools.chain([first] if first is not None else [], records):
            if rec.encoding != MSGPACK or rec.schema not in ("moped/Frame", "moped/Detections"):
                continue
            try:
                message = decode(rec.data, rec.topic)
            except MessageError:
                continue
            stamp = ros2.capture_ns(message, rec.log_ns)
            if isinstance(message, Frame):
                if message.frame_id in frames_seen:
                    continue
                frames_seen.add(message.frame_id)
                try:
                    image = ros2.compressed_image(message.encoding, message.data, message.shape, stamp)
                except ValueError as exc:
                    log(f"export: frame {message.frame_id} ({message.name}) left out: {exc}")
                    continue
                write(ros2.IMAGE_TOPIC, image, stamp)
                if camera is None and "camera" not in warned:
                    camera = _recorded_camera(reader.metadata)
                    if camera is None:
                        warned.add("camera")
                        log(f"export: {path} holds no camera and none was given (--camera, --intrinsics): "
                            f"no {ros2.CAMERA_INFO_TOPIC}")
                if camera is not None:
                    if not (camera.width and camera.height) and size == (0, 0):
                        size = ros2.image_size(message.encoding, message.data, message.shape)
                    write(ros2.CAMERA_INFO_TOPIC, ros2.camera_info(camera, stamp, *size), stamp)
                if progress:
                    ticker.tick(len(frames_seen))
            elif isinstance(message, Detections):
                if message.frame_id in detections_seen:
                    continue
                detections_seen.add(message.frame_id)
                if boxes is None:
                    boxes = _snapshot_boxes(_database_of(rec.data))
                    if boxes is None:
                        boxes = {}
                        log("export: the run's model database is not in this user's cache and no --models was "
                            "given: the detections' boxes have size zero")
                unknown = {o.model for o in message.objects} - set(boxes) - warned
                if unknown and boxes:
                    warned.update(unknown)
                    log(f"export: no box for {', '.join(sorted(unknown))} in the models given: size zero")
                write(ros2.TF_TOPIC, ros2.transforms(message.objects, stamp), stamp)
                write(ros2.DETECTIONS_TOPIC, ros2.detections(message.objects, boxes, stamp), stamp)
    except RecordingError:  # a damaged recording: no bag rather than half of one
        writer.close()
        shutil.rmtree(out, ignore_errors=True)
        raise
    writer.close()
    if reader.truncated:
        log(f"export: {path} was cut short (no summary): exported what its complete chunks hold")
    return counts


def cmd_export_ros2(args) -> int:
    from launcher.cli import camera_from_args, fail, load_models_or_fail
    camera = camera_from_args(args)
    boxes = ros2.model_boxes(load_models_or_fail(args.models).models) if args.models else None
    try:
        counts = export_ros2(args.file, args.out, camera, boxes, args.bag_version)
    except (ExportError, RecordingError) as exc:
        fail(str(exc))
    log(f"exported {counts[ros2.IMAGE_TOPIC]} frames and {counts[ros2.DETECTIONS_TOPIC]} detection arrays to "
        f"{args.out} (rosbag2, mcap storage, cdr): " + ", ".join(f"{t} {n}" for t, n in counts.items() if n))
    return 0


def add_commands(sub) -> None:
    export = sub.add_parser("export", help="convert a recording to another format").add_subparsers(
        dest="export_format", required=True)
    p = export.add_parser("ros2", help="a rosbag2 (mcap, cdr) of the frames and detections, for ros2 bag play")
    p.add_argument("file", metavar="IN.mcap")
    p.add_argument("out", metavar="OUT_DIR", help="the rosbag2 folder to write (must not exist)")
    p.add_argument("--models", help="model database, for the boxes' sizes (default: the run's, from the cache)")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--camera", help="ROS camera_info YAML (default: the camera the recording holds)")
    cam.add_argument("--intrinsics", help="fx,fy,cx,cy (no distortion)")
    p.add_argument("--bag-version", type=int, choices=(8, 9), default=9,
                   help="rosbag2 metadata version: 9 (Jazzy and later, the default) or 8 (Iron)")
    p.set_defaults(func=cmd_export_ros2)
