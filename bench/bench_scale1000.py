"""Matching at 1,000 models: the search index's time, recall, build, start-up and memory against database size.

    python -m bench.bench_scale1000 [--sizes 100,1000] [--variants hnsw,hnsw-ef16,...] [--images 2] [--repeats 5]
                                    [--sample 2000] [--jobs 2] [--out bench/results]

The databases are the scale benchmark's (``moped bench scale``): the first N card models, generated as
``bench.scenes.card_database`` does and kept on disk (``bench.card_cache``), and so are the images: Rotation
piles at 1400x1050 of 100 instances of the first 20 models. The indexes are cached apart from the user's
cache (``--cache``, ``~/.cache/moped-flow-scale1000``), where other processes' indexes cannot push them out.
For each size and each index variant (a ``matching`` configuration):

- **cold build**: a fresh process (``child``) loads the database and builds the MatchIndex with an empty
  index cache, and reports the build time and its memory (VmRSS, VmHWM, and how much of VmRSS is the
  memory-mapped index file); the index it wrote is then moved into this benchmark's cache. An index already
  in that cache from an earlier run is not built again: its build time is the one recorded then (said so).
- **warm start**: the same process again on the cached index (memory-mapped), timed from spawn to index
  ready, with its memory;
- **match time**: ``match_features`` on each image's features (extracted once), every (size, variant) taking
  turns per image and repeat, so that the sizes are compared side by side under the same load; medians;
- **nearest-neighbour recall**: on ``sample`` of the images' descriptors, the share whose nearest neighbour
  (nn1) and whose k = 4 nearest (top-4) the index finds, against an exact search (ties count as found);
- **detections**: the full detect on each image, scored against the rendered truth (recall, precision).

The machine's load (``/proc/loadavg``) is recorded before and after each phase; the benchmark first waits
up to ``--quiet`` seconds for the 1-minute load to fall below ``--max-load``. Writes scale1000.md,
scale1000.json and scale1000.png.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.data import RESULTS, ROOT, progress, pyplot

VARIANTS = {
    "hnsw": {},
    "hnsw-ef16": {"matching.hnsw_ef": 16},
    "hnsw-m8": {"matching.hnsw_m": 8},
    "hnsw-m8-ef16": {"matching.hnsw_m": 8, "matching.hnsw_ef": 16},
    "hnsw-pq32": {"matching.index": "hnsw-pq", "matching.pq_bytes": 32, "matching.rerank": 16},
    "hnsw-pq32-ef32": {"matching.index": "hnsw-pq", "matching.pq_bytes": 32, "matching.rerank": 16,
                       "matching.hnsw_ef": 32},
    "ivf-hnsw-np8": {"matching.index": "ivf-hnsw", "matching.ivf_nprobe": 8},
    "ivf-hnsw-np16": {"matching.index": "ivf-hnsw", "matching.ivf_nprobe": 16},
    "ivf-hnsw-np32": {"matching.index": "ivf-hnsw", "matching.ivf_nprobe": 32},
}
DEFAULT_VARIANTS = "hnsw,hnsw-ef16,hnsw-m8,hnsw-m8-ef16,hnsw-pq32,hnsw-pq32-ef32,ivf-hnsw-np8,ivf-hnsw-np16,ivf-hnsw-np32"


def loadavg() -> list[float]:
    return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]


def wait_quiet(max_load: float, seconds: float) -> list[float]:
    """Wait up to ``seconds`` for the 1-minute load average to fall below ``max_load``; the load then."""
    t0 = time.time()
    while loadavg()[0] > max_load and time.time() - t0 < seconds:
        time.sleep(5)
    return loadavg()


def proc_memory() -> dict:
    """This process's VmRSS, VmHWM, RssAnon and RssFile in MiB."""
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile"):
            out[key] = int(value.split()[0]) / 1024
    return out


# --- the matching process (child) ----------------------------------------------------------------------

def child(args) -> int:
    """Load the first ``size`` card models, build or load the MatchIndex, print one JSON line."""
    t_start = float(args.spawned)
    t0 = time.time()
    from bench.card_cache import card_database
    from common.detect.config import DetectorConfig
    from common.detect.matching import MatchIndex
    from common.detect import matching
    matching.build_progress = lambda text: print(f"[bench]   matching process: {text}", file=sys.stderr, flush=True)
    t_import = time.time()
    db = card_database(args.size)
    t_db = time.time()
    config = DetectorConfig().with_overrides(json.loads(args.overrides)).matching
    index = MatchIndex(db, config)
    t_index = time.time()
    print(json.dumps({"size": args.size, "features": len(db.descriptors), "python_s": t0 - t_start,
                      "import_s": t_import - t0, "db_s": t_db - t_import, "index_s": t_index - t_db,
                      "ready_s": t_index - t_start, **proc_memory(), "graph_type": type(index._graph).__name__}),
          flush=True)
    return 0


def run_child(size: int, overrides: dict, cache_root: Path) -> dict:
    env = {**os.environ, "XDG_CACHE_HOME": str(cache_root), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "2")}
    cmd = [sys.executable, "-m", "bench.bench_scale1000", "child", "--size", str(size),
           "--overrides", json.dumps(overrides), "--spawned", repr(time.time())]
    out = subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)  # its progress: on stderr
    if out.returncode:
        raise RuntimeError(f"matching process for {size} models {overrides} failed (exit code {out.returncode})")
    return json.loads(out.stdout.strip().splitlines()[-1])


def index_name(codes: np.ndarray, overrides: dict) -> str:
    import hashlib
    from common.detect.config import DetectorConfig
    from common.detect.matching import _index_name
    config = DetectorConfig().with_overrides(overrides).matching
    return _index_name(hashlib.sha1(np.ascontiguousarray(codes).data).hexdigest(), codes.shape, config)


def build_key(overrides: dict) -> dict:
    """The overrides that change the index built (search-time ones do not)."""
    return {k: v for k, v in overrides.items() if k not in ("matching.hnsw_ef", "matching.ivf_nprobe", "matching.rerank")}


def processes(sizes, variants, codes_of, cache: Path, history: dict) -> list[dict]:
    """Cold build and warm start of a matching process for each size and distinct index."""
    rows = []
    for size in sizes:
        for name in variants:
            overrides = build_key(VARIANTS[name])
            if any(r["size"] == size and r["build"] == overrides for r in rows):
                continue
            file = index_name(codes_of[size], overrides)
            cached = cache / "moped-flow" / "indexes" / file
            row = {"size": size, "variant": name, "build": overrides, "file": file}
            if cached.is_file() and file in history:
                row["cold"] = {**history[file], "reused": True}
                progress(f"{size} models, {name}: index cached; cold build of an earlier run: "
                         f"{history[file]['index_s']:.0f} s")
            else:
                with tempfile.TemporaryDirectory(dir=cache) as tmp:
                    (Path(tmp) / "moped-flow").mkdir()
                    os.symlink(cache / "moped-flow" / "cards", Path(tmp) / "moped-flow" / "cards")
                    progress(f"{size} models, {name}: cold build in a fresh process (load {loadavg()})")
                    load0 = loadavg()
                    row["cold"] = {**run_child(size, overrides, Path(tmp)), "load": [load0, loadavg()]}
                    built = Path(tmp) / "moped-flow" / "indexes" / file
                    cached.parent.mkdir(parents=True, exist_ok=True)
                    shutil.move(built, cached)
                history[file] = row["cold"]
                progress(f"{size} models, {name}: built in {row['cold']['index_s']:.1f} s, "
                         f"VmHWM {row['cold']['VmHWM']:.0f} MiB")
            warm = []
            for _ in range(2):
                load0 = loadavg()
                warm.append({**run_child(size, overrides, cache), "load": [load0, loadavg()]})
            row["warm"] = warm
            progress(f"{size} models, {name}: warm ready in {min(w['ready_s'] for w in warm):.2f} s "
                     f"(index {min(w['index_s'] for w in warm):.2f} s), VmRSS {warm[-1]['VmRSS']:.0f} MiB")
            rows.append(row)
    return rows


# --- matching in this process --------------------------------------------------------------------------

def exact_neighbours(queries: np.ndarray, codes: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The exact k nearest rows (Q, k) and their squared unit distances, as ``MatchIndex.exact_knn`` ranks them
    (by distance, then row), in row chunks."""
    from common.detect.matching import _inverse_norms, integer_rows
    q, inv_q = integer_rows(queries)
    best_d = np.full((len(q), k), np.inf, np.float32)
    best_r = np.full((len(q), k), -1, np.int64)
    chunk = 1 << 16
    inv_rows = _inverse_norms(codes)
    for a in range(0, len(codes), chunk):
        rows = codes[a:a + chunk].astype(np.float32)
        d = q @ rows.T
        d *= inv_q[:, None]
        d *= inv_rows[a:a + chunk]
        d = np.maximum(2.0 - 2.0 * d, 0.0)
        take = min(k, d.shape[1])
        part = np.argpartition(d, take - 1, axis=1)[:, :take]
        cand_d = np.concatenate([best_d, np.take_along_axis(d, part, 1)], axis=1)
        cand_r = np.concatenate([best_r, part + a], axis=1)
        order = np.lexsort((cand_r, cand_d), axis=1)[:, :k]
        best_d, best_r = np.take_along_axis(cand_d, order, 1), np.take_along_axis(cand_r, order, 1)
    return best_r, best_d


def nn_recall(index, queries: np.ndarray, exact_d: np.ndarray, k: int = 4) -> dict:
    rows, dists = index.knn(queries, k)
    tol = 1e-6
    nn1 = float(np.mean(dists[:, 0] <= exact_d[:, 0] + tol))
    topk = float(np.mean(np.sum(dists <= exact_d[:, k - 1:k] + tol, axis=1).clip(max=k) / k))
    return {"nn1": nn1, "top4": topk}


def in_process(sizes, variants, images: int, repeats: int, sample: int, jobs: int) -> dict:
    from bench.card_cache import card_database
    from bench.metrics import Score, score
    from bench.paper import ROTATION_OVERRIDES
    from bench.scenes import camera_for, render, rotation_cards
    from common.detect.config import DetectorConfig
    from common.detect.features import extract_features, to_gray
    from common.detect.matching import match_features
    from common.detect.pipeline import Detector

    camera = camera_for((1400, 1050))
    frames = []
    scene_models = min(20, sizes[0])
    for i in range(images):  # the scale benchmark's images (bench.paper.bench_scale): the first 20 models
        rng = np.random.default_rng([77, i])
        frames.append(render(rotation_cards(500 + i, 100, [int(s) for s in rng.permutation(scene_models)]), camera,
                             500 + i))
    dbs = {n: card_database(n, jobs=jobs, progress=progress) for n in sizes}
    detectors = {}
    for n in sizes:
        for name in variants:
            config = DetectorConfig().with_overrides({**ROTATION_OVERRIDES, **VARIANTS[name]})
            t0 = time.perf_counter()
            detectors[n, name] = Detector(dbs[n], camera, config)
            first = detectors[n, variants[0]].index
            if hasattr(first, "_codes"):  # the same uint8 rows in every variant: one copy (memory)
                detectors[n, name].index._codes = first._codes
            progress(f"{n} models, {name}: index ready in {time.perf_counter() - t0:.1f} s (this process)")
    feats = [extract_features(to_gray(f.image), detectors[sizes[0], variants[0]].config.extraction, camera)
             for f in frames]
    out = {"features": [len(f) for f in feats], "rows": {}}
    # Match time: every (size, variant) in turn per image and repeat, after one warm-up pass.
    times = {key: [] for key in detectors}
    load0 = loadavg()
    for r in range(repeats + 1):
        for fi, f in enumerate(feats):
            for key, det in detectors.items():
                t0 = time.perf_counter()
                m = match_features(f, det.index)
                ms = (time.perf_counter() - t0) * 1000
                if r:
                    times[key].append(ms)
                out["rows"].setdefault(f"{key[0]}|{key[1]}", {})[f"matches_{fi}"] = len(m)
        progress(f"match timing pass {r + 1}/{repeats + 1} (load {loadavg()})")
    out["match_load"] = [load0, loadavg()]
    for key, ts in times.items():
        out["rows"][f"{key[0]}|{key[1]}"].update(match_ms=float(np.median(ts)), match_ms_all=ts)
    # Nearest-neighbour recall against an exact search on a sample of the images' descriptors.
    rng = np.random.default_rng(0)
    all_desc = np.concatenate([f.descriptors for f in feats])
    queries = all_desc[np.sort(rng.choice(len(all_desc), min(sample, len(all_desc)), replace=False))]
    for n in sizes:
        t0 = time.perf_counter()
        codes = detectors[n, variants[0]].index._codes
        _, exact_d = exact_neighbours(queries, codes, 4)
        progress(f"{n} models: exact 4-NN of {len(queries)} queries in {time.perf_counter() - t0:.0f} s")
        for name in variants:
            out["rows"][f"{n}|{name}"].update(nn_recall(detectors[n, name].index, queries, exact_d))
    # Detections against the rendered truth.
    load0 = loadavg()
    for key, det in detectors.items():
        total = Score()
        for f in frames:
            total.add(score(det.detect(f.image).objects, f.truth))
        out["rows"][f"{key[0]}|{key[1]}"].update(total.summary())
        progress(f"{key[0]} models, {key[1]}: recall {total.recall:.3f}, precision {total.precision:.3f}")
    out["detect_load"] = [load0, loadavg()]
    out["db_features"] = {n: len(dbs[n].descriptors) for n in sizes}
    return out


# --- report --------------------------------------------------------------------------------------------

def write_report(result: dict, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    (out / "scale1000.json").write_text(json.dumps(result, indent=1))
    sizes, variants = result["sizes"], result["variants"]
    rows, procs = result["in_process"]["rows"], result.get("processes", [])
    feats = result["in_process"]["db_features"]
    small, large = sizes[0], sizes[-1]

    def proc(size, name):
        build = build_key(VARIANTS[name])
        return next((p for p in procs if p["size"] == size and p["build"] == build), None)

    lines = ["# Matching at 1,000 models", "",
             f"{result['cores']} cores, shared with other work: load average (1, 5, 15 min) {result['load_start']} "
             f"at the start, {result['load_end']} at the end; during the match timings "
             f"{result['in_process']['match_load'][0]} -> {result['in_process']['match_load'][1]}. "
             f"`python -m bench.bench_scale1000 {result['argv']}`, {result['wall_s'] / 60:.0f} min.", "",
             "Databases: the first N card models of `moped bench scale` (`card_database`): "
             + ", ".join(f"{n} models = {feats[n]} features" for n in sizes)
             + f". Images: {len(result['in_process']['features'])} Rotation piles at 1400x1050, 100 instances of the "
             f"first 20 models ({', '.join(map(str, result['in_process']['features']))} features). Match time: "
             f"`match_features` (k = 4), median of {result['repeats']} x {len(result['in_process']['features'])} "
             f"calls, all sizes and variants taking turns per image; nn1 / top-4: share of "
             f"{result['sample']} query descriptors whose exact nearest / 4 nearest rows the index returns.", "",
             "| models | features | index | match ms | vs " + str(small) + " models | nn1 | top-4 | recall | "
             "precision | cold build s | warm start s (index s) | VmRSS MiB warm (file-backed: index, libraries) | VmHWM MiB cold |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in variants:
        for n in sizes:
            r = rows[f"{n}|{name}"]
            p = proc(n, name)
            base = rows[f"{small}|{name}"]["match_ms"]
            cells = ["", "", "", ""]
            if p is not None:
                warm = min(p["warm"], key=lambda w: w["ready_s"])
                reused = " (earlier run)" if p["cold"].get("reused") else ""
                cells = [f"{p['cold']['index_s']:.1f}{reused}", f"{warm['ready_s']:.2f} ({warm['index_s']:.2f})",
                         f"{warm['VmRSS']:.0f} ({warm.get('RssFile', 0):.0f})", f"{p['cold']['VmHWM']:.0f}"]
            lines.append(f"| {n} | {feats[n]} | {name} | {r['match_ms']:.1f} | {r['match_ms'] / base:.2f}x | "
                         f"{r['nn1']:.3f} | {r['top4']:.3f} | {r['recall']:.3f} ({r['found']}/{r['instances']}) | "
                         f"{r['precision']:.3f} ({r['correct']}/{r['detections']}) | " + " | ".join(cells) + " |")
    lines += ["", "![scale1000](scale1000.png)", ""]
    for name in variants:
        a, b = rows[f"{small}|{name}"]["match_ms"], rows[f"{large}|{name}"]["match_ms"]
        lines.append(f"- {name}: {small} -> {large} models: {a:.1f} -> {b:.1f} ms, **{b / a:.2f}x** (target <= 2x)")
    lines.append("")
    (out / "scale1000.md").write_text("\n".join(lines))
    plt = pyplot()
    if plt is not None:
        fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
        for name in variants:
            ax.plot(sizes, [rows[f"{n}|{name}"]["match_ms"] for n in sizes], "o-", label=name)
            bx.plot(sizes, [rows[f"{n}|{name}"]["nn1"] for n in sizes], "o-", label=name)
        ax.set(xscale="log", yscale="log", xlabel="models in the database", ylabel="match ms (k = 4)",
               title="match time")
        bx.set(xscale="log", xlabel="models in the database", ylabel="nn1 recall", title="exact nearest found")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "scale1000.png", dpi=100)
    return out / "scale1000.md"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["child"]:
        p = argparse.ArgumentParser()
        p.add_argument("--size", type=int)
        p.add_argument("--overrides")
        p.add_argument("--spawned")
        return child(p.parse_args(argv[1:]))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,1000")
    parser.add_argument("--variants", default=DEFAULT_VARIANTS, help=f"of {', '.join(VARIANTS)}")
    parser.add_argument("--images", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sample", type=int, default=2000)
    parser.add_argument("--jobs", type=int, default=2, help="card models built at a time")
    parser.add_argument("--cache", default=str(Path.home() / ".cache" / "moped-flow-scale1000"),
                        help="the cache root (XDG_CACHE_HOME) of this benchmark's indexes, apart from the user's "
                             "cache, whose 16 most recent indexes other processes may push out; the card models "
                             "are the user's cache's (linked)")
    parser.add_argument("--max-load", type=float, default=1.0)
    parser.add_argument("--quiet", type=float, default=120, help="seconds to wait for the load to fall")
    parser.add_argument("--skip-processes", action="store_true", help="match time, recall and detections only")
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    from bench.card_cache import card_database
    from common.detect.matching import _database_rows
    from common.models.database import cache_dir
    t0 = time.time()
    sizes = sorted(int(s) for s in args.sizes.split(","))
    variants = [v.strip() for v in args.variants.split(",")]
    cards = cache_dir() / "cards"
    os.environ["XDG_CACHE_HOME"] = args.cache
    cache = cache_dir().parent
    if not (cache / "moped-flow" / "cards").exists():
        (cache / "moped-flow").mkdir(parents=True, exist_ok=True)
        cards.mkdir(parents=True, exist_ok=True)
        os.symlink(cards, cache / "moped-flow" / "cards")
    history_file = cache / "moped-flow" / "scale1000-builds.json"
    history = json.loads(history_file.read_text()) if history_file.is_file() else {}
    load_start = wait_quiet(args.max_load, args.quiet)
    codes_of = {}
    gen = {}
    for n in sizes:
        t = time.time()
        codes_of[n] = _database_rows(card_database(n, jobs=args.jobs, progress=progress))
        gen[n] = time.time() - t
    result = {"argv": " ".join(argv), "cores": os.cpu_count(), "sizes": sizes, "variants": variants,
              "repeats": args.repeats, "sample": args.sample, "load_start": load_start, "database_s": gen}
    if not args.skip_processes:
        result["processes"] = processes(sizes, variants, codes_of, cache, history)
        history_file.write_text(json.dumps(history, indent=1))
    del codes_of
    wait_quiet(args.max_load, args.quiet)
    result["in_process"] = in_process(sizes, variants, args.images, args.repeats, args.sample, args.jobs)
    result["load_end"] = loadavg()
    result["wall_s"] = time.time() - t0
    path = write_report(result, Path(args.out))
    print(path.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
