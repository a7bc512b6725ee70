"""Stage 2, matching: FeaturesMsg -> MatchesMsg against the model database. Each process reads
``features/<its id>`` (the features of the frames the source named it for, while its token is live).
Launched with the graph (``replicas``) or attached at run time (``moped worker --stage matching``)."""
import time

from common.features import Features
from common.matching import MatchIndex, match_features
from common.messages import FeaturesMsg, MatchesMsg, stamp
from stages.node import Node, NodeSpec, stage_main


def run(spec: NodeSpec) -> None:
    node = Node(spec)  # first: a process attached from outside takes its config and database from the graph
    config = spec.detector_config()
    db = spec.model_database(node.session)
    index = MatchIndex(db, config.matching)
    process = spec.options.get("worker_id", spec.node)
    node.subscribe(node.topics.features(process), FeaturesMsg)
    node.announce()

    def on_features(topic: str, msg: FeaturesMsg) -> None:
        start = time.time()
        t0 = time.perf_counter()
        m = match_features(Features(msg.xy, msg.descriptors), index)
        ms = (time.perf_counter() - t0) * 1000
        node.put(node.topics.matches, MatchesMsg(msg.frame_id, msg.name, m.query, m.row, m.model, m.xy, m.xyz,
                                                 {**msg.timings_ms, "match": ms}, stamp(msg.stamps, "match", start),
                                                 {**msg.by, "matching": process}))

    node.announce(node.topics.worker_alive("matching", process))  # subscribed: features may come
    node.run(on_features)


if __name__ == "__main__":
    stage_main(run)
