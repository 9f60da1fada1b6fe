"""Does a result hang on rounding? The perturbation check of ``benchmarks/perturbation.py`` in the report.

The check runs each controller on each scenario twice, from the scenario's initial state and from it
perturbed by a relative 1e-9, so it doubles the runs and the suite does not run it. The benchmark
writes its results (``--out``, :data:`FILE` beside the report) with the run key
(:func:`compare.run.suite.run_key`) of the configuration and code it ran; the report shows them as its
own only when that key is the report's. A check of other code or settings, or a file put there by
hand, is named as such with both keys, and its figures are not shown as this run's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

__all__ = ["FILE", "COMMAND", "FLAG_V", "summary", "load", "section"]

#: the benchmark's output beside the report
FILE = "perturbation.json"
#: what writes it for the RTI NMPCs on every family of the suite (the controllers whose result moved)
COMMAND = (".venv/bin/python benchmarks/perturbation.py --controllers mpc-rti,mpc-rti-oracle "
           "--scenarios test,test_first,heldout,symmetric,two_phase,load,mismatch,phase_a,phase_b,angle,"
           "partial_load,robust,healthy --out reports/perturbation.json")
#: a change of v_dc min above this (V) names the scenario
FLAG_V = 1.0


def summary(rows: list[dict[str, Any]], flag_v: float = FLAG_V) -> dict[str, Any]:
    """One controller's check from its per-scenario rows (``benchmarks/perturbation.py``'s ``compare_runs``
    plus ``scenario``): the largest changes over the runs that finished both times and where they occur
    (``max_<change>`` and ``max_<change>_at``), the scenarios that flip
    between finished and failed or failed both times, and those where v_dc min moved by more than ``flag_v``
    (V), with their figures."""
    ok = [r for r in rows if not r["flip"] and not r.get("failed", False)]
    out: dict[str, Any] = {}
    for key in ("d_v_dc_min", "d_outside_ms", "d_cost_rel"):
        worst = max(ok, key=lambda r: r[key], default=None)
        out[f"max_{key}"], out[f"max_{key}_at"] = (worst[key], worst["scenario"]) if worst else (0.0, "-")
    return {**out,
            "flips": [r["scenario"] for r in rows if r["flip"]],
            "failed_both": [r["scenario"] for r in rows if r.get("failed", False)],
            "flagged": [{k: r[k] for k in ("scenario", "v_dc_min", "v_dc_min_perturbed", "d_outside_ms", "d_cost_rel")}
                        for r in ok if r["d_v_dc_min"] > flag_v]}


def _checked(data: Any) -> dict[str, Any]:
    """The benchmark's JSON, its fields checked (ValueError naming the first one that is wrong)."""
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    for key, kind in (("run_key", str), ("rel", (int, float)), ("scenarios", list), ("runs", dict)):
        if not isinstance(data.get(key), kind):
            raise ValueError(f"field {key!r} is missing or not a {getattr(kind, '__name__', 'number')}")
    figures = ("d_v_dc_min", "d_outside_ms", "d_cost_rel", "v_dc_min", "v_dc_min_perturbed")
    for name, rows in data["runs"].items():
        if not isinstance(rows, list) or not all(isinstance(r, dict) and "scenario" in r and "flip" in r
                                                 for r in rows):
            raise ValueError(f"runs of {name!r} are not a list of per-scenario records")
        # a run that finished both times carries its figures (summary reads them)
        if any(not r["flip"] and not r.get("failed", False) and not all(isinstance(r.get(k), (int, float))
                                                                        for k in figures) for r in rows):
            raise ValueError(f"a finished run of {name!r} lacks one of {', '.join(figures)}")
    return data


def load(path: Path, run_key: str) -> dict[str, Any]:
    """What the report says of the check in ``path`` for a run of key ``run_key``.

    Returns
    -------
    ``{"status", "file", "run_key", "command", ...}``; ``status`` is ``"current"`` (the check ran on this
    run's key: then also ``"check_key"``, ``"rel"``, ``"n_scenarios"`` and ``"controllers"``, per controller
    the largest changes, the flips and the scenarios where v_dc min moved by more than :data:`FLAG_V`),
    ``"stale"`` (another key: ``"check_key"``), ``"missing"`` or ``"unreadable"`` (``"reason"``).
    """
    out: dict[str, Any] = {"file": str(path), "run_key": run_key, "command": COMMAND}
    if not path.is_file():
        return {**out, "status": "missing"}
    try:
        data = _checked(json.loads(path.read_text()))
    except (OSError, ValueError) as exc:  # json.JSONDecodeError is a ValueError
        return {**out, "status": "unreadable", "reason": str(exc)[:200]}
    if data["run_key"] != run_key:
        return {**out, "status": "stale", "check_key": data["run_key"]}
    controllers = {name: summary(rows) for name, rows in data["runs"].items()}
    return {**out, "status": "current", "check_key": data["run_key"], "rel": float(data["rel"]),
            "n_scenarios": len(data["scenarios"]), "controllers": controllers}


def _g(x: float) -> str:
    return f"{x:.3g}" if math.isfinite(x) else str(x)


def section(check: dict[str, Any]) -> str:
    """The report's markdown of :func:`load`'s result."""
    status, cmd = check["status"], f"`{check['command']}`"
    if status == "missing":
        return (f"Not run for this report (no `{check['file']}`); the check doubles the runs, so it is a "
                f"benchmark: {cmd}.\n")
    if status == "unreadable":
        return f"`{check['file']}` is unreadable ({check['reason']}); not shown. Run {cmd}.\n"
    if status == "stale":
        return (f"`{check['file']}` is a check of another run key (`{check['check_key']}`; this report's is "
                f"`{check['run_key']}`: other code or settings), so its figures are not shown. Run {cmd}.\n")
    rows = []
    for name, c in check["controllers"].items():
        named = "; ".join(f"{f['scenario']} (v_dc min {f['v_dc_min']:.1f} -> {f['v_dc_min_perturbed']:.1f} V, "
                          f"outside band {_g(f['d_outside_ms'])} ms, cost {_g(f['d_cost_rel'])} rel.)"
                          for f in c["flagged"]) or "-"
        worst = " | ".join(f"{_g(c[f'max_{k}'])} ({c[f'max_{k}_at']})" if c[f"max_{k}"] > 0 else "0"
                           for k in ("d_v_dc_min", "d_outside_ms", "d_cost_rel"))
        rows.append(f"| {name} | {worst} | {', '.join(c['flips']) or '-'} | {named} |")
    return "\n".join([
        f"Each controller below ran every one of {check['n_scenarios']} scenarios twice, from the scenario's "
        f"initial state and from it perturbed by {check['rel']:g} relative (`benchmarks/perturbation.py`, run "
        f"key `{check['check_key']}`, this report's): the largest change over the scenarios of v_dc min, of the "
        "time outside the band and of the cost (relative), the runs that flip between finished and failed, and "
        f"every scenario where v_dc min moved by more than {FLAG_V:g} V, with its figures.\n",
        "| controller | largest change of v_dc min [V] | of time outside the band [ms] | of the cost (relative) | "
        "flips | "
        f"v_dc min moved > {FLAG_V:g} V |",
        "|---|---|---|---|---|---|", *rows, ""])
