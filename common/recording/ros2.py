"""The graph's results as ROS 2 messages: what ``moped export ros2`` writes into a rosbag2 and what
``moped launch --ros2`` publishes the way rmw_zenoh does (common.wire.rmw_zenoh, stages.ros2).

Four topics, every message stamped with its frame's capture time (the source's stamp), all in the camera's
optical frame ``camera`` (x right, y down, z forward: the pose convention of the whole project):

| topic | type | what |
|---|---|---|
| ``/moped/image/compressed`` | ``sensor_msgs/msg/CompressedImage`` | the frame's JPEG/PNG bytes (raw pixels: PNG) |
| ``/moped/camera_info`` | ``sensor_msgs/msg/CameraInfo`` | the camera (K, D, R, P, image size) |
| ``/tf`` | ``tf2_msgs/msg/TFMessage`` | per object, ``camera`` -> ``MODEL#i`` (i: its index in the frame) |
| ``/moped/detections`` | ``vision_msgs/msg/Detection3DArray`` | per object: class id = model name, score, pose, box |

A Detection3D's result pose is the object's pose (its model's origin, the same as its TF frame and the
``t``/``q`` that ``moped launch --json`` prints); its ``bbox`` is the model's bounding box, its centre and
orientation in the camera frame, its size the box's extent (zero when the model's box is not known). Its
``id`` is the object's TF frame. The score is MOPED's (the summed support of the pose, not a probability).

Types and their RIHS01 hashes come from rosbags' typestore of ROS 2 Jazzy (the same definitions in Humble
for these types); vision_msgs, which rosbags does not ship, is registered from the definitions of the
vision_msgs package of ROS 2 Humble and later (4.x, ``VISION_MSGS``, comments left out: they do not enter
the type hash).
"""
from __future__ import annotations

import functools

import cv2
import numpy as np

from common.detect.camera import Camera
from common.detect.geometry import matrix_to_quaternion, rvec_to_matrix

CAMERA_FRAME = "camera"
IMAGE_TOPIC, CAMERA_INFO_TOPIC = "/moped/image/compressed", "/moped/camera_info"
TF_TOPIC, DETECTIONS_TOPIC = "/tf", "/moped/detections"
IMAGE_TYPE, CAMERA_INFO_TYPE = "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"
TF_TYPE, DETECTIONS_TYPE = "tf2_msgs/msg/TFMessage", "vision_msgs/msg/Detection3DArray"
TOPICS = {IMAGE_TOPIC: IMAGE_TYPE, CAMERA_INFO_TOPIC: CAMERA_INFO_TYPE, TF_TOPIC: TF_TYPE,
          DETECTIONS_TOPIC: DETECTIONS_TYPE}
# The history depth each topic is offered with (KEEP_LAST, RELIABLE, VOLATILE): ROS 2's default of 10,
# and tf2's broadcaster's 100 on /tf.
DEPTHS = {IMAGE_TOPIC: 10, CAMERA_INFO_TOPIC: 10, TF_TOPIC: 100, DETECTIONS_TOPIC: 10}

# vision_msgs 4.x (ROS 2 Humble, Iron, Jazzy, Kilted, Rolling): msg/*.msg of github.com/ros-perception/vision_msgs
VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose":
        "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D":
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox3D bbox\nstring id\n",
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nDetection3D[] detections\n",
}


@functools.cache
def typestore():
    """rosbags' typestore of ROS 2 Jazzy, with vision_msgs registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def type_hash(msgtype: str) -> str:
    """The type's RIHS01 hash (REP-2016), e.g. ``RIHS01_df66...`` for std_msgs/msg/String."""
    return typestore().hash_rihs01(msgtype)


def serialize(message) -> bytes:
    """CDR bytes (little endian, with the 4-byte encapsulation header), as rmw and rosbag2 carry them."""
    return bytes(typestore().serialize_cdr(message, message.__msgtype__))


def _t(name: str):
    return typestore().types[name]


def header(stamp_ns: int, frame_id: str = CAMERA_FRAME):
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    stamp = _t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)
    return _t("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id)


def image_bytes(encoding: str, data: bytes, shape: list) -> tuple[str, bytes]:
    """(format, bytes) of a Frame's pixels for CompressedImage: JPEG and PNG as they are, raw pixels as PNG
    (lossless). ValueError when the raw pixels do not fill their shape."""
    if encoding in ("jpeg", "png"):
        return encoding, bytes(data)
    pixels = np.frombuffer(data, np.uint8)
    if int(np.prod(shape)) != pixels.size:
        raise ValueError(f"raw pixels: {pixels.size} bytes do not fill shape {shape}")
    ok, buf = cv2.imencode(".png", pixels.reshape(shape))
    if not ok:
        raise ValueError(f"raw pixels of shape {shape} cannot be encoded as PNG")
    return "png", buf.tobytes()


def image_size(encoding: str, data: bytes, shape: list) -> tuple[int, int]:
    """(width, height) of a Frame's pixels; (0, 0) when they do not decode."""
    if encoding == "raw" and len(shape) >= 2:
        return int(shape[1]), int(shape[0])
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    return (int(image.shape[1]), int(image.shape[0])) if image is not None else (0, 0)


def compressed_image(encoding: str, data: bytes, shape: list, stamp_ns: int):
    fmt, payload = image_bytes(encoding, data, shape)
    return _t(IMAGE_TYPE)(header=header(stamp_ns), format=fmt, data=np.frombuffer(payload, np.uint8))


def distortion(camera: Camera) -> tuple[str, list[float]]:
    """ROS's distortion_model and D of a camera: plumb_bob (k1 k2 p1 p2 k3, zeros when there are none) or
    rational_polynomial (k1 k2 p1 p2 k3 k4 k5 k6); OpenCV's 12- and 14-coefficient models have no ROS name
    and go out as rational_polynomial with all their coefficients."""
    d = [float(c) for c in camera.dist]
    if len(d) <= 5:
        return "plumb_bob", d + [0.0] * (5 - len(d))
    return "rational_polynomial", d


def camera_info(camera: Camera, stamp_ns: int, width: int = 0, height: int = 0):
    """CameraInfo of the images as they come: K and D of the raw image, R and P = [K' | 0] (K' the pinhole
    model every step after extraction uses: P's intrinsics, for a rectified stream, whose D is zero);
    ``width``/``height`` stand in where the camera does not know its size."""
    model, d = distortion(camera)
    roi = _t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _t(CAMERA_INFO_TYPE)(
        header=header(stamp_ns), height=int(camera.height or height), width=int(camera.width or width),
        distortion_model=model, d=np.array(d, np.float64), k=camera.raw_K.reshape(9).astype(np.float64),
        r=camera.R.reshape(9).astype(np.float64), p=camera.P.reshape(12).astype(np.float64), binning_x=0,
        binning_y=0, roi=roi)


def object_frame(index: int, model: str) -> str:
    """The TF frame of the frame's ``index``-th object (as in the Foxglove views)."""
    return f"{model}#{index}"


def _quaternion(q):
    return _t("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _pose(position, q):
    return _t("geometry_msgs/msg/Pose")(
        position=_t("geometry_msgs/msg/Point")(x=float(position[0]), y=float(position[1]), z=float(position[2])),
        orientation=_quaternion(q))


def _vector(v):
    return _t("geometry_msgs/msg/Vector3")(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def quaternion(rvec) -> np.ndarray:
    """(x, y, z, w), w >= 0: the same as ``moped launch --json`` prints."""
    return matrix_to_quaternion(rvec_to_matrix(np.asarray(rvec, np.float64)))


def transforms(objects: list, stamp_ns: int):
    """TFMessage: ``camera`` -> ``MODEL#i`` for each object (a Detection: model, rvec, tvec)."""
    tf = [_t("geometry_msgs/msg/TransformStamped")(
        header=header(stamp_ns), child_frame_id=object_frame(i, o.model),
        transform=_t("geometry_msgs/msg/Transform")(translation=_vector(o.tvec),
                                                    rotation=_quaternion(quaternion(o.rvec))))
        for i, o in enumerate(objects)]
    return _t(TF_TYPE)(transforms=tf)


def model_boxes(models) -> dict[str, np.ndarray]:
    """Model name -> its bounding box (2, 3): min and max corner, in the model's frame."""
    return {m.name: np.asarray(m.bbox, np.float64).reshape(2, 3) for m in models}


def detections(objects: list, boxes: dict[str, np.ndarray], stamp_ns: int):
    """Detection3DArray of a frame's objects (Detection); ``boxes`` gives each model's box."""
    out = []
    for i, o in enumerate(objects):
        q = quaternion(o.rvec)
        R, t = rvec_to_matrix(np.asarray(o.rvec, np.float64)), np.asarray(o.tvec, np.float64).reshape(3)
        box = boxes.get(o.model)
        lo, hi = (box[0], box[1]) if box is not None else (np.zeros(3), np.zeros(3))
        hypothesis = _t("vision_msgs/msg/ObjectHypothesisWithPose")(
            hypothesis=_t("vision_msgs/msg/ObjectHypothesis")(class_id=o.model, score=float(o.score)),
            pose=_t("geometry_msgs/msg/PoseWithCovariance")(pose=_pose(t, q), covariance=np.zeros(36, np.float64)))
        bbox = _t("vision_msgs/msg/BoundingBox3D")(center=_pose(R @ ((lo + hi) / 2) + t, q), size=_vector(hi - lo))
        out.append(_t("vision_msgs/msg/Detection3D")(header=header(stamp_ns), results=[hypothesis], bbox=bbox,
                                                       id=object_frame(i, o.model)))
    return _t(DETECTIONS_TYPE)(header=header(stamp_ns), detections=out)


def capture_ns(message, fallback_ns: int) -> int:
    """A message's frame capture time: the source's stamp (its in-time), else ``fallback_ns``."""
    stamp = getattr(message, "stamps", {}).get("source")
    if isinstance(stamp, list) and len(stamp) == 2 and isinstance(stamp[0], (int, float)):
        return int(round(stamp[0] * 1e9))
    return fallback_ns
