"""The critic's own steps of one batch, as shipped against the earlier variants, side by side.

At small M a batch's update was mostly the critic's own steps (16 then, 4 today;
``iteration_profile.py``), and most of a step is per-call overhead. Each row builds the
training example's run, collects three batches, and times ``ActorCriticUpdater.fit_critic``
(all critic-only steps of a batch) and the whole update, cycling over the batches, with the
variants interleaved in rounds so that a drift of the machine hits them alike:

- ``two calls, GAE, Adam``: the step before this change: the critic on the minibatch, then
  again on the states its TD(λ) targets bootstrap from, through the value estimator that also
  computes the (unused) GAE advantages; ``torch.optim.Adam`` per tensor;
- ``one call, Adam``: :meth:`PRDLoss._values_and_targets`, one critic call on the steps and
  the bootstrap states, the targets alone;
- ``one call, fused Adam``: as shipped (``make_optimizers``).

Usage::

    python benchmarks/critic_steps.py                       # M = 4 (embedded default), 8
    python benchmarks/critic_steps.py --rows collision_v1:8 --rounds 5
"""
from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import torch
from example_config import example_config

from torchrl_prd.objectives import PRDLoss
from torchrl_prd.training import build, start_batch

DEFAULT_ROWS = ["paired_agents:4", "collision_v1:8"]
VARIANTS = ["two calls, GAE, Adam", "one call, Adam", "one call, fused Adam"]


def two_call_critic_only_loss(loss: PRDLoss):
    """The critic-only loss before the one-call path: V_ij, then the estimator's own call."""

    def critic_only_loss(tensordict, action):
        value, _ = loss._critic_values(tensordict)
        if tensordict.get(loss.tensor_keys.value_target, None) is None:
            loss._estimate(tensordict, value)
        return loss.loss_critic(tensordict, value)

    return critic_only_loss


@contextlib.contextmanager
def variant(run, name: str):
    """The run's loss and critic optimiser as in ``name``, restored afterwards."""
    loss, updater = run.loss, run.updater
    groups = updater.critic_optim.param_groups
    shipped = [(group["fused"], group["foreach"]) for group in groups]
    fused = name.endswith("fused Adam")
    for group in groups:
        group["fused"] = fused or None
        group["foreach"] = False if not fused else None
    if name.startswith("two calls"):
        loss._critic_only_loss = two_call_critic_only_loss(loss)
    try:
        yield
    finally:
        loss.__dict__.pop("_critic_only_loss", None)
        for group, (group_fused, group_foreach) in zip(groups, shipped):
            group["fused"], group["foreach"] = group_fused, group_foreach


def time_calls(fn, batches, calls: int) -> float:
    start = time.perf_counter()
    for i in range(calls):
        fn(batches[i % len(batches)])
    return 1e3 * (time.perf_counter() - start) / calls


def bench_row(task: str, n_agents: int, rounds: int, calls: int) -> dict[str, tuple]:
    cfg = example_config(task, n_agents, 10)
    run = build(cfg)
    collected = iter(run.collector)
    batches = []
    for i in range(3):
        start_batch(run.collector, cfg.seed, i)
        batches.append(next(collected))
        run.update(batches[-1])  # a trained step, and warm caches
    run.collector.shutdown()
    times = {name: ([], []) for name in VARIANTS}
    for _ in range(rounds):
        for name in VARIANTS:
            with variant(run, name):
                times[name][0].append(time_calls(run.updater.fit_critic, batches, calls))
                times[name][1].append(time_calls(run.update, batches, calls))
    return {name: (statistics.median(fit), statistics.median(update), run.updater.critic_steps(32))
            for name, (fit, update) in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", nargs="+", default=DEFAULT_ROWS, help="task:M")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--calls", type=int, default=10, help="timed calls per round")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), medians of "
          f"{args.rounds} interleaved rounds of {args.calls} calls")
    for row in args.rows:
        task, n_agents = row.split(":")
        result = bench_row(task, int(n_agents), args.rounds, args.calls)
        base_fit, base_update, steps = result[VARIANTS[0]]
        print(f"\n{task} M = {n_agents}: {steps} critic-only steps per batch")
        print(f"  {'variant':<24} {'critic steps ms':>16} {'ratio':>6} {'update ms':>10} {'ratio':>6}")
        for name in VARIANTS:
            fit, update, _ = result[name]
            print(f"  {name:<24} {fit:>16.1f} {fit / base_fit:>6.2f} {update:>10.1f} "
                  f"{update / base_update:>6.2f}")


if __name__ == "__main__":
    main()
