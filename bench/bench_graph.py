"""Benchmark of the zenoh graph against the in-process pipeline on the real MOPED frames, in one run.

    python -m bench.bench_graph [--rounds N]

Measures: latency per frame in process and through the graph (one frame at a time, OpenCV threads on every
core), throughput one frame at a time and pipelined (4 frames in flight; 1 or 2 extraction replicas) with
the same stage settings (one OpenCV thread per stage), and the CPU bound
(cores / single-threaded CPU seconds of one frame, summed over the steps). Writes bench/results/graph.md
and graph.png.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import yaml

from common.detect.camera import load_camera
from common.detect.config import DetectorConfig
from common.detect.features import read_image
from common.models.database import load_database
from common.detect.pipeline import Detector
from bench.data import EXAMPLE, RESULTS, ROOT, run_on_real_data, progress, pyplot



def in_process(images: list[Path], rounds: int) -> tuple[float, float]:
    """Median latency (decode + detect, ms) with every core, and single-threaded CPU seconds per frame."""
    db, _ = load_database(EXAMPLE / "models")
    camera = load_camera(EXAMPLE / "camera.yaml")
    detector = Detector(db, camera)
    detector.detect(read_image(str(images[0])))
    latencies = []
    for r in range(rounds):
        for p in images:
            t0 = time.perf_counter()
            detector.detect(read_image(str(p)))
            latencies.append((time.perf_counter() - t0) * 1000)
    progress("in-process latency done; now single-threaded CPU time")
    return statistics.median(latencies), cpu_seconds_per_frame(db, camera, images, rounds)


def cpu_seconds_per_frame(db, camera, images: list[Path], rounds: int = 1) -> float:
    """Median CPU seconds of one frame's decode + detect on one thread (OpenCV, matching and the pipeline's
    clusters): the CPU bound of a graph on N cores is N / this."""
    cv2.setNumThreads(1)
    single = Detector(db, camera, DetectorConfig(threads=1).with_overrides({"matching.threads": 1}))
    cpu = []
    for r in range(rounds):
        for p in images:
            c0 = time.process_time()
            single.detect(read_image(str(p)))
            cpu.append(time.process_time() - c0)
    cv2.setNumThreads(os.cpu_count() or 1)
    return statistics.median(cpu)


def dataflow_file(path: Path, window: int = 4, extractors: int = 1, workers: int = 2) -> Path:
    """The shipped dataflow.yaml with the source's window and the extraction and worker replicas changed,
    written to ``path``."""
    flow = copy.deepcopy(yaml.safe_load((ROOT / "dataflow.yaml").read_text()))
    for node in flow["nodes"]:
        if node["id"] == "source":
            node["queue_size"] = window
        if node["id"] == "extraction":
            node["replicas"] = extractors
        if node["id"] in ("coarse", "fine"):
            node["replicas"] = workers
    path.write_text(yaml.safe_dump(flow))
    return path


def graph_run(images_dir: Path, window: int, extractors: int, cv_threads: int, workers: int = 2) -> dict:
    """One ``moped launch`` over the frames in ``images_dir``; latency from the results, throughput from
    their arrival times."""
    fd, name = tempfile.mkstemp(suffix=".yaml")
    os.close(fd)
    f = dataflow_file(Path(name), window, extractors, workers)
    cmd = [sys.executable, "-m", "launcher.cli", "launch", str(f), "--listen", "tcp/127.0.0.1:0", "--json",
           "--models", str(EXAMPLE / "models"), "--camera", str(EXAMPLE / "camera.yaml"),
           "--source", f"images:{images_dir}", "--cv-threads", str(cv_threads)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    arrivals, latencies = [], []
    for line in proc.stdout:
        arrivals.append(time.perf_counter())
        latencies.append(json.loads(line)["latency_ms"])
    proc.wait()
    f.unlink()
    n = len(arrivals)
    fps = (n - 1) / (arrivals[-1] - arrivals[0]) if n > 1 else float("nan")
    return {"frames": n, "fps": fps, "latency_ms": statistics.median(latencies)}


def run(rounds: int) -> str:
    images = sorted((EXAMPLE / "images").glob("*.jpg"))
    latency_in, cpu_s = in_process(images, rounds)
    cores = os.cpu_count() or 1
    bound = cores / cpu_s
    with tempfile.TemporaryDirectory() as tmp:
        frames = Path(tmp)
        for r in range(rounds):
            for i, p in enumerate(images):
                (frames / f"r{r}_{i}.jpg").symlink_to(p)
        runs = {}
        for label, window, extractors, threads in [("one frame at a time, OpenCV threads on every core", 1, 1, cores),
                                                   ("one frame at a time", 1, 1, 1),
                                                   ("pipelined, 4 in flight", 4, 1, 1),
                                                   ("pipelined, 2 extraction replicas", 4, 2, 1)]:
            progress(f"graph: {label}")
            runs[label] = graph_run(frames, window, extractors, threads)
        scaling = {}
        for workers in (1, 2, 4):
            progress(f"graph: {workers} coarse and fine workers, one frame at a time")
            scaling[workers] = graph_run(frames, 1, 1, cores, workers)
    fastest_single = runs["one frame at a time, OpenCV threads on every core"]
    one = runs["one frame at a time"]
    best = max(r["fps"] for k, r in runs.items() if k.startswith("pipelined"))
    lines = [
        "# The zenoh graph against the in-process pipeline (real MOPED frames)",
        "",
        f"{cores} cores; {len(images)} frames x {rounds} rounds; OpenCV {cv2.__version__}.",
        "",
        "| run | frames | median latency ms | frames per second |",
        "|---|---|---|---|",
        f"| in process (decode + detect, all cores) | {len(images) * rounds} | {latency_in:.0f} | {1000 / latency_in:.2f} |",
        *[f"| graph: {k} | {r['frames']} | {r['latency_ms']:.0f} | {r['fps']:.2f} |" for k, r in runs.items()],
        f"| CPU bound: {cores} cores / {cpu_s:.3f} CPU-s per frame (single-threaded, all steps) | | | {bound:.2f} |",
        "",
        f"- graph latency / in-process latency (both with OpenCV threads on every core): "
        f"**{fastest_single['latency_ms'] / latency_in:.2f}x** (target <= 1.2x)",
        f"- pipelined / one-at-a-time throughput, same stage settings (one OpenCV thread per stage): "
        f"**{best / one['fps']:.2f}x** (target >= 1.3x); against one at a time with OpenCV threads on every "
        f"core: {best / fastest_single['fps']:.2f}x",
        f"- pipelined throughput / CPU bound: **{best / bound:.2f}** (target >= 0.8)",
        "",
        "Workers (the paper's Fig. 9, through the graph): one frame at a time, N coarse and N fine workers.",
        "",
        "| workers | median latency ms | frames per second |",
        "|---|---|---|",
        *[f"| {w} | {r['latency_ms']:.0f} | {r['fps']:.2f} |" for w, r in scaling.items()],
        "",
    ]
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "graph.md").write_text("\n".join(lines))
    plot(latency_in, runs, bound, scaling)
    return "\n".join(lines)


def plot(latency_in: float, runs: dict, bound: float, scaling: dict) -> None:
    """bench/results/graph.png: throughput of each run against the CPU bound, and latency per worker count."""
    plt = pyplot()
    if plt is None:
        return
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4))
    names = ["in process", *[k.replace(", ", "\n") for k in runs]]
    a.barh(names, [1000 / latency_in, *[r["fps"] for r in runs.values()]], color="tab:blue")
    a.axvline(bound, color="tab:red", ls="--", label="CPU bound")
    a.set_xlabel("frames per second")
    a.legend()
    a.set_title("throughput")
    b.plot(list(scaling), [r["latency_ms"] for r in scaling.values()], "o-")
    b.set_xlabel("coarse and fine workers")
    b.set_ylabel("median latency ms")
    b.set_title("one frame at a time (Fig. 9)")
    fig.tight_layout()
    fig.savefig(RESULTS / "graph.png", dpi=100)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="times each real frame is sent")
    args = parser.parse_args()
    return run_on_real_data(run, args.rounds)


if __name__ == "__main__":
    raise SystemExit(main())
