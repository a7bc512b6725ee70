"""Stage 1, feature extraction: Frame -> FeaturesMsg (SIFT). Each process reads ``frames/<its id>`` (the
source sends it frames while its token is live) and sends the features to the matching process the frame
names. Launched with the graph (``replicas``) or attached at run time (``moped worker --stage extraction``)."""
import time

from common.detect.features import ImageError, extract_features, to_gray
from common.wire.messages import FeaturesMsg, Frame, FrameDropped, frame_image, stamp
from stages.node import Node, NodeSpec, log, stage_main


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
