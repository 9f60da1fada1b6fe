"""The OCP bound against the controllers of a run: the cost above the bound, and where a controller beats it.

Read by the report's "Cost over the OCP bound" section and by the claims table.
"""

from __future__ import annotations

import math
from typing import Any

from ocp.optimal.bounds import BOUND_MARGIN

from compare.run import controllers as registry

__all__ = ["bound_gaps", "bound_check"]


def bound_gaps(records: list[dict[str, Any]]) -> dict[str, dict[str, tuple[float, float]]]:
    """``(cost - bound, cost / bound)`` of each closed-loop controller per scenario with a bound.

    The ratio is NaN where the bound is not positive; scenarios whose bound has no cost are left out.
    """
    ocp = registry.bound().name
    bound = {r["scenario"]: r["metrics"].get("cost", math.nan) for r in records if r["controller"] == ocp}
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for r in records:
        b = bound.get(r["scenario"], math.nan)
        if r["controller"] != ocp and math.isfinite(b):
            cost = r["metrics"].get("cost", math.nan)
            out.setdefault(r["controller"], {})[r["scenario"]] = (cost - b, cost / b if b > 0 else math.nan)
    return out


def bound_check(records: list[dict[str, Any]]) -> dict[str, Any]:
    """How the bounds of a run compare with its controllers.

    Returns ``n`` (scenarios with a bound), ``resolved`` (scenarios whose bound was re-solved from a
    controller's run that beat the first solve), ``beaten`` (``(scenario, controller, cost, bound)``
    where a controller is still below the reported bound) and ``failed`` (scenarios whose bound did
    not end with a successful Ipopt status, with it).
    """
    ocp = registry.bound().name
    runs = [r for r in records if r["controller"] == ocp and math.isfinite(r["metrics"].get("cost", math.nan))]
    gaps = bound_gaps(records)
    cost = {(r["controller"], r["scenario"]): r["metrics"].get("cost", math.nan) for r in records}
    beaten = sorted((s, c, cost[(c, s)], cost[(ocp, s)]) for c, g in gaps.items() for s, (diff, _) in g.items()
                    if diff < -BOUND_MARGIN)
    return {"n": len(runs), "resolved": [r["scenario"] for r in runs if r.get("bound", {}).get("resolved")],
            "beaten": beaten, "failed": [(r["scenario"], r.get("bound", {}).get("status", "-")) for r in runs
                                         if not r.get("bound", {}).get("success", False)]}
