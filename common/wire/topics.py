"""Topic names of the dataflow, under one configurable prefix (default ``moped/``).

| topic | carries | from -> to |
|---|---|---|
| ``input/frames`` | Frame (image bytes) | outside the graph (``moped replay``, a user's publisher) -> source |
| ``frames/<id>`` | Frame, naming its matching process | source -> extraction process ``id`` (least outstanding); filtering reads them all |
| ``features/<id>`` | Features | extraction -> matching process ``id`` (the one the frame names) |
| ``matches`` | Matches | matching -> clustering, merging, filtering |
| ``plan/<pass>`` | Plan (cluster ids, sizes, assignment) | clustering (pass coarse) / merging (fine) -> merging / filtering |
| ``work/<pass>/<worker>`` | Work (clusters with their points) | scheduler -> one worker |
| ``hypotheses/<pass>`` | Hypotheses | workers -> merging (coarse) / filtering (fine) |
| ``detections`` | Detections | filtering -> sink |
| ``nodes/<id>/<output>`` | UserData or a message of the graph | a node of the user's own -> its readers |
| ``control/end`` | EndOfStream | source -> sink |
| ``control/dropped`` | FrameDropped (frame id, stage, reason) | any stage -> source, sink |
| ``control/restarted`` | StageRestarted (node, exit reason) | launcher -> source |
| ``control/printed`` | SinkProgress (next frame to print) | sink -> launcher |
| ``graph`` | GraphInfo (run id, database hash and archive, config, camera, deadlines), a queryable | launcher -> processes joining |
| ``graph/blob/<sha256>``, ``graph/blob/<sha256>/<i>`` | a blob's size and chunk count, its chunk i (stages.serving), a queryable | launcher -> processes joining |
| ``alive/<run>/<node>``, ``alive/<run>/worker/<stage>/<id>`` | liveliness tokens | every process; the scalable |
| | | stages' (extraction, matching, coarse, fine) say who gets work |

Liveliness tokens carry the graph's run id in their key, so that a process of another graph (an orphan of a
killed launcher, a worker attached to an earlier graph on the same endpoint) is never counted as live.
"""
from __future__ import annotations

from dataclasses import dataclass

SCALABLE = ("extraction", "matching", "coarse", "fine")  # the stages whose processes attach and leave at run time


@dataclass(frozen=True)
class Topics:
    prefix: str = "moped/"
    run: str = ""

    def _k(self, *parts: object) -> str:
        return self.prefix.rstrip("/") + "/" + "/".join(str(p) for p in parts if p != "")

    @property
    def ingress(self) -> str:
        return self._k("input", "frames")

    def frames(self, extractor: str) -> str:
        return self._k("frames", extractor)

    def features(self, matcher: str) -> str:
        return self._k("features", matcher)

    @property
    def matches(self) -> str:
        return self._k("matches")

    def plan(self, pass_name: str) -> str:
        return self._k("plan", pass_name)

    def work(self, pass_name: str, worker: str) -> str:
        return self._k("work", pass_name, worker)

    def hypotheses(self, pass_name: str) -> str:
        return self._k("hypotheses", pass_name)

    @property
    def detections(self) -> str:
        return self._k("detections")

    @property
    def end(self) -> str:
        return self._k("control", "end")

    @property
    def dropped(self) -> str:
        return self._k("control", "dropped")

    @property
    def restarted(self) -> str:
        return self._k("control", "restarted")

    @property
    def printed(self) -> str:
        return self._k("control", "printed")

    @property
    def graph(self) -> str:
        return self._k("graph")

    def blob(self, sha: str) -> str:
        return self._k("graph", "blob", sha)

    def blob_chunk(self, sha: str, index: int) -> str:
        return self._k("graph", "blob", sha, index)

    @property
    def blobs(self) -> str:
        return self._k("graph", "blob", "**")

    def alive(self, node: str) -> str:
        return self._k("alive", self.run, node)

    def worker_alive(self, stage: str, worker: str) -> str:
        return self._k("alive", self.run, "worker", stage, worker)

    def workers_alive(self, stage: str) -> str:
        return self._k("alive", self.run, "worker", stage, "*")

    def node_output(self, node: str, output: str) -> str:
        """Output ``output`` of a node of the user's own (launcher.dataflow, stages.user_node)."""
        return self._k("nodes", node, output)

    @property
    def everything(self) -> str:
        return self._k("**")

    def all_alive(self) -> str:
        return self._k("alive", self.run, "**")
