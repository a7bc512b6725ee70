"""Stage 3, clustering: MatchesMsg -> the coarse pass's plan and work, spread over the coarse workers."""
import dataclasses
import time

from common.detect.clustering import cluster_matches
from common.wire.messages import MatchesMsg, stamp
from stages.node import Node, NodeSpec, WorkerPool, stage_main


def run(spec: NodeSpec) -> None:
    node, config, camera = Node(spec), spec.detector_config(), spec.camera_model()
    pool = WorkerPool(node, "coarse")
    node.subscribe(node.topics.matches, MatchesMsg)
    node.announce()
    for topic, msg in node:
        with node.handling(topic, msg):
            start = time.time()
            t0 = time.perf_counter()
            clusters = cluster_matches(msg.matches, config.clustering)
            ms = (time.perf_counter() - t0) * 1000
            pool.dispatch(msg.frame_id, clusters, camera.K, dataclasses.asdict(config.coarse), config.seed, 0,
                          {**msg.timings_ms, "cluster": ms}, stamp(msg.stamps, "cluster", start),
                          {**msg.by, "clustering": spec.node})


if __name__ == "__main__":
    stage_main(run)
