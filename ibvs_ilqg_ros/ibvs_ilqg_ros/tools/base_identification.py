"""Identifying a robot base from what it was commanded and what its odometry saw.

Used by ``scripts/identify_base.py``: a short excitation (:func:`excitation`: steps of the
linear speed, then of the turn rate, each way, bounded by a largest speed, turn rate and
distance; :class:`Guard` stops it when the robot strays or odometry stops), then a fit of the
base model the controller predicts with (``core/actuation.py``; the simulator's
``ibvs_sim_ros/core/robot.py``): a command sent at ``s`` acts from the first odometry tick at or
after ``s + delay``; the base moves at ``gain`` times it; the velocity changes by at most
``a_max`` (``alpha_max``) times the tick's period; the motion between two ticks is at the
velocity reached at the first. The velocities are read from consecutive odometry poses (the
displacement along the mid heading; the yaw change), so the twist is not needed.

The fit (:func:`identify`): for each candidate delay (its effect is a choice of which command
acts in each interval, so delays giving the same choice fit the same) and each axis, the gain
is linear in closed form and the acceleration limit a one-dimensional search; the delay is the
one with the smallest squared error summed over both axes (each axis's errors in units of its
residual spread). Delays within one tick of each other act alike when every command is sent on
a tick (a simulator in simulated time), so the reported delay is the largest of the best: the
time from a send to the first tick that moves. Uncertainties: the delay's 95 % profile
interval; gains and limits from the fit's Jacobian (1 sigma), given the delay. No rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_EPS = 1e-6  # s: a command acting at t acts at every tick within _EPS of it
_VEL_FLOOR = 1e-4  # m/s, rad/s: the smallest residual spread used to weigh an axis
_CHI2_95 = 3.841  # the 95 % quantile of chi-square with 1 degree of freedom


@dataclass(frozen=True)
class ExcitationConfig:
    """Bounds and timing of the excitation (m/s, rad/s, m, s)."""

    max_speed: float = 0.3
    max_turn: float = 0.6
    max_distance: float = 1.0
    hold: float = 1.5  # each speed held this long (shortened to respect max_distance)
    rest: float = 1.0  # zero between the parts
    rounds: int = 2  # round r at 1 / r of the largest speed and turn rate

    def __post_init__(self) -> None:
        for name in ('max_speed', 'max_turn', 'max_distance', 'hold', 'rest'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f'{name} = {v}: must be a finite number > 0')
        if not 1 <= self.rounds <= 10:
            raise ValueError(f'rounds = {self.rounds}: must be in [1, 10]')


@dataclass(frozen=True)
class Segment:
    """From ``start`` (s after the excitation's start) command ``(v, wz)`` (REP 103 signs)."""

    start: float
    v: float
    wz: float


def excitation(cfg: ExcitationConfig) -> list[Segment]:
    """The steps: per round, forward, backward (back to the start), rest, turn left, turn right,
    rest; the last segment is the final zero. A speed is held at most ``0.4 max_distance /
    speed`` s, so that a base up to 2.5 x faster than commanded stays within ``max_distance``."""
    segs: list[Segment] = []
    t = cfg.rest / 2.0  # at rest first: the fit starts from a robot standing still
    segs.append(Segment(0.0, 0.0, 0.0))
    for r in range(1, cfg.rounds + 1):
        v, w = cfg.max_speed / r, cfg.max_turn / r
        hold_v = min(cfg.hold, 0.4 * cfg.max_distance / v)
        for sv, sw, dur in (
            (v, 0.0, hold_v),
            (-v, 0.0, hold_v),
            (0.0, 0.0, cfg.rest),
            (0.0, w, cfg.hold),
            (0.0, -w, cfg.hold),
            (0.0, 0.0, cfg.rest),
        ):
            segs.append(Segment(t, sv, sw))
            t += dur
    segs.append(Segment(t, 0.0, 0.0))
    return segs


def duration(segments: list[Segment]) -> float:
    """Start of the final zero: the excitation is over then."""
    return segments[-1].start


def command_at(segments: list[Segment], t: float) -> tuple[float, float]:
    """The excitation's command ``t`` s after its start (zero before and after)."""
    if t < 0.0:
        return 0.0, 0.0
    cmd = (0.0, 0.0)
    for s in segments:
        if s.start <= t:
            cmd = (s.v, s.wz)
        else:
            break
    return cmd


@dataclass
class Guard:
    """Why to stop early: the robot farther than ``max_distance`` from its start, or no
    odometry for ``odom_timeout`` s. ``check`` returns the reason, or '' to go on."""

    max_distance: float
    odom_timeout: float
    start: tuple[float, float] | None = None

    def check(self, now: float, odom_stamp: float | None, x: float, y: float) -> str:
        if odom_stamp is None:
            return 'no odometry'
        if now - odom_stamp > self.odom_timeout:
            return f'no odometry for {now - odom_stamp:.2f} s (more than {self.odom_timeout} s)'
        if self.start is None:
            self.start = (x, y)
        d = math.hypot(x - self.start[0], y - self.start[1])
        if d > self.max_distance:
            return f'{d:.2f} m from the start (more than --max-distance {self.max_distance} m)'
        return ''


@dataclass
class Samples:
    """What was sent and what odometry saw, on one clock (s)."""

    sent_t: list[float] = field(default_factory=list)
    sent_v: list[float] = field(default_factory=list)
    sent_wz: list[float] = field(default_factory=list)
    odom_t: list[float] = field(default_factory=list)
    odom_x: list[float] = field(default_factory=list)
    odom_y: list[float] = field(default_factory=list)
    odom_yaw: list[float] = field(default_factory=list)

    def add_sent(self, t: float, v: float, wz: float) -> None:
        self.sent_t.append(float(t))
        self.sent_v.append(float(v))
        self.sent_wz.append(float(wz))

    def add_odom(self, t: float, x: float, y: float, yaw: float) -> None:
        if self.odom_t and t <= self.odom_t[-1]:
            return  # a repeated or out-of-order sample adds nothing
        self.odom_t.append(float(t))
        self.odom_x.append(float(x))
        self.odom_y.append(float(y))
        self.odom_yaw.append(float(yaw))


def interval_velocities(s: Samples) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t0, t1, v, wz) of each odometry interval: the displacement along the mid heading and
    the unwrapped yaw change, each over the interval's duration (exact for a constant
    velocity: the chord of an arc points along its mid heading)."""
    t = np.asarray(s.odom_t)
    x, y = np.asarray(s.odom_x), np.asarray(s.odom_y)
    yaw = np.unwrap(np.asarray(s.odom_yaw))
    dt = np.diff(t)
    mid = 0.5 * (yaw[1:] + yaw[:-1])
    dyaw = np.diff(yaw)
    chord = np.diff(x) * np.cos(mid) + np.diff(y) * np.sin(mid)
    # chord = 2 v / w sin(w dt / 2): back to the arc's length
    half = 0.5 * dyaw
    arc = np.where(np.abs(half) > 1e-9, chord * half / np.sin(np.where(half == 0, 1, half)), chord)
    return t[:-1], t[1:], arc / dt, dyaw / dt


def acting(t0: np.ndarray, sent_t: np.ndarray, sent_u: np.ndarray, delay: float) -> np.ndarray:
    """The command acting in each interval starting at ``t0``: the last sent at least ``delay``
    before it (zero before the first)."""
    idx = np.searchsorted(sent_t + delay, t0 + _EPS, side='right') - 1
    return np.where(idx >= 0, sent_u[np.clip(idx, 0, None)], 0.0)


def _respond(u: np.ndarray, dt: np.ndarray, c: np.ndarray) -> np.ndarray:
    out = np.empty((u.shape[0], c.shape[0]))
    for i in range(c.shape[0]):
        prev = 0.0
        for j in range(u.shape[0]):
            step = c[i] * dt[j]
            prev = min(max(u[j], prev - step), prev + step)
            out[j, i] = prev
    return out


try:  # the fit calls this some thousand times: compiled when numba is there
    import numba

    _respond = numba.njit(cache=True, nogil=True)(_respond)
except ImportError:  # pragma: no cover - numba is a run-time dependency
    pass


def respond(u: np.ndarray, dt: np.ndarray, c) -> np.ndarray:
    """The velocity in each interval of a base with gain 1 and acceleration limits ``c``
    (one per column; inf = unlimited) starting at rest: shape (len(u), len(c))."""
    c = np.atleast_1d(np.asarray(c, dtype=float))
    return _respond(np.ascontiguousarray(u, dtype=float), np.ascontiguousarray(dt), c)


@dataclass(frozen=True)
class AxisFit:
    """One axis given a delay: gain, acceleration limit (inf: none seen), squared error."""

    gain: float
    accel: float
    ssr: float
    n: int


def fit_axis(u: np.ndarray, dt: np.ndarray, y: np.ndarray) -> AxisFit:
    """Gain and acceleration limit of one axis for the acting commands ``u``.

    ``gain x respond(u, c)`` with ``c = accel / gain`` is the base (a limit scales with the
    gain), so for each ``c`` the gain is least squares in closed form; ``c`` is searched on a
    log grid (with inf) refined around the best.
    """
    active = np.abs(u) > 0.0
    if not np.any(active):
        return AxisFit(math.nan, math.nan, float(np.sum(y**2)), len(y))
    jumps = np.abs(np.diff(np.concatenate([[0.0], u]))) / dt
    top = max(float(np.max(jumps)), 1e-3)
    cs = np.concatenate([np.geomspace(top * 1e-3, top * 1.5, 120), [np.inf]])
    best = (math.inf, math.nan, math.nan)
    for _ in range(5):
        z = respond(u, dt, cs)
        zz = np.sum(z * z, axis=0)
        g = np.where(zz > 0, (y @ z) / np.where(zz > 0, zz, 1.0), 0.0)
        ssr = np.sum((y[:, None] - z * g) ** 2, axis=0)
        i = int(np.argmin(ssr))
        if ssr[i] < best[0]:
            best = (float(ssr[i]), float(g[i]), float(cs[i]))
        if not math.isfinite(cs[i]):
            break  # no limit is best: nothing to refine
        lo = cs[max(i - 1, 0)]
        hi = cs[min(i + 1, len(cs) - 2)]
        cs = np.concatenate([np.geomspace(lo, hi, 41), [np.inf]])
    ssr, g, c = best
    if math.isfinite(c):  # a limit only if the data need it: no limit is as good within noise
        z = respond(u, dt, [np.inf])[:, 0]
        g_inf = float(y @ z / (z @ z))
        ssr_inf = float(np.sum((y - g_inf * z) ** 2))
        if ssr_inf - ssr <= _CHI2_95 * max(ssr / max(len(y) - 2, 1), _VEL_FLOOR**2):
            return AxisFit(g_inf, math.inf, ssr_inf, len(y))
    return AxisFit(g, g * c if math.isfinite(c) else math.inf, ssr, len(y))


@dataclass(frozen=True)
class Estimate:
    """A value and its uncertainty (1 sigma, or a bound where said)."""

    value: float
    sigma: float


@dataclass
class Identification:
    """What :func:`identify` found; ``accel_bound``: the smallest limit the data allow when
    no limit was seen (the largest change within one tick)."""

    delay: float
    delay_interval: tuple[float, float]  # 95 % profile interval
    delay_best_range: tuple[float, float]  # delays that fit exactly as well as the reported one
    linear_gain: Estimate
    angular_gain: Estimate
    a_max: Estimate  # inf: no limit seen
    alpha_max: Estimate
    a_bound: float
    alpha_bound: float
    rms: tuple[float, float]  # residual spread of v (m/s) and wz (rad/s)
    samples: int
    span_s: float
    tick_s: float  # median odometry period

    def summary(self) -> str:
        """The figures as lines of text."""

        def limit(e: Estimate, bound: float, unit: str) -> str:
            if not math.isfinite(e.value):
                return f'none seen (each change within one tick: at least {bound:.3g} {unit})'
            return f'{e.value:.4g} +- {e.sigma:.2g} {unit}'

        lo, hi = self.delay_interval
        blo, bhi = self.delay_best_range
        return '\n'.join(
            [
                f'actuation_delay  {self.delay:.4f} s  (95 %: {lo:.4f} - {hi:.4f} s; delays '
                f'{blo:.4f} - {bhi:.4f} s fit alike: odometry ticks every {self.tick_s:.4f} s)',
                f'linear gain      {self.linear_gain.value:.4f} +- {self.linear_gain.sigma:.2g}'
                '  (the base moves at this x the commanded linear.x)',
                f'angular gain     {self.angular_gain.value:.4f} +- '
                f'{self.angular_gain.sigma:.2g}  (the base turns at this x angular.z)',
                f'a_max            {limit(self.a_max, self.a_bound, "m/s^2")}',
                f'alpha_max        {limit(self.alpha_max, self.alpha_bound, "rad/s^2")}',
                f'residual rms     {self.rms[0]:.3g} m/s, {self.rms[1]:.3g} rad/s over '
                f'{self.samples} intervals, {self.span_s:.1f} s',
            ]
        )


def _sigmas(u: np.ndarray, dt: np.ndarray, y: np.ndarray, fit: AxisFit) -> tuple[float, float]:
    """1-sigma of (gain, accel) from the Jacobian of the residuals (accel: nan if unlimited)."""
    n = len(y)
    if n <= 2 or not math.isfinite(fit.gain) or fit.gain == 0.0:
        return math.nan, math.nan
    s2 = fit.ssr / (n - 2)

    def model(g: float, a: float) -> np.ndarray:
        return g * respond(u, dt, [a / g])[:, 0]

    if not math.isfinite(fit.accel):
        z = model(fit.gain, math.inf) / fit.gain
        return math.sqrt(s2 / max(float(z @ z), 1e-300)), math.nan
    hg, ha = 1e-6 * max(abs(fit.gain), 1.0), 1e-6 * max(fit.accel, 1.0)
    jg = (model(fit.gain + hg, fit.accel) - model(fit.gain - hg, fit.accel)) / (2 * hg)
    ja = (model(fit.gain, fit.accel + ha) - model(fit.gain, fit.accel - ha)) / (2 * ha)
    J = np.stack([jg, ja], axis=1)
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return math.nan, math.nan
    return float(math.sqrt(max(cov[0, 0], 0.0))), float(math.sqrt(max(cov[1, 1], 0.0)))


def identify(s: Samples, max_delay: float = 0.6, delay_step: float = 0.001) -> Identification:
    """Delay, gains and acceleration limits of the base from ``s`` (module docstring)."""
    if len(s.odom_t) < 10 or len(s.sent_t) < 4:
        raise ValueError(
            f'too few samples to identify the base: {len(s.odom_t)} odometry, '
            f'{len(s.sent_t)} commands (need 10 and 4)'
        )
    t0, t1, yv, yw = interval_velocities(s)
    dt = t1 - t0
    st = np.asarray(s.sent_t)
    order = np.argsort(st, kind='stable')
    st = st[order]
    uv, uw = np.asarray(s.sent_v)[order], np.asarray(s.sent_wz)[order]
    fits: dict[bytes, tuple[AxisFit, AxisFit]] = {}
    keys: dict[float, bytes] = {}

    def evaluate(ds: np.ndarray) -> None:
        for d in ds:
            d = round(float(d), 9)
            if d in keys:
                continue
            av, aw = acting(t0, st, uv, d), acting(t0, st, uw, d)
            key = av.tobytes() + aw.tobytes()
            if key not in fits:
                fits[key] = (fit_axis(av, dt, yv), fit_axis(aw, dt, yw))
            keys[d] = key

    n = len(t0)

    def scores() -> tuple[np.ndarray, np.ndarray, list[bytes]]:
        best_v = min(f[0].ssr for f in fits.values())
        best_w = min(f[1].ssr for f in fits.values())
        sv2 = max(best_v / max(n - 2, 1), _VEL_FLOOR**2)
        sw2 = max(best_w / max(n - 2, 1), _VEL_FLOOR**2)
        ds = np.array(sorted(keys))
        ks = [keys[d] for d in ds]
        return ds, np.array([fits[k][0].ssr / sv2 + fits[k][1].ssr / sw2 for k in ks]), ks

    # coarse, then every delay_step around the best and wherever the profile is near it
    coarse = 5 * delay_step
    evaluate(np.arange(0.0, max_delay + 0.5 * coarse, coarse))
    delays, score, _ = scores()
    near = delays[score - score.min() <= 4 * _CHI2_95]
    evaluate(np.arange(max(near.min() - coarse, 0.0), near.max() + coarse + 1e-12, delay_step))
    delays, score, per_delay = scores()
    i_best = int(np.argmin(score))
    best_key = per_delay[i_best]
    same = np.array([k == best_key for k in per_delay])
    within = score - score[i_best] <= _CHI2_95
    # the reported delay: the largest of those fitting as well as the best (module docstring)
    i_rep = int(np.flatnonzero(same)[-1])
    fv, fw = fits[best_key]
    av, aw = acting(t0, st, uv, delays[i_rep]), acting(t0, st, uw, delays[i_rep])
    gv_s, av_s = _sigmas(av, dt, yv, fv)
    gw_s, aw_s = _sigmas(aw, dt, yw, fw)

    def bound(u: np.ndarray, g: float) -> float:
        return float(np.max(np.abs(np.diff(np.concatenate([[0.0], g * u]))) / dt))

    return Identification(
        delay=float(delays[i_rep]),
        delay_interval=(float(delays[within][0]), float(delays[within][-1])),
        delay_best_range=(float(delays[same][0]), float(delays[same][-1])),
        linear_gain=Estimate(fv.gain, gv_s),
        angular_gain=Estimate(fw.gain, gw_s),
        a_max=Estimate(fv.accel, av_s),
        alpha_max=Estimate(fw.accel, aw_s),
        a_bound=bound(av, fv.gain),
        alpha_bound=bound(aw, fw.gain),
        rms=(math.sqrt(fv.ssr / n), math.sqrt(fw.ssr / n)),
        samples=n,
        span_s=float(t1[-1] - t0[0]),
        tick_s=float(np.median(dt)),
    )


def params_file(ident: Identification, node: str = 'controller_node', note: str = '') -> str:
    """A ROS 2 params file for the controller: ``actuation_delay``, ``a_max``, ``alpha_max``
    (0 = unlimited: none seen); the gains and every uncertainty as comments (the gains are the
    starting values of an online identification, not parameters of the controller here)."""
    import yaml

    def limit(e: Estimate) -> float:
        return round(float(e.value), 4) if math.isfinite(e.value) else 0.0

    values = {
        'actuation_delay': round(ident.delay, 4),
        'a_max': limit(ident.a_max),
        'alpha_max': limit(ident.alpha_max),
    }
    header = [
        '# The base as identified by scripts/identify_base.py' + (f' ({note})' if note else '')
    ]
    header += ['#   ' + line for line in ident.summary().splitlines()]
    header += [
        '# Gains: the base executes gain x the command; controller_node takes none as a',
        '# parameter, so they are only written here.',
        f'#   linear_gain: {ident.linear_gain.value:.4f}',
        f'#   angular_gain: {ident.angular_gain.value:.4f}',
    ]
    body = yaml.safe_dump({node: {'ros__parameters': values}}, sort_keys=False)
    return '\n'.join(header) + '\n' + body
