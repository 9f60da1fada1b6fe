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

medians over ``--repeats`` interleaved rounds (each round times every
variant back to back and the speedup is the median of the per-round ratios,
so a load that drifts on a shared machine cancels). The naive path also runs
with 2 intra-op threads:
torch's default on these 2-core machines, which the thread choice
(``train.threads = 1``) is measured against. Compile time is reported apart
(paid once per training run). Run:
``.venv/bin/python benchmarks/train_step.py [--unroll K] [--json]``.

``--device cuda`` times the device path instead (``afe train --device cuda``): the
step compiled and captured as CUDA graphs (:func:`rpb.imc.captured`), batch
and model on the GPU, the fast path only, at ``--batch`` (up to the 300
training faults: larger mini-batches fill the device).

``--sweep-weights`` measures that the loss weights are inputs of the compiled
step, not constants of its graph: one compiled step, reweighted
(:meth:`rpb.imc.Step.reweighted`) to three barrier weights ``loss.alpha_v``,
each run forward and backward; it prints the graphs dynamo compiled and the
seconds of each weight's first call.

``--nproc N`` measures data-parallel training instead (``afe train --nproc N``,
:mod:`rpb.distributed`): the time of one Adam step's forward, backward and
gradient all-reduce on the mini-batch of ``--batch`` samples

- ``one``: one process, the whole mini-batch;
- ``alone``: one process, its 1/N share of the mini-batch, with no other
  process running (what each process would take on a machine of its own);
- ``together``: N processes at once, each its share, gradients summed (gloo);

medians over ``--repeats`` steps after a compiled warm-up in every process.
The speed-up is ``one / together``; ``together / alone`` above 1 is what the
processes cost each other (shared caches and memory bandwidth, or other jobs
on the machine: run it on an otherwise idle machine).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from typing import Callable

import torch

from ocp.model.backends import TORCH
from ocp.model.closed_loop import I_A, I_B, torch_step
from ocp.model.loss import stage_loss
from ocp.model.params import Config
from ocp.model.pi_cascade import norm2
from ocp.model.scenarios import fault_set
from ocp.model.steady_state import operating_point
from rpb.distributed import SINGLE, Group, spawn
from rpb.imc import (MLP_INPUTS, REN_MEASURED, Batch, RpbModel, input_scale, make_batch, make_step, rollout,
                     state_base)
from rpb.train import TRAIN_DTYPE


def naive_rollout(model: RpbModel, batch: Batch, cfg: Config) -> torch.Tensor:
    """The reference: the loss of one rollout, eager and batch-major, loops over time and neurons."""
    m = model.ren.matrices()
    n = model.ren.n_states
    C1, D12 = m.pre[:, :n], m.pre[:, n:]
    C2, D21, D22 = m.post[:2, :n], m.post[:2, n:n + model.ren.n_neurons], m.post[:2, n + model.ren.n_neurons:]
    A, B1, B2 = m.post[2:, :n], m.post[2:, n:n + model.ren.n_neurons], m.post[2:, n + model.ren.n_neurons:]
    base = torch.tensor(state_base(cfg), dtype=batch.d.dtype)
    s_scale = torch.tensor(input_scale(cfg, REN_MEASURED), dtype=batch.d.dtype)
    m_scale = torch.tensor(input_scale(cfg, MLP_INPUTS), dtype=batch.d.dtype)
    T, _, B = batch.d.shape
    eta = hat = batch.eta0.T
    x = torch.zeros(B, n, dtype=eta.dtype)
    total = 0.0
    for t in range(T):
        d, dn, sig = batch.d[t].T, batch.d_nom[t].T, batch.sigma[t].T
        s = torch.stack([eta[:, 1], eta[:, 2], eta[:, 3], d[:, 1], d[:, 2]], dim=1) * s_scale  # REN_MEASURED
        r_in = torch.cat([(eta - hat) / base, sig * s], dim=1)
        b = x @ C1.T + r_in @ D12.T
        ws = []
        for i in range(model.ren.n_neurons):
            v = b[:, i] + (torch.stack(ws, 1) @ m.D11[i, :i] if ws else 0.0)
            ws.append(torch.tanh(v))
        w = torch.stack(ws, 1)
        y = x @ C2.T + w @ D21.T + r_in @ D22.T
        x = x @ A.T + w @ B1.T + r_in @ B2.T
        z = torch.stack([d[:, 1], d[:, 2], eta[:, 1], eta[:, 2], eta[:, 3], d[:, 0]], dim=1) * m_scale  # MLP_INPUTS
        for k, (W, bias) in enumerate(model.mlp.params()):
            z = z @ W.T + bias
            z = torch.tanh(z) if k == 2 else torch.sigmoid(z)
        u = y * z
        eta, hat = torch_step(eta, u, d, cfg), torch_step(eta, u, dn, cfg)
        total = total + stage_loss(eta[:, 1], norm2(TORCH, eta[:, I_A], eta[:, I_B]), cfg, TORCH).sum()
    return total / (T * B)


def _printed_as_json(summary: dict, args: argparse.Namespace) -> bool:
    """Print ``summary`` as JSON (``--json``); whether it was, so that the caller prints its table otherwise."""
    if args.json:
        print(json.dumps(summary, indent=2, allow_nan=False))
    return bool(args.json)


def _timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _adam_step_times(group: Group, cfg: Config, batch_size: int, horizon: int, parts: int, repeats: int,
                     unroll: int, out: str | None = None) -> list[float]:
    """Seconds of forward + backward + gradient all-reduce of this process's share (1/parts) of a mini-batch."""
    torch.set_num_threads(1)
    model = RpbModel(cfg, seed=0).to(TRAIN_DTYPE)
    full = make_batch(cfg, fault_set(cfg, "train")[:batch_size], operating_point(cfg)).to(TRAIN_DTYPE)
    share = torch.tensor_split(torch.arange(batch_size), parts)[group.rank]
    mine = Batch(full.d[:horizon], full.d_nom[:horizon], full.sigma[:horizon], full.eta0).select(share)
    step = make_step(cfg, compile=True, dtype=TRAIN_DTYPE, unroll=unroll)
    params = list(model.parameters())

    def one_step() -> None:
        res = rollout(model, mine, step, unroll, n_total=batch_size)
        model.zero_grad(set_to_none=True)
        res.loss.backward()
        group.all_sum([p.grad for p in params])

    warm = Batch(mine.d[:3 * unroll], mine.d_nom[:3 * unroll], mine.sigma[:3 * unroll], mine.eta0)
    rollout(model, warm, step, unroll).loss.backward()  # compiles (paid once per run)
    times = []
    for _ in range(repeats):
        group.barrier()
        t0 = time.perf_counter()
        one_step()
        times.append(time.perf_counter() - t0)
    if out is not None and group.main:
        with open(out, "w") as fh:
            json.dump(times, fh)
    return times


def _nproc_main(args: argparse.Namespace, cfg: Config, unroll: int) -> None:
    import tempfile

    n = args.nproc
    one = _adam_step_times(SINGLE, cfg, args.batch, args.horizon, 1, args.repeats, unroll)
    alone = _adam_step_times(SINGLE, cfg, args.batch, args.horizon, n, args.repeats, unroll)
    with tempfile.TemporaryDirectory() as tmp:
        path = f"{tmp}/together.json"
        spawn(_adam_step_times, n, cfg, args.batch, args.horizon, n, args.repeats, unroll, path)
        with open(path) as fh:
            together = json.load(fh)
    med = {k: statistics.median(v) for k, v in (("one", one), ("alone", alone), ("together", together))}
    fixed, per_sample = _cost_model(med["one"], med["alone"], args.batch, n)
    summary = {"nproc": n, "batch": args.batch, "horizon": args.horizon, "unroll": unroll,
               "seconds_per_adam_step": med, "rounds": {"one": one, "alone": alone, "together": together},
               "speedup": med["one"] / med["together"], "together_over_alone": med["together"] / med["alone"],
               "fixed_seconds_per_adam_step": fixed, "seconds_per_sample_per_adam_step": per_sample,
               "speedup_bound": (fixed + per_sample * args.batch) / (fixed + per_sample * args.batch / n),
               "batch_for_1.6x": _batch_for(1.6, fixed, per_sample, n)}
    if _printed_as_json(summary, args):
        return
    print(f"one Adam step (forward + backward + all-reduce), mini-batch {args.batch}, horizon {args.horizon}, "
          f"{TRAIN_DTYPE}, one thread per process, median of {args.repeats}:")
    print(f"  one process, whole mini-batch      : {med['one']:8.3f} s")
    print(f"  one process alone, 1/{n} of it       : {med['alone']:8.3f} s")
    print(f"  {n} processes together, 1/{n} each    : {med['together']:8.3f} s")
    print(f"  speed-up {n} processes over 1: {summary['speedup']:.2f}x; together / alone "
          f"{summary['together_over_alone']:.2f} (1.0: the processes do not slow each other down)")
    need = summary["batch_for_1.6x"]
    steps = args.horizon
    print(f"  cost per simulated step, from 'one' and 'alone': {1e6 * fixed / steps:.0f} us fixed + "
          f"{1e6 * per_sample / steps:.2f} us per sample; with processes that do not slow each other down the "
          f"speed-up is at most {summary['speedup_bound']:.2f}x at this mini-batch, 1.6x from a mini-batch of "
          + (f"{need:.0f}" if math.isfinite(need) else "none (1.6x is out of reach for this N)"))


def _cost_model(one: float, alone: float, batch: int, n: int) -> tuple[float, float]:
    """``(fixed, per_sample)`` seconds per Adam step of ``t(B) = fixed + per_sample B``, fitted to the
    whole mini-batch (``one``) and 1/n of it (``alone``), each the time of one Adam step."""
    share = batch / n
    per_sample = max(one - alone, 0.0) / (batch - share)
    return max(one - per_sample * batch, 0.0), per_sample


def _batch_for(speedup: float, fixed: float, per_sample: float, n: int) -> float:
    """The mini-batch from which ``n`` processes that do not slow each other down reach ``speedup``
    under the cost model of :func:`_cost_model` (infinite when they cannot)."""
    if speedup >= n or per_sample <= 0:
        return math.inf
    return fixed * (speedup - 1) / (per_sample * (1 - speedup / n))


def _sweep_main(args: argparse.Namespace, cfg: Config, unroll: int) -> None:
    """One compiled step, three barrier weights: the graphs compiled and each weight's first-call seconds."""
    import dataclasses

    from torch._dynamo.utils import counters

    torch.set_num_threads(1)
    model = RpbModel(cfg, seed=0).to(TRAIN_DTYPE)
    full = make_batch(cfg, fault_set(cfg, "train")[:args.batch], operating_point(cfg)).to(TRAIN_DTYPE)
    warm = 3 * unroll
    short = Batch(full.d[:warm], full.d_nom[:warm], full.sigma[:warm], full.eta0)
    step = make_step(cfg, compile=True, dtype=TRAIN_DTYPE, unroll=unroll)
    rows = []
    for alpha_v in (1e4, 3e4, 1e5):
        weighted = step.reweighted(cfg.replace(loss=dataclasses.replace(cfg.loss, alpha_v=alpha_v)))
        t0 = time.perf_counter()
        loss = rollout(model, short, weighted, unroll).loss
        loss.backward()
        rows.append({"alpha_v": alpha_v, "first_call_s": time.perf_counter() - t0, "loss": float(loss),
                     "graphs_compiled": int(counters["stats"]["unique_graphs"])})
    summary = {"sweep": rows, "unroll": unroll, "batch": args.batch, "dtype": str(TRAIN_DTYPE)}
    if _printed_as_json(summary, args):
        return
    print(f"one compiled step reweighted to three barrier weights (batch {args.batch}, {warm} steps, {TRAIN_DTYPE}):")
    for r in rows:
        print(f"  alpha_v = {r['alpha_v']:8.0e}: first call {r['first_call_s']:7.1f} s, loss {r['loss']:.6g}, "
              f"graphs compiled so far {r['graphs_compiled']}")


def _device_main(args: argparse.Namespace, cfg: Config, unroll: int) -> None:
    """The fast path on ``args.device`` (captured as CUDA graphs there): us per simulated step, forward and backward."""
    from rpb.train import device_of

    device = device_of(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    model = RpbModel(cfg, seed=0).to(dtype=TRAIN_DTYPE, device=device)
    full = make_batch(cfg, fault_set(cfg, "train")[:args.batch], operating_point(cfg)).to(TRAIN_DTYPE, device)
    batch = Batch(full.d[:args.horizon], full.d_nom[:args.horizon], full.sigma[:args.horizon], full.eta0)
    step = make_step(cfg, dtype=TRAIN_DTYPE, unroll=unroll, device=device, graphs=True)

    def once() -> None:
        rollout(model, batch, step, unroll).loss.backward()
        sync()

    t0 = time.perf_counter()
    for _ in range(3):  # warm-up, then the graphs are recorded, then replayed
        once()
    compile_s = time.perf_counter() - t0
    per_step = [t / args.horizon for t in _timed(once, args.repeats)]
    med = statistics.median(per_step)
    summary = {"device": str(device), "batch": args.batch, "horizon": args.horizon, "unroll": unroll,
               "us_per_step": med * 1e6, "sample_steps_per_s": args.batch / med, "compile_and_record_s": compile_s,
               "rounds_us_per_step": [t * 1e6 for t in per_step], "dtype": str(TRAIN_DTYPE)}
    if _printed_as_json(summary, args):
        return
    print(f"{device}: batch {args.batch}, horizon {args.horizon}, unroll {unroll}, {TRAIN_DTYPE}, forward + backward, "
          f"step captured as CUDA graphs; compile and record {compile_s:.1f} s (once per run)")
    print(f"  {med * 1e6:9.1f} us/step  {args.batch / med:12.0f} sample-steps/s (median of {args.repeats})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=300)
    ap.add_argument("--horizon", type=int, default=2000)
    ap.add_argument("--naive-horizon", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--unroll", type=int, help="closed-loop steps per compiled call (default train.unroll)")
    ap.add_argument("--nproc", type=int, default=1,
                    help="> 1: time data-parallel Adam steps of N processes against one (see above)")
    ap.add_argument("--device", default="cpu", help="'cuda': time the device path (see above)")
    ap.add_argument("--sweep-weights", action="store_true",
                    help="one compiled step, three barrier weights: graphs compiled (see above)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cfg = Config()
    unroll = args.unroll or cfg.train.unroll
    if args.sweep_weights:
        _sweep_main(args, cfg, unroll)
        return
    if args.device != "cpu":
        _device_main(args, cfg, unroll)
        return
    if args.nproc > 1:
        _nproc_main(args, cfg, unroll)
        return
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
    # three calls: the first call's inputs are the initial state, later ones a call's outputs, and a
    # graph compiled for either kind must be paid here, not in the first timed round
    warm = 3 * unroll
    rollout(model, Batch(batch.d[:warm], batch.d_nom[:warm], batch.sigma[:warm], batch.eta0), step,
            unroll).loss.backward()
    compile_s = time.perf_counter() - t0

    def record(name: str, seconds_per_step: list[float], horizon: int) -> None:
        med = statistics.median(seconds_per_step)
        results[name] = {"us_per_step": med * 1e6, "sample_steps_per_s": args.batch / med,
                         "horizon": horizon, "batch": args.batch}

    # interleaved rounds: the load of a shared machine drifts within seconds, so each round times every
    # variant back to back and the speedup is the median of the per-round ratios
    runs: dict[str, tuple[Callable[[], None], int, int]] = {
        "fast_threads1": (lambda: rollout(model, batch, step, unroll).loss.backward(), 1, args.horizon),
        "naive_threads1": (lambda: naive_rollout(model, short, cfg).backward(), 1, args.naive_horizon),
        "naive_threads2": (lambda: naive_rollout(model, short, cfg).backward(), 2, args.naive_horizon)}
    per_step: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.repeats):
        for name, (fn, threads, horizon) in runs.items():
            torch.set_num_threads(threads)
            per_step[name] += [t / horizon for t in _timed(fn, 1)]
    torch.set_num_threads(cfg.train.threads)
    for name, (_, _, horizon) in runs.items():
        record(name, per_step[name], horizon)
    ratios = [n / f for n, f in zip(per_step["naive_threads1"], per_step["fast_threads1"])]
    speedup = statistics.median(ratios)
    summary = {"results": results, "compile_s": compile_s, "dtype": str(TRAIN_DTYPE), "unroll": unroll,
               "speedup_fast_vs_naive": speedup, "speedup_min": min(ratios), "speedup_max": max(ratios),
               "rounds_us_per_step": {name: [t * 1e6 for t in v] for name, v in per_step.items()},
               "naive_threads_2_over_1": statistics.median(
                   [b / a for a, b in zip(per_step["naive_threads1"], per_step["naive_threads2"])]),
               "chosen_threads": cfg.train.threads}
    if _printed_as_json(summary, args):
        return
    print(f"batch {args.batch}, default REN ({cfg.rpb.n_states} states, {cfg.rpb.n_neurons} neurons), {TRAIN_DTYPE}, "
          f"forward + backward, median of {args.repeats} interleaved rounds; unroll {unroll}, compile {compile_s:.1f} s (once per run)")
    for name, r in results.items():
        print(f"  {name:15s} horizon {r['horizon']:5d}: {r['us_per_step']:9.1f} us/step  "
              f"{r['sample_steps_per_s']:12.0f} sample-steps/s")
    print(f"  fast vs naive (1 thread): {speedup:.1f}x (median of per-round ratios; {summary['speedup_min']:.1f}x "
          f"to {summary['speedup_max']:.1f}x); naive with 2 threads takes "
          f"{summary['naive_threads_2_over_1']:.2f}x the time of 1 thread -> train.threads = {cfg.train.threads}")


if __name__ == "__main__":
    main()
