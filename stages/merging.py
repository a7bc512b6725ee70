"""Stage 5, cluster merging: the coarse hypotheses of a frame -> the fine pass's plan and work."""
import dataclasses
import time

from common.detect.merging import merge_clusters
from common.wire.messages import stamp
from stages.node import Node, NodeSpec, PassCollector, WorkerPool, stage_main


def run(spec: NodeSpec) -> None:
    node, config, camera = Node(spec), spec.detector_config(), spec.camera_model()
    pool, collector = WorkerPool(node, "fine"), PassCollector(node, "coarse")
    node.announce()
    for topic, msg in node:
        with node.handling(topic, msg):
            state = collector.add(msg)
            if state is None:
                continue
            start, plan = time.time(), state["plan"]
            coarse_ms, t0 = collector.pass_ms(state, start), time.perf_counter()
            merged = merge_clusters(state["matches"].matches, collector.hypotheses(state), camera.K, config.merge)
            ms = (time.perf_counter() - t0) * 1000
            pool.dispatch(msg.frame_id, merged, camera.K, dataclasses.asdict(config.fine), config.seed, 1,
                          {**plan.timings_ms, "coarse": coarse_ms, "merge": ms}, stamp(plan.stamps, "merge", start),
                          {**plan.by, "coarse": collector.workers(state), "merging": spec.node})


if __name__ == "__main__":
    stage_main(run)
