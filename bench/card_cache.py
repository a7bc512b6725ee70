"""The benchmarks' card databases, generated as ``bench.scenes.card_database`` does, kept on disk.

A card model takes about a second to build (SIFT on the face and its simulated views), so a database of
1,000 cards takes 15-20 minutes on one core. ``card_database(n, jobs=...)`` builds the models that are not
on disk yet, ``jobs`` at a time in worker processes, and stores each as a native model file in
``~/.cache/moped-flow/cards/<key>/`` (``card0000.moped.npz`` ...), where the key hashes everything that
shapes a card model: the source of the card-face and card-model functions, of the model builder and of
feature extraction, the extraction defaults and OpenCV's version. A database of the first ``n`` cards then
loads in seconds, and is the same object ``bench.scenes.card_database(n)`` returns (same models, same
order); ``verify`` builds the first model again and compares it with the stored one.
"""
from __future__ import annotations

import hashlib
import inspect
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from common.models import builders

from common.detect import features
from common.detect.config import ExtractionConfig
from common.models.database import ModelDatabase, cache_dir, read_native_model, write_native_model

from . import scenes


def cache_key() -> str:
    parts = [inspect.getsource(f) for f in (scenes._colour, scenes._photo_patch, scenes.card_face.__wrapped__,
                                            scenes.card_model.__wrapped__, scenes.card_width)]
    parts += [inspect.getsource(builders), inspect.getsource(features), repr(ExtractionConfig()),
              repr((scenes.TEXTURE_SIZE, scenes._FONTS)), cv2.__version__, np.__version__]
    return hashlib.sha1("\0".join(parts).encode()).hexdigest()[:16]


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


def card_database(n: int, jobs: int = 1, progress=None, verify: bool = True) -> ModelDatabase:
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
    models = [read_native_model(_path(folder, s)) for s in range(n)]
    if verify and n:
        fresh = scenes.card_model(0, scenes.card_width(0))
        if not (np.array_equal(fresh.descriptors, models[0].descriptors) and np.array_equal(fresh.points, models[0].points)):
            raise RuntimeError(f"cached card models in {folder} differ from a fresh build: delete the folder")
    return ModelDatabase(models)
