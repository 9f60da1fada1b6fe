"""The compare suite end to end: runs, resume, parallel workers, the report files and their numbers."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ocp.model.metrics import untimed

from afe.cli import main
from compare.run.controllers import runner as get_runner
from compare.run.scenarios import select
from compare.run.controllers import availability
from compare.run.suite import RunFolder, Task, run_key, run_suite
from ocp.model.metrics import trajectory_metrics
from ocp.model.params import load_config
from ocp.model.steady_state import operating_point

#: three short faults: 200-279 steps of phase C in 400-step horizons
SHORT = "[scenarios]\nfault_start = 100\nfault_length = 200\nhorizon = 400\n"


@pytest.fixture()
def short_cfg(tmp_path: Path) -> Path:
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    return path


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _check_numbers(out: Path, cfg_path: Path, controllers: list[str],
                   options: dict[str, dict[str, Any]] | None = None) -> None:
    """Every CSV row equals trajectory_metrics of the same run, redone here."""
    cfg = load_config(cfg_path)
    rows = _csv(out / "metrics.csv")
    assert {(r["controller"], r["scenario"]) for r in rows} == \
        {(c, f"heldout_{i:03d}") for c in controllers for i in range(3)}
    scen = {s.name: s for s in select(cfg, ["heldout:0-2"])}
    for r in rows:
        sc = scen[r["scenario"]]
        traj = get_runner(r["controller"])(cfg, sc.profile, operating_point(cfg),
                                           **(options or {}).get(r["controller"], {}))
        for k, v in trajectory_metrics(traj, cfg).items():
            assert float(r[k]) == pytest.approx(v, rel=1e-9, abs=1e-12), (r["controller"], r["scenario"], k)
        if r["controller"] == "base":
            assert float(r["residual_v_dc"]) == 0.0
    data = json.loads((out / "metrics.json").read_text())
    assert len(data["records"]) == len(rows)
    assert data["records"][0]["metrics"]["cost"] == float(rows[0]["cost"])


def test_compare_base_end_to_end(tmp_path: Path, short_cfg: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "rep"
    args = ["compare", "--config", str(short_cfg), "--controllers", "base", "--scenarios", "heldout:0-2",
            "--workers", "1", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    for f in ("report.md", "metrics.csv", "metrics.json", "figures/cost_heldout.png"):
        assert (out / f).is_file(), f
    _check_numbers(out, short_cfg, ["base"])
    report = (out / "report.md").read_text()
    assert "3 runs computed, 0 resumed" in report and "## Paper claims vs. measured here" in report
    # a second run resumes every result and does not touch the existing report
    before = (out / "report.md").stat().st_mtime_ns
    assert main(args) == 0
    assert (out / "report.md").stat().st_mtime_ns == before
    folder = RunFolder(out, run_key(load_config(short_cfg)))
    assert "0 runs computed, 3 resumed" in (folder.path / "report.md").read_text()
    assert main([*args, "--force"]) == 0
    assert (out / "report.md").stat().st_mtime_ns != before


def test_compare_two_controllers_end_to_end(tmp_path: Path, short_cfg: Path) -> None:
    """base and rPB; rPB with a freshly initialised checkpoint, so the test does not wait for training."""
    checkpoint = pytest.importorskip("rpb.checkpoint")
    imc = pytest.importorskip("rpb.imc")
    cfg = load_config(short_cfg)
    ckpt = checkpoint.save(tmp_path / "init.safetensors", cfg, imc.RpbModel(cfg, seed=0))
    out = tmp_path / "rep"
    assert main(["compare", "--config", str(short_cfg), "--controllers", "base,rpb", "--checkpoint", str(ckpt),
                 "--scenarios", "heldout:0-2", "--workers", "1", "--out", str(out), "--no-progress"]) == 0
    _check_numbers(out, short_cfg, ["base", "rpb"], {"rpb": {"checkpoint": ckpt}})
    rows = _csv(out / "metrics.csv")
    assert all(float(r["step_time_median"]) > 0 for r in rows if r["controller"] == "rpb")
    assert all(float(r["residual_v_dc_peak"]) > 0 for r in rows if r["controller"] == "rpb")


def test_failed_run_is_reported_and_the_others_kept(tmp_path: Path, short_cfg: Path) -> None:
    cfg = load_config(short_cfg)
    h = select(cfg, ["heldout:0-2"])
    folder = RunFolder(tmp_path, "k")
    good = [Task("base", h[0]), Task("base", h[1])]
    bad = Task("nope", h[2])
    records = run_suite(cfg, [*good, bad], folder, progress=False)
    assert "unknown controller" in records[2]["error"] and not folder.done(bad)
    assert all(folder.done(t) for t in good)
    stamps = [folder.json_path(t).stat().st_mtime_ns for t in good]
    records = run_suite(cfg, good, folder, progress=False)
    assert [folder.json_path(t).stat().st_mtime_ns for t in good] == stamps
    assert [r["scenario"] for r in records] == ["heldout_000", "heldout_001"]


def test_process_pool_gives_the_same_numbers(tmp_path: Path, short_cfg: Path) -> None:
    cfg = load_config(short_cfg)
    tasks = [Task("base", s) for s in select(cfg, ["heldout:0-1"])]
    serial = run_suite(cfg, tasks, RunFolder(tmp_path / "a", "k"), workers=1, progress=False)
    pooled = run_suite(cfg, tasks, RunFolder(tmp_path / "b", "k"), workers=2, progress=False)
    for a, b in zip(serial, pooled):
        assert a["scenario"] == b["scenario"]
        np.testing.assert_equal(untimed(a["metrics"]), untimed(b["metrics"]))


def test_dask_scheduler_gives_the_same_numbers(tmp_path: Path, short_cfg: Path) -> None:
    distributed = pytest.importorskip("distributed")
    cfg = load_config(short_cfg)
    tasks = [Task("base", s) for s in select(cfg, ["heldout:0-1"])]
    serial = run_suite(cfg, tasks, RunFolder(tmp_path / "a", "k"), workers=1, progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        on_dask = run_suite(cfg, tasks, RunFolder(tmp_path / "b", "k"), scheduler=cluster.scheduler_address,
                            progress=False)
    for a, b in zip(serial, on_dask):
        np.testing.assert_equal(untimed(a["metrics"]), untimed(b["metrics"]))


def test_ocp_bound_in_the_suite(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if availability()["ocp"] != "ok":
        pytest.skip("ocp.optimal.bounds is not available yet")
    monkeypatch.setenv("AFE_CACHE_DIR", str(tmp_path / "cache"))   # bounds are cached there
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text("[scenarios]\nfault_start = 40\nfault_length = 120\nfault_jitter = 10\nhorizon = 240\n")
    out = tmp_path / "rep"
    assert main(["compare", "--config", str(cfg_path), "--controllers", "base,ocp", "--scenarios", "heldout:0-1",
                 "--costly-scenarios", "heldout:0-1", "--workers", "1", "--out", str(out), "--no-progress"]) == 0
    rows = {(r["controller"], r["scenario"]): r for r in _csv(out / "metrics.csv")}
    for s in ("heldout_000", "heldout_001"):
        ocp, base = rows[("ocp", s)], rows[("base", s)]
        assert ocp["bound_success"] == "True"
        assert float(ocp["cost"]) == pytest.approx(float(ocp["bound_replay_cost"]))
        assert float(ocp["cost"]) <= float(base["cost"])
    assert "## Cost over the OCP bound" in (out / "report.md").read_text()


class Planted:
    """A 'controller' that plays the OCP optimum of the default solver settings (it beats a poor bound)."""

    cascade = None
    in_c = False

    def __init__(self, cfg):
        self.cfg = cfg

    def reset(self, eta0, profile, plant) -> None:
        from ocp.optimal.bounds import solve_bound

        self._u, self._t = solve_bound(self.cfg.replace(ocp=type(self.cfg.ocp)()), profile)[1]["u"], 0

    def step(self, eta, d):
        self._t += 1
        return self._u[self._t - 1]

    def record(self):
        return {}


def make_planted(cfg, **_):
    return Planted(cfg)


def test_suite_resolves_a_beaten_bound_and_bounds_mismatch_on_its_plant(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from compare.run import controllers as registry
    from compare.report.document import write_report
    from ocp.model.scenarios import test_profile

    monkeypatch.setenv("AFE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setitem(registry.REGISTRY, "planted",
                        registry.Controller("planted", f"{__name__}:make_planted", "planted optimum",
                                            kind="nmpc", causal=False))
    cfg = load_config_text(tmp_path, "[scenarios]\nfault_start = 40\nfault_length = 120\nfault_jitter = 10\n"
                                     "horizon = 240\n[ocp]\nmax_iter = 3\n")  # a poor bound: 3 iterations
    held, mism = select(cfg, ["heldout:0"])[0], select(cfg, ["mismatch:0"])[0]
    tasks = [Task(c, held) for c in ("base", "planted", "ocp")] + [Task(c, mism) for c in ("base", "ocp")]
    recs = {(r["controller"], r["scenario"]): r for r in run_suite(cfg, tasks, RunFolder(tmp_path, "k"),
                                                                   workers=1, progress=False)}
    bound, planted = recs[("ocp", held.name)], recs[("planted", held.name)]
    b = bound["bound"]
    assert b["beaten_by"] == "planted" and b["resolved"] and b["resolved_from"] == "planted"
    assert b["first_cost"] > planted["metrics"]["cost"]  # the first solve was beaten ...
    assert b["resolved_cost"] < b["first_cost"]  # ... and the re-solve is what is reported
    assert bound["metrics"]["cost"] == pytest.approx(b["resolved_cost"])
    assert b["first_status"] and b["resolved_status"]
    # model mismatch: solved on the mismatched plant, at or below the base controller there
    m = recs[("ocp", mism.name)]
    assert m["bound"]["on_plant"] and m["metrics"]["cost"] <= recs[("base", mism.name)]["metrics"]["cost"]
    out = tmp_path / "rep"
    write_report(list(recs.values()), {}, cfg, test_profile(cfg), out, {})
    text = (out / "report.md").read_text()
    assert "Re-solved bounds" in text and "on the mismatched plant" in text


def load_config_text(tmp_path: Path, text: str):
    path = tmp_path / "cfg.toml"
    path.write_text(text)
    return load_config(path)
