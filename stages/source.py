"""The frame source: images, a video file or a camera (or, with ``external``, frames published on
``input/frames``) -> Frame messages, each to the least loaded extraction and matching processes. At most
``queue_size`` frames are in flight. File inputs wait for the graph (nothing dropped); a live input (a
camera, or files paced with ``live_fps``) keeps only the newest frame waiting and reports each older one
dropped. The source ends (EndOfStream) once every frame it produced has a result or is dropped."""
from __future__ import annotations

import collections
import glob
import os
import queue
import threading
import time
from pathlib import Path

import cv2

from common.detect.features import ImageError, check_image_file, quietly, read_image_file
from common.wire.messages import EndOfStream, Frame, FrameDropped, MatchesMsg, MessageError, StageRestarted, decode
from stages.node import LiveSet, Node, NodeSpec, log, stage_main

IMAGE_SUFFIXES = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}
EXTERNAL = "external"  # no source process: frames come from outside the graph (``moped replay``)


class SourceError(ValueError):
    """A --source SPEC that names nothing usable."""


def parse_source(spec: str) -> tuple[str, str]:
    if spec == EXTERNAL:
        return EXTERNAL, ""
    kind, sep, arg = spec.partition(":")
    if not sep or kind not in ("images", "video", "camera", "mcap") or not arg:
        raise SourceError(f"--source '{spec}': expected images:DIR_OR_GLOB, video:FILE, camera:INDEX, mcap:FILE "
                          f"or {EXTERNAL}")
    return kind, arg


def mcap_frames(path: str):
    """The Frame messages of a recording, in recorded order."""
    from common.recording.mcap_file import MSGPACK, RecordingError, RecordingReader
    try:
        for rec in RecordingReader(path):
            if rec.encoding == MSGPACK and rec.schema == "moped/Frame":
                yield decode(rec.data, rec.topic, Frame)
    except RecordingError as exc:
        raise SourceError(f"--source mcap: {exc}") from None
    except MessageError as exc:
        raise SourceError(f"--source mcap: recording {path}: {exc}") from None


def check_source(spec: str) -> None:
    """SourceError (one line) for a --source that is malformed, whose images are missing or unreadable, whose
    video does not open, or whose recording is unreadable or frameless: refused before the graph starts."""
    kind, arg = parse_source(spec)
    if kind == "images":
        image_files(arg)
    if kind == "video":
        if not Path(arg).is_file():
            raise SourceError(f"--source video:{arg}: no such file")
        capture, said = quietly(cv2.VideoCapture, arg)
        opened = capture.isOpened()
        capture.release()
        if not opened:
            raise SourceError(f"--source video:{arg}: cannot open as a video" + (f" ({said})" if said else ""))
    if kind == "mcap" and sum(1 for _ in mcap_frames(arg)) == 0:  # read to the end: a corrupt chunk fails here
        raise SourceError(f"--source mcap: recording {arg}: no moped/Frame messages")


def image_files(arg: str) -> list[str]:
    """The images ``--source images:ARG`` names: a folder's, one file, or a glob's matches (a name that exists
    is taken as is: ``shot[1].jpg`` is a file, not a pattern). SourceError when there are none or one is
    not a regular file of at most MAX_IMAGE_BYTES (``check_image_file``)."""
    path = Path(arg)
    if path.is_dir():
        files = sorted(str(p) for p in path.iterdir() if p.is_file())
    else:
        files = [arg] if path.exists() else sorted(glob.glob(arg))
    files = [f for f in files if Path(f).suffix.lower() in IMAGE_SUFFIXES]
    if not files:
        raise SourceError(f"--source images:{arg}: no .jpg/.jpeg/.png files")
    for f in files:
        try:
            check_image_file(os.stat(f), f)
        except OSError as exc:
            raise SourceError(f"--source images:{arg}: {f}: {exc.strerror or exc}") from None
        except ImageError as exc:
            raise SourceError(f"--source images:{arg}: {exc}") from None
    return files


def frames(spec: str):
    """(name, encoding, data, shape) of each input frame; images travel as their file's bytes. An image file
    that cannot be read any more (gone or changed since the launch checked it) comes as encoding None, its
    one-line reason as data."""
    kind, arg = parse_source(spec)
    if kind == "images":
        for f in image_files(arg):
            try:
                yield f, IMAGE_SUFFIXES[Path(f).suffix.lower()], read_image_file(f), []
            except ImageError as exc:
                yield f, None, str(exc), []
        return
    if kind == "mcap":
        for frame in mcap_frames(arg):
            yield frame.name, frame.encoding, frame.data, frame.shape
        return
    capture = cv2.VideoCapture(int(arg) if kind == "camera" else arg)
    if not capture.isOpened():
        raise SourceError(f"--source {spec}: cannot open")
    n = 0
    while True:
        ok, image = capture.read()
        if not ok:
            break
        yield f"{spec}#{n}", "raw", image.tobytes(), list(image.shape)
        n += 1
    capture.release()


class FrameWindow:
    """The frames in flight (sent, no result yet), bounded by the source's ``queue_size``, and where each went.

    The source is the front scheduler: each frame goes to the live extraction process and names the live
    matching process (``LiveSet``) with the fewest frames outstanding (sent to it, no matches yet), so a faster
    process, or one on a faster machine, gets more. A frame leaves the window when its Detections or
    FrameDropped arrive. It is sent again when a process that held it before its matches leaves (its token
    goes: it died, was killed, left with Ctrl-C or lost its link), and when the launcher restarts a
    stage (StageRestarted), whose frames in flight may have died with it (a duplicate result is harmless: the
    sink prints a frame once). That happens up to ``RETRIES`` times, so that a frame that kills a stage
    cannot kill it for ever; a frame caught once more, or with no result after ``timeout_s``, is reported
    dropped with the reason. Nothing is lost silently.
    """

    RETRIES = 2

    def __init__(self, node: Node, size: int, timeout_s: float):
        self.node, self.size, self.timeout_s = node, size, timeout_s
        self.inflight: dict[int, list] = {}  # frame id -> [Frame or None (cannot be sent again), sent at, sends]
        self.assigned: dict[int, tuple[str, str]] = {}  # frame id -> (extraction, matching process), until matched
        self._events: list[StageRestarted] = []
        self._cv = threading.Condition()
        self.extractors = LiveSet(node, "extraction", self._on_leave)
        self.matchers = LiveSet(node, "matching", self._on_leave)

    def _on_leave(self, process: str) -> None:
        with self._cv:
            self._cv.notify_all()

    def on_matches(self, sample) -> None:
        try:
            frame_id = self.node.decode(sample.payload.to_bytes(), str(sample.key_expr), MatchesMsg).frame_id
        except MessageError:
            return  # the stages that consume matches log it
        with self._cv:
            self.assigned.pop(frame_id, None)

    def on_done(self, sample) -> None:
        try:
            frame_id = self.node.decode(sample.payload.to_bytes(), str(sample.key_expr)).frame_id
        except MessageError:
            return
        with self._cv:
            self.inflight.pop(frame_id, None)
            self.assigned.pop(frame_id, None)
            self._cv.notify_all()

    def on_restarted(self, sample) -> None:
        try:
            event = self.node.decode(sample.payload.to_bytes(), str(sample.key_expr), StageRestarted)
        except MessageError as exc:
            log(self.node.spec.node, f"dropped a message: {exc}")
            return
        with self._cv:
            self._events.append(event)
            self._cv.notify_all()

    def _least_outstanding(self, live: set[str], slot: int) -> str:
        load = collections.Counter(where[slot] for where in self.assigned.values())
        return min(sorted(live), key=lambda process: load[process])

    def send(self, frame: Frame, sends: int = 1) -> None:
        """Send ``frame`` to the least loaded extraction process, naming the least loaded matching process;
        while either stage has no live process, wait (saying so once)."""
        said = False
        while self.node.running:
            extractors, matchers = self.extractors.ids(), self.matchers.ids()
            if extractors and matchers:
                break
            if not said:
                missing = " and ".join(s for s, live in (("extraction", extractors), ("matching", matchers))
                                       if not live)
                log(self.node.spec.node, f"frame {frame.frame_id}: no live {missing} process: frames wait")
                said = True
            time.sleep(0.05)
        else:
            return
        with self._cv:
            extractor, matcher = self._least_outstanding(extractors, 0), self._least_outstanding(matchers, 1)
            self.inflight[frame.frame_id] = [frame, time.time(), sends]
            self.assigned[frame.frame_id] = (extractor, matcher)
        frame.matcher = matcher
        self.node.put(self.node.topics.frames(extractor), frame)

    def drop(self, frame_id: int, name: str, reason: str) -> None:
        with self._cv:
            self.inflight.pop(frame_id, None)
            self.assigned.pop(frame_id, None)
        self.node.put(self.node.topics.dropped, FrameDropped(frame_id, name, "source", reason))

    def expect(self, frame_id: int) -> None:
        """A frame an earlier source process sent: its result is awaited, but it cannot be sent again."""
        with self._cv:
            self.inflight.setdefault(frame_id, [None, time.time(), 1 + self.RETRIES])

    def _service(self) -> None:
        """Act on restarts and timeouts (on the source's own thread: sending may block)."""
        with self._cv:
            events, self._events = self._events, []
            now = time.time()
            stale = [(fid, e[0]) for fid, e in self.inflight.items() if now - e[1] > self.timeout_s]
        for fid, frame in stale:
            self.drop(fid, frame.name if frame else "", f"no result within {self.timeout_s:g} s")
        self._send_orphans()
        for event in events:
            with self._cv:
                caught = sorted(self.inflight.items())
            again = 0
            for fid, (frame, _, sends) in caught:
                if frame is None or sends > self.RETRIES:
                    tried = f"after {sends - 1} retries" if frame else "sent before the source restarted"
                    self.drop(fid, frame.name if frame else "",
                              f"in flight when {event.node} died ({event.reason}), {tried}")
                else:
                    self.send(frame, sends + 1)
                    again += 1
            if caught:
                log(self.node.spec.node, f"{event.node} restarted: {again} frames in flight sent again, "
                                         f"{len(caught) - again} dropped")

    def _send_orphans(self) -> None:
        """Send again the frames whose extraction or matching process is no longer live, before their matches."""
        extractors, matchers = self.extractors.ids(), self.matchers.ids()
        with self._cv:
            orphans = [(fid, ex if ex not in extractors else ma) for fid, (ex, ma) in self.assigned.items()
                       if ex not in extractors or ma not in matchers]
            for fid, _ in orphans:
                del self.assigned[fid]
        gone: dict[str, list[int]] = {}
        for fid, process in orphans:
            with self._cv:
                entry = self.inflight.get(fid)
            if entry is None:
                continue
            frame, _, sends = entry
            if frame is None or sends > self.RETRIES:
                self.drop(fid, frame.name if frame else "", f"in flight when {process} left, after {sends - 1} "
                                                            f"retries")
            else:
                self.send(frame, sends + 1)
                gone.setdefault(process, []).append(fid)
        for process, fids in gone.items():
            log(self.node.spec.node, f"{process} left: frames {', '.join(map(str, fids))} sent again")

    def wait(self, until) -> None:
        """Wait, acting on restarts and timeouts, until ``until()`` holds (or the node stops)."""
        while self.node.running:
            self._service()
            with self._cv:
                if until():
                    return
                self._cv.wait(0.1)

    def has_room(self) -> bool:
        return len(self.inflight) < self.size


def read_frames(spec: NodeSpec, mailbox: queue.Queue, live: bool, window: FrameWindow) -> None:
    """Put the input's frames into ``mailbox`` (a single slot). A file input waits for the slot to be taken;
    a live one replaces the waiting frame, which is dropped: the newest frame wins."""
    options = spec.options
    fps = float(options.get("live_fps") or 0)
    limit = int(options.get("frames") or 0)
    resume = options.get("resume") or {}
    finished_below, skip = int(resume.get("below", 0)), set(resume.get("done", []))
    frame_id = int(resume.get("next", 0)) if live else 0
    try:
        for name, encoding, data, shape in frames(options["source"]):
            if limit and frame_id >= limit or not window.node.running:
                break
            now = time.time()
            if encoding is None:  # unreadable: reported dropped in its place, the input goes on
                window.drop(frame_id, name, data)
            elif live or not (frame_id < finished_below or frame_id in skip):
                frame = Frame(frame_id, name, encoding, data, shape, "uint8", {"source": [now, now]})
                if not live:
                    while window.node.running:
                        try:
                            mailbox.put(frame, timeout=0.2)
                            break
                        except queue.Full:
                            continue
                else:
                    try:
                        older = mailbox.get_nowait()
                        window.drop(older.frame_id, older.name, "graph busy: a newer frame came first")
                    except queue.Empty:
                        pass
                    mailbox.put(frame)
            frame_id += 1
            if fps:
                time.sleep(max(0.0, 1.0 / fps - (time.time() - now)))
    except SourceError as exc:  # the input failed mid-run (e.g. a recording's chunk): the frames so far stand
        log(spec.node, f"input ended after {frame_id} frames: {exc}")
    finally:
        mailbox.put(frame_id)  # end of input: how many frame ids were produced


def relay_frames(node: Node, window: FrameWindow) -> None:
    """Send on the frames published from outside the graph on ``input/frames`` (``moped replay``, a user's
    own publisher), with the publisher's frame ids, like the source's own; until stopped."""
    node.subscribe(node.topics.ingress, Frame)
    while node.running:
        window.wait(window.has_room)
        item = node.inbox.get(timeout=0.2)
        if item is None:
            continue
        topic, data, expect = item
        try:
            frame = node.decode(data, topic, expect)
        except MessageError as exc:
            log(node.spec.node, f"dropped a message: {exc}")
            continue
        window.send(frame)


def run(spec: NodeSpec) -> None:
    node = Node(spec)
    live = spec.options["source"].startswith("camera:") or bool(spec.options.get("live_fps"))
    window = FrameWindow(node, spec.queue_size, float(spec.options.get("frame_timeout_s", 60.0)))
    for key in (node.topics.detections, node.topics.dropped):
        node.session.declare_subscriber(key, window.on_done)
    node.session.declare_subscriber(node.topics.matches, window.on_matches)
    node.session.declare_subscriber(node.topics.restarted, window.on_restarted)
    if spec.options["source"] == EXTERNAL:
        node.announce()
        relay_frames(node, window)
        node.close()
        return
    resume = spec.options.get("resume") or {}
    if live:
        done = set(resume.get("done", []))
        for frame_id in range(int(resume.get("below", 0)), int(resume.get("next", 0))):
            if frame_id not in done:
                window.expect(frame_id)
    node.announce()
    mailbox: queue.Queue = queue.Queue(maxsize=1)
    reader = threading.Thread(target=read_frames, args=(spec, mailbox, live, window), daemon=True)
    reader.start()
    total = None
    while total is None and node.running:
        window.wait(lambda: window.has_room() and not mailbox.empty())
        if not node.running:
            break
        item = mailbox.get()
        if isinstance(item, int):
            total = item
        else:
            if not live:  # a file frame's latency starts when it is sent, not when it was read ahead of the window
                item.stamps["source"] = [time.time()] * 2
            window.send(item)
    window.wait(lambda: not window.inflight)
    if total is not None and node.running:
        node.put(node.topics.end, EndOfStream(total, [], token=spec.options.get("end_token", "")))
    node.close()


if __name__ == "__main__":
    stage_main(run)
