"""Foxglove views of the dataflow's messages, as foxglove-sdk's typed messages (``foxglove.messages``).

Per frame: the input image (``/moped/image``, CompressedImage) and the camera (``/moped/camera_calibration``,
CameraCalibration), from the Frame; from its Detections, each object's projected 3D bounding box and name
(``/moped/annotations``, ImageAnnotations), the objects in 3D (``/moped/scene``, SceneUpdate: a cube per
object, in the object's frame), one transform camera -> object each (``/tf``, FrameTransforms) and the
stages' timings with the processes that ran them (``/moped/timing``, JSON: the project's own schema,
``TIMING_SCHEMA``). Every view is stamped with the frame's capture time (the source's stamp), which is also
its log time, so that a player shows a frame's image, boxes and poses together.

The messages and their schemas are the SDK's: ``encode_view`` gives a view's bytes (protobuf) with the
schema the SDK publishes for it (a protobuf FileDescriptorSet), for an mcap file (common.recording.mcap_file) or a
WebSocket server (stages.viewer). Recordings of older builds carry JSON views (Foxglove's JSON schemas,
``foxglove.*`` with encoding ``json``); they stay readable as they are (``views_kind`` tells them apart).
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np
from foxglove.messages import (CameraCalibration, Color, CompressedImage, CubePrimitive, FrameTransform,
                               FrameTransforms, ImageAnnotations, KeyValuePair, Point2, PointsAnnotation,
                               PointsAnnotationType, Pose, Quaternion, SceneEntity, SceneEntityDeletion,
                               SceneEntityDeletionType, SceneUpdate, TextAnnotation, TextPrimitive, Timestamp,
                               Vector3)

from common.detect.camera import Camera
from common.detect.geometry import matrix_to_quaternion, rvec_to_matrix
from common.models.database import Model
from common.scenes.overlay import _EDGES, _colour

CAMERA_FRAME = "camera"
JPEG_QUALITY = 85
IMAGE_TOPIC, CALIBRATION_TOPIC = "/moped/image", "/moped/camera_calibration"
ANNOTATIONS_TOPIC, SCENE_TOPIC, TF_TOPIC, TIMING_TOPIC = "/moped/annotations", "/moped/scene", "/tf", "/moped/timing"
# topic -> the SDK message type it carries (None: JSON with TIMING_SCHEMA)
CHANNELS = {IMAGE_TOPIC: CompressedImage, CALIBRATION_TOPIC: CameraCalibration, ANNOTATIONS_TOPIC: ImageAnnotations,
            SCENE_TOPIC: SceneUpdate, TF_TOPIC: FrameTransforms, TIMING_TOPIC: None}
PROTOBUF, JSON = "protobuf", "json"

TIMING_SCHEMA_NAME = "moped.FrameTiming"
TIMING_SCHEMA = {
    "title": TIMING_SCHEMA_NAME, "type": "object",
    "description": "One frame through the graph: each stage's time and the process that ran it",
    "properties": {
        "frame_id": {"type": "integer"}, "image": {"type": "string"},
        "objects": {"type": "integer", "description": "objects detected"},
        "latency_ms": {"type": "number", "description": "capture to detections out"},
        "timings_ms": {"type": "object", "additionalProperties": {"type": "number"},
                       "description": "per step, the time inside it"},
        "by": {"type": "object", "description": "per stage, the process that ran it (a list for a worker pass)"}},
    "required": ["frame_id", "image", "objects", "timings_ms", "by"]}


@dataclass
class View:
    """One message of a Foxglove channel: an SDK message (or, on TIMING_TOPIC, a JSON-able dict)."""
    topic: str
    message: object


def timestamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def colour(name: str, alpha: float = 1.0) -> Color:
    """The object's colour in ``moped detect --overlay`` images."""
    b, g, r = _colour(name)
    return Color(r=r / 255.0, g=g / 255.0, b=b / 255.0, a=alpha)


def _vector(v) -> Vector3:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def quaternion_xyzw(rvec) -> np.ndarray:
    return matrix_to_quaternion(rvec_to_matrix(np.asarray(rvec, np.float64)))


def _quaternion(rvec) -> Quaternion:
    q = quaternion_xyzw(rvec)
    return Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def object_frame(index: int, model: str) -> str:
    return f"{model}#{index}"


def jpeg_bytes(encoding: str, data: bytes, shape: list) -> bytes:
    """A Frame's pixels as JPEG: JPEG as they came, PNG and raw pixels re-encoded (a view, not the input);
    ValueError when they do not decode."""
    if encoding == "jpeg":
        return data
    image = (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if encoding == "png"
             else np.frombuffer(data, np.uint8).reshape(shape))
    try:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    except cv2.error:
        ok = False
    if not ok:
        raise ValueError("image cannot be encoded as JPEG")
    return buf.tobytes()


def compressed_image(jpeg: bytes, stamp_ns: int) -> CompressedImage:
    return CompressedImage(timestamp=timestamp(stamp_ns), frame_id=CAMERA_FRAME, data=jpeg, format="jpeg")


def camera_calibration(camera: Camera, width: int, height: int, stamp_ns: int) -> CameraCalibration:
    """The camera as ROS's camera_info describes it (OpenCV's camera frame: x right, y down, z forward): K and
    D of the image as it comes, the rectification R and the projection P of the pinhole model the poses are
    in; plumb_bob for up to 5 coefficients, rational_polynomial for 8 (OpenCV's order both)."""
    raw_k = getattr(camera, "raw_K", camera.K)
    rotation = getattr(camera, "R", np.eye(3))
    projection = getattr(camera, "P", np.hstack([camera.K, np.zeros((3, 1))]))
    dist = [float(c) for c in camera.dist]
    model = "rational_polynomial" if len(dist) > 5 else "plumb_bob"
    if model == "plumb_bob":
        dist = (dist + [0.0] * 5)[:5]
    return CameraCalibration(timestamp=timestamp(stamp_ns), frame_id=CAMERA_FRAME, width=int(width),
                             height=int(height), distortion_model=model, D=dist,
                             K=[float(v) for v in np.ravel(raw_k)], R=[float(v) for v in np.ravel(rotation)],
                             P=[float(v) for v in np.ravel(projection)])


def projected_boxes(objects: list, models: dict[str, Model], camera: Camera) -> list[np.ndarray]:
    """Each object's 8 bounding-box corners projected into the image as it comes (distortion included), (8, 2),
    as ``moped detect --overlay`` draws them."""
    from common.detect import camera as cameras
    out = []
    for obj in objects:
        corners = models[obj.model].bbox_corners().astype(np.float64)
        if hasattr(cameras, "project_to_image"):
            out.append(cameras.project_to_image(camera, corners, obj.rvec, obj.tvec))
            continue
        px, _ = cv2.projectPoints(corners, np.asarray(obj.rvec, np.float64), np.asarray(obj.tvec, np.float64),
                                  camera.K, camera.dist_coeffs)
        out.append(px.reshape(-1, 2))
    return out


def image_annotations(objects: list, models: dict[str, Model], camera: Camera, stamp_ns: int) -> ImageAnnotations:
    """Each object's bounding box projected into the image (12 edges, a LINE_LIST) and its name and score."""
    t = timestamp(stamp_ns)
    points, texts = [], []
    for obj, px in zip(objects, projected_boxes(objects, models, camera)):
        c = colour(obj.model)
        points.append(PointsAnnotation(
            timestamp=t, type=PointsAnnotationType.LineList,
            points=[Point2(x=float(px[i, 0]), y=float(px[i, 1])) for e in _EDGES for i in e],
            outline_color=c, fill_color=Color(r=0.0, g=0.0, b=0.0, a=0.0), thickness=2.0))
        x, y = px.min(axis=0)
        texts.append(TextAnnotation(timestamp=t, position=Point2(x=float(x), y=float(max(y - 6.0, 12.0))),
                                    text=f"{obj.model} {obj.score:.0f}", font_size=16.0, text_color=c,
                                    background_color=Color(r=0.0, g=0.0, b=0.0, a=0.6)))
    return ImageAnnotations(timestamp=t, points=points, texts=texts)


def frame_transforms(objects: list, stamp_ns: int) -> FrameTransforms:
    """One camera -> object transform per detected object (OpenCV camera frame: x right, y down, z forward)."""
    t = timestamp(stamp_ns)
    return FrameTransforms(transforms=[
        FrameTransform(timestamp=t, parent_frame_id=CAMERA_FRAME, child_frame_id=object_frame(i, o.model),
                       translation=_vector(o.tvec), rotation=_quaternion(o.rvec)) for i, o in enumerate(objects)])


def scene_update(objects: list, models: dict[str, Model], stamp_ns: int) -> SceneUpdate:
    """Replaces the scene: one entity per object, in the object's frame, with its bounding box as a cube."""
    t = timestamp(stamp_ns)
    identity = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    entities = []
    for i, o in enumerate(objects):
        lo, hi = models[o.model].bbox.astype(np.float64)
        name = object_frame(i, o.model)
        entities.append(SceneEntity(
            timestamp=t, frame_id=name, id=name, frame_locked=True,
            metadata=[KeyValuePair(key="model", value=o.model), KeyValuePair(key="score", value=f"{o.score:.2f}"),
                      KeyValuePair(key="inliers", value=str(o.inliers))],
            cubes=[CubePrimitive(pose=Pose(position=_vector((lo + hi) / 2), orientation=identity),
                                 size=_vector(np.maximum(hi - lo, 1e-3)), color=colour(o.model, 0.5))],
            texts=[TextPrimitive(pose=Pose(position=_vector([(lo[0] + hi[0]) / 2, lo[1], lo[2]]),
                                           orientation=identity),
                                 billboard=True, font_size=14.0, scale_invariant=True, color=colour(o.model),
                                 text=f"{o.model} {o.score:.0f}")]))
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=t, type=SceneEntityDeletionType.All)],
                       entities=entities)


def timing(frame_id: int, name: str, n_objects: int, timings_ms: dict, by: dict, latency_ms: float | None) -> dict:
    out = {"frame_id": int(frame_id), "image": name, "objects": int(n_objects),
           "timings_ms": {k: round(float(v), 3) for k, v in timings_ms.items()}, "by": dict(by)}
    if latency_ms is not None:
        out["latency_ms"] = round(float(latency_ms), 3)
    return out


def image_size(encoding: str, data: bytes, shape: list) -> tuple[int, int]:
    """(width, height) of a Frame's pixels, from the header (JPEG/PNG) or the shape (raw)."""
    if encoding == "raw":
        return int(shape[1]), int(shape[0])
    from common.detect.features import header_size
    return header_size(data, "frame")


def frame_views(encoding: str, data: bytes, shape: list, camera: Camera | None, stamp_ns: int) -> list[View]:
    """A frame's image and, with a camera, its calibration (the camera's image size, else the frame's).
    ValueError (or ImageError) when the pixels do not decode: the extraction stage reports those."""
    views = [View(IMAGE_TOPIC, compressed_image(jpeg_bytes(encoding, data, shape), stamp_ns))]
    if camera is not None:
        width, height = (camera.width, camera.height) if camera.width and camera.height else \
            image_size(encoding, data, shape)
        views.append(View(CALIBRATION_TOPIC, camera_calibration(camera, width, height, stamp_ns)))
    return views


def detection_views(frame_id: int, name: str, objects: list, timings_ms: dict, by: dict, stamp_ns: int,
                    models: dict[str, Model] | None, camera: Camera | None,
                    latency_ms: float | None = None) -> list[View]:
    """A frame's results: transforms and timing always; the scene with the models, the annotations with the
    models and the camera (objects of models not known here are left out of those two)."""
    views = [View(TF_TOPIC, frame_transforms(objects, stamp_ns))]
    if models:
        known = [o for o in objects if o.model in models]
        views.append(View(SCENE_TOPIC, scene_update(known, models, stamp_ns)))
        if camera is not None:
            views.append(View(ANNOTATIONS_TOPIC, image_annotations(known, models, camera, stamp_ns)))
    views.append(View(TIMING_TOPIC, timing(frame_id, name, len(objects), timings_ms, by, latency_ms)))
    return views


def source_ns(message, default_ns: int) -> int:
    """A message's capture time: the source's stamp (when it took the frame in), else ``default_ns``."""
    stamp = message.stamps.get("source") if isinstance(getattr(message, "stamps", None), dict) else None
    if isinstance(stamp, (list, tuple)) and len(stamp) == 2 and all(isinstance(t, (int, float)) for t in stamp):
        return int(round(stamp[0] * 1e9))
    return default_ns


def message_views(message, models: dict[str, Model] | None, camera: Camera | None,
                  default_ns: int) -> tuple[int, list[View]]:
    """The views of a graph message (a Frame or Detections; none for anything else) and their stamp."""
    from common.wire.messages import Detections, Frame
    stamp = source_ns(message, default_ns)
    if isinstance(message, Frame):
        try:
            return stamp, frame_views(message.encoding, message.data, message.shape, camera, stamp)
        except (ValueError, TypeError):  # pixels that do not decode: the extraction stage reports them
            return stamp, []
    if isinstance(message, Detections):
        end = message.stamps.get("filter")
        latency = (end[1] * 1e9 - stamp) / 1e6 if isinstance(end, list) and len(end) == 2 and stamp != default_ns \
            else None
        return stamp, detection_views(message.frame_id, message.name, message.objects, message.timings_ms,
                                      message.by, stamp, models, camera, latency)
    return stamp, []


@dataclass(frozen=True)
class Encoded:
    """A view as an mcap file or a WebSocket server carries it."""
    schema_name: str
    schema_encoding: str  # protobuf | jsonschema
    schema_data: bytes
    message_encoding: str  # protobuf | json
    data: bytes


_SCHEMAS: dict[str, tuple] = {}


def schema_of(topic: str) -> tuple[str, str, bytes]:
    """The (name, encoding, data) of the schema on ``topic``: the SDK's published protobuf schema (a
    FileDescriptorSet) of the message type, or TIMING_SCHEMA."""
    if topic not in _SCHEMAS:
        cls = CHANNELS[topic]
        if cls is None:
            _SCHEMAS[topic] = (TIMING_SCHEMA_NAME, "jsonschema", json.dumps(TIMING_SCHEMA).encode())
        else:
            schema = cls.get_schema()
            _SCHEMAS[topic] = (schema.name, schema.encoding, bytes(schema.data))
    return _SCHEMAS[topic]


def encode_view(view: View) -> Encoded:
    name, encoding, data = schema_of(view.topic)
    if encoding == "jsonschema":
        return Encoded(name, encoding, data, JSON, json.dumps(view.message, separators=(",", ":")).encode())
    return Encoded(name, encoding, data, PROTOBUF, view.message.encode())


VIEW_TOPICS = tuple(CHANNELS)


def views_kind(encodings: dict[str, set]) -> str:
    """What kind of Foxglove views a recording holds, from its view topics' message encodings: the SDK's
    protobuf messages, the JSON of older recordings, or none."""
    found = set().union(*(encodings.get(t, set()) for t in VIEW_TOPICS if t != TIMING_TOPIC)) if encodings else set()
    if PROTOBUF in found:
        return "protobuf (foxglove-sdk)" + (", and json (older recording)" if JSON in found else "")
    if JSON in found:
        return "json (older recording)"
    return "none"
