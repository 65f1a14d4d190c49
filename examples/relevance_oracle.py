"""Grade trained runs' relevance against the behavioural oracle and the structural graph.

    python examples/relevance_oracle.py <run dirs or folders above them> [--envs 32]

For each run's last checkpoint: the behavioural influence ``I_ij`` under its trained policy
(:func:`torchrl_prd.analysis.oracle.behavioural_influence`: branch agent i's action, replay the
policy for ``--horizon`` steps, the variance of stream j's return across i's actions), its
graph at ``--tolerance`` of each stream's strongest influence, and the run's relevance (the
loss's :meth:`~torchrl_prd.PRDLoss.relevance` on fresh episodes) graded by influence AUC
against both graphs; for :class:`~torchrl_prd.ActionTestRelevance` also its evidence, the
significance ``s_ij`` before the fallback that lifts streams without an established
influencer. Prints one row per run; ``--csv`` writes them.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_prd import PRDLoss
from torchrl_prd.analysis import find_runs
from torchrl_prd.analysis.grad_variance import collect_episodes
from torchrl_prd.analysis.oracle import behavioural_graph, behavioural_influence
from torchrl_prd.analysis.relevance import attention_recovery
from torchrl_prd.envs import influence_graph
from torchrl_prd.training import restore
from torchrl_prd.training.builders import make_task_env

COLUMNS = ["run", "task", "algorithm", "seed", "structural_edges", "oracle_edges",
           "oracle_auc_vs_structural", "auc_vs_structural", "auc_vs_oracle",
           "evidence_auc_vs_structural", "evidence_auc_vs_oracle"]


def grade(run_dir, envs: int, horizon: int, tolerance: float, seed: int,
          branch_steps: tuple[int, ...], save: str | None = None) -> dict:
    run = restore(run_dir)
    if not isinstance(run.loss, PRDLoss):
        raise SystemExit(f"{run_dir}: not a PRD-family run ({type(run.loss).__name__})")
    cfg = run.cfg
    if max(branch_steps) >= cfg.task.max_steps:
        raise SystemExit(f"{run_dir}: --branch-steps must be below its episodes' "
                         f"{cfg.task.max_steps} steps, got {max(branch_steps)}")
    env = make_task_env(cfg, num_envs=envs, seed=seed)
    structural = influence_graph(env)
    with set_exploration_type(ExplorationType.RANDOM):
        oracle = behavioural_influence(env, run.actor, branch_steps=branch_steps,
                                       horizon=horizon, seed=seed, gamma=cfg.algorithm.gamma)
        data = collect_episodes(env, run.actor, cfg.task.max_steps, seed=seed)
    relevance = run.loss.relevance(data)
    significance = getattr(run.loss.relevance_estimator, "significance", None)
    evidence = significance().unsqueeze(0) if significance is not None else None
    graph = behavioural_graph(oracle, tolerance)
    if save is not None:  # everything the grades read, to re-grade at other tolerances
        name = f"{cfg.task.name}_{cfg.algorithm.name}_seed{cfg.seed}.pt"
        torch.save({"influence": oracle, "structural": structural, "relevance": relevance[0, 0],
                    "evidence": None if evidence is None else evidence[0]}, Path(save) / name)

    def auc(score, truth):
        return float("nan") if score is None else attention_recovery(score, truth)["influence_auc"]

    return {
        "run": str(run_dir), "task": cfg.task.name, "algorithm": cfg.algorithm.name,
        "seed": cfg.seed, "structural_edges": int(structural.sum()),
        "oracle_edges": int(graph.sum()),
        "oracle_auc_vs_structural": auc(oracle.unsqueeze(0), structural),
        "auc_vs_structural": auc(relevance, structural), "auc_vs_oracle": auc(relevance, graph),
        "evidence_auc_vs_structural": auc(evidence, structural),
        "evidence_auc_vs_oracle": auc(evidence, graph),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="run directories or folders above them")
    parser.add_argument("--envs", type=int, default=32, help="states per branch point")
    parser.add_argument("--branch-steps", type=int, nargs="+", default=[5, 15, 25],
                        help="steps of an episode at which to branch")
    parser.add_argument("--horizon", type=int, default=10, help="steps of each branch")
    parser.add_argument("--tolerance", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=123)
    parser.add_argument("--csv", help="write the rows here")
    parser.add_argument("--save", help="a folder: each run's I_ij, graphs and relevance (.pt)")
    args = parser.parse_args(argv)
    if args.save:
        Path(args.save).mkdir(parents=True, exist_ok=True)
    rows = [grade(run.path, args.envs, args.horizon, args.tolerance, args.seed,
                  tuple(args.branch_steps), args.save) for run in find_runs(args.runs)]
    print(" ".join(f"{c:>12}" for c in COLUMNS[1:]))
    for row in rows:
        print(" ".join(f"{row[c]:>12.3f}" if isinstance(row[c], float) else f"{row[c]!s:>12}"
                       for c in COLUMNS[1:]))
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, COLUMNS)
            writer.writeheader()
            writer.writerows(rows)


if __name__ == "__main__":
    main(sys.argv[1:])
