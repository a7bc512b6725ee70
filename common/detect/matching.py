"""Step 2, feature matching: correspondences between image features and the model database.

Six modes, four as compared in the paper (section V-B, Fig. 5, Table II):

- ``moped``: one search index over every model's features, k-ANN; for each model among the k neighbours, the
  ratio test between its two nearest neighbours, or, when only one of the k is of that model, between that
  one and the next neighbour in the list. k = 2 is ``simple``; k = infinity is ``posesec``.
- ``simple``: one index, 2-NN, ratio test whatever the models of the two neighbours.
- ``posesec``: one kd-tree per model, 2-NN in each, ratio test per model (POSESEQ's matcher).
- ``brute``: exact 2-NN per model by dense dot products, ratio test per model (the paper's GPU matcher, on
  the CPU).
- ``exact``: the ``moped`` rule computed exactly: the exact k nearest rows of the whole database (the k best
  of every model's exact k nearest, by distance then row), then the same per-model ratio test
  (``moped_ratio_test``).
- ``opencl``: ``exact`` on an OpenCL device (``common/detect/opencl_matching.py``): the same neighbours bit for bit,
  so the same matches; ``exact`` itself when no OpenCL device is found.

The index behind ``moped`` and ``simple`` is an HNSW graph (faiss) by default, or the paper's randomised
kd-trees (FLANN, ``matching.index=kdtree``): in less than half the time the graph finds the exact nearest
neighbour for ~93% of the queries against the kd-trees' ~67%, and the weak instances' true matches with it
(README, "Matching: why an HNSW graph").

Distances are squared Euclidean between unit descriptors; a match passes when d1^2 / d2^2 < ``ratio``.
"""
from __future__ import annotations

import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from common.detect.config import INDEX_SEED, MatchingConfig
from common.detect.features import Features
from common.models.database import ModelDatabase, cache_dir, normalized_descriptors

if TYPE_CHECKING:
    import faiss  # for annotations only: the functions import it when they need it

_FLANN_KDTREE = 1


@dataclass
class Matches:
    """Correspondences of one image: feature ``query`` index, database ``row``, its ``model`` index,
    image point ``xy`` (M, 2) float32 and object point ``xyz`` (M, 3) float32. Sorted by (model, query)."""
    query: np.ndarray
    row: np.ndarray
    model: np.ndarray
    xy: np.ndarray
    xyz: np.ndarray

    def __len__(self) -> int:
        return len(self.query)

    def subset(self, idx: np.ndarray) -> "Matches":
        return Matches(self.query[idx], self.row[idx], self.model[idx], self.xy[idx], self.xyz[idx])


class MatchIndex:
    """Search structures over one database, built once (at 20k features: kd-trees ~85 ms, the graph ~1 s).

    Every process builds the same structure for the same database, so finds the same neighbours: FLANN's
    randomised kd-trees draw from OpenCV's RNG, seeded before each build; the faiss indexes are trained on
    one thread from fixed seeds and built by faiss' deterministic graph build (``_search_index``).
    """

    def __init__(self, db: ModelDatabase, config: MatchingConfig):
        self.db = db
        self.config = config
        self._pool = ThreadPoolExecutor(max(1, config.threads)) if config.threads > 1 else None
        if config.mode in ("moped", "simple") and len(db.descriptors):
            if config.index in GRAPH_INDEXES:
                self._codes = _database_rows(db)  # uint8: the exact distances need no float copy
                self._inv_rows = _inverse_norms(self._codes)
                self._graph = _search_index(self._codes, config)
            else:
                self._tree = self._build(db.descriptors)
        elif config.mode == "posesec":
            self._trees = [self._build(db.descriptors[a:b]) if b - a >= 2 else None
                           for a, b in zip(db.offsets[:-1], db.offsets[1:])]
        elif config.mode in ("brute", "exact", "opencl"):
            self._rows, self._inv_rows = integer_rows(_database_rows(db))
            self._opencl = None
            if config.mode == "opencl":
                from common.detect.opencl_matching import opencl_matcher
                self._opencl = opencl_matcher(db, config, self._rows, self._inv_rows)

    def _build(self, descriptors: np.ndarray):
        cv2.setRNGSeed(INDEX_SEED)
        return cv2.flann_Index(descriptors, dict(algorithm=_FLANN_KDTREE, trees=self.config.trees))

    def _parallel(self, fn, queries: np.ndarray):
        """Run ``fn`` over slices of the queries on the thread pool (FLANN releases the GIL)."""
        if self._pool is None or len(queries) < 256:
            return [fn(queries)]
        parts = np.array_split(queries, self.config.threads)
        return list(self._pool.map(fn, parts))

    def knn(self, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """k nearest database rows (Q, k) of the image's uint8 ``descriptors``, with their squared distances
        between unit descriptors (Q, k), from the shared index; rows are -1 where fewer were found."""
        k = min(k, len(self.db.descriptors))
        if self.config.index in GRAPH_INDEXES:
            return self._graph_knn(descriptors, k)
        checks = dict(checks=self.config.checks)
        queries = normalized_descriptors(descriptors)
        out = self._parallel(lambda q: self._tree.knnSearch(q, k, params=checks), queries)
        return np.concatenate([o[0] for o in out]).astype(np.int64), np.concatenate([o[1] for o in out])

    def _graph_knn(self, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The HNSW search runs on the integer descriptors (whose norms are all 512 +- 0.3%, so it finds the
        same neighbours); the distances between unit descriptors are then computed exactly, as ``brute``
        does, and each query's neighbours sorted by them. ``hnsw-pq`` and ``ivf-hnsw`` fetch ``rerank``
        candidates by their approximate distances and keep the k nearest by exact distance."""
        import faiss
        queries, inv_queries = integer_rows(descriptors)
        faiss.omp_set_num_threads(max(1, self.config.threads))
        config = self.config
        fetch = k if config.index == "hnsw" else min(max(k, config.rerank), len(self._codes))
        if config.index == "ivf-hnsw":
            params = faiss.SearchParametersIVF(nprobe=config.ivf_nprobe, quantizer_params=faiss.SearchParametersHNSW(
                efSearch=max(2 * config.ivf_nprobe, 16)))
        else:
            params = faiss.SearchParametersHNSW(efSearch=max(config.hnsw_ef, fetch))
        _, rows = self._graph.search(queries, fetch, params=params)
        found = rows >= 0
        safe = np.where(found, rows, 0)
        dots = np.einsum("qd,qkd->qk", queries, self._codes[safe].astype(np.float32))
        dists = 2.0 - 2.0 * (dots * inv_queries[:, None]) * self._inv_rows[safe]
        dists = np.where(found, np.maximum(dists, 0.0), np.inf).astype(np.float32)
        order = np.argsort(dists, axis=1, kind="stable")[:, :k]
        return np.take_along_axis(np.where(found, rows, -1), order, axis=1), np.take_along_axis(dists, order, axis=1)

    def two_nearest(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``exact_two_nearest`` of uint8 ``queries``, on the OpenCL device when there is one."""
        return self.nearest_per_model(queries, 2, min_rows=2)

    def nearest_per_model(self, queries: np.ndarray, n: int, min_rows: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """``exact_nearest_per_model`` of uint8 ``queries`` (Q, M, n), on the OpenCL device when there is one;
        models with fewer than ``min_rows`` rows give -1 / inf throughout."""
        queries, inv_queries = integer_rows(queries)
        if self._opencl is not None:
            rows, dists = self._opencl.nearest(queries, inv_queries, n)
        else:
            rows, dists = exact_nearest_per_model(queries, inv_queries, self._rows, self._inv_rows,
                                                  self.db.offsets, n)
        small = np.diff(self.db.offsets) < min_rows
        if small.any():
            rows[:, small] = -1
            dists[:, small] = np.inf
        return rows, dists

    def exact_knn(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The exact k nearest database rows (Q, k) of uint8 ``queries`` and their squared distances, sorted
        by (distance, row), as ``knn`` returns them: ``global_top_k`` of every model's exact k nearest."""
        k = min(k, len(self.db.descriptors))
        return global_top_k(*self.nearest_per_model(queries, k), k)


_GRAPHS: dict[tuple, "faiss.IndexHNSWSQ"] = {}


def _database_rows(db: ModelDatabase) -> np.ndarray:
    """Every model's uint8 descriptors, in database row order."""
    return np.concatenate([m.descriptors for m in db.models] or [np.zeros((0, 128), np.uint8)])


GRAPH_INDEXES = ("hnsw", "hnsw-pq", "ivf-hnsw")  # the faiss indexes behind ``knn`` (``kdtree`` is FLANN's)
BUILD_CHUNK = 1 << 18  # rows converted to float32 and added to an index at a time
build_progress = None  # a callable taking one line of text, told how an index build goes (benchmarks set it)


def _inverse_norms(codes: np.ndarray) -> np.ndarray:
    """``integer_rows(codes)[1]`` (the same bits), without a float32 copy of all the rows."""
    out = np.empty(len(codes), np.float32)
    for a in range(0, len(codes), BUILD_CHUNK):
        norms = np.linalg.norm(codes[a:a + BUILD_CHUNK].astype(np.float32), axis=1)
        norms[norms == 0] = 1.0
        out[a:a + BUILD_CHUNK] = 1.0 / norms
    return out


def ivf_lists(rows: int, nlist: int = 0) -> int:
    """The inverted file's list count: ``nlist``, or the power of two nearest 4 sqrt(rows) (at most rows / 39,
    so that k-means has 39 points a centroid, and at least 1)."""
    if nlist > 0:
        return nlist
    return int(max(1, min(2 ** round(np.log2(4 * np.sqrt(max(rows, 1)))), rows // 39)))


def _index_name(digest: str, shape: tuple, config: MatchingConfig) -> str:
    """The cache file name of ``config.index`` over rows of ``digest``: the rows' hash and shape, the index's
    parameters and faiss's version (whose file format it is)."""
    import faiss
    rows = f"{digest}-{shape[0]}x{shape[1]}"
    m, ef = config.hnsw_m, config.hnsw_ef_build
    if config.index == "hnsw":
        name = f"hnsw-{rows}-m{m}-ef{ef}"
    elif config.index == "hnsw-pq":
        name = f"hnswpq-{rows}-pq{config.pq_bytes}-m{m}-ef{ef}"
    else:
        name = f"ivfhnsw-{rows}-nlist{ivf_lists(shape[0], config.ivf_nlist)}-sq8direct"
    return f"{name}-faiss{faiss.__version__}"


def _search_index(codes: np.ndarray, config: MatchingConfig):
    """The faiss index ``config.index`` over the uint8 database rows ``codes``, searched on their integer
    values (float32):

    - ``hnsw``: the HNSW graph (``hnsw_m`` links per node) over the rows stored as bytes (``QT_8bit_direct``:
      exact for 0..255, a quarter of the memory traffic of floats);
    - ``hnsw-pq``: the same graph over product-quantised codes of ``pq_bytes`` bytes (256 centroids per
      sub-vector), for less memory traffic; ``_graph_knn`` re-ranks its candidates exactly;
    - ``ivf-hnsw``: an inverted file (``ivf_lists`` k-means centroids, found by an HNSW graph over them) of the
      rows as bytes; ``ivf_nprobe`` lists are scanned.

    The same in every process: trained on one thread from fixed seeds and a fixed sample (every 1 in n rows),
    rows added ``BUILD_CHUNK`` at a time on ``threads`` threads, as faiss 1.16's graph build is deterministic
    (lock-free, whatever the thread count: ``hnsw_add_vertices_deterministic``; an older faiss, whose
    threads insert in a racy order, builds on one). Cached on disk by the rows' content and the index's
    parameters (``_index_name``: a process or restart that finds it pays a memory map, not the minutes of
    building it at a million rows); the last few are kept in memory too."""
    import faiss  # here, not at the top: a stage that only imports Matches need not load faiss (+18 MiB)
    codes = np.ascontiguousarray(codes)
    digest = hashlib.sha1(codes.data).hexdigest()
    name = _index_name(digest, codes.shape, config)
    if name not in _GRAPHS:
        path = cache_dir() / "indexes" / name
        graph = _read_index(path, codes.shape)
        if graph is None:
            threads = faiss.omp_get_max_threads()
            try:
                graph = _build_index(codes, config, name)
            finally:
                faiss.omp_set_num_threads(threads)
            _write_index(graph, path)
        if len(_GRAPHS) >= 4:
            _GRAPHS.pop(next(iter(_GRAPHS)))
        _GRAPHS[name] = graph
    return _GRAPHS[name]


def build_threads(config: MatchingConfig) -> int:
    """Threads that add rows to an index: ``matching.threads`` where faiss builds the same graph on any number."""
    import faiss
    return max(1, config.threads) if hasattr(faiss, "hnsw_add_vertices_deterministic") else 1


def _build_index(codes: np.ndarray, config: MatchingConfig, name: str):
    import faiss
    import time
    n, d = codes.shape
    say = build_progress or (lambda text: None)
    if config.index == "hnsw":
        graph = faiss.IndexHNSWSQ(d, faiss.ScalarQuantizer.QT_8bit_direct, config.hnsw_m)
        graph.hnsw.efConstruction = config.hnsw_ef_build
        sample = codes[:1]
    elif config.index == "hnsw-pq":
        if d % config.pq_bytes:
            raise ValueError(f"matching.pq_bytes must divide the descriptor length {d}, got {config.pq_bytes}")
        graph = faiss.IndexHNSWPQ(d, config.pq_bytes, config.hnsw_m)
        graph.hnsw.efConstruction = config.hnsw_ef_build
        sample = codes[::max(1, n // 65536)]
    else:
        nlist = ivf_lists(n, config.ivf_nlist)
        quantizer = faiss.IndexHNSWFlat(d, 32)
        graph = faiss.IndexIVFScalarQuantizer(quantizer, d, nlist, faiss.ScalarQuantizer.QT_8bit_direct)
        graph.own_fields = True
        quantizer.this.disown()  # the IVF index owns (and frees, and writes) its quantiser
        graph.by_residual = False  # the rows themselves as bytes (residuals would not fit QT_8bit_direct)
        graph.cp.max_points_per_centroid = 64
        sample = codes[::max(1, n // (64 * nlist))]
    t0 = time.perf_counter()
    say(f"index {name[:60]}...: training on {len(sample)} rows")
    faiss.omp_set_num_threads(1)  # k-means and BLAS: their sums could depend on the thread count
    graph.train(sample.astype(np.float32))
    faiss.omp_set_num_threads(build_threads(config))
    for a in range(0, n, BUILD_CHUNK):
        graph.add(codes[a:a + BUILD_CHUNK].astype(np.float32))
        done = min(n, a + BUILD_CHUNK)
        if n > BUILD_CHUNK:
            elapsed = time.perf_counter() - t0
            say(f"index: {done}/{n} rows added, {elapsed:.0f} s, about {elapsed / done * (n - done):.0f} s left")
    return graph


def _read_index(path: Path, shape: tuple):
    """The cached graph at ``path``, or None when there is none or it is unreadable or of other rows (it is
    then built again and the file replaced)."""
    import faiss
    if not path.is_file():
        return None
    try:
        graph = faiss.read_index(str(path), faiss.IO_FLAG_MMAP_IFC)  # memory-mapped: read as it is searched
        os.utime(path)  # recently used: kept when the cache is trimmed
    except (RuntimeError, OSError):
        return None
    return graph if (graph.ntotal, graph.d) == tuple(shape) else None


def _write_index(graph, path: Path) -> None:
    """Cache ``graph`` at ``path`` (written beside it, then renamed: readers never see half a file), keeping
    the ``CACHED_INDEXES`` most recently used. A cache that cannot be written costs the next process a
    rebuild, nothing else."""
    import faiss
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.{os.getpid()}")
        faiss.write_index(graph, str(partial))
        os.replace(partial, path)
        cached = sorted((p for p in path.parent.iterdir() if p.name.split("-")[0] in _INDEX_KINDS),
                        key=lambda p: p.stat().st_mtime, reverse=True)
        for old in cached[CACHED_INDEXES:]:
            old.unlink(missing_ok=True)
    except (OSError, RuntimeError):
        pass


CACHED_INDEXES = 16
_INDEX_KINDS = ("hnsw", "hnswpq", "ivfhnsw")


def _ratio_pass(d1: np.ndarray, d2: np.ndarray, ratio: float) -> np.ndarray:
    return d1 < ratio * d2


def _match_moped(index: MatchIndex, descriptors: np.ndarray, k: int, exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """k-ANN with the per-model ratio test (the paper's MOPED matcher); ``exact``: the exact k-NN instead."""
    rows, dists = (index.exact_knn if exact else index.knn)(descriptors, k)
    return moped_ratio_test(index.db, index.config, rows, dists)


def moped_ratio_test(db: ModelDatabase, config: MatchingConfig, rows: np.ndarray,
                     dists: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ``moped`` rule on each query's k neighbours ``rows`` (Q, k, -1 where none) sorted by their
    squared distances ``dists``: the matches' query indices and database rows.

    For each model among a query's k neighbours, its nearest is tested against the next neighbour that is
    a *different point*: of the same model where there is one, else of any model. Neighbours of the same
    model within ``same_point_m`` of the nearest's point are the same point seen again (another SIFT
    orientation, or another of the views a builder simulates) and are no evidence of ambiguity. When
    only such repeats follow, the last of them bounds the distance of any different point from below."""
    k = rows.shape[1]
    if k < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    valid = rows >= 0
    models = np.where(valid, db.model_of_row[np.clip(rows, 0, None)], -1).astype(np.int64)
    # The first (nearest) neighbour of each model in each query's list.
    first = valid.copy()
    for j in range(1, k):
        first[:, j] &= np.all(models[:, :j] != models[:, j:j + 1], axis=1)
    qi, pos = np.nonzero(first)
    points = db.points
    own = points[rows[qi, pos]]
    same_model, any_model, repeat = (np.full(len(qi), k) for _ in range(3))
    eps_sq = config.same_point_m ** 2
    for j in range(1, k):
        after = (j > pos) & valid[qi, j]
        same = after & (models[qi, j] == models[qi, pos])
        dup = same & (np.sum((points[np.clip(rows[qi, j], 0, None)] - own) ** 2, axis=1) <= eps_sq)
        repeat = np.where(dup, j, repeat)  # the last repeat
        distinct = after & ~dup
        same_model = np.where((same_model == k) & distinct & same, j, same_model)
        any_model = np.where((any_model == k) & distinct, j, any_model)
    second = np.where(same_model < k, same_model, np.where(any_model < k, any_model, repeat))
    ok = second < k
    qi, pos, second = qi[ok], pos[ok], second[ok]
    ok = _ratio_pass(dists[qi, pos], dists[qi, second], config.ratio)
    return qi[ok], rows[qi[ok], pos[ok]]


def _match_simple(index: MatchIndex, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, dists = index.knn(descriptors, 2)
    if rows.shape[1] < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ok = (rows[:, 1] >= 0) & _ratio_pass(dists[:, 0], dists[:, 1], index.config.ratio)
    qi = np.nonzero(ok)[0]
    return qi, rows[qi, 0]


def _match_posesec(index: MatchIndex, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    checks = dict(checks=index.config.checks)
    queries = normalized_descriptors(descriptors)
    qs, rs = [], []
    for tree, start in zip(index._trees, index.db.offsets[:-1]):
        if tree is None:
            continue
        out = index._parallel(lambda q, t=tree: t.knnSearch(q, 2, params=checks), queries)
        rows = np.concatenate([o[0] for o in out])
        dists = np.concatenate([o[1] for o in out])
        ok = (rows[:, 1] >= 0) & _ratio_pass(dists[:, 0], dists[:, 1], index.config.ratio)
        qi = np.nonzero(ok)[0]
        qs.append(qi)
        rs.append(rows[qi, 0].astype(np.int64) + start)
    return (np.concatenate(qs), np.concatenate(rs)) if qs else (np.zeros(0, np.int64), np.zeros(0, np.int64))


def integer_rows(descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint8 descriptors as float32 rows (exact integers) and their float32 inverse norms (1 for zero rows)."""
    rows = np.ascontiguousarray(descriptors, dtype=np.float32)
    norms = np.linalg.norm(rows, axis=1)
    norms[norms == 0] = 1.0
    return rows, (1.0 / norms).astype(np.float32)


def exact_two_nearest(queries: np.ndarray, inv_queries: np.ndarray, rows: np.ndarray, inv_rows: np.ndarray,
                      offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact two nearest rows and squared distances of every model, for every query: (Q, M, 2) each.
    ``exact_nearest_per_model`` with n = 2, but rows are -1 (distances inf) for models with fewer than two."""
    best_rows, best_d = exact_nearest_per_model(queries, inv_queries, rows, inv_rows, offsets, 2)
    small = np.diff(offsets) < 2
    best_rows[:, small] = -1
    best_d[:, small] = np.inf
    return best_rows, best_d


def exact_nearest_per_model(queries: np.ndarray, inv_queries: np.ndarray, rows: np.ndarray, inv_rows: np.ndarray,
                            offsets: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``n`` nearest rows and squared distances of every model, for every query: (Q, M, n) each, each
    model's sorted by (distance, row); a model of fewer than ``n`` rows leaves the rest -1 (distances inf).

    Rows and queries are ``integer_rows``: their float32 dot products are exact integers (< 2^24), and the
    distance between the unit vectors, |q/|q| - d/|d||^2 = 2 - 2 ((q.d x 1/|q|) x 1/|d|), is rounded in that
    order, as the OpenCL kernel does, so both give the same bits. Ties go to the lower row.
    Queries go in chunks of 16M distances.
    """
    nq, nm = len(queries), len(offsets) - 1
    chunk = max(1, (1 << 24) // max(1, len(rows)))
    best_rows = np.full((nq, nm, n), -1, np.int64)
    best_d = np.full((nq, nm, n), np.inf, np.float32)
    for q0 in range(0, nq, chunk):
        d2 = queries[q0:q0 + chunk] @ rows.T
        d2 *= inv_queries[q0:q0 + chunk, None]
        d2 *= inv_rows
        d2 *= -2.0
        d2 += 2.0
        np.maximum(d2, 0.0, out=d2)
        at = np.arange(len(d2))
        for m, (a, b) in enumerate(zip(offsets[:-1], offsets[1:])):
            part = d2[:, a:b]
            for j in range(min(n, b - a)):  # argmin takes the first of equal values: ties to the lower row
                nearest = np.argmin(part, axis=1)
                best_d[q0:q0 + chunk, m, j] = part[at, nearest]
                best_rows[q0:q0 + chunk, m, j] = nearest + a
                part[at, nearest] = np.inf
    return best_rows, best_d


def global_top_k(rows: np.ndarray, dists: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k best (Q, k) of per-model lists ``rows``, ``dists`` (Q, M, n), by (distance, row), -1 / inf last.

    With n >= k these are the exact k nearest rows of the whole database: a row among them has fewer than k
    rows before it, so fewer than k of its own model, and is in its model's list."""
    nq = rows.shape[0]
    rows, dists = rows.reshape(nq, -1), dists.reshape(nq, -1)
    key_rows = np.where(rows >= 0, rows, np.iinfo(np.int64).max)
    order = np.lexsort((key_rows, dists), axis=1)[:, :k]
    return np.take_along_axis(rows, order, axis=1), np.take_along_axis(dists, order, axis=1)


def _match_brute(index: MatchIndex, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, dists = index.two_nearest(queries)
    ok = (rows[:, :, 1] >= 0) & _ratio_pass(dists[:, :, 0], dists[:, :, 1], index.config.ratio)
    qi, mi = np.nonzero(ok)
    return qi, rows[qi, mi, 0]


def match_features(features: Features, index: MatchIndex) -> Matches:
    """Correspondences between ``features`` and the database behind ``index``, in ``index.config.mode``."""
    db = index.db
    if len(features) == 0 or len(db.descriptors) < 2:
        return Matches(np.zeros(0, np.int32), np.zeros(0, np.int64), np.zeros(0, np.int32),
                       np.zeros((0, 2), np.float32), np.zeros((0, 3), np.float32))
    mode = index.config.mode
    if mode == "moped":
        qi, rows = _match_moped(index, features.descriptors, index.config.k)
    elif mode in ("exact", "opencl"):
        qi, rows = _match_moped(index, features.descriptors, index.config.k, exact=True)
    elif mode == "simple":
        qi, rows = _match_simple(index, features.descriptors)
    elif mode == "posesec":
        qi, rows = _match_posesec(index, features.descriptors)
    elif mode == "brute":
        qi, rows = _match_brute(index, features.descriptors)
    else:
        raise ValueError(f"unknown matcher mode '{mode}'")
    model = db.model_of_row[rows]
    order = np.lexsort((qi, model))
    qi, rows, model = qi[order].astype(np.int32), rows[order], model[order].astype(np.int32)
    return Matches(qi, rows, model, features.xy[qi], db.points[rows])
