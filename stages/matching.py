"""Stage 2, matching: FeaturesMsg -> MatchesMsg against the model database. Each process reads
``features/<its id>`` (the features of the frames the source named it for, while its token is live).
Launched with the graph (``replicas``) or attached at run time (``moped worker --stage matching``)."""
import time

from common.detect.matching import MatchIndex, match_features
from common.wire.messages import FeaturesMsg, MatchesMsg, stamp
from stages.node import Node, NodeSpec, stage_main


def run(spec: NodeSpec) -> None:
    # A stage the launcher started checks its database before it connects; one attached from outside (no
    # models) connects first and takes its database and configuration from the graph (stages.serving).
    node = None if spec.models else Node(spec)
    db = spec.model_database(node.session if node else None)
    config = spec.detector_config()
    index = MatchIndex(db, config.matching)
    node = node or Node(spec)
    process = spec.options.get("worker_id", spec.node)
    node.subscribe(node.topics.features(process), FeaturesMsg)
    # subscribed: features may come. The stage token last: the launcher, which waits for it, starts the source
    # only when the source will see this process among the live ones
    node.announce(node.topics.worker_alive("matching", process))
    node.announce()
    for topic, msg in node:
        with node.handling(topic, msg):
            start = time.time()
            t0 = time.perf_counter()
            matches = match_features(msg.features, index)
            ms = (time.perf_counter() - t0) * 1000
            node.put(node.topics.matches, MatchesMsg(msg.frame_id, msg.name, matches, msg.features,
                                                     {**msg.timings_ms, "match": ms},
                                                     stamp(msg.stamps, "match", start), {**msg.by, "matching": process}))


if __name__ == "__main__":
    stage_main(run)
