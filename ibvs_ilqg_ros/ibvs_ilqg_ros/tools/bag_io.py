"""Reading a run back from its bag: the series the summary and the plots are made of.

Everything after a run is computed from the bag, not from the memory of the process that ran
it, so ``scripts/plot_bag.py`` gives the same figures and numbers for any bag the recorder
wrote. Only ``rosbags`` and numpy (no rclpy). Times: ``recv_s`` is the recorder's reception
time (system clock, the bag timestamp), ``stamp_s`` a message's header stamp (simulated time
in a simulated run).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.camera import PinholeCamera


def absolute(topic: str, namespace: str = '') -> str:
    """The recorded (absolute) name of a topic of ``conventions`` under a namespace."""
    if topic.startswith('/'):
        return topic
    ns = namespace.strip('/')
    return f'/{ns}/{topic}' if ns else f'/{topic}'


def header_stamp(raw: bytes | memoryview) -> float:
    """Stamp (s) of a CDR message whose first field is a std_msgs/Header, without decoding it.

    Used for images, whose full decoding would copy every pixel.
    """
    little = raw[1] == 1  # encapsulation: CDR_LE = 0x0001, CDR_BE = 0x0000
    sec, nsec = struct.unpack_from('<iI' if little else '>iI', raw, 4)
    return sec + 1e-9 * nsec


def seconds(t) -> float:
    """Seconds of a builtin_interfaces/Time (a header stamp, a /clock message's clock)."""
    return t.sec + 1e-9 * t.nanosec


@dataclass
class Run:
    """The series of one run. Arrays have one row per message, in bag order."""

    path: Path
    storage: str
    counts: dict[str, int]
    types: dict[str, str]
    start_recv_s: float = 0.0
    # feature: recv_s, stamp_s, px, py
    feature: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    # error: recv_s, then conventions.ERROR_FIELDS
    error: np.ndarray = field(
        default_factory=lambda: np.zeros((0, 1 + len(conventions.ERROR_FIELDS)))
    )
    # cmd: recv_s, v, w (the paper's inputs, through conventions.u_from_twist)
    cmd: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    # odom: recv_s, stamp_s, x, y, yaw
    odom: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    # ground truth: recv_s, stamp_s, x, y, theta (normalised feature and the paper's heading)
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    # images: recv_s, stamp_s
    image: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    # clock: recv_s, sim_s
    clock: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    K: np.ndarray | None = None
    image_size: tuple[int, int] | None = None  # (width, height)

    def column(self, name: str) -> np.ndarray:
        """A column of ``error`` by its ERROR_FIELDS name."""
        return self.error[:, 1 + conventions.ERROR_FIELDS.index(name)]


def storage_of(path: Path) -> str:
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())
    return meta['rosbag2_bagfile_information']['storage_identifier']


def load_run(path: str | Path, namespace: str = '', clock_topic: str = conventions.CLOCK) -> Run:
    """Read the topics of the closed loop (under ``namespace``) from a bag; ``clock_topic``:
    ``'clock'`` for a robot of a fleet (its clock in its namespace)."""
    path = Path(path)
    ts = get_typestore(Stores.ROS2_JAZZY)
    name = {
        k: absolute(v, namespace)
        for k, v in {
            'feature': conventions.FEATURE,
            'error': conventions.ERROR,
            'cmd': conventions.CMD_VEL,
            'odom': conventions.ODOM,
            'truth': conventions.GROUND_TRUTH,
            'image': conventions.IMAGE,
            'info': conventions.CAMERA_INFO,
            'clock': clock_topic,
        }.items()
    }
    rows: dict[str, list] = {k: [] for k in name}
    with Reader(path) as reader:
        counts = {c.topic: 0 for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
        for c in reader.connections:
            counts[c.topic] += c.msgcount
        start = reader.start_time * 1e-9 if reader.message_count else 0.0
        wanted = [c for c in reader.connections if c.topic in name.values()]
        key = {v: k for k, v in name.items()}
        K = size = None
        for conn, t_ns, raw in reader.messages(connections=wanted):
            k, t = key[conn.topic], t_ns * 1e-9
            if k == 'image':
                rows[k].append((t, header_stamp(raw)))
                continue
            m = ts.deserialize_cdr(raw, conn.msgtype)
            if k == 'feature':
                rows[k].append((t, seconds(m.header.stamp), m.point.x, m.point.y))
            elif k == 'error':
                d = list(m.data)[: len(conventions.ERROR_FIELDS)]
                d += [math.nan] * (len(conventions.ERROR_FIELDS) - len(d))
                rows[k].append((t, *d))
            elif k == 'cmd':
                tw = m.twist if conn.msgtype.endswith('TwistStamped') else m  # either type
                rows[k].append((t, *conventions.u_from_twist(tw.linear.x, tw.angular.z)))
            elif k == 'odom':
                q = m.pose.pose.orientation
                rows[k].append(
                    (
                        t,
                        seconds(m.header.stamp),
                        m.pose.pose.position.x,
                        m.pose.pose.position.y,
                        conventions.yaw_from_quaternion(q.x, q.y, q.z, q.w),
                    )
                )
            elif k == 'truth':
                rows[k].append((t, seconds(m.header.stamp), m.point.x, m.point.y, m.point.z))
            elif k == 'clock':
                rows[k].append((t, seconds(m.clock)))
            elif k == 'info' and K is None:
                try:
                    camera = PinholeCamera.from_camera_info(m.k, m.width, m.height)
                except ValueError:
                    continue  # unusable intrinsics: the nodes ignored it too; try the next one
                K, size = camera.K, (camera.width, camera.height)
    run = Run(
        path=path,
        storage=storage_of(path),
        counts=counts,
        types=types,
        start_recv_s=start,
        K=K,
        image_size=size,
    )
    for k in ('feature', 'error', 'cmd', 'odom', 'truth', 'image', 'clock'):
        if rows[k]:
            setattr(run, k, np.asarray(rows[k], dtype=float))
    return run


def latencies_ms(run: Run) -> np.ndarray:
    """Image-to-command latency (ms) of every control step the bag shows.

    A step is an ``ibvs/error`` message: its ``stamp_s`` names the image (same header stamp)
    whose feature it answers, and of the ``cmd_vel`` received after that image, the one received
    nearest to it is the command it sent (the previous step's command can reach the recorder
    between the two, when both come from other processes). Both ends are reception times at the
    recorder, on one clock, so the transport to the recorder counts once on each end and mostly
    cancels.
    """
    if not len(run.error) or not len(run.image) or not len(run.cmd):
        return np.zeros(0)
    img_recv = {round(s, 6): r for r, s in run.image[::-1]}  # first reception of each stamp
    cmd_t = run.cmd[:, 0]
    out = []
    for recv, stamp in zip(run.error[:, 0], run.column('stamp_s'), strict=True):
        t_img = img_recv.get(round(stamp, 6))
        if t_img is None:
            continue
        after = cmd_t >= t_img  # a command received before its image cannot answer it
        if not np.any(after):
            continue
        i = int(np.argmin(np.where(after, np.abs(cmd_t - recv), np.inf)))
        out.append(1e3 * (cmd_t[i] - t_img))
    return np.asarray(out)
