"""Stage 1, feature extraction: Frame -> FeaturesMsg (SIFT). Each process reads ``frames/<its id>`` (the
source sends it frames while its token is live) and sends the features to the matching process the frame
names. Launched with the graph (``replicas``) or attached at run time (``moped worker --stage extraction``)."""
import time

from common.detect.features import ImageError, check_pixels, decode_image, extract_features, to_gray
from common.wire.messages import FeaturesMsg, Frame, FrameDropped, stamp
from stages.node import Node, NodeSpec, log, stage_main

import numpy as np


def frame_image(frame: Frame, max_pixels: int) -> np.ndarray:
    """The decoded pixels of a Frame message; ImageError for one that is unusable or over ``max_pixels``."""
    if frame.encoding == "raw":
        shape = frame.shape
        if len(shape) not in (2, 3) or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0
                                                for s in shape):
            raise ImageError(f"{frame.name}: raw image shape {shape} is not (height, width[, channels]) "
                             f"of positive integers")
        check_pixels(shape[1], shape[0], frame.name, max_pixels)
        if frame.dtype != "uint8":
            raise ImageError(f"{frame.name}: raw pixels of {frame.dtype}, expected uint8")
        if len(frame.data) != int(np.prod(shape, dtype=np.int64)):
            raise ImageError(f"{frame.name}: {len(frame.data)} bytes of raw pixels do not fill shape {shape}")
        return np.frombuffer(frame.data, dtype=np.uint8).reshape(shape)
    return decode_image(frame.data, frame.name, max_pixels)


def run(spec: NodeSpec) -> None:
    node, config, camera = Node(spec), spec.detector_config(), spec.camera_model()
    process = spec.options.get("worker_id", spec.node)
    node.subscribe(node.topics.frames(process), Frame)
    # subscribed: frames may come. The stage token last: the launcher, which waits for it, starts the source
    # only when the source will see this process among the live ones
    node.announce(node.topics.worker_alive("extraction", process))
    node.announce()
    for topic, frame in node:
        with node.handling(topic, frame):
            start = time.time()
            t0 = time.perf_counter()
            try:
                gray = to_gray(frame_image(frame, config.extraction.max_pixels))
            except (ImageError, ValueError) as exc:
                reason = str(exc) if str(exc).startswith(f"{frame.name}:") else f"{frame.name}: {exc}"
                log(spec.node, f"frame {frame.frame_id}: {reason}")
                node.put(node.topics.dropped, FrameDropped(frame.frame_id, frame.name, "extraction", reason))
                continue
            if not frame.matcher:
                raise ValueError(f"frame {frame.frame_id} names no matching process")
            features = extract_features(gray, config.extraction, camera)
            ms = (time.perf_counter() - t0) * 1000
            node.put(node.topics.features(frame.matcher),
                     FeaturesMsg(frame.frame_id, frame.name, features, {"extract": ms},
                                 stamp(frame.stamps, "extract", start), {"extraction": process}))


if __name__ == "__main__":
    stage_main(run)
