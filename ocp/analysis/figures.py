"""Figures of a trajectory: v_dc with its band, |i_g| with i_max, |m_g|, speed."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ocp.runtime.atomic import atomic_write  # noqa: E402
from ocp.model.closed_loop import i_g_norm, m_g_norm  # noqa: E402
from ocp.model.params import Config  # noqa: E402

__all__ = ["plot_trajectories"]


def plot_trajectories(trajs: dict[str, dict[str, np.ndarray]], cfg: Config, path: str | Path,
                      title: str = "") -> Path:
    """Four stacked panels for one or more labelled trajectories; writes a PNG."""
    p = cfg.drive
    fig, ax = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    for label, tr in trajs.items():
        eta = tr["eta"]
        t = np.arange(eta.shape[0]) * p.h
        ax[0].plot(t, eta[:, 1], lw=1, label=label)
        ax[1].plot(t, i_g_norm(eta), lw=0.8, label=label)
        if "signals" in tr:
            ax[2].plot(t[:-1], m_g_norm(tr["signals"]), lw=0.8, label=label)
        ax[3].plot(t, eta[:, 0], lw=1, label=label)
    ax[0].axhspan(p.v_min, p.v_max, color="g", alpha=0.12, label="band")
    ax[0].axhline(p.v_low, color="r", ls=":", lw=0.8, label=f"{p.v_low:.0f} V")
    ax[1].axhline(p.i_max, color="r", ls="--", lw=0.8, label="i_max")
    ax[2].axhline(p.m_max, color="r", ls="--", lw=0.8, label="limit")
    for a, lab in zip(ax, ["v_dc [V]", "|i_g| [A]", "|m_g|", "w [rad/s]"]):
        a.set_ylabel(lab)
        a.grid(alpha=0.3)
    ax[0].legend(loc="lower right", fontsize=8)
    ax[1].legend(loc="lower right", fontsize=8)
    ax[-1].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)
    return Path(path)
