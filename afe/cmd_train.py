"""``afe train``: train the rPB controller by BPTT on the paper's fault set."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from afe.common import MAX_EPOCHS, add_common, bounded_int, config_from, max_workers, out_dir, print_json
from ocp.model.params import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the rPB controller (BPTT on the training faults)",
                       description="Train rPB; writes OUT/best.safetensors (best on held-out validation) and "
                                   "OUT/last.safetensors (the full training state, for --resume).")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from last.safetensors")
    p.add_argument("--epochs", type=bounded_int(1, MAX_EPOCHS), metavar="N",
                   help="total epochs (default train.epochs; with --resume the epochs the run was started with); "
                        "with train.lr_schedule = 'cosine' a new run decays the learning rate over N, a resumed one "
                        f"keeps its schedule and runs past it at lr_min; at most {MAX_EPOCHS}")
    p.add_argument("--init", metavar="CHECKPOINT",
                   help="start from this checkpoint's weights (fine-tuning) instead of the seeded initialisation")
    p.add_argument("--nproc", type=bounded_int(1, max_workers, " (4 per CPU)"), default=1, metavar="N",
                   help="processes that share each mini-batch (torch.distributed, gloo), each with train.threads "
                        "threads (default 1; at most 4 per CPU); under torchrun leave it at 1 (README: training on "
                        "several machines)")
    p.add_argument("--device", default="cpu", metavar="DEVICE",
                   help="'cpu' (default) or 'cuda': batches, model and Adam state on the GPU, the simulated step "
                        "compiled and captured as CUDA graphs; set a larger train.batch there (up to the 300 "
                        "training faults) to fill the device")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_common(p, out_default="results/train")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rpb import checkpoint  # torch is imported only by the commands that need it
    from rpb.train import TRAIN_SECTIONS, train

    cfg = config_from(args)
    if args.init is not None and not Path(args.init).is_file():
        raise FileNotFoundError(f"--init {args.init}: no such file")
    out = out_dir(args)
    last, best = out / "last.safetensors", out / "best.safetensors"
    epochs = args.epochs
    if args.resume:
        if not last.exists():
            raise FileNotFoundError(f"cannot resume: {last} does not exist (no run there, or it stopped before its "
                                    f"first checkpoint, written every train.checkpoint_every epochs); start the "
                                    f"run again without --resume{' and with --force' if best.exists() else ''}")
        state = checkpoint.check_training_state(last, cfg)  # a damaged or foreign file: one line naming it
        differ = checkpoint.differences(state, cfg, TRAIN_SECTIONS, ignore=("train.epochs",))
        if differ:
            raise ConfigError(f"cannot resume {last}: it belongs to a run with another configuration: "
                              f"{'; '.join(differ)}; start a new run with --out elsewhere")
        if epochs is None:  # the epochs the run was started with, not the config's default
            epochs = state.meta["info"]["schedule_epochs"]
    elif not args.force:
        if last.exists():
            raise FileExistsError(f"{last} exists; use --resume to continue that run, --force to start over, or "
                                  f"--out to write elsewhere")
        if best.exists():
            raise FileExistsError(f"{best} exists but {last.name} does not: the run there stopped before its first "
                                  f"checkpoint and cannot be resumed; start it again with --force, or use --out "
                                  f"to write elsewhere")
    if epochs is not None and not args.resume:
        cfg = cfg.replace(train=dataclasses.replace(cfg.train, epochs=epochs))
    res = train(cfg, out, resume=args.resume, epochs=epochs, init=args.init, progress=not args.no_progress,
                nproc=args.nproc, device=args.device)
    summary = {"best": str(res.best_path), "last": str(res.last_path), "epochs": res.epochs,
               "best_epoch": res.best_epoch, "best_val": res.best_val, "train_seconds": res.seconds}
    if args.json:
        print_json(summary, args)
    else:
        for k, v in summary.items():
            print(f"{k:>14s}  {v}")
    return 0
