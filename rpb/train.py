"""BPTT training of rPB (``afe train``) on the paper's fault set or, with
``scenarios.train_set = 'robust'``, on the robust one (:func:`ocp.model.scenarios.fault_set`).

The run is a :class:`Trainer` stepped through its named steps (start or
restore, then per epoch train, validate, record, save). One epoch is one pass over the training faults in mini-batches of
``train.batch`` samples (shuffled with a seeded generator; the defaults, 100
of the 300 faults, give three Adam steps per epoch). The learning rate is ``train.lr``
or, with ``train.lr_schedule = 'cosine'``, decays from it to ``train.lr_min``
over the Adam steps of the ``train.epochs`` the run was started with
(:func:`learning_rate`; epochs added by a resume beyond them run at
``lr_min``). The loss is that of ``docs/model.md``, the mean
over steps 1..T and samples (:mod:`ocp.model.loss`). After every epoch the
controller is validated on the first ``train.n_val`` held-out faults (never
on training faults) and the best one so far is written to ``best.safetensors``.
Every ``train.checkpoint_every`` epochs and at the end the whole training
state (model, Adam state, RNG state, epoch, best, history) goes to
``last.safetensors``; ``resume`` continues from it and gives bit for bit the
run that was never interrupted (same machine, same thread count, same
number of processes). With ``nproc`` > 1 (or under ``torchrun``) the processes
share every mini-batch (:mod:`rpb.distributed`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from ocp.model.closed_loop import DivergedError
from ocp.model.params import Config, ConfigError, config_hash
from ocp.model.scenarios import fault_set

from . import checkpoint
from .distributed import SINGLE, Group, from_env, spawn
from .imc import RpbModel, make_batch, make_step, n_terms, rollout

__all__ = ["TRAIN_SECTIONS", "DivergedError", "TrainResult", "Trainer", "device_of", "learning_rate", "train"]

#: sections a training run depends on (a resume must match them; ``train.epochs`` may change)
TRAIN_SECTIONS = ("drive", "controller", "loss", "scenarios", "rpb", "train")
TERMS = ("nom", "v", "i", "worse")
#: sections an ``init`` checkpoint must match
INIT_SECTIONS = ("drive", "controller", "rpb")
#: training precision: float32 runs the compiled step ~1.4x faster than float64 (benchmarks/train_step.py);
#: checkpoints keep these float32 weights, and the CasADi benchmark evaluates them in float64
TRAIN_DTYPE = torch.float32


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


def device_of(name: str) -> torch.device:
    """The torch device ``name`` ('cpu' or 'cuda[:N]'); a ConfigError where torch cannot use it here."""
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"device {name!r} is invalid: must be 'cpu' or 'cuda' (or 'cuda:N')") from None
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"device {name!r} is invalid: must be 'cpu' or 'cuda' (or 'cuda:N')")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r}: torch {torch.__version__} has no CUDA device here "
                          "(torch.cuda.is_available() is False); train on the CPU (--device cpu)")
    return device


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


@dataclass
class _State:
    """What a run carries from epoch to epoch (and what ``last.safetensors`` stores)."""

    model: RpbModel
    opt: torch.optim.Optimizer
    shuffle: torch.Generator
    epoch: int = 0
    best_val: float = float("inf")
    best_epoch: int = -1
    history: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    schedule_epochs: int = 0


class Trainer:
    """One training run in named steps: :meth:`start` (or :meth:`restore`), then per epoch
    :meth:`train_epoch`, :meth:`validate` and :meth:`record`.

    In a process group (:mod:`rpb.distributed`) every process runs the same
    steps on its slice of each mini-batch; only the main process writes files.
    """

    def __init__(self, cfg: Config, out: Path, *, init: str | Path | None = None, compile: bool = True,
                 group: Group = SINGLE, device: str = "cpu", graphs: bool | None = None) -> None:
        tp = cfg.train
        self.cfg, self.init, self.group = cfg, init, group
        self.device = device_of(device)
        # the device path: the step captured as a graph (CUDA graphs on a GPU, eager elsewhere)
        graphs = self.device.type == "cuda" if graphs is None else graphs
        self.last_path, self.best_path = out / "last.safetensors", out / "best.safetensors"
        torch.set_num_threads(tp.threads)
        robust = cfg.scenarios.train_set == "robust"
        heldout = fault_set(cfg, "robust_heldout" if robust else "heldout")
        if tp.n_val > len(heldout):
            raise ConfigError(f"train.n_val = {tp.n_val} is invalid: the held-out set has {len(heldout)} faults")
        self.train_set = make_batch(cfg, fault_set(cfg, "robust" if robust else "train")).to(TRAIN_DTYPE, self.device)
        self.val_set = make_batch(cfg, heldout[:tp.n_val]).to(TRAIN_DTYPE, self.device)
        self.n = self.train_set.eta0.shape[1]
        self.batch_size = min(tp.batch, self.n)
        self.steps_per_epoch = -(-self.n // self.batch_size)
        self.unroll = tp.unroll if self.train_set.d.shape[0] % tp.unroll == 0 else 1
        kw = {"compile": compile, "dtype": TRAIN_DTYPE, "unroll": self.unroll, "device": self.device,
              "graphs": graphs}
        self.step, self.val_step = make_step(cfg, **kw), make_step(cfg, **kw)

    def start(self) -> _State:
        """A new run: the seeded initialisation (or ``init``'s weights), a fresh Adam state."""
        tp = self.cfg.train
        model = RpbModel(self.cfg, seed=tp.seed)
        if self.init is not None:
            # the loss may differ (fine-tuning on another loss); the model it acts in may not
            # the window too (its settings are not weights)
            model.load_state_dict(checkpoint.load_model(self.init, self.cfg, INIT_SECTIONS,
                                                        checkpoint.WINDOW_KEYS).state_dict())
        model = model.to(dtype=TRAIN_DTYPE, device=self.device)
        opt = torch.optim.Adam(model.parameters(), lr=tp.lr)
        return _State(model, opt, torch.Generator().manual_seed(tp.seed + 1), schedule_epochs=tp.epochs)

    def restore(self) -> _State:
        """The run saved in ``last.safetensors`` (a ConfigError when its configuration differs)."""
        state = self.start()
        ckpt = checkpoint.load(self.last_path, self.cfg)
        info = ckpt.meta["info"]
        if info.get("resume_key") != _resume_key(self.cfg):
            raise ConfigError(f"{self.last_path} belongs to a run with another configuration (scenarios, rpb or "
                              f"train sections differ); start a new run with --out elsewhere")
        state.model.load_state_dict(ckpt.group("model"))
        _load_optim(state.opt, ckpt, info["param_groups"])
        state.shuffle.set_state(ckpt.tensors["rng.shuffle"])
        state.epoch, state.best_val, state.best_epoch = info["epoch"], info["best_val"], info["best_epoch"]
        state.history, state.seconds = info["history"], info["seconds"]
        state.schedule_epochs = info["schedule_epochs"]
        return state

    def lr(self, state: _State, j: int) -> float:
        """The learning rate of mini-batch ``j`` of the current epoch."""
        tp = self.cfg.train
        if tp.lr_schedule == "constant":
            return tp.lr
        return learning_rate(state.epoch * self.steps_per_epoch + j, state.schedule_epochs * self.steps_per_epoch,
                             tp.lr, tp.lr_min)

    def adam_step(self, state: _State, idx: Tensor, lr: float) -> Tensor:
        """Forward, backward and one Adam step on the mini-batch ``idx``; its loss terms (summed over it)."""
        for group in state.opt.param_groups:
            group["lr"] = lr
        mine = self.group.shard(idx)
        res = rollout(state.model, self.train_set.select(mine), self.step, self.unroll, n_total=len(idx))
        state.opt.zero_grad(set_to_none=True)
        if self.group.world == 1:
            self._check(res.loss, state, idx)
            res.loss.backward()
            terms = res.loss_terms.detach()
        else:
            res.loss.backward()
            terms = res.loss_terms.detach().clone()
            grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in state.model.parameters()]
            self.group.all_sum([*grads, terms])
            for p, g in zip(state.model.parameters(), grads):
                p.grad = g
            self._check(terms.sum(), state, idx)
        state.opt.step()
        return terms * len(idx)

    def _check(self, loss: Tensor, state: _State, idx: Tensor) -> None:
        if not torch.isfinite(loss):
            k = int(idx.min())
            raise DivergedError(f"the training loss became {float(loss.detach())} at epoch {state.epoch + 1} "
                                f"(samples {k}..{k + len(idx) - 1}); the last checkpoint is {self.last_path}")

    def train_epoch(self, state: _State) -> tuple[list[float], float]:
        """One pass over the training set in shuffled mini-batches: mean loss terms and the last lr."""
        perm = torch.randperm(self.n, generator=state.shuffle).to(self.device)
        sums = torch.zeros(n_terms(self.cfg), dtype=TRAIN_DTYPE, device=self.device)
        lr = self.cfg.train.lr
        for j, k in enumerate(range(0, self.n, self.batch_size)):
            lr = self.lr(state, j)
            sums += self.adam_step(state, perm[k:k + self.batch_size], lr)
        return (sums / self.n).tolist(), lr

    def validate(self, state: _State) -> float:
        """The loss on the validation faults (no gradients), a DivergedError when not finite."""
        idx = torch.arange(self.val_set.eta0.shape[1], device=self.device)
        with torch.no_grad():
            res = rollout(state.model, self.val_set.select(self.group.shard(idx)), self.val_step, self.unroll,
                          n_total=len(idx))
            total = res.loss_terms.clone()
        self.group.all_sum([total])
        val = float(total.sum())
        if not math.isfinite(val):
            raise DivergedError(f"the validation loss became {val} at epoch {state.epoch + 1}; "
                                f"the last checkpoint is {self.last_path}")
        return val

    def record(self, state: _State, terms: list[float], val: float, lr: float, seconds: float) -> None:
        """Close the epoch: history, the best checkpoint when ``val`` improved."""
        state.epoch += 1
        state.seconds += seconds
        if val < state.best_val:
            state.best_val, state.best_epoch = val, state.epoch
            if self.group.main:
                checkpoint.save(self.best_path, self.cfg, state.model,
                                {"epoch": state.epoch, "val": val, "train_terms": terms})
        state.history.append({"epoch": state.epoch, **dict(zip(TERMS, terms)), "val": val, "lr": lr})

    def save_last(self, state: _State) -> None:
        """The whole training state to ``last.safetensors`` (main process)."""
        if not self.group.main:
            return
        tensors, groups = _optim_tensors(state.opt)
        tensors["rng.shuffle"] = state.shuffle.get_state()
        info = {"epoch": state.epoch, "best_val": state.best_val, "best_epoch": state.best_epoch,
                "history": state.history, "seconds": state.seconds, "param_groups": groups,
                "resume_key": _resume_key(self.cfg), "schedule_epochs": state.schedule_epochs,
                "init": str(self.init) if self.init is not None else None, "nproc": self.group.world}
        checkpoint.save(self.last_path, self.cfg, state.model, info, tensors)


def _result(trainer_out: Path, n_epochs: int) -> TrainResult:
    """The :class:`TrainResult` of the run saved under ``trainer_out`` (what a spawned run reports back)."""
    info = json.loads(checkpoint._read(trainer_out / "last.safetensors")[1]["info"])
    return TrainResult(trainer_out / "best.safetensors", trainer_out / "last.safetensors", n_epochs,
                       info["best_epoch"], info["best_val"], info["seconds"], info["history"])


def _run(group: Group, cfg: Config, out: Path, resume: bool, n_epochs: int, init: str | Path | None,
         compile: bool, progress: bool, device: str = "cpu") -> TrainResult:
    trainer = Trainer(cfg, out, init=init, compile=compile, group=group, device=device)
    state = trainer.restore() if resume else trainer.start()
    if state.epoch >= n_epochs:
        raise ConfigError(f"{trainer.last_path} already has {state.epoch} epochs; pass --epochs N with N > "
                          f"{state.epoch} to train further")
    bar = tqdm(range(state.epoch, n_epochs), initial=state.epoch, total=n_epochs, desc="train", unit="epoch",
               disable=not (progress and group.main), dynamic_ncols=True)
    for _ in bar:
        t0 = time.perf_counter()
        terms, lr = trainer.train_epoch(state)
        val = trainer.validate(state)
        trainer.record(state, terms, val, lr, time.perf_counter() - t0)
        bar.set_postfix(nom=f"{terms[0]:.3g}", v=f"{terms[1]:.3g}", i=f"{terms[2]:.3g}", val=f"{val:.4g}",
                        lr=f"{lr:.2g}", best=f"{state.best_val:.4g}@{state.best_epoch}")
        if state.epoch % cfg.train.checkpoint_every == 0 or state.epoch == n_epochs:
            trainer.save_last(state)
    bar.close()
    group.barrier()
    return TrainResult(trainer.best_path, trainer.last_path, n_epochs, state.best_epoch, state.best_val,
                       state.seconds, state.history)


def train(cfg: Config, out: str | Path, *, resume: bool = False, epochs: int | None = None,
          init: str | Path | None = None, compile: bool = True, progress: bool = True,
          nproc: int = 1, device: str = "cpu") -> TrainResult:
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
    nproc : processes on this machine that share each mini-batch (:mod:`rpb.distributed`, gloo), each
        with ``train.threads`` threads; the weights equal the one-process run's to float32 rounding.
        Under ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) the run joins that group instead
        and ``nproc`` must be 1.
    device : 'cpu' (the default path: the step compiled for the CPU) or 'cuda' (the batches, the model and
        the Adam state on the GPU, the step compiled and captured as CUDA graphs, :func:`rpb.imc.captured`;
        one process)

    Raises
    ------
    DivergedError naming the epoch when the loss is NaN or infinite; ConfigError when a resume
    does not match the run it continues.
    """
    n_epochs = cfg.train.epochs if epochs is None else epochs
    if n_epochs < 1:
        raise ConfigError(f"epochs = {n_epochs} is invalid: must be an integer >= 1")
    if nproc < 1:
        raise ConfigError(f"nproc = {nproc} is invalid: must be an integer >= 1")
    if resume and init is not None:
        raise ConfigError("--init starts a new run from a checkpoint's weights; --resume continues one: not both")
    out = Path(out)
    group = from_env()
    if group.world > 1 and nproc > 1:
        raise ConfigError(f"nproc = {nproc} under torchrun (WORLD_SIZE = {group.world}): torchrun starts the "
                          f"processes (--nproc-per-node); leave --nproc at 1")
    if device_of(device).type != "cpu" and (nproc > 1 or group.world > 1):
        raise ConfigError(f"device {device!r} trains in one process: leave --nproc at 1 and do not use torchrun")
    if nproc == 1:
        return _run(group, cfg, out, resume, n_epochs, init, compile, progress, device)
    spawn(_run, nproc, cfg, out, resume, n_epochs, init, compile, progress)
    return _result(out, n_epochs)
