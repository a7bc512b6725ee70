"""The benchmarks' card databases, generated as ``bench.scenes.card_database`` does, kept on disk.

A card model takes about a second to build (SIFT on the face and its simulated views), so a database of
1,000 cards takes 15-20 minutes on 2 cores. ``card_database(n, jobs=...)`` builds the models that are not
on disk yet, ``jobs`` at a time in worker processes, and stores each as a native model file in
``~/.cache/moped-flow/cards/<key>/`` (``card0000.moped.npz`` ...). The key is what the code makes now: the
content hash of cards 0 and 1 built afresh (about 2 s), with OpenCV's and numpy's versions, so that a change
to the faces, the builder or feature extraction starts a new folder while moving code around does not. A
database of the first ``n`` cards then loads in seconds, and is the same object
``bench.scenes.card_database(n)`` returns (same models, same order).
"""
from __future__ import annotations

import hashlib
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from common.models.database import ModelDatabase, cache_dir, database_hash, read_native_model, write_native_model

from . import scenes


_KEY: list[str] = []


def cache_key() -> str:
    if not _KEY:
        probe = ModelDatabase([scenes.card_model(s, scenes.card_width(s)) for s in (0, 1)])
        _KEY.append(hashlib.sha1(f"{database_hash(probe)} {cv2.__version__} {np.__version__}".encode()).hexdigest()[:16])
    return _KEY[0]


def cards_dir() -> Path:
    return cache_dir() / "cards" / cache_key()


def _build(seed: int, folder: str) -> int:
    """Build card ``seed`` (in a worker process) and store it; its feature count."""
    cv2.setNumThreads(1)
    model = scenes.card_model(seed, scenes.card_width(seed))
    partial = Path(folder) / f".{os.getpid()}"
    write_native_model(model, partial)
    os.replace(partial / f"{model.name}.moped.npz", Path(folder) / f"{model.name}.moped.npz")
    return len(model.points)


def _path(folder: Path, seed: int) -> Path:
    return folder / f"card{seed:04d}.moped.npz"


def card_database(n: int, jobs: int = 1, progress=None) -> ModelDatabase:
    """The first ``n`` card models, as ``bench.scenes.card_database(n)``, built where missing and cached."""
    folder = cards_dir()
    folder.mkdir(parents=True, exist_ok=True)
    missing = [s for s in range(n) if not _path(folder, s).is_file()]
    if missing:
        t0 = time.perf_counter()
        say = progress or (lambda text: None)
        say(f"card database: building {len(missing)} of {n} card models, {jobs} at a time (cached in {folder})")
        done = features_built = 0
        if jobs > 1:
            with ProcessPoolExecutor(jobs) as pool:
                for count in pool.map(_build, missing, [str(folder)] * len(missing), chunksize=4):
                    done, features_built = done + 1, features_built + count
                    if done % 25 == 0 or done == len(missing):
                        rate = done / (time.perf_counter() - t0)
                        say(f"card database: {done}/{len(missing)} built ({features_built} features), "
                            f"{(len(missing) - done) / rate:.0f} s left")
        else:
            for seed in missing:
                features_built += _build(seed, str(folder))
                done += 1
                if done % 25 == 0 or done == len(missing):
                    rate = done / (time.perf_counter() - t0)
                    say(f"card database: {done}/{len(missing)} built ({features_built} features), "
                        f"{(len(missing) - done) / rate:.0f} s left")
    return ModelDatabase([read_native_model(_path(folder, s)) for s in range(n)])
