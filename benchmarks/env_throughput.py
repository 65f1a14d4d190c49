"""Environment throughput of the PRD tasks: env-steps/s with random actions.

An env-step is one environment transition, so a batched step of ``num_envs``
environments counts ``num_envs``. Each measurement runs ``--steps`` calls of
``env.step_and_maybe_reset`` (what a collector does; episodes of 50 steps, so resets are
included) with uniformly random actions drawn by ``torch.randint``, after a warm-up, and
keeps the best of ``--repeats`` runs (other processes share the machine).

The reference figures are the research particle-environment copies (per-agent Python
loops) on the same kind of 2-core CPU machine; the issue's target is at least 50x at
``num_envs = 512``.

Usage::

    python benchmarks/env_throughput.py                  # all tasks, num_envs 1, 64, 512
    python benchmarks/env_throughput.py --tasks factory --num-envs 4096 --device cuda
"""
from __future__ import annotations

import argparse
import time

import torch

from torchrl_prd.envs import make_env, TASKS

# Research MPE copies, env-steps/s (issue 3).
REFERENCE = {
    "paired_agents": 301.0,
    "collision_v1": 2412.0,
    "collision_v3": 205.0,
    "social_dilemma": 4678.0,
}
TARGET_RATIO = 50.0


def measure(
    task: str, num_envs: int, steps: int, repeats: int, device: str
) -> tuple[float, int]:
    """Best env-steps/s of ``repeats`` runs of ``steps`` batched steps, and ``M``."""
    env = make_env(task, num_envs=num_envs, device=device, seed=0)
    n_agents = env.full_action_spec["agents", "action"].shape[-1]
    gen = torch.Generator().manual_seed(0)
    td = env.reset()

    def run(n: int) -> None:
        nonlocal td
        for _ in range(n):
            action = torch.randint(0, 5, (num_envs, n_agents), generator=gen)
            td["agents", "action"] = action.to(device)
            _, td = env.step_and_maybe_reset(td)

    run(10)  # warm-up
    best = 0.0
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        run(steps)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best = max(best, num_envs * steps / (time.perf_counter() - start))
    return best, n_agents


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=sorted(TASKS), choices=sorted(TASKS))
    parser.add_argument("--num-envs", nargs="+", type=int, default=[1, 64, 512])
    parser.add_argument("--steps", type=int, default=100, help="batched steps per run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    print(
        f"torch {torch.__version__}, device {args.device}, {args.threads} thread(s), "
        f"{args.steps} steps x best of {args.repeats}"
    )
    header = (
        f"{'task':<15} {'M':>3} {'num_envs':>8} {'env-steps/s':>12} "
        f"{'reference':>10} {'ratio':>8}"
    )
    print(header)
    print("-" * len(header))
    for task in args.tasks:
        for num_envs in args.num_envs:
            rate, n_agents = measure(task, num_envs, args.steps, args.repeats, args.device)
            ref = REFERENCE.get(task)
            ref_s = f"{ref:>10.0f}" if ref else f"{'-':>10}"
            ratio = f"{rate / ref:>7.1f}x" if ref else f"{'-':>8}"
            print(f"{task:<15} {n_agents:>3} {num_envs:>8} {rate:>12.0f} {ref_s} {ratio}")
    print(f"target: >= {TARGET_RATIO:.0f}x the reference at num_envs = 512")


if __name__ == "__main__":
    main()
