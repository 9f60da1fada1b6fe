"""Causal prediction of an unbalanced grid voltage from its measurements: the positive and negative sequence.

A three-wire grid voltage in the alpha-beta plane is the sum of a positive sequence ``v+`` rotating
forwards and a negative sequence ``v-`` rotating backwards at the grid frequency ``w`` (a zero sequence
does not reach alpha-beta); with ``theta = w h`` per step,

    v(t - j) = R(-theta j) v+(t) + R(theta j) v-(t),      v(t + k) = R(theta k) v+(t) + R(-theta k) v-(t).

Estimator (:class:`SequenceEstimator`), in steady state: **quarter-period delayed-signal cancellation**
(DSC) on the newest sample and the one ``q = steps_per_period / 4`` steps earlier; with
``R(theta q) = J`` (the rotation by +90 degrees) this is ``v+ = (v(t) + J v(t - q)) / 2``,
``v- = (v(t) - J v(t - q)) / 2``. Chosen over a DSOGI or a least-squares fit over a half period
because it is exact (to rounding) as soon as a fault of constant shape has lasted a quarter period,
costs a few multiplications per step, has nothing to tune and no filter state (only a delay line of
``q + 1`` samples). For a ``q`` that is not a quarter period exactly the same two-sample solve
(:func:`_solve_matrix`) uses the true angle ``theta q``.

After an event, when the delayed sample straddles it and no two-sample estimate is right: an event is
a measured sample that differs from the one-step prediction of the previous estimate by more than
``tol`` (an onset, a clearance, a change of depth); it is tested once a fit exists. At the event step the prediction is the **held
vector** (the measured vector rotating at the nominal frequency: ``v+ = v(t)``, ``v- = 0``; exact for
the balanced grid a clearance returns to); from the next step on, until the event is ``q`` steps old,
a **least-squares fit** of ``v+, v-`` to the samples since the event (the same identity, 2 to ``q``
samples). On the noise-free disturbances of the suite that fit is exact from the second sample after
the event; a measurement with noise would want a longer minimum window (``min_fit``). The held vector
of :func:`held_sequences` (what ``ocp.control.mpc`` predicted before) is the same prediction with ``v- = 0``
throughout.

A prediction is a 5-vector ``s = [tau_l, v+_a, v+_b, v-_a, v-_b]`` (N m, V, V, V, V), the load
torque held; :func:`predict` extrapolates it (numpy, (n, 3) ``[tau_l, v_a, v_b]`` per step), and
:func:`predicted_step` is the one formula behind it, also for CasADi expressions (the RTI step takes
``s`` as its causal input).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from ocp.model.frames import rotate
from ocp.model.params import Config

__all__ = ["NS", "SequenceEstimator", "held_sequences", "predict", "predicted_step", "sequence_estimates",
           "prediction_errors", "EVENT_TOL"]

#: entries of a sequence estimate ``[tau_l, v+_a, v+_b, v-_a, v-_b]``
NS = 5
#: an event: a sample off the previous estimate's one-step prediction by more than this, per unit of the
#: nominal phase amplitude sqrt(2/3) V_g (the suite's disturbances are exact to ~1e-13 of it)
EVENT_TOL = 1e-4


def predicted_step(s: Any, k: Any, cfg: Config) -> tuple[Any, Any, Any]:
    """``(tau_l, v_a, v_b)`` ``k`` steps after the estimate ``s`` (5,): the sequences rotated each their own way.

    ``s`` may hold floats, numpy arrays or CasADi expressions; ``k`` is a number of steps (int or array).
    """
    ang = cfg.drive.w_grid * cfg.drive.h * (np.asarray(k, dtype=float) if np.ndim(k) else float(k))
    pa, pb = rotate(s[1], s[2], ang)
    na, nb = rotate(s[3], s[4], -ang)
    return s[0], pa + na, pb + nb


def predict(s: np.ndarray, n: int, cfg: Config) -> np.ndarray:
    """(n, 3) predicted ``[tau_l, v_a, v_b]`` on steps ``t .. t+n-1`` from the estimate ``s`` (5,) of step ``t``."""
    tau, a, b = predicted_step(np.asarray(s, dtype=float), np.arange(n), cfg)
    return np.column_stack([np.full(n, tau), a, b])


def held_sequences(d_t: np.ndarray) -> np.ndarray:
    """(5,) the held-vector estimate of the measurement ``d_t = [tau_l, v_a, v_b]``: ``v+ = v``, ``v- = 0``."""
    return np.array([d_t[0], d_t[1], d_t[2], 0.0, 0.0])


def _solve_matrix(delays: np.ndarray, theta: float) -> np.ndarray:
    """(4, 2 m) least-squares solution map of ``v(t - j) = R(-theta j) v+ + R(theta j) v-`` over ``delays`` (m,)."""
    rows = []
    for j in delays:
        c, s_ = np.cos(theta * j), np.sin(theta * j)
        rot_m, rot_p = np.array([[c, s_], [-s_, c]]), np.array([[c, -s_], [s_, c]])
        rows.append(np.hstack([rot_m, rot_p]))
    return np.linalg.pinv(np.vstack(rows))


class SequenceEstimator:
    """The causal estimate of the positive and negative sequence, one measurement at a time.

    Parameters
    ----------
    cfg : the drive (``f_grid``, ``h``, ``V_g``)
    tol : event threshold, per unit of the nominal phase amplitude (default :data:`EVENT_TOL`)
    min_fit : fewest samples since an event for the least-squares fit (below: the held vector)

    Call :meth:`update` with each measured ``d_t`` (3,) in turn; it returns the estimate ``s_t`` (5,).
    ``since_event`` counts the samples since the last event (the first sample counts as one).
    """

    def __init__(self, cfg: Config, tol: float = EVENT_TOL, min_fit: int = 2):
        p = cfg.drive
        if min_fit < 2:
            raise ValueError(f"min_fit = {min_fit} is invalid: a fit of two sequences needs >= 2 samples")
        self.cfg = cfg
        self.q = max(1, p.steps_per_period // 4)
        self.theta = p.w_grid * p.h
        self.tol = tol * np.sqrt(2.0 / 3.0) * p.V_g
        self.min_fit = min_fit
        self._dsc = _solve_matrix(np.array([0, self.q]), self.theta)
        self._fit = {m: _solve_matrix(np.arange(m), self.theta) for m in range(min_fit, self.q + 1)}
        self._buf: deque[np.ndarray] = deque(maxlen=self.q + 1)  # newest first
        self._last = np.zeros(NS)
        self.since_event = 0

    def update(self, d_t: np.ndarray) -> np.ndarray:
        """The estimate ``[tau_l, v+_a, v+_b, v-_a, v-_b]`` (5,) after the measurement ``d_t`` (3,)."""
        d_t = np.asarray(d_t, dtype=float)
        v = d_t[1:3]
        if self.since_event >= self.min_fit:  # the last estimate was a fit: does the new sample follow it?
            _, pa, pb = predicted_step(self._last, 1, self.cfg)
            if np.hypot(v[0] - pa, v[1] - pb) > self.tol:
                self._buf.clear()
                self.since_event = 0
        self._buf.appendleft(v)
        self.since_event += 1
        m = self.since_event
        if m > self.q:
            seq = self._dsc @ np.concatenate([self._buf[0], self._buf[self.q]])
        elif m >= self.min_fit:
            seq = self._fit[m] @ np.concatenate(list(self._buf)[:m])
        else:
            seq = np.array([v[0], v[1], 0.0, 0.0])
        self._last = np.concatenate([d_t[:1], seq])
        return self._last.copy()


def sequence_estimates(d: np.ndarray, cfg: Config, **options: Any) -> np.ndarray:
    """(T, 5) the causal estimate of every step of a disturbance ``d`` (T, 3) (row t uses rows 0..t only)."""
    est = SequenceEstimator(cfg, **options)
    return np.array([est.update(row) for row in d])


def prediction_errors(d: np.ndarray, n: int, cfg: Config) -> dict[str, np.ndarray]:
    """RMS over the horizon of the grid-voltage prediction error, per step, of both causal predictions.

    Parameters
    ----------
    d : (T, 3) the true disturbance ``[tau_l, v_a, v_b]``
    n : horizon, steps (the prediction of step ``t`` covers ``t .. t+n-1``)

    Returns
    -------
    ``{"held": (T - n + 1,), "sequences": (T - n + 1,)}`` V: ``sqrt(mean_k |v_pred(t+k) - v(t+k)|^2)``
    for every ``t`` whose horizon lies inside ``d``
    """
    starts = d.shape[0] - n + 1
    if starts < 1:
        raise ValueError(f"horizon n = {n} is longer than the disturbance ({d.shape[0]} steps)")
    true = np.lib.stride_tricks.sliding_window_view(d[:, 1:3], n, axis=0)  # (starts, 2, n)
    k = np.arange(n)[None, :]
    out = {}
    for name, est in (("held", np.array([held_sequences(row) for row in d])), ("sequences", sequence_estimates(d, cfg))):
        e = est[:starts, :, None]
        _, a, b = predicted_step([e[:, i] for i in range(NS)], k, cfg)
        out[name] = np.sqrt(np.mean((a - true[:, 0]) ** 2 + (b - true[:, 1]) ** 2, axis=1))
    return out
