"""Checkpoints: round trip, and clear errors for other dimensions, another config, corrupt files."""

import json

import numpy as np
import pytest
import torch

from ocp.model.params import Config, ConfigError, DriveParams, RenParams
from rpb import checkpoint
from rpb.export import SHIPPED
from rpb.imc import RpbModel

SMALL = Config(rpb=RenParams(n_states=4, n_neurons=3))


@pytest.fixture()
def saved(tmp_path):
    model = RpbModel(SMALL, seed=3)
    return checkpoint.save(tmp_path / "m.safetensors", SMALL, model, {"epoch": 7}), model


def test_round_trip(saved):
    path, model = saved
    loaded = checkpoint.load_model(path, SMALL)
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    meta = checkpoint.load(path, SMALL).meta
    assert meta["dims"]["n_states"] == 4 and meta["info"]["epoch"] == 7
    assert meta["version"] and meta["train_seed"] == "0" and meta["scenario_seed"] == "0"


def test_other_dimensions_are_named(saved):
    path, _ = saved
    with pytest.raises(ConfigError, match=r"n_states: 4 in the checkpoint, 22 in the config"):
        checkpoint.load_model(path, Config(rpb=RenParams(n_neurons=3)))


def test_other_config_is_named(saved):
    path, _ = saved
    other = SMALL.replace(drive=DriveParams(C=5e-3))
    with pytest.raises(ConfigError, match=r"drive\.C = 0\.004 in the checkpoint, 0\.005 in the config"):
        checkpoint.load_model(path, other)


def test_corrupt_and_foreign_files(tmp_path, saved):
    path, _ = saved
    data = path.read_bytes()
    bad = tmp_path / "truncated.safetensors"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupt or not a safetensors file"):
        checkpoint.load_model(bad, SMALL)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="corrupt or not a safetensors file"):
        checkpoint.load_model(junk, SMALL)
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"a": torch.zeros(2)}, str(foreign))
    with pytest.raises(ValueError, match="not an afe-rpb checkpoint"):
        checkpoint.load_model(foreign, SMALL)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        checkpoint.load_model(tmp_path / "nope.safetensors", SMALL)


def test_tampered_tensor_shape_is_named(tmp_path, saved):
    path, _ = saved
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    tensors["model.ren.Y"] = torch.zeros(5, 5, dtype=torch.float64)
    out = tmp_path / "tampered.safetensors"
    save_file(tensors, str(out), metadata=meta)
    with pytest.raises(ValueError, match=r"ren\.Y.*\(5, 5\).*\(4, 4\)"):
        checkpoint.load_model(out, SMALL)


def test_shipped_checkpoint_matches_the_paper_preset():
    ckpt = checkpoint.load(SHIPPED, Config())
    assert ckpt.meta["dims"] == checkpoint.dims(Config())
    info = json.loads((SHIPPED.with_suffix(".json")).read_text())
    assert info["command"].startswith("afe train")


def test_gain_ren_round_trip_and_gamma_mismatch_is_named(tmp_path):
    cfg = Config(rpb=RenParams(n_states=4, n_neurons=3, gamma=0.5))
    model = RpbModel(cfg, seed=3)
    path = checkpoint.save(tmp_path / "g.safetensors", cfg, model)
    loaded = checkpoint.load_model(path, cfg)
    assert loaded.ren.gamma == 0.5
    for a, b in zip(model.ren.matrices().as_tuple(), loaded.ren.matrices().as_tuple()):
        assert torch.equal(a, b)
    with pytest.raises(ConfigError, match=r"rpb\.gamma = 0\.5 in the checkpoint, 0\.0 in the config"):
        checkpoint.load_model(path, SMALL)


def test_key_missing_from_an_older_checkpoint_counts_as_its_default(tmp_path, saved):
    path, _ = saved
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    stored = json.loads(meta["config"])
    del stored["rpb"]["gamma"]  # written before rpb.gamma existed
    old = tmp_path / "old.safetensors"
    save_file(tensors, str(old), metadata={**meta, "config": json.dumps(stored)})
    checkpoint.load_model(old, SMALL)
    with pytest.raises(ConfigError, match=r"rpb\.gamma = 0\.0 in the checkpoint, 0\.5 in the config"):
        checkpoint.load_model(old, Config(rpb=RenParams(n_states=4, n_neurons=3, gamma=0.5)))


def test_load_controller_adopts_the_checkpoints_rpb_section(tmp_path, eta0):
    """A dq-input checkpoint runs in a suite whose config has the paper's rpb section (rpb-robust)."""
    import dataclasses

    from ocp.model.scenarios import phase_drop
    from rpb.checkpoint import load_controller, save
    from compare.run.controllers import runner
    from rpb.imc import RpbModel

    base_cfg = Config()
    own = base_cfg.replace(rpb=dataclasses.replace(base_cfg.rpb, inputs="dq", init_std=0.3))
    path = save(tmp_path / "dq.safetensors", own, RpbModel(own, seed=4))
    model, got = load_controller(path, base_cfg)
    assert got.rpb == own.rpb and got.drive == base_cfg.drive
    prof = phase_drop(300, 50, 250, 1.0, "phase_b")
    traj = runner("rpb-robust")(base_cfg, prof, eta0, checkpoint=path)
    assert np.abs(traj["u"]).max() > 0.01
    other = base_cfg.replace(drive=dataclasses.replace(base_cfg.drive, C=5e-3))
    with pytest.raises(ConfigError, match="drive.C"):
        load_controller(path, other)


def test_a_checkpoint_on_another_cascade_runs_on_that_cascade(tmp_path):
    """A plug-in trained on the fault-tuned gains runs on them, from their operating point at the profile's load:
    with a zero offset it is that cascade alone (``pi-tuned-ff``), to the rounding of the two simulators."""
    import torch

    from ocp.control.cascades import TUNED_FF, gains_file
    from ocp.model.scenarios import phase_drop
    from rpb.checkpoint import load_controller, save
    from compare.run.controllers import runner
    from rpb.imc import RpbModel

    base_cfg = Config()
    own = base_cfg.replace(controller=gains_file(TUNED_FF))
    idle = RpbModel(own, seed=1)
    with torch.no_grad():
        idle.mlp.weights[-1].zero_()
        idle.mlp.biases[-1].zero_()
    path = save(tmp_path / "ff.safetensors", own, idle)
    _, got = load_controller(path, base_cfg)
    assert got.controller == own.controller and got.controller != base_cfg.controller
    prof = phase_drop(400, 100, 300, 1.0, "phase_a", load=0.4)
    traj = runner("rpb-robust")(base_cfg, prof, np.full(10, np.nan), checkpoint=path)  # eta0 gives way
    ref = runner("pi-tuned-ff")(base_cfg, prof, None)
    assert np.abs(traj["u"]).max() == 0.0
    np.testing.assert_allclose(traj["eta"], ref["eta"], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", ["robust-stage1", "robust"])
def test_shipped_robust_checkpoints_are_their_configs_on_the_pi_tuned_ff_cascade(name):
    """Each robust checkpoint belongs to its shipped TOML (every section a model depends on), and that
    TOML's cascade is pi-tuned-ff's, gain for gain (the two files hold one set of gains twice)."""
    from ocp.model.params import load_config
    from ocp.control.cascades import TUNED_FF, gains_file
    from rpb.export import ROBUST

    toml = ROBUST.parent / f"{name}.toml"
    cfg = load_config(toml)
    assert cfg.controller == gains_file(TUNED_FF)
    checkpoint.load(ROBUST.parent / f"{name}.safetensors", cfg, ("drive", "controller", "loss", "rpb"))
