"""PRDLoss against TorchRL's ClipPPOLoss (MAPPO): one forward + backward on a collected batch.

Each row builds the training example's run twice, the recipe (``algorithm=prd_ac``: PRDLoss,
the recipe's PRDCritic, the action test) and MAPPO (``algorithm=mappo``: ClipPPOLoss, a
centralised MultiAgentMLP critic), from the same config and seed, collects one batch of the
example's size with each, and times ``loss(batch)`` plus the backward of its
``loss_objective + loss_entropy + loss_critic``: each loss computes its own advantages
(PRD's pairwise GAE and relevance, ClipPPOLoss's GAE) as in a single-epoch step. The two are
timed in alternation, ``--repeats`` rounds after warm-up; ``ratio`` is PRD's best time over
PPO's best, ``rounds`` the range of the per-round ratios (drift on a shared machine shows
there).

    python benchmarks/loss_cost.py                          # paired agents M = 8 and 30
    python benchmarks/loss_cost.py --rows collision_v1:8 --repeats 20
"""
from __future__ import annotations

import time

import torch
from example_config import example_config, parse_rows, row_arguments

from torchrl_prd.training import build, start_batch

DEFAULT_ROWS = ["paired_agents:8", "paired_agents:30"]
TERMS = ("loss_objective", "loss_entropy", "loss_critic")


def loss_and_batch(task: str, n_agents: int, algorithm: str, extra: list[str]):
    """The run's loss and one collected batch of the example's size."""
    cfg = example_config(task, n_agents, 1, f"algorithm={algorithm}", *extra)
    run = build(cfg)
    start_batch(run.collector, cfg.seed, 0)
    data = next(iter(run.collector))
    run.collector.shutdown()
    return run.loss, data


def forward_backward(loss, data) -> float:
    """Seconds for ``loss(data)`` and the backward of its objective."""
    start = time.perf_counter()
    terms = loss(data)
    sum(terms[name] for name in TERMS).backward()
    elapsed = time.perf_counter() - start
    loss.zero_grad(set_to_none=True)
    return elapsed


def main() -> None:
    parser = row_arguments(__doc__.split("\n")[0], DEFAULT_ROWS, "for both runs")
    parser.add_argument("--repeats", type=int, default=10)
    args = parse_rows(parser)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), fwd+bwd, best of "
          f"{args.repeats} alternating rounds")
    header = (f"{'task':<15} {'M':>3} {'frames':>6} {'PRDLoss':>9} {'ClipPPO':>9} {'ratio':>6} "
              f"{'rounds':>11}")
    print(header + "\n" + "-" * len(header))
    for row in args.rows:
        task, n_agents = row.split(":")
        prd = loss_and_batch(task, int(n_agents), "prd_ac", args.overrides)
        ppo = loss_and_batch(task, int(n_agents), "mappo", args.overrides)
        for _ in range(2):  # warm-up: allocator, lazy inits
            forward_backward(*prd), forward_backward(*ppo)
        rounds = [(forward_backward(*prd), forward_backward(*ppo)) for _ in range(args.repeats)]
        best_prd, best_ppo = min(r[0] for r in rounds), min(r[1] for r in rounds)
        ratios = sorted(a / b for a, b in rounds)
        print(f"{task:<15} {n_agents:>3} {prd[1].numel():>6} {1e3 * best_prd:>7.1f}ms "
              f"{1e3 * best_ppo:>7.1f}ms {best_prd / best_ppo:>5.2f}x "
              f"{ratios[0]:>5.2f}-{ratios[-1]:.2f}")


if __name__ == "__main__":
    main()
