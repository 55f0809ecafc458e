"""Record topics of a running ROS 2 graph into a rosbag2 bag, without rosbag2.

``ros2 bag`` is not available here, so this module does its job with ``rosbags``: it attaches
raw (still serialised) subscriptions to a node, discovers topics periodically, and writes every
message as received into an MCAP (default) or sqlite3 rosbag2 bag. Each connection carries the
message definition and RIHS01 type hash that ``ros2 bag`` and the MCAP tools need to decode the
bag without our code, and the publishers' offered QoS profiles go into ``metadata.yaml``.
Writing is serialised by a lock, so any executor may call the callbacks; :meth:`close` is
idempotent and leaves a complete, readable bag.

Crash safety: rosbags writes the MCAP summary and ``metadata.yaml`` only in ``Writer.close()``,
and buffers an MCAP chunk until it holds 1 MiB (sqlite3: one transaction for the whole bag).
The recorder closes the chunk and flushes it to the file (sqlite3: commits) at least every
``flush_period_s``, so a recorder killed without warning loses at most that last fraction of a
second; :func:`ibvs_ilqg_ros.tools.bag_recovery.recover` (``scripts/record.py --recover``)
then makes the file a complete bag.
"""

from __future__ import annotations

import importlib
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
# Version 9 is what Jazzy's rosbag2 (0.26) writes; 8 is accepted for older readers.
BAG_VERSIONS = (8, 9)
# s of wall time between two flushes to the file: what a SIGKILL can lose at most, plus the
# callback latency.
FLUSH_PERIOD_S = 0.25
# Deep enough that a burst (images, lock-step bursts) is not dropped while the writer is busy.
SUBSCRIPTION_DEPTH = 500


def _qos_time(d: Duration) -> QosTime:
    ns = d.nanoseconds
    return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def qos_to_rosbags(p: QoSProfile) -> Qos:
    """An rclpy QoS profile as the rosbags ``Qos`` that goes into ``offered_qos_profiles``.

    rclpy's and rosbag2's enum values are both the rmw ones, so the values map one to one.
    """
    return Qos(
        history=QosHistory(int(p.history)),
        depth=int(p.depth),
        reliability=QosReliability(int(p.reliability)),
        durability=QosDurability(int(p.durability)),
        deadline=_qos_time(p.deadline),
        lifespan=_qos_time(p.lifespan),
        liveliness=QosLiveliness(int(p.liveliness)),
        liveliness_lease_duration=_qos_time(p.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(p.avoid_ros_namespace_conventions),
    )


def subscription_qos(offered: list[QoSProfile]) -> QoSProfile:
    """A QoS compatible with every offered profile, keeping as much as they all give.

    Like rosbag2's adaptive QoS: reliable only when every publisher is reliable (a reliable
    reader does not match a best-effort writer), transient-local only when every publisher is.
    """
    reliable = bool(offered) and all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=SUBSCRIPTION_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def message_class(type_name: str) -> type:
    """The Python class of a ROS type name such as ``sensor_msgs/msg/Image``."""
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


class BagRecorder:
    """Records topics seen by ``node`` into a new rosbag2 bag at ``path``.

    ``topics``: names to record (relative names are resolved in the node's namespace) or
    ``None`` for every topic discovered; ``exclude``: names never recorded. ``expected``
    ({topic: type}) are subscribed at once, reliable, before any publisher exists, so that a
    publisher's very first message is not lost to discovery; their connection (with the offered
    QoS) is added at the first message. ``stamp_ns`` gives each message's bag timestamp
    (default: system time at reception, as ``ros2 bag``). Other topics are (re-)discovered
    every ``discovery_period_s`` seconds of wall time. What was received is on disk (page cache)
    within ``flush_period_s`` seconds of wall time.
    """

    def __init__(
        self,
        node: Node,
        path: str | Path,
        *,
        topics: Iterable[str] | None = None,
        exclude: Iterable[str] = (),
        expected: dict[str, str] | None = None,
        storage: str = 'mcap',
        version: int = 9,
        discovery_period_s: float = 0.5,
        flush_period_s: float = FLUSH_PERIOD_S,
        stamp_ns: Callable[[], int] | None = None,
    ) -> None:
        if storage not in STORAGES:
            raise ValueError(f'storage {storage!r}: must be one of {tuple(STORAGES)}')
        if version not in BAG_VERSIONS:
            raise ValueError(f'bag version {version}: must be one of {BAG_VERSIONS}')
        if not discovery_period_s > 0.0:
            raise ValueError(f'discovery_period_s = {discovery_period_s}: must be > 0')
        if not flush_period_s > 0.0:
            raise ValueError(f'flush_period_s = {flush_period_s}: must be > 0')
        self.node = node
        self.path = Path(path)
        self.storage = storage
        self._wanted = None if topics is None else {node.resolve_topic_name(t) for t in topics}
        self._exclude = {node.resolve_topic_name(t) for t in exclude}
        self._stamp_ns = stamp_ns or time.time_ns
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self._lock = threading.Lock()
        self._closed = False
        self._subs: dict[str, object] = {}
        self._connections: dict[str, Connection] = {}
        self._skipped: set[str] = set()
        self.counts: dict[str, int] = {}
        self.types: dict[str, str] = {}
        self._writer = Writer(self.path, version=version, storage_plugin=STORAGES[storage])
        self._writer.open()
        self._flush_period_s = flush_period_s
        self._last_flush = time.monotonic()
        self.flushes = 0
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = node.create_timer(discovery_period_s, self.discover, clock=steady)
        self._flush_timer = node.create_timer(flush_period_s / 2.0, self._flush_due, clock=steady)
        for topic, type_name in (expected or {}).items():
            topic = node.resolve_topic_name(topic)
            if topic not in self._exclude:
                self._subscribe(topic, type_name, None)
        self.discover()

    @property
    def closed(self) -> bool:
        return self._closed

    def topics(self) -> list[str]:
        """Topics subscribed so far."""
        with self._lock:
            return sorted(self._subs)

    def caught_up(self) -> bool:
        """Every wanted topic with a publisher in the graph is subscribed and matched."""
        with self._lock:
            subs = dict(self._subs)
        for topic, _ in self.node.get_topic_names_and_types():
            if not self._wants(topic) or not self.node.count_publishers(topic):
                continue
            sub = subs.get(topic)
            if sub is None or not sub.get_publisher_count():
                return False
        return True

    def discover(self) -> None:
        """Subscribe to every wanted topic that has a publisher and is not yet recorded."""
        if self._closed:
            return
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self._subs and topic not in self._connections:
                self._adapt_expected(topic)
            if topic in self._subs or not self._wants(topic):
                continue
            if len(types) != 1:
                self._skip(topic, f'has {len(types)} types {types}')
                continue
            infos = self.node.get_publishers_info_by_topic(topic)
            if not infos:
                continue  # only subscribers so far: nothing to record yet
            self._subscribe(topic, types[0], [i.qos_profile for i in infos])

    def _adapt_expected(self, topic: str) -> None:
        """An expected topic whose publishers do not match the reliable subscription (they are
        best-effort): subscribe again with a QoS they match."""
        sub = self._subs[topic]
        infos = self.node.get_publishers_info_by_topic(topic)
        if (
            not infos
            or sub.get_publisher_count()
            or all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        ):
            return
        self.node.destroy_subscription(sub)
        qos = subscription_qos([i.qos_profile for i in infos])
        sub = self._raw_subscription(topic, message_class(self.types[topic]), qos)
        with self._lock:
            self._subs[topic] = sub

    def _wants(self, topic: str) -> bool:
        """Neither skipped nor excluded, and wanted (every topic when none were named)."""
        return (
            topic not in self._skipped
            and topic not in self._exclude
            and (self._wanted is None or topic in self._wanted)
        )

    def _raw_subscription(self, topic: str, cls: type, qos: QoSProfile) -> object:
        """A raw subscription whose messages go to the bag."""
        return self.node.create_subscription(
            cls, topic, lambda data, t=topic: self._on_message(t, data), qos, raw=True
        )

    def _skip(self, topic: str, why: str) -> None:
        self._skipped.add(topic)
        self.node.get_logger().warning(f'not recording {topic}: {why}')

    def _subscribe(self, topic: str, type_name: str, offered: list[QoSProfile] | None) -> None:
        """Subscribe; the connection is added now, or at the first message if not ``offered``."""
        try:
            cls = message_class(type_name)
            self._typestore.generate_msgdef(type_name, ros_version=2)
        except Exception as e:  # an unknown type must not stop the other topics
            self._skip(topic, f'type {type_name} unavailable ({e})')
            return
        with self._lock:
            if self._closed:
                return
            self.counts[topic] = 0
            self.types[topic] = type_name
            if offered is not None:
                self._add_connection(topic, offered)
        qos = (
            subscription_qos(offered)
            if offered is not None
            else QoSProfile(depth=SUBSCRIPTION_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
        )
        sub = self._raw_subscription(topic, cls, qos)
        with self._lock:  # topics() and caught_up() read it from other threads
            self._subs[topic] = sub

    def _add_connection(self, topic: str, offered: list[QoSProfile]) -> None:
        type_name = self.types[topic]
        self._connections[topic] = self._writer.add_connection(
            topic,
            type_name,
            msgdef=self._typestore.generate_msgdef(type_name, ros_version=2)[0],
            rihs01=self._typestore.hash_rihs01(type_name),
            offered_qos_profiles=[qos_to_rosbags(p) for p in offered],
        )

    def _on_message(self, topic: str, data: bytes) -> None:
        stamp = self._stamp_ns()
        offered = None
        if topic not in self._connections:  # an expected topic's first message
            offered = [i.qos_profile for i in self.node.get_publishers_info_by_topic(topic)]
        with self._lock:
            if self._closed:
                return
            if topic not in self._connections:
                self._add_connection(topic, offered or [])
            self._writer.write(self._connections[topic], stamp, data)
            self.counts[topic] += 1
            if time.monotonic() - self._last_flush >= self._flush_period_s:
                self._flush_locked()

    def _flush_due(self) -> None:
        """Timer: flush when the messages stopped coming before a flush was due."""
        with self._lock:
            if not self._closed and time.monotonic() - self._last_flush >= self._flush_period_s:
                self._flush_locked()

    def flush(self) -> None:
        """Put every message received so far into the file (no summary yet: see recover)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        # rosbags has no public flush: its storage writers' own members are used (rosbags 0.11,
        # rosbag2/storage_mcap.py McapWriter and storage_sqlite3.py Sqlite3Writer).
        storage = self._writer.storage
        if self.storage == 'mcap':
            if storage.chunk.msgs:  # schemas and channels alone wait for their first message
                storage.close_chunk()
            storage.bio.flush()
        else:
            storage.conn.commit()
        self._last_flush = time.monotonic()
        self.flushes += 1

    def close(self) -> None:
        """Stop recording and finish the bag (index, metadata.yaml); safe to call again."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.close()
        try:
            self.node.destroy_timer(self._timer)
            self.node.destroy_timer(self._flush_timer)
            for sub in self._subs.values():
                self.node.destroy_subscription(sub)
        except Exception:  # the node may already be destroyed; the bag is closed anyway
            pass

    def __enter__(self) -> BagRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
