"""Metrics of a simulated trajectory (the figures of ``afe simulate --json``)."""

from __future__ import annotations

import numpy as np

from .backends import NUMPY
from .closed_loop import SIGNALS, check_envelope, i_g_norm
from .loss import stage_terms
from .params import Config

__all__ = ["longest_run", "trajectory_metrics", "step_time_summary", "STEP_TIME_KEYS", "untimed"]

#: per-step computation-time series a trajectory may carry (:mod:`ocp.control.driver`): the whole step on the
#: path it ran on, the same where that is generated C, the feedback phase alone of a split controller and the
#: whole step in a C program without Python, each summarised by :func:`step_time_summary` under its own name
STEP_TIME_KEYS = ("step_time", "step_time_c", "step_time_feedback", "step_time_c_program")


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in a 1-D bool array."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return 0
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return int((ends - starts).max())


def trajectory_metrics(traj: dict[str, np.ndarray], cfg: Config) -> dict[str, float]:
    """Constraint, speed and cost figures of a trajectory from :func:`ocp.model.closed_loop.simulate`.

    Times are in seconds; ``time_*`` count the states at steps 1..T (``time_below_v_low``: below
    ``drive.v_low``). A trajectory that is non-finite or leaves the physical envelope has no
    metrics: :class:`~ocp.model.closed_loop.DivergedError`.
    """
    check_envelope(cfg, traj["eta"], traj.get("d"), traj.get("u"))
    p = cfg.drive
    eta = traj["eta"][1:]
    v_dc, w = eta[:, 1], eta[:, 0]
    i_norm = i_g_norm(eta)
    outside = (v_dc < p.v_min) | (v_dc > p.v_max)
    nom, bv, bi = stage_terms(v_dc, i_norm, cfg, NUMPY)
    w0 = traj["eta"][0, 0]
    out = {
        "v_dc_min": float(v_dc.min()),
        "v_dc_max": float(v_dc.max()),
        "time_outside_band": float(outside.sum() * p.h),
        "longest_violation": float(longest_run(outside) * p.h),
        "time_below_v_low": float((v_dc < p.v_low).sum() * p.h),
        "i_g_max": float(i_norm.max()),
        "time_above_i_max": float((i_norm > p.i_max).sum() * p.h),
        "speed_drop_pct": float(100.0 * (w0 - w.min()) / w0),
        "loss_nom": float(nom.mean()),
        "loss_v": float(bv.mean()),
        "loss_i": float(bi.mean()),
    }
    out["cost"] = out["loss_nom"] + out["loss_v"] + out["loss_i"]
    if "signals" in traj:
        k = SIGNALS.index("m_norm_raw")
        out["time_m_saturated"] = float((traj["signals"][:, k] > p.m_max).sum() * p.h)
    return out


def untimed(metrics: dict[str, float]) -> dict[str, float]:
    """``metrics`` without the summaries of the step times (:data:`STEP_TIME_KEYS`): what two runs of the same
    code give bit for bit, whatever the machine's load."""
    return {k: v for k, v in metrics.items() if not k.startswith(STEP_TIME_KEYS)}


def step_time_summary(step_time: np.ndarray, h: float, prefix: str = "step_time") -> dict[str, float]:
    """Median, 95th percentile and worst computation time per control step, s, and their ratios to ``h``.

    Keys ``{prefix}_median``, ``_p95``, ``_max``, ``_ratio`` (median / h) and ``_p95_ratio``.
    """
    st = np.asarray(step_time, dtype=float)
    med, p95 = float(np.median(st)), float(np.percentile(st, 95))
    return {f"{prefix}_median": med, f"{prefix}_p95": p95, f"{prefix}_max": float(st.max()),
            f"{prefix}_ratio": med / h, f"{prefix}_p95_ratio": p95 / h}
