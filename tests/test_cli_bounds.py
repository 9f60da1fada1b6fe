"""``afe bounds`` on the command line: the JSON it prints, the summary it writes, the cache it reuses."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import ocp.optimal.bounds
from afe.cli import main

ARGS = ["bounds", "--profile", "phase_c:100:300:1", "--profile", "symmetric:100:260:0.5", "--steps", "400",
        "--workers", "1", "--json"]


def test_bounds_cli_prints_writes_and_reuses_its_cache(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    assert main([*ARGS, "--out", str(tmp_path)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["summary"]["n"] == 2 and printed["summary"]["failed"] == 0
    for b in printed["bounds"]:
        assert b["success"] and b["replay_cost"] < 1e-2 * b["base_cost"]  # the bound beats the base by far
        assert b["metrics"]["v_dc_min"] > 4875.0 > 4800.0
    summary = tmp_path / "summary_profiles.json"
    written = json.loads(summary.read_text())
    assert [r["replay_cost"] for r in written["records"]] == [b["replay_cost"] for b in printed["bounds"]]

    # a second run solves nothing (the results are cached per fault) and rewrites the summary
    # without --force: it is derived from the cache entries
    summary.write_text("stale")
    monkeypatch.setattr(ocp.optimal.bounds, "solve_bound", lambda *a, **k: pytest.fail("solved again"))
    assert main([*ARGS, "--out", str(tmp_path)]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["bounds"] == printed["bounds"]
    assert json.loads(summary.read_text())["records"] == written["records"]


def test_bounds_cli_names_a_bad_argument(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["bounds", "--set", "heldout", "--limit", "0", "--out", str(tmp_path)]) == 2
    assert "--limit 0 is invalid" in capsys.readouterr().err
