"""Zenoh shared memory for the graph's large messages (frames, features) where the publisher and the
subscriber share a machine; the network (TCP) otherwise.

The mode is ``zenoh.shared_memory`` of dataflow.yaml (``moped launch --shared-memory``, ``moped worker
--shared-memory``); every process of the graph opens its session with it (``session_config``):

- ``buffers`` (the default): a process writes each payload of at least ``MIN_BYTES`` into a buffer of a
  shared-memory pool of its own and publishes the buffer. A subscriber on the same machine maps it and
  copies it once, into its inbox; to one that is not (another machine, a session with shared memory off)
  zenoh sends the bytes over the network, and the router does the same on each of its links. Smaller
  payloads, and one that finds the pool full, go as bytes (zenoh's own pool is off in this mode). A pool
  is one POSIX segment, made at the first large payload for ``POOL_PAYLOADS`` of its size (within
  ``POOL_MIN``..``POOL_MAX``); a payload over half of it makes a new pool for three of its own size (the
  old one stays, for the buffers still in flight). zenoh maps a segment whole into every process that
  receives from it, the router included, so RSS counts its pages in each of them (PSS shares them out):
  pools are kept to what the process sends.
- ``zenoh``: zenoh's own: each message over 3 KB is copied into the session's 16 MiB pool when it fits
  (zenoh 1.x ``transport/shared_memory/transport_optimization``), over TCP when it does not.
- ``off``: no shared memory in the session; the router's ``off`` sends everything through it over TCP.

Each message is encoded (msgpack, ``common.wire.messages``) before it is written into a buffer: this
module works on encoded payloads only, so a message is the same bytes whichever way it travels.
"""
from __future__ import annotations

import threading

import zenoh

MODES = ("buffers", "zenoh", "off")
DEFAULT_MODE = "buffers"
MIN_BYTES = 64 << 10  # smaller payloads go as bytes: a copy into zenoh's pool costs less than a buffer
POOL_PAYLOADS = 3  # a frame to each of two extraction processes while the next is written
POOL_MIN, POOL_MAX = 16 << 20, 192 << 20  # zenoh's own pool is 16 MiB; 192 MiB: five raw 4000x3000 frames


class SharedMemoryError(ValueError):
    """A mode that is not one of MODES; one line naming it."""


def check_mode(mode: str, where: str = "shared_memory") -> str:
    if mode not in MODES:
        raise SharedMemoryError(f"{where}: '{mode}' is not one of {', '.join(MODES)}")
    return mode


def configure(conf: zenoh.Config, mode: str) -> None:
    """Shared memory in a session's configuration: on with zenoh's own pool (``zenoh``: its defaults), on
    without it (``buffers``: the process's own buffers carry the large messages, the small ones go as
    bytes), or off."""
    conf.insert_json5("transport/shared_memory/enabled", "false" if check_mode(mode) == "off" else "true")
    conf.insert_json5("transport/shared_memory/transport_optimization/enabled", "true" if mode == "zenoh" else "false")


class SharedMemory:
    """One process's side of the mode: what it publishes (``payload``) and what it received (``received``,
    counted by the way it came: ``summary``)."""

    def __init__(self, mode: str = DEFAULT_MODE, pool_bytes: int = 0, warn=lambda line: None):
        self.mode, self.pool_bytes = check_mode(mode), pool_bytes  # 0: sized by the first large payload
        self.warn = warn  # told once, in one line, when no pool can be made (everything then goes as bytes)
        self._providers = []  # the pools made, the newest last (an older one may hold buffers in flight)
        self._lock = threading.Lock()  # publishers and subscribers call in from several threads
        self.sent = {"shared memory": 0, "bytes": 0}  # large payloads published: in buffers, as bytes
        self.counts = {"shared memory": [0, 0], "network": [0, 0]}  # large payloads received: [messages, bytes]

    def payload(self, data: bytes):
        """What to publish for the encoded message ``data``: a buffer of this process's pool holding it
        (``buffers``, when it is large and the pool has room), else ``data`` itself."""
        if len(data) < MIN_BYTES:
            return data
        buffer = None
        with self._lock:
            wanted = min(POOL_MAX, max(POOL_MIN, POOL_PAYLOADS * len(data)))
            first = self.mode == "buffers" and not self._providers
            if first or (self.mode == "buffers" and len(data) > self.pool_bytes // 2 and wanted > self.pool_bytes):
                self.pool_bytes = (self.pool_bytes or wanted) if first else wanted
                try:
                    self._providers.append(zenoh.shm.ShmProvider.default_backend(self.pool_bytes))
                except zenoh.ZError as exc:  # e.g. /dev/shm full, or a file size limit (ulimit -f)
                    self.mode = "off"
                    self.warn(f"shared memory: no pool of {self.pool_bytes >> 20} MiB ({exc}); large messages "
                              "go as bytes")
            if self.mode == "buffers" and len(data) <= self.pool_bytes // 2:
                try:  # never waits: a pool full after collecting and defragmenting sends the bytes instead
                    buffer = self._providers[-1].alloc(len(data), zenoh.shm.GarbageCollect(zenoh.shm.Defragment()))
                except zenoh.ZError:
                    pass
            self.sent["bytes" if buffer is None else "shared memory"] += 1
        if buffer is None:
            return data
        buffer[:] = data
        return buffer

    def received(self, payload: zenoh.ZBytes) -> bytes:
        """The bytes of a sample's payload, its way counted when it is large."""
        data = payload.to_bytes()
        if len(data) >= MIN_BYTES:
            way = "shared memory" if payload.as_shm() is not None else "network"
            with self._lock:
                self.counts[way][0] += 1
                self.counts[way][1] += len(data)
        return data

    def summary(self) -> str | None:
        """One line on the large messages sent and received (None when there were none)."""
        if not any(self.sent.values()) and not any(n for n, _ in self.counts.values()):
            return None
        got = ", ".join(f"{n} {'through' if way == 'shared memory' else 'over the'} {way} ({size / 2**20:.1f} MiB)"
                        for way, (n, size) in self.counts.items())
        return (f"large messages ({self.mode}): sent {self.sent['shared memory']} in shared-memory buffers and "
                f"{self.sent['bytes']} as bytes; received {got}")
