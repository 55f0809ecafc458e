"""What the controller does with its inputs in one cycle, decided without rclpy.

A cycle of ``nodes/controller_node.py`` is woken by a feature (or a timer tick) or by the
watchdog. Before any solve it decides, from the latest inputs and the clocks:

- **refused**: an input that cannot be true (``core/input_checks.py``): zero, ERROR;
- **stale**: a lost or stale input on the node clock or on wall time (``core/supervisor.py``):
  zero and hold;
- **waiting**: the watchdog finds inputs missing before anything was commanded: a WARN only;
- **repeated**: the feature answered last, received again: the same command again;
- **fresh**: solve (``resumed`` when this ends a hold: the old plan is for another state).

A frame that does not come when expected (:func:`late_frame`) is a step of its own, without a
measurement, decided as a fresh one would be (its inputs checked alike).

:class:`InputFaults` keeps the refused inputs, :class:`HoldState` when a hold sends its zero.
Times: ``arrival``/``now`` on the node clock (simulated with ``use_sim_time``), ``wall`` on
``time.monotonic()``; stamps as integer nanoseconds, compared exactly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.conventions import theta_from_yaw
from ibvs_ilqg_ros.common.text import plain
from ibvs_ilqg_ros.core.input_checks import feature_problem, planar_odometry_problem, stamp_problem
from ibvs_ilqg_ros.core.supervisor import (
    STALE_FEATURE,
    WALL_STALE_FEATURE,
    HoldLatch,
    input_problem,
    wall_input_problem,
)

FAULT_ORDER = ('camera_info', 'feature', 'odometry')  # the input reported first


@dataclass(frozen=True)
class FeatureSample:
    """A feature message as the node received it."""

    stamp_ns: int
    arrival: float  # node clock (s); 0: before the first /clock
    a: float  # px or normalised x, as received
    b: float
    wall: float = 0.0  # time.monotonic() at arrival: timeouts also run on wall time

    @property
    def stamp(self) -> float:
        return self.stamp_ns * 1e-9


@dataclass(frozen=True)
class OdomSample:
    """An odometry message as the node received it (planar pose in its frame)."""

    stamp_ns: int
    arrival: float
    x: float
    y: float
    yaw: float
    frame: str  # odom by convention: the predicted path is drawn in it
    wall: float = 0.0


class Verdict(Enum):
    REFUSED = 'refused'
    STALE = 'stale'
    WAITING = 'waiting'
    REPEATED = 'repeated'
    FRESH = 'fresh'
    IDLE = 'idle'  # a watchdog cycle with nothing to do


@dataclass(frozen=True)
class Decision:
    verdict: Verdict
    reason: str = ''


@dataclass(frozen=True)
class Answer:
    """The feature last answered and the command sent for it."""

    feature: FeatureSample
    u: np.ndarray


def same_feature(a: FeatureSample, b: FeatureSample) -> bool:
    """The same measurement: same stamp and value (a republished image, a repeated frame)."""
    return (a.stamp_ns, a.a, a.b) == (b.stamp_ns, b.a, b.b)


def feature_fault(
    f: FeatureSample, camera: PinholeCamera | None, values: Mapping[str, Any]
) -> str | None:
    """Why a feature cannot be true (outside the camera_info image, stamp far from the
    clock), or None."""
    problem = stamp_problem('feature', f.stamp, f.arrival, values['stamp_tolerance'])
    if problem is not None or camera is None or camera.size is None:
        return problem  # before camera_info the node holds anyway (no camera_info yet)
    if values['input'] == 'pixels':
        px, py = f.a, f.b
    else:  # normalised input: back to pixels through the camera to compare with the image
        px, py = camera.project(f.a, f.b)
    return feature_problem(float(px), float(py), *camera.size, values['feature_tolerance_px'])


def odometry_fault(
    o: OdomSample, quaternion: tuple[float, float, float, float], values: Mapping[str, Any]
) -> str | None:
    """Why an odometry message cannot be true (not planar, stamp far from the clock, position
    not finite), or None."""
    return (
        planar_odometry_problem(*quaternion)
        or stamp_problem('odometry', o.stamp_ns * 1e-9, o.arrival, values['stamp_tolerance'])
        or (
            None
            if all(math.isfinite(v) for v in (o.x, o.y))
            else f'odometry position ({plain(o.x)}, {plain(o.y)}) is not finite'
        )
    )


def decide(
    solve: bool,
    feature: FeatureSample | None,
    odom: OdomSample | None,
    have_camera: bool,
    values: Mapping[str, Any],
    now: float,
    wall_now: float,
    answer_wall: float,
    fault: tuple[str, str] | None = None,
    config_error: str | None = None,
    last_answer: Answer | None = None,
    since_wall: float = -math.inf,
) -> Decision:
    """The verdict of one cycle (``solve``: a feature or tick asks for a command; else the
    watchdog). ``answer_wall``: wall time of the last answer to a feature; ``since_wall``:
    where wall-time ages start besides (``supervisor.WallAges``: the clock's last advance,
    the node's resume)."""
    if fault is not None:
        return Decision(Verdict.REFUSED, f'refused {fault[0]}: {fault[1]}')
    # Odometry stamped no earlier than the feature is that image's (or a later) pose, as fresh
    # as the image: a lock-step simulator that publishes an unanswered first step again sends
    # the same stamps, and the odometry that came with the first copy is not stale. Odometry
    # that stopped falls behind the stamps of the images that still come.
    with_image = feature is not None and odom is not None and odom.stamp_ns >= feature.stamp_ns
    # an arrival at time 0 came before the first /clock (use_sim_time): it is fresh now
    f_arrival = None if feature is None else feature.arrival or now
    o_arrival = None if odom is None else odom.arrival or now
    if with_image:
        o_arrival = max(o_arrival, f_arrival)
    problem = config_error or input_problem(
        now,
        f_arrival,
        o_arrival,
        have_camera,
        values['feature_timeout'],
        values['odom_timeout'],
    )
    if (
        problem is None
        and solve
        and values['trigger'] == 'on_feature'
        and feature is not None
        and last_answer is not None
        and same_feature(feature, last_answer.feature)
    ):
        return Decision(Verdict.REPEATED)
    if problem is None and feature is not None and odom is not None:
        # the same timeouts on wall time: with use_sim_time a /clock that stops (a killed
        # simulator) freezes the ages above; the age counts from the last answer, since in
        # lock-step the next input only comes after it
        problem = wall_input_problem(
            wall_now,
            feature.wall,
            max(odom.wall, feature.wall) if with_image else odom.wall,
            answer_wall,
            values['feature_timeout'],
            values['odom_timeout'],
            since_wall,
        )
    if problem is not None:
        if not solve and problem == STALE_FEATURE and steps_late_frames(values, answer_wall):
            # a lost feature's missing frames are late frames: their own cycles hold, each with
            # the answer a lock-step simulator waits for; a zero from the watchdog as well
            # would answer the next image out of turn (the run then depends on the timing)
            return Decision(Verdict.IDLE, problem)
        if solve or problem in (STALE_FEATURE, WALL_STALE_FEATURE):
            return Decision(Verdict.STALE, problem)
        # watchdog: nothing was commanded yet, or each feature gets its own answer
        return Decision(Verdict.WAITING, problem)
    return Decision(Verdict.FRESH if solve else Verdict.IDLE)


def steps_late_frames(values: Mapping[str, Any], answer_wall: float) -> bool:
    """Whether the node steps each missing frame (``frame_late`` > 0, one answer per feature)
    once it has answered one: a lost feature then shows at the next late frame's cycle."""
    return (
        values['trigger'] == 'on_feature' and values['frame_late'] > 0.0 and answer_wall > -math.inf
    )


def measurement(
    f: FeatureSample, odom: OdomSample, camera: PinholeCamera, values: Mapping[str, Any]
) -> np.ndarray:
    """The paper state ``(x, y, theta)`` measured: the feature (pixels through the camera, or
    normalised) and the heading of the odometry (``theta = -(yaw - yaw0)``)."""
    x, y = camera.normalize(f.a, f.b) if values['input'] == 'pixels' else (f.a, f.b)
    return np.array([x, y, theta_from_yaw(odom.yaw, values['yaw0'])], dtype=float)


def command_time(now: float, stamp: float) -> float:
    """When a command answering the image ``stamp`` is sent: ``now`` on the node clock; a
    stamp from another clock (ahead, or more than a second behind) carries no age."""
    return now if 0.0 <= now - stamp <= 1.0 else stamp


def step_inputs_in(f: FeatureSample, odom: OdomSample | None, camera: PinholeCamera | None) -> bool:
    """The camera and the odometry of the feature's step (stamped no earlier) are in."""
    return camera is not None and odom is not None and odom.stamp_ns >= f.stamp_ns


def late_frame(
    last_stamp: float, stepped: float | None, now: float, period: float, late: float
) -> float | None:
    """The stamp of the frame that is late at ``now``, or None.

    Frames are expected every ``period`` after the last feature's ``last_stamp``; one is late
    once ``now`` is more than ``late`` periods past its expected stamp (0: never). ``stepped``
    is the stamp of the last late frame already stepped for: each missing frame is one step
    (``ControlPolicy.step(None, stamp, now)``), not one per check.
    """
    if late <= 0.0 or period <= 0.0:
        return None
    base = last_stamp if stepped is None or stepped < last_stamp else stepped
    expected = base + period
    # a microsecond of slack: a simulated clock lands on the late time exactly
    return expected if now + 1e-6 >= expected + late * period else None


class LateFrames:
    """Each missing frame stepped for once (:func:`late_frame`)."""

    def __init__(self) -> None:
        self.stepped: float | None = None

    def check(self, last_stamp: float, now: float, period: float, late: float) -> float | None:
        """The stamp of a frame late at ``now`` not stepped for yet, or None."""
        stamp = late_frame(last_stamp, self.stepped, now, period, late)
        if stamp is not None:
            self.stepped = stamp
        return stamp


class InputFaults:
    """The inputs refused as impossible, by input; the node holds while any is set."""

    def __init__(self) -> None:
        self.problems: dict[str, str] = {}
        self.refused = 0  # refused messages, all inputs

    def set(self, kind: str, problem: str | None) -> bool:
        """Record (or clear, with None) the refusal of one input; True when a refusal of
        ``kind`` just ended (plausible input again)."""
        if problem is None:
            return self.problems.pop(kind, None) is not None
        self.problems[kind] = problem
        self.refused += 1
        return False

    def first(self) -> tuple[str, str] | None:
        """(input, reason) of the first refused input in ``FAULT_ORDER``, or None."""
        for kind in FAULT_ORDER:
            if kind in self.problems:
                return kind, self.problems[kind]
        return None


class HoldState:
    """When a hold sends its zero: once when it starts or its reason changes, and in
    on_feature mode for every feature it answers (a lock-step simulator waits for it)."""

    def __init__(self) -> None:
        self.latch = HoldLatch()
        self.sent_key: str | None = None  # the hold whose zero was sent last

    def enter(self, reason: str, key: str, answer_each: bool) -> tuple[bool, bool]:
        """(first, send_zero) for a hold for ``reason``; ``key`` tells holds apart."""
        first = self.latch.enter(reason)
        send = first or key != self.sent_key or answer_each
        if send:
            self.sent_key = key
        return first, send

    def release(self) -> bool:
        """Fresh input: True when this ends a hold."""
        if self.latch.release():
            self.sent_key = None
            return True
        return False

    @property
    def reason(self) -> str | None:
        return self.latch.reason
