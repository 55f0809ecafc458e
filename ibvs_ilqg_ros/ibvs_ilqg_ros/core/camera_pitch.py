"""The camera's pitch identified online, from the feature's image and the robot's own motion.

The model (``model.py``) takes the camera level: a ground feature's depth is ``h / y``. A
camera mounted a few degrees down sees every feature higher in the image than the level model
expects, the more so the farther: at 5 deg a feature 12 m away is on the principal row, where
the level model has no depth, and farther ones are above it. Its pitch is one number the
robot's motion shows: the position of the robot relative to the feature, reconstructed from
each image under a guessed pitch and odometry's heading, has to move as the base drives it
(along its heading, by the linear gain times the executed speed, never sideways); only the
right pitch makes a window of images agree with that.

For each pitch of a grid the window's reconstructed positions are fitted by a start position
and a linear gain (regularised to 1) plus the executed displacement, weighted by a pixel's
noise propagated to the position; the pitch is the grid point of the least weighted residual
plus its prior (level), a pitch that puts a measured feature at or above the horizon is
impossible. Standing still, every pitch fits alike and the prior keeps it level. The spread is
the posterior's. No rclpy import.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from ibvs_ilqg_ros.common.conventions import wrap_angle
from ibvs_ilqg_ros.common.geometry import level_from_pitched


@dataclass(frozen=True)
class PitchSettings:
    """How the camera's pitch is identified (``PolicySettings.pitch``)."""

    pitch_max_deg: float = 10.0  # the pitches considered: within +- this
    pitch_step_deg: float = 0.25  # their grid
    window: int = 80  # measurements fitted (80 at T = 0.15 s: 12 s)
    prior_std_deg: float = 3.0  # the prior: level within this
    gain_prior_std: float = 0.1  # the linear gain fitted with it: 1 within this
    pixel_sigma: float = 1.0  # px: a measured pixel's noise
    # used only beyond this and beyond 3 standard deviations: a level camera stays level. A
    # level camera's own model errors read as a pitch (a height told 10 % high with a focal
    # length 5 % short: -2 to -2.5 deg, steadily), and levelling with a pitch 1 deg wrong
    # moves the plan's image rows by as many pixels as the margin; a pitch of 2 deg costs the
    # level model little (docs/robust_mode.md)
    deadband_deg: float = 3.0
    min_travel: float = 0.5  # m: the window's robot has moved at least this before it counts
    min_rows: int = 20  # and the window holds at least this many measurements
    # a pitch is used once its estimate has stayed beyond the deadband, within one
    # pitch_step of itself, for this many measurements in a row: a short window of noisy,
    # lagged images can fit a wrong pitch sharply for a step or two
    persist: int = 5
    # a measurement joins the window only once the base has moved this far or turned this
    # much since the last one that did: standing still it says nothing of the pitch, and a
    # window filled with copies of one position fits the few moving rows left with a noise
    # scale of copies (a level camera held at its goal once drifted to -4.5 deg, used)
    row_travel: float = 0.01  # m
    row_turn: float = 0.01  # rad

    def __post_init__(self) -> None:
        checks = (
            ('pitch_max_deg', 0.0 < self.pitch_max_deg < 45.0),
            ('pitch_step_deg', 0.0 < self.pitch_step_deg <= self.pitch_max_deg),
            ('window', self.window >= 5),
            ('prior_std_deg', self.prior_std_deg > 0.0),
            ('gain_prior_std', self.gain_prior_std > 0.0),
            ('pixel_sigma', self.pixel_sigma > 0.0),
            ('deadband_deg', self.deadband_deg >= 0.0),
            ('min_travel', self.min_travel >= 0.0),
            ('min_rows', self.min_rows >= 5),
            ('persist', self.persist >= 1),
            ('row_travel', self.row_travel >= 0.0),
            ('row_turn', self.row_turn >= 0.0),
        )
        for name, ok in checks:
            if not ok:
                raise ValueError(f'PitchSettings.{name} = {getattr(self, name)!r}')


@dataclass(frozen=True)
class PitchEstimate:
    """The camera's pitch down (rad) as believed, its spread, and what the controller uses."""

    pitch: float
    pitch_std: float
    used: float
    samples: int

    def diagnostics(self) -> dict[str, str]:
        """Key-value pairs for a diagnostic status (deg)."""
        return {
            'camera_pitch_deg': (
                f'{math.degrees(self.pitch):.2f} +- {math.degrees(self.pitch_std):.2f}'
            ),
            'camera_pitch_used_deg': f'{math.degrees(self.used):.2f}',
        }


LEVEL = PitchEstimate(0.0, math.inf, 0.0, 0)


class PitchEstimator:
    """A window of (image, heading, executed displacement) rows, fitted for every pitch."""

    def __init__(self, settings: PitchSettings, h: float, focal: float) -> None:
        self.s = settings
        n = int(math.floor(settings.pitch_max_deg / settings.pitch_step_deg + 1e-9))
        self.grid = np.radians(np.arange(-n, n + 1) * settings.pitch_step_deg)  # (m,)
        self.h, self.focal = float(h), abs(float(focal))
        self.reset()

    def reset(self) -> None:
        """A new approach: forget the window (the pitch is found again from the motion)."""
        self._rows: deque[tuple[float, float, float, float, float]] = deque(maxlen=self.s.window)
        self._estimate = LEVEL
        self._streak: list[float] = []  # the last estimates beyond the deadband, in a row
        self._used = 0.0

    def update(self, x: float, y: float, theta: float, travel: np.ndarray) -> PitchEstimate:
        """A measured feature (normalised, as the camera sees it), odometry's heading and the
        base's executed travel (world X, Z; before the linear gain) since any fixed origin
        (``BaseEstimator.travel``: only its changes over the window count)."""
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
            return self._estimate
        tx, tz = float(travel[0]), float(travel[1])
        if self._rows:
            last = self._rows[-1]
            still = math.hypot(tx - last[3], tz - last[4]) < self.s.row_travel
            if still and abs(wrap_angle(theta - last[2])) < self.s.row_turn:
                return self._estimate  # standing still: no new evidence
        self._rows.append((x, y, theta, tx, tz))
        self._estimate = self._persisted(self._fit())
        return self._estimate

    def _persisted(self, est: PitchEstimate) -> PitchEstimate:
        """``est`` with ``used`` the pitch that has persisted (``PitchSettings.persist``)."""
        step = math.radians(self.s.pitch_step_deg) + 1e-9
        if est.used == 0.0:
            self._streak = []
            self._used = 0.0
        else:
            if self._streak and abs(est.used - self._streak[-1]) > step:
                self._streak = []
            self._streak.append(est.used)
            if len(self._streak) >= self.s.persist:
                self._used = est.used
        return replace(est, used=self._used)

    def estimate(self) -> PitchEstimate:
        return self._estimate

    def _fit(self) -> PitchEstimate:
        rows = np.array(self._rows)  # (k, 5)
        k = len(rows)
        if k < self.s.min_rows or np.ptp(rows[:, 3:5], axis=0).max() < self.s.min_travel:
            return replace(self._estimate, samples=k)  # no new evidence: as it was
        xm, ym, th, D = rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3:5]
        xl, yl = level_from_pitched(xm[None, :], ym[None, :], self.grid[:, None])  # (m, k)
        feasible = np.all(np.isfinite(yl) & (yl > 1e-4), axis=1)  # (m,)
        yl = np.where(np.isfinite(yl) & (yl > 1e-4), yl, 1.0)
        xl = np.where(np.isfinite(xl), xl, 0.0)
        depth = self.h / yl
        xc = xl * depth
        s, c = np.sin(th), np.cos(th)
        P = np.stack((-(c * xc + s * depth), -(-s * xc + c * depth)), axis=-1)  # (m, k, 2)
        sy = self.s.pixel_sigma / self.focal
        var = (depth * depth / self.h * sy) ** 2 * (1.0 + xl * xl) + (depth * sy) ** 2
        w = 1.0 / var  # (m, k)
        pg = 1.0 / self.s.gain_prior_std**2
        # normal equations of (p0x, p0z, g): P_i = p0 + g D_i, plus the gain's prior
        sw = w.sum(axis=1)
        swD = w @ D  # (m, 2)
        swDD = w @ (D * D).sum(axis=1)
        swP = np.einsum('mk,mkj->mj', w, P)
        swPD = np.einsum('mk,mkj,kj->m', w, P, D)
        A = np.zeros((len(self.grid), 3, 3))
        A[:, 0, 0] = A[:, 1, 1] = sw
        A[:, 0, 2] = A[:, 2, 0] = swD[:, 0]
        A[:, 1, 2] = A[:, 2, 1] = swD[:, 1]
        A[:, 2, 2] = swDD + pg
        b = np.stack((swP[:, 0], swP[:, 1], swPD + pg), axis=-1)
        sol = np.linalg.solve(A, b[..., None])[..., 0]  # (m, 3)
        fit = sol[:, None, :2] + sol[:, None, 2:3] * D[None, :, :]
        resid = (w * ((P - fit) ** 2).sum(axis=-1)).sum(axis=1) + pg * (sol[:, 2] - 1.0) ** 2
        if not np.any(feasible):
            return PitchEstimate(0.0, math.inf, 0.0, k)
        # the noise as the residuals show it, relative to the assumed (not below 1/100)
        scale = max(float(resid[feasible].min()) / max(2 * k - 3, 1), 1e-2)
        prior = (self.grid / math.radians(self.s.prior_std_deg)) ** 2
        cost = np.where(feasible, resid / scale + prior, np.inf)
        j = int(np.argmin(cost))
        post = np.exp(-0.5 * (cost - cost[j]))
        post /= post.sum()
        pitch = float(self.grid[j])
        std = float(math.sqrt(max(float(post @ (self.grid - pitch) ** 2), 0.0)))
        std = max(std, math.radians(self.s.pitch_step_deg) / math.sqrt(12.0))
        band = max(math.radians(self.s.deadband_deg), 3.0 * std)
        return PitchEstimate(pitch, std, pitch if abs(pitch) > band else 0.0, k)
