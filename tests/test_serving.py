"""What the graph serves to a process attached from outside (issue 16: nothing to copy to a second machine),
for real: a running graph, a client session on loopback with an empty cache, no mocks."""
from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import tarfile

import numpy as np
import pytest
import zenoh

from common.detect.camera import parse_intrinsics
from common.detect.config import DetectorConfig, parse_set_options
from common.detect.features import extract_features, read_image
from common.detect.matching import MatchIndex, match_features
from common.models.database import Model, ModelDatabase, database_hash, load_database, snapshot_database
from common.wire.topics import Topics
from launcher.dataflow import load_dataflow
from launcher.demo import ensure_demo
from launcher.graph import DEFAULT_DATAFLOW
from stages import serving
from stages.node import ConnectError, JoinError, Node, NodeSpec, session_config
from test_graph import ROOT, Launch, wait_for_tokens
from test_reliability import DEMO_CAMERA, client

SET = ("matching.k=5",)
SEED = 7


def small_database(seed=0) -> ModelDatabase:
    rng = np.random.default_rng(seed)
    return ModelDatabase([Model(name, rng.normal(size=(50, 3)), rng.integers(0, 256, (50, 128)))
                          for name in ("a-model", "b-model", "c-model")])


def tar_of(*members) -> bytes:
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w") as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return out.getvalue()


def test_database_archive_is_byte_identical_for_two_snapshots_and_unpacks_to_the_same_database(tmp_path):
    db = small_database()
    digest = database_hash(db)
    first = snapshot_database(db, digest, tmp_path / "one")
    second = snapshot_database(small_database(), digest, tmp_path / "two")
    for path in second.iterdir():  # other times, as a snapshot written later has
        os.utime(path, (1_000_000, 1_000_000))
    archive = serving.database_archive(first)
    assert archive == serving.database_archive(second)
    (tmp_path / "out").mkdir()
    serving.unpack_archive(archive, tmp_path / "out")
    unpacked, errors = load_database(tmp_path / "out")
    assert not errors and database_hash(unpacked) == digest and unpacked.names == ["a-model", "b-model", "c-model"]


@pytest.mark.parametrize("name, why", [("/tmp/evil.moped.npz", "absolute path"), ("../evil.moped.npz", "(..)"),
                                       ("sub/evil.moped.npz", "not a plain file name")])
def test_an_archive_member_outside_its_folder_is_refused_in_one_line_and_nothing_is_written(tmp_path, name, why):
    (tmp_path / "out").mkdir()
    with pytest.raises(JoinError) as refused:
        serving.unpack_archive(tar_of((name, b"x")), tmp_path / "out", "the archive")
    assert why in str(refused.value) and name in str(refused.value) and "\n" not in str(refused.value)
    assert not list(tmp_path.rglob("evil*"))


@pytest.fixture(scope="module")
def graph():
    """One external-source demo graph for the module (kept out of conftest's per-test stop), with its
    launch options, and a client session to it: (demo, endpoint, session, GraphInfo). The demo lives in the
    cache: it is found before a test points the cache elsewhere."""
    demo = ensure_demo()
    sets = [arg for s in SET for arg in ("--set", s)]
    launch = Launch("--source", "external", "--models", str(demo.models), *DEMO_CAMERA, "--seed", str(SEED), *sets)
    Launch.started.remove(launch)
    try:
        endpoint = launch.wait_listening()
        session, info = client(endpoint)
        yield demo, endpoint, session, info
        session.close()
    finally:
        launch.proc.terminate()
        launch.proc.wait(30)
        launch._reader.join(10)
        launch.proc.stdout.close()
        launch.proc.stderr.close()


@pytest.fixture
def empty_cache(tmp_path, monkeypatch):
    """This process's cache (where fetched databases go) is an empty folder, as on another machine."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_the_graph_serves_the_camera_configuration_and_deadlines_the_launcher_used(graph):
    _, _, _, info = graph
    flow = load_dataflow(DEFAULT_DATAFLOW)
    assert info.camera == parse_intrinsics(DEMO_CAMERA[1]).to_dict()
    assert info.config == {**flow.config, **parse_set_options(list(SET)), "seed": SEED}
    assert DetectorConfig().with_overrides(info.config).seed == SEED
    assert info.deadlines == {p: flow.timeout_s(p) for p in ("coarse", "fine")}
    assert serving.SHA256.fullmatch(info.database_blob)


def test_a_database_fetched_in_many_chunks_into_an_empty_cache_is_the_graphs(graph, empty_cache, monkeypatch):
    demo, _, session, info = graph
    monkeypatch.setattr(serving, "CHUNK_BYTES", 64 << 10)
    archive = serving.fetch_blob(session, Topics(), info.database_blob)
    assert len(archive) > 8 * serving.CHUNK_BYTES  # it did span several chunks
    folder = serving.fetch_database(session, Topics(), info.database_hash, info.database_blob)
    assert folder == empty_cache / "moped-flow" / "databases" / info.database_hash
    db, errors = load_database(folder)
    local, _ = load_database(demo.models)
    assert not errors and database_hash(db) == info.database_hash and db.names == info.models == local.names
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".staging-")]
    # the next process on this machine finds it there and asks the graph for nothing
    assert serving.fetch_database(session, Topics(), info.database_hash, "0" * 64) == folder


@pytest.mark.usefixtures("empty_cache")
def test_matching_against_the_fetched_database_is_identical_to_matching_against_the_local_one(graph):
    demo, _, session, info = graph
    config = DetectorConfig().with_overrides(info.config)
    fetched, _ = load_database(serving.fetch_database(session, Topics(), info.database_hash, info.database_blob))
    local, _ = load_database(demo.models)
    features = extract_features(read_image(sorted(demo.images.iterdir())[0]), config.extraction)
    ours, theirs = (match_features(features, MatchIndex(db, config.matching)) for db in (fetched, local))
    assert len(ours.query) > 0
    for name in ("query", "row", "model", "xy", "xyz"):
        assert np.array_equal(getattr(ours, name), getattr(theirs, name)), name


def test_a_stage_joined_from_outside_takes_config_camera_deadlines_and_database_from_the_graph(graph, empty_cache):
    _, endpoint, _, info = graph
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    spec = NodeSpec("probe", "matching", endpoint)  # no run, models, camera or config: as moped worker makes it
    node = Node(spec)
    try:
        assert (spec.run, spec.config, spec.camera) == (info.run_id, info.config, info.camera)
        assert spec.options["deadlines"] == info.deadlines
        db = spec.model_database(node.session)
        assert database_hash(db) == info.database_hash
        assert (empty_cache / "moped-flow" / "databases" / info.database_hash).is_dir()
    finally:
        node.stop()
        node.close()
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def test_a_matching_process_started_with_no_files_fetches_the_database_and_goes_live(graph, empty_cache):
    _, endpoint, session, info = graph
    spec = {"node": "remote-matching", "stage": "matching", "endpoint": endpoint}  # no run, models, camera
    proc = subprocess.Popen([sys.executable, "-m", "stages.matching", "--spec", json.dumps(spec)], cwd=ROOT,
                            env={**os.environ, "XDG_CACHE_HOME": str(empty_cache)}, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_tokens(session, ["remote-matching"], timeout=30)
        assert (empty_cache / "moped-flow" / "databases" / info.database_hash).is_dir()
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert proc.returncode in (0, -signal.SIGTERM), err


def test_an_unknown_blob_is_one_line_naming_its_key(graph):
    _, _, session, _ = graph
    key = Topics().blob("0" * 64)
    with pytest.raises(ConnectError) as refused:
        serving.fetch_blob(session, Topics(), "0" * 64, wait_s=5)
    assert key in str(refused.value) and "no such blob" in str(refused.value) and "\n" not in str(refused.value)
    with pytest.raises(JoinError, match="not a blob name"):
        serving.fetch_blob(session, Topics(), "../../etc", wait_s=5)


def test_bytes_that_do_not_hash_to_their_name_are_refused_in_one_line(graph, empty_cache):
    _, endpoint, _, info = graph
    tampered = "f" * 64
    prefix = Topics("moped-test-tampered/")
    server = zenoh.open(session_config("client", connect=[endpoint]))
    try:
        archive = serving.fetch_blob(server, Topics(), info.database_blob)
        blobs = {tampered: archive[:-1] + bytes([archive[-1] ^ 1]), info.database_blob: archive}
        serving.serve_blobs(server, prefix, blobs)
        with pytest.raises(JoinError) as refused:
            serving.fetch_blob(server, prefix, tampered, wait_s=5)
        assert prefix.blob(tampered) in str(refused.value) and "\n" not in str(refused.value)
        # an archive that is not the database the graph names: refused, and nothing lands in the cache
        other = "0" * 32
        with pytest.raises(JoinError, match=f"received is {info.database_hash[:12]}, this graph's is 000000000000"):
            serving.fetch_database(server, prefix, other, info.database_blob)
        assert not (empty_cache / "moped-flow" / "databases" / other).exists()
    finally:
        server.close()
