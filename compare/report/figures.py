"""Figures of the compare report: the paper's Section 4 and appendix, and the suite's own.

Every function takes trajectories keyed by controller name (the dicts of
:func:`ocp.model.closed_loop.simulate`), writes one PNG and returns its path.
Time axes are in seconds from the start of the scenario.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ocp.model.closed_loop import SIGNALS, STATES, i_g_norm  # noqa: E402
from ocp.runtime.atomic import atomic_write  # noqa: E402
from ocp.model.params import Config  # noqa: E402

from compare.run import controllers as registry  # noqa: E402
from compare.run.metrics import PEAKS_HZ, amplitude_spectrum, modulation_norm  # noqa: E402

__all__ = ["fig_vdc", "fig_ig", "fig_spectra", "fig_modulation", "fig_full_state", "fig_bound_traces",
           "fig_cost_distribution", "fig_bound_gap"]

Trajs = dict[str, dict[str, np.ndarray]]


def _style(name: str) -> dict:
    """Line style of a registered controller (its label as the legend); an unknown name gets its name."""
    c = registry.REGISTRY.get(name)
    return c.plot_style if c is not None else {"label": name}


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)
    return Path(path)


def _time(n: int, cfg: Config) -> np.ndarray:
    return np.arange(n) * cfg.drive.h


def fig_vdc(trajs: Trajs, cfg: Config, path: Path) -> Path:
    """``v_dc`` of each controller with the band and the ``drive.v_low`` line (paper Fig. 'vdc_profile')."""
    p = cfg.drive
    fig, ax = plt.subplots(figsize=(10, 3.6))
    for name, tr in trajs.items():
        ax.plot(_time(len(tr["eta"]), cfg), tr["eta"][:, 1], lw=0.9, **_style(name))
    ax.axhspan(p.v_min, p.v_max, color="g", alpha=0.12, label="band")
    ax.axhline(p.v_low, color="r", ls=":", lw=0.8, label=f"{p.v_low:.0f} V")
    ax.set(xlabel="t [s]", ylabel="v_dc [V]")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def fig_ig(trajs: Trajs, cfg: Config, path: Path) -> Path:
    """``|i_g|`` with ``i_max`` (paper Fig. 'ig_profile'): the base controller faint, the others on top."""
    ref = registry.reference().name
    fig, ax = plt.subplots(figsize=(10, 3.6))
    for name, tr in sorted(trajs.items(), key=lambda kv: kv[0] != ref):
        eta = tr["eta"]
        faint = name == ref and len(trajs) > 1
        ax.plot(_time(len(eta), cfg), i_g_norm(eta), lw=0.7, alpha=0.45 if faint else 1.0,
                **_style(name))
    ax.axhline(cfg.drive.i_max, color="r", ls="--", lw=0.8, label="i_max")
    ax.set(xlabel="t [s]", ylabel="|i_g| [A]")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def fig_spectra(trajs: Trajs, cfg: Config, fault: tuple[int, int], path: Path, f_top: float = 1000.0) -> Path:
    """Amplitude spectra of ``i_g`` alpha and beta during the fault (paper Fig. 'alpha-beta spectra').

    The window is the largest whole number of grid periods from the fault
    onset, as in :func:`compare.run.metrics.harmonic_content`.
    """
    p = cfg.drive
    per = p.steps_per_period
    start, end = fault
    n = ((end - start) // per) * per
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for ax, k, lab in zip(axes, (2, 3), ("alpha", "beta")):
        for name, tr in trajs.items():
            f, a = amplitude_spectrum(tr["eta"][start + 1:start + 1 + n, k], p.h)
            keep = (f > 0) & (f <= f_top)
            ax.semilogy(f[keep], a[keep], lw=0.9, **_style(name))
        for fp in PEAKS_HZ:
            ax.axvline(fp, color="0.6", ls=":", lw=0.7)
        ax.set(xlabel="f [Hz]", title=f"i_g {lab}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("amplitude [A]")
    axes[0].legend(fontsize=8)
    return _save(fig, path)


def fig_modulation(trajs: Trajs, cfg: Config, fault: tuple[int, int], path: Path) -> Path:
    """``|m_g|`` with its limit around the onset and around the end of the fault (paper Fig. 'mg')."""
    p = cfg.drive
    per = p.steps_per_period
    start, end = fault
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, (a, b), title in zip(axes, ((start - per // 2, start + 3 * per), (end - per, end + 2 * per)),
                                 ("fault onset", "fault end")):
        for name, tr in trajs.items():
            m = modulation_norm(tr)
            b_ = min(b, len(m))
            ax.plot(np.arange(a, b_) * p.h, m[a:b_], lw=0.9, **_style(name))
        ax.axhline(p.m_max, color="r", ls="--", lw=0.8, label="limit")
        ax.axvline((start if title == "fault onset" else end) * p.h, color="0.5", ls=":", lw=0.8)
        ax.set(xlabel="t [s]", title=title)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("|m_g|")
    axes[0].legend(fontsize=8)
    return _save(fig, path)


def fig_full_state(trajs: Trajs, cfg: Config, path: Path, t_end: float = 1.5) -> Path:
    """Every state, the motor torque and the modulation vector over ``[0, t_end]`` s (paper appendix)."""
    p = cfg.drive
    n = int(round(t_end / p.h))
    k_tau, k_m = SIGNALS.index("tau_m"), SIGNALS.index("m_a")
    panels = [("w [rad/s]", lambda tr: tr["eta"][1:, 0]), ("tau_m [N m]", lambda tr: tr["signals"][:, k_tau]),
              ("xi_w", lambda tr: tr["eta"][1:, 4]),
              ("m_g alpha", lambda tr: tr["signals"][:, k_m]), ("m_g beta", lambda tr: tr["signals"][:, k_m + 1]),
              ("|m_g|", modulation_norm),
              ("v_dc [V]", lambda tr: tr["eta"][1:, 1]), ("i_dc [A]", lambda tr: tr["eta"][1:, 5])]
    panels += [(f"{STATES[k]}", (lambda k: lambda tr: tr["eta"][1:, k])(k)) for k in (2, 3, 6, 7, 8, 9)]
    fig, axes = plt.subplots(7, 2, figsize=(12, 14), sharex=True)
    for ax, (lab, get) in zip(axes.ravel(), panels):
        for name, tr in trajs.items():
            y = get(tr)[:n]
            ax.plot(_time(len(y), cfg) + p.h, y, lw=0.7, **_style(name))
        ax.set_ylabel(lab, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    return _save(fig, path)


def fig_bound_traces(trajs: Trajs, cfg: Config, path: Path) -> Path:
    """``v_dc`` and ``|i_g|`` of every controller and the OCP bound on the same axes."""
    p = cfg.drive
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for name, tr in trajs.items():
        eta = tr["eta"]
        t = _time(len(eta), cfg)
        axes[0].plot(t, eta[:, 1], lw=0.9, **_style(name))
        axes[1].plot(t, i_g_norm(eta), lw=0.6, **_style(name))
    axes[0].axhspan(p.v_min, p.v_max, color="g", alpha=0.12)
    axes[1].axhline(p.i_max, color="r", ls="--", lw=0.8, label="i_max")
    # fixed ranges, so that one controller's blow-up does not flatten the others
    _clip(axes[0], 0.9 * p.v_ref, 1.06 * p.v_ref, "v_dc [V]")
    _clip(axes[1], 0.0, 1.5 * p.i_max, "|i_g| [A]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def _clip(ax: plt.Axes, lo: float, hi: float, label: str) -> None:
    """Fix the y range to ``[lo, hi]`` and say so in the label when a line leaves it."""
    data_lo, data_hi = ax.dataLim.y0, ax.dataLim.y1
    ax.set_ylim(lo, hi)
    ax.set_ylabel(label + (" (clipped)" if data_lo < lo or data_hi > hi else ""))


def fig_cost_distribution(costs: dict[str, np.ndarray], path: Path, floor: float = 1e-6) -> Path:
    """Box plot of the cost per controller over a set of faults (log axis, floored at ``floor``)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    names = list(costs)
    data = [np.maximum(v[np.isfinite(v)], floor) for v in (np.asarray(costs[k], dtype=float) for k in names)]
    ax.boxplot(data, showfliers=True)
    ax.set_xticks(range(1, len(names) + 1), [f"{k}\n(n={len(costs[k])})" for k in names])
    ax.set_yscale("log")
    ax.set_ylabel(f"cost (loss per step), floored at {floor:g}")
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def fig_bound_gap(gaps: dict[str, dict[str, tuple[float, float]]], family: dict[str, str], path: Path,
                  floor: float = 1e-12) -> Path:
    """Cost of each controller above the OCP bound, per scenario grouped by family: the ratio (top, log
    axis; 1 is the bound) and the difference (bottom, log axis floored at ``floor``)."""
    scen = sorted({s for g in gaps.values() for s in g}, key=lambda s: (list(dict.fromkeys(family.values()))
                                                                        .index(family[s]), s))
    x = {s: i for i, s in enumerate(scen)}
    fig, axes = plt.subplots(2, 1, figsize=(11, 6), sharex=True)
    for name, g in gaps.items():
        style = _style(name)
        xs = [x[s] for s in g]
        axes[0].plot(xs, [v[1] for v in g.values()], ".", ms=4, label=style["label"], color=style.get("color"))
        axes[1].plot(xs, [max(v[0], floor) for v in g.values()], ".", ms=4, color=style.get("color"))
    axes[0].axhline(1.0, color="k", lw=0.8)
    for ax, label in ((axes[0], "cost / OCP bound"), (axes[1], f"cost - OCP bound (floored at {floor:g})")):
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    starts = [i for i, s in enumerate(scen) if i == 0 or family[s] != family[scen[i - 1]]]
    for ax in axes:
        for i in starts[1:]:
            ax.axvline(i - 0.5, color="0.6", lw=0.8)
    axes[1].set_xticks([(a + b - 1) / 2 for a, b in zip(starts, [*starts[1:], len(scen)])],
                       [family[scen[i]] for i in starts], rotation=20, fontsize=8)
    axes[0].legend(fontsize=8, ncol=4)
    return _save(fig, path)
