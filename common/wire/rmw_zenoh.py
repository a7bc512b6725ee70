"""ROS 2 publishers on plain zenoh, the way rmw_zenoh_cpp publishes, so that a ROS 2 node on rmw_zenoh
subscribes with no bridge (``moped launch --ros2``, stages.ros2).

The format is rmw_zenoh's design document (github.com/ros2/rmw_zenoh, docs/design.md: "Topic and Service
name mapping to Zenoh key expressions", "Graph Cache", "Publishers"), with the details it leaves to the code
taken from rmw_zenoh_cpp (src/detail/liveliness_utils.cpp, qos.cpp):

- **data**: ``<domain_id>/<topic without its leading slash>/<DDS type name>/<RIHS01 type hash>``, e.g.
  ``0/moped/detections/vision_msgs::msg::dds_::Detection3DArray_/RIHS01_...``; the payload is the CDR
  message (with its 4-byte encapsulation header).
- **attachment** of every sample: 33 bytes, the sequence number (int64 little endian, 1 for a publisher's
  first message, one more for each), the source timestamp (int64 little endian, ns since the Unix epoch, when
  it was published), one byte holding the GID's length (16) and the 16 bytes of the publisher's GID.
- **GID**: the XXH3-128 hash of the publisher's liveliness key expression, its low 64 bits then its high 64
  bits, each little endian (as rmw_zenoh_cpp computes it; any constant 16 bytes would do for a subscriber).
- **liveliness tokens** (what ``ros2 node list`` / ``ros2 topic list`` read): a node
  ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node name>`` and per publisher
  ``@ros2_lv/<domain>/<zid>/<nid>/<id>/MP/<enclave>/<namespace>/<node name>/<topic>/<type>/<hash>/<qos>``:
  ``zid`` the zenoh session's id, ``nid`` the node's id in the session and ``id`` the entity's, names
  mangled (each ``/`` as ``%``: enclave and namespace ``/`` are ``%``, topic ``/moped/detections`` is
  ``%moped%detections``), and the QoS in rmw_zenoh's compact form
  ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>``,
  each field empty where it is rmw_zenoh's default (reliable, volatile, keep last 42, infinite durations,
  automatic liveliness): keep last 10 is ``::,10:,:,:,,``.
"""
from __future__ import annotations

import struct
import threading
import time

import zenoh

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
_ATTACHMENT = struct.Struct("<qqB16s")


def dds_type_name(msgtype: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_``, the type name in rmw_zenoh's key expressions."""
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    return name.replace("/", "%")


def topic_key(domain: int, topic: str, msgtype: str, type_hash: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash}"


def qos_keyexpr(depth: int = 10) -> str:
    """rmw_zenoh's compact QoS of a reliable, volatile, keep-last ``depth`` publisher."""
    return f"::,{depth if depth != 42 else ''}:,:,:,,"


def node_token(domain: int, zid: str, nid: int, name: str, namespace: str = "/", enclave: str = "/") -> str:
    return f"{ADMIN_SPACE}/{domain}/{zid}/{nid}/{nid}/NN/{mangle(enclave)}/{mangle(namespace)}/{name}"


def publisher_token(domain: int, zid: str, nid: int, entity: int, node: str, topic: str, msgtype: str,
                    type_hash: str, depth: int = 10, namespace: str = "/", enclave: str = "/") -> str:
    return (f"{ADMIN_SPACE}/{domain}/{zid}/{nid}/{entity}/MP/{mangle(enclave)}/{mangle(namespace)}/{node}/"
            f"{mangle(topic)}/{dds_type_name(msgtype)}/{type_hash}/{qos_keyexpr(depth)}")


def gid(liveliness_key: str) -> bytes:
    """The entity's 16-byte GID, as rmw_zenoh_cpp derives it from its liveliness key expression."""
    import xxhash
    return xxhash.xxh3_128_intdigest(liveliness_key.encode()).to_bytes(GID_SIZE, "little")


def attachment(sequence: int, timestamp_ns: int, source_gid: bytes) -> bytes:
    return _ATTACHMENT.pack(sequence, timestamp_ns, len(source_gid), source_gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID); ValueError for anything but the 33-byte form."""
    if len(data) != _ATTACHMENT.size:
        raise ValueError(f"attachment of {len(data)} bytes, expected {_ATTACHMENT.size}")
    sequence, stamp, length, source_gid = _ATTACHMENT.unpack(data)
    if length != GID_SIZE:
        raise ValueError(f"attachment GID length {length}, expected {GID_SIZE}")
    return sequence, stamp, source_gid


class Publisher:
    """One ROS 2 publisher: its zenoh publisher, liveliness token, GID and sequence numbers. ``publish``
    never blocks the caller on a slow subscriber (congestion control DROP, as rmw_zenoh's keep-last
    publishers): what a ROS 2 consumer cannot take is dropped for it, not for the graph."""

    def __init__(self, session: zenoh.Session, domain: int, zid: str, nid: int, entity: int, node: str,
                 topic: str, msgtype: str, type_hash: str, depth: int = 10, namespace: str = "/"):
        self.topic, self.msgtype = topic, msgtype
        self.key = topic_key(domain, topic, msgtype, type_hash)
        self.token_key = publisher_token(domain, zid, nid, entity, node, topic, msgtype, type_hash, depth, namespace)
        self.gid = gid(self.token_key)
        self.sequence = 0
        self._lock = threading.Lock()
        self._publisher = session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP,
                                                    reliability=zenoh.Reliability.RELIABLE)
        self._token = session.liveliness().declare_token(self.token_key)

    def publish(self, cdr: bytes) -> int:
        """Put one CDR message with its attachment; its sequence number."""
        with self._lock:
            self.sequence += 1
            self._publisher.put(cdr, attachment=attachment(self.sequence, time.time_ns(), self.gid))
            return self.sequence

    def close(self) -> None:
        self._token.undeclare()
        self._publisher.undeclare()


class Node:
    """A ROS 2 node on a zenoh session: its ``NN`` liveliness token, and its publishers (entity ids 1, 2, ...
    in the order they are declared)."""

    def __init__(self, session: zenoh.Session, domain: int, name: str, namespace: str = "/", nid: int = 0):
        self.session, self.domain, self.name, self.namespace, self.nid = session, domain, name, namespace, nid
        self.zid = str(session.info.zid())
        self.token_key = node_token(domain, self.zid, nid, name, namespace)
        self._token = session.liveliness().declare_token(self.token_key)
        self.publishers: list[Publisher] = []

    def publisher(self, topic: str, msgtype: str, type_hash: str, depth: int = 10) -> Publisher:
        pub = Publisher(self.session, self.domain, self.zid, self.nid, len(self.publishers) + 1, self.name, topic,
                        msgtype, type_hash, depth, self.namespace)
        self.publishers.append(pub)
        return pub

    def close(self) -> None:
        for pub in self.publishers:
            pub.close()
        self._token.undeclare()
