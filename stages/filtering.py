"""Stage 7, pose filtering and verification: the fine hypotheses of a frame, with its matches and features
-> Detections."""
import time

from common.wire.messages import Detections, stamp
from common.detect.pipeline import final_objects
from stages.node import Node, NodeSpec, PassCollector, stage_main


def run(spec: NodeSpec) -> None:
    config, camera = spec.detector_config(), spec.camera_model()
    db = spec.model_database()
    corners = [m.bbox_corners() for m in db.models]
    node = Node(spec)
    collector = PassCollector(node, "fine")
    node.announce()
    for topic, msg in node:
        with node.handling(topic, msg):
            state = collector.add(msg)
            if state is None:
                continue
            start, plan, matches = time.time(), state["plan"], state["matches"].matches
            fine_ms, t0 = collector.pass_ms(state, start), time.perf_counter()
            objects = final_objects(db, state["matches"].features, matches, collector.hypotheses(state), camera.K,
                                    config, corners)
            ms = (time.perf_counter() - t0) * 1000
            node.put(node.topics.detections, Detections(
                msg.frame_id, state["matches"].name, objects,
                {**plan.timings_ms, "fine": fine_ms, "filter": ms}, stamp(plan.stamps, "filter", start),
                {**plan.by, "fine": collector.workers(state), "filtering": spec.node}))


if __name__ == "__main__":
    stage_main(run)
