"""Benchmark of the in-process pipeline on the real MOPED frames, everything measured in one run.

    python -m bench.bench_detect [--repeats N]

Reports plain OpenCV SIFT, ``extract_features`` and the full detect without its verification (``UNVERIFIED``)
against the full detect, timed interleaved per frame, the median of each step, and matching time and
detections for every matching mode on the same features (with the instances found: clearly visible ones
and the original's detections, ``bench.paper.real_recall``). Writes bench/results/detect.md and
bench/results/detect.png.
"""
from __future__ import annotations

import argparse
import collections
import os
import platform
import statistics
import time

import cv2

from common.detect.camera import load_camera
from common.detect.config import DetectorConfig, MATCHER_MODES
from common.detect.features import extract_features, read_image, to_gray
from common.detect.matching import MatchIndex, match_features
from common.models.database import load_database
from common.detect.pipeline import STEPS, Detector
from bench.data import EXAMPLE, RESULTS, run_on_real_data, progress, pyplot
from bench.paper import real_recall

ORIGINAL_2_THREADS_S = 2.2  # the original C++ library on this kind of machine (data README)
UNVERIFIED = {"verification.guided": False, "verification.max_position_sigma": 0}  # step 7 without verify_poses


def median(values) -> float:
    return statistics.median(values) if values else float("nan")


def found_share(recall: dict | None, key: str) -> str:
    """``real_recall``'s (found, of) as "found/of (share)"."""
    if recall is None:
        return "-"
    hit, of = recall[key]
    return f"{hit}/{of} ({hit / of:.2f})" if of else "-"


def run(repeats: int) -> str:
    db, errors = load_database(EXAMPLE / "models")
    camera = load_camera(EXAMPLE / "camera.yaml")
    images = {p.name: to_gray(read_image(str(p))) for p in sorted((EXAMPLE / "images").glob("*.jpg"))}
    config = DetectorConfig()
    detector = Detector(db, camera, config)
    unverified = Detector(db, camera, config.with_overrides(UNVERIFIED))
    detector.detect(next(iter(images.values())))  # warm-up (SIFT and FLANN first-call costs)

    plain = cv2.SIFT_create()  # the floor of any SIFT pipeline: OpenCV's SIFT with its defaults
    sift, extract, full, bare, steps = [], [], [], [], collections.defaultdict(list)
    found = {}
    load_before = os.getloadavg()[0]
    for r in range(repeats):
        for name, gray in images.items():  # interleaved per frame: the three see the same machine load
            progress(f"round {r + 1}/{repeats} {name}")
            t0 = time.perf_counter()
            plain.detectAndCompute(gray, None)
            sift.append((time.perf_counter() - t0) * 1000)
            t0 = time.perf_counter()
            extract_features(gray, config.extraction, camera)
            extract.append((time.perf_counter() - t0) * 1000)
            t0 = time.perf_counter()
            unverified.detect(gray)
            bare.append((time.perf_counter() - t0) * 1000)
            t0 = time.perf_counter()
            result = detector.detect(gray)
            full.append((time.perf_counter() - t0) * 1000)
            for step, ms in result.timings_ms.items():
                steps[step].append(ms)
            found[name] = sorted(o.model for o in result.objects)
    load_after = os.getloadavg()[0]

    modes = {}
    features = {name: extract_features(gray, config.extraction, camera) for name, gray in images.items()}
    variants = {mode: {"matching.mode": mode} for mode in MATCHER_MODES}
    variants = {"moped": variants.pop("moped"), "moped, kd-tree index": {"matching.index": "kdtree"}, **variants}
    for mode, overrides in variants.items():
        cfg = config.with_overrides(overrides)
        progress(f"matching mode {mode}")
        index = MatchIndex(db, cfg.matching)
        mode_detector = Detector(db, camera, cfg)
        times, counts, same, detected = [], [], 0, {}
        for name, f in features.items():
            for _ in range(max(1, repeats if cfg.matching.mode not in ("brute", "exact") else 1)):
                t0 = time.perf_counter()
                m = match_features(f, index)
                times.append((time.perf_counter() - t0) * 1000)
            counts.append(len(m))
            detected[name] = mode_detector.detect(images[name]).objects
            same += sorted(o.model for o in detected[name]) == found[name]
        modes[mode] = (median(times), statistics.mean(counts), same, real_recall(detected))

    sift_ms, extract_ms, full_ms, bare_ms = median(sift), median(extract), median(full), median(bare)
    lines = [
        "# In-process detect on the real MOPED frames",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, OpenCV {cv2.__version__}, "
        f"OpenCV threads {cv2.getNumThreads()}; {len(images)} frames x {repeats} rounds; "
        f"database {len(db.models)} models, {len(db.descriptors)} features. Load average (1 min) before / after "
        f"the timed rounds: {load_before:.2f} / {load_after:.2f} (other work on the machine slows both columns).",
        "",
        "| measure | median ms |",
        "|---|---|",
        f"| plain OpenCV SIFT (`cv2.SIFT_create().detectAndCompute(gray, None)`) | {sift_ms:.1f} |",
        f"| `extract_features` (SIFT, keypoints to arrays, undistortion) | {extract_ms:.1f} |",
        f"| full detect without verification (`{' '.join(f'{k}={v}' for k, v in UNVERIFIED.items())}`) | "
        f"{bare_ms:.1f} |",
        f"| full detect (7 steps) | {full_ms:.1f} |",
        *[f"| step: {s} | {median(steps[s]):.1f} |" for s in STEPS],
        "",
        f"Full detect / plain OpenCV SIFT: **{full_ms / sift_ms:.2f}x** (target <= 1.5x); full detect / "
        f"`extract_features`: {full_ms / extract_ms:.2f}x; `extract_features` / plain SIFT: "
        f"{extract_ms / sift_ms:.2f}x; full detect / detect without verification: {full_ms / bare_ms:.3f}x. "
        f"Each frame is timed four ways in turn, in one run. "
        f"Original C++ MOPED, 2 threads, same machine kind: {ORIGINAL_2_THREADS_S * 1000:.0f} ms per frame: "
        f"this is **{ORIGINAL_2_THREADS_S * 1000 / full_ms:.1f}x** faster (target >= 8x).",
        "",
        "| matching mode | median match ms | matches per frame | frames with the same detections as moped "
        "| clearly visible instances found | original's detections found |",
        "|---|---|---|---|---|---|",
        *[f"| {mode} | {ms:.1f} | {n:.0f} | {same}/{len(images)} | {found_share(rec, 'clear')} | "
          f"{found_share(rec, 'original')} |" for mode, (ms, n, same, rec) in modes.items()],
        "",
    ]
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "detect.md").write_text("\n".join(lines))
    plot(steps, sift_ms, modes)
    return "\n".join(lines)


def plot(steps, sift_ms, modes) -> None:
    plt = pyplot()
    if plt is None:
        return
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    names = list(STEPS)
    a.bar(names, [median(steps[s]) for s in names], color="tab:blue")
    a.axhline(sift_ms * 0.5, color="tab:red", ls="--", label="half of SIFT alone")
    a.set_ylabel("median ms")
    a.set_title("detect: time per step")
    a.legend()
    b.bar(list(modes), [v[0] for v in modes.values()], color="tab:green")
    b.set_yscale("log")
    b.set_ylabel("median match ms (log)")
    b.set_title("matching modes, 14 models")
    fig.tight_layout()
    fig.savefig(RESULTS / "detect.png", dpi=100)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    return run_on_real_data(run, args.repeats)


if __name__ == "__main__":
    raise SystemExit(main())
