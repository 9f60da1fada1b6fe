""""Never worse than the base controller": the worst case, per family, of (plug-in minus base).

A plug-in sold as safe must not make the drive worse than the controller it
plugs into, on any scenario. Each plug-in is compared with the base controller
and, when it is added to another cascade (:attr:`Controller.plugs_into
<compare.run.controllers.Controller>`, e.g. the fault-tuned gains), with that
cascade alone too. For every scenario that both the reference and a plug-in ran, each metric of :data:`METRICS` gives a difference signed so
that a positive value is worse (the base's ``v_dc`` minimum minus the
plug-in's; the plug-in's value minus the base's for the others). The worst case
over a family is the largest difference and the scenario where it occurs; the
plug-in was worse there when it exceeds the metric's tolerance
(:data:`METRICS`: below it the difference is rounding or a single step of
the 250 us grid that rounds both ways).

The plug-ins are the registered controllers of kind ``"plug-in"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from compare.run import controllers as registry

__all__ = ["METRICS", "Worst", "plug_ins", "against", "worst_cases", "summary", "table"]

#: (metric, sign: +1 where higher is worse, -1 where lower is worse, column header, unit scale, tolerance)
METRICS: tuple[tuple[str, int, str, float, float], ...] = (
    ("v_dc_min", -1, "v_dc min [V]", 1.0, 0.1),
    ("time_outside_band", +1, "outside band [ms]", 1e3, 1e-9),
    ("i_g_max", +1, "max abs(i_g) [A]", 1.0, 0.1),
    ("time_above_i_max", +1, "above i_max [ms]", 1e3, 1e-9),
    ("cost", +1, "cost", 1.0, 1e-9),
)


@dataclass(frozen=True)
class Worst:
    """The worst difference of one metric over a family: ``value`` (positive: worse, in SI units),
    the ``scenario`` where it occurs, the base's value there and whether it counts as worse."""

    value: float
    scenario: str
    base: float
    worse: bool


def plug_ins(records: list[dict[str, Any]] | None = None) -> list[str]:
    """Registered plug-ins (kind ``"plug-in"``), in registry order; those in ``records`` if given."""
    names = [c.name for c in registry.select(kind="plug-in")]
    if records is None:
        return names
    ran = {r["controller"] for r in records}
    return [n for n in names if n in ran]


def against(controller: str) -> list[str]:
    """The controllers ``controller`` is compared with: the base controller, then the cascade it plugs into."""
    base = registry.reference().name
    own = registry.get(controller).plugs_into
    return [base] + ([own] if own and own != base else [])


def _pairs(records: list[dict[str, Any]], controller: str, reference: str | None = None
           ) -> dict[str, list[tuple[str, dict, dict]]]:
    """``family -> [(scenario, plug-in metrics, reference metrics)]`` over the scenarios both ran without error
    (``reference``: default the base controller)."""
    ref = reference or registry.reference().name
    by = {(r["controller"], r["scenario"]): r for r in records if r.get("metrics")}
    out: dict[str, list[tuple[str, dict, dict]]] = {}
    for (c, sc), rec in by.items():
        if c == controller and (ref, sc) in by:
            out.setdefault(rec["family"], []).append((sc, rec["metrics"], by[(ref, sc)]["metrics"]))
    return out


def _compare(pairs: list[tuple[str, dict, dict]]) -> tuple[dict[str, Worst], list[str]]:
    """The worst case per metric over ``pairs`` (the largest signed difference; ties to the last scenario
    name) and the scenarios where some metric is worse by more than its tolerance."""
    worst: dict[str, Worst] = {}
    worse_on: set[str] = set()
    for key, sign, _, _, tol in METRICS:
        diffs = [(sign * (m.get(key, math.nan) - b.get(key, math.nan)), sc, b.get(key, math.nan))
                 for sc, m, b in pairs]
        diffs = [d for d in diffs if math.isfinite(d[0])]
        worse_on.update(sc for d, sc, _ in diffs if d > tol)
        if diffs:
            v, sc, bv = max(diffs)
            worst[key] = Worst(v, sc, bv, v > tol)
    return worst, sorted(worse_on)


def worst_cases(records: list[dict[str, Any]], controller: str, reference: str | None = None
                ) -> dict[str, tuple[int, dict[str, Worst], list[str]]]:
    """``family -> (scenarios compared, metric -> Worst, scenarios where it is worse)`` for one plug-in
    against ``reference`` (default the base controller), families in record order."""
    order = list(dict.fromkeys(r["family"] for r in records))
    pairs = _pairs(records, controller, reference)
    return {fam: (len(pairs[fam]), *_compare(pairs[fam])) for fam in sorted(pairs, key=order.index)}


def _summary(records: list[dict[str, Any]], controller: str, reference: str) -> dict[str, Any]:
    pairs = [p for ps in _pairs(records, controller, reference).values() for p in ps]
    worst, worse_on = _compare(pairs)
    return {"against": reference, "n": len(pairs), "worse_on": worse_on, "worst": worst}


def summary(records: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per plug-in, against the base controller: ``against`` (its name), ``n`` scenarios compared,
    ``worse_on`` the scenarios where some metric is worse, ``worst`` the worst case per metric over all
    families (``Worst``); ``own``: the same against the cascade it plugs into, where that one ran
    (else None)."""
    out = {}
    ran = {r["controller"] for r in records}
    for c in plug_ins(records):
        refs = [a for a in against(c) if a in ran]
        if not refs or refs[0] != registry.reference().name:
            continue
        out[c] = {**_summary(records, c, refs[0]), "own": _summary(records, c, refs[1]) if len(refs) > 1 else None}
    return out


def _cell(w: Worst | None, scale: float, relative: bool = False) -> str:
    if w is None:
        return "-"
    text = f"{w.value * scale:+.4g}"
    if relative and w.base:
        text += f" ({100 * w.value / w.base:+.2f} %)"
    return f"**{text}** {w.scenario}" if w.worse else f"{text} {w.scenario}"


def table(records: list[dict[str, Any]]) -> str:
    """The markdown table: one row per family, plug-in and reference, the worst (plug-in minus reference)
    per metric."""
    header = ["family", "controller", "against", "n", *[h for _, _, h, _, _ in METRICS], "worse on"]
    rows = []
    ran = {r["controller"] for r in records}
    for c in plug_ins(records):
        for ref in [a for a in against(c) if a in ran]:
            for fam, (n, worst, worse_on) in worst_cases(records, c, ref).items():
                rows.append([fam, c, ref, n, *[_cell(worst.get(k), s, relative=k == "i_g_max")
                                               for k, _, _, s, _ in METRICS], f"{len(worse_on)} of {n}"])
    if not rows:
        return "No rPB controller ran beside the base controller in this run."
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)
