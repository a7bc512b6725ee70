"""Stage 7, pose filtering and verification: the fine hypotheses of a frame, with its matches and features
-> Detections. The stage also reads every frame the source sends (``frames/*``) and keeps the latest
``FRAMES_KEPT``: a hypothesis whose plane is two-fold ambiguous is decided on the frame's pixels
(``detect.appearance``), decoded only then; a frame no longer kept drops such a hypothesis, as a model
without a face does."""
import collections
import time

from common.detect.features import ImageError, to_gray
from common.wire.messages import Detections, Frame, frame_image, stamp
from common.detect.pipeline import final_objects
from stages.node import Node, NodeSpec, PassCollector, log, stage_main

FRAMES_KEPT = 16  # four times the frames the source keeps in flight by default (its queue_size, 4)


def run(spec: NodeSpec) -> None:
    config, camera = spec.detector_config(), spec.camera_model()
    db = spec.model_database()
    corners = [m.bbox_corners() for m in db.models]
    node = Node(spec)
    frames: collections.OrderedDict[int, Frame] = collections.OrderedDict()
    node.subscribe(node.topics.frames("*"), Frame)
    collector = PassCollector(node, "fine")
    node.announce()
    for topic, msg in node:
        with node.handling(topic, msg):
            if isinstance(msg, Frame):
                frames[msg.frame_id] = msg
                while len(frames) > FRAMES_KEPT:
                    frames.popitem(last=False)
                continue
            state = collector.add(msg)
            if state is None:
                continue
            start, plan, matches = time.time(), state["plan"], state["matches"].matches
            fine_ms, t0 = collector.pass_ms(state, start), time.perf_counter()
            hypotheses, frame = collector.hypotheses(state), frames.pop(msg.frame_id, None)
            gray = None
            if frame is not None and any(len(h.mirror) for h in hypotheses):
                try:
                    gray = to_gray(frame_image(frame, config.extraction.max_pixels))
                except (ImageError, ValueError) as exc:
                    log(spec.node, f"frame {frame.frame_id}: {exc}")
            objects = final_objects(db, state["matches"].features, matches, hypotheses, camera, config, corners,
                                    gray)
            ms = (time.perf_counter() - t0) * 1000
            node.put(node.topics.detections, Detections(
                msg.frame_id, state["matches"].name, objects,
                {**plan.timings_ms, "fine": fine_ms, "filter": ms}, stamp(plan.stamps, "filter", start),
                {**plan.by, "fine": collector.workers(state), "filtering": spec.node}))


if __name__ == "__main__":
    stage_main(run)
