"""The "never worse than the base controller" table and claim: signs, worst case, tolerance, where."""

from __future__ import annotations

from compare.report import claims, never_worse


def _rec(controller: str, scenario: str, family: str, **m: float) -> dict:
    base = {"v_dc_min": 4700.0, "v_dc_max": 5010.0, "time_outside_band": 0.5, "i_g_max": 2200.0,
            "time_above_i_max": 0.1, "cost": 0.5}
    return {"controller": controller, "scenario": scenario, "family": family, "metrics": {**base, **m}}


RECORDS = [
    _rec("base", "a1", "fa"), _rec("rpb", "a1", "fa", v_dc_min=4850.0, cost=0.01),        # better
    _rec("base", "a2", "fa"), _rec("rpb", "a2", "fa", v_dc_min=4690.0, i_g_max=2244.0),   # 10 V lower, +2 %
    _rec("base", "b1", "fb"), _rec("rpb", "b1", "fb", time_outside_band=0.6, cost=2.0),  # longer out
    _rec("base", "b2", "fb"), _rec("rpb", "b2", "fb", v_dc_min=4700.0 - 1e-9, v_dc_max=5100.0),  # rounding only
    _rec("mpc", "a1", "fa", v_dc_min=4000.0),                                             # not a plug-in
]


def test_worst_case_per_family_is_signed_so_that_positive_is_worse() -> None:
    w = never_worse.worst_cases(RECORDS, "rpb")
    n, fa, worse_fa = w["fa"]
    assert n == 2 and worse_fa == ["a2"]
    assert fa["v_dc_min"].value == 10.0 and fa["v_dc_min"].scenario == "a2" and fa["v_dc_min"].worse
    assert fa["i_g_max"].value == 44.0 and fa["i_g_max"].worse
    assert fa["cost"].value == 0.0 and not fa["cost"].worse  # a2 ties the base, a1 is better
    _, fb, worse_fb = w["fb"]
    assert worse_fb == ["b1"]  # b2 differs by rounding only
    assert abs(fb["time_outside_band"].value - 0.1) < 1e-12 and fb["cost"].value == 1.5 and fb["cost"].scenario == "b1"
    assert abs(fb["v_dc_min"].value - 1e-9) < 1e-12 and not fb["v_dc_min"].worse  # within the tolerance
    assert "v_dc_max" not in fb  # a higher maximum inside the band is no harm; outside it counts as time


def test_summary_names_where_and_only_plug_ins_count() -> None:
    s = never_worse.summary(RECORDS)
    assert list(s) == ["rpb"]  # mpc is no plug-in; rpb-robust did not run
    assert s["rpb"]["n"] == 4 and s["rpb"]["worse_on"] == ["a2", "b1"]
    table = never_worse.table(RECORDS)
    assert "**+10** a2" in table and "**+44 (+2.00 %)** a2" in table and table.count("1 of 2") == 2
    assert s["rpb"]["against"] == "base" and s["rpb"]["own"] is None


def test_claim_row_states_where_and_by_how_much() -> None:
    ev = claims.Evidence(None, None, RECORDS, never_worse=never_worse.summary(RECORDS))
    (row,) = claims.check(ev, claims.CLAIMS[-1:])
    assert row.verdict == "does not hold"
    assert "worse than base on 2 of 4" in row.measured and "v_dc_min -10 V on a2" not in row.measured
    assert "v_dc_min +10 V on a2" in row.measured and "cost +1.5 on b1" in row.measured
    good = [r for r in RECORDS if r["scenario"] in ("a1", "b2")]
    (ok,) = claims.check(claims.Evidence(None, None, good, never_worse=never_worse.summary(good)), claims.CLAIMS[-1:])
    assert ok.verdict == "holds" and "never worse than base on 2 scenarios" in ok.measured


def test_a_plug_in_on_another_cascade_is_compared_with_both(monkeypatch) -> None:
    """``plugs_into``: rows and a summary against the base and against that cascade alone; the claim holds only
    when the plug-in is worse than neither."""
    from dataclasses import replace

    from compare.run import controllers as registry

    monkeypatch.setitem(registry.REGISTRY, "rpb-robust", replace(registry.get("rpb-robust"), plugs_into="pi-tuned-ff"))
    recs = [_rec("base", "a1", "fa"), _rec("pi-tuned-ff", "a1", "fa", v_dc_min=4900.0, i_g_max=2100.0),
            _rec("rpb-robust", "a1", "fa", v_dc_min=4890.0, i_g_max=2150.0)]
    s = never_worse.summary(recs)["rpb-robust"]
    assert s["against"] == "base" and s["worse_on"] == []  # 190 V above the base, 50 A below it
    assert s["own"]["against"] == "pi-tuned-ff" and s["own"]["worse_on"] == ["a1"]
    assert s["own"]["worst"]["v_dc_min"].value == 10.0 and s["own"]["worst"]["i_g_max"].value == 50.0
    table = never_worse.table(recs)
    assert "| fa | rpb-robust | base | 1 |" in table and "| fa | rpb-robust | pi-tuned-ff | 1 |" in table
    (row,) = claims.check(claims.Evidence(None, None, recs, never_worse=never_worse.summary(recs)), claims.CLAIMS[-1:])
    assert row.verdict == "does not hold" and "worse than pi-tuned-ff on 1 of 1" in row.measured
    assert "never worse than base on 1 scenarios" in row.measured
