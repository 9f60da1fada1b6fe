"""Causal prediction of an unbalanced, distorted grid voltage from its measurements: its rotating sequences.

A three-wire grid voltage in the alpha-beta plane is a sum of sequences, each a vector rotating at a
multiple ``o`` of the grid frequency ``w``: the fundamental's positive (``o = +1``) and negative (``o = -1``)
sequence, and for each harmonic ``n`` of ``predictor.harmonics`` a forwards (``+n``) and a backwards (``-n``)
one (a balanced 5th harmonic is ``-5`` alone, a balanced 7th ``+7``; a fault unbalances them too; a zero
sequence does not reach alpha-beta). With ``theta = w h`` per step and ``v_o(t)`` each sequence at step ``t``,

    v(t - j) = sum_o R(-o theta j) v_o(t),      v(t + k) = sum_o R(o theta k) v_o(t).

Estimator (:class:`SequenceEstimator`), a **least-squares fit of these identities to the samples since the
last event**:

- with a **half period** of samples (``W = steps_per_period / 2``): every sequence at once. Over a half
  period the sequences of odd orders are orthogonal (their orders differ by an even number), so the fit
  rejects what it does not model as well as a half-period DFT, and it is exact (to rounding) as soon as a
  fault of constant shape has lasted a half period. Chosen over a quarter-period delayed-signal
  cancellation (DSC), which is exact after a quarter period for the fundamental alone but puts the 5th
  and 7th harmonic wholly into its negative sequence (measured on the suite's healthy grid with 3 % of 5th
  and 2 % of 7th: 229 V RMS over a 10-step horizon, against 169 V for the held vector), and over a DSOGI,
  which has a filter state and gains to tune and is exact only asymptotically;
- with fewer samples (``min_fit`` to ``W - 1``, after an event): the fundamental's two sequences alone,
  fitted to the samples less the harmonics of the last half-period fit carried forward (each rotating at
  its order); on a grid without distortion this is exact from the second sample after the event;
- with fewer than ``min_fit`` samples (the event step): the **held vector** (``v+ = v(t)`` less the carried
  harmonics, ``v- = 0``; exact for the balanced grid that a clearance returns to).

An event is a measured sample off the one-step prediction of the previous estimate by more than
``predictor.event_tol`` (an onset, a clearance, a change of depth). The threshold sits above what a
healthy grid leaves in one step after a half-period fit (a frequency 0.5 % off: 4e-4 of the phase
amplitude; the fit's drift term takes most of it) and below any fault worth a new fit (a phase falling by
1.5 %). Within a half period of an event the threshold is ``predictor.event_tol_refit``: the harmonics
carried over it are off when the fault scaled them (a phase-C loss with 3 % of 5th and 2 % of 7th
harmonic: 1.0-1.5 % per step), and a tighter test would restart the fit every few steps and never reach
the half-period fit that resolves them. It is tested once a fit exists, and on a grid with modelled
harmonics only after the first half-period fit (before it the unmodelled harmonics would trigger it).
The held vector of :func:`held_sequences` is the prediction of a controller that knows no unbalance.

A prediction is a vector ``s = [tau_l, v_+1 (2), v_-1 (2), v_+n1 (2), v_-n1 (2), ...]`` (N m, then V) of
:func:`n_sequences` entries, the load torque held; :func:`predict` extrapolates it (numpy, (n, 3)
``[tau_l, v_a, v_b]`` per step), and :func:`predicted_step` is the one formula behind it, also for CasADi
expressions (the RTI step takes ``s`` as its causal input).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ocp.model.frames import rotate, rotation
from ocp.model.params import Config, ConfigError, DriveParams
from ocp.model.scenarios import Profile, grid_history

__all__ = ["SequenceEstimator", "held_sequences", "n_sequences", "predict", "predicted_step", "prediction_errors",
           "sequence_estimates", "sequence_orders", "synchronised"]


def sequence_orders(cfg: Config) -> tuple[int, ...]:
    """Signed orders of the estimated sequences: ``(1, -1, n1, -n1, n2, -n2, ...)``."""
    return (1, -1, *[o for n in cfg.predictor.harmonic_orders() for o in (n, -n)])


def n_sequences(cfg: Config) -> int:
    """Entries of an estimate ``s``: the load torque, two per sequence and two of the positive sequence's drift."""
    return 3 + 2 * len(sequence_orders(cfg))


def predicted_step(s: Any, k: Any, cfg: Config) -> tuple[Any, Any, Any]:
    """``(tau_l, v_a, v_b)`` ``k`` steps after the estimate ``s`` (:func:`n_sequences`,): each sequence rotated
    by its order, plus the positive sequence's drift ``c`` as ``k R(theta k) J c``.

    ``s`` may hold floats, numpy arrays or CasADi expressions; ``k`` is a number of steps (int or array).
    """
    k = np.asarray(k, dtype=float) if np.ndim(k) else float(k)
    ang = cfg.drive.w_grid * cfg.drive.h * k
    orders = sequence_orders(cfg)
    a: Any = 0.0
    b: Any = 0.0
    for i, o in enumerate(orders):
        ra, rb = rotate(s[1 + 2 * i], s[2 + 2 * i], o * ang)
        a, b = a + ra, b + rb
    ca_, cb = rotate(s[1 + 2 * len(orders)], s[2 + 2 * len(orders)], ang)
    return s[0], a - k * cb, b + k * ca_


def predict(s: np.ndarray, n: int, cfg: Config) -> np.ndarray:
    """(n, 3) predicted ``[tau_l, v_a, v_b]`` on steps ``t .. t+n-1`` from the estimate ``s`` of step ``t``."""
    tau, a, b = predicted_step(np.asarray(s, dtype=float), np.arange(n), cfg)
    return np.column_stack([np.full(n, tau), a, b])


def held_sequences(d: np.ndarray, cfg: Config) -> np.ndarray:
    """The held-vector estimate (..., :func:`n_sequences`) of measurements ``d = [tau_l, v_a, v_b]`` (..., 3):
    ``v+ = v``, every other sequence 0."""
    d = np.asarray(d, dtype=float)
    s = np.zeros(d.shape[:-1] + (n_sequences(cfg),))
    s[..., :3] = d
    return s


def _delay_rows(orders: tuple[int, ...], delays: np.ndarray, theta: float) -> np.ndarray:
    """(2 m, 2 len(orders)) the map from the sequences at step ``t`` to the samples ``v(t - j)``, ``j`` in
    ``delays`` (m,)."""
    return np.block([[rotation(-o * theta * j) for o in orders] for j in delays]) if orders else \
        np.zeros((2 * delays.size, 0))


def _block_rotation(orders: tuple[int, ...], theta: float) -> np.ndarray:
    """(2 n, 2 n) block-diagonal ``R(o theta)`` for each order ``o`` of ``orders`` (n,)."""
    out = np.zeros((2 * len(orders), 2 * len(orders)))
    for i, o in enumerate(orders):
        out[2 * i:2 * i + 2, 2 * i:2 * i + 2] = rotation(o * theta)
    return out


class SequenceEstimator:
    """The causal estimate of the grid voltage's sequences, one measurement at a time.

    Parameters
    ----------
    cfg : the drive (``f_grid``, ``h``, ``V_g``) and ``cfg.predictor`` (harmonics, event threshold, ``min_fit``)

    Call :meth:`update` with each measured ``d_t`` (3,) in turn; it returns the estimate ``s_t``
    (:func:`n_sequences`,). ``since_event`` counts the samples since the last event (the first sample counts as
    one).
    """

    def __init__(self, cfg: Config):
        p, pp = cfg.drive, cfg.predictor
        self.cfg = cfg
        self.orders = sequence_orders(cfg)
        self.window = max(2, p.steps_per_period // 2)
        self.theta = p.w_grid * p.h
        amp = np.sqrt(2.0 / 3.0) * p.V_g
        self.tol, self.tol_refit = pp.event_tol * amp, pp.event_tol_refit * amp
        self.min_fit = min(pp.min_fit, self.window)
        delays = np.arange(self.window)
        # the drift c of the positive sequence (a grid off the nominal frequency by d rad per step: c = d v+):
        # v(t - j) holds -j R(-theta j) J c
        drift = -delays.repeat(2)[:, None] * _delay_rows((1,), delays, self.theta) @ np.array([[0.0, -1.0],
                                                                                                [1.0, 0.0]])
        full = np.hstack([_delay_rows(self.orders, delays, self.theta), drift])
        if np.linalg.matrix_rank(full) < full.shape[1]:
            raise ConfigError(f"predictor.harmonics = {pp.harmonics!r} is invalid: over a half period of "
                              f"{self.window} steps its sequences are not distinguishable (an order aliases "
                              "another at this sampling rate)")
        self._joint = np.linalg.pinv(full)
        harm = self.orders[2:]
        # per number of samples m: the fundamental's fit, and the carried harmonics' share of the samples
        self._fit = {m: np.linalg.pinv(_delay_rows((1, -1), np.arange(m), self.theta))
                     for m in range(self.min_fit, self.window)}
        self._harm_rows = {m: _delay_rows(harm, np.arange(m), self.theta) for m in range(1, self.window)}
        self._harm_step = _block_rotation(harm, self.theta)  # the carried harmonics one step on
        self._harm = np.zeros(2 * len(harm))  # the harmonics' sequences at the newest sample
        self._tested = not harm  # event tests wait for the first half-period fit where harmonics are modelled
        # the one-step prediction of an estimate as a matrix (the event test runs every step)
        self._one = np.column_stack([np.array(predicted_step(e, 1, cfg)[1:]) for e in np.eye(n_sequences(cfg))])
        self._buf = np.zeros((self.window, 2))  # the newest samples, newest first
        self._last = np.zeros(n_sequences(cfg))
        self.since_event = 0

    def update(self, d_t: np.ndarray) -> np.ndarray:
        """The estimate ``[tau_l, v_+1, v_-1, ...]`` (:func:`n_sequences`,) after the measurement ``d_t`` (3,)."""
        d_t = np.asarray(d_t, dtype=float)
        v = d_t[1:3]
        self._harm = self._harm_step @ self._harm
        if self._tested and self.since_event >= self.min_fit:  # the last estimate was a fit: does v follow it?
            tol = self.tol if self.since_event >= self.window else self.tol_refit
            if np.linalg.norm(v - self._one @ self._last) > tol:
                self.since_event = 0
        self._buf[1:] = self._buf[:-1]
        self._buf[0] = v
        self.since_event += 1
        m = min(self.since_event, self.window)
        samples = self._buf[:m].ravel()
        if m == self.window:
            seq = self._joint @ samples
            self._harm = seq[4:-2].copy()
            self._tested = True
        else:  # after an event: the fundamental, no drift
            rest = samples - self._harm_rows[m] @ self._harm if self._harm.size else samples
            fund = self._fit[m] @ rest if m >= self.min_fit else np.array([rest[0], rest[1], 0.0, 0.0])
            seq = np.concatenate([fund, self._harm, np.zeros(2)])
        # anchored at the newest sample: what the fit leaves of it goes to the positive sequence, so that the
        # prediction starts at the measurement
        seq[:2] += v - seq[:-2].reshape(-1, 2).sum(axis=0)
        self._last = np.concatenate([d_t[:1], seq])
        return self._last.copy()


def synchronised(cfg: Config, profile: Profile, plant: DriveParams) -> SequenceEstimator:
    """An estimator that has seen the half period of grid voltage before ``profile`` starts, on the ``plant``'s
    grid (a drive synchronises to the grid before it enables its controller; started cold on a distorted grid,
    the fundamental-only fits of the first half period are off by about the distortion)."""
    est = SequenceEstimator(cfg)
    for row in grid_history(profile, plant, est.window):
        est.update(row)
    return est


def sequence_estimates(d: np.ndarray, cfg: Config) -> np.ndarray:
    """(T, :func:`n_sequences`) the causal estimate of every step of a disturbance ``d`` (T, 3) (row t uses rows
    0..t only)."""
    est = SequenceEstimator(cfg)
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
    for name, est in (("held", held_sequences(d, cfg)), ("sequences", sequence_estimates(d, cfg))):
        e = est[:starts, :, None]
        _, a, b = predicted_step([e[:, i] for i in range(est.shape[1])], k, cfg)
        out[name] = np.sqrt(np.mean((a - true[:, 0]) ** 2 + (b - true[:, 1]) ** 2, axis=1))
    return out
