"""What the graph serves to a process attached from another machine, so that it needs no files there.

The launcher serves, over zenoh, everything a stage needs: the run's configuration (the DetectorConfig
overrides, seed included), the camera and the passes' deadlines travel in GraphInfo (on ``graph``); the
model database travels as a blob: a deterministic tar archive of the launcher's snapshot folder
(``database_archive``), named by its SHA-256 and served in chunks by a queryable under ``graph/blob/``
(``serve_blobs``):

- a query for ``graph/blob/<sha256>`` answers a msgpack map ``{"sha256", "size", "chunk_bytes", "chunks"}``;
- a query for ``graph/blob/<sha256>/<i>`` answers chunk ``i`` (bytes ``i * chunk_bytes`` on);
- the chunk size is the asker's (``?chunk_bytes=N``, within ``MIN_CHUNK_BYTES`` .. ``MAX_CHUNK_BYTES``;
  ``CHUNK_BYTES`` by default), so that no reply is ever larger than the asker wants;
- an unknown hash gets an error reply naming it.

A process that joined from outside fetches the archive (``fetch_blob``: chunks a few at a time, the whole
checked against its SHA-256), unpacks it beside the cache's snapshots and renames it into place atomically,
once it has checked that it holds the run's database (``fetch_database``). The next process on that machine
finds it in the cache and fetches nothing. Every failure is one line naming the key (ConnectError: the graph
does not answer; JoinError: what it answered is not what was asked for).
"""
from __future__ import annotations

import collections
import hashlib
import io
import re
import shutil
import tarfile
import tempfile
import time
from pathlib import Path, PurePosixPath

import msgpack
import zenoh

from common.wire.topics import Topics
from stages.node import ConnectError, JoinError

CHUNK_BYTES = 1 << 20  # the size of the chunks a client asks for (a test lowers it)
MIN_CHUNK_BYTES, MAX_CHUNK_BYTES = 1 << 10, 16 << 20  # what the server agrees to
MAX_BLOB_BYTES = 4 << 30  # the largest blob a client takes (it holds the blob in memory)
IN_FLIGHT = 4  # chunk queries a client keeps in flight
FETCH_WAIT_S = 30.0

SHA256 = re.compile(r"[0-9a-f]{64}")
DATABASE_HASH = re.compile(r"[0-9a-f]{32}")


def blob_sha(data: bytes) -> str:
    """The name a blob is served under: its SHA-256, 64 hex digits."""
    return hashlib.sha256(data).hexdigest()


def database_archive(folder: Path) -> bytes:
    """The snapshot folder's model files (``common.models.database.snapshot_database``) as an uncompressed tar,
    byte-identical for the same files: names sorted, mtime, uid and gid 0, no user or group names, mode 644."""
    from common.models.database import model_files
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for path in sorted(model_files(folder), key=lambda p: p.name):
            data = path.read_bytes()
            member = tarfile.TarInfo(path.name)
            member.size, member.mtime, member.mode = len(data), 0, 0o644
            member.uid = member.gid = 0
            member.uname = member.gname = ""
            tar.addfile(member, io.BytesIO(data))
    return out.getvalue()


def unpack_archive(data: bytes, folder: Path, where: str = "archive") -> None:
    """Write the archive's files into ``folder`` (which exists); JoinError (one line, naming ``where``) for
    anything but plain files with plain names: an absolute path, ``..``, a sub-folder, a link or a device."""
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
            for member in tar:
                name = member.name
                if name.startswith("/") or PurePosixPath(name).is_absolute():
                    raise JoinError(f"{where}: member '{name}' has an absolute path: refused")
                if ".." in PurePosixPath(name).parts:
                    raise JoinError(f"{where}: member '{name}' leaves its folder (..): refused")
                if "/" in name or "\\" in name or name in ("", "."):
                    raise JoinError(f"{where}: member '{name}' is not a plain file name: refused")
                if not member.isfile():
                    raise JoinError(f"{where}: member '{name}' is not a regular file: refused")
                (folder / name).write_bytes(tar.extractfile(member).read())
    except tarfile.TarError as exc:
        raise JoinError(f"{where}: not a tar archive ({exc})") from None


# The launcher's side.

def serve_blobs(session: zenoh.Session, topics: Topics, blobs: dict[str, bytes]) -> zenoh.Queryable:
    """Serve ``blobs`` (sha256 -> bytes, see ``blob_sha``; the dict may grow later) under ``graph/blob/``;
    keep the returned queryable (undeclare it to stop)."""
    root = topics.blob("")

    def on_query(query: zenoh.Query) -> None:
        key = str(query.key_expr)
        parts = key[len(root) + 1:].split("/") if key.startswith(root + "/") else []
        if not parts or not SHA256.fullmatch(parts[0]) or len(parts) > 2:
            return  # a wildcard or malformed key: nothing to say
        data = blobs.get(parts[0])
        if data is None:
            query.reply_err(f"{key}: no such blob here".encode())
            return
        try:
            chunk = int(query.parameters.get("chunk_bytes") or CHUNK_BYTES)
        except ValueError:
            chunk = CHUNK_BYTES
        chunk = min(max(chunk, MIN_CHUNK_BYTES), MAX_CHUNK_BYTES)
        chunks = -(-len(data) // chunk)
        if len(parts) == 1:
            query.reply(query.key_expr, msgpack.packb({"sha256": parts[0], "size": len(data),
                                                       "chunk_bytes": chunk, "chunks": chunks}))
        elif parts[1].isdigit() and int(parts[1]) < chunks:
            i = int(parts[1])
            query.reply(query.key_expr, data[i * chunk:(i + 1) * chunk])
        else:
            query.reply_err(f"{key}: no such chunk (the blob has {chunks} of {chunk} bytes)".encode())

    return session.declare_queryable(topics.blobs, on_query)


# The attached process's side.

def _query(session: zenoh.Session, selector: str, timeout: float):
    """Send one query now; its replies, read later, as (payload bytes, None) or (None, the error's line)."""
    handler = session.get(selector, timeout=timeout)

    def replies():
        for reply in handler:
            if reply.ok is not None:
                yield reply.ok.payload.to_bytes(), None
            else:
                text = reply.err.payload.to_bytes().decode("utf-8", "replace").strip()
                yield None, (text.splitlines() or ["error"])[0]
    return replies()


def _answer(replies, key: str) -> bytes | None:
    """The first good answer; ConnectError with the graph's reason when it only refused; None for silence."""
    refused = None
    for ok, err in replies:
        if ok is not None:
            return ok
        refused = refused or err
    if refused is not None:
        raise ConnectError(f"{key}: the graph refused: {refused}")
    return None


def fetch_blob(session: zenoh.Session, topics: Topics, sha: str, wait_s: float = FETCH_WAIT_S) -> bytes:
    """The blob named ``sha`` from the graph, chunk by chunk (``CHUNK_BYTES`` each, ``IN_FLIGHT`` at a time),
    checked against its SHA-256. ConnectError when the graph does not answer within ``wait_s`` (or refuses),
    JoinError when what it sends is not that blob; one line, naming the key."""
    key = topics.blob(sha)
    if not SHA256.fullmatch(sha):
        raise JoinError(f"{key}: not a blob name (64 hex digits of SHA-256)")
    deadline, meta = time.time() + wait_s, None
    while meta is None:
        meta = _answer(_query(session, f"{key}?chunk_bytes={CHUNK_BYTES}", min(2.0, wait_s)), key)
        if meta is None:
            if time.time() > deadline:
                raise ConnectError(f"no graph answered on {key} within {wait_s:g} s")
            time.sleep(0.2)
    try:
        info = msgpack.unpackb(meta, raw=False)
        size, chunk, chunks = (info[k] for k in ("size", "chunk_bytes", "chunks"))
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (size, chunk, chunks)) \
                or size < 0 or chunk < 1 or chunks != -(-size // chunk):
            raise ValueError("inconsistent size, chunk_bytes and chunks")
    except Exception as exc:  # msgpack raises several types for garbage
        raise JoinError(f"{key}: not a blob description ({type(exc).__name__}: {exc})") from None
    if size > MAX_BLOB_BYTES:
        raise JoinError(f"{key}: {size / 2**20:.0f} MiB exceeds the {MAX_BLOB_BYTES >> 20} MiB a blob may have")
    data, pending = bytearray(), collections.deque()

    def take() -> None:
        i, chunk_key, replies = pending.popleft()
        part = _answer(replies, chunk_key)
        if part is None:
            raise ConnectError(f"no graph answered on {chunk_key} within {wait_s:g} s")
        if len(part) != min(chunk, size - i * chunk):
            raise JoinError(f"{chunk_key}: {len(part)} bytes, expected {min(chunk, size - i * chunk)}")
        data.extend(part)

    for i in range(chunks):
        chunk_key = topics.blob_chunk(sha, i)
        # sent at once; the replies queue until take() reads them, in order
        pending.append((i, chunk_key, _query(session, f"{chunk_key}?chunk_bytes={chunk}", wait_s)))
        if len(pending) >= IN_FLIGHT:
            take()
    while pending:
        take()
    found = blob_sha(bytes(data))
    if found != sha:
        raise JoinError(f"{key}: the bytes received hash to {found[:12]}, not {sha[:12]}: refused")
    return bytes(data)


def fetch_database(session: zenoh.Session, topics: Topics, database_hash: str, archive_sha: str,
                   wait_s: float = FETCH_WAIT_S) -> Path:
    """The run's model database as a folder of native files, ``cache_dir()/databases/<database_hash>``:
    the one already there, else the graph's archive ``archive_sha`` fetched, unpacked beside it and renamed
    into place once it is checked to be that database (JoinError, one line, if it is not)."""
    from common.models.database import ModelError, cache_dir, database_hash as content_hash, load_database
    if not DATABASE_HASH.fullmatch(database_hash or ""):
        raise JoinError(f"graph at {topics.graph}: '{database_hash}' is not a database hash")
    folder = cache_dir() / "databases" / database_hash
    if folder.is_dir():
        return folder
    if not archive_sha:
        raise JoinError(f"graph at {topics.graph} serves no model database (a launcher from before "
                        f"stages.serving?): start this process with the models instead")
    data = fetch_blob(session, topics, archive_sha, wait_s)
    where = topics.blob(archive_sha)
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=folder.parent))
    except OSError as exc:
        raise JoinError(f"model database {folder}: {exc.strerror or exc}") from None
    try:
        unpack_archive(data, staging, where)
        try:
            db, errors = load_database(staging)
        except ModelError as exc:
            raise JoinError(f"{where}: {exc}") from None
        found = content_hash(db)
        if errors or found != database_hash:
            raise JoinError(f"{where}: the model database received is {found[:12]}, this graph's is "
                            f"{database_hash[:12]}{f' ({errors[0]})' if errors else ''}: refusing to join")
        try:
            staging.rename(folder)
        except OSError:  # another process on this machine fetched it first
            pass
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return folder
