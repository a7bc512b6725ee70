"""Full-size frames through the graph, with zenoh shared memory on and off, and a 1,000-frame run of the real
frames: throughput against the CPU bound, resident memory of every stage process.

    moped bench fullsize [--resolutions 1920x1080,4000x3000] [--memory-modes buffers,zenoh,off]
                         [--fullsize-frames N] [--fullsize-rounds 2] [--soak-frames 1000]
    python -m bench.bench_fullsize ...

First the transport alone: payloads of a raw frame of each size and of 10,000 keypoints' features, from
this process through a router to a subscriber process (``echo``), in each mode, 9 of each: the median time
from put to arrival and how they came.

Frames: the six real frames (../shared/moped-example) made W x H. A size of their 16:9 shape (1920x1080) is
the frames resized (1.5x, the camera scaled with them); another (4000x3000) is tiled: each frame at its own
scale in the top-left corner, the other frames after it row by row, cropped to W x H, so the texture (and
the keypoints) grow with the pixels, as a real 12-megapixel view of a cluttered table would; the camera is
the real one. They travel as raw pixels, as a camera or video source sends them (1920x1080x3: 6 MiB,
4000x3000x3: 36 MiB a frame).

Each size runs through ``moped launch --source external`` (bench.bench_soak's ``soak``: this process
publishes the frames with at most ``WINDOW`` unfinished, as a source would) with two extraction replicas,
once per shared-memory mode (stages.shared_memory: buffers, zenoh, off) and round, the modes taking turns.
Throughput is counted once the pipeline is full (from the ``warm-up``-th finished frame to the last), a
mode's is the median of its rounds; the CPU bound is bench.bench_graph's: cores / the median
single-threaded CPU seconds of one frame's decode + detect in process, measured in the same run on the
same frames. Other work on the machine (its busy CPU time less the graph's and this process's) is
reported, with the bound on the cores it left. Memory: each process's VmRSS after every frame, its peak
(VmHWM), and at the end its shared-memory pages (RssShmem) and PSS. Every mode must give every frame, none
dropped, and the same detections for each image as every other mode and round.

Then ``--soak-frames`` (default 1,000) of the real 1280x720 frames (their JPEG files, the shipped
dataflow.yaml) through bench.bench_soak's soak, with its flat-memory verdict. Writes
bench/results/fullsize.md, fullsize.json, fullsize.png and fullsize_soak.png.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import queue
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import zenoh

from bench.bench_graph import cpu_seconds_per_frame, dataflow_file
from bench.bench_soak import memory_flat, passed, plot as plot_soak, report as soak_report, scaled_camera, soak
from bench.data import EXAMPLE, RESULTS, progress, pyplot
from common.detect.camera import Camera, load_camera
from common.models.database import load_database
from launcher.graph import free_endpoint
from stages.node import open_client, session_config
from stages.shared_memory import MODES, SharedMemory

RESOLUTIONS = ((1920, 1080), (4000, 3000))
WINDOW, EXTRACTORS = 4, 2


def fullsize_frames(out: Path, width: int, height: int) -> tuple[list[Path], Camera]:
    """The real frames made ``width`` x ``height`` (resized when of their shape, else tiled; see the module) as
    JPEG files (quality 95) in ``out``, and their camera."""
    sources = sorted((EXAMPLE / "images").glob("*.jpg"))
    images = [cv2.imread(str(p)) for p in sources]
    h0, w0 = images[0].shape[:2]
    camera = load_camera(EXAMPLE / "camera.yaml")
    resize = width * h0 == height * w0
    paths = []
    for k, p in enumerate(sources):
        if resize:
            frame = cv2.resize(images[k], (width, height), interpolation=cv2.INTER_CUBIC)
        else:
            rows, cols = -(-height // h0), -(-width // w0)
            frame = np.vstack([np.hstack([images[(k + r * cols + c) % len(images)] for c in range(cols)])
                               for r in range(rows)])[:height, :width]
        path = out / f"{p.stem}_{width}x{height}.jpg"
        cv2.imwrite(str(path), frame, [cv2.IMWRITE_JPEG_QUALITY, 95])
        paths.append(path)
    if resize:
        return paths, scaled_camera(camera, width / w0)
    return paths, Camera(camera.fx, camera.fy, camera.cx, camera.cy, width=width, height=height)


ECHO_KEY = "bench/fullsize/data"


def echo(endpoint: str, mode: str) -> None:
    """A subscriber process (``--echo ENDPOINT MODE``): for each message on ECHO_KEY, one JSON line on stdout
    with the time it arrived, its SHA-256, the way it came (shared memory or network) and its size; its
    liveliness token ``bench/fullsize/alive/MODE`` says it is subscribed. Ends when stdin closes."""
    shm = SharedMemory(mode)
    session = open_client(endpoint, shared_memory=mode)

    def on_sample(sample):
        at = time.time()
        data = shm.received(sample.payload)
        way = "shared memory" if sample.payload.as_shm() is not None else "network"
        print(json.dumps([at, hashlib.sha256(data).hexdigest(), way, len(data)]), flush=True)
    subscriber = session.declare_subscriber(ECHO_KEY, on_sample)
    token = session.liveliness().declare_token(f"bench/fullsize/alive/{mode}")
    sys.stdin.read()
    token.undeclare()
    subscriber.undeclare()
    session.close()


class Echoes:
    """A router in this process (``router_mode``), subscriber processes (``echo``) in the modes given, and a
    publisher of this process (``publisher_mode``): ``send`` publishes one payload and returns each
    subscriber's line for it."""

    def __init__(self, modes: list[str], router_mode: str = "buffers", publisher_mode: str = "buffers"):
        self.endpoint = free_endpoint("tcp/127.0.0.1:0")
        self.router = zenoh.open(session_config("router", listen=[self.endpoint], shared_memory=router_mode))
        live, seen = threading.Event(), set()

        def on_token(sample):
            seen.add(str(sample.key_expr).rsplit("/", 1)[-1])
            if seen >= set(modes):
                live.set()
        self._watch = self.router.liveliness().declare_subscriber("bench/fullsize/alive/*", on_token, history=True)
        self.procs = {m: subprocess.Popen([sys.executable, "-m", "bench.bench_fullsize", "--echo", self.endpoint, m],
                                          cwd=Path(__file__).resolve().parents[1], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, text=True) for m in modes}
        self.lines = {m: queue.Queue() for m in modes}
        for m, proc in self.procs.items():
            threading.Thread(target=lambda out, q: [q.put(json.loads(line)) for line in out],
                             args=(proc.stdout, self.lines[m]), daemon=True).start()
        if not live.wait(60):
            self.close()
            raise RuntimeError(f"echo subscribers not live within 60 s (saw {sorted(seen)})")
        self.session = open_client(self.endpoint, shared_memory=publisher_mode)
        self.shm = SharedMemory(publisher_mode)
        self.pub = self.session.declare_publisher(ECHO_KEY, congestion_control=zenoh.CongestionControl.BLOCK,
                                                  reliability=zenoh.Reliability.RELIABLE)
        time.sleep(0.5)  # the subscribers' declarations reach the publisher

    def send(self, data: bytes, timeout_s: float = 30.0) -> dict[str, list | None]:
        """Publish ``data``; each subscriber's [seconds from put to arrival, sha256, way, size], None for
        one that did not get it within ``timeout_s``."""
        t0 = time.time()
        self.pub.put(self.shm.payload(data))
        out = {}
        for m, q in self.lines.items():
            try:
                at, *rest = q.get(timeout=max(0.0, t0 + timeout_s - time.time()))
                out[m] = [at - t0, *rest]
            except queue.Empty:
                out[m] = None
        return out

    def close(self) -> None:
        for proc in self.procs.values():
            proc.stdin.close()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if hasattr(self, "session"):
            self.session.close()
        self._watch.undeclare()
        self.router.close()


def transport_ms(sizes: dict[str, int], modes: list[str], repeats: int = 9) -> dict:
    """Median milliseconds from put to arrival in another process, through a router, of payloads of each
    size, per mode (router, publisher and subscriber in that mode), and how they came."""
    out = {}
    for mode in modes:
        progress(f"transport alone: {', '.join(sizes)} through a router, shared memory {mode}")
        echoes = Echoes([mode], mode, mode)
        try:
            for label, size in sizes.items():
                data = os.urandom(size)
                sent = [echoes.send(data)[mode] for _ in range(repeats)]
                got = [g for g in sent if g is not None]
                out.setdefault(label, {"bytes": size, "modes": {}})["modes"][mode] = {
                    "ms": statistics.median(g[0] for g in got) * 1000 if got else float("nan"),
                    "ways": sorted({g[2] for g in got}), "lost": len(sent) - len(got)}
        finally:
            echoes.close()
    return out


def objects_by_image(result) -> dict:
    """Each image's objects as the sink printed them (its first result)."""
    return {Path(image).name: r["objects"] for image, r in sorted(result.first_printed.items())}


def measure_size(width: int, height: int, modes: list[str], frames: int, warmup: int, rounds: int, tmp: Path) -> dict:
    """The CPU bound, then ``rounds`` rounds of one graph run per mode (modes taking turns); a mode's
    throughput is its rounds' median, its memory and messages those of its last round."""
    folder = tmp / f"{width}x{height}"
    folder.mkdir()
    images, camera = fullsize_frames(folder, width, height)
    db, _ = load_database(EXAMPLE / "models")
    progress(f"{width}x{height}: single-threaded CPU time of one frame in process (the CPU bound)")
    cpu_s = cpu_seconds_per_frame(db, camera, images)
    cores = os.cpu_count() or 1
    flow = dataflow_file(tmp / "dataflow.yaml", WINDOW, EXTRACTORS)
    runs, each = {}, {mode: [] for mode in modes}
    for rnd, mode in [(rnd, mode) for rnd in range(rounds) for mode in modes]:
        progress(f"{width}x{height}, round {rnd + 1}/{rounds}: {frames} raw frames through the graph, "
                 f"shared memory {mode}")
        load0 = os.getloadavg()[0]
        r = soak(frames, images, camera, EXAMPLE / "models", WINDOW, warmup, sample_every=1, report_every=frames + 1,
                 stall_s=300.0, dataflow=str(flow), raw=True, shared_memory=mode)
        each[mode].append({"fps": r.steady_fps(warmup), "passed": passed(r), "objects": objects_by_image(r),
                           "load": [load0, os.getloadavg()[0]]})
        runs[mode] = {
            "passed": all(e["passed"] for e in each[mode]), "completed": r.completed, "dropped": len(r.dropped),
            "seconds": r.seconds, "fps": statistics.median(e["fps"] for e in each[mode]),
            "fps_rounds": [e["fps"] for e in each[mode]], "load": [e["load"] for e in each[mode]],
            "objects": each[mode][0]["objects"],
            "identical_rounds": all(e["objects"] == each[mode][0]["objects"] for e in each[mode]),
            "rss_max_kib": {n: max(s[n] for _, s in r.samples if s.get(n)) for n in r.samples[-1][1]},
            "rss_end_kib": r.rss("end"), "peak_kib": r.peak_kib, "shmem_kib": r.shmem_kib, "pss_kib": r.pss_kib,
            "graph_cores": r.cpu["graph_s"] / r.cpu["wall_s"],
            "other_cores": max(0.0, r.cpu["machine_s"] - r.cpu["graph_s"] - r.cpu["bench_s"]) / r.cpu["wall_s"],
            "graph_cpu_s_per_frame": r.cpu["graph_s"] / max(1, len(r.finished_at) - warmup),
            "ways": sorted(line.removeprefix("moped[").replace("]: large messages", ":", 1)
                           for line in r.stderr if "]: large messages (" in line),
        }
        progress(f"  {each[mode][-1]['fps']:.3f} frames/s, {r.completed} completed, {len(r.dropped)} dropped")
    first = next(iter(runs.values()))["objects"]
    return {"width": width, "height": height, "frames": frames, "warmup": warmup, "rounds": rounds, "cpu_s": cpu_s,
            "cores": cores, "bound": cores / cpu_s, "runs": runs,
            "identical": all(r["objects"] == first and r["identical_rounds"] and r["passed"] for r in runs.values())}


def soak_real(frames: int) -> tuple[object, str]:
    """``frames`` of the real 1280x720 frames (their JPEG files) through the shipped graph: bench_soak's run
    and report."""
    images = sorted((EXAMPLE / "images").glob("*.jpg"))
    camera = load_camera(EXAMPLE / "camera.yaml")
    warmup = min(100, frames // 10)
    load0 = os.getloadavg()[0]
    progress(f"soak: {frames} real 1280x720 frames through the shipped graph")
    result = soak(frames, images, camera, EXAMPLE / "models", warmup=warmup, sample_every=max(1, frames // 40),
                  report_every=max(1, frames // 10))
    text = soak_report(result, 1.0, 4, (camera.width, camera.height), (load0, os.getloadavg()[0]),
                       "the {n} real frames at {size} (their JPEG files) in turn, the 14 real models")
    return result, text.replace("# Soak: frames through", "## Soak: the real frames through", 1)


def transport_cell(r: dict) -> str:
    lost = f"; {r['lost']} not received in 30 s" if r["lost"] else ""
    return f"{r['ms']:.1f} ({', '.join(r['ways'])}{lost})"


def mib(kib) -> str:
    return "-" if kib is None else f"{kib / 1024:.0f}"


def report(sizes: list[dict], transport: dict, soak_text: str | None) -> str:
    lines = ["# Full-size frames through the graph, zenoh shared memory on and off", "",
             f"{os.cpu_count()} cores; OpenCV {cv2.__version__}; the six real frames resized (16:9) or tiled "
             f"(4:3), sent as raw pixels; {EXTRACTORS} extraction replicas, {WINDOW} frames in flight. Load "
             "averages (1 min) before and after each run: other work shared the machine.", "",
             "| size | shared memory | frames | frames/s, median (rounds) | CPU bound frames/s | of the bound | other work, cores | "
             "of the bound on the cores left | graph's cores busy | graph CPU-s a frame | load | identical detections |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for z in sizes:
        for mode, r in z["runs"].items():
            left = (z["cores"] - r["other_cores"]) / z["cpu_s"]
            lines.append(f"| {z['width']}x{z['height']} | {mode} | {r['completed']} ({r['dropped']} dropped) | "
                         f"**{r['fps']:.3f}** ({', '.join(f'{v:.3f}' for v in r['fps_rounds'])}) | "
                         f"{z['bound']:.3f} ({z['cpu_s']:.2f} CPU-s a frame) | "
                         f"**{r['fps'] / z['bound']:.2f}** | {r['other_cores']:.2f} | {r['fps'] / left:.2f} | "
                         f"{r['graph_cores']:.2f} | {r['graph_cpu_s_per_frame']:.2f} | "
                         f"{'; '.join(f'{a:.1f}, {b:.1f}' for a, b in r['load'])} | {'yes' if z['identical'] else 'NO'} |")
    lines += ["", "Other work: the machine's busy CPU time (/proc/stat) less the graph's processes and this "
                  "benchmark's, over the timed frames; the bound on the cores left is (cores - other work) / "
                  "CPU-s a frame."]
    modes = list(next(iter(transport.values()))["modes"])
    lines += ["", "The transport alone: median ms from put to arrival in another process through the router "
                  "(router, publisher and subscriber in the mode), 9 messages each, and how they came:", "",
              "| payload | MiB | " + " | ".join(modes) + " |", "|---|---|" + "---|" * len(modes)]
    for label, t in transport.items():
        lines.append(f"| {label} | {t['bytes'] / 2**20:.1f} | "
                     + " | ".join(transport_cell(r) for r in t["modes"].values()) + " |")
    lines += ["", "Throughput of each mode against `off` (TCP), same size, same run:", ""]
    for z in sizes:
        off = z["runs"].get("off")
        if off:
            lines.append(f"- {z['width']}x{z['height']}: " + ", ".join(
                f"{mode} {r['fps'] / off['fps']:.3f}x" for mode, r in z["runs"].items() if mode != "off"))
    for z in sizes:
        names = list(next(iter(z["runs"].values()))["rss_max_kib"])
        lines += ["", f"Resident memory at {z['width']}x{z['height']}, MiB, per mode: the largest VmRSS sampled after "
                      "each frame / the peak (VmHWM) / at the end, the shared-memory pages in RSS (RssShmem) / PSS "
                      "(each shared page divided among the processes mapping it; their sum is what the graph "
                      "holds):", "",
                  "| process | " + " | ".join(z["runs"]) + " |", "|---|" + "---|" * len(z["runs"])]
        for n in names:
            lines.append(f"| {n} | " + " | ".join(f"{mib(r['rss_max_kib'].get(n))} / {mib(r['peak_kib'].get(n))} / "
                                                    f"{mib(r['shmem_kib'].get(n))} / {mib(r['pss_kib'].get(n))}"
                                                    for r in z["runs"].values()) + " |")
        lines.append("| all, PSS | " + " | ".join(f"{mib(sum(v for v in r['pss_kib'].values() if v))}"
                                                 for r in z["runs"].values()) + " |")
        lines += ["", "How the large messages (64 KiB and more) went, as each process said at its end:", ""]
        for mode, r in z["runs"].items():
            lines += [f"- {way}" for way in r["ways"] if way.startswith(("extraction", "matching"))]
    if soak_text:
        lines += ["", soak_text]
    return "\n".join(lines) + "\n"


def plot(sizes: list[dict], out: Path) -> None:
    """Throughput per mode against the CPU bound, and each process's peak RSS, per size."""
    plt = pyplot()
    if plt is None:
        return
    fig, axes = plt.subplots(2, len(sizes), figsize=(6 * len(sizes), 8), squeeze=False)
    for i, z in enumerate(sizes):
        a, b = axes[0][i], axes[1][i]
        modes = list(z["runs"])
        a.bar(modes, [z["runs"][m]["fps"] for m in modes], color="tab:blue")
        a.axhline(z["bound"], color="tab:red", ls="--", label="CPU bound")
        a.axhline(0.8 * z["bound"], color="tab:red", ls=":", label="0.8 of it")
        a.set_ylabel("frames per second")
        a.set_title(f"{z['width']}x{z['height']}: throughput by shared-memory mode")
        a.legend()
        names = list(z["runs"][modes[0]]["peak_kib"])
        x = np.arange(len(names))
        for j, m in enumerate(modes):
            b.bar(x + j * 0.8 / len(modes), [(z["runs"][m]["peak_kib"].get(n) or 0) / 1024 for n in names],
                  0.8 / len(modes), label=m)
        b.set_xticks(x + 0.4 - 0.4 / len(modes), names, rotation=60, ha="right", fontsize=8)
        b.set_ylabel("peak resident memory (VmHWM), MiB")
        b.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=100)


def run(resolutions: list[tuple[int, int]], modes: list[str], frames: int | None, rounds: int, soak_frames: int,
        out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    payloads = {f"{w}x{h} raw frame": w * h * 3 for w, h in resolutions}
    payloads["features of 10,000 keypoints"] = 10_000 * (128 + 2 * 4)
    transport = transport_ms(payloads, modes)
    sizes = []
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in resolutions:
            n = frames or (18 if w * h <= 1920 * 1080 else 8)
            sizes.append(measure_size(w, h, modes, n, max(2, n // 4), rounds, Path(tmp)))
    soaked, soak_text = soak_real(soak_frames) if soak_frames else (None, None)
    (out / "fullsize.md").write_text(report(sizes, transport, soak_text))
    record = {"sizes": sizes, "transport_ms": transport}
    if soaked is not None:
        record["soak"] = {"frames": soaked.frames, "completed": soaked.completed, "dropped": soaked.dropped,
                          "passed": passed(soaked), "flat": memory_flat(soaked), "fps": soaked.fps,
                          "rss_kib_samples": [{"frames": n, "rss_kib": s} for n, s in soaked.samples]}
        plot_soak(soaked, out / "fullsize_soak.png")
    (out / "fullsize.json").write_text(json.dumps(record, indent=1) + "\n")
    plot(sizes, out / "fullsize.png")
    return out / "fullsize.md"


def resolution(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    if not (w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0):
        raise ValueError(f"'{text}' is not WIDTHxHEIGHT")
    return int(w), int(h)


def cmd_fullsize(args) -> int:
    """``moped bench fullsize`` (and ``python -m bench.bench_fullsize``)."""
    if not (EXAMPLE / "models").is_dir():
        print(f"bench fullsize: the real MOPED data is not at {EXAMPLE}; nothing to measure", file=sys.stderr)
        return 1
    try:
        resolutions = [resolution(t) for t in args.resolutions.split(",") if t.strip()]
    except ValueError as exc:
        print(f"moped bench fullsize: --resolutions: {exc}", file=sys.stderr)
        return 2
    modes = [m.strip() for m in args.memory_modes.split(",") if m.strip()]
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        print(f"moped bench fullsize: --memory-modes: '{unknown[0]}' is not one of {', '.join(MODES)}", file=sys.stderr)
        return 2
    path = run(resolutions, modes, args.fullsize_frames, max(1, args.fullsize_rounds), args.soak_frames,
               Path(args.out) if getattr(args, "out", None) else RESULTS)
    print(path.read_text())
    return 0


def add_options(p) -> None:
    p.add_argument("--resolutions", default=",".join(f"{w}x{h}" for w, h in RESOLUTIONS),
                   help="fullsize: frame sizes, WIDTHxHEIGHT,... (default 1920x1080,4000x3000)")
    p.add_argument("--memory-modes", default=",".join(MODES),
                   help="fullsize: zenoh shared-memory modes to compare (default buffers,zenoh,off)")
    p.add_argument("--fullsize-frames", type=int, help="fullsize: frames per size and mode (default 18 up to "
                                                       "1920x1080, 8 above)")
    p.add_argument("--fullsize-rounds", type=int, default=2,
                   help="fullsize: runs of each mode per size, the modes taking turns (default 2)")
    p.add_argument("--soak-frames", type=int, default=1000,
                   help="fullsize: real 1280x720 frames for the memory run (default 1000; 0: none)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_options(parser)
    parser.add_argument("--out", help="folder for fullsize.md, .json, .png (default bench/results)")
    parser.add_argument("--echo", nargs=2, metavar=("ENDPOINT", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo:
        echo(*args.echo)
        return 0
    return cmd_fullsize(args)


if __name__ == "__main__":
    raise SystemExit(main())
