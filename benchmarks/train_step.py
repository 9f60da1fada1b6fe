"""Speed of one rPB training step (forward + backward through the whole horizon).

Prints, per simulated step, the forward-plus-backward time and the
sample-steps per second of

- ``fast``: :func:`rpb.imc.rollout` as training runs it (feature-major,
  ``torch.compile``-d step with ``train.unroll`` steps per call, the REN's
  equilibrium layer with its exact recursive backward), batch 300, horizon
  2000, the default REN, in the training precision (float32, ``rpb.train.TRAIN_DTYPE``);
- ``naive``: the same equations written the straightforward way: eager ops,
  batch-major, a Python loop over time and over the neurons of the
  equilibrium layer, plain autograd, plant and internal model as two calls.
  Its per-step cost does not depend on the horizon, so it runs a shorter one;

medians over ``--repeats``. The naive path also runs with 2 intra-op threads:
torch's default on these 2-core machines, which the thread choice
(``train.threads = 1``) is measured against. Compile time is reported apart
(paid once per training run). Run:
``.venv/bin/python benchmarks/train_step.py [--unroll K] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from ocp.backends import TORCH
from ocp.closed_loop import torch_step
from ocp.loss import stage_loss
from ocp.params import Config
from ocp.pi_cascade import norm2
from ocp.scenarios import fault_set
from ocp.steady_state import operating_point
from rpb.imc import Batch, RpbModel, make_batch, make_step, rollout, state_base
from rpb.train import TRAIN_DTYPE


def naive_rollout(model: RpbModel, batch: Batch, cfg: Config) -> torch.Tensor:
    """The reference: the loss of one rollout, eager and batch-major, loops over time and neurons."""
    p = cfg.drive
    m = model.ren.matrices()
    n = model.ren.n_states
    C1, D12 = m.pre[:, :n], m.pre[:, n:]
    C2, D21, D22 = m.post[:2, :n], m.post[:2, n:n + model.ren.n_neurons], m.post[:2, n + model.ren.n_neurons:]
    A, B1, B2 = m.post[2:, :n], m.post[2:, n:n + model.ren.n_neurons], m.post[2:, n + model.ren.n_neurons:]
    base = torch.tensor(state_base(cfg), dtype=batch.d.dtype)
    T, _, B = batch.d.shape
    eta = hat = batch.eta0.T
    x = torch.zeros(B, n, dtype=eta.dtype)
    total = 0.0
    for t in range(T):
        d, dn, sig = batch.d[t].T, batch.d_nom[t].T, batch.sigma[t].T
        s = torch.stack([eta[:, 1] / p.v_ref, eta[:, 2] / p.i_max, eta[:, 3] / p.i_max, d[:, 1] / p.V_g,
                         d[:, 2] / p.V_g], dim=1)
        r_in = torch.cat([(eta - hat) / base, sig * s], dim=1)
        b = x @ C1.T + r_in @ D12.T
        ws = []
        for i in range(model.ren.n_neurons):
            v = b[:, i] + (torch.stack(ws, 1) @ m.D11[i, :i] if ws else 0.0)
            ws.append(torch.tanh(v))
        w = torch.stack(ws, 1)
        y = x @ C2.T + w @ D21.T + r_in @ D22.T
        x = x @ A.T + w @ B1.T + r_in @ B2.T
        z = torch.stack([d[:, 1] / p.V_g, d[:, 2] / p.V_g, eta[:, 1] / p.v_ref, eta[:, 2] / p.i_max,
                         eta[:, 3] / p.i_max, d[:, 0] / p.tau_max], dim=1)
        for k, (W, bias) in enumerate(model.mlp.params()):
            z = z @ W.T + bias
            z = torch.tanh(z) if k == 2 else torch.sigmoid(z)
        u = y * z
        eta, hat = torch_step(eta, u, d, cfg), torch_step(eta, u, dn, cfg)
        total = total + stage_loss(eta[:, 1], norm2(TORCH, eta[:, 2], eta[:, 3]), cfg, TORCH).sum()
    return total / (T * B)


def _timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=300)
    ap.add_argument("--horizon", type=int, default=2000)
    ap.add_argument("--naive-horizon", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--unroll", type=int, help="closed-loop steps per compiled call (default train.unroll)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cfg = Config()
    unroll = args.unroll or cfg.train.unroll
    model = RpbModel(cfg, seed=0).to(TRAIN_DTYPE)
    eta0 = operating_point(cfg)
    profiles = fault_set(cfg, "train")[:args.batch]
    full = make_batch(cfg, profiles, eta0).to(TRAIN_DTYPE)
    batch = Batch(full.d[:args.horizon], full.d_nom[:args.horizon], full.sigma[:args.horizon], full.eta0)
    short = Batch(full.d[:args.naive_horizon], full.d_nom[:args.naive_horizon], full.sigma[:args.naive_horizon],
                  full.eta0)
    results: dict[str, dict[str, float]] = {}

    torch.set_num_threads(1)
    step = make_step(cfg, compile=True, dtype=TRAIN_DTYPE, unroll=unroll)
    t0 = time.perf_counter()
    rollout(model, Batch(batch.d[:unroll], batch.d_nom[:unroll], batch.sigma[:unroll], batch.eta0), step,
            unroll).loss.backward()
    compile_s = time.perf_counter() - t0

    def record(name: str, times: list[float], horizon: int) -> None:
        per_step = statistics.median(times) / horizon
        results[name] = {"us_per_step": per_step * 1e6, "sample_steps_per_s": args.batch / per_step,
                         "horizon": horizon, "batch": args.batch}

    record("fast_threads1", _timed(lambda: rollout(model, batch, step, unroll).loss.backward(), args.repeats),
           args.horizon)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        record(f"naive_threads{threads}", _timed(lambda: naive_rollout(model, short, cfg).backward(), args.repeats),
               args.naive_horizon)
    torch.set_num_threads(cfg.train.threads)
    speedup = results["naive_threads1"]["us_per_step"] / results["fast_threads1"]["us_per_step"]
    summary = {"results": results, "compile_s": compile_s, "dtype": str(TRAIN_DTYPE), "unroll": unroll,
               "speedup_fast_vs_naive": speedup,
               "naive_threads_2_over_1": results["naive_threads2"]["us_per_step"]
               / results["naive_threads1"]["us_per_step"],
               "chosen_threads": cfg.train.threads}
    if args.json:
        print(json.dumps(summary, indent=2))
        return
    print(f"batch {args.batch}, default REN ({cfg.rpb.n_states} states, {cfg.rpb.n_neurons} neurons), {TRAIN_DTYPE}, "
          f"forward + backward, median of {args.repeats}; unroll {unroll}, compile {compile_s:.1f} s (once per run)")
    for name, r in results.items():
        print(f"  {name:15s} horizon {r['horizon']:5d}: {r['us_per_step']:9.1f} us/step  "
              f"{r['sample_steps_per_s']:12.0f} sample-steps/s")
    print(f"  fast vs naive (1 thread): {speedup:.1f}x; naive with 2 threads takes "
          f"{summary['naive_threads_2_over_1']:.2f}x the time of 1 thread -> train.threads = {cfg.train.threads}")


if __name__ == "__main__":
    main()
