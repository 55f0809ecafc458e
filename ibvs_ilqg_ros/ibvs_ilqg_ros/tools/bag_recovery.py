"""Recovering a bag whose recorder was killed: what is on disk becomes a complete rosbag2 bag.

``rosbags`` writes ``metadata.yaml`` and the MCAP summary (chunk index, statistics, footer) only
when the writer is closed, so a recorder killed by SIGKILL or a power loss leaves a bag no reader
opens. :class:`~ibvs_ilqg_ros.tools.bag_recorder.BagRecorder` closes an MCAP chunk (or commits
the sqlite3 transaction) at least every ``flush_period_s``, so the file holds every message but
the last fraction of a second; this module reads those messages back (MCAP: the records up to
the first incomplete one; sqlite3: the committed rows, the journal rolled back) and writes them
into a new bag of the same storage with its ``metadata.yaml``, the job ``ros2 bag reindex`` and
``mcap recover`` do for rosbag2. The damaged file stays next to it as ``<file>.damaged``.
"""

from __future__ import annotations

import shutil
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_typestore

DAMAGED_SUFFIX = '.damaged'


@dataclass(frozen=True)
class Topic:
    """A connection found in a damaged file."""

    topic: str
    msgtype: str
    msgdef: str
    serialization_format: str
    offered_qos_profiles: str  # as stored (YAML)


@dataclass
class Recovery:
    """What :func:`recover` did: storage, messages per topic, what it could not use."""

    path: Path
    storage: str
    already_complete: bool = False
    counts: dict[str, int] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)  # topics whose type no typestore knows
    truncated: str = ''  # why the MCAP stream ended early ('' when it ended cleanly)

    @property
    def messages(self) -> int:
        return sum(self.counts.values())


def is_complete(path: Path) -> bool:
    """The bag has its metadata.yaml and rosbags opens it."""
    if not (path / 'metadata.yaml').is_file():
        return False
    try:
        with Reader(path):
            return True
    except Exception:
        return False


def _storage_file(path: Path) -> tuple[str, Path]:
    files = [
        (kind, f)
        for kind, pattern in (('mcap', '*.mcap'), ('sqlite3', '*.db3'))
        for f in sorted(path.glob(pattern))
    ]
    if len(files) != 1:
        found = ', '.join(f.name for _, f in files) or 'none'
        raise ValueError(f'{path}: expected one .mcap or .db3 file to recover, found {found}')
    return files[0]


def _mcap_records(file: Path, report: Recovery) -> Iterator[tuple[Topic, int, bytes]]:
    """(topic, log time ns, payload) of every complete message, in file order."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Schema] = {}
    topics: dict[int, Topic] = {}
    with file.open('rb') as f:
        records = StreamReader(f, record_size_limit=file.stat().st_size).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception as exc:  # the end of what was written before the kill
                report.truncated = f'{type(exc).__name__} at byte {f.tell()}'
                return
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                schema = schemas.get(record.schema_id)
                if schema is None:
                    continue
                topics[record.id] = Topic(
                    record.topic,
                    schema.name,
                    schema.data.decode(),
                    record.message_encoding,
                    record.metadata.get('offered_qos_profiles', ''),
                )
            elif isinstance(record, Message) and record.channel_id in topics:
                yield topics[record.channel_id], record.log_time, record.data


def _sqlite_records(file: Path) -> Iterator[tuple[Topic, int, bytes]]:
    """(topic, timestamp ns, payload) of every committed message, in insertion order.

    Opening the database read-write rolls back the transaction the kill interrupted (its hot
    journal), which is what makes the committed rows consistent.
    """
    conn = sqlite3.connect(str(file))
    try:
        defs = {
            row[0]: row[1]
            for row in conn.execute(
                'SELECT topic_type, encoded_message_definition FROM message_definitions'
            )
        }
        topics = {
            tid: Topic(name, msgtype, defs.get(msgtype, ''), fmt, qos or '')
            for tid, name, msgtype, fmt, qos in conn.execute(
                'SELECT id, name, type, serialization_format, offered_qos_profiles FROM topics'
            )
        }
        for tid, stamp, data in conn.execute(
            'SELECT topic_id, timestamp, data FROM messages ORDER BY id'
        ):
            if tid in topics:
                yield topics[tid], int(stamp), bytes(data)
    finally:
        conn.close()


def recover(path: str | Path, version: int = 9) -> Recovery:
    """Make ``path`` a complete bag from its damaged storage file; a complete bag is left as is.

    The recovered bag replaces the damaged file, which is kept as ``<file>.damaged``.
    ValueError when the folder holds no single storage file.
    """
    path = Path(path)
    if is_complete(path):
        storage = 'mcap' if any(path.glob('*.mcap')) else 'sqlite3'
        return Recovery(path, storage, already_complete=True)
    storage, damaged = _storage_file(path)
    report = Recovery(path, storage)
    work = path.parent / f'.{path.name}.recovering'
    shutil.rmtree(work, ignore_errors=True)
    out = work / path.name
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    typestore = get_typestore(Stores.ROS2_JAZZY)
    connections: dict[Topic, Connection | None] = {}
    records = _mcap_records(damaged, report) if storage == 'mcap' else _sqlite_records(damaged)
    writer = Writer(out, version=version, storage_plugin=plugin)
    writer.open()
    try:
        for topic, stamp, data in records:
            if topic not in connections:
                connections[topic] = _connection(writer, typestore, topic, report)
            conn = connections[topic]
            if conn is not None:
                writer.write(conn, stamp, data)
                report.counts[topic.topic] = report.counts.get(topic.topic, 0) + 1
        writer.close()
    except BaseException:
        writer.abort()
        shutil.rmtree(work, ignore_errors=True)
        raise
    # swap: the damaged file is kept aside, the recovered one and its metadata take its place
    damaged.rename(damaged.with_name(damaged.name + DAMAGED_SUFFIX))
    for f in sorted(out.iterdir()):
        f.rename(path / f.name)
    shutil.rmtree(work, ignore_errors=True)
    return report


def _connection(writer: Writer, typestore, topic: Topic, report: Recovery) -> Connection | None:
    """The recovered bag's connection for a topic; None (skipped) when its type is unknown.

    The type hash is not in an MCAP file (rosbag2 keeps it in metadata.yaml): it is computed
    from the type, as the recorder did.
    """
    try:
        rihs01 = typestore.hash_rihs01(topic.msgtype)
        msgdef = topic.msgdef or typestore.generate_msgdef(topic.msgtype, ros_version=2)[0]
    except Exception as exc:
        report.skipped.append(f'{topic.topic} [{topic.msgtype}]: {exc}')
        return None
    return writer.add_connection(
        topic.topic,
        topic.msgtype,
        msgdef=msgdef,
        rihs01=rihs01,
        serialization_format=topic.serialization_format or 'cdr',
        offered_qos_profiles=parse_qos(topic.offered_qos_profiles)
        if topic.offered_qos_profiles
        else [],
    )
