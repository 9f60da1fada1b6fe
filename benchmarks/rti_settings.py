"""Which settings of ``rti`` keep the causal real-time NMPC sane? ``mpc-rti`` under every combination of the
given settings, on the given scenarios.

Run: ``.venv/bin/python benchmarks/rti_settings.py [--scenarios SPEC] [--set KEY=V1/V2/...]... [--json]``
(``SPEC`` as ``afe compare --scenarios``; ``KEY`` a field of the ``rti`` section, e.g.
``--set u_weight=1e-4/1e-2 --set horizon=10/15``; without ``--set`` the shipped settings alone).

Each run goes through the registry's runner (generated C where it compiles), from the scenario's initial state,
next to the base controller's run on the same scenario. Prints per run v_dc min and max |i_g| (with the
base's), the fallback steps (``u = 0`` on a failed QP or a tripped trust region), the largest |u| component,
the cost, and whether the run is sane as issue 20 accepts it: no fallback step, max |i_g| at most the larger
of 1.05 i_max and the base's, v_dc min at least the lower of the base's and the band's lower edge; then per
combination how many scenarios are sane. A new combination compiles its C once (about 10 s); a run takes
about a second.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
from typing import Any

import numpy as np

from compare.run import controllers as registry
from compare.run.scenarios import Scenario, select
from ocp.model.metrics import trajectory_metrics
from ocp.model.params import Config, ConfigError, RtiParams
from ocp.model.steady_state import initial_state

DEFAULT_SCENARIOS = "symmetric:2,two_phase:1-2,partial_load:0-1,robust:3,robust:8,test_first"


def settings_grid(specs: list[str]) -> list[dict[str, Any]]:
    """Every combination of ``KEY=V1/V2/...`` specs, each value parsed as the type of ``rti.KEY``."""
    fields = {f.name: f for f in dataclasses.fields(RtiParams) if not f.name.startswith("_")}
    grid: dict[str, list[Any]] = {}
    for spec in specs:
        key, sep, values = spec.partition("=")
        if not sep or key not in fields or not values:
            raise ConfigError(f"--set {spec!r} is invalid: must be KEY=V1/V2/... with KEY one of {', '.join(fields)}")
        kind = type(fields[key].default)
        grid[key] = [(v.lower() in ("1", "true", "yes")) if kind is bool else kind(v) for v in values.split("/")]
    return [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())]


def judge(cfg: Config, sc: Scenario, base: dict[str, float]) -> dict[str, Any]:
    """One causal ``mpc-rti`` run on ``sc`` under ``cfg``: its figures and ``sane`` against ``base``'s metrics."""
    plant = sc.plant_cfg(cfg) or cfg
    traj = registry.runner("mpc-rti")(cfg, sc.profile, initial_state(plant, sc.profile), plant_cfg=sc.plant_cfg(cfg))
    m = trajectory_metrics(traj, plant)
    fallback = int((~traj["solver_success"]).sum())
    sane = (fallback == 0 and m["i_g_max"] <= max(1.05 * plant.drive.i_max, base["i_g_max"])
            and m["v_dc_min"] >= min(base["v_dc_min"], plant.drive.v_min))
    return {"scenario": sc.name, "v_dc_min": m["v_dc_min"], "i_g_max": m["i_g_max"], "cost": m["cost"],
            "fallback_steps": fallback, "u_max": float(np.abs(traj["u"]).max()), "sane": bool(sane),
            "base_v_dc_min": base["v_dc_min"], "base_i_g_max": base["i_g_max"]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default=DEFAULT_SCENARIOS)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=V1/V2/...")
    ap.add_argument("--json", action="store_true", help="print the runs as JSON instead of the table")
    args = ap.parse_args(argv)
    shipped = Config()
    try:
        combos = settings_grid(args.set)
        scenarios = select(shipped, args.scenarios.split(","))
    except ConfigError as exc:
        ap.error(str(exc))
    bases = {}
    for sc in scenarios:
        plant = sc.plant_cfg(shipped) or shipped
        bases[sc.name] = trajectory_metrics(registry.run_base(shipped, sc.profile, initial_state(plant, sc.profile),
                                                              plant_cfg=sc.plant_cfg(shipped)), plant)
    out = []
    for combo in combos:
        cfg = shipped.replace(rti=dataclasses.replace(shipped.rti, **combo))
        runs = [judge(cfg, sc, bases[sc.name]) for sc in scenarios]
        out.append({"settings": combo, "runs": runs, "sane": sum(r["sane"] for r in runs)})
        if args.json:
            continue
        for r in runs:
            print(f"{combo} {r['scenario']:24s} v_dc min {r['v_dc_min']:7.1f} V (base {r['base_v_dc_min']:7.1f}) "
                  f"max |i_g| {r['i_g_max']:5.0f} A (base {r['base_i_g_max']:5.0f}) fallback {r['fallback_steps']:4d} "
                  f"|u| max {r['u_max']:5.2f} cost {r['cost']:.3g}{'  sane' if r['sane'] else ''}", flush=True)
        print(f"== {combo or 'shipped settings'}: sane on {out[-1]['sane']} of {len(runs)}", flush=True)
    if args.json:
        print(json.dumps(out, indent=2, allow_nan=False))


if __name__ == "__main__":
    main()
