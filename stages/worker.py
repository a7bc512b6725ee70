"""Stages 4 and 6, coarse and fine detection: a RANSAC + LM worker. Work -> Hypotheses.

A worker serves the passes named in ``options.passes`` (``coarse``, ``fine`` or both, as ``moped worker``
attaches), announcing one liveliness token per pass; the schedulers send it work from their next frame on.
"""
import time

from common.clustering import Cluster
from common.config import RansacConfig
from common.messages import HypothesisData, Hypotheses, Work, stamp
from common.pose import estimate_cluster_poses
from stages.node import Node, NodeSpec, stage_main


def run(spec: NodeSpec) -> None:
    node = Node(spec)
    worker = spec.options.get("worker_id", spec.node)
    passes = spec.options.get("passes", [spec.stage])
    for pass_name in passes:
        node.subscribe(node.topics.work(pass_name, worker), Work)
    node.announce()

    def on_work(topic: str, work: Work) -> None:
        start = time.time()
        t0 = time.perf_counter()
        config = RansacConfig(**work.ransac)
        results = []
        for c in work.clusters:
            hyps = estimate_cluster_poses(Cluster(c.id, c.model, c.idx, c.xy, c.xyz), work.K, config, work.seed,
                                          work.pass_index)
            results.append([HypothesisData(h.model, h.rvec, h.tvec, h.support) for h in hyps])
        ms = (time.perf_counter() - t0) * 1000
        node.put(node.topics.hypotheses(work.pass_name),
                 Hypotheses(work.frame_id, work.pass_name, worker, [c.id for c in work.clusters], results, ms,
                            stamp(work.stamps, f"{work.pass_name}:{worker}", start)))

    for pass_name in passes:  # announce only once subscribed, so no work is sent before we listen
        node.announce(node.topics.worker_alive(pass_name, worker))
    node.run(on_work)


if __name__ == "__main__":
    stage_main(run)
