"""TorchRL's GAE and TD(λ) functionals on PRD's pairwise layout: loop over time vs vectorised.

PRD's estimator runs them on ``[B, T, M, M, 1]`` tensors (one stream per (i, j) pair), once per
joint step and once per critic-only minibatch step. TorchRL ships a loop over time and a
vectorised form (a convolution over the time axis); ``torchrl_prd.objectives.trajectory``
picks the loop on CPU because of this table, and the vectorised form elsewhere.

    python benchmarks/value_estimators.py
    python benchmarks/value_estimators.py --batches 2 32 128 --agents 8 30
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
    parser.add_argument("--batches", type=int, nargs="+", default=[2, 32])
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 30])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, T = {T}, "
          f"best of {args.repeats}; episodes end at the batch's last step")
    header = (f"{'B':>4} {'M':>3} {'GAE loop':>9} {'GAE vec':>8} {'ratio':>6} "
              f"{'TD(λ) loop':>10} {'TD(λ) vec':>9} {'ratio':>6} {'max |Δ|':>8}")
    print(header + "\n" + "-" * len(header))
    for batch in args.batches:
        for M in args.agents:
            shape = (batch, T, M, M, 1)
            g = torch.Generator().manual_seed(0)
            value, next_value, reward = (torch.randn(shape, generator=g) for _ in range(3))
            done = torch.zeros(shape, dtype=torch.bool)
            done[:, -1] = True
            terminated = torch.zeros_like(done)
            gae = (GAMMA, GAE_LAMBDA, value, next_value, reward, done, terminated)
            tdl = (GAMMA, CRITIC_LAMBDA, next_value, reward, done, terminated)
            times = [
                best_ms(lambda: generalized_advantage_estimate(*gae, time_dim=1), args.repeats),
                best_ms(lambda: vec_generalized_advantage_estimate(*gae, time_dim=1), args.repeats),
                best_ms(lambda: td_lambda_return_estimate(*tdl, time_dim=1), args.repeats),
                best_ms(lambda: vec_td_lambda_return_estimate(*tdl, time_dim=1), args.repeats),
            ]
            diff = (generalized_advantage_estimate(*gae, time_dim=1)[0]
                    - vec_generalized_advantage_estimate(*gae, time_dim=1)[0]).abs().max()
            print(f"{batch:>4} {M:>3} {times[0]:8.2f}m {times[1]:7.2f}m "
                  f"{times[1] / times[0]:5.1f}x {times[2]:9.2f}m {times[3]:8.2f}m "
                  f"{times[3] / times[2]:5.1f}x {diff:8.1e}")
    print("m: milliseconds; ratio: vectorised time / loop time (> 1: the loop is faster)")


if __name__ == "__main__":
    main()
