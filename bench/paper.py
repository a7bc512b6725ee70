"""The paper's benchmarks (sections IV-VII), run in-process on the project's pipeline.

- ``rotation``: cluttered piles of up to 400 cards, 5 to 80 models per image, at five resolutions (Fig. 13 left).
- ``scale``: matching time and latency against database size for every matching mode (Fig. 5, Fig. 13 right).
- ``zoom``: a board of 160 cards from 1100 mm to 300 mm (Fig. 14), SIFT against ORB and AKAZE (Table I).
- ``movie``: a synthetic moving-camera movie and the real example frames; on a subset, correspondences per
  matching mode (Table II), single against double pass (Fig. 6) and 1, 2, 4 pose-estimation threads (Fig. 9).

Each ``bench_*`` function takes a ``Sizes`` and an ``emit`` callback (one dict per measurement) and returns
its section of the report.
"""
from __future__ import annotations

import importlib.util
import statistics
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from common.detect.camera import load_camera
from common.detect.config import DetectorConfig
from common.detect.features import read_image
from common.models.database import load_database
from common.detect import matching
from common.detect.pipeline import Detector

from .card_cache import card_database as cached_card_database
from .detectors import BinaryDetector, single_pass
from .metrics import Score, score
from .data import EXAMPLE, ROOT
from .scenes import (ZOOM_CARD_WIDTH, camera_for, card_database, card_face, movie_frame, movie_table, render,
                     rotation_cards, zoom_cards)

RESOLUTIONS = [(1400, 1050), (1000, 750), (700, 525), (500, 375), (350, 262)]
# Rotation piles hold many slivers of mostly hidden cards whose poses are poorly constrained: stricter
# final checks than the defaults (tuned on the real frames) keep those out. Other benchmarks use defaults.
ROTATION_OVERRIDES = {"filter.min_coverage": 0.1, "fine.min_inliers": 12}
MODES = [("moped k=4", {"matching.mode": "moped"}), ("moped k=30", {"matching.mode": "moped", "matching.k": 30}),
         ("moped k=90", {"matching.mode": "moped", "matching.k": 90}), ("simple", {"matching.mode": "simple"}),
         ("posesec", {"matching.mode": "posesec"}), ("brute", {"matching.mode": "brute"})]


@dataclass
class Sizes:
    """How much of each benchmark to run."""
    rotation_images: int = 12
    rotation_db: int = 100
    resolutions: list = field(default_factory=lambda: list(RESOLUTIONS))
    scale_db: list = field(default_factory=lambda: [20, 50, 100, 200])
    scale_scene_models: int = 20   # the scale images hold the first models only (at most the smallest database)
    scale_modes: list | None = None  # names for ``select_modes``; None: every mode
    scale_overrides: dict = field(default_factory=dict)  # more configuration for every scale mode (--set)
    jobs: int = 1                    # card models built at a time (worker processes)
    scale_images: int = 2
    scale_resolution: tuple = (1400, 1050)
    zoom_distances: list = field(default_factory=lambda: [1.1, 1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3])
    zoom_resolution: tuple = (1400, 1050)
    zoom_models: int = 80     # the board's faces (160 cards: each face 160 / zoom_models times)
    movie_resolution: tuple = (1280, 720)
    movie_frames: int = 300
    movie_db: int = 60
    movie_subset: int = 12
    real_modes: bool = True   # every matching mode on the real frames, or moped alone
    repeats: int = 3


FULL = Sizes()
QUICK = Sizes(rotation_images=2, rotation_db=40, resolutions=[(1000, 750), (500, 375)], scale_db=[10, 30],
              scale_scene_models=10,
              scale_images=1, scale_resolution=(1000, 750), zoom_distances=[1.1, 0.7, 0.3], movie_frames=6,
              movie_db=30, movie_subset=2, real_modes=False, repeats=1)


def select_modes(names: list[str] | None) -> list[tuple[str, dict]]:
    """The ``MODES`` named: a matcher mode (``moped`` is all three k), or one row as ``moped-k4`` / ``moped k=4``."""
    if not names:
        return list(MODES)
    out = []
    for name in names:
        rows = [(label, o) for label, o in MODES if name in (label, label.replace(" k=", "-k"), o["matching.mode"])]
        if not rows:
            choices = sorted({o["matching.mode"] for _, o in MODES} | {label.replace(" k=", "-k") for label, _ in MODES})
            raise ValueError(f"unknown scale mode '{name}' (choose from {', '.join(choices)})")
        out += [r for r in rows if r not in out]
    return out


def progress(text: str) -> None:
    print(f"[bench] {text}", file=sys.stderr, flush=True)


def med(values) -> float:
    values = list(values)
    return float(statistics.median(values)) if values else float("nan")


def res_name(size) -> str:
    return f"{size[0]}x{size[1]}"


def _timed(detector, image, repeats: int):
    """The result of the run with the median latency out of ``repeats``."""
    runs = sorted((detector.detect(image) for _ in range(repeats)), key=lambda r: r.latency_ms)
    return runs[len(runs) // 2]


def rotation_scenes(n: int, db_models: int, seed0: int = 0):
    """``n`` Rotation piles: instances from 25 to 400 (log-spaced), 5 to min(80, db) models each."""
    counts = np.geomspace(25, 400, n).round().astype(int) if n > 1 else [100]
    out = []
    for i, count in enumerate(counts):
        rng = np.random.default_rng([seed0, i])
        m = int(rng.integers(5, min(80, db_models, count) + 1))
        models = [int(s) for s in rng.choice(db_models, m, replace=False)]
        out.append((seed0 * 1000 + i, int(count), m, rotation_cards(seed0 * 1000 + i, int(count), models)))
    return out


def bench_rotation(sz: Sizes, emit) -> dict:
    db = card_database(sz.rotation_db)
    config = DetectorConfig().with_overrides(ROTATION_OVERRIDES)
    scenes = rotation_scenes(sz.rotation_images, sz.rotation_db)
    rows = []
    for size in sz.resolutions:
        camera = camera_for(size)
        detector = Detector(db, camera, config)
        total, lat, steps, feats = Score(), [], {}, []
        for k, (seed, count, m, cards) in enumerate(scenes):
            progress(f"rotation {res_name(size)} image {k + 1}/{len(scenes)}: {count} instances, {m} models")
            frame = render(cards, camera, seed)
            if k == 0:
                detector.detect(frame.image)  # warm-up
            result = detector.detect(frame.image)
            total.add(score(result.objects, frame.truth))
            lat.append(result.latency_ms)
            feats.append(result.counts["features"])
            for s, ms in result.timings_ms.items():
                steps.setdefault(s, []).append(ms)
        row = {"benchmark": "rotation", "mode": config.matching.mode, "db_models": len(db.models),
               "db_features": len(db.descriptors), "resolution": res_name(size), "images": len(scenes),
               "features": med(feats), "match_ms": med(steps["match"]), "extract_ms": med(steps["extract"]),
               "latency_ms": med(lat), "fps": 1000.0 / statistics.mean(lat),
               "steps_ms": {s: med(v) for s, v in steps.items()}, **total.summary()}
        emit(row)
        rows.append(row)
    return {"rows": rows, "overrides": ROTATION_OVERRIDES,
            "instances": [c for _, c, _, _ in scenes], "models": [m for _, _, m, _ in scenes]}


def bench_scale(sz: Sizes, emit) -> dict:
    """Fig. 5 and Fig. 13 (right): the same images (models from the smallest database only), growing database."""
    size = sz.scale_resolution
    camera = camera_for(size)
    small = min(sz.scale_scene_models, *sz.scale_db)
    modes = select_modes(sz.scale_modes)
    matching.build_progress = progress  # an index build at 1,000 models takes minutes
    frames = []
    for i in range(sz.scale_images):
        rng = np.random.default_rng([77, i])
        models = [int(s) for s in rng.permutation(small)]
        frames.append(render(rotation_cards(500 + i, 100, models), camera, 500 + i))
    rows = []
    for n in sz.scale_db:
        db = cached_card_database(n, jobs=sz.jobs, progress=progress)
        for label, overrides in modes:
            progress(f"scale {n} models ({len(db.descriptors)} features), {label}")
            config = DetectorConfig().with_overrides({**ROTATION_OVERRIDES, **overrides, **sz.scale_overrides})
            t0 = time.perf_counter()
            detector = Detector(db, camera, config)
            build_ms = (time.perf_counter() - t0) * 1000
            slow = overrides["matching.mode"] in ("posesec", "brute")
            total, match, lat, counts = Score(), [], [], []
            if not slow:
                detector.detect(frames[0].image)  # warm-up
            for frame in frames:
                result = _timed(detector, frame.image, 1 if slow else sz.repeats)
                total.add(score(result.objects, frame.truth))
                match.append(result.timings_ms["match"])
                lat.append(result.latency_ms)
                counts.append(result.counts["matches"])
            row = {"benchmark": "scale", "mode": label, "db_models": n, "db_features": len(db.descriptors),
                   "resolution": res_name(size), "images": len(frames), "build_ms": build_ms,
                   "match_ms": med(match), "latency_ms": med(lat), "matches": med(counts), **total.summary()}
            emit(row)
            rows.append(row)
    return {"rows": rows, "scene_models": small, "overrides": sz.scale_overrides}


def bench_zoom(sz: Sizes, emit) -> dict:
    """Fig. 14 and Table I: the board from far to near, with SIFT and with the binary detectors."""
    size = sz.zoom_resolution
    camera = camera_for(size)
    db = card_database(sz.zoom_models, ZOOM_CARD_WIDTH)
    detectors = {"sift": Detector(db, camera)}
    faces = [(f"card{s:04d}", card_face(s), ZOOM_CARD_WIDTH) for s in range(sz.zoom_models)]
    for kind in ("orb", "akaze"):
        progress(f"zoom: building the {kind} database")
        detectors[kind] = BinaryDetector(kind, faces, camera)
    rows = []
    for i, distance in enumerate(sz.zoom_distances):
        progress(f"zoom {distance * 1000:.0f} mm")
        frame = render(zoom_cards(distance, sz.zoom_models), camera, 900 + i)
        in_view = sum(t.visible > 0 for t in frame.truth)
        for kind, detector in detectors.items():
            if i == 0:
                detector.detect(frame.image)  # warm-up
            result = _timed(detector, frame.image, sz.repeats if kind == "sift" else 1)
            s = score(result.objects, frame.truth)
            db_features = len(db.descriptors) if kind == "sift" else detector.features
            row = {"benchmark": "zoom", "detector": kind, "mode": "moped" if kind == "sift" else "lsh 2-NN",
                   "db_models": sz.zoom_models, "db_features": db_features, "resolution": res_name(size),
                   "distance_mm": round(distance * 1000), "in_view": in_view, "features": result.counts["features"],
                   "extract_ms": result.timings_ms["extract"], "match_ms": result.timings_ms.get("match", 0.0),
                   "latency_ms": result.latency_ms, "steps_ms": result.timings_ms, **s.summary()}
            emit(row)
            rows.append(row)
    return {"rows": rows}


def _real_expectations():
    """tests/real_data.py's table of what a person sees in the six frames (None without pytest)."""
    path = ROOT / "tests" / "real_data.py"
    if importlib.util.find_spec("pytest") is None or not path.is_file():
        return None
    spec = importlib.util.spec_from_file_location("bench_real_data", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _real_score(found: list[str], clear: dict, at_most: dict) -> tuple[int, int, int, int]:
    """(found clear instances, clear instances, plausible detections, detections) for one real frame."""
    counts = {m: found.count(m) for m in set(found)}
    hit = sum(min(counts.get(m, 0), n) for m, n in clear.items())
    plausible = sum(min(n, at_most.get(m, 0)) for m, n in counts.items())
    return hit, sum(clear.values()), plausible, len(found)


def real_recall(detections: dict) -> dict | None:
    """Instances found on the real frames, from ``detections`` {image name: [Detection]}: "clear", the clearly
    visible instances of tests/real_data.py found, and "original", the original's detections
    (original-detections.tsv) with one of ours of that model within 5 cm (each of ours used once, the
    original's strongest first, as tests/test_detect_real.py pairs them); each as (found, of). None without
    the table."""
    expectations = _real_expectations()
    if expectations is None:
        return None
    hit = clear = 0
    for name, objects in detections.items():
        a, b, _, _ = _real_score([o.model for o in objects], expectations.CLEARLY_VISIBLE[name],
                                 expectations.AT_MOST[name])
        hit, clear = hit + a, clear + b
    paired = total = 0
    for name, originals in expectations.read_original_detections().items():
        if name not in detections:
            continue
        ours = list(range(len(detections[name])))
        for model, t, _, _ in sorted(originals, key=lambda o: -o[3]):
            total += 1
            near = [i for i in ours if detections[name][i].model == model
                    and np.linalg.norm(detections[name][i].tvec - np.asarray(t)) < 0.05]
            if near:
                ours.remove(near[0])
                paired += 1
    return {"clear": (hit, clear), "original": (paired, total)}


def bench_movie(sz: Sizes, emit) -> dict:
    out = {"synthetic": [], "real": [], "modes": [], "passes": [], "threads": []}
    size = sz.movie_resolution
    camera = camera_for(size)
    db = card_database(sz.movie_db)
    table = movie_table(3, models=min(40, sz.movie_db))
    detector = Detector(db, camera)
    total, lat, steps = Score(), [], {}
    subset_idx = set(np.linspace(0, sz.movie_frames - 1, sz.movie_subset).round().astype(int))
    subset, max_view = [], 0
    wall = 0.0
    for i in range(sz.movie_frames):
        frame = movie_frame(table, i, sz.movie_frames, camera, 3)
        if i == 0:
            detector.detect(frame.image)  # warm-up
        if i % 25 == 0:
            progress(f"movie frame {i + 1}/{sz.movie_frames}")
        t0 = time.perf_counter()
        result = detector.detect(frame.image)
        wall += time.perf_counter() - t0
        total.add(score(result.objects, frame.truth))
        lat.append(result.latency_ms)
        max_view = max(max_view, sum(t.visible >= 0.5 for t in frame.truth))
        for s, ms in result.timings_ms.items():
            steps.setdefault(s, []).append(ms)
        if i in subset_idx:
            subset.append(frame)
    row = {"benchmark": "movie", "movie": "synthetic", "mode": "moped", "db_models": len(db.models),
           "db_features": len(db.descriptors), "resolution": res_name(size), "frames": sz.movie_frames,
           "max_instances": max_view, "latency_ms": statistics.mean(lat),
           "latency_sd_ms": statistics.pstdev(lat), "fps": sz.movie_frames / wall,
           "match_ms": statistics.mean(steps["match"]), "steps_ms": {s: statistics.mean(v) for s, v in steps.items()},
           **total.summary()}
    emit(row)
    out["synthetic"].append(row)

    for label, overrides in [m for m in MODES if m[0] in ("moped k=4", "simple", "posesec", "brute")]:
        progress(f"movie subset: matching mode {label}")
        d = Detector(db, camera, DetectorConfig().with_overrides(overrides))
        out["modes"].append(_subset_row("modes", label, d, subset, db, size, emit, d.detect))
    progress("movie subset: single against double pass")
    for label, fn in (("double pass", detector.detect), ("single pass", lambda im: single_pass(detector, im))):
        out["passes"].append(_subset_row("passes", label, detector, subset, db, size, emit, fn))
    for threads in (1, 2, 4):
        progress(f"movie subset: {threads} pose-estimation threads")
        d = Detector(db, camera, DetectorConfig().with_overrides({"threads": threads}))
        out["threads"].append(_subset_row("threads", f"{threads} threads", d, subset, db, size, emit, d.detect))

    expectations = _real_expectations()
    if (EXAMPLE / "models").is_dir() and expectations is not None:
        out["real"] = _real_movie(sz, emit, expectations)
    else:
        progress(f"real frames not found at {EXAMPLE} (or pytest missing): skipped")
    return out


def _subset_row(part, label, detector, frames, db, size, emit, fn) -> dict:
    total, lat, pose, match, counts = Score(), [], [], [], {}
    fn(frames[0].image)  # warm-up
    for frame in frames:
        result = fn(frame.image)
        total.add(score(result.objects, frame.truth))
        lat.append(result.latency_ms)
        match.append(result.timings_ms["match"])
        pose.append(sum(result.timings_ms.get(s, 0.0) for s in ("coarse", "fine", "pose")))
        for k, v in result.counts.items():
            counts.setdefault(k, []).append(v)
    row = {"benchmark": f"movie-{part}", "movie": "synthetic", "variant": label,
           "mode": detector.config.matching.mode, "threads": detector.config.threads, "db_models": len(db.models),
           "db_features": len(db.descriptors), "resolution": res_name(size), "frames": len(frames),
           "latency_ms": statistics.mean(lat), "pose_ms": statistics.mean(pose),
           "match_ms": statistics.mean(match),
           "counts": {k: statistics.mean(v) for k, v in counts.items()}, **total.summary()}
    emit(row)
    return row


def _real_movie(sz: Sizes, emit, expectations) -> list[dict]:
    db, _ = load_database(EXAMPLE / "models")
    camera = load_camera(EXAMPLE / "camera.yaml")
    images = {p.name: read_image(str(p)) for p in sorted((EXAMPLE / "images").glob("*.jpg"))}
    rows = []
    for label, overrides in [m for m in MODES if m[0] in ("moped k=4", "simple", "posesec", "brute")
                             and (sz.real_modes or m[0] == "moped k=4")]:
        progress(f"real frames: matching mode {label}")
        detector = Detector(db, camera, DetectorConfig().with_overrides(overrides))
        detector.detect(next(iter(images.values())))  # warm-up
        hit = clear = plausible = found = 0
        lat, match, counts = [], [], {}
        t0 = time.perf_counter()
        for name, image in images.items():
            result = detector.detect(image)
            a, b, c, d = _real_score([o.model for o in result.objects], expectations.CLEARLY_VISIBLE[name],
                                     expectations.AT_MOST[name])
            hit, clear, plausible, found = hit + a, clear + b, plausible + c, found + d
            lat.append(result.latency_ms)
            match.append(result.timings_ms["match"])
            for k, v in result.counts.items():
                counts.setdefault(k, []).append(v)
        wall = time.perf_counter() - t0
        row = {"benchmark": "movie-real", "movie": "real", "mode": label, "db_models": len(db.models),
               "db_features": len(db.descriptors), "resolution": res_name(image.shape[1::-1]), "frames": len(images),
               "latency_ms": statistics.mean(lat), "latency_sd_ms": statistics.pstdev(lat),
               "fps": len(images) / wall, "match_ms": statistics.mean(match),
               "counts": {k: statistics.mean(v) for k, v in counts.items()},
               "recall": hit / clear, "precision": plausible / found if found else 1.0,
               "instances": clear, "found": hit, "detections": found}
        emit(row)
        rows.append(row)
    return rows


BENCHMARKS = {"rotation": bench_rotation, "scale": bench_scale, "zoom": bench_zoom, "movie": bench_movie}
