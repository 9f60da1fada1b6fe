"""Training: a resumed run equals the uninterrupted one bit for bit; NaN stops with the epoch named; CLI."""

import dataclasses
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import rpb.train as train_mod
from afe.cli import main
from ocp.model.params import Config, ConfigError
from rpb.imc import Rollout
from tomlfile import write_toml

TINY = {
    "scenarios": {"n_train": 4, "n_heldout": 2, "fault_start": 10, "fault_length": 40, "fault_jitter": 8,
                  "horizon": 64},
    "rpb": {"n_states": 4, "n_neurons": 4},
    "train": {"epochs": 3, "batch": 2, "checkpoint_every": 1, "n_val": 2},
}


@pytest.fixture(scope="module")
def tiny():
    return Config.from_dict(TINY)


def test_resume_gives_the_uninterrupted_run(tiny, tmp_path):
    full = train_mod.train(tiny, tmp_path / "full", compile=False, progress=False)
    train_mod.train(tiny, tmp_path / "cut", epochs=2, compile=False, progress=False)  # "killed" after epoch 2
    resumed = train_mod.train(tiny, tmp_path / "cut", resume=True, compile=False, progress=False)
    assert resumed.history == full.history
    for name in ("last.safetensors", "best.safetensors"):
        a, b = load_file(str(tmp_path / "full" / name)), load_file(str(tmp_path / "cut" / name))
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a), name
    assert full.history[-1]["v"] < full.history[0]["v"]  # it learns


def test_nan_loss_stops_naming_the_epoch(tiny, tmp_path, monkeypatch):
    real = train_mod.rollout
    calls = {"n": 0}

    def poisoned(model, batch, step, unroll=1, keep=False, n_total=None):
        res = real(model, batch, step, unroll, keep, n_total)
        calls["n"] += 1
        if torch.is_grad_enabled() and calls["n"] > 3:  # epoch 2, second mini-batch
            return Rollout(res.loss_terms * float("nan"))
        return res

    monkeypatch.setattr(train_mod, "rollout", poisoned)
    with pytest.raises(train_mod.DivergedError, match="became nan at epoch 2"):
        train_mod.train(tiny, tmp_path / "nan", compile=False, progress=False)


def test_cli_refuses_to_overwrite_and_resume_needs_more_epochs(tmp_path, capsys):
    cfg_file = tmp_path / "tiny.toml"
    lines = []
    for sec, table in TINY.items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {v}" for k, v in table.items()]
    cfg_file.write_text("\n".join(lines) + "\n")
    out = tmp_path / "run"
    out.mkdir()
    (out / "last.safetensors").write_bytes(b"x")
    assert main(["train", "--config", str(cfg_file), "--out", str(out), "--epochs", "1", "--no-progress"]) == 2
    assert "use --resume" in capsys.readouterr().err
    assert main(["train", "--config", str(cfg_file), "--out", str(out), "--resume", "--no-progress"]) == 2
    assert "corrupt" in capsys.readouterr().err
    assert Path(out / "last.safetensors").read_bytes() == b"x"


def test_learning_rate_decays_along_a_cosine_and_resume_keeps_it(tiny, tmp_path):
    lr = [train_mod.learning_rate(k, 10, 1e-3, 1e-5) for k in range(13)]
    assert lr[0] == pytest.approx(1e-3) and lr[10] == pytest.approx(1e-5) and lr[12] == pytest.approx(1e-5)
    assert lr[5] == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert all(a > b for a, b in zip(lr[:10], lr[1:11]))
    # 3 epochs of 2 Adam steps: the last epoch's last step is step 5 of 6
    cosine = tiny.replace(train=dataclasses.replace(tiny.train, lr_schedule="cosine"))
    res = train_mod.train(cosine, tmp_path / "cosine", compile=False, progress=False)
    assert res.history[-1]["lr"] == pytest.approx(train_mod.learning_rate(5, 6, tiny.train.lr, tiny.train.lr_min))
    cut = train_mod.train(cosine, tmp_path / "cut", epochs=2, compile=False, progress=False)
    assert cut.history == res.history[:2]
    resumed = train_mod.train(cosine, tmp_path / "cut", resume=True, compile=False, progress=False)
    assert resumed.history == res.history
    const = train_mod.train(tiny, tmp_path / "const", epochs=1, compile=False, progress=False)
    assert const.history[0]["lr"] == tiny.train.lr


def test_init_starts_from_the_checkpoint_weights(tiny, tmp_path):
    first = train_mod.train(tiny, tmp_path / "first", epochs=2, compile=False, progress=False)
    best_val = first.best_val
    # with a vanishing learning rate the first validation is the checkpoint's own
    still = tiny.replace(train=dataclasses.replace(tiny.train, lr=1e-12))
    res = train_mod.train(still, tmp_path / "init", epochs=1, init=first.best_path, compile=False, progress=False)
    assert res.history[0]["val"] == pytest.approx(best_val, rel=1e-5)
    fresh = train_mod.train(still, tmp_path / "fresh", epochs=1, compile=False, progress=False)
    assert fresh.history[0]["val"] != pytest.approx(best_val, rel=1e-3)
    with pytest.raises(ConfigError, match="not both"):
        train_mod.train(tiny, tmp_path / "first", resume=True, init=first.best_path, compile=False, progress=False)
    other = tiny.replace(rpb=dataclasses.replace(tiny.rpb, n_states=3))
    with pytest.raises(ConfigError, match="other model dimensions"):
        train_mod.train(other, tmp_path / "other", epochs=1, init=first.best_path, compile=False, progress=False)


def test_bad_lr_schedule_is_named():
    with pytest.raises(ConfigError, match="train.lr_schedule = 'linear' is invalid"):
        Config.from_dict({"train": {"lr_schedule": "linear"}})


def test_init_accepts_another_loss_not_another_drive(tiny, tmp_path):
    first = train_mod.train(tiny, tmp_path / "first", epochs=1, compile=False, progress=False)
    # another loss and another seed: a run that ignored --init would start from another random draw
    sharper = tiny.replace(loss=dataclasses.replace(tiny.loss, alpha_v=10 * tiny.loss.alpha_v),
                           train=dataclasses.replace(tiny.train, seed=1))
    res = train_mod.train(sharper, tmp_path / "sharper", epochs=1, init=first.best_path, compile=False,
                          progress=False)
    a, b = load_file(str(first.best_path)), load_file(str(res.best_path))
    assert a.keys() == b.keys()
    moved = max(float((a[k] - b[k]).abs().max()) for k in a)
    # it starts from the checkpoint's weights: one epoch of Adam moves each by at most ~lr per step
    steps = -(-tiny.scenarios.n_train // tiny.train.batch)
    assert 0.0 < moved <= 1.5 * steps * tiny.train.lr
    stiffer = tiny.replace(drive=dataclasses.replace(tiny.drive, C=1.1 * tiny.drive.C))
    with pytest.raises(ConfigError, match=r"drive\.C = "):
        train_mod.train(stiffer, tmp_path / "stiffer", epochs=1, init=first.best_path, compile=False,
                        progress=False)


def test_resume_without_epochs_continues_to_the_original_count(tiny, tmp_path, capsys, monkeypatch):
    # a run started for 2 epochs (--epochs 2 over a config of 3) and killed after its first
    real = train_mod.train
    started = dataclasses.replace(tiny, train=dataclasses.replace(tiny.train, epochs=2))
    real(started, tmp_path / "run", epochs=1, compile=False, progress=False)
    monkeypatch.setattr(train_mod, "train", lambda *a, **kw: real(*a, **{**kw, "compile": False}))
    conf = write_toml(tmp_path / "tiny.toml", TINY)
    assert main(["train", "--config", str(conf), "--out", str(tmp_path / "run"), "--resume", "--no-progress",
                 "--json"]) == 0
    assert '"epochs": 2' in capsys.readouterr().out


def test_run_killed_before_its_first_checkpoint_says_how_to_restart(tmp_path, capsys):
    conf = write_toml(tmp_path / "tiny.toml", TINY)
    out = tmp_path / "run"
    out.mkdir()
    (out / "best.safetensors").write_bytes(b"x")  # validated once, then killed before last.safetensors
    assert main(["train", "--config", str(conf), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "stopped before its first checkpoint" in err and "--force" in err and "--resume" not in err
    assert main(["train", "--config", str(conf), "--out", str(out), "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "cannot resume" in err and "last.safetensors does not exist" in err and "--force" in err


def test_the_training_state_is_saved_every_epoch_by_default():
    assert Config().train.checkpoint_every == 1


def test_two_processes_take_the_one_process_steps_and_resume_without_loss(tiny, tmp_path):
    """``nproc = 2``: each process simulates half of every mini-batch, the gradients are summed (gloo);
    the weights after each epoch equal the one-process run's to float32 rounding, and a resumed two-process
    run is the uninterrupted one bit for bit."""
    one = train_mod.train(tiny, tmp_path / "one", compile=False, progress=False)
    two = train_mod.train(tiny, tmp_path / "two", compile=False, progress=False, nproc=2)
    a, b = load_file(str(tmp_path / "one" / "last.safetensors")), load_file(str(tmp_path / "two" / "last.safetensors"))
    for k in a:
        if k.startswith("model."):
            assert torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6), k
    for h1, h2 in zip(one.history, two.history):
        assert h1["val"] == pytest.approx(h2["val"], rel=1e-4)
    train_mod.train(tiny, tmp_path / "cut", epochs=2, compile=False, progress=False, nproc=2)
    resumed = train_mod.train(tiny, tmp_path / "cut", resume=True, compile=False, progress=False, nproc=2)
    assert resumed.history == two.history
    c = load_file(str(tmp_path / "cut" / "last.safetensors"))
    assert all(torch.equal(b[k], c[k]) for k in b)


def test_device_is_validated():
    with pytest.raises(ConfigError, match="device 'tpu' is invalid: must be 'cpu' or 'cuda'"):
        train_mod.device_of("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="device 'cuda': torch .* has no CUDA device here"):
            train_mod.device_of("cuda")


@pytest.mark.slow
def test_the_device_path_gives_the_cpu_losses_to_float32_rounding(tiny, tmp_path):
    """The device path of ``afe train --device cuda`` (batches, model and Adam state moved to the device, the
    step through :func:`rpb.imc.captured`, which runs it eager where there is no CUDA), here on the CPU,
    against the CPU path as ``afe train`` runs it (the step compiled for the CPU): two epochs, float32."""
    cpu = train_mod.train(tiny, tmp_path / "cpu", epochs=2, progress=False)
    trainer = train_mod.Trainer(tiny, tmp_path / "dev", device="cpu", graphs=True)
    assert trainer.step.fn.__name__ in ("step", "step_worse")  # eager: no CUDA here
    state = trainer.start()
    for epoch in range(2):
        terms, _ = trainer.train_epoch(state)
        want = cpu.history[epoch]
        for name, value in zip(train_mod.TERMS, terms):
            assert value == pytest.approx(want[name], rel=1e-4, abs=1e-12), (epoch, name)
        assert trainer.validate(state) == pytest.approx(want["val"], rel=1e-4)
        state.epoch += 1
