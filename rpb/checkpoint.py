"""rPB checkpoints: safetensors files with a metadata block; no pickle anywhere.

A checkpoint holds the model's tensors (``model.*``) and, for a training
state, the Adam state (``optim.*``) and the shuffling RNG (``rng.shuffle``).
Its metadata (string to string, JSON values) records the format, the model
dimensions, the config hash of the sections the controller depends on
(``drive``, ``controller``, ``loss``, ``rpb``) with those sections in full
(so that a mismatch can be named), the package version and the training
seeds. Loading checks all of it and raises :class:`ocp.model.params.ConfigError`
(a ValueError) naming what does not match. A key that the stored sections
lack was added to the config after the checkpoint was written and counts as
its default (a new key's default keeps the earlier model, e.g. ``rpb.gamma =
0``: the contracting REN).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from ocp.runtime.atomic import atomic_write
from ocp.model.params import Config, ConfigError, config_hash

from .imc import N_MLP_IN, N_REN_IN, RpbModel

__all__ = ["FORMAT", "MODEL_SECTIONS", "WINDOW_KEYS", "DTYPES", "STATE_INFO", "Checkpoint", "dims", "save", "load",
           "load_model", "load_controller", "check_training_state", "differences"]

FORMAT = "afe-rpb-checkpoint/1"
#: the sections a trained controller depends on
MODEL_SECTIONS = ("drive", "controller", "loss", "rpb")
#: the keys of the fault window: not part of the model's weights, so a fine-tuning run may start from a
#: checkpoint trained with another window (``afe train --init``)
WINDOW_KEYS = ("rpb.window", "rpb.window_band", "rpb.window_neg", "rpb.window_jump", "rpb.window_hold",
               "rpb.hold_max")
#: the dtypes allowed per group of tensors: weights and Adam moments are floating point (the model is
#: trained in float32 and evaluated in float64); the shuffling generator's state is bytes
DTYPES = {"model": (torch.float32, torch.float64), "optim": (torch.float32, torch.float64), "rng": (torch.uint8,)}
#: the facts of a training state's ``info`` that ``afe train --resume`` reads, with their JSON types
STATE_INFO = {"epoch": int, "best_val": (int, float), "best_epoch": int, "history": list, "seconds": (int, float),
              "param_groups": str, "resume_key": str, "schedule_epochs": int}


def dims(cfg: Config) -> dict[str, int]:
    """Model dimensions of ``cfg`` as stored in the metadata."""
    r = cfg.rpb
    return {"n_states": r.n_states, "n_neurons": r.n_neurons, "mlp_hidden": r.mlp_hidden,
            "ren_inputs": N_REN_IN, "mlp_inputs": N_MLP_IN}


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: all tensors by name and the decoded metadata."""

    path: Path
    tensors: dict[str, torch.Tensor]
    meta: dict[str, Any]

    def group(self, prefix: str) -> dict[str, torch.Tensor]:
        """Tensors under ``prefix.``, with the prefix removed."""
        n = len(prefix) + 1
        return {k[n:]: v for k, v in self.tensors.items() if k.startswith(prefix + ".")}


def save(path: str | Path, cfg: Config, model: RpbModel, info: dict[str, Any] | None = None,
         extra: dict[str, torch.Tensor] | None = None) -> Path:
    """Write ``model`` (and ``extra`` tensors, e.g. optimizer state) atomically to ``path``.

    ``info`` holds JSON-serialisable training facts (epoch, best validation loss, ...).
    """
    path = Path(path)
    # on the CPU (a model trained on a GPU is stored like any other; the values are the same)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tensors.update({k: v.detach().cpu().contiguous() for k, v in (extra or {}).items()})
    sections = {k: v for k, v in cfg.to_dict().items() if k in MODEL_SECTIONS}
    meta = {
        "format": FORMAT,
        "dims": json.dumps(dims(cfg)),
        "config_hash": config_hash(cfg, MODEL_SECTIONS),
        "config": json.dumps(sections, sort_keys=True),
        "version": version("afe-rpb"),
        "train_seed": str(cfg.train.seed),
        "scenario_seed": str(cfg.scenarios.train_seed),
        "info": json.dumps(info or {}),
        # every section, so that a refused resume can name the field that differs (``differences``)
        "run_config": json.dumps(cfg.to_dict(), sort_keys=True),
    }
    return atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))


def _read(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ValueError(f"checkpoint {path} is corrupt or not a safetensors file: {exc}") from None
    return tensors, meta


def _diff(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    out = []
    for sec in sorted(set(stored) | set(current)):
        a, b = stored.get(sec, {}), current.get(sec, {})
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                out.append(f"{sec}.{key} = {a.get(key)!r} in the checkpoint, {b.get(key)!r} in the config")
    return out


def load(path: str | Path, cfg: Config, sections: tuple[str, ...] = MODEL_SECTIONS,
         ignore: tuple[str, ...] = ()) -> Checkpoint:
    """Read and validate a checkpoint against ``cfg`` (format, dimensions, the config ``sections``, apart
    from the ``ignore`` keys, written ``section.key``)."""
    path = Path(path)
    tensors, meta = _read(path)
    if meta.get("format") != FORMAT:
        raise ValueError(f"checkpoint {path} is not an afe-rpb checkpoint (format {meta.get('format')!r}, "
                         f"expected {FORMAT!r})")
    try:
        stored_dims = json.loads(meta["dims"])
        stored_cfg = json.loads(meta["config"])
        info = json.loads(meta.get("info", "{}"))
    except (KeyError, ValueError) as exc:
        raise ValueError(f"checkpoint {path} has corrupt metadata: {exc}") from None
    if not (isinstance(stored_dims, dict) and isinstance(stored_cfg, dict) and isinstance(info, dict)
            and all(isinstance(v, dict) for v in stored_cfg.values())):
        raise ValueError(f"checkpoint {path} has corrupt metadata: dims, config and info must be JSON objects "
                         "(config: of sections)")
    for name, t in tensors.items():
        allowed = DTYPES.get(name.partition(".")[0])
        if allowed is not None and t.dtype not in allowed:
            raise ValueError(f"checkpoint {path}: tensor {name} has dtype {str(t.dtype).removeprefix('torch.')}, "
                             f"allowed: {', '.join(str(d).removeprefix('torch.') for d in allowed)}")
    want = dims(cfg)
    bad = [f"{k}: {stored_dims.get(k)} in the checkpoint, {v} in the config" for k, v in want.items()
           if stored_dims.get(k) != v]
    if bad:
        raise ConfigError(f"checkpoint {path} has other model dimensions (rpb section): " + "; ".join(bad))
    current = {k: v for k, v in cfg.to_dict().items() if k in sections}
    defaults = Config().to_dict()
    stored = {k: {**defaults.get(k, {}), **v} for k, v in stored_cfg.items() if k in sections}
    for name in ignore:
        sec, _, key = name.partition(".")
        for table in (stored, current):
            table.get(sec, {}).pop(key, None)
    if stored != current:
        diffs = _diff(stored, current)
        raise ConfigError(f"checkpoint {path} was trained for another configuration: " + "; ".join(diffs))
    decoded = dict(meta)
    decoded.update(dims=stored_dims, config=stored_cfg, info=info)
    return Checkpoint(path, tensors, decoded)


def load_model(path: str | Path, cfg: Config, sections: tuple[str, ...] = MODEL_SECTIONS,
               ignore: tuple[str, ...] = ()) -> RpbModel:
    """The trained :class:`RpbModel` of a checkpoint (float64), validated against the ``sections`` of ``cfg``
    (apart from the ``ignore`` keys)."""
    ckpt = load(path, cfg, sections, ignore)
    model = RpbModel(cfg, seed=0)
    state = ckpt.group("model")
    expected = model.state_dict()
    _check_model(ckpt, model)
    model.load_state_dict({k: state[k].to(torch.float64) for k in expected})
    return model


def _check_model(ckpt: Checkpoint, model: RpbModel) -> None:
    """Refuse (ValueError naming the file and the tensor) model tensors missing, unexpected, of another
    shape, or not finite."""
    state = ckpt.group("model")
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    if missing:
        raise ValueError(f"checkpoint {ckpt.path} lacks the tensors {', '.join('model.' + k for k in missing)}")
    extra = sorted(set(state) - set(expected))
    if extra:
        raise ValueError(f"checkpoint {ckpt.path} has tensors the model does not have: "
                         f"{', '.join('model.' + k for k in extra)}")
    for k, v in expected.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise ValueError(f"checkpoint {ckpt.path}: tensor {k} has shape {tuple(state[k].shape)}, "
                             f"the model needs {tuple(v.shape)}")
    bad = [k for k in expected if not bool(torch.isfinite(state[k]).all())]
    if bad:
        raise ValueError(f"checkpoint {ckpt.path}: the tensors {', '.join(bad)} have non-finite values (NaN or "
                         "infinity); it cannot be used")


def check_training_state(path: str | Path, cfg: Config) -> Checkpoint:
    """A training state (``last.safetensors``) checked as :func:`load` does, and for what a resume reads:
    the model's tensors (:func:`load_model`'s checks), the facts of :data:`STATE_INFO`, the shuffling
    generator's state and an Adam state (``exp_avg``, ``exp_avg_sq`` of each parameter's shape, ``step``)
    for every parameter. Raises ValueError naming the file and what is missing or wrong."""
    ckpt = load(path, cfg)
    model = RpbModel(cfg, seed=0)
    _check_model(ckpt, model)
    info = ckpt.meta["info"]
    for key, kind in STATE_INFO.items():
        if key not in info:
            raise ValueError(f"checkpoint {ckpt.path} is not a training state: its info lacks {key!r}")
        if isinstance(info[key], bool) or not isinstance(info[key], kind):
            raise ValueError(f"checkpoint {ckpt.path}: info {key!r} = {info[key]!r} has the wrong type")
    if "rng.shuffle" not in ckpt.tensors:
        raise ValueError(f"checkpoint {ckpt.path} is not a training state: it lacks the tensor rng.shuffle")
    try:
        groups = json.loads(info["param_groups"])
        indices = [int(i) for g in groups for i in g["params"]]
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"checkpoint {ckpt.path} has corrupt metadata: param_groups: {exc}") from None
    params = list(model.parameters())
    if sorted(indices) != list(range(len(params))):
        raise ValueError(f"checkpoint {ckpt.path}: its optimizer holds parameters {sorted(indices)}, the model has "
                         f"{len(params)}")
    optim = ckpt.group("optim")
    for i, p in enumerate(params):
        for key, shape in (("exp_avg", p.shape), ("exp_avg_sq", p.shape), ("step", None)):
            t = optim.get(f"{i}.{key}")
            if t is None:
                raise ValueError(f"checkpoint {ckpt.path} lacks the tensor optim.{i}.{key}")
            if shape is not None and t.shape != shape:
                raise ValueError(f"checkpoint {ckpt.path}: tensor optim.{i}.{key} has shape {tuple(t.shape)}, "
                                 f"the model needs {tuple(shape)}")
    return ckpt


def load_controller(path: str | Path, cfg: Config) -> tuple[RpbModel, Config]:
    """A checkpoint's model with the controller configuration it was trained with.

    The drive must be that of ``cfg``; the ``rpb`` section (dimensions, REN
    kind, input frame) and the ``controller`` section (the PI cascade the
    plug-in was trained on, e.g. the fault-tuned gains) are the checkpoint's
    own, so that controllers of different architectures, on different
    cascades, run in one suite. Returns the model (float64) and ``cfg`` with
    those two sections.
    """
    _, meta = _read(Path(path))
    try:
        stored = json.loads(meta["config"])
    except (KeyError, ValueError) as exc:
        raise ValueError(f"checkpoint {path} has corrupt metadata: {exc}") from None
    if not isinstance(stored, dict):
        raise ValueError(f"checkpoint {path} has corrupt metadata: config is not a JSON object")
    try:
        own_sections = Config.from_dict({k: stored.get(k, {}) for k in ("rpb", "controller")})
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"checkpoint {path}: its stored configuration is invalid: {exc}") from None
    own = cfg.replace(rpb=own_sections.rpb, controller=own_sections.controller)
    return load_model(path, own, ("drive", "controller", "rpb")), own


def differences(ckpt: Checkpoint, cfg: Config, sections: tuple[str, ...], ignore: tuple[str, ...] = ()) -> list[str]:
    """``"section.key = a in the checkpoint, b in the config"`` for every field of ``sections`` (but
    ``ignore``, as ``"train.epochs"``) where the configuration the checkpoint was written with differs
    from ``cfg``; empty when equal, or when the checkpoint predates its ``run_config`` record."""
    try:
        stored = json.loads(ckpt.meta.get("run_config", "{}"))
    except ValueError as exc:
        raise ValueError(f"checkpoint {ckpt.path} has corrupt metadata: run_config: {exc}") from None
    if not isinstance(stored, dict) or not stored:
        return []
    defaults = Config().to_dict()
    current = {k: v for k, v in cfg.to_dict().items() if k in sections}
    old = {k: {**defaults.get(k, {}), **(v if isinstance(v, dict) else {})} for k, v in stored.items()
           if k in sections}
    return [d for d in _diff(old, current) if d.split(" = ")[0] not in ignore]
