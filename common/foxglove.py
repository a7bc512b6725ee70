"""Foxglove views of the dataflow's messages: the input frame as ``foxglove.CompressedImage``, the detections as
``foxglove.ImageAnnotations`` (each object's projected 3D bounding box and name), and the objects in 3D as
``foxglove.SceneUpdate`` cubes with one ``foxglove.FrameTransform`` (camera -> object) each.

Encoding: JSON messages with Foxglove's JSON schemas (mcap schema encoding ``jsonschema``, message encoding
``json``), which Foxglove reads natively and which need no protobuf dependency; bytes are base64 strings, as
the schemas say, and the recording's zstd chunks win most of base64's third back.

``SCHEMAS`` are Foxglove's published definitions, rebuilt here from their parts: the field names, types,
enums and ``required`` lists of ``schemas/jsonschema/*.json`` in github.com/foxglove/foxglove-sdk
(CompressedImage, ImageAnnotations, SceneUpdate, FrameTransform). Descriptions are left out, and so are
SceneEntity's optional ``message_id``/``lineage`` of recent releases.
"""
from __future__ import annotations

import base64

import cv2
import numpy as np

from .camera import Camera
from .geometry import matrix_to_quaternion, rvec_to_matrix
from .models import Model
from .overlay import _EDGES, _colour

CAMERA_FRAME = "camera"
JPEG_QUALITY = 85


def _obj(title: str | None, properties: dict, required: bool = True) -> dict:
    out = {"type": "object", "properties": properties}
    if title:
        out["title"] = title
    if required:
        out["required"] = list(properties)
    return out


def _array(items: dict) -> dict:
    return {"type": "array", "items": items}


def _enum(title: str, names: list[str]) -> dict:
    return {"title": title, "oneOf": [{"title": n, "const": i} for i, n in enumerate(names)]}


_NUM, _STR, _BOOL = {"type": "number"}, {"type": "string"}, {"type": "boolean"}
_BYTES = {"type": "string", "contentEncoding": "base64"}
_TIME = _obj("time", {"sec": {"type": "integer", "minimum": 0},
                      "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, required=False)
_DURATION = _obj("duration", {"sec": {"type": "integer"},
                              "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, required=False)
_COLOR = _obj("foxglove.Color", {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
_POINT2 = _obj("foxglove.Point2", {"x": _NUM, "y": _NUM})
_POINT3 = _obj("foxglove.Point3", {"x": _NUM, "y": _NUM, "z": _NUM})
_VECTOR3 = _obj("foxglove.Vector3", {"x": _NUM, "y": _NUM, "z": _NUM})
_QUATERNION = _obj("foxglove.Quaternion", {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE = _obj("foxglove.Pose", {"position": _VECTOR3, "orientation": _QUATERNION})
_INDICES = _array({"type": "integer", "minimum": 0})

_PRIMITIVES = {
    "arrows": _obj("foxglove.ArrowPrimitive", {"pose": _POSE, "shaft_length": _NUM, "shaft_diameter": _NUM,
                                               "head_length": _NUM, "head_diameter": _NUM, "color": _COLOR}),
    "cubes": _obj("foxglove.CubePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}),
    "spheres": _obj("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}),
    "cylinders": _obj("foxglove.CylinderPrimitive", {"pose": _POSE, "size": _VECTOR3, "bottom_scale": _NUM,
                                                     "top_scale": _NUM, "color": _COLOR}),
    "lines": _obj("foxglove.LinePrimitive", {
        "type": _enum("foxglove.LineType", ["LINE_STRIP", "LINE_LOOP", "LINE_LIST"]), "pose": _POSE,
        "thickness": _NUM, "scale_invariant": _BOOL, "points": _array(_POINT3), "color": _COLOR,
        "colors": _array(_COLOR), "indices": _INDICES}),
    "triangles": _obj("foxglove.TriangleListPrimitive", {"pose": _POSE, "points": _array(_POINT3), "color": _COLOR,
                                                         "colors": _array(_COLOR), "indices": _INDICES}),
    "texts": _obj("foxglove.TextPrimitive", {"pose": _POSE, "billboard": _BOOL, "font_size": _NUM,
                                             "scale_invariant": _BOOL, "color": _COLOR, "text": _STR}),
    "models": _obj("foxglove.ModelPrimitive", {"pose": _POSE, "scale": _VECTOR3, "color": _COLOR,
                                               "override_color": _BOOL, "url": _STR, "media_type": _STR,
                                               "data": _BYTES}),
}
_SCENE_ENTITY = _obj("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": _STR, "id": _STR, "lifetime": _DURATION, "frame_locked": _BOOL,
    "metadata": _array(_obj("foxglove.KeyValuePair", {"key": _STR, "value": _STR})),
    **{name: _array(item) for name, item in _PRIMITIVES.items()}})

SCHEMAS = {
    "foxglove.CompressedImage": _obj("foxglove.CompressedImage", {
        "timestamp": _TIME, "frame_id": _STR, "data": _BYTES, "format": _STR}),
    "foxglove.ImageAnnotations": _obj("foxglove.ImageAnnotations", {
        "circles": _array(_obj("foxglove.CircleAnnotation", {
            "timestamp": _TIME, "position": _POINT2, "diameter": _NUM, "thickness": _NUM,
            "fill_color": _COLOR, "outline_color": _COLOR})),
        "points": _array(_obj("foxglove.PointsAnnotation", {
            "timestamp": _TIME,
            "type": _enum("foxglove.PointsAnnotationType", ["UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP",
                                                            "LINE_LIST"]),
            "points": _array(_POINT2), "outline_color": _COLOR, "outline_colors": _array(_COLOR),
            "fill_color": _COLOR, "thickness": _NUM})),
        "texts": _array(_obj("foxglove.TextAnnotation", {
            "timestamp": _TIME, "position": _POINT2, "text": _STR, "font_size": _NUM, "text_color": _COLOR,
            "background_color": _COLOR}))}),
    "foxglove.SceneUpdate": _obj("foxglove.SceneUpdate", {
        "deletions": _array(_obj("foxglove.SceneEntityDeletion", {
            "timestamp": _TIME, "type": _enum("foxglove.SceneEntityDeletionType", ["MATCHING_ID", "ALL"]),
            "id": _STR})),
        "entities": _array(_SCENE_ENTITY)}),
    "foxglove.FrameTransform": _obj("foxglove.FrameTransform", {
        "timestamp": _TIME, "parent_frame_id": _STR, "child_frame_id": _STR, "translation": _VECTOR3,
        "rotation": _QUATERNION}),
}
LINE_LIST, DELETE_ALL = 4, 1


def time_of(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def colour(name: str) -> dict:
    """The object's colour in ``moped detect --overlay`` images, as RGBA in 0..1."""
    b, g, r = _colour(name)
    return {"r": r / 255.0, "g": g / 255.0, "b": b / 255.0, "a": 1.0}


def _xyz(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quaternion(rvec) -> dict:
    q = matrix_to_quaternion(rvec_to_matrix(np.asarray(rvec, np.float64)))
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def compressed_image(encoding: str, data: bytes, shape: list, stamp_ns: int) -> dict:
    """A Frame's pixels: JPEG as recorded, PNG and raw pixels re-encoded as JPEG (a view, not the input)."""
    if encoding != "jpeg":
        image = (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if encoding == "png"
                 else np.frombuffer(data, np.uint8).reshape(shape))
        try:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        except cv2.error:
            ok = False
        if not ok:
            raise ValueError("image cannot be encoded as JPEG")
        data = buf.tobytes()
    return {"timestamp": time_of(stamp_ns), "frame_id": CAMERA_FRAME, "data": base64.b64encode(data).decode(),
            "format": "jpeg"}


def object_frame(index: int, model: str) -> str:
    return f"{model}#{index}"


def image_annotations(objects: list, models: dict[str, Model], camera: Camera, stamp_ns: int) -> dict:
    """Each object's bounding box projected into the image (12 edges, a LINE_LIST) and its name and score."""
    t = time_of(stamp_ns)
    clear = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}
    points, texts = [], []
    for obj in objects:
        corners = models[obj.model].bbox_corners().astype(np.float64)
        px, _ = cv2.projectPoints(corners, np.asarray(obj.rvec, np.float64), np.asarray(obj.tvec, np.float64),
                                  camera.K, camera.dist_coeffs)
        px = px.reshape(-1, 2)
        c = colour(obj.model)
        points.append({"timestamp": t, "type": LINE_LIST,
                       "points": [{"x": float(px[i, 0]), "y": float(px[i, 1])} for e in _EDGES for i in e],
                       "outline_color": c, "outline_colors": [], "fill_color": clear, "thickness": 2.0})
        x, y = px.min(axis=0)
        texts.append({"timestamp": t, "position": {"x": float(x), "y": float(max(y - 6.0, 12.0))},
                      "text": f"{obj.model} {obj.score:.0f}", "font_size": 16.0, "text_color": c,
                      "background_color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.6}})
    return {"circles": [], "points": points, "texts": texts}


def frame_transforms(objects: list, stamp_ns: int) -> list[dict]:
    """One camera -> object transform per detected object (OpenCV camera frame: x right, y down, z forward)."""
    return [{"timestamp": time_of(stamp_ns), "parent_frame_id": CAMERA_FRAME,
             "child_frame_id": object_frame(i, o.model), "translation": _xyz(o.tvec), "rotation": _quaternion(o.rvec)}
            for i, o in enumerate(objects)]


def scene_update(objects: list, models: dict[str, Model], stamp_ns: int) -> dict:
    """Replaces the scene: one entity per object, in the object's frame, with its bounding box as a cube."""
    t = time_of(stamp_ns)
    identity = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    entities = []
    for i, o in enumerate(objects):
        lo, hi = models[o.model].bbox.astype(np.float64)
        c = colour(o.model)
        entities.append({
            "timestamp": t, "frame_id": object_frame(i, o.model), "id": object_frame(i, o.model),
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": True,
            "metadata": [{"key": "model", "value": o.model}, {"key": "score", "value": f"{o.score:.2f}"},
                         {"key": "inliers", "value": str(o.inliers)}],
            "arrows": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [], "models": [],
            "cubes": [{"pose": {"position": _xyz((lo + hi) / 2), "orientation": identity},
                       "size": _xyz(np.maximum(hi - lo, 1e-3)), "color": {**c, "a": 0.5}}],
            "texts": [{"pose": {"position": _xyz([(lo[0] + hi[0]) / 2, lo[1], lo[2]]), "orientation": identity},
                       "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": c,
                       "text": f"{o.model} {o.score:.0f}"}]})
    return {"deletions": [{"timestamp": t, "type": DELETE_ALL, "id": ""}], "entities": entities}

