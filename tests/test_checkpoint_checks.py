"""Checkpoints are checked on load: tensor dtypes and shapes, the metadata, a training state's contents;
every refusal is one line naming the file (and the tensor, the dtype or the field)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import rpb.train as train_mod
from afe.cli import main
from ocp.model.params import Config
from rpb import checkpoint
from rpb.imc import RpbModel
from tomlfile import write_toml

TINY = {
    "scenarios": {"n_train": 4, "n_heldout": 2, "fault_start": 10, "fault_length": 40, "fault_jitter": 8,
                  "horizon": 64},
    "rpb": {"n_states": 4, "n_neurons": 4},
    "train": {"epochs": 1, "batch": 2, "checkpoint_every": 1, "n_val": 2},
}


def _rewrite(src: Path, dst: Path, tensors=None, meta=None) -> Path:
    """``src`` written again to ``dst`` with some tensors or metadata entries replaced (None: removed)."""
    with safe_open(str(src), framework="pt") as f:
        old_meta = f.metadata()
    t = load_file(str(src))
    for k, v in (tensors or {}).items():
        t.pop(k) if v is None else t.__setitem__(k, v)
    m = dict(old_meta)
    for k, v in (meta or {}).items():
        m.pop(k) if v is None else m.__setitem__(k, v)
    save_file(t, str(dst), metadata=m)
    return dst


@pytest.fixture(scope="module")
def shipped_like(tmp_path_factory) -> Path:
    """A checkpoint of the default configuration (random weights)."""
    return checkpoint.save(tmp_path_factory.mktemp("c") / "m.safetensors", Config(), RpbModel(Config(), seed=0))


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, Path]:
    """A one-epoch tiny training run: its folder and its config file."""
    d = tmp_path_factory.mktemp("run")
    train_mod.train(Config.from_dict(TINY), d / "out", compile=False, progress=False)
    return d / "out", write_toml(d / "tiny.toml", TINY)


def test_a_tensor_of_the_wrong_dtype_is_refused_naming_file_tensor_and_dtype(shipped_like, tmp_path, capsys):
    x = load_file(str(shipped_like))["model.ren.X"]
    bad = _rewrite(shipped_like, tmp_path / "int.safetensors", {"model.ren.X": (x * 100).to(torch.int32)})
    with pytest.raises(ValueError) as exc:
        checkpoint.load_model(bad, Config())
    assert str(exc.value) == f"checkpoint {bad}: tensor model.ren.X has dtype int32, allowed: float32, float64"
    assert main(["simulate", "--controller", "rpb", "--checkpoint", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{bad}: tensor model.ren.X has dtype int32" in err
    assert not (tmp_path / "o").exists()


def test_extra_and_misshapen_tensors_are_named(shipped_like, tmp_path):
    extra = _rewrite(shipped_like, tmp_path / "extra.safetensors", {"model.ren.Z": torch.zeros(2)})
    with pytest.raises(ValueError, match=r"has tensors the model does not have: model\.ren\.Z"):
        checkpoint.load_model(extra, Config())
    wide = _rewrite(shipped_like, tmp_path / "wide.safetensors", {"model.ren.Y": torch.zeros(3, 3)})
    with pytest.raises(ValueError, match=r"tensor ren\.Y has shape \(3, 3\)"):
        checkpoint.load_model(wide, Config())


@pytest.mark.parametrize("meta, named", [
    ({"config": "{not json"}, "has corrupt metadata"),
    ({"dims": "[1, 2]"}, "has corrupt metadata: dims, config and info must be JSON objects"),
    ({"config": json.dumps({"rpb": {"n_states": -1}})}, "its stored configuration is invalid: rpb.n_states = -1"),
])
def test_errors_in_the_metadata_name_the_file(shipped_like, tmp_path, meta, named):
    bad = _rewrite(shipped_like, tmp_path / "meta.safetensors", meta=meta)
    with pytest.raises(ValueError) as exc:
        checkpoint.load_controller(bad, Config())
    assert str(bad) in str(exc.value) and named in str(exc.value)


@pytest.mark.parametrize("damage, named", [
    (lambda p: p.write_bytes(p.read_bytes()[:300]), "is corrupt or not a safetensors file"),
    (lambda p: _rewrite(p, p, {"rng.shuffle": None}), "is not a training state: it lacks the tensor rng.shuffle"),
    (lambda p: _rewrite(p, p, {"optim.0.exp_avg": None}), "lacks the tensor optim.0.exp_avg"),
    (lambda p: _rewrite(p, p, {"optim.1.exp_avg_sq": torch.zeros(1)}), "tensor optim.1.exp_avg_sq has shape (1,)"),
    (lambda p: _rewrite(p, p, {"model.ren.X": None}), "lacks the tensors model.ren.X"),
    (lambda p: _rewrite(p, p, meta={"info": json.dumps({"epoch": 1})}),
     "is not a training state: its info lacks 'best_val'"),
])
def test_a_damaged_training_state_is_one_line_on_resume(run, tmp_path, damage, named, capsys):
    src, cfg = run
    out = tmp_path / "out"
    out.mkdir()
    last = out / "last.safetensors"
    last.write_bytes((src / "last.safetensors").read_bytes())
    damage(last)
    assert main(["train", "--config", str(cfg), "--resume", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(last) in err and named in err, err


def test_a_refused_resume_names_the_field_that_differs(run, tmp_path, capsys):
    src, _ = run
    other = json.loads(json.dumps(TINY))
    other["train"]["lr"] = 0.002
    other["scenarios"]["train_seed"] = 5
    cfg = write_toml(tmp_path / "other.toml", other)
    assert main(["train", "--config", str(cfg), "--resume", "--epochs", "2", "--out", str(src),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"cannot resume {src / 'last.safetensors'}" in err
    assert "scenarios.train_seed = 0 in the checkpoint, 5 in the config" in err
    assert "train.lr = 0.001 in the checkpoint, 0.002 in the config" in err
    assert "train.epochs" not in err  # a resume may extend a run
