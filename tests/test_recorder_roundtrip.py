"""BagRecorder round trip: what was published is in the bag, byte for byte, on every storage.

Read back with rosbags (both storages) and, for MCAP, with the ``mcap`` package's ROS 2 decoder,
which uses only the message definitions stored in the file (what ``ros2 bag`` and Foxglove need).
"""

from __future__ import annotations

import pytest
import yaml
from geometry_msgs.msg import PointStamped, Twist
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from ros_harness import Rig, spin_until
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import Image
from std_msgs.msg import Float64MultiArray

from ibvs_ilqg_ros.tools.bag_recorder import BagRecorder

N = 12


def _messages() -> dict[str, list]:
    """A few types that our nodes publish, each message different from the others."""
    msgs: dict[str, list] = {'/rt/point': [], '/rt/twist': [], '/rt/image': [], '/rt/array': []}
    for i in range(N):
        p = PointStamped()
        p.header.stamp.sec, p.header.frame_id = i, 'camera_optical_frame'
        p.point.x, p.point.y, p.point.z = 1.5 * i, -2.0 * i, 0.25
        msgs['/rt/point'].append(p)
        t = Twist()
        t.linear.x, t.angular.z = 0.01 * i, -0.02 * i
        msgs['/rt/twist'].append(t)
        img = Image(height=4, width=6, encoding='mono8', step=6)
        img.header.stamp.nanosec = 1000 * i
        img.data = bytes((i * 7 + k) % 256 for k in range(24))
        msgs['/rt/image'].append(img)
        a = Float64MultiArray()
        a.data = [float(i), 0.5 * i, -1.0]
        msgs['/rt/array'].append(a)
    return msgs


def _spin_until(executor, cond, timeout=10.0) -> bool:
    return spin_until(executor, cond, timeout, period=0.02)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_roundtrip_counts_types_payloads(rclpy_context, tmp_path, storage):
    import rclpy

    msgs = _messages()
    rig = Rig(
        rclpy_context,
        rclpy.create_node('rt_publisher', context=rclpy_context),
        rclpy.create_node('rt_recorder', context=rclpy_context),
    )
    (pub_node, rec_node), executor = rig.nodes, rig.executor
    best_effort = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
    pubs = {
        '/rt/point': pub_node.create_publisher(PointStamped, '/rt/point', 50),
        '/rt/twist': pub_node.create_publisher(Twist, '/rt/twist', 50),
        '/rt/image': pub_node.create_publisher(Image, '/rt/image', best_effort),
        '/rt/array': pub_node.create_publisher(Float64MultiArray, '/rt/array', 50),
    }
    bag = tmp_path / 'bag'
    try:
        rec = BagRecorder(
            rec_node, bag, topics=list(msgs), storage=storage, discovery_period_s=0.05
        )
        assert _spin_until(executor, lambda: len(rec.topics()) == 4), rec.topics()
        assert _spin_until(executor, lambda: all(p.get_subscription_count() for p in pubs.values()))
        for i in range(N):
            for topic, pub in pubs.items():
                pub.publish(msgs[topic][i])
            executor.spin_once(timeout_sec=0.0)
        assert _spin_until(executor, lambda: all(rec.counts[t] == N for t in msgs)), rec.counts
        hashes = {t: pub_node.get_publishers_info_by_topic(t)[0].topic_type_hash for t in msgs}
        rec.close()
        rec.close()  # idempotent
    finally:
        rig.close()  # every node destroyed, the executor shut down

    expected_types = {
        '/rt/point': 'geometry_msgs/msg/PointStamped',
        '/rt/twist': 'geometry_msgs/msg/Twist',
        '/rt/image': 'sensor_msgs/msg/Image',
        '/rt/array': 'std_msgs/msg/Float64MultiArray',
    }
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == expected_types
        got: dict[str, list[bytes]] = {t: [] for t in msgs}
        for conn, _, raw in reader.messages():
            got[conn.topic].append(bytes(raw))
        for conn in reader.connections:
            # The hash ros2 bag checks is the one the publisher announced on the graph.
            h = hashes[conn.topic]
            assert conn.digest == f'RIHS01_{h.value.hex()}'
    # Payloads: CDR padding bytes are not initialised, so compare the decoded messages.
    for topic in msgs:
        cls = type(msgs[topic][0])
        assert [deserialize_message(b, cls) for b in got[topic]] == msgs[topic], topic
    last = typestore.deserialize_cdr(got['/rt/point'][-1], 'geometry_msgs/msg/PointStamped')
    assert (last.point.x, last.header.frame_id) == (1.5 * (N - 1), 'camera_optical_frame')

    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == storage and meta['message_count'] == 4 * N
    qos = {
        t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles']
        for t in meta['topics_with_message_count']
    }
    assert qos['/rt/image'][0]['reliability'] == 'best_effort'
    assert qos['/rt/point'][0]['reliability'] == 'reliable'
    assert qos['/rt/point'][0]['durability'] == 'volatile'  # (DDS discovery does not carry depth)

    if storage == 'mcap':
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        (mcap_file,) = bag.glob('*.mcap')
        with mcap_file.open('rb') as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            decoded: dict[str, list] = {t: [] for t in msgs}
            for _, channel, _, m in reader.iter_decoded_messages():
                decoded[channel.topic].append(m)
        assert [m.point.y for m in decoded['/rt/point']] == [-2.0 * i for i in range(N)]
        assert [m.angular.z for m in decoded['/rt/twist']] == [-0.02 * i for i in range(N)]
        assert [bytes(m.data) for m in decoded['/rt/image']] == [
            bytes(m.data) for m in msgs['/rt/image']
        ]
        assert [list(m.data) for m in decoded['/rt/array']] == [
            list(m.data) for m in msgs['/rt/array']
        ]


def test_discovers_all_topics_and_skips_excluded(rclpy_context, tmp_path):
    import rclpy

    rig = Rig(
        rclpy_context,
        rclpy.create_node('disc_publisher', context=rclpy_context),
        rclpy.create_node('disc_recorder', context=rclpy_context),
    )
    (pub_node, rec_node), executor = rig.nodes, rig.executor
    try:
        rec = BagRecorder(
            rec_node,
            tmp_path / 'bag',
            exclude=['/disc/b'],
            discovery_period_s=0.05,
            expected={
                '/disc/early': 'geometry_msgs/msg/Twist',
                '/disc/lossy': 'geometry_msgs/msg/Twist',
            },
        )
        assert '/disc/early' in rec.topics()  # subscribed before any publisher exists
        pub_node.create_publisher(Twist, '/disc/a', 10)  # appears after the recorder started
        pub_node.create_publisher(Twist, '/disc/b', 10)
        early = pub_node.create_publisher(Twist, '/disc/early', 10)
        # Expected, but its publisher is best-effort: the reliable subscription is replaced.
        lossy = pub_node.create_publisher(
            Twist, '/disc/lossy', QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        )
        assert _spin_until(executor, lambda: lossy.get_subscription_count() == 1)
        assert _spin_until(executor, lambda: '/disc/a' in rec.topics() and rec.caught_up())
        _spin_until(executor, lambda: False, timeout=0.3)
        assert '/disc/b' not in rec.topics()
        early.publish(Twist())
        lossy.publish(Twist())
        assert _spin_until(executor, lambda: rec.counts['/disc/early'] == 1)
        assert _spin_until(executor, lambda: rec.counts['/disc/lossy'] == 1)
        rec.close()
    finally:
        rig.close()  # every node destroyed, the executor shut down
    with Reader(tmp_path / 'bag') as reader:
        assert '/disc/a' in reader.topics and '/disc/b' not in reader.topics
        (conn,) = [c for c in reader.connections if c.topic == '/disc/early']
        assert conn.msgcount == 1
        # The offered QoS, known only once the publisher appeared, is in the metadata.
        assert [q.reliability.name for q in conn.ext.offered_qos_profiles] == ['RELIABLE']


def test_rejects_bad_arguments(rclpy_context, tmp_path):
    import rclpy

    node = rclpy.create_node('bad_recorder', context=rclpy_context)
    try:
        with pytest.raises(ValueError, match='storage'):
            BagRecorder(node, tmp_path / 'a', storage='rosbag1')
        with pytest.raises(ValueError, match='version'):
            BagRecorder(node, tmp_path / 'b', version=5)
    finally:
        node.destroy_node()
