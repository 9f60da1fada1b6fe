"""The controller registry: one entry is all a new controller needs to run through the whole suite."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from afe.cli import main
from compare.run import controllers as registry
from compare.report import figures
from compare.report.plan import parse_options
from compare.run.suite import run_key
from ocp.model.params import ConfigError, load_config

SHORT = "[scenarios]\nfault_start = 100\nfault_length = 200\nhorizon = 400\n"


class Zero:
    """A controller that never acts: ``u = 0`` (what adding a controller takes: this class and one record)."""

    cascade = None
    in_c = False

    def reset(self, eta0, profile, plant) -> None:
        pass

    def step(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        return np.zeros(2)

    def record(self) -> dict[str, np.ndarray]:
        return {}


def make_zero(cfg, **_: Any) -> Zero:
    return Zero()


def test_a_registered_controller_runs_through_the_suite_and_the_report(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    zero = registry.Controller("zero", f"{__name__}:make_zero", "never acts", (("color", "tab:purple"),),
                               depends=("tests/test_compare_registry.py",), kind="plug-in")
    monkeypatch.setitem(registry.REGISTRY, "zero", zero)
    seen: dict[str, list[str]] = {}
    for name in ("fig_cost_distribution", "fig_bound_traces"):
        original = getattr(figures, name)

        def spy(data, *args, _original=original, _name=name, **kwargs):
            seen[_name] = list(data)
            return _original(data, *args, **kwargs)

        monkeypatch.setattr(figures, name, spy)
    cfg_path = tmp_path / "short.toml"
    cfg_path.write_text(SHORT)
    out = tmp_path / "rep"
    assert main(["compare", "--config", str(cfg_path), "--controllers", "base,zero",
                 "--scenarios", "heldout:0-1,test_first,mismatch:0", "--workers", "1", "--out", str(out),
                 "--no-progress"]) == 0
    with open(out / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    by = {(r["controller"], r["scenario"]): r for r in rows}
    scenarios = {r["scenario"] for r in rows}
    assert scenarios == {"heldout_000", "heldout_001", "test_first", "mismatch_C-20"}
    # every metric but the timing of the two controllers' steps
    metrics = [k for k in rows[0] if k not in ("controller", "scenario", "family", "wall_s") and not k.startswith("step_time")]
    for s in scenarios:
        for k in metrics:
            b, z = by[("base", s)][k], by[("zero", s)][k]
            if b == "" or z == "":
                assert b == z, (s, k)
            else:
                assert float(z) == pytest.approx(float(b), rel=1e-12, abs=1e-12), (s, k)
    report = (out / "report.md").read_text()
    assert "| zero |" in report.split("## Per scenario family")[1]     # the family table
    assert "| zero |" in report.split("## First fault")[1]            # the headline table of test_first
    assert "zero" in seen["fig_cost_distribution"] and "zero" in seen["fig_bound_traces"]
    assert figures._style("zero") == {"label": "never acts", "color": "tab:purple"}


def test_the_run_key_follows_the_registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A registered controller's ``depends`` enter the key: registering it, or editing its code, changes it."""
    cfg = load_config(None)
    monkeypatch.setattr(registry, "ROOT", tmp_path)
    (tmp_path / "dep.py").write_text("x = 1\n")
    before = run_key(cfg)
    monkeypatch.setitem(registry.REGISTRY, "zero", registry.Controller("zero", "x:y", "z", depends=("dep.py",),
                                                                              kind="plug-in"))
    registered = run_key(cfg)
    (tmp_path / "dep.py").write_text("x = 2\n")
    edited = run_key(cfg)
    assert len({before, registered, edited}) == 3
    assert run_key(cfg, {"zero": {"k": "1"}}) != edited


def test_the_run_key_reads_code_weights_and_configs_not_records(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """In a folder of ``depends``, a checkpoint's weights or TOML change the key; its JSON facts and its
    README (how it was made) do not, so that writing them down after a run keeps that run's key."""
    cfg = load_config(None)
    monkeypatch.setattr(registry, "ROOT", tmp_path)
    for name, text in (("w.safetensors", "a"), ("w.toml", "a = 1\n"), ("w.json", "{}"), ("README.md", "a")):
        (tmp_path / "ck" / name).parent.mkdir(exist_ok=True)
        (tmp_path / "ck" / name).write_text(text)
    monkeypatch.setitem(registry.REGISTRY, "zero", registry.Controller("zero", "x:y", "z", depends=("ck",),
                                                                              kind="plug-in"))
    key = run_key(cfg)
    (tmp_path / "ck" / "w.json").write_text('{"trained": "again"}')
    (tmp_path / "ck" / "README.md").write_text("b")
    assert run_key(cfg) == key
    for name in ("w.safetensors", "w.toml"):
        (tmp_path / "ck" / name).write_text("changed = 2\n")
        assert run_key(cfg) != key
        key = run_key(cfg)


def test_every_registered_controller_has_its_own_line_style() -> None:
    """Two controllers drawn alike could not be told apart in the report's figures."""
    looks = {}
    for c in registry.REGISTRY.values():
        style = c.plot_style
        look = (style.get("color"), style.get("ls", "-"))
        assert look not in looks, f"{c.name} is drawn like {looks.get(look)}: {look}"
        looks[look] = c.name
    assert len({c.label for c in registry.REGISTRY.values()}) == len(registry.REGISTRY)


def test_registry_errors_name_what_is_allowed(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="unknown controller 'nope'; valid: base, rpb"):
        registry.get("nope")
    with pytest.raises(ValueError, match="registered already"):
        registry.register(registry.Controller("base", "a:b", "again", kind="reference"))
    with pytest.raises(ValueError, match="kind = 'boss' is invalid; valid: reference, cascade, plug-in, nmpc, bound"):
        registry.Controller("x", "a:b", "x", kind="boss")
    with pytest.raises(ValueError, match="kind = '' is invalid"):
        registry.Controller("x", "a:b", "x")
    with pytest.raises(ValueError, match="needs = 'checkpoints/x.toml' must name a file inside a package"):
        registry.Controller("x", "a:b", "x", kind="cascade", needs=("checkpoints/x.toml",))
    with pytest.raises(ValueError, match="cannot select controllers by 'role'; valid: kind, plugs_into"):
        registry.select(role="reference")
    with pytest.raises(ValueError, match=r"at most one controller with kind='plug-in', it holds \['rpb', 'rpb-robust'\]"):
        registry.one(kind="plug-in")
    with pytest.raises(ConfigError, match="controller 'mpc' takes no options"):
        parse_options(["mpc.checkpoint=x"])
    with pytest.raises(ConfigError, match="must read NAME.KEY=VALUE"):
        parse_options(["rpb-checkpoint"])
    monkeypatch.setitem(registry.REGISTRY, "second-base", registry.Controller("second-base", "a:b", "b",
                                                                              kind="reference"))
    with pytest.raises(ValueError, match="exactly one 'reference' controller"):
        registry.reference()


def test_a_missing_checkpoint_makes_a_controller_unavailable(tmp_path: Path) -> None:
    status = registry.availability({"rpb": {"checkpoint": str(tmp_path / "none.safetensors")}})
    assert status["rpb"].startswith("not available") and "none.safetensors is missing" in status["rpb"]
    assert status["base"] == "ok"


def test_the_packages_do_not_import_the_command_line_tool() -> None:
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run(["git", "grep", "-n", "-E", r"import afe|from afe", "--", "ocp", "rpb", "compare"],
                         cwd=root, capture_output=True, text=True)
    assert out.stdout == ""
    code = "import sys, compare.run.suite, compare.report.document, rpb.export, ocp.optimal.bounds; print('afe' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                          check=True).stdout.strip() == "False"
