"""The base identified online: the gains it executes the commands with and its delay.

A real base turns at a rate its wheel-base calibration gets wrong, drives at a speed its wheel
radius gets wrong, and acts on a command after a delay that is only guessed. Between two
measurements (stamps ``t0 < t1``) the heading changes by ``angular_gain`` times the integral of
the commanded ``w`` as the base executed it (each command acting ``delay`` after it was sent,
under the acceleration limits), and the robot advances by ``linear_gain`` times the integral of
``v``. The heading is odometry's; the advance is the change of the robot's position relative to
the feature, reconstructed from the measured feature and heading (``geometry.
pose_from_paper_state``), so the linear gain is in the controller's own units: a camera height
told 10 % high reads as a base 10 % fast, which is what the image prediction needs.

For every delay of a grid the two integrals are regressors of the measured changes, weighted by
their noise (odometry's heading; the feature's pixel noise through the depth), with exponential
forgetting: the gains are the slopes, regularised towards 1, and the delay the grid point of
the largest posterior, with the configured ``actuation_delay`` as the prior. So before any
motion the prior is used, and the first measurement that contradicts it moves the estimate
(a command that has not acted after 0.15 s rules out every shorter delay at once). The spreads
are the posterior's. No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ibvs_ilqg_ros.common.conventions import wrap_angle
from ibvs_ilqg_ros.common.geometry import pose_from_paper_state

_EPS = 1e-9
FEATURE = np.zeros(2)


@dataclass(frozen=True)
class BaseEstimateSettings:
    """How the base is identified (``PolicySettings`` carries them)."""

    delay_max: float = 0.5  # s: the largest delay considered
    delay_step: float = 0.01  # s: the grid of delays
    gain_min: float = 0.5  # the identified gains are kept within [gain_min, gain_max]
    gain_max: float = 1.5
    forgetting: float = 0.995  # per measurement (0.995: about 200 measurements remembered)
    gain_prior_std: float = 0.1  # the gains' prior: 1 within this (the data soon outweigh it)
    delay_prior_std: float = 0.05  # s: the delay's prior: actuation_delay within this
    heading_sigma: float = 1e-3  # rad: noise of a measured heading change (odometry)
    pixel_sigma: float = 1.0  # px: noise of a measured pixel, for the advance's weight
    # an estimate is used only where it differs from what the controller was told by more
    # than this and by more than its spread (3 sigma gains, 2 sigma delay): a calibrated base
    # is then controlled exactly as told, not with its estimate's noise
    gain_deadband: float = 0.02
    delay_deadband: float = 0.015  # s

    def __post_init__(self) -> None:
        checks = (
            ('delay_max', 0.0 <= self.delay_max <= 2.0),
            ('delay_step', 0.0 < self.delay_step <= max(self.delay_max, 1e-3)),
            ('gain_min', 0.0 < self.gain_min <= 1.0),
            ('gain_max', 1.0 <= self.gain_max <= 5.0),
            ('forgetting', 0.5 <= self.forgetting <= 1.0),
            ('gain_prior_std', self.gain_prior_std > 0.0),
            ('delay_prior_std', self.delay_prior_std > 0.0),
            ('heading_sigma', self.heading_sigma > 0.0),
            ('pixel_sigma', self.pixel_sigma > 0.0),
            ('gain_deadband', 0.0 <= self.gain_deadband < 1.0),
            ('delay_deadband', 0.0 <= self.delay_deadband <= 1.0),
        )
        for name, ok in checks:
            if not ok:
                raise ValueError(f'BaseEstimateSettings.{name} = {getattr(self, name)!r}')


@dataclass(frozen=True)
class BaseEstimate:
    """What the base is believed to do (maximum a posteriori, with standard deviations);
    ``*_used``: what the prediction and the plan take (the gains within their bounds)."""

    linear_gain: float
    linear_gain_std: float
    angular_gain: float
    angular_gain_std: float
    delay: float  # s
    delay_std: float  # s
    samples: int
    linear_used: float
    angular_used: float
    delay_used: float

    def diagnostics(self) -> dict[str, str]:
        """Key-value pairs for a diagnostic status (estimate +- standard deviation; used)."""
        return {
            'base_linear_gain': f'{self.linear_gain:.3f} +- {self.linear_gain_std:.3f}',
            'base_angular_gain': f'{self.angular_gain:.3f} +- {self.angular_gain_std:.3f}',
            'base_delay_s': f'{self.delay:.3f} +- {self.delay_std:.3f}',
            'base_samples': str(self.samples),
            'base_used': (
                f'({self.linear_used:.3f}, {self.angular_used:.3f}, {self.delay_used:.3f} s)'
            ),
        }


class BaseEstimator:
    """Least squares of the measured motion on the commands, over a grid of delays."""

    def __init__(
        self,
        settings: BaseEstimateSettings,
        prior_delay: float,
        T: float,
        h: float,
        focal: float,
        a_max: float = 0.0,
        alpha_max: float = 0.0,
    ) -> None:
        self.s = settings
        n = int(math.floor(settings.delay_max / settings.delay_step + 1e-9)) + 1
        self.delays = np.arange(n) * settings.delay_step
        self.prior_delay = float(min(max(prior_delay, 0.0), settings.delay_max))
        self.T, self.h, self.focal = float(T), float(h), abs(float(focal))
        self.limits = np.array([a_max, alpha_max], dtype=float)
        self.reset()

    def reset(self) -> None:
        """Forget the commands and the sums (a new approach; the gains are kept by the caller
        through a new estimator only when the parameters change)."""
        m = len(self.delays)
        self._cmds: list[tuple[float, np.ndarray]] = []  # (send time, command)
        self._applied = np.zeros((m, 2))  # per delay: the executed command at _last time
        self._last: tuple[float, float, np.ndarray, float] | None = None  # t, theta, pos, var
        self._sxx = np.zeros((m, 2))  # sum of regressor^2 per delay, (v, w)
        self._sxy = np.zeros((m, 2))
        self._syy = np.zeros(2)
        self._n = 0.0
        self.samples = 0
        # the executed displacement (world X, Z; before the linear gain) at the delay believed,
        # followed through measurements of unknown position too (``camera_pitch.py`` fits it)
        self.travel = np.zeros(2)
        self._gap: tuple[float, float] | None = None  # (t, theta) of a break in the intervals
        self._j = int(np.argmin(np.abs(self.delays - self.prior_delay)))

    def _follow(self, reg: np.ndarray, th0: float, th1: float) -> None:
        mid = th0 + 0.5 * wrap_angle(th1 - th0)
        self.travel = self.travel + reg[self._j, 0] * np.array([math.sin(mid), math.cos(mid)])

    def break_interval(self, t: float, theta: float = math.nan) -> None:
        """A measurement at ``t`` (heading ``theta``) whose position is unknown: the next one
        starts a new interval (the executed commands are followed through the gap)."""
        t = float(t)
        start = self._last[:2] if self._last is not None else self._gap
        if start is not None and t > start[0] + _EPS:
            reg = self._integrals(start[0], t)
            if math.isfinite(theta):
                self._follow(reg, start[1], theta)
        self._gap = (t, theta) if math.isfinite(theta) else None
        self._last = None

    def relevelled(self, t: float, theta: float) -> None:
        """The camera model the positions are reconstructed with changed at the measurement
        of ``t`` (the camera's pitch identified): the advances measured so far are in the old
        model's units (a pitched camera read as level reads as a base 1.4 x fast), so the
        linear gain's evidence is forgotten and no advance spans the change. The heading's
        evidence (odometry) and the travel are kept."""
        self._sxx[:, 0] = 0.0
        self._sxy[:, 0] = 0.0
        self._syy[0] = 0.0
        self.break_interval(t, theta)

    def record(self, t: float, u: np.ndarray) -> None:
        """A command sent at ``t`` (what the base was told, before its gains)."""
        while self._cmds and self._cmds[-1][0] >= t - _EPS:
            self._cmds.pop()
        self._cmds.append((float(t), np.array(u, dtype=float)))

    def _integrals(self, t0: float, t1: float) -> np.ndarray:
        """Per delay, the integral over [t0, t1] of the executed (v, w) (before the gains)."""
        out = np.zeros((len(self.delays), 2))
        sends = np.array([c[0] for c in self._cmds]) if self._cmds else np.zeros(0)
        cmds = np.array([c[1] for c in self._cmds]) if self._cmds else np.zeros((0, 2))
        limited = bool(np.any(self.limits > 0.0))
        for j, d in enumerate(self.delays):
            acts = sends + d
            cuts = sorted({t1, *(a for a in acts if t0 + _EPS < a < t1 - _EPS)})
            if limited:
                k = 1
                while t0 + k * self.T < t1 - _EPS:
                    cuts.append(t0 + k * self.T)
                    k += 1
                cuts = sorted(set(cuts))
            t, a = t0, self._applied[j]
            for c in cuts:
                dt = c - t
                if dt <= _EPS:
                    continue
                i = int(np.searchsorted(acts, t + _EPS, side='right')) - 1
                u = cmds[i] if i >= 0 else np.zeros(2)
                if limited:
                    step = np.where(self.limits > 0.0, self.limits * dt, np.inf)
                    u = np.clip(u, a - step, a + step)
                a = u
                out[j] += a * dt
                t = c
            self._applied[j] = a
        return out

    def update(self, t: float, state: np.ndarray) -> None:
        """A measurement at ``t``: paper state (x, y, theta), the heading from odometry."""
        x, y, theta = (float(v) for v in state)
        if not (y > 0.0 and math.isfinite(x) and math.isfinite(theta)):
            return
        pose = pose_from_paper_state(state, FEATURE, self.h)
        pos = np.array([pose.X, pose.Z])
        # variance of the position from a pixel's noise: depth h / y, dZ = Z^2 / h dy
        depth = self.h / y
        sy = self.s.pixel_sigma / self.focal
        var = (depth * depth / self.h * sy) ** 2 * (1.0 + x * x) + (depth * sy) ** 2
        last, gap = self._last, self._gap
        self._last, self._gap = (float(t), theta, pos, var), None
        if last is None:
            if gap is not None and t > gap[0] + _EPS:
                self._follow(self._integrals(gap[0], float(t)), gap[1], theta)
            return
        if not t > last[0] + _EPS:
            return
        t0, th0, p0, var0 = last
        reg = self._integrals(t0, float(t))  # (m, 2)
        self._follow(reg, th0, theta)
        dth = wrap_angle(theta - th0)
        mid = th0 + 0.5 * dth
        adv = float((pos - p0) @ np.array([math.sin(mid), math.cos(mid)]))
        lam = self.s.forgetting
        wv = 1.0 / (var + var0 + 1e-12)
        ww = 1.0 / self.s.heading_sigma**2
        self._sxx *= lam
        self._sxy *= lam
        self._syy *= lam
        self._n = lam * self._n + 1.0
        self._sxx += reg * reg * np.array([wv, ww])
        self._sxy += reg * np.array([adv * wv, dth * ww])
        self._syy += np.array([adv * adv * wv, dth * dth * ww])
        # drop what has acted for good: keep the commands acting after t - delay_max
        keep = float(t) - self.s.delay_max - self.T
        while len(self._cmds) > 1 and self._cmds[1][0] <= keep:
            self._cmds.pop(0)
        if abs(reg).max() > 1e-6:
            self.samples += 1

    def estimate(self) -> BaseEstimate:
        """The maximum a posteriori gains and delay (priors: gains 1 within ``gain_prior_std``,
        the configured delay within ``delay_prior_std``), bounded, with their spread."""
        s = self.s
        p_g = 1.0 / s.gain_prior_std**2  # prior precision of a gain
        sxx, sxy, syy = self._sxx, self._sxy, self._syy
        dof = max(self._n - 1.0, 1.0)
        # the noise as the least-squares residuals show it, relative to the assumed (>= 1 %)
        ls = np.maximum(syy - sxy * sxy / np.maximum(sxx, 1e-12), 0.0).sum(axis=1)
        scale = max(float(ls.min()) / (2.0 * dof), 1e-2)
        sxx, sxy, syy = sxx / scale, sxy / scale, syy / scale
        g = (sxy + p_g) / (sxx + p_g)  # (m, 2): the slopes regularised towards 1
        data = np.maximum(syy - 2.0 * g * sxy + g * g * sxx, 0.0).sum(axis=1)
        prior = (p_g * (g - 1.0) ** 2).sum(axis=1)
        prior += ((self.delays - self.prior_delay) / s.delay_prior_std) ** 2
        cost = data + prior
        j = int(np.argmin(cost))
        post = np.exp(-0.5 * (cost - cost[j]))
        post /= post.sum()
        delay = float(self.delays[j])
        delay_std = float(math.sqrt(max(float(post @ (self.delays - delay) ** 2), 0.0)))
        std = np.sqrt(1.0 / (sxx[j] + p_g))
        gj = np.clip(g[j], s.gain_min, s.gain_max)
        gj = np.where(np.abs(gj - 1.0) > np.maximum(s.gain_deadband, 3.0 * std), gj, 1.0)
        significant = abs(delay - self.prior_delay) > max(s.delay_deadband, 2.0 * delay_std)
        used_delay = delay if significant else self.prior_delay
        self._j = int(np.argmin(np.abs(self.delays - used_delay)))
        return BaseEstimate(
            linear_gain=float(g[j, 0]),
            linear_gain_std=float(std[0]),
            angular_gain=float(g[j, 1]),
            angular_gain_std=float(std[1]),
            delay=delay,
            delay_std=delay_std,
            samples=self.samples,
            linear_used=float(gj[0]),
            angular_used=float(gj[1]),
            delay_used=used_delay,
        )
