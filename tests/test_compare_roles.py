"""The claims and the "never worse" table pick controllers by their registry roles, never by name.

A renamed copy of every registered controller (other names, other runner paths, the same roles) must give
the same claims rows and never-worse rows, names aside, on the same records.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from compare.report import claims, never_worse
from compare.run import controllers as registry
from ocp.model.closed_loop import simulate
from ocp.model import scenarios
from ocp.model.scenarios import disturbance

PREFIX = "renamed-"
#: (scenario, family) of the synthetic records
SCENARIOS = [("test", "test"), ("test_first", "test_first"), ("a1", "fa"), ("a2", "fa"), ("b1", "fb")]


def _metrics(i: int, j: int) -> dict[str, float]:
    """Metrics of controller ``i`` on scenario ``j``: spread so that each plug-in is worse somewhere."""
    return {"v_dc_min": 4700.0 + 37.0 * ((3 * i + 5 * j) % 7), "time_outside_band": 0.01 * ((i + 2 * j) % 5),
            "i_g_max": 2100.0 + 13.0 * ((i * j) % 9), "time_above_i_max": 0.002 * ((2 * i + j) % 4),
            "cost": 0.1 + 0.07 * ((5 * i + 3 * j) % 11), "step_time_c_p95": 1e-4 * (1 + i),
            "step_time_c_median": 5e-5 * (1 + i)}


def _records() -> list[dict]:
    recs = []
    for i, c in enumerate(registry.REGISTRY.values()):
        for j, (sc, fam) in enumerate(SCENARIOS):
            m = _metrics(i, j)
            rec = {"controller": c.name, "scenario": sc, "family": fam, "metrics": m}
            if c.kind == "bound":
                m["cost"] = 0.05 if sc != "a2" else 0.9  # a2: a bound that controllers beat
                m["v_dc_min"] = 4990.0
                rec["bound"] = {"success": sc != "b1", "status": "Solve_Succeeded" if sc != "b1" else "x"}
            recs.append(rec)
    return recs


def _trajectories(cfg, eta0) -> dict[str, dict[str, np.ndarray]]:
    """The test profile's trajectories of the reference (u = 0) and of every plug-in (a small offset)."""
    prof = scenarios.test_profile(cfg)
    d = disturbance(prof, cfg.drive)
    t = np.arange(d.shape[0])[:, None]
    out = {registry.reference().name: simulate(cfg, eta0, d)}
    for k, c in enumerate(registry.select(kind="plug-in")):
        out[c.name] = simulate(cfg, eta0, d, 2e-3 * (k + 1) * np.sin(2 * np.pi * t / 80 + np.array([0.0, 1.0])))
    return out


def _outputs(cfg, eta0) -> dict[str, object]:
    recs = _records()
    ev = claims.gather(recs, _trajectories(cfg, eta0), cfg, scenarios.test_profile(cfg))
    return {"claims": [dataclasses.astuple(c) for c in claims.check(ev)], "table": never_worse.table(recs),
            "summary": repr(never_worse.summary(recs)), "measured": [f.name for f in dataclasses.fields(ev)
                                                                   if getattr(ev, f.name) is None]}


def _renamed(c: registry.Controller) -> registry.Controller:
    make = c.make if c.kind == "bound" else f"renamed_{c.name.replace('-', '_')}:make"
    return dataclasses.replace(c, name=PREFIX + c.name, make=make,
                               plugs_into=PREFIX + c.plugs_into if c.plugs_into else "")


def test_a_renamed_copy_of_every_controller_gives_the_same_claims_and_never_worse_rows(
        cfg, eta0, monkeypatch: pytest.MonkeyPatch) -> None:
    original = _outputs(cfg, eta0)
    assert original["measured"] == []  # every claim has its evidence: the comparison covers them all
    assert "| fa | rpb-robust | pi-tuned-ff |" in original["table"]
    monkeypatch.setattr(registry, "REGISTRY", {PREFIX + n: _renamed(c) for n, c in registry.REGISTRY.items()})
    renamed = _outputs(cfg, eta0)
    assert "| fa | renamed-rpb-robust | renamed-pi-tuned-ff |" in renamed["table"]
    assert repr(renamed).replace(PREFIX, "") == repr(original)
