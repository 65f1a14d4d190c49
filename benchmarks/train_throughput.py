"""Training throughput of the PRD examples: env-steps/s of full iterations (collection + update).

Each row composes the Hydra config of ``examples/prd_ac.py`` (``+task=<task>``,
``task.n_agents``, ``collector.num_envs``, ``algorithm``) and runs what one iteration of the
script runs: the collector's batch of whole episodes, one :func:`~torchrl_prd.training.update`
step, the ε schedule, the policy-weight sync, and the per-iteration metrics (episode rewards
and, for PRD, the relevant-set precision/recall, which costs one more critic pass). The rate
is frames / wall time over ``--iterations`` iterations after one warm-up iteration; the
columns split each iteration into collection, update and metrics.

The reference figures are the paper's code on the same kind of 2-core CPU machine
(issue 5): 43 env-steps/s on paired agents (M = 30) and 447 on collision v1 (M = 8); the
targets are at least 100x and 30x those.

Usage::

    python benchmarks/train_throughput.py                       # the default rows (~5 min)
    python benchmarks/train_throughput.py --rows paired_agents:30:64 --profile
    python benchmarks/train_throughput.py --rows collision_v1:8:128 --algorithms prd_ac coma

A row is ``task[:M[:num_envs]]``; M defaults to the task config's, num_envs to
``--num-envs``. ``--profile`` times the parts of the update on the last batch (advantage,
loss forward, backward, optimiser step, relevance metrics) and prints torch's top operators.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from torchrl_prd.envs import influence_graph, task_info_keys, TASKS
from torchrl_prd.objectives import PRDLoss
from torchrl_prd.training import (
    build,
    episode_metrics,
    frames_per_batch,
    relevance_metrics,
    TrainingRun,
    validate_config,
)

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"

# Paper code, env-steps/s on a 2-core CPU machine, and the target ratio: (task, M).
REFERENCE = {("paired_agents", 30): (43.0, 100.0), ("collision_v1", 8): (447.0, 30.0)}
DEFAULT_ROWS = [
    "paired_agents:30:64",
    "collision_v1:8:128",
    "collision_v2",
    "collision_v3",
    "social_dilemma",
    "factory",
]


def compose_config(
    task: str,
    n_agents: int | None,
    num_envs: int,
    algorithm: str,
    iterations: int,
    extra: list[str] = (),
) -> DictConfig:
    """The config ``examples/prd_ac.py`` would run with these command-line overrides."""
    overrides = [
        f"+task={task}",
        f"algorithm={algorithm}",
        f"collector.num_envs={num_envs}",
        f"collector.iterations={iterations}",
        "eval.interval=0",
        "checkpoint.interval=0",
        "progress_bar=false",
        *extra,
    ]
    if n_agents is not None:
        overrides.append(f"task.n_agents={n_agents}")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="prd_ac", overrides=overrides)
    return validate_config(cfg)


def measure(cfg: DictConfig, *, profile: bool) -> dict[str, float]:
    """Run ``cfg.collector.iterations`` iterations; rate and seconds per iteration after warm-up."""
    run = build(cfg)  # what the training example builds
    influence = influence_graph(run.env)
    info_keys = task_info_keys(cfg.task.name)

    times = {"collect": [], "update": [], "metrics": []}
    frames = []
    batches = iter(run.collector)
    data = None
    for _ in range(cfg.collector.iterations):
        start = time.perf_counter()
        data = next(batches)
        collected = time.perf_counter()
        run.update(data)
        run.collector.update_policy_weights_()
        updated = time.perf_counter()
        episode_metrics(data, info_keys, prefix="train")
        if isinstance(run.loss, PRDLoss):
            relevance_metrics(run.loss, data, influence)
        done = time.perf_counter()
        times["collect"].append(collected - start)
        times["update"].append(updated - collected)
        times["metrics"].append(done - updated)
        frames.append(data.numel())
    run.collector.shutdown()

    # the first iteration pays for lazy initialisation and allocator warm-up
    per_iter = {name: sum(t[1:]) / len(t[1:]) for name, t in times.items()}
    total = sum(sum(t[1:]) for t in times.values())
    result = {"steps_per_s": sum(frames[1:]) / total, **per_iter}
    result["collect_steps_per_s"] = frames[-1] / per_iter["collect"]
    if profile:
        profile_update(run, data, influence)
    return result


def profile_update(run: TrainingRun, data, influence) -> None:
    """Seconds of each part of one update on ``data``, then torch's top operators."""
    loss, cfg = run.loss, run.cfg

    def timed(fn):
        start = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - start

    parts = {}
    if hasattr(loss, "compute_advantage"):
        data, parts["advantage (value estimator, no grad)"] = timed(
            lambda: loss.compute_advantage(data)
        )
    terms, parts["loss forward (actor + critic, grad)"] = timed(lambda: loss(data))
    total = terms["loss_objective"] + terms["loss_entropy"] + terms["loss_critic"]
    _, parts["backward"] = timed(total.backward)
    _, parts["clip + optimiser steps"] = timed(
        lambda: [
            (torch.nn.utils.clip_grad_norm_(
                [p for g in o.param_groups for p in g["params"]], cfg.optim.max_grad_norm),
             o.step(), o.zero_grad(set_to_none=True))
            for o in (run.actor_optim, run.critic_optim)
        ]
    )
    if isinstance(loss, PRDLoss):
        _, parts["relevance metrics (critic, no grad)"] = timed(
            lambda: relevance_metrics(loss, data, influence)
        )
    print(f"  profile of one update on {data.numel()} frames:")
    for name, seconds in parts.items():
        print(f"    {name:<40} {seconds:8.3f} s")

    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        loss(data)["loss_critic"].backward()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


def parse_row(row: str, num_envs: int) -> tuple[str, int | None, int]:
    task, *rest = row.split(":")
    if task not in TASKS:
        raise SystemExit(f"--rows {row!r}: unknown task {task!r}; available: {sorted(TASKS)}")
    n_agents = int(rest[0]) if rest else None
    return task, n_agents, int(rest[1]) if len(rest) > 1 else num_envs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", nargs="+", default=DEFAULT_ROWS, help="task[:M[:num_envs]]")
    parser.add_argument("--num-envs", type=int, default=64, help="default envs per row")
    parser.add_argument("--algorithms", nargs="+", default=["prd_ac"])
    parser.add_argument("--iterations", type=int, default=3,
                        help="iterations per row, the first of which is warm-up")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides for every row, "
                        "e.g. model.prd_critic.hidden_dim=128")
    args = parser.parse_args()
    if args.iterations < 2:
        parser.error("--iterations must be >= 2 (the first is warm-up)")
    if args.threads:
        torch.set_num_threads(args.threads)

    print(f"torch {torch.__version__}, cpu, {torch.get_num_threads()} thread(s), "
          f"{args.iterations - 1} timed iteration(s) per row after 1 warm-up")
    header = (f"{'task':<15} {'algorithm':<10} {'M':>3} {'envs':>5} {'frames':>6} "
              f"{'collect':>8} {'update':>8} {'metrics':>8} {'env-steps/s':>11} "
              f"{'paper':>6} {'ratio':>7} {'target':>7}")
    print(header + "\n" + "-" * len(header))
    for row in args.rows:
        task, n_agents, num_envs = parse_row(row, args.num_envs)
        for algorithm in args.algorithms:
            cfg = compose_config(task, n_agents, num_envs, algorithm, args.iterations, args.overrides)
            result = measure(cfg, profile=args.profile)
            reference = REFERENCE.get((task, cfg.task.n_agents))
            if reference:
                paper, target = reference
                ratio = result["steps_per_s"] / paper
                verdict = (f"{paper:>6.0f} {ratio:>6.1f}x {target:>6.0f}x "
                           f"{'ok' if ratio >= target else 'MISSED'}")
            else:
                verdict = f"{'-':>6} {'-':>7} {'-':>7}"
            print(f"{task:<15} {algorithm:<10} {cfg.task.n_agents:>3} {num_envs:>5} "
                  f"{frames_per_batch(cfg):>6} {result['collect']:>7.2f}s "
                  f"{result['update']:>7.2f}s {result['metrics']:>7.2f}s "
                  f"{result['steps_per_s']:>11.0f} {verdict}", flush=True)
    print("collect/update/metrics: seconds per iteration; env-steps/s = frames / total time")


if __name__ == "__main__":
    main()
