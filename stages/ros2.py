"""The ROS 2 stage (``moped launch --ros2 [DOMAIN]``): the graph's frames and detections published on zenoh as
rmw_zenoh publishes them (common.wire.rmw_zenoh), as the four topics of common.recording.ros2, so that a ROS 2 node on
rmw_zenoh (connected to the same router: ``moped launch --connect`` an rmw_zenohd) subscribes with no bridge.

It appears to ROS 2 as the node ``/moped`` with four publishers. Each frame's image and camera info go out
when the frame enters the graph, its TF and detections when they are done, all stamped with the frame's
capture time. It only watches: its inbox drops its oldest messages when it falls behind (never blocking the
graph), and its publishers drop what a slow ROS 2 subscriber cannot take. A frame sent twice (after a stage
restart) is published once. On SIGTERM it publishes what it holds before it leaves.
"""
from __future__ import annotations

import collections
import time

from common.wire import rmw_zenoh

from common.recording import ros2
from common.wire.messages import Detections, Frame, MessageError
from stages.node import Node, NodeSpec, log, stage_main

NODE_NAME = "moped"
REMEMBERED = 1024  # frame ids remembered, to publish a frame sent twice only once
LINGER_S = 0.3  # after the last put, before the session closes (a put right before a close can be lost)


class _Seen:
    """The last ``size`` ids seen."""

    def __init__(self, size: int = REMEMBERED):
        self._order: collections.deque = collections.deque(maxlen=size)
        self._ids: set = set()

    def first(self, frame_id: int) -> bool:
        """True the first time ``frame_id`` is seen (within the last ``size``)."""
        if frame_id in self._ids:
            return False
        if len(self._order) == self._order.maxlen:
            self._ids.discard(self._order[0])
        self._order.append(frame_id)
        self._ids.add(frame_id)
        return True


def _boxes(spec: NodeSpec) -> dict:
    if not spec.models:
        return {}
    from common.models.database import ModelError, load_database
    try:
        db, _ = load_database(spec.models)
    except ModelError as exc:
        log(spec.node, f"no model boxes ({exc}): the detections' boxes have size zero")
        return {}
    return ros2.model_boxes(db.models)


def run(spec: NodeSpec) -> None:
    domain = int(spec.options.get("domain", 0))
    node = Node(spec)
    camera = spec.camera_model() if spec.camera else None
    boxes = _boxes(spec)
    ros = rmw_zenoh.Node(node.session, domain, NODE_NAME)
    publishers = {topic: ros.publisher(topic, msgtype, ros2.type_hash(msgtype), ros2.DEPTHS[topic])
                  for topic, msgtype in ros2.TOPICS.items()}
    frames, results = _Seen(), _Seen()
    size = [0, 0]

    def publish(topic: str, message) -> None:
        publishers[topic].publish(ros2.serialize(message))

    def on_message(topic: str, msg) -> None:
        if isinstance(msg, Frame):
            if not frames.first(msg.frame_id):
                return
            stamp = ros2.capture_ns(msg, time.time_ns())
            publish(ros2.IMAGE_TOPIC, ros2.compressed_image(msg.encoding, msg.data, msg.shape, stamp))
            if camera is not None:
                if not (camera.width and camera.height) and size == [0, 0]:
                    size[:] = ros2.image_size(msg.encoding, msg.data, msg.shape)
                publish(ros2.CAMERA_INFO_TOPIC, ros2.camera_info(camera, stamp, *size))
        elif isinstance(msg, Detections):
            if not results.first(msg.frame_id):
                return
            stamp = ros2.capture_ns(msg, time.time_ns())
            publish(ros2.TF_TOPIC, ros2.transforms(msg.objects, stamp))
            publish(ros2.DETECTIONS_TOPIC, ros2.detections(msg.objects, boxes, stamp))

    def handle(item) -> None:
        topic, data, expect = item
        try:
            on_message(topic, node.decode(data, topic, expect))
        except MessageError as exc:
            log(spec.node, f"dropped a message: {exc}")
        except Exception as exc:  # one bad frame must not end the stage
            log(spec.node, f"topic {topic}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")

    node.subscribe(node.topics.frames("*"), Frame)
    node.subscribe(node.topics.detections, Detections)
    node.announce()
    log(spec.node, f"publishing {', '.join(ros2.TOPICS)} as ROS 2 node /{NODE_NAME} (rmw_zenoh, domain {domain})")
    try:
        while node.running:
            item = node.inbox.get(timeout=0.2)
            if item is not None:
                handle(item)
        while (item := node.inbox.get(timeout=0)) is not None:  # stopped: publish what is held
            handle(item)
        time.sleep(LINGER_S)
    finally:
        ros.close()
        node.close()


if __name__ == "__main__":
    stage_main(run)
