"""The compare report: ``report.md`` with tables and figures, ``metrics.csv``, ``metrics.json``.

The numbers come from the suite's records (one per controller and scenario,
see :mod:`compare.run.suite`); the figures and the "paper claims vs measured"
table from the kept trajectories of the test profile. Every file is written
atomically.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ocp.runtime import codegen
from ocp.runtime.atomic import atomic_write
from ocp.runtime.jsonio import dumps
from ocp.control.grid_predictor import prediction_errors
from ocp.model.params import Config
from ocp.model.scenarios import Profile, disturbance

from . import claims as claim_table
from . import never_worse
from . import rounding
from compare.run import controllers as registry
from . import figures
from .claims import Claim
from .gaps import bound_check, bound_gaps
from compare.run.scenarios import FIRST_FAULT_RECOVERY, family

__all__ = ["metrics_table", "write_report", "REPORT_FILES"]

REPORT_FILES = ("report.md", "metrics.csv", "metrics.json")
Trajs = dict[str, dict[str, np.ndarray]]

#: columns of the headline table: metric key, header (formatted with the drive section), scale
HEADLINE = (("v_dc_min", "v_dc min [V]", 1.0), ("time_outside_band", "outside band [ms]", 1e3),
            ("longest_violation", "longest violation [ms]", 1e3), ("time_below_v_low", "< {v_low:.0f} V [ms]", 1e3),
            ("i_g_max", "max abs(i_g) [A]", 1.0), ("time_above_i_max", "> i_max [ms]", 1e3),
            ("time_m_saturated", "m saturated [ms]", 1e3), ("speed_drop_pct", "speed drop [%]", 1.0),
            ("loss_nom", "loss nom", 1.0), ("loss_v", "loss v_dc", 1.0), ("loss_i", "loss i_g", 1.0),
            ("cost", "cost", 1.0))


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return str(x)
    x = float(x)
    if x == 0.0:
        return "0"
    if abs(x) >= 1e5 or abs(x) < 1e-3:
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def _columns(records: list[dict[str, Any]]) -> list[str]:
    keys: dict[str, None] = {}
    for rec in records:
        keys.update(dict.fromkeys(rec["metrics"]))
    return list(keys)


def metrics_table(records: list[dict[str, Any]]) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of ``metrics.csv``: one row per (controller, scenario), every metric a column."""
    cols = _columns(records)
    bound_cols = list(dict.fromkeys(k for rec in records for k in rec.get("bound", {})))
    errors = any("error" in rec for rec in records)  # a failed run: its error, and no metrics
    header = ["controller", "scenario", "family", "wall_s", *cols, *[f"bound_{k}" for k in bound_cols],
              *(["error"] if errors else [])]
    rows = []
    for rec in records:
        b = rec.get("bound", {})
        rows.append([rec["controller"], rec["scenario"], rec["family"], rec["wall_s"],
                     *[rec["metrics"].get(c, math.nan) for c in cols], *[b.get(k, "") for k in bound_cols],
                     *([rec.get("error", "")] if errors else [])])
    return header, rows


def _write_text(path: Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def _md_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") if isinstance(c, str) else _fmt(c) for c in r) + " |"
              for r in rows]
    return "\n".join(lines)


def _by(records: list[dict[str, Any]], **match: str) -> list[dict[str, Any]]:
    return [r for r in records if all(r[k] == v for k, v in match.items())]


def _controllers(records: list[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(r["controller"] for r in records))


def _headline(records: list[dict[str, Any]], scenario: str, cfg: Config) -> str:
    rows = [[r["controller"], *(["failed"] + ["-"] * (len(HEADLINE) - 1) if "error" in r else
                                [r["metrics"].get(k, math.nan) * s for k, _, s in HEADLINE])]
            for r in _by(records, scenario=scenario)]
    if not rows:
        return f"Scenario `{scenario}` is not in this run."
    return _md_table(["controller", *[h.format(v_low=cfg.drive.v_low) for _, h, _ in HEADLINE]], rows)


def _nan(reduce: Callable[[np.ndarray], Any], x: np.ndarray) -> float:
    """``reduce`` over the finite entries, NaN when there are none (failed or missing runs)."""
    return float(reduce(x)) if np.isfinite(x).any() else math.nan


def _family_summary(records: list[dict[str, Any]]) -> str:
    rows = []
    for fam in dict.fromkeys(r["family"] for r in records):
        for c in _controllers(records):
            rs = _by(records, family=fam, controller=c)
            if not rs:
                continue
            m = {k: np.array([r["metrics"].get(k, math.nan) for r in rs], dtype=float)
                 for k in ("cost", "v_dc_min", "longest_violation", "time_above_i_max", "residual_v_dc")}
            rows.append([fam, c, len(rs), sum("error" in r for r in rs), _nan(np.nanmean, m["cost"]),
                         _nan(np.nanmedian, m["cost"]),
                         _nan(np.nanmax, m["cost"]), _nan(np.nanmin, m["v_dc_min"]),
                         1e3 * _nan(np.nanmax, m["longest_violation"]),
                         int(np.sum(m["longest_violation"] > 0.3)), 1e3 * _nan(np.nanmax, m["time_above_i_max"]),
                         _nan(np.nanmax, m["residual_v_dc"])])
    return _md_table(["family", "controller", "n", "failed", "cost mean", "cost median", "cost max", "v_dc min [V]",
                      "longest violation max [ms]", "runs > 300 ms", "> i_max max [ms]",
                      "residual v_dc at T max [V]"], rows)


#: the computation-time series of a record, by path: (metric prefix, path label); a run without
#: ``step_time_c`` ran on the Python path (its ``step_time``, :data:`PYTHON_PATH`)
PYTHON_PATH = "Python (CasADi)"
TIME_PATHS = (("step_time_c", "generated C"),
              ("step_time_feedback", "generated C, feedback phase alone (latency: measurement in, u out)"),
              ("step_time_c_program", "generated C program, no Python (whole step)"))


def _paths(m: dict[str, float]) -> list[tuple[str, str]]:
    def has(k: str) -> bool:
        return math.isfinite(m.get(f"{k}_median", math.nan))

    paths = [(k, lab) for k, lab in TIME_PATHS if has(k)]
    return paths if has("step_time_c") or not has("step_time") else [("step_time", PYTHON_PATH), *paths]


def _step_times(records: list[dict[str, Any]], h: float) -> str:
    """Per controller and path: median, p95 and worst per-step time beside the quality on the same runs."""
    rows = []
    for c in _controllers(records):
        rs = [r for r in _by(records, controller=c) if "metrics" in r and _paths(r["metrics"])]
        for key, label in dict.fromkeys(p for r in rs for p in _paths(r["metrics"])):
            timed = [r for r in rs if (key, label) in _paths(r["metrics"])]
            m = {k: np.array([r["metrics"].get(k, math.nan) for r in timed], dtype=float)
                 for k in (f"{key}_median", f"{key}_p95", f"{key}_max", "v_dc_min", "time_outside_band",
                           "time_above_i_max", "cost", "solver_failures")}
            p95 = _nan(np.nanmax, m[f"{key}_p95"])
            rows.append([c, label, len(timed), 1e6 * _nan(np.nanmedian, m[f"{key}_median"]), 1e6 * p95,
                         1e6 * _nan(np.nanmax, m[f"{key}_max"]), p95 / h, _nan(np.nanmin, m["v_dc_min"]),
                         1e3 * _nan(np.nanmax, m["time_outside_band"]), 1e3 * _nan(np.nanmax, m["time_above_i_max"]),
                         _nan(np.nanmean, m["cost"]),
                         int(np.nansum(m["solver_failures"])) if np.isfinite(m["solver_failures"]).any() else "-"])
    if not rows:
        return "No controller of this run reports a computation time per step."
    return _md_table(["controller", "path", "runs", "median [us]", "p95, worst run [us]", "worst step [us]",
                      "p95 / h", "v_dc min [V]", "outside band max [ms]", "> i_max max [ms]", "cost mean",
                      "failed online solves"], rows)


def _prediction_table(records: list[dict[str, Any]], cfg: Config) -> str:
    """Per family: RMS grid-voltage prediction error over the horizon of the causal predictors.

    From the scenarios' disturbances alone (no controller run; the plant's grid, which may be off the model's
    voltage and frequency): per scenario the mean, over the steps whose horizon of ``rti.horizon`` steps
    touches a fault (on a scenario without one: every step from a half period on, when the estimator has
    its first full fit), of the RMS error of :func:`ocp.control.grid_predictor.prediction_errors`, and the
    same over the steps of a fault from a quarter period after its onset to a horizon before its end; then
    the mean and the largest over the family.
    """
    n, q = cfg.rti.horizon, cfg.drive.steps_per_period // 4
    rows = []
    names = {r["scenario"] for r in records}
    for fam in dict.fromkeys(r["family"] for r in records):
        scs = [sc for sc in family(cfg, fam) if sc.name in names]
        if not scs:
            continue
        touch: dict[str, list[float]] = {"held": [], "sequences": []}
        inside: dict[str, list[float]] = {"held": [], "sequences": []}
        for sc in scs:
            e = prediction_errors(disturbance(sc.profile, (sc.plant_cfg(cfg) or cfg).drive), n, cfg)
            if sc.profile.faults:
                mask = np.convolve(sc.profile.fault_mask(), np.ones(n), "full")[n - 1:n - 1 + e["held"].size] > 0
            else:
                mask = np.arange(e["held"].size) >= 2 * q
            steady = np.zeros_like(mask)
            for f in sc.profile.faults:
                steady[f.start + q:max(f.start + q, f.end - n)] = True
            for k in touch:
                touch[k].append(float(e[k][mask].mean()))
                if steady.any():
                    inside[k].append(float(e[k][steady].mean()))
        rows.append([fam, len(scs), *[f(touch[k]) for k in ("held", "sequences") for f in (np.mean, np.max)],
                     *[_nan(np.mean, np.array(inside[k])) for k in ("held", "sequences")]])
    if not rows:
        return "No scenario in this run."
    return _md_table(["family", "scenarios", "held vector mean [V]", "held vector worst [V]", "sequences mean [V]",
                      "sequences worst [V]", "held, inside the fault [V]", "sequences, inside the fault [V]"], rows)


def _spectrum_table(records: list[dict[str, Any]], scenario: str) -> str:
    keys = [f"peak_{f}" for f in (50, 150, 250, 550, 650)] + ["thd"]
    rows = []
    for r in _by(records, scenario=scenario):
        if "error" in r:
            rows.append([r["controller"], "failed", *["-"] * len(keys)])
            continue
        for ax, lab in (("i_a", "alpha"), ("i_b", "beta")):
            rows.append([r["controller"], lab, *[r["metrics"].get(f"{ax}_{k}", math.nan) for k in keys]])
    return _md_table(["controller", "axis", "50 Hz [A]", "150 Hz [A]", "250 Hz [A]", "550 Hz [A]",
                      "650 Hz [A]", "THD"], rows)


def _q(x: np.ndarray, q: float) -> float:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else math.nan


def _gap_table(records: list[dict[str, Any]], gaps: dict[str, dict[str, tuple[float, float]]]) -> str:
    """Per family and controller: median, p90, max of the cost above the bound, as a difference and a ratio."""
    family = {r["scenario"]: r["family"] for r in records}
    rows = []
    for fam in [*dict.fromkeys(family.values()), "all"]:
        for c, g in gaps.items():
            vals = [v for s, v in g.items() if fam in ("all", family[s])]
            if not vals:
                continue
            diff, ratio = np.array([v[0] for v in vals]), np.array([v[1] for v in vals])
            rows.append([fam, registry.REGISTRY[c].label if c in registry.REGISTRY else c, len(vals),
                         *[_q(diff, q) for q in (50, 90, 100)], *[_q(ratio, q) for q in (50, 90, 100)]])
    return _md_table(["family", "controller", "n", "cost - bound median", "p90", "max", "cost / bound median",
                      "p90", "max"], rows)


def _check_table(records: list[dict[str, Any]]) -> str:
    """Per family: the bounds, their Ipopt status, the re-solves and the controllers still below them."""
    ocp = registry.bound().name
    check = bound_check(records)
    rows = []
    for fam in dict.fromkeys(r["family"] for r in _by(records, controller=ocp)):
        rs = _by(records, controller=ocp, family=fam)
        names = {r["scenario"] for r in rs}
        costs = np.array([r["metrics"].get("cost", math.nan) for r in rs], dtype=float)
        ok = sum(bool(r.get("bound", {}).get("success")) for r in rs)
        rows.append([fam, len(rs), f"{ok} of {len(rs)}", sum(s in names for s in check["resolved"]),
                     len({b[0] for b in check["beaten"] if b[0] in names}), _q(costs, 50), _q(costs, 100),
                     "yes" if any(r.get("bound", {}).get("on_plant") for r in rs) else "no"])
    return _md_table(["family", "scenarios", "Ipopt succeeded", "re-solved from a controller",
                      "a controller still below", "bound median", "bound max", "on the mismatched plant"], rows)


def _resolved_table(records: list[dict[str, Any]]) -> str:
    rows = [[r["scenario"], b.get("beaten_by", ""), b.get("resolved_from", ""), b.get("first_status", ""),
             b.get("first_cost", math.nan), b.get("resolved_status", ""), b.get("resolved_cost", math.nan),
             b.get("kept", "")]
            for r in _by(records, controller=registry.bound().name) for b in [r.get("bound", {})] if b.get("resolved")]
    return _md_table(["scenario", "controllers below the first solve", "re-solved from", "first status",
                      "first cost", "re-solve status", "re-solve cost", "kept"], rows)


def _trip_table(records: list[dict[str, Any]], cfg: Config) -> str:
    """Per controller: the runs that passed a protection limit (``tripped``), by signal, and where."""
    rows = []
    for c in _controllers(records):
        rs = [r for r in _by(records, controller=c) if "error" not in r and r["metrics"]]
        tripped = [r for r in rs if r["metrics"].get("tripped")]
        by = {k: sum(_finite(r["metrics"].get(k)) for r in tripped) for k in ("trip_step_i_g", "trip_step_v_dc")}
        where = ", ".join(f"{r['scenario']} (step {int(r['metrics']['trip_step'])})" for r in tripped[:5])
        rows.append([c, len(rs), len(tripped), by["trip_step_i_g"], by["trip_step_v_dc"],
                     where + (", ..." if len(tripped) > 5 else "") or "-"])
    p = cfg.protection
    return (f"A drive's protection trips the converter when |i_g| passes {p.i_trip:g} i_max = "
            f"{p.i_trip * cfg.drive.i_max:.0f} A or v_dc passes {p.v_dc_trip:g} v_ref = "
            f"{p.v_dc_trip * cfg.drive.v_ref:.0f} V (`[protection]`); a run past one would have stopped there. Its "
            "metrics are those of the simulated run, marked `tripped` with the first step (`trip_step`, "
            "`trip_step_i_g`, `trip_step_v_dc` in metrics.csv and metrics.json).\n\n"
            + _md_table(["controller", "runs", "tripped", "by abs(i_g)", "by v_dc", "where (first step)"], rows))


def _finite(x: Any) -> bool:
    return x is not None and math.isfinite(x)


def _figures(records: list[dict[str, Any]], trajs: dict[str, Trajs], cfg: Config, test: Profile,
             figdir: Path) -> list[tuple[str, Path]]:
    """Write the figures that this run's data allow; ``(caption, path)`` each."""
    f1 = (test.faults[0].start, test.faults[0].end)
    pair = {k: v for k, v in trajs.get("test", {}).items()
            if k in (registry.reference().name, claim_table.paper_controller())}
    figs: list[tuple[str, Path]] = []

    def failed(scenario: str) -> str:
        """A caption's note on the runs of ``scenario`` that failed (they have no trajectory to draw)."""
        names = [r["controller"] for r in _by(records, scenario=scenario) if "error" in r]
        return f" ({', '.join(names)}: failed, not shown)" if names else ""

    if pair:
        figs += [("v_dc with and without rPB, test profile", figures.fig_vdc(pair, cfg, figdir / "vdc_test.png")),
                 ("abs(i_g) with rPB (base for reference), test profile",
                  figures.fig_ig(pair, cfg, figdir / "ig_test.png")),
                 ("spectra of i_g alpha and beta during the first fault",
                  figures.fig_spectra(pair, cfg, f1, figdir / "spectra_fault1.png")),
                 ("abs(m_g) around the onset and the end of the first fault",
                  figures.fig_modulation(pair, cfg, f1, figdir / "mg_fault1.png")),
                 ("all states, first 1.5 s (paper appendix)",
                  figures.fig_full_state(pair, cfg, figdir / "full_state.png"))]
        figs = [(cap + failed("test"), path) for cap, path in figs]
    if len(trajs.get("test_first", {})) > 1:
        figs.append(("every controller and the OCP bound, first fault of the test profile" + failed("test_first"),
                     figures.fig_bound_traces(trajs["test_first"], cfg, figdir / "bound_traces.png")))
    held = {}
    for c in _controllers(records):
        rs = _by(records, family="heldout", controller=c)
        failed = sum("error" in r for r in rs)
        held[f"{c} ({failed} failed)" if failed else c] = np.array([r["metrics"].get("cost", math.nan) for r in rs
                                                                    if "error" not in r])
    gone = [c for c, v in held.items() if not len(v)]  # every run of theirs failed
    held = {c: v for c, v in held.items() if len(v)}
    if held:
        figs.append(("cost over the held-out faults per controller"
                     + (f" ({', '.join(gone)}: failed, not shown)" if gone else ""),
                     figures.fig_cost_distribution(held, figdir / "cost_heldout.png")))
    gaps = bound_gaps(records)
    if gaps:
        family = {r["scenario"]: r["family"] for r in records}
        figs.append(("cost over the OCP bound per scenario, every family",
                     figures.fig_bound_gap(gaps, family, figdir / "bound_gap.png")))
    return figs


def _csv_text(records: list[dict[str, Any]]) -> str:
    """``metrics.csv``: floats with ``repr`` (they read back exactly), NaN as an empty cell."""
    header, rows = metrics_table(records)
    cells = [["" if isinstance(v, float) and not math.isfinite(v) else repr(v) if isinstance(v, float) else v
              for v in row] for row in rows]
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows([header, *cells])
    return buf.getvalue()


def _bound_section(records: list[dict[str, Any]]) -> list[str]:
    gaps = bound_gaps(records)
    if not gaps:
        return []
    check = bound_check(records)
    md = ["## Cost over the OCP bound\n",
          "The bound is the cost of the optimal offset `u` (the input rPB acts on, unrestricted) replayed on "
          "the exact closed loop, solved on each scenario's plant (for model mismatch the mismatched one: the "
          "best any controller could do knowing the true plant). Each bound is checked against every "
          "controller's run on its scenario: where one costs less, the bound is solved again warm-started "
          "from that controller's run, and the lower of the two is reported with the Ipopt status of both. "
          "The OCP is a non-convex NLP and Ipopt returns a local solution to a tolerance, so the bound is the "
          "best cost found, not a certified lower bound.\n", _check_table(records), ""]
    if check["resolved"]:
        md += ["Re-solved bounds:\n", _resolved_table(records), ""]
    if check["beaten"]:
        md += ["**A controller is still below the reported bound** on: " + ", ".join(
            f"{s} ({c}: {_fmt(cost)} < {_fmt(b)})" for s, c, cost, b in check["beaten"]) + ".\n"]
    if check["failed"]:
        md += ["Bounds without a successful Ipopt status: " + ", ".join(f"{s} ({st})" for s, st in check["failed"])
               + "; `afe bounds --resume` solves them again.\n"]
    md += ["Cost above the bound per family (the difference is the honest measure where the bound is near "
           "zero, as on shallow faults, which makes the ratio large whatever the controller):\n",
           _gap_table(records, gaps), ""]
    return md


def _markdown(records: list[dict[str, Any]], claims: list[Claim], figs: list[tuple[str, Path]], cfg: Config,
              test: Profile, meta: dict[str, Any], out: Path) -> str:
    md = ["# Compare report\n", f"Generated by `{meta.get('command', 'afe compare')}`; the runs took "
          f"{meta.get('run_time_s', math.nan):.0f} s ({meta.get('machine', '')}). Run folder key "
          f"`{meta.get('run_key', '')}`; {meta.get('computed', 0)} runs computed, {meta.get('resumed', 0)} "
          "resumed.\n"]
    md += [f"- {n}" for n in meta.get("notes", [])]
    errors = [r for r in records if "error" in r]
    if errors:
        md += ["", f"**{len(errors)} runs failed** (no metrics; `afe compare` retries them next time):\n",
               _md_table(["controller", "scenario", "error"],
                         [[r["controller"], r["scenario"], r["error"][:200]] for r in errors])]
    md += ["", "## Headline: the paper's test profile\n", _headline(records, "test", cfg), "",
           "## First fault of the test profile, every controller and the OCP bound\n",
           f"Steps [0, {test.faults[0].end + FIRST_FAULT_RECOVERY}) of the test profile: the first fault and "
           f"{FIRST_FAULT_RECOVERY * cfg.drive.h * 1e3:.0f} ms of recovery, where the costly controllers run.\n",
           _headline(records, "test_first", cfg), "", "## Paper claims vs. measured here (Section 4)\n",
           _md_table(["claim (paper Section 4)", "measured here", "verdict"],
                     [[c.claim, c.measured, c.verdict] for c in claims]) if claims else
           "Not measured: the test profile is not in this run.",
           "", "## Protection trips\n", _trip_table(records, cfg), "",
           "## Per scenario family\n", _family_summary(records), "",
           "## Never worse than the base controller?\n",
           "Per family and rPB controller, the worst case over the family of (rPB minus base), signed so that "
           "a positive value is worse (the base's v_dc min minus rPB's; rPB's value minus the base's for the "
           "others), and the scenario where it occurs; a plug-in added to another cascade is also compared "
           "with that cascade alone (column 'against'); **bold**: worse by more than rounding "
           "(0.1 V, 0.1 A, one step, a cost of 1e-9). max abs(i_g) also relative to the base's. v_dc above "
           "the band counts in the time outside it.\n",
           never_worse.table(records), "",
           "## Does a result hang on rounding?\n",
           rounding.section(meta["rounding"]) if "rounding" in meta else "Not checked for this report.\n", "",
           "## Causal grid-voltage prediction\n",
           f"RMS error of the predicted grid voltage over a horizon of {cfg.rti.horizon} steps "
           f"(`rti.horizon`), from the scenarios' disturbances alone: the held vector (the measured vector "
           "rotating at the nominal frequency) and the sequences of `ocp.control.grid_predictor` (the "
           "fundamental's positive and negative sequence, those of the harmonics of `predictor.harmonics` and the "
           "drift of the positive sequence: what `mpc` and `mpc-rti` predict with), on the plant's grid. Per "
           "scenario the mean over the steps whose horizon touches a fault (including the steps before an onset "
           "or a clearance that no causal prediction can know; a scenario without a fault: every step from a "
           "half period on, the grid off its nominal voltage or frequency or distorted), then the mean and the "
           "worst scenario of the family; 'inside the fault': the steps from a quarter period after an onset to "
           "a horizon before the clearance.\n", _prediction_table(records, cfg), "",
           "## Spectrum of i_g during the first fault of the test profile\n",
           "Amplitudes over the whole grid periods of the fault; THD over the harmonics of 50 Hz below "
           "2 kHz.\n", _spectrum_table(records, "test"), "",
           "## Computation time per control step\n",
           f"h = {1e6 * cfg.drive.h:.0f} us. Per controller and evaluation path: the median of the runs' "
           "median step times, the largest p95 of a run and the worst single step, beside the quality of "
           "the same runs (v_dc min over them, the largest times outside the band and above i_max, the mean "
           "cost, the steps where an online solver failed and the controller fell back to u = 0), each step "
           "timed once by the closed-loop driver (`ocp.control.driver`). Measured in the suite's worker processes, which share the machine's cores with each other, so these are upper "
           "estimates; `benchmarks/controllers.py` measures them one process at a time, and in a C program "
           "without Python in the loop.\n",
           *([] if codegen.compiler() is not None else
             ["**No C compiler was found: the generated-C paths did not run (Python paths only).**\n"]),
           _step_times(records, cfg.drive.h), ""]
    md += _bound_section(records)
    md += ["## Figures\n"]
    md += [f"### {cap}\n\n![{cap}]({p.relative_to(out).as_posix()})\n" for cap, p in figs]
    md += ["## Scenarios\n", _md_table(["family", "scenarios", "example"], meta.get("scenarios", [])), "",
           "All metrics of every run are in `metrics.csv` and `metrics.json` (times in s, voltages in V, "
           "currents in A, speed drop in %; the cost is the mean per-step loss of docs/model.md)."]
    return "\n".join(md) + "\n"


def write_report(records: list[dict[str, Any]], trajs: dict[str, Trajs], cfg: Config, test: Profile,
                 out: Path, meta: dict[str, Any]) -> list[Path]:
    """Write ``report.md``, ``metrics.csv``, ``metrics.json`` and ``figures/`` under ``out``.

    Parameters
    ----------
    records : the suite's records (``controller``, ``scenario``, ``family``, ``metrics``, ...)
    trajs : kept trajectories, ``trajs[scenario][controller]`` (``test`` and ``test_first``)
    test : the test profile (for the fault windows of the figures and claims)
    meta : run facts shown at the top of the report (``command``, ``run_time_s``, ``notes``, ...)

    Returns
    -------
    The paths written.
    """
    out = Path(out)
    figs = _figures(records, trajs, cfg, test, out / "figures")
    claims = claim_table.check(claim_table.gather(records, trajs.get("test", {}), cfg, test))
    return [*(p for _, p in figs),
            _write_text(out / "metrics.csv", _csv_text(records)),
            _write_text(out / "metrics.json", dumps({"meta": meta, "records": records,
                                                          "claims": [dataclasses.asdict(c) for c in claims]},
                                                         indent=1)),
            _write_text(out / "report.md", _markdown(records, claims, figs, cfg, test, meta, out))]
