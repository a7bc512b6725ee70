"""Soak benchmark: many frames through the real graph, nothing dropped, resident memory of every process.

    python -m bench.bench_soak [--frames N] [--scale S] [--window W]

Launches ``moped launch --source external`` (the shipped dataflow.yaml: every stage a process, zenoh on
loopback) on the embedded demo's three card models, and publishes the demo's eight frames over and over from
this process (``--frames``, default 10,000) with a bounded window: a frame is sent only while fewer than
``--window`` are unfinished (seen on ``detections`` / ``control/dropped``), so the source waits and nothing is
dropped. The frames are the demo's, downscaled by ``--scale`` (default 0.5: 320x240, the camera scaled with
them): every message of the graph still flows (frames, features, matches, plans, work, hypotheses,
detections; three cards found in each), at a rate that gets 10,000 frames through in minutes on 2 cores.

Measures the resident memory (VmRSS) of the launcher (the zenoh router) and of every stage process, right
after the graph is ready, after the warm-up (``--warmup`` frames, default 200: the start) and every
``--sample-every`` frames to the end; checks every frame completed, none dropped, and the detections of each
repeated image identical (bit for bit, as published; and as the sink printed them). Writes
bench/results/soak.md and soak.png (RSS against frames, per process).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import zenoh

from bench.bench_scaling import CpuSnapshot, cpu_between
from bench.data import RESULTS, ROOT, SUFFIX_ENCODING, LaunchStderr, progress, pyplot, stop_process
from common.detect.camera import Camera
from common.wire.messages import Detections, EndOfStream, Frame, FrameDropped, MessageError, decode, encode
from common.wire.topics import Topics
from launcher.demo import ensure_demo
from stages.node import graph_info, session_config
from stages.shared_memory import DEFAULT_MODE, SharedMemory

LAUNCHER = "launcher (router)"


def soak_images(out: Path, scale: float = 0.5) -> tuple[list[Path], Camera]:
    """The demo's frames resized by ``scale`` as PNG files in ``out``, and the camera scaled with them."""
    demo = ensure_demo()
    paths = []
    for p in sorted(demo.images.iterdir()):
        image = cv2.imread(str(p))
        if scale != 1.0:
            h, w = image.shape[:2]
            image = cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
        path = out / p.name
        cv2.imwrite(str(path), image)
        paths.append(path)
    return paths, scaled_camera(demo.camera, scale)


def scaled_camera(cam: Camera, scale: float) -> Camera:
    """The pinhole camera of images resized by ``scale`` (pixel centres: x' + 0.5 = (x + 0.5) * scale)."""
    return Camera(cam.fx * scale, cam.fy * scale, (cam.cx + 0.5) * scale - 0.5, (cam.cy + 0.5) * scale - 0.5,
                  width=round(cam.width * scale), height=round(cam.height * scale))


def rss_kib(pid: int, what: str = "VmRSS") -> int | None:
    """VmRSS of a process in KiB (None once it is gone); ``what``: another field of /proc/PID/status
    (VmHWM: the peak of VmRSS; RssShmem: its shared-memory pages) or of /proc/PID/smaps_rollup (Pss: its
    resident pages, each shared one divided among the processes mapping it; Pss_Shmem: those of shared
    memory)."""
    try:
        for line in Path(f"/proc/{pid}/{'smaps_rollup' if what.startswith('Pss') else 'status'}").read_text().splitlines():
            if line.startswith(f"{what}:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def graph_processes(launcher_pid: int) -> dict[str, int]:
    """The launcher and its stage processes (children started with ``--spec``), by node name."""
    found = {LAUNCHER: launcher_pid}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid != launcher_pid:
                continue
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue
        if b"--spec" in argv:
            spec = json.loads(argv[argv.index(b"--spec") + 1])
            found[spec["node"]] = int(d.name)
    return found


def fingerprint(msg: Detections) -> tuple:
    """A frame's detections exactly as published (arrays bit for bit)."""
    return tuple((o.model, o.rvec.tobytes(), o.tvec.tobytes(), o.score, o.inliers) for o in msg.objects)


@dataclass
class SoakResult:
    frames: int
    sent: int = 0
    completed: int = 0
    dropped: list = field(default_factory=list)  # (frame id, stage, reason)
    mismatched: list = field(default_factory=list)  # frame ids whose detections differ from their image's first
    printed: int = 0  # result lines the sink printed
    printed_mismatched: list = field(default_factory=list)  # images whose printed objects differ between repeats
    first_printed: dict = field(default_factory=dict)  # image -> the sink's first JSON result for it
    objects: dict = field(default_factory=dict)  # image -> objects found in it
    seconds: float = 0.0  # first frame sent to last frame finished
    latencies_ms: list = field(default_factory=list)
    samples: list = field(default_factory=list)  # (frames finished, {process: RSS KiB})
    finished_at: list = field(default_factory=list)  # time.monotonic() as each frame finished, in order
    peak_kib: dict = field(default_factory=dict)  # process -> VmHWM (peak RSS) KiB at the end
    shmem_kib: dict = field(default_factory=dict)  # process -> RssShmem KiB at the end (shared memory in RSS)
    pss_kib: dict = field(default_factory=dict)  # process -> Pss KiB at the end (shared pages divided among their users)
    cpu: dict = field(default_factory=dict)  # bench_scaling.cpu_between from the warm-up's end to the last frame
    warmup: int = 0
    exit_code: int | None = None
    stderr: list = field(default_factory=list)

    @property
    def fps(self) -> float:
        return self.completed / self.seconds if self.seconds else float("nan")

    def steady_fps(self, skip: int) -> float:
        """Frames per second between the ``skip``-th finished frame and the last (the pipeline full)."""
        t = self.finished_at[skip:]
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else float("nan")

    def rss(self, at: str) -> dict:
        """RSS KiB per process at ``ready`` (graph ready), ``start`` (after the warm-up) or ``end``."""
        if at == "ready":
            return self.samples[0][1]
        if at == "end":
            return self.samples[-1][1]
        return next(s for n, s in self.samples if n >= self.warmup)


def frame_payload(path: Path, raw: bool = False) -> tuple[str, bytes, list]:
    """(encoding, data, shape) of an image file as a Frame carries it: the file's bytes, or with ``raw`` its
    decoded pixels (what a camera or video source sends)."""
    if not raw:
        return SUFFIX_ENCODING[path.suffix.lower()], path.read_bytes(), []
    image = cv2.imread(str(path))
    return "raw", image.tobytes(), list(image.shape)


def soak(frames: int, images: list[Path], camera: Camera, models: Path, window: int = 4, warmup: int = 200,
         sample_every: int = 100, report_every: int = 500, stall_s: float = 120.0,
         dataflow: str | None = None, raw: bool = False, shared_memory: str = DEFAULT_MODE) -> SoakResult:
    """Run ``frames`` frames (the images in turn, as file bytes or with ``raw`` as pixels) through a graph
    launched for the purpose with zenoh's ``shared_memory`` mode (stages.shared_memory; this process
    publishes the frames as a source stage would); see the module."""
    result = SoakResult(frames, warmup=min(warmup, frames))
    cmd = [sys.executable, "-m", "launcher.cli", "launch", *([dataflow] if dataflow else []), "--source", "external",
           "--listen", "tcp/127.0.0.1:0", "--json", "--models", str(models), "--seed", "0",
           "--intrinsics", f"{camera.fx!r},{camera.fy!r},{camera.cx!r},{camera.cy!r}", "--shared-memory", shared_memory,
           "--transport-report"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = LaunchStderr(proc.stderr)
    result.stderr = err.lines

    def read_stdout():
        for line in proc.stdout:
            r = json.loads(line)
            result.printed += 1
            first = result.first_printed.setdefault(r["image"], r)
            if first is not r and first["objects"] != r["objects"]:
                result.printed_mismatched.append(r["image"])
    reader = threading.Thread(target=read_stdout, daemon=True)
    reader.start()
    session = None
    try:
        deadline = time.time() + 180
        while not err.ready.wait(0.2):
            if proc.poll() is not None or time.time() > deadline:
                raise RuntimeError("graph did not start: " + " | ".join(err.lines[-5:]))
        topics = Topics()
        session = zenoh.open(session_config("client", connect=[err.endpoint], shared_memory=shared_memory))
        shm = SharedMemory(shared_memory)
        graph = graph_info(session)
        cond = threading.Condition()
        done: set[int] = set()
        firsts: dict[int, tuple] = {}

        def on_result(sample):
            try:
                msg = decode(sample.payload.to_bytes(), str(sample.key_expr))
            except MessageError:
                return
            if not isinstance(msg, (Detections, FrameDropped)) or not 0 <= msg.frame_id < frames:
                return
            with cond:
                if msg.frame_id in done:
                    return
                if isinstance(msg, FrameDropped):
                    result.dropped.append((msg.frame_id, msg.stage, msg.reason))
                else:
                    image = msg.frame_id % len(images)
                    fp = fingerprint(msg)
                    if firsts.setdefault(image, fp) != fp:
                        result.mismatched.append(msg.frame_id)
                    result.objects.setdefault(str(images[image]), len(msg.objects))
                    if "source" in msg.stamps:
                        result.latencies_ms.append((time.time() - msg.stamps["source"][0]) * 1000)
                done.add(msg.frame_id)
                result.finished_at.append(time.monotonic())
                cond.notify_all()

        subs = [session.declare_subscriber(k, on_result) for k in (topics.detections, topics.dropped)]
        pub = session.declare_publisher(topics.ingress, congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        until = time.time() + 30
        while not pub.matching_status.matching and time.time() < until:
            time.sleep(0.02)
        pids = graph_processes(proc.pid)

        snapshots = []

        def mark_warm():
            """The processes' CPU times once the warm-up's frames have finished (the start of result.cpu)."""
            if not snapshots and len(done) >= result.warmup:
                snapshots.append(CpuSnapshot.take(proc.pid, {}))

        def sample():
            result.samples.append((len(done), {name: rss_kib(pid) for name, pid in pids.items()}))
            mark_warm()

        def wait_below(limit: int):
            with cond:
                last, moved = len(done), time.monotonic()
                while result.sent - len(done) > limit:
                    cond.wait(0.2)
                    mark_warm()
                    if len(done) != last:
                        last, moved = len(done), time.monotonic()
                    elif proc.poll() is not None:
                        raise RuntimeError(f"graph exited with code {proc.returncode}: "
                                           + " | ".join(err.lines[-5:]))
                    elif time.monotonic() - moved > stall_s:
                        raise RuntimeError(f"no frame finished in {stall_s:.0f} s ({len(done)} of "
                                           f"{result.sent} sent): " + " | ".join(err.lines[-5:]))

        data = [frame_payload(p, raw) for p in images]
        sample()
        progress(f"graph ready: {len(pids) - 1} stage processes; sending {frames} frames "
                 f"({len(images)} images in turn, at most {window} in flight)")
        t0 = time.monotonic()
        next_sample, next_report = result.warmup, report_every
        for i in range(frames):
            wait_below(window - 1)
            now = time.time()
            k = i % len(images)
            encoding, blob, shape = data[k]
            pub.put(shm.payload(encode(Frame(i, str(images[k]), encoding, blob, shape, "uint8", {"source": [now, now]}),
                                       graph.run_id, graph.database_hash)))
            result.sent += 1
            finished = len(done)
            if finished >= next_sample:
                sample()
                next_sample = (finished // sample_every + 1) * sample_every
            if finished >= next_report:
                elapsed = time.monotonic() - t0
                rss = ", ".join(f"{n} {v / 1024:.1f}" for n, v in result.samples[-1][1].items() if v)
                progress(f"{finished}/{frames} frames, {finished / elapsed:.1f} fps, {len(result.dropped)} dropped, "
                         f"{len(result.mismatched)} differing; RSS MiB: {rss}")
                next_report += report_every
        wait_below(0)
        result.seconds = time.monotonic() - t0
        result.cpu = cpu_between(snapshots[0], CpuSnapshot.take(proc.pid, {})) if snapshots else {}
        result.completed = len(done) - len(result.dropped)
        sample()
        result.peak_kib = {name: rss_kib(pid, "VmHWM") for name, pid in pids.items()}
        result.shmem_kib = {name: rss_kib(pid, "RssShmem") for name, pid in pids.items()}
        result.pss_kib = {name: rss_kib(pid, "Pss") for name, pid in pids.items()}
        # every stage still running at the end?
        alive = {name for name, pid in pids.items() if rss_kib(pid) is not None}
        if alive != set(pids):
            raise RuntimeError(f"processes gone during the run: {', '.join(sorted(set(pids) - alive))}")
        end = session.declare_publisher(topics.end, congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        until = time.time() + 30
        while not end.matching_status.matching and time.time() < until:
            time.sleep(0.02)
        end.put(encode(EndOfStream(frames, []), graph.run_id, graph.database_hash))
        try:
            result.exit_code = proc.wait(120)
        except subprocess.TimeoutExpired:  # reported (exit code None: not passed); the finally stops it
            result.stderr.append(f"bench: the launcher did not exit within 120 s of the end of stream "
                                 f"({result.printed} of {frames} results printed)")
        reader.join(30)
        err.closed.wait(10)  # the stages' last lines
        for sub in subs:
            sub.undeclare()
        return result
    finally:
        if session is not None:
            session.close()
        stop_process(proc)


def slope_kib_per_1000(samples: list, name: str, after: int) -> float:
    """Least-squares slope of a process's RSS over the samples after the warm-up, KiB per 1000 frames."""
    pts = [(n, s[name]) for n, s in samples if n >= after and s.get(name) is not None]
    if len(pts) < 2:
        return float("nan")
    x, y = np.array(pts, dtype=float).T
    return float(np.polyfit(x, y, 1)[0] * 1000) if np.ptp(x) > 0 else float("nan")


FLAT_MIB, FLAT_SHARE = 2.0, 0.02  # "flat": grows by at most max(2 MiB, 2%) over the run


def tenth_medians(samples: list, name: str, after: int) -> tuple[float, float]:
    """Median RSS (KiB) of a process over the first and the last tenth of the samples after the warm-up:
    allocator swings (a few MiB up and down as buffers come and go) do not decide the verdict."""
    values = [s[name] for n, s in samples if n >= after and s.get(name) is not None]
    k = max(1, len(values) // 10)
    return float(np.median(values[:k])), float(np.median(values[-k:]))


def memory_flat(result: SoakResult) -> dict:
    """Per process: True when its RSS grew by at most max(FLAT_MIB, FLAT_SHARE) from start to end."""
    out = {}
    for name in result.rss("start"):
        first, last = tenth_medians(result.samples, name, result.warmup)
        out[name] = last - first <= max(FLAT_MIB * 1024, FLAT_SHARE * first)
    return out


def passed(result: SoakResult) -> bool:
    return (result.completed == result.frames and not result.dropped and not result.mismatched
            and not result.printed_mismatched and result.printed == result.frames and result.exit_code == 0)


def report(result: SoakResult, scale: float, window: int, size: tuple, load: tuple,
           inputs: str = "the demo's {n} frames at {size} (scale {scale}) in turn, 3 card models") -> str:
    ready, start, end = result.rss("ready"), result.rss("start"), result.rss("end")
    lat = sorted(result.latencies_ms)
    p99 = lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else float("nan")
    ok, flat = passed(result), memory_flat(result)
    lines = [
        "# Soak: frames through the graph with nothing dropped, resident memory of every process",
        "",
        f"{os.cpu_count()} cores; "
        f"{inputs.format(n=len(result.first_printed) or '?', size=f'{size[0]}x{size[1]}', scale=scale)}; "
        f"at most {window} frames in flight; OpenCV {cv2.__version__}; "
        f"load average {load[0]:.1f} before, {load[1]:.1f} after.",
        "",
        f"- frames sent **{result.sent}**, completed **{result.completed}**, dropped **{len(result.dropped)}**, "
        f"printed by the sink {result.printed}; launcher exit code {result.exit_code}",
        f"- detections of repeated frames identical: **{'yes' if not result.mismatched and not result.printed_mismatched else 'NO'}** "
        f"({len(result.mismatched)} published and {len(result.printed_mismatched)} printed results differ from "
        f"their image's first; objects per image: "
        f"{', '.join(str(n) for _, n in sorted(result.objects.items()))})",
        f"- run time {result.seconds:.0f} s, **{result.fps:.2f} frames per second**; latency median "
        f"{statistics.median(lat) if lat else float('nan'):.0f} ms, p99 {p99:.0f} ms",
        f"- verdict: {'every frame completed, none dropped, identical detections' if ok else 'FAILED'}; "
        f"memory {'flat in every process' if all(flat.values()) else 'GROWS in ' + ', '.join(n for n, f in flat.items() if not f)} "
        f"(at most max({FLAT_MIB:g} MiB, {100 * FLAT_SHARE:g}%) of growth between the medians of the first and the "
        f"last tenth of the samples after the warm-up)",
        "",
        f"Resident memory (VmRSS, MiB): when the graph is ready, after the warm-up (frame {result.warmup}: the "
        f"start) and at the end (frame {result.frames}), sampled every {result.samples[2][0] - result.samples[1][0] if len(result.samples) > 2 else '-'} "
        f"frames; the slope is fitted to the {sum(1 for n, _ in result.samples if n >= result.warmup)} samples "
        "after the warm-up.",
        "",
        "| process | ready | start | end | growth start -> end | growth, tenths' medians | slope KiB / 1000 frames | flat |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in start:
        s, e, r = start[name], end.get(name), ready.get(name)
        growth = (e - s) if s is not None and e is not None else None
        first, last = tenth_medians(result.samples, name, result.warmup)
        lines.append(f"| {name} | {r / 1024:.1f} | {s / 1024:.1f} | {e / 1024:.1f} | "
                     f"{growth / 1024:+.1f} MiB ({100 * growth / s:+.1f}%) | {(last - first) / 1024:+.1f} MiB | "
                     f"{slope_kib_per_1000(result.samples, name, result.warmup):+.0f} | {'yes' if flat[name] else 'NO'} |")
    total_s, total_e = sum(v for v in start.values() if v), sum(v for v in end.values() if v)
    lines += [f"| all | {sum(v for v in ready.values() if v) / 1024:.1f} | {total_s / 1024:.1f} | "
              f"{total_e / 1024:.1f} | {(total_e - total_s) / 1024:+.1f} MiB "
              f"({100 * (total_e - total_s) / total_s:+.1f}%) | | | |", ""]
    return "\n".join(lines)


def plot(result: SoakResult, path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(10, 5))
    for name in result.samples[-1][1]:
        pts = [(n, s[name] / 1024) for n, s in result.samples if s.get(name) is not None]
        ax.plot(*zip(*pts), label=name)
    ax.axvline(result.warmup, color="grey", ls="--", lw=1, label="end of warm-up")
    ax.set_xlabel("frames finished")
    ax.set_ylabel("resident memory (VmRSS), MiB")
    ax.set_title(f"soak: {result.frames} frames, {result.fps:.1f} fps, {len(result.dropped)} dropped")
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10000)
    parser.add_argument("--scale", type=float, default=0.5, help="size of the demo frames sent (default 0.5)")
    parser.add_argument("--window", type=int, default=4, help="frames in flight at most (default 4)")
    parser.add_argument("--warmup", type=int, default=200, help="frames before the start sample (default 200)")
    parser.add_argument("--sample-every", type=int, default=100, help="frames between RSS samples")
    parser.add_argument("--out", type=Path, default=RESULTS, help="where soak.md and soak.png go")
    args = parser.parse_args()
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        images, camera = soak_images(Path(tmp), args.scale)
        result = soak(args.frames, images, camera, ensure_demo().models, args.window, args.warmup,
                      args.sample_every)
    text = report(result, args.scale, args.window, (camera.width, camera.height), (load0, os.getloadavg()[0]))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "soak.md").write_text(text)
    (args.out / "soak.json").write_text(json.dumps({
        "frames": result.frames, "sent": result.sent, "completed": result.completed, "dropped": result.dropped,
        "mismatched": result.mismatched, "printed": result.printed, "seconds": result.seconds, "fps": result.fps,
        "scale": args.scale, "window": args.window, "warmup": result.warmup, "exit_code": result.exit_code,
        "latency_ms": {"median": statistics.median(result.latencies_ms) if result.latencies_ms else None},
        "rss_kib_samples": [{"frames": n, "rss_kib": s} for n, s in result.samples]}, indent=1) + "\n")
    plot(result, args.out / "soak.png")
    print(text)
    return 0 if passed(result) and all(memory_flat(result).values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
