"""BPTT training of rPB on the paper's fault set (``afe train``).

One epoch is one pass over the training faults in mini-batches of
``train.batch`` samples (shuffled with a seeded generator; the defaults, 100
of the 300 faults, give three Adam steps per epoch). The learning rate is ``train.lr``
or, with ``train.lr_schedule = 'cosine'``, decays from it to ``train.lr_min``
over the Adam steps of the ``train.epochs`` the run was started with
(:func:`learning_rate`; epochs added by a resume beyond them run at
``lr_min``). The loss is the spec's, the mean
over steps 1..T and samples (:mod:`ocp.loss`). After every epoch the
controller is validated on the first ``train.n_val`` held-out faults (never
on training faults) and the best one so far is written to ``best.safetensors``.
Every ``train.checkpoint_every`` epochs and at the end the whole training
state (model, Adam state, RNG state, epoch, best, history) goes to
``last.safetensors``; ``resume`` continues from it and gives bit for bit the
run that was never interrupted (same machine, same thread count).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from ocp.params import Config, ConfigError, config_hash
from ocp.scenarios import fault_set
from ocp.steady_state import operating_point

from . import checkpoint
from .imc import Batch, RpbModel, StepFn, make_batch, make_step, rollout

__all__ = ["TRAIN_SECTIONS", "DivergedError", "TrainResult", "learning_rate", "train"]

#: sections a training run depends on (a resume must match them; ``train.epochs`` may change)
TRAIN_SECTIONS = ("drive", "controller", "loss", "scenarios", "rpb", "train")
TERMS = ("nom", "v", "i")
#: sections an ``init`` checkpoint must match
INIT_SECTIONS = ("drive", "controller", "rpb")
#: training precision: float32 runs the compiled step ~1.4x faster than float64 (benchmarks/train_step.py);
#: checkpoints keep these float32 weights, and the CasADi benchmark evaluates them in float64
TRAIN_DTYPE = torch.float32


class DivergedError(ValueError):
    """The training loss became NaN or infinite."""


@dataclass(frozen=True)
class TrainResult:
    """Where the run wrote its files and what it reached."""

    best_path: Path
    last_path: Path
    epochs: int
    best_epoch: int
    best_val: float
    seconds: float
    history: list[dict[str, Any]]


def learning_rate(step: int, total: int, lr: float, lr_min: float) -> float:
    """Cosine decay: ``lr`` at Adam step 0, ``lr_min`` at step ``total`` and after."""
    frac = min(step / total, 1.0) if total > 0 else 1.0
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * frac))


def _resume_key(cfg: Config) -> str:
    """Hash of the training-relevant config, ``train.epochs`` left out (a resume may extend a run)."""
    data = cfg.to_dict()
    data["train"] = {k: v for k, v in data["train"].items() if k != "epochs"}
    return config_hash(Config.from_dict(data), TRAIN_SECTIONS)


def _optim_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], str]:
    sd = opt.state_dict()
    tensors = {f"optim.{i}.{k}": v for i, st in sd["state"].items() for k, v in st.items()}
    return tensors, json.dumps(sd["param_groups"])


def _load_optim(opt: torch.optim.Optimizer, ckpt: checkpoint.Checkpoint, groups: str) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, v in ckpt.group("optim").items():
        i, key = name.split(".", 1)
        state.setdefault(int(i), {})[key] = v
    opt.load_state_dict({"state": state, "param_groups": json.loads(groups)})


def _evaluate(model: RpbModel, batch: Batch, step: StepFn, unroll: int) -> float:
    with torch.no_grad():
        return float(rollout(model, batch, step, unroll).loss)


def train(cfg: Config, out: str | Path, *, resume: bool = False, epochs: int | None = None,
          init: str | Path | None = None, compile: bool = True, progress: bool = True) -> TrainResult:
    """Train rPB and write ``best.safetensors`` and ``last.safetensors`` under ``out``.

    Parameters
    ----------
    cfg : configuration (``train`` section: epochs, lr, batch, seed, checkpoint_every, n_val,
        threads, unroll)
    out : output folder
    resume : continue from ``out/last.safetensors``
    init : start from the weights of this checkpoint instead of the seeded initialisation, with a
        fresh optimizer and schedule (fine-tuning; same drive, controller and rpb sections, the loss
        may differ)
    epochs : stop after this many epochs in all (default ``train.epochs``); the learning-rate
        schedule stays the one of ``train.epochs`` (of the original run when resuming)
    compile : ``torch.compile`` the step (fast; off in tests, where compiling costs more than it saves)
    progress : show a tqdm bar with the loss terms

    Raises
    ------
    DivergedError naming the epoch when the loss is NaN or infinite; ConfigError when a resume
    does not match the run it continues.
    """
    tp = cfg.train
    n_epochs = tp.epochs if epochs is None else epochs
    if n_epochs < 1:
        raise ConfigError(f"epochs = {n_epochs} is invalid: must be an integer >= 1")
    out = Path(out)
    last_path, best_path = out / "last.safetensors", out / "best.safetensors"
    torch.set_num_threads(tp.threads)
    dtype = TRAIN_DTYPE
    eta0 = operating_point(cfg)
    train_set = make_batch(cfg, fault_set(cfg, "train"), eta0).to(dtype)
    heldout = fault_set(cfg, "heldout")
    if tp.n_val > len(heldout):
        raise ConfigError(f"train.n_val = {tp.n_val} is invalid: the held-out set has {len(heldout)} faults")
    val_set = make_batch(cfg, heldout[:tp.n_val], eta0).to(dtype)
    n = train_set.eta0.shape[1]
    batch_size = min(tp.batch, n)
    steps_per_epoch = -(-n // batch_size)

    if resume and init is not None:
        raise ConfigError("--init starts a new run from a checkpoint's weights; --resume continues one: not both")
    model = RpbModel(cfg, seed=tp.seed)
    if init is not None:
        # the loss may differ (fine-tuning on another loss); the model it acts in may not
        model.load_state_dict(checkpoint.load_model(init, cfg, INIT_SECTIONS).state_dict())
    model = model.to(dtype)
    opt = torch.optim.Adam(model.parameters(), lr=tp.lr)
    shuffle = torch.Generator().manual_seed(tp.seed + 1)
    start, best_val, best_epoch, history, elapsed = 0, float("inf"), -1, [], 0.0
    schedule_epochs = tp.epochs
    if resume:
        ckpt = checkpoint.load(last_path, cfg)
        info = ckpt.meta["info"]
        if info.get("resume_key") != _resume_key(cfg):
            raise ConfigError(f"{last_path} belongs to a run with another configuration (scenarios, rpb or "
                              f"train sections differ); start a new run with --out elsewhere")
        model.load_state_dict(ckpt.group("model"))
        _load_optim(opt, ckpt, info["param_groups"])
        shuffle.set_state(ckpt.tensors["rng.shuffle"])
        start, best_val, best_epoch = info["epoch"], info["best_val"], info["best_epoch"]
        history, elapsed = info["history"], info["seconds"]
        schedule_epochs = info["schedule_epochs"]
        if start >= n_epochs:
            raise ConfigError(f"{last_path} already has {start} epochs; pass --epochs N with N > {start} "
                              f"to train further")

    unroll = tp.unroll if train_set.d.shape[0] % tp.unroll == 0 else 1
    step = make_step(cfg, compile=compile, dtype=dtype, unroll=unroll)
    val_step = make_step(cfg, compile=compile, dtype=dtype, unroll=unroll)

    def save_state(epoch: int) -> None:
        tensors, groups = _optim_tensors(opt)
        tensors["rng.shuffle"] = shuffle.get_state()
        info = {"epoch": epoch, "best_val": best_val, "best_epoch": best_epoch, "history": history,
                "seconds": elapsed, "param_groups": groups, "resume_key": _resume_key(cfg),
                "schedule_epochs": schedule_epochs, "init": str(init) if init is not None else None}
        checkpoint.save(last_path, cfg, model, info, tensors)

    bar = tqdm(range(start, n_epochs), initial=start, total=n_epochs, disable=not progress, desc="train",
               unit="epoch", dynamic_ncols=True)
    for epoch in bar:
        t0 = time.perf_counter()
        perm = torch.randperm(n, generator=shuffle)
        sums = torch.zeros(3, dtype=dtype)
        for j, k in enumerate(range(0, n, batch_size)):
            lr = tp.lr if tp.lr_schedule == "constant" else learning_rate(
                epoch * steps_per_epoch + j, schedule_epochs * steps_per_epoch, tp.lr, tp.lr_min)
            for group in opt.param_groups:
                group["lr"] = lr
            idx = perm[k:k + batch_size]
            res = rollout(model, train_set.select(idx), step, unroll)
            loss = res.loss
            if not torch.isfinite(loss):
                raise DivergedError(f"the training loss became {float(loss.detach())} at epoch {epoch + 1} "
                                    f"(samples {k}..{k + len(idx) - 1}); the last checkpoint is {last_path}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sums += res.loss_terms.detach() * len(idx)
        terms = (sums / n).tolist()
        val = _evaluate(model, val_set, val_step, unroll)
        if not torch.isfinite(torch.tensor(val)):
            raise DivergedError(f"the validation loss became {val} at epoch {epoch + 1}; "
                                f"the last checkpoint is {last_path}")
        elapsed += time.perf_counter() - t0
        if val < best_val:
            best_val, best_epoch = val, epoch + 1
            checkpoint.save(best_path, cfg, model, {"epoch": epoch + 1, "val": val, "train_terms": terms})
        history.append({"epoch": epoch + 1, **dict(zip(TERMS, terms)), "val": val, "lr": lr})
        bar.set_postfix(nom=f"{terms[0]:.3g}", v=f"{terms[1]:.3g}", i=f"{terms[2]:.3g}", val=f"{val:.4g}",
                        lr=f"{lr:.2g}", best=f"{best_val:.4g}@{best_epoch}")
        if (epoch + 1) % tp.checkpoint_every == 0 or epoch + 1 == n_epochs:
            save_state(epoch + 1)
    bar.close()
    return TrainResult(best_path, last_path, n_epochs, best_epoch, best_val, elapsed, history)
