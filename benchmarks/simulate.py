"""Simulated closed-loop steps per second: CasADi mapaccum, torch batch 1 and batch 300.

Run: ``.venv/bin/python benchmarks/simulate.py``. Prints medians over repeats.
The torch path is timed with 1 and 2 intra-op threads (the machine has 2 cores).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch

from ocp.model.closed_loop import _rollout, simulate, torch_step
from ocp.model.params import Config
from ocp.model.scenarios import disturbance, test_profile
from ocp.model.steady_state import operating_point


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    cfg = Config()
    eta0 = operating_point(cfg)
    d = disturbance(test_profile(cfg), cfg.drive)
    n = d.shape[0]
    _rollout(cfg, n)  # build once, outside the timing
    t_ca = _median_time(lambda: simulate(cfg, eta0, d, with_signals=False), 7)
    t_ca_sig = _median_time(lambda: simulate(cfg, eta0, d), 7)
    print(f"casadi mapaccum, {n} steps: {t_ca * 1e3:.1f} ms  ({n / t_ca:,.0f} steps/s); "
          f"with signals {t_ca_sig * 1e3:.1f} ms")

    steps = 500
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for batch in (1, 300):
            x0 = torch.tensor(np.tile(eta0, (batch, 1)))
            u = torch.zeros(batch, 2, dtype=torch.float64)
            dt = torch.tensor(d[:steps]).unsqueeze(1).expand(steps, batch, 3).contiguous()

            def roll() -> None:
                x = x0
                with torch.no_grad():
                    for k in range(steps):
                        x = torch_step(x, u, dt[k], cfg)

            t = _median_time(roll, 3)
            print(f"torch float64, {threads} thread(s), batch {batch:3d}: {steps / t:,.0f} steps/s, "
                  f"{batch * steps / t:,.0f} sample-steps/s")


if __name__ == "__main__":
    main()
