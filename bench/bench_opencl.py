"""Benchmark of exact OpenCL matching against the CPU matchers over database sizes, in one run.

    python -m bench.bench_opencl [--quick] [--repeats N]

Matches the real frames' features against the 14 real models and against 20 to 200 models (the real ones
plus copies with perturbed descriptors) with FLANN ``moped``, ``posesec``, numpy ``brute`` (exact 2-NN per
model), numpy ``exact`` (the ``moped`` rule on the exact k-NN) and ``opencl`` (``exact`` on OpenCL), checks
that ``opencl`` returns exactly ``exact``'s matches, and measures OpenCV's OpenCL (T-API) paths for feature
extraction. Writes bench/results/opencl.md and bench/results/opencl.png.
"""
from __future__ import annotations

import argparse
import glob
import os
import platform
import statistics
import sys
import time

import cv2
import numpy as np

from common.detect.camera import load_camera
from common.detect.config import MatchingConfig
from common.detect.features import extract_features, read_image, to_gray
from common.detect.matching import MatchIndex, match_features
from common.models.database import Model, ModelDatabase, load_database
from common.detect.opencl_matching import choose_device
from bench.data import EXAMPLE, RESULTS, progress, pyplot

MODES = ("moped", "posesec", "brute", "exact", "opencl")
LABELS = {"moped": "FLANN moped (k=4)", "posesec": "FLANN posesec", "brute": "numpy brute",
          "exact": "numpy exact (k=4)", "opencl": "OpenCL exact (k=4)"}


def replicated(db: ModelDatabase, n: int, seed: int = 0) -> ModelDatabase:
    """The real models, then copies of them (cycling) with every descriptor value moved by up to +-8."""
    rng = np.random.default_rng(seed)
    models = list(db.models)
    for i in range(n - len(models)):
        m = db.models[i % len(db.models)]
        noise = rng.integers(-8, 9, m.descriptors.shape)
        models.append(Model(f"{m.name}~{i // len(db.models) + 1}", m.points,
                            np.clip(m.descriptors.astype(int) + noise, 0, 255).astype(np.uint8), m.bbox))
    return ModelDatabase(models)


def time_matching(db: ModelDatabase, features: list, repeats: int) -> dict:
    """Per mode: index build ms, match ms (the median over frames of each frame's best of ``repeats``: the
    cores are shared, the best run is the least disturbed one) and the matches of each frame."""
    out = {}
    for mode in MODES:
        t0 = time.perf_counter()
        index = MatchIndex(db, MatchingConfig(mode=mode, index="kdtree"))  # the FLANN columns, as measured
        build = (time.perf_counter() - t0) * 1000
        match_features(features[0], index)  # warm-up: first-call costs (kernel launch, caches)
        times, matches = [], []
        for f in features:
            best = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                m = match_features(f, index)
                best = min(best, (time.perf_counter() - t0) * 1000)
            times.append(best)
            matches.append(m)
        out[mode] = (build, statistics.median(times), matches)
        progress(f"{len(db.models)} models, {mode}: {out[mode][1]:.0f} ms")
    return out


def same_matches(a: list, b: list) -> bool:
    return all(np.array_equal(x.query, y.query) and np.array_equal(x.row, y.row) for x, y in zip(a, b))


def median_ms(fn, repeats: int = 5) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


def extraction_rows(gray: np.ndarray) -> list[str]:
    """SIFT and a Gaussian/DoG octave on numpy arrays and on UMats (OpenCV's OpenCL path), if it has a device.

    The pip OpenCV loads libOpenCL at run time: pyopencl's wheel ships one, already initialised by
    ``choose_device`` (the ICD loader finds PoCL beside it only after pyopencl's import).
    """
    device = choose_device()[0]
    if device is None:
        return ["| (no OpenCL device) | | |"]
    import pyopencl
    lib = glob.glob(os.path.join(os.path.dirname(pyopencl.__file__), ".libs", "libOpenCL*"))
    if lib:
        os.environ.setdefault("OPENCV_OPENCL_RUNTIME", lib[0])
    if not device.type & pyopencl.device_type.GPU:
        os.environ.setdefault("OPENCV_OPENCL_DEVICE", ":CPU:")  # OpenCV takes only GPUs by default
    if not cv2.ocl.haveOpenCL():
        return ["| (OpenCV found no OpenCL device) | | |"]
    cv2.ocl.setUseOpenCL(True)
    device = cv2.ocl.Device.getDefault().name()
    sift = cv2.SIFT_create()
    umat = cv2.UMat(gray)
    kp_cpu, d_cpu = sift.detectAndCompute(gray, None)
    kp_ocl, d_ocl = sift.detectAndCompute(umat, None)
    d_ocl = d_ocl.get() if isinstance(d_ocl, cv2.UMat) else d_ocl
    same = len(kp_cpu) == len(kp_ocl) and np.array_equal(d_cpu, d_ocl)
    sigmas = (1.226, 1.545, 1.946, 2.452, 3.090)  # SIFT's incremental blurs of one octave (3 layers)

    def octave(image):
        levels = [image]
        for s in sigmas:
            levels.append(cv2.GaussianBlur(levels[-1], (0, 0), s))
        return [cv2.subtract(b, a) for a, b in zip(levels[:-1], levels[1:])]

    f32 = gray.astype(np.float32)
    uf32 = cv2.UMat(f32)
    return [
        f"| SIFT detectAndCompute, {len(kp_cpu)} keypoints (identical output: {'yes' if same else 'no'}) | "
        f"{median_ms(lambda: sift.detectAndCompute(gray, None)):.1f} | "
        f"{median_ms(lambda: sift.detectAndCompute(umat, None)):.1f} |",
        f"| Gaussian pyramid + DoG, first octave (6 levels, 5 differences), float32, with read-back | "
        f"{median_ms(lambda: octave(f32)):.1f} | {median_ms(lambda: [d.get() for d in octave(uf32)]):.1f} |",
        f"| OpenCV OpenCL device | | {device} |",
    ]


def run(quick: bool, repeats: int) -> str:
    base, errors = load_database(EXAMPLE / "models")
    camera = load_camera(EXAMPLE / "camera.yaml")
    paths = sorted((EXAMPLE / "images").glob("*.jpg"))[::2][:1 if quick else 3]
    grays = [to_gray(read_image(str(p))) for p in paths]
    features = [extract_features(g, camera=camera) for g in grays]
    sizes = [14, 50] if quick else [14, 20, 50, 100, 200]
    device, reason = choose_device()
    if device is None:
        progress(f"{reason}: the opencl column is numpy exact")
    results, load_start = {}, os.getloadavg()[0]
    for n in sizes:
        db = base if n == len(base.models) else replicated(base, n)
        results[n] = (len(db.descriptors), time_matching(db, features, repeats))

    lines = [
        "# Exact OpenCL matching against the CPU matchers",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared with other work: "
        f"1-minute load average {load_start:.1f} at the start, {os.getloadavg()[0]:.1f} at the end), OpenCV {cv2.__version__}, numpy {np.__version__}; "
        f"OpenCL device: {device.platform.name.strip() + ': ' + device.name.strip() if device else reason} "
        "(PoCL on the CPU cores; no GPU was available). "
        f"{len(features)} frame(s) ({', '.join(p.name for p in paths)}, {', '.join(str(len(f)) for f in features)} "
        f"features); ms of `match_features`: median over the frames of each frame's best of {repeats} runs, after a "
        "warm-up; databases beyond "
        "14 models add copies of the real models with each descriptor value moved by up to +-8.",
        "",
        "| models | features | " + " | ".join(f"{LABELS[m]} ms" for m in MODES)
        + " | OpenCL = exact (same matches) | index build ms (moped / posesec) |",
        "|---|---|" + "---|" * len(MODES) + "---|---|",
    ]
    for n, (nf, res) in results.items():
        same = same_matches(res["opencl"][2], res["exact"][2])
        lines.append(f"| {n} | {nf} | " + " | ".join(f"{res[m][1]:.0f}" for m in MODES)
                     + f" | {'yes' if same else 'NO'} | {res['moped'][0]:.0f} / {res['posesec'][0]:.0f} |")
    progress("extraction on OpenCV's OpenCL path")
    lines += [
        "",
        f"Feature extraction on {paths[0].name} ({grays[0].shape[1]}x{grays[0].shape[0]}), median of 5:",
        "",
        "| step | numpy array ms | UMat (OpenCL) ms |",
        "|---|---|---|",
        *extraction_rows(grays[0]),
        "",
    ]
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "opencl.md").write_text("\n".join(lines))
    plot(results)
    return "\n".join(lines)


def plot(results: dict) -> None:
    plt = pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    features = [nf for nf, _ in results.values()]
    for mode in MODES:
        ax.plot(features, [res[mode][1] for _, res in results.values()], marker="o", label=LABELS[mode])
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("database features")
    ax.set_ylabel("median match ms per frame")
    ax.set_title("matching: OpenCL (PoCL, CPU) vs CPU matchers")
    ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / "opencl.png", dpi=100)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one frame, 14 and 50 models")
    parser.add_argument("--repeats", type=int, default=2, help="runs per frame and mode (the best counts)")
    args = parser.parse_args()
    if not (EXAMPLE / "models").is_dir():
        print(f"bench: the real MOPED data is not at {EXAMPLE}; nothing to measure", file=sys.stderr)
        return 1
    print(run(args.quick, args.repeats))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
