"""An example node of your own: per frame, the detected object nearest to the camera (what a robot arm
would pick up first).

Reads ``detections`` (wire it to ``filtering/detections``) and publishes on its output ``nearest`` one map
per frame: ``{"frame_id", "image", "model", "distance"}``, the distance being the norm of the object's
translation in metres (``model`` and ``distance`` are None when nothing within reach was found).
``--max-distance M`` leaves out objects farther than M metres. In dataflow.yaml::

    - id: nearest
      path: stages/examples/nearest_object.py
      args: --max-distance 2.0
      inputs: {detections: filtering/detections}
      outputs: [nearest]
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from common.wire.messages import Detections
from stages.user_node import Node


def nearest(detections: Detections, max_distance: float = math.inf) -> dict:
    """The frame's nearest object within ``max_distance`` metres (the first of equals)."""
    best = None
    for obj in detections.objects:
        distance = float(np.linalg.norm(obj.tvec))
        if distance <= max_distance and (best is None or distance < best[1]):
            best = (obj.model, distance)
    model, distance = best if best else (None, None)
    return {"frame_id": detections.frame_id, "image": detections.name, "model": model, "distance": distance}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-distance", type=float, default=math.inf, metavar="M")
    args = parser.parse_args()
    node = Node()
    for event in node:
        if event.type == "INPUT" and isinstance(event.value, Detections):
            node.send_output("nearest", nearest(event.value, args.max_distance), event.value.frame_id)


if __name__ == "__main__":
    main()
