"""Start-up of a matching process, cold and warm, at 14 and at 200 models.

    python -m bench.bench_startup [--models 14,200] [--repeats 2]

A matching stage is started as the launcher starts it (``python -m stages.matching --spec ...``, on the
launcher's snapshot of the database, connected to a zenoh router on loopback) and timed from the spawn to
its liveliness token: the moment the graph counts it as live. *Cold*: a fresh cache folder, so the process
builds the HNSW search index itself (and writes it to the cache). *Warm*: the same cache again, so it reads
the index the cold start wrote. 14 models are the real database (``../shared/moped-example/models``, else
the demo's 3 cards); 200 models are made from them: each a copy of one real model with its descriptors
jittered (+-8 per byte), so that the database has 200 x the real models' mean size of distinct rows.
Writes bench/results/startup.md, startup.json and startup.png.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from bench.data import RESULTS, ROOT, progress, pyplot
from common.models.database import Model, ModelDatabase, database_hash, load_database, snapshot_database
from common.wire.topics import Topics
from launcher.demo import ensure_demo
from launcher.graph import free_endpoint
from stages.node import NodeSpec, session_config

REAL_MODELS = ROOT.parent / "shared" / "moped-example" / "models"


def base_database() -> tuple[ModelDatabase, str]:
    """The real database when it is here, else the demo's; and what it is."""
    if REAL_MODELS.is_dir():
        return load_database(REAL_MODELS)[0], "the real models"
    return load_database(ensure_demo().models)[0], "the demo's cards (../shared is absent)"


def grown_database(base: ModelDatabase, count: int, seed: int = 0) -> ModelDatabase:
    """``count`` models: the base models, then jittered copies of them in turn (distinct descriptors)."""
    rng = np.random.default_rng(seed)
    models = list(base.models[:count])
    while len(models) < count:
        m = base.models[len(models) % len(base.models)]
        jitter = rng.integers(-8, 9, m.descriptors.shape)
        models.append(Model(f"{m.name}-copy{len(models)}", m.points,
                            np.clip(m.descriptors.astype(np.int16) + jitter, 0, 255).astype(np.uint8), m.bbox))
    return ModelDatabase(sorted(models, key=lambda m: m.name))  # in name order, as load_database gives it


def time_start(endpoint: str, session: zenoh.Session, models: Path, database: str, cache: Path) -> float:
    """Seconds from spawning a matching stage to its liveliness token."""
    run = secrets.token_hex(8)
    spec = NodeSpec("matching", "matching", endpoint, models=str(models), run=run, database=database)
    live = []
    sub = session.liveliness().declare_subscriber(Topics("moped/", run).alive("matching"),
                                                  lambda s: live.append(time.perf_counter()))
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "stages.matching", "--spec", json.dumps(dataclasses.asdict(spec))],
                            cwd=ROOT, env={**os.environ, "XDG_CACHE_HOME": str(cache)})
    try:
        while not live:
            if proc.poll() is not None:
                raise RuntimeError(f"matching exited with code {proc.returncode} while starting")
            if time.perf_counter() - t0 > 300:
                raise RuntimeError("matching not live after 300 s")
            time.sleep(0.005)
        return live[0] - t0
    finally:
        proc.terminate()
        proc.wait(30)
        sub.undeclare()


def measure(counts: list[int], repeats: int) -> dict:
    base, what = base_database()
    endpoint = free_endpoint("tcp/127.0.0.1:0")
    session = zenoh.open(session_config("router", listen=[endpoint]))
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for count in counts:
                db = grown_database(base, count)
                digest = database_hash(db)
                snapshot = snapshot_database(db, digest, Path(tmp) / f"db{count}")
                features = len(db.descriptors)
                for r in range(repeats):
                    cache = Path(tmp) / f"cache{count}-{r}"
                    cold = time_start(endpoint, session, snapshot, digest, cache)
                    warm = time_start(endpoint, session, snapshot, digest, cache)
                    progress(f"{count} models ({features} features): cold {cold:.2f} s, warm {warm:.2f} s")
                    rows.append({"models": count, "features": features, "repeat": r, "cold_s": cold, "warm_s": warm})
    finally:
        session.close()
    return {"base": what, "cores": os.cpu_count(), "rows": rows}


def write_report(result: dict, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    (out / "startup.json").write_text(json.dumps(result, indent=1))
    by_count: dict[int, list] = {}
    for r in result["rows"]:
        by_count.setdefault(r["models"], []).append(r)
    lines = ["# Start-up of a matching process", "",
             f"Spawn to liveliness token, {result['cores']} cores; models from {result['base']}. Cold: an empty "
             f"cache (the process builds the HNSW index and caches it); warm: the cache the cold start wrote.", "",
             "| models | features | cold s (median) | warm s (median) | cold / warm |", "|---|---|---|---|---|"]
    for count, rs in by_count.items():
        cold, warm = float(np.median([r["cold_s"] for r in rs])), float(np.median([r["warm_s"] for r in rs]))
        lines.append(f"| {count} | {rs[0]['features']} | {cold:.2f} | {warm:.2f} | {cold / warm:.1f}x |")
    lines += ["", "![startup](startup.png)", ""]
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    counts = list(by_count)
    x = np.arange(len(counts))
    for dx, key, label in ((-0.2, "cold_s", "cold (builds the index)"), (0.2, "warm_s", "warm (reads the cache)")):
        ax.bar(x + dx, [np.median([r[key] for r in by_count[c]]) for c in counts], 0.4, label=label)
    ax.set_xticks(x, [f"{c} models" for c in counts])
    ax.set_ylabel("spawn to live, s")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "startup.png", dpi=100)
    path = out / "startup.md"
    path.write_text("\n".join(lines))
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="14,200", help="database sizes, comma-separated")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    path = write_report(measure([int(c) for c in args.models.split(",")], args.repeats), Path(args.out))
    print(path.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
