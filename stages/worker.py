"""Stages 4 and 6, coarse and fine detection: a RANSAC + LM worker. Work -> Hypotheses.

A worker serves the passes named in ``options.passes`` (``coarse``, ``fine`` or both, as ``moped worker``
attaches), announcing one liveliness token per pass; the schedulers send it work from their next frame on.
Work whose parameters are out of bounds (``check_work``) is refused in one line, and work still running at
its deadline is given up (the scheduler has given it to another worker by then): a forged or absurd
message cannot hold a worker.
"""
import time

import numpy as np

from common.detect.config import ConfigError, RansacConfig
from common.wire.messages import Hypotheses, Work, stamp
from common.detect.pose import DeadlineExceeded, estimate_cluster_poses
from stages.node import Node, NodeSpec, log, stage_main

MAX_DEADLINE_S = 3600.0


def check_work(work: Work) -> RansacConfig:
    """The pass's RANSAC configuration, once every parameter the message brings is in bounds; ValueError
    (one line) otherwise."""
    try:
        config = RansacConfig(**work.ransac)
    except TypeError as exc:
        raise ValueError(f"ransac parameters: {exc}") from None
    except ConfigError as exc:
        raise ValueError(str(exc)) from None
    K = work.K
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"camera matrix K of shape {K.shape} is not a finite 3x3 with positive focal lengths")
    if not 0 < work.deadline_s <= MAX_DEADLINE_S:
        raise ValueError(f"deadline_s={work.deadline_s!r} is outside (0, {MAX_DEADLINE_S:g}]")
    for c in work.clusters:
        n = len(c.idx)
        if c.idx.ndim != 1 or c.xy.shape != (n, 2) or c.xyz.shape != (n, 3) \
                or not (np.all(np.isfinite(c.xy)) and np.all(np.isfinite(c.xyz))):
            raise ValueError(f"cluster {c.id}: idx {c.idx.shape}, xy {c.xy.shape}, xyz {c.xyz.shape} are not "
                             f"n, (n, 2), (n, 3) finite")
        if c.prior.shape not in ((0, 6), (1, 6)) or not np.all(np.isfinite(c.prior)):
            raise ValueError(f"cluster {c.id}: prior pose {c.prior.shape} is not (0, 6) or a finite (1, 6)")
    return config


def run(spec: NodeSpec) -> None:
    node = Node(spec)
    worker = spec.options.get("worker_id", spec.node)
    passes = spec.options.get("passes", [spec.stage])
    for pass_name in passes:
        node.subscribe(node.topics.work(pass_name, worker), Work)
    node.announce()
    for pass_name in passes:  # announce only once subscribed, so no work is sent before we listen
        node.announce(node.topics.worker_alive(pass_name, worker))
    for topic, work in node:
        with node.handling(topic, work):
            start = time.time()
            try:
                config = check_work(work)
            except ValueError as exc:
                log(spec.node, f"topic {topic}: refused work for frame {work.frame_id}: {exc}")
                continue
            stop_at = time.monotonic() + work.deadline_s
            results = []
            try:
                for c in work.clusters:
                    results.append(estimate_cluster_poses(c, work.K, config, work.seed, work.pass_index, stop_at))
                    if time.monotonic() > stop_at and len(results) < len(work.clusters):
                        raise DeadlineExceeded(f"{len(results)} of {len(work.clusters)} clusters done")
            except DeadlineExceeded as exc:
                log(spec.node, f"frame {work.frame_id}: gave its {work.pass_name} work up at the "
                               f"{work.deadline_s:g} s deadline ({exc}); the scheduler has reassigned it")
                continue
            node.put(node.topics.hypotheses(work.pass_name),
                     Hypotheses(work.frame_id, work.pass_name, worker, [c.id for c in work.clusters], results,
                                stamp(work.stamps, f"{work.pass_name}:{worker}", start)))


if __name__ == "__main__":
    stage_main(run)
