"""The claims the report checks: a table of claim definitions, evaluated once on the evidence of a run.

The evidence (:class:`Evidence`) is computed once from the suite's records and
the kept trajectories of the test profile: window metrics, spectra, the
residual between the faults, the modulation at the onset. Each claim
(:class:`ClaimDef`) names the evidence it needs and reads it; a claim whose
evidence is missing from the run is "not measured". Adding a claim is one
:class:`ClaimDef` in :data:`CLAIMS` (and, if it needs a figure that is not
there yet, one field of :class:`Evidence`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ocp.model.metrics import trajectory_metrics
from ocp.model.params import Config
from ocp.model.scenarios import Profile

from compare.run import controllers as registry
from compare.run.controllers import realtime_nmpc
from compare.run.metrics import current_spectrum, modulation_norm, residual, scenario_metrics, slice_trajectory
from compare.run.scenarios import REALTIME_SCENARIO

from . import never_worse
from .gaps import bound_check

__all__ = ["paper_controller", "classical", "Claim", "ClaimDef", "Evidence",
           "gap_closed", "gather", "CLAIMS", "check"]

def paper_controller() -> str | None:
    """The controller the paper's claims are about: the registered plug-in of the paper (None without one)."""
    c = registry.one(kind="plug-in", paper=True)
    return c.name if c else None


def classical() -> list[str]:
    """The classical baselines whose share of the gap to the bound is set against rPB's: the registered
    cascades other than the reference, in registry order."""
    return [c.name for c in registry.select(kind="cascade")]

Trajs = dict[str, dict[str, np.ndarray]]
Metrics = dict[str, float]


@dataclass(frozen=True)
class Claim:
    """One claim, what was measured here, and whether it holds."""

    claim: str
    measured: str
    verdict: str


@dataclass(frozen=True)
class Evidence:
    """Everything the claims read, computed once; a field is None where the run lacks its inputs.

    Attributes
    ----------
    cfg, profile : the configuration and the test profile (two faults)
    records : the suite's records
    base_f1, base_f2, rpb_f1, rpb_f2 : metrics of the base controller and of rPB on each fault of the
        test profile with its recovery, up to the next event
    rpb_full : rPB's metrics on the whole test profile, with the current peaks of
        :func:`compare.run.metrics.scenario_metrics`
    between : :func:`compare.run.metrics.residual` of rPB against the base up to the second fault
    spectrum_base, spectrum_rpb : :func:`compare.run.metrics.current_spectrum` over the first fault
    onset_mg : max abs(m_g) of rPB and of the base in the first two grid periods of fault 1, the base's
        mean there and in the grid period before
    realtime : the :func:`realtime_nmpc` (``controller``), its per-step time (``p95``, ``median``, s;
        ``path`` it was measured on) and quality (``v_dc_min``, ``time_above_i_max``) and rPB's
        ``rpb_v_dc_min`` on :data:`REALTIME_SCENARIO`, from the records
    gap : :func:`gap_closed` on the test profile (or, where the bound lacks it, on ``test_first``)
    bounds : :func:`compare.report.gaps.bound_check` of the records, where the run has OCP bounds
    never_worse : :func:`compare.report.never_worse.summary` of the run (every rPB controller against the base on
        every scenario both ran); None when no rPB controller ran
    """

    cfg: Config
    profile: Profile
    records: list[dict[str, Any]]
    base_f1: Metrics | None = None
    base_f2: Metrics | None = None
    rpb_f1: Metrics | None = None
    rpb_f2: Metrics | None = None
    rpb_full: Metrics | None = None
    between: Metrics | None = None
    spectrum_base: Metrics | None = None
    spectrum_rpb: Metrics | None = None
    onset_mg: tuple[float, float, float, float] | None = None
    realtime: dict[str, Any] | None = None
    gap: dict[str, Any] | None = None
    bounds: dict[str, Any] | None = None
    never_worse: dict[str, dict[str, Any]] | None = None


def gap_closed(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Share of the gap between the base controller and the OCP bound that each controller closes.

    On the scenario ``test`` where the bound has a record there, else ``test_first``; per controller
    of :func:`classical` and the :func:`paper_controller` that has a record on it:
    ``(J_base - J) / (J_base - J_bound)`` of the cost and ``(v - v_base) / (v_bound - v_base)`` of the
    v_dc minimum (1: as good as the bound).

    Returns
    -------
    ``{"scenario": name, "paper": paper controller, "cost": {controller: share},
    "v_dc_min": {controller: share}}``, or None without a base and a bound record on either scenario.
    """
    base, bound = registry.reference().name, registry.bound().name
    for scenario in ("test", "test_first"):
        m = {r["controller"]: r["metrics"] for r in records
             if r["scenario"] == scenario and "cost" in r.get("metrics", {})}
        if base in m and bound in m:
            break
    else:
        return None
    paper = paper_controller()
    out: dict[str, Any] = {"scenario": scenario, "paper": paper, "cost": {}, "v_dc_min": {}}
    for name in (*classical(), *([paper] if paper else [])):
        if name in m:
            for key, sign in (("cost", -1.0), ("v_dc_min", 1.0)):
                gap = m[bound][key] - m[base][key]
                out[key][name] = (m[name][key] - m[base][key]) / gap if gap * sign > 0 else float("nan")
    return out


def _gap_text(ev: Evidence) -> str:
    g = ev.gap

    def row(key: str) -> str:
        return ", ".join(f"{name} {100 * v:.1f} %" for name, v in g[key].items())

    return f"`{g['scenario']}`; cost: {row('cost')}; v_dc min: {row('v_dc_min')}"


def _classical_short(ev: Evidence) -> bool:
    """rPB closes more of the gap than every classical baseline, in cost and in v_dc min."""
    g = ev.gap
    return all(g[k].get(g["paper"], -np.inf) > max((v for n, v in g[k].items() if n != g["paper"]),
                                                    default=-np.inf) for k in ("cost", "v_dc_min"))


def gather(records: list[dict[str, Any]], trajs: Trajs, cfg: Config, profile: Profile) -> Evidence:
    """The :class:`Evidence` of a run; ``trajs`` are the test profile's trajectories by controller."""
    check = bound_check(records)
    ev = Evidence(cfg, profile, records, realtime=_realtime(records, cfg), gap=gap_closed(records),
                  bounds=check if check["n"] else None, never_worse=never_worse.summary(records) or None)
    base, rpb = trajs.get(registry.reference().name), trajs.get(paper_controller())
    f1, f2 = profile.faults[0], profile.faults[1]
    win1, win2 = (f1.start, f2.start), (f2.start, profile.steps)

    def on(tr: dict[str, np.ndarray], win: tuple[int, int]) -> Metrics:
        return trajectory_metrics(slice_trajectory(tr, *win), cfg)

    if base is not None:
        ev = dataclasses.replace(ev, base_f1=on(base, win1), base_f2=on(base, win2),
                                 spectrum_base=current_spectrum(base, cfg, f1.start, f1.end))
    if rpb is not None:
        ev = dataclasses.replace(ev, rpb_f1=on(rpb, win1), rpb_f2=on(rpb, win2),
                                 rpb_full={**trajectory_metrics(rpb, cfg), **scenario_metrics(rpb, cfg, None)},
                                 spectrum_rpb=current_spectrum(rpb, cfg, f1.start, f1.end))
    if base is not None and rpb is not None:
        per = cfg.drive.steps_per_period
        onset, pre = slice(f1.start, f1.start + 2 * per), slice(f1.start - per, f1.start)
        mb, mr = modulation_norm(base), modulation_norm(rpb)
        ev = dataclasses.replace(
            ev, between=residual(slice_trajectory(rpb, 0, f2.start), slice_trajectory(base, 0, f2.start), cfg,
                                 f1.end),
            onset_mg=(float(mr[onset].max()), float(mb[onset].max()), float(mb[onset].mean()),
                      float(mb[pre].mean())))
    return ev


def _sanity(records: list[dict[str, Any]], name: str, cfg: Config) -> dict[str, Any]:
    """Where ``name`` is not sane in this run: failed runs, online-solve failures (fallback steps), and
    scenarios where its v_dc min is below the lower of the reference's and the band's lower edge."""
    base = {r["scenario"]: r["metrics"] for r in records
            if r["controller"] == registry.reference().name and "metrics" in r}
    runs = [r for r in records if r["controller"] == name]
    low = [r["scenario"] for r in runs if "metrics" in r and r["scenario"] in base
           and r["metrics"]["v_dc_min"] < min(base[r["scenario"]]["v_dc_min"], cfg.drive.v_min) - 1e-6]
    return {"runs": len(runs), "failed": [r["scenario"] for r in runs if "error" in r],
            "fallback_steps": int(sum(r["metrics"].get("solver_failures", 0) for r in runs if "metrics" in r)),
            "below_base_or_band": low}


#: the real-time NMPC's step-time series the claims read, in order of preference: (metric prefix, path)
_TIMED_PATHS = (("step_time_c_program", "generated C program, no Python"),
                ("step_time_c", "generated C in the suite, through ctypes"), ("step_time", "Python"))


def _realtime(records: list[dict[str, Any]], cfg: Config) -> dict[str, Any] | None:
    """The :func:`realtime_nmpc`'s per-step time and quality and rPB's v_dc min on :data:`REALTIME_SCENARIO`,
    and its sanity over every scenario of the run (:func:`_sanity`), or None.

    The NMPC's times are the first of :data:`_TIMED_PATHS` its record has: the C timing program (the loop in
    C without Python, timed once per run on this scenario; not the in-suite ctypes timing, which the other
    worker makes noisy), else the in-suite generated C, else its Python path.
    """
    found = {r["controller"]: r["metrics"] for r in records
             if r.get("scenario") == REALTIME_SCENARIO and "metrics" in r}
    name = realtime_nmpc()
    nmpc, rpb = found.get(name), found.get(paper_controller())
    if nmpc is None or rpb is None:
        return None
    key = next((k for k, _ in _TIMED_PATHS if f"{k}_p95" in nmpc), None)
    if key is None:
        return None
    sane = _sanity(records, name, cfg)
    return {"controller": name, "p95": nmpc[f"{key}_p95"], "median": nmpc[f"{key}_median"], "v_dc_min": nmpc["v_dc_min"],
            "time_above_i_max": nmpc["time_above_i_max"], "rpb_v_dc_min": rpb["v_dc_min"],
            "path": dict(_TIMED_PATHS)[key], "sanity": sane,
            "sane": not (sane["failed"] or sane["fallback_steps"] or sane["below_base_or_band"])}


def _rt_text(ev: Evidence) -> str:
    rt, h = ev.realtime, ev.cfg.drive.h
    sn = rt["sanity"]
    meets = "meets" if rt["p95"] < h else "does not meet"
    return (f"an NMPC {meets} the {1e6 * h:.0f} us period on this machine: p95 {1e6 * rt['p95']:.0f} us, "
            f"v_dc min {rt['v_dc_min']:.1f} V ({rt['controller']}, {rt['path']}, {REALTIME_SCENARIO}; median "
            f"{1e6 * rt['median']:.0f} us, {1e3 * rt['time_above_i_max']:.1f} ms above i_max; rPB v_dc min "
            f"{rt['rpb_v_dc_min']:.1f} V); over the {sn['runs']} scenarios of the run it "
            + ("stays sane" if rt["sane"] else
               f"is not sane: {len(sn['failed'])} failed or diverged runs, {sn['fallback_steps']} fallback steps, "
               f"{len(sn['below_base_or_band'])} scenarios with v_dc min below the base's and the band's edge"))


@dataclass(frozen=True)
class ClaimDef:
    """A claim: its text, the :class:`Evidence` fields it needs, what it reports and when it holds."""

    claim: str
    needs: tuple[str, ...]
    measured: Callable[[Evidence], str]
    holds: Callable[[Evidence], bool]


def _ratios(ev: Evidence, freqs: tuple[int, ...], axes: str) -> dict[str, float]:
    """rPB over base spectral peaks, ``{"alpha 150": ratio, ...}``."""
    sb, sr = ev.spectrum_base, ev.spectrum_rpb
    name = {"a": "alpha", "b": "beta"}
    return {f"{name[ax]} {f}": sr[f"i_{ax}_peak_{f}"] / sb[f"i_{ax}_peak_{f}"] for ax in axes for f in freqs}


def _f2_duration(ev: Evidence) -> float:
    f2 = ev.profile.faults[1]
    return (f2.end - f2.start) * ev.cfg.drive.h


def _period(ev: Evidence) -> float:
    return ev.cfg.drive.steps_per_period * ev.cfg.drive.h


#: the claims of paper Section 4, in the order of the paper
CLAIMS: tuple[ClaimDef, ...] = (
    ClaimDef("with rPB, v_dc never goes below 0.975 v_ref (test profile)", ("rpb_full",),
             lambda ev: f"rPB v_dc min {ev.rpb_full['v_dc_min']:.1f} V (bound {ev.cfg.drive.v_min:.0f} V)",
             lambda ev: ev.rpb_full["v_dc_min"] >= ev.cfg.drive.v_min),
    ClaimDef("without rPB, v_dc goes below 4800 V in the first fault", ("base_f1",),
             lambda ev: f"base v_dc min {ev.base_f1['v_dc_min']:.1f} V; "
                        f"{1e3 * ev.base_f1['time_below_v_low']:.0f} ms below {ev.cfg.drive.v_low:.0f} V",
             lambda ev: ev.base_f1["time_below_v_low"] > 0),
    ClaimDef("without rPB, the band is violated for more than 300 ms in the first fault", ("base_f1",),
             lambda ev: f"base longest violation {1e3 * ev.base_f1['longest_violation']:.0f} ms, "
                        f"{1e3 * ev.base_f1['time_outside_band']:.0f} ms in all",
             lambda ev: ev.base_f1["longest_violation"] > 0.3),
    ClaimDef("in the second fault the base controller mostly keeps v_dc within the band", ("base_f2",),
             lambda ev: f"base outside band {1e3 * ev.base_f2['time_outside_band']:.0f} ms of a "
                        f"{1e3 * _f2_duration(ev):.0f} ms fault; v_dc min {ev.base_f2['v_dc_min']:.1f} V",
             lambda ev: ev.base_f2["time_outside_band"] < 0.5 * _f2_duration(ev)),
    ClaimDef("in the second fault rPB keeps v_dc closer to its nominal value than the base", ("rpb_f2", "base_f2"),
             lambda ev: f"v_dc min: rPB {ev.rpb_f2['v_dc_min']:.1f} V, base {ev.base_f2['v_dc_min']:.1f} V",
             lambda ev: ev.rpb_f2["v_dc_min"] > ev.base_f2["v_dc_min"]),
    ClaimDef("between the faults the trajectories with and without rPB converge to the same one", ("between",),
             lambda ev: f"last period before fault 2: max dv_dc {ev.between['residual_v_dc']:.3g} V, "
                        f"max d i_g {ev.between['residual_i_g']:.3g} A (peak dv_dc after fault 1 "
                        f"{ev.between['residual_v_dc_peak']:.3g} V)",
             lambda ev: ev.between["residual_v_dc"] < 1e-3 * ev.cfg.drive.v_ref
             and ev.between["residual_i_g"] < 1e-3 * ev.cfg.drive.i_max),
    ClaimDef("with rPB, |i_g| exceeds i_max only in brief, minor peaks (here: none longer than a grid period, "
             "none above 1.05 i_max)", ("rpb_full",),
             lambda ev: f"rPB max abs(i_g) {ev.rpb_full['i_g_max']:.0f} A "
                        f"({ev.rpb_full['i_g_max'] / ev.cfg.drive.i_max:.3f} i_max), "
                        f"{1e3 * ev.rpb_full['time_above_i_max']:.1f} ms above in all, longest "
                        f"{1e3 * ev.rpb_full['longest_above_i_max']:.1f} ms",
             lambda ev: ev.rpb_full["longest_above_i_max"] <= _period(ev)
             and ev.rpb_full["i_g_max"] <= 1.05 * ev.cfg.drive.i_max),
    ClaimDef("the 150 Hz and 250 Hz harmonics are similar with and without rPB (here: ratio within 0.67..1.5)",
             ("spectrum_base", "spectrum_rpb"),
             lambda ev: "rPB/base: " + ", ".join(f"{k} Hz {v:.2f}" for k, v in _ratios(ev, (150, 250), "ab").items()),
             lambda ev: all(0.67 <= v <= 1.5 for v in _ratios(ev, (150, 250), "ab").values())),
    ClaimDef("with rPB, peaks appear at 550 Hz and 650 Hz in i_g beta, well below the 50 Hz peak "
             "(here: above the base's, below 10 % of 50 Hz)", ("spectrum_base", "spectrum_rpb"),
             lambda ev: "; ".join(f"beta {f} Hz: rPB {ev.spectrum_rpb[f'i_b_peak_{f}']:.1f} A, "
                                  f"base {ev.spectrum_base[f'i_b_peak_{f}']:.1f} A" for f in (550, 650))
             + f"; rPB beta 50 Hz {ev.spectrum_rpb['i_b_peak_50']:.0f} A",
             lambda ev: all(v > 1.0 for v in _ratios(ev, (550, 650), "b").values())
             and all(ev.spectrum_rpb[f"i_b_peak_{f}"] < 0.1 * ev.spectrum_rpb["i_b_peak_50"] for f in (550, 650))),
    ClaimDef("the speed drops by at most about 0.1 %, the same with and without rPB "
             "(here: <= 0.15 %, differing by <= 10 %)", ("base_f1", "rpb_f1"),
             lambda ev: f"base {ev.base_f1['speed_drop_pct']:.4f} %, rPB {ev.rpb_f1['speed_drop_pct']:.4f} %",
             lambda ev: max(ev.base_f1["speed_drop_pct"], ev.rpb_f1["speed_drop_pct"]) <= 0.15
             and abs(ev.base_f1["speed_drop_pct"] - ev.rpb_f1["speed_drop_pct"]) <= 0.1 * ev.base_f1["speed_drop_pct"]),
    ClaimDef("at the fault onset |m_g| reaches its limit with rPB, while the base's decreases "
             "(here: first two grid periods of fault 1; the base's mean there below its mean in the period before)",
             ("onset_mg",),
             lambda ev: f"max abs(m_g): rPB {ev.onset_mg[0]:.4f}, base {ev.onset_mg[1]:.4f} "
                        f"(limit {ev.cfg.drive.m_max:.4f}); base mean {ev.onset_mg[2]:.4f} vs "
                        f"{ev.onset_mg[3]:.4f} before",
             lambda ev: ev.onset_mg[0] >= (1 - 1e-6) * ev.cfg.drive.m_max and ev.onset_mg[1] < ev.cfg.drive.m_max
             and ev.onset_mg[2] < ev.onset_mg[3]),
    ClaimDef("MPC is computationally impractical for this drive (the paper's argument for rPB; here: no NMPC "
             "has a p95 per-step time below h on the first fault of the test profile while keeping v_dc min at "
             "least as high as rPB and staying sane on every scenario of the run: no failed or diverged run, no "
             "fallback step, v_dc min never below the lower of the base's and the band's edge)", ("realtime",), _rt_text,
             lambda ev: not (ev.realtime["p95"] < ev.cfg.drive.h and ev.realtime["sane"]
                             and ev.realtime["v_dc_min"] >= ev.realtime["rpb_v_dc_min"])),
    # not a claim of the paper: the question a drive engineer asks first (issue 15)
    ClaimDef("a fault-tuned PI cascade (with load-power feedforward) closes less of the gap between the base "
             "controller and the OCP bound than rPB (share closed, as cost and as v_dc min)", ("gap",),
             _gap_text, _classical_short),
    ClaimDef("the OCP bound is at or below every controller on every scenario (a check of this framework, not "
             "a paper claim)", ("bounds",),
             lambda ev: f"{ev.bounds['n']} scenarios with a bound; {len(ev.bounds['resolved'])} re-solved from a "
                        f"controller's run that beat the first solve; a controller still below it on "
                        f"{len({b[0] for b in ev.bounds['beaten']})}"
                        + (f" ({', '.join(sorted({b[0] for b in ev.bounds['beaten']}))})" if ev.bounds["beaten"] else ""),
             lambda ev: not ev.bounds["beaten"]),
)


def _worse_text(s: dict[str, Any]) -> str:
    ref = s.get("against", "the base controller")
    if not s["worse_on"]:
        return f"never worse than {ref} on {s['n']} scenarios"
    worst = [f"{key} {w.value * scale:+.4g}{unit} on {w.scenario}" for key, _, _, scale, _ in never_worse.METRICS
             for w in [s["worst"].get(key)] if w is not None and w.worse
             for unit in [{"v_dc_min": " V", "i_g_max": " A", "cost": ""}.get(key, " ms")]]
    return f"worse than {ref} on {len(s['worse_on'])} of {s['n']} scenarios; worst " + ", ".join(worst)


def _never_worse_text(ev: Evidence) -> str:
    return "; ".join(f"{c}: " + _worse_text(s) + (f"; {_worse_text(s['own'])}" if s.get("own") else "")
                     for c, s in ev.never_worse.items())


#: what a plug-in sold as safe must show (issue 16), beside the paper's claims
CLAIMS = CLAIMS + (
    ClaimDef("the plug-in never makes the drive worse than the base controller alone, nor than the cascade it is "
             "added to (every scenario of the run: v_dc min, time outside the band, max abs(i_g), time above "
             "i_max, cost; the 'never worse' table)", ("never_worse",), _never_worse_text,
             lambda ev: not any(s["worse_on"] or (s.get("own") or {}).get("worse_on")
                                for s in ev.never_worse.values())),
)


def _verdict(ok: bool | None) -> str:
    return "not measured" if ok is None else ("holds" if ok else "does not hold")


def check(ev: Evidence, claims: tuple[ClaimDef, ...] = CLAIMS) -> list[Claim]:
    """Each claim's measurement and verdict ("not measured" where its evidence is missing)."""
    out = []
    for c in claims:
        have = all(getattr(ev, f) is not None for f in c.needs)
        out.append(Claim(c.claim, c.measured(ev) if have else "-", _verdict(bool(c.holds(ev)) if have else None)))
    return out
