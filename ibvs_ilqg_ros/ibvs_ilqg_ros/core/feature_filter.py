"""The feature filter of robust mode: measured state averaged, motion predicted.

With 0.5 px pixel noise the robust mode's stiff terminal cost (WN = 2000) turns the noise into
20 px of jitter; this filter (gain 0.1) plus the goal hysteresis makes the loop settle and stand
still (docs/robust_mode.md). Used by the controller node and the ROS-free closed loop
(``closed_loop.py``), so both filter alike. No rclpy import.
"""

from __future__ import annotations

import numpy as np

from ibvs_ilqg_ros.common.conventions import wrap_angle
from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state

FEATURE = np.zeros(2)  # the feature at the world origin on the ground (docs/spec.md §6)


def predict_state(state: np.ndarray, u: np.ndarray, T: float, h: float) -> np.ndarray | None:
    """Paper state after ``u`` for ``T`` along an exact arc; None when the feature is lost.

    The paper state is relative to the feature, so placing it at the origin loses nothing.
    """
    pose = pose_from_paper_state(state, FEATURE, h)
    return paper_state(integrate_unicycle(pose, float(u[0]), float(u[1]), T), FEATURE, h)


class FeatureFilter:
    """First-order filter of the measured state, with the applied input as predictor.

    ``s <- s_pred + gain (z - s_pred)``: ``gain = 1`` passes the measurement through. With
    ``predict`` the prior ``s_pred`` is the previous estimate moved along the exact arc of the
    applied input, so the filter lags no motion and only averages the noise (an alpha filter,
    a fixed-gain Kalman filter); without it ``s_pred`` is the previous estimate (the plain
    low-pass of the reference runs of docs/robust_mode.md). ``gain`` per component ``(x, y,
    theta)``.
    """

    def __init__(
        self,
        gain: tuple[float, float, float],
        T: float,
        h: float,
        predict: bool = True,
        track: tuple[float, float, float] | None = None,
    ):
        g = np.asarray(gain, dtype=float)
        if g.shape != (3,) or not np.all((g > 0.0) & (g <= 1.0)):
            raise ValueError(f'filter gain must be 3 numbers in (0, 1], got {gain!r}')
        if not (T > 0.0 and h > 0.0):
            raise ValueError(f'filter needs T > 0 and h > 0, got T = {T}, h = {h}')
        t = np.full(3, np.inf) if track is None else np.asarray(track, dtype=float)
        if t.shape != (3,) or not np.all(t >= 0.0):
            raise ValueError(f'filter track must be 3 numbers >= 0 (inf: off), got {track!r}')
        self.gain, self.T, self.h, self.predict = g, float(T), float(h), bool(predict)
        # the estimate stays within this of the measurement, per (x, y, theta): a prediction
        # that errs by b per step (calibration, model) would leave it b / gain behind
        self.track = np.where(t > 0.0, t, np.inf)
        self.estimate: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the estimate: the next measurement starts it afresh (feature lost, stale)."""
        self.estimate = None

    def update(
        self, z: np.ndarray, u_applied: np.ndarray | None, dt: float | None = None
    ) -> np.ndarray:
        """Fuse a measurement ``z`` (x, y, theta) taken after ``u_applied`` ran for ``dt``.

        ``dt`` defaults to ``T`` (one control step); a node passes the time between the two
        measurements' stamps.
        """
        prior = self.estimate
        step = self.T if dt is None else float(dt)
        if prior is not None and self.predict and u_applied is not None:
            prior = predict_state(prior, u_applied, step, self.h) if prior[1] > 0 else None
        return self.fuse(z, prior)

    def fuse(self, z: np.ndarray, prior: np.ndarray | None) -> np.ndarray:
        """``s <- prior + gain (z - prior)``, then within ``track`` of ``z``; no (or no usable)
        prior starts from ``z``.

        The averaging is for noise, which stays far inside ``track``; a residual beyond it is
        the prediction's bias (a focal length 5 % off errs by 4 px on an 80 px step, which a
        gain of 0.1 alone would let grow to 40 px), and the measurement wins.

        The caller moves the previous estimate to the measurement's time (``policy.py`` does,
        with the commands the base executed: delay and acceleration limits included).
        """
        z = np.asarray(z, dtype=float)
        if prior is None or not np.all(np.isfinite(prior)) or prior[1] <= 0.0:
            self.estimate = z.copy()
        else:
            innovation = z - prior
            innovation[2] = wrap_angle(innovation[2])
            residual = (1.0 - self.gain) * innovation  # z - (prior + gain innovation)
            self.estimate = z - np.clip(residual, -self.track, self.track)
        return self.estimate.copy()
