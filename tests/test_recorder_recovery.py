"""A bag whose recorder died without closing it: on disk within the flush period, then recovered.

The state a SIGKILL leaves is taken here as a copy of the bag folder while the recorder is still
open (the copy sees what the file system holds, as a killed process would leave it): no
metadata.yaml, no MCAP summary, an uncommitted sqlite3 transaction. ``recover`` must make it a
bag that rosbags and the ``mcap`` readers open, with every message flushed before the copy.
The real kill of ``scripts/record.py`` is in tests/test_fault_injection.py (slow tier).
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest
import yaml
from conftest import REPO
from ros_harness import Rig, spin_until
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from std_msgs.msg import Float64MultiArray, String

from ibvs_ilqg_ros.tools.bag_recorder import BagRecorder
from ibvs_ilqg_ros.tools.bag_recovery import DAMAGED_SUFFIX, is_complete, recover

N = 30


def _spin_until(executor, cond, timeout=10.0) -> bool:
    return spin_until(executor, cond, timeout, period=0.02)


def _values(bag) -> dict[str, list]:
    ts = get_typestore(Stores.ROS2_JAZZY)
    out: dict[str, list] = {}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            m = ts.deserialize_cdr(raw, conn.msgtype)
            out.setdefault(conn.topic, []).append(
                m.data[0] if conn.msgtype.endswith('Float64MultiArray') else m.data
            )
    return out


def mcap_topics(bag) -> dict[str, int]:
    """Messages per topic as the ``mcap`` package's ROS 2 decoder reads them (file only)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (file,) = bag.glob('*.mcap')
    counts: dict[str, int] = {}
    with file.open('rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, _ in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_flushed_messages_survive_and_recover(rclpy_context, tmp_path, storage):
    import rclpy

    rig = Rig(
        rclpy_context,
        rclpy.create_node('rec_publisher', context=rclpy_context),
        rclpy.create_node('rec_recorder', context=rclpy_context),
    )
    (pub_node, rec_node), executor = rig.nodes, rig.executor
    seq = pub_node.create_publisher(Float64MultiArray, '/rec/seq', 100)
    text = pub_node.create_publisher(String, '/rec/text', 100)
    bag, snapshot = tmp_path / 'bag', tmp_path / 'snapshot'
    try:
        rec = BagRecorder(
            rec_node,
            bag,
            topics=['/rec/seq', '/rec/text'],
            storage=storage,
            discovery_period_s=0.05,
            flush_period_s=0.1,
        )
        assert _spin_until(executor, lambda: len(rec.topics()) == 2 and rec.caught_up())
        assert _spin_until(executor, lambda: seq.get_subscription_count() == 1)
        for i in range(N):
            seq.publish(Float64MultiArray(data=[float(i)]))
            text.publish(String(data=f'm{i}'))
        assert _spin_until(executor, lambda: rec.counts['/rec/seq'] == N)
        assert _spin_until(executor, lambda: rec.counts['/rec/text'] == N)
        flushes = rec.flushes
        # the flush timer alone (no message after the last one) puts them into the file
        assert _spin_until(executor, lambda: rec.flushes > flushes, timeout=2.0)
        shutil.copytree(bag, snapshot)  # the folder as a kill at this moment leaves it
        rec.close()
    finally:
        rig.close()  # every node destroyed, the executor shut down

    assert not (snapshot / 'metadata.yaml').exists()
    assert not is_complete(snapshot)
    report = recover(snapshot)
    assert not report.already_complete and report.storage == storage
    assert report.counts == {'/rec/seq': N, '/rec/text': N}
    assert is_complete(snapshot)
    got = _values(snapshot)
    assert got['/rec/seq'] == [float(i) for i in range(N)]
    assert got['/rec/text'] == [f'm{i}' for i in range(N)]
    meta = yaml.safe_load((snapshot / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == storage and meta['message_count'] == 2 * N
    digests = {
        t['topic_metadata']['name']: t['topic_metadata']['type_description_hash']
        for t in meta['topics_with_message_count']
    }
    with Reader(bag) as closed:  # the bag closed normally: same hashes and QoS
        for c in closed.connections:
            assert digests[c.topic] == c.digest
    ext = '.mcap' if storage == 'mcap' else '.db3'
    assert len(list(snapshot.glob(f'*{ext}{DAMAGED_SUFFIX}'))) == 1
    if storage == 'mcap':
        assert mcap_topics(snapshot) == {'/rec/seq': N, '/rec/text': N}
    # a second recover of a complete bag changes nothing
    again = recover(snapshot)
    assert again.already_complete and _values(snapshot)['/rec/seq'] == got['/rec/seq']


@pytest.mark.slow
def test_recover_command_line(tmp_path):
    """``record.py --recover`` on a folder without a storage file exits 2 with the reason."""
    (tmp_path / 'empty').mkdir()
    proc = subprocess.run(
        [sys.executable, str(REPO / 'scripts' / 'record.py'), '--recover', str(tmp_path / 'empty')],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert 'expected one .mcap or .db3 file' in proc.stderr


def test_a_torn_last_record_loses_only_that_chunk(rclpy_context, tmp_path):
    """A kill in the middle of writing a chunk: the chunks before it are recovered."""
    import rclpy

    rig = Rig(
        rclpy_context,
        rclpy.create_node('torn_publisher', context=rclpy_context),
        rclpy.create_node('torn_recorder', context=rclpy_context),
    )
    (pub_node, rec_node), executor = rig.nodes, rig.executor
    pub = pub_node.create_publisher(Float64MultiArray, '/torn/seq', 100)
    bag = tmp_path / 'bag'
    try:
        rec = BagRecorder(rec_node, bag, topics=['/torn/seq'], discovery_period_s=0.05)
        assert _spin_until(executor, lambda: rec.caught_up() and pub.get_subscription_count())
        for i in range(2 * N):
            pub.publish(Float64MultiArray(data=[float(i)]))
            if i == N - 1:  # two chunks: the first N, then the rest
                assert _spin_until(executor, lambda: rec.counts['/torn/seq'] == N)
                rec.flush()
        assert _spin_until(executor, lambda: rec.counts['/torn/seq'] == 2 * N)
        rec.flush()
        shutil.copytree(bag, tmp_path / 'torn')
        rec.close()
    finally:
        rig.close()  # every node destroyed, the executor shut down
    (file,) = (tmp_path / 'torn').glob('*.mcap')
    data = file.read_bytes()
    # cut inside the second chunk (N records of ~70 bytes, then ~500 bytes of its index)
    file.write_bytes(data[:-1000])
    report = recover(tmp_path / 'torn')
    values = _values(tmp_path / 'torn')['/torn/seq']
    assert values == [float(i) for i in range(N)]
    assert report.truncated
    assert mcap_topics(tmp_path / 'torn') == {'/torn/seq': N}
