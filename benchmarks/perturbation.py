"""Does a result hang on rounding? Every closed-loop controller, each scenario, from its initial state and
from that state perturbed by a relative 1e-9.

Run: ``.venv/bin/python benchmarks/perturbation.py [--controllers a,b] [--scenarios SPEC] [--rel 1e-9]
[--out FILE.json]`` (``SPEC`` as ``afe compare --scenarios``: ``FAMILY`` or ``FAMILY:I-J``, comma-separated).
With ``--out reports/perturbation.json`` the compare report shows the check in its section "Does a result hang
on rounding?", as long as the file's run key (written with it) is the report's (``compare.report.rounding``).

Each run is done twice: from the scenario's initial state ``eta0`` (the plant's steady state at the
profile's load, as the compare suite starts it) and from ``eta0 * (1 + rel * s)`` with ``s`` a seeded
random sign per state; a controller that starts from its own cascade's operating point instead
(rpb-robust, the pi-* variants) gets the same factors as its runner's ``eta0_scale`` and applies them
to that point. Metrics are :func:`compare.run.metrics.scenario_metrics` against the base controller
run from the same state. Prints per controller the largest change of v_dc min (V), of the time outside
the band (ms) and of the cost (relative), the runs that flip between finished and failed or diverged,
and every scenario where v_dc min moved by more than ``--flag-v`` (default 1 V). It doubles the runs of
the selection: keep it to a subset on a shared machine (the default subset takes a few minutes).
The costly Ipopt controllers run only when named.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from compare.report import rounding
from compare.run import controllers as registry
from compare.run.metrics import scenario_metrics
from compare.run.scenarios import Scenario, select
from compare.run.suite import run_key
from ocp.model.params import Config
from ocp.model.steady_state import initial_state

DEFAULT_SCENARIOS = "test_first,symmetric,two_phase,partial_load:0-3,robust:0-4"
KEYS = ("v_dc_min", "time_outside_band", "cost")


def run_from(cfg: Config, sc: Scenario, name: str, eta0: np.ndarray, scale: np.ndarray | None = None
             ) -> dict[str, float] | str:
    """The metrics of controller ``name`` on ``sc`` from ``eta0`` (10,) times ``scale`` (10,) per state, or the
    error of a failed run; a runner that starts from an operating point of its own gets ``scale`` as
    ``eta0_scale`` (:mod:`compare.run.controllers`), so that the perturbation reaches it too."""
    plant = sc.plant_cfg(cfg)
    start, extra = (eta0, {}) if scale is None else (eta0 * scale, {"eta0_scale": scale})
    try:
        base = registry.run_base(cfg, sc.profile, start, plant_cfg=plant)
        traj = base if name == registry.reference().name else \
            registry.runner(name)(cfg, sc.profile, start, plant_cfg=plant, **extra)
        return scenario_metrics(traj, plant or cfg, sc.fault, base, sc.settled_after)
    except Exception as exc:  # noqa: BLE001 - a diverged or failed run is a result here
        return f"{type(exc).__name__}: {str(exc)[:200]}"


def perturbation(rel: float, seed: int = 0) -> np.ndarray:
    """(10,) factors ``1 + rel * s``, ``s`` a seeded random sign per state."""
    return 1.0 + rel * np.random.default_rng(seed).choice([-1.0, 1.0], size=10)


def compare_runs(a: dict[str, float] | str, b: dict[str, float] | str) -> dict[str, Any]:
    """Changes between the run from ``eta0`` (``a``) and the perturbed one (``b``)."""
    if isinstance(a, str) or isinstance(b, str):
        return {"flip": isinstance(a, str) != isinstance(b, str), "failed": isinstance(a, str) and isinstance(b, str),
                "error": a if isinstance(a, str) else b}
    cost = abs(b["cost"] - a["cost"]) / max(abs(a["cost"]), 1e-300)
    return {"flip": False, "failed": False, "d_v_dc_min": abs(b["v_dc_min"] - a["v_dc_min"]),
            "d_outside_ms": 1e3 * abs(b["time_outside_band"] - a["time_outside_band"]), "d_cost_rel": cost,
            "v_dc_min": a["v_dc_min"], "v_dc_min_perturbed": b["v_dc_min"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controllers", help="comma-separated (default: every available closed-loop controller "
                                          "that is not costly)")
    ap.add_argument("--scenarios", default=DEFAULT_SCENARIOS, help=f"scenario selection (default {DEFAULT_SCENARIOS})")
    ap.add_argument("--rel", type=float, default=1e-9, help="relative perturbation of the initial state (1e-9)")
    ap.add_argument("--flag-v", type=float, default=rounding.FLAG_V,
                    help="name the scenarios where v_dc min moved more (V)")
    ap.add_argument("--out", help="write the results as JSON")
    args = ap.parse_args()
    if not (args.rel > 0 and math.isfinite(args.rel)):
        raise SystemExit(f"--rel = {args.rel} is invalid: must be a positive number")
    cfg = Config()
    avail = registry.availability()
    names = args.controllers.split(",") if args.controllers else \
        [c for c in registry.closed_loop() if not registry.get(c).costly and avail[c] == "ok"]
    for n in names:
        registry.get(n)  # a ValueError naming the valid ones
        if avail[n] != "ok":
            raise SystemExit(f"controller {n!r} is {avail[n]}")
    scenarios = select(cfg, args.scenarios.split(","))
    t0 = time.perf_counter()
    results: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    for sc in scenarios:
        eta0 = initial_state(sc.plant_cfg(cfg) or cfg, sc.profile)
        for n in names:
            row = compare_runs(run_from(cfg, sc, n, eta0), run_from(cfg, sc, n, eta0, perturbation(args.rel)))
            results[n].append({"scenario": sc.name, **row})
    print(f"{len(scenarios)} scenarios x {len(names)} controllers x 2 runs in {time.perf_counter() - t0:.0f} s; "
          f"initial state perturbed by {args.rel:g} relative")
    print(f"{'controller':16s} {'max dv_dc min [V]':>18s} {'max d outside [ms]':>19s} {'max d cost (rel)':>17s} "
          f"{'flips':>6s} {'failed both':>12s}  scenarios with dv_dc min > {args.flag_v:g} V")
    summary = {}
    for n, rows in results.items():
        s = summary[n] = rounding.summary(rows, args.flag_v)
        flagged = ", ".join(f"{f['scenario']} ({f['v_dc_min']:.1f} -> {f['v_dc_min_perturbed']:.1f} V)"
                            for f in s["flagged"]) or "-"
        print(f"{n:16s} {s['max_d_v_dc_min']:18.3g} {s['max_d_outside_ms']:19.3g} {s['max_d_cost_rel']:17.3g} "
              f"{len(s['flips']):6d} {len(s['failed_both']):12d}  {flagged}"
              + (f"; flips: {', '.join(s['flips'])}" if s["flips"] else ""))
    if args.out:
        # the run key of the suite on these settings and code: the report shows the check only as its own
        Path(args.out).write_text(json.dumps({"run_key": run_key(cfg), "rel": args.rel,
                                              "scenarios": [sc.name for sc in scenarios],
                                              "summary": summary, "runs": results}, indent=1, allow_nan=False))


if __name__ == "__main__":
    main()
