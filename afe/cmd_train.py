"""``afe train``: train the rPB controller by BPTT on the paper's fault set."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from afe.common import add_common, config_from, print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the rPB controller (BPTT on the training faults)",
                       description="Train rPB; writes OUT/best.safetensors (best on held-out validation) and "
                                   "OUT/last.safetensors (the full training state, for --resume).")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from last.safetensors")
    p.add_argument("--epochs", type=int, metavar="N",
                   help="total epochs (default train.epochs); with train.lr_schedule = 'cosine' a new run decays "
                        "the learning rate over N, a resumed one keeps its schedule and runs past it at lr_min")
    p.add_argument("--init", metavar="CHECKPOINT",
                   help="start from this checkpoint's weights (fine-tuning) instead of the seeded initialisation")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_common(p, out_default="results/train")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rpb.train import train  # torch is imported only by the commands that need it

    cfg = config_from(args)
    out = Path(args.out)
    existing = [out / "last.safetensors", out / "best.safetensors"]
    if not args.resume and not args.force:
        for path in existing:
            if path.exists():
                raise FileExistsError(f"{path} exists; use --resume to continue that run, --force to start "
                                      f"over, or --out to write elsewhere")
    if args.epochs is not None and not args.resume:
        cfg = cfg.replace(train=dataclasses.replace(cfg.train, epochs=args.epochs))
    res = train(cfg, out, resume=args.resume, epochs=args.epochs, init=args.init, progress=not args.no_progress)
    summary = {"best": str(res.best_path), "last": str(res.last_path), "epochs": res.epochs,
               "best_epoch": res.best_epoch, "best_val": res.best_val, "train_seconds": res.seconds}
    if args.json:
        print_json(summary)
    else:
        for k, v in summary.items():
            print(f"{k:>14s}  {v}")
    return 0
