"""The result sink: Detections -> stdout in frame order, as ``moped detect`` prints them; ends when the
source's EndOfStream says every frame is accounted for (detected or dropped).

Each frame is printed once (a frame sent again after a stage restart may come twice); after printing, the
sink says how far it got (SinkProgress), so that a restarted sink resumes there (``options.resume_next``).
Results waiting for an earlier frame are held within bounds (``HeldResults``). An end of stream is taken
only from the source: it must carry the secret the launcher gave both (``options.end_token``) and must not
contradict the frames already printed; anything else is named in one line and ignored.
"""
from __future__ import annotations

import sys
import time

from common.wire.messages import Detections, EndOfStream, FrameDropped, SinkProgress
from stages.node import HeldResults, Node, NodeSpec, log, stage_main


def run(spec: NodeSpec) -> None:
    from common.detect.pipeline import format_result
    node = Node(spec)
    as_json = bool(spec.options.get("json"))
    end_token = spec.options.get("end_token", "")
    node.subscribe(node.topics.detections, Detections)
    node.subscribe(node.topics.dropped, FrameDropped)
    node.subscribe(node.topics.end, EndOfStream)
    node.announce()
    ready = HeldResults()
    next_frame, total = int(spec.options.get("resume_next", 0)), None

    def hold(frame_id: int, item, size: int, base: int) -> None:
        refused = ready.add(frame_id, item, size, base)
        if refused and base <= frame_id < base + ready.horizon:  # full: the frame is lost, say so
            ready.add(frame_id, FrameDropped(frame_id, getattr(item, "name", ""), "sink", refused), 0, base)
        elif refused:
            log(spec.node, f"ignored a result: {refused}")

    for topic, msg in node:
        with node.handling(topic, msg):
            start = next_frame
            if isinstance(msg, EndOfStream):
                if end_token and msg.token != end_token:
                    log(spec.node, f"ignored an end of stream at {msg.frames} frames: not the source's")
                    continue
                if msg.frames < next_frame:
                    log(spec.node, f"ignored an end of stream at {msg.frames} frames: {next_frame} are printed")
                    continue
                total = msg.frames
                for frame_id in msg.dropped:
                    hold(frame_id, FrameDropped(frame_id, "", "source", "graph busy"), 0, next_frame)
            elif msg.frame_id >= start:
                hold(msg.frame_id, msg, 256 + len(msg.name) + 256 * len(getattr(msg, "objects", ())),  # about its size
                     next_frame)
            while next_frame in ready:
                out = ready.pop(next_frame)
                if isinstance(out, Detections):
                    latency = (time.time() - out.stamps["source"][0]) * 1000 if "source" in out.stamps else 0.0
                    print(format_result(out.name, out.objects, out.timings_ms, latency, as_json, out.by), flush=True)
                else:
                    named = f" ({out.name})" if out.name else ""
                    log(spec.node, f"frame {out.frame_id}{named} dropped by {out.stage}: {out.reason}")
                next_frame += 1
            if next_frame > start:
                node.put(node.topics.printed, SinkProgress(next_frame))
            if total is not None and next_frame >= total:
                node.stop()
    sys.stdout.flush()


if __name__ == "__main__":
    stage_main(run)
