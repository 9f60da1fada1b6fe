"""The perturbation check in the report: shown as this run's only when it ran on this run's key."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from afe.cli import main
from compare.report import rounding
from compare.run.suite import run_key
from ocp.model.params import load_config


def _row(scenario: str, v0: float, v1: float, *, outside: float = 0.0, cost: float = 0.0) -> dict:
    return {"scenario": scenario, "flip": False, "failed": False, "d_v_dc_min": abs(v1 - v0), "d_outside_ms": outside,
            "d_cost_rel": cost, "v_dc_min": v0, "v_dc_min_perturbed": v1}


def _check(key: str) -> dict:
    """A benchmark output: one controller, a 6.8 V move, a 0.5 V move, a flip and a run that failed both times."""
    rows = [_row("symmetric_0.80", 4879.4, 4886.2, outside=2.5, cost=0.4), _row("two_phase_0.60", 4960.7, 4961.2),
            {"scenario": "robust_heldout_008", "flip": True, "failed": False, "error": "DivergedError: v_dc"},
            {"scenario": "robust_heldout_003", "flip": False, "failed": True, "error": "DivergedError: v_dc"}]
    return {"run_key": key, "rel": 1e-9, "scenarios": [r["scenario"] for r in rows], "runs": {"mpc-rti": rows}}


def test_the_summary_names_what_moved_by_more_than_a_volt_and_counts_only_runs_that_finished_twice():
    s = rounding.summary(_check("k")["runs"]["mpc-rti"])
    assert s["max_d_v_dc_min"] == pytest.approx(6.8) and s["max_d_outside_ms"] == 2.5 and s["max_d_cost_rel"] == 0.4
    assert s["max_d_v_dc_min_at"] == "symmetric_0.80"
    assert [f["scenario"] for f in s["flagged"]] == ["symmetric_0.80"]
    assert s["flips"] == ["robust_heldout_008"] and s["failed_both"] == ["robust_heldout_003"]
    assert rounding.summary(_check("k")["runs"]["mpc-rti"], flag_v=0.1)["flagged"][1]["scenario"] == "two_phase_0.60"


def test_a_check_is_shown_only_under_its_own_run_key(tmp_path: Path):
    path = tmp_path / rounding.FILE
    assert rounding.load(path, "abc")["status"] == "missing"
    assert "benchmarks/perturbation.py" in rounding.section(rounding.load(path, "abc"))
    path.write_text("{not json")
    unreadable = rounding.load(path, "abc")
    assert unreadable["status"] == "unreadable" and "not shown" in rounding.section(unreadable)
    path.write_text(json.dumps({**_check("abc"), "runs": {"mpc-rti": [{"v_dc_min": 1.0}]}}))
    assert "runs of 'mpc-rti'" in rounding.load(path, "abc")["reason"]
    path.write_text(json.dumps({**_check("abc"), "runs": {"mpc-rti": [{"scenario": "test", "flip": False}]}}))
    assert "a finished run of 'mpc-rti' lacks" in rounding.load(path, "abc")["reason"]
    path.write_text(json.dumps(_check("other")))
    stale = rounding.section(rounding.load(path, "abc"))
    assert "`other`" in stale and "`abc`" in stale and "4879.4" not in stale
    current = rounding.section(rounding.load(path, "other"))
    assert "symmetric_0.80 (v_dc min 4879.4 -> 4886.2 V" in current and "robust_heldout_008" in current
    assert "two_phase_0.60" not in current


def test_the_compare_report_shows_the_check_of_its_key_and_names_a_planted_one(tmp_path: Path):
    cfg_path = tmp_path / "short.toml"
    cfg_path.write_text("[scenarios]\nfault_start = 100\nfault_length = 200\nhorizon = 400\n")
    out = tmp_path / "rep"
    out.mkdir()
    args = ["compare", "--config", str(cfg_path), "--controllers", "base", "--scenarios", "heldout:0",
            "--workers", "1", "--out", str(out), "--no-progress", "--force"]
    (out / rounding.FILE).write_text(json.dumps(_check("0123456789abcdef")))  # planted: another key
    assert main(args) == 0
    section = (out / "report.md").read_text().split("## Does a result hang on rounding?")[1].split("\n## ")[0]
    assert "another run key (`0123456789abcdef`" in section and "4886.2" not in section
    assert json.loads((out / "metrics.json").read_text())["meta"]["rounding"]["status"] == "stale"
    (out / rounding.FILE).write_text(json.dumps(_check(run_key(load_config(cfg_path)))))
    assert main(args) == 0
    section = (out / "report.md").read_text().split("## Does a result hang on rounding?")[1].split("\n## ")[0]
    assert "symmetric_0.80 (v_dc min 4879.4 -> 4886.2 V" in section
