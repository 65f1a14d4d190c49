"""GAE and TD(λ) on PRD's pairwise layout: the package's scan against TorchRL's two forms.

PRD's estimator runs them on ``[B, T, M, M, 1]`` tensors (one stream per (i, j) pair), once per
joint step and once per critic-only minibatch step. TorchRL ships a loop over time (a dozen
operators per step on strided slices of its time-last layout) and a vectorised form (a
convolution over the time axis); ``torchrl_prd.objectives.trajectory`` runs its own reverse
scan on CPU (one ``addcmul`` per step on contiguous time-major slices) because of this table,
and TorchRL's vectorised form elsewhere.

    python benchmarks/value_estimators.py
    python benchmarks/value_estimators.py --batches 2 8 32 --agents 8 30
"""
from __future__ import annotations

import argparse
import time

import torch
from torchrl.objectives.value.functional import (
    generalized_advantage_estimate,
    td_lambda_return_estimate,
    vec_generalized_advantage_estimate,
    vec_td_lambda_return_estimate,
)

from torchrl_prd.objectives.trajectory import gae, td_lambda_return

T, GAMMA, GAE_LAMBDA, CRITIC_LAMBDA = 50, 0.99, 0.98, 0.8


def best_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[2, 8, 32])
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 30])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, T = {T}, "
          f"best of {args.repeats}, ms; episodes end at the batch's last step")
    header = (f"{'B':>4} {'M':>3} | {'GAE loop':>8} {'vec':>7} {'scan':>7} | "
              f"{'TD(λ) loop':>10} {'vec':>7} {'scan':>7} | {'scan vs best':>12} {'max |Δ|':>8}")
    print(header + "\n" + "-" * len(header))
    for batch in args.batches:
        for M in args.agents:
            shape = (batch, T, M, M, 1)
            g = torch.Generator().manual_seed(0)
            value, next_value, reward = (torch.randn(shape, generator=g) for _ in range(3))
            done = torch.zeros(shape, dtype=torch.bool)
            done[:, -1] = True
            terminated = torch.zeros_like(done)
            adv = (GAMMA, GAE_LAMBDA, value, next_value, reward, done, terminated)
            ret = (GAMMA, CRITIC_LAMBDA, next_value, reward, done, terminated)
            forms = [generalized_advantage_estimate, vec_generalized_advantage_estimate, gae,
                     td_lambda_return_estimate, vec_td_lambda_return_estimate, td_lambda_return]
            times = [best_ms(lambda f=f: f(*(adv if i < 3 else ret), time_dim=1), args.repeats)
                     for i, f in enumerate(forms)]
            speedup = min(min(times[0:2]) / times[2], min(times[3:5]) / times[5])
            diff = max((gae(*adv, time_dim=1) - forms[0](*adv, time_dim=1)[0]).abs().max(),
                       (td_lambda_return(*ret, time_dim=1)
                        - forms[3](*ret, time_dim=1)).abs().max())
            print(f"{batch:>4} {M:>3} | {times[0]:8.2f} {times[1]:7.2f} {times[2]:7.2f} | "
                  f"{times[3]:10.2f} {times[4]:7.2f} {times[5]:7.2f} | {speedup:11.1f}x "
                  f"{diff:8.1e}")
    print("scan vs best: the faster of TorchRL's two forms over the scan (the smaller of GAE's "
          "and TD(λ)'s); max |Δ|: the scan against TorchRL's loop")


if __name__ == "__main__":
    main()
