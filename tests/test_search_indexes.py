"""The search indexes behind ``moped`` matching (``matching.index``): where one must be exact it is, each has
its own cache file, and the graph is the same whatever the number of build threads."""
import numpy as np
import pytest

import common.detect.matching as matching
from common.detect.config import ConfigError, DetectorConfig, MatchingConfig
from common.detect.features import Features
from common.detect.matching import MatchIndex, match_features
from common.models.database import Model, ModelDatabase


def tiny_database(seed: int = 0, models: int = 3, rows: int = 300) -> ModelDatabase:
    rng = np.random.default_rng(seed)
    out = []
    for m in range(models):
        base = rng.integers(0, 256, (rows // 3, 128))
        desc = np.clip(np.concatenate([base + rng.integers(-20, 21, base.shape) for _ in range(3)]), 0, 255)
        out.append(Model(f"m{m}", rng.uniform(-0.1, 0.1, (len(desc), 3)).astype(np.float32), desc.astype(np.uint8),
                         np.array([[-0.1] * 3, [0.1] * 3], np.float32)))
    return ModelDatabase(out)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(matching, "_GRAPHS", {})
    return tmp_path / "moped-flow" / "indexes"


def queries_of(db: ModelDatabase, seed: int = 1) -> Features:
    rng = np.random.default_rng(seed)
    rows = np.concatenate([m.descriptors for m in db.models])[rng.choice(len(db.points), 200, replace=False)]
    desc = np.clip(rows.astype(int) + rng.integers(-12, 13, rows.shape), 0, 255).astype(np.uint8)
    return Features(rng.uniform(0, 640, (len(desc), 2)).astype(np.float32), desc)


@pytest.mark.usefixtures("cache")
def test_an_inverted_file_that_scans_every_list_and_reranks_every_row_is_the_exact_search():
    db = tiny_database()
    features = queries_of(db)
    exact = MatchIndex(db, MatchingConfig(mode="exact"))
    ivf = MatchIndex(db, DetectorConfig().with_overrides({"matching.index": "ivf-hnsw", "matching.ivf_nlist": 8,
                                                          "matching.ivf_nprobe": 8, "matching.rerank": 10_000}).matching)
    for k in (2, 4, 30):
        rows, dists = ivf.knn(features.descriptors, k)
        ref_rows, ref_dists = exact.exact_knn(features.descriptors, k)
        np.testing.assert_array_equal(dists, ref_dists)  # bit for bit: the same exact distances
        np.testing.assert_array_equal(rows, ref_rows)
    a, b = match_features(features, ivf), match_features(features, exact)
    assert len(a) > 20
    np.testing.assert_array_equal(a.query, b.query)
    np.testing.assert_array_equal(a.row, b.row)


def test_each_index_has_its_own_cache_file_and_a_cached_one_finds_the_same(cache):
    db = tiny_database(2)
    features = queries_of(db, 3)
    configs = {"hnsw": MatchingConfig(), "hnsw-m8": MatchingConfig(hnsw_m=8),
               "hnsw-pq": MatchingConfig(index="hnsw-pq", pq_bytes=16),
               "ivf-hnsw": MatchingConfig(index="ivf-hnsw", ivf_nlist=4)}
    built = {name: MatchIndex(db, c).knn(features.descriptors, 4) for name, c in configs.items()}
    assert len(list(cache.iterdir())) == 4
    matching._GRAPHS.clear()  # as a new process: read from the cache
    for name, c in configs.items():
        rows, dists = MatchIndex(db, c).knn(features.descriptors, 4)
        np.testing.assert_array_equal(rows, built[name][0])
        assert np.all(np.diff(dists, axis=1) >= 0)
    with pytest.raises(ConfigError):
        DetectorConfig().with_overrides({"matching.index": "ivf"})


def test_the_graph_is_the_same_on_one_and_on_two_build_threads(cache):
    import faiss
    if not hasattr(faiss, "hnsw_add_vertices_deterministic"):
        pytest.skip("this faiss builds the graph in a racy order on several threads: built on one")
    db = tiny_database(4, models=4, rows=3000)  # batches of more than 100 rows: built in parallel
    graphs = []
    for threads in (1, 2):
        matching._GRAPHS.clear()
        for f in cache.glob("*"):
            f.unlink()
        graph = MatchIndex(db, MatchingConfig(threads=threads))._graph
        graphs.append((faiss.vector_to_array(graph.hnsw.neighbors), faiss.vector_to_array(graph.hnsw.levels)))
    np.testing.assert_array_equal(graphs[0][0], graphs[1][0])
    np.testing.assert_array_equal(graphs[0][1], graphs[1][1])
