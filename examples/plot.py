"""Plot training runs of ``examples/prd_ac.py``: reward curves across seeds, or learned attention.

    # reward vs episodes, mean ± std across seeds, one panel per task (paper Fig. 2 style)
    python examples/plot.py multirun/2026-01-01_00-00-00 --out fig2.png --smooth 5
    python examples/plot.py outputs/paired_agents --metric eval/episode_reward --csv final.csv

    # a PRD run's learned attention w_ij next to the task's ground-truth influence graph
    python examples/plot.py attention outputs/paired_agents/prd_ac/seed0_... --out heat.png

Run arguments may be run directories or any folders above them (searched for
``.hydra/config.yaml``); runs are grouped by (task, M, algorithm) from their configs. ``--csv``
writes each group's final value: per seed the mean over its last 10% of episodes, then mean
and std across seeds. (A run directory literally named ``attention`` needs ``./attention``.)
"""
from __future__ import annotations

import argparse
import csv
import sys

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402

from torchrl_prd.analysis import (  # noqa: E402
    aggregate_curves,
    attention_weights,
    final_summary,
    find_runs,
    Run,
)


def plot_curves(args: argparse.Namespace) -> None:
    runs = find_runs(args.runs)
    curves = aggregate_curves(runs, args.metric, window=args.smooth)
    tasks = sorted({(task, n_agents) for task, n_agents, _ in curves})
    algorithms = sorted({algo for *_, algo in curves})
    colors = {algo: f"C{i % 10}" for i, algo in enumerate(algorithms)}  # same across panels

    cols = min(len(tasks), 3)
    rows = -(-len(tasks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.8 * rows), squeeze=False)
    for ax, (task, n_agents) in zip(axes.flat, tasks):
        for algo in algorithms:
            curve = curves.get((task, n_agents, algo))
            if curve is None:
                continue
            label = f"{algo} ({curve.num_seeds} seed{'s' * (curve.num_seeds != 1)})"
            marker = "o" if curve.episodes.size == 1 else None  # a lone point has no line
            ax.plot(curve.episodes, curve.mean, color=colors[algo], label=label, marker=marker)
            ax.fill_between(curve.episodes, curve.mean - curve.std, curve.mean + curve.std,
                            color=colors[algo], alpha=0.25, linewidth=0)
        ax.set_title(f"{task} (M = {n_agents})")
        ax.set_xlabel("episodes")
        ax.set_ylabel(args.metric)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    for ax in axes.flat[len(tasks):]:
        ax.set_visible(False)
    if args.title:
        fig.suptitle(args.title)
    fig.tight_layout()
    fig.savefig(args.out, dpi=args.dpi)
    print(f"wrote {args.out}: {len(runs)} run(s) in {len(curves)} (task, M, algorithm) group(s)")

    if args.csv:
        summary = final_summary(runs, args.metric, fraction=args.final_fraction)
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(summary[0]))
            writer.writeheader()
            writer.writerows(summary)
        for row in summary:
            print(f"  {row['task']:<15} M={row['n_agents']:<3} {row['algorithm']:<13} "
                  f"{row['mean']:10.4f} ± "
                  f"{row['std']:.4f}  ({row['seeds']} seeds, {row['episodes']} episodes)")
        print(f"wrote {args.csv}")


def plot_attention(args: argparse.Namespace) -> None:
    run = Run.load(args.run)
    weights, influence, threshold = attention_weights(
        run, checkpoint=args.checkpoint, num_envs=args.num_envs, steps=args.steps,
        seed=args.seed, device=args.device,
    )
    n_agents = weights.shape[-1]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.8))
    image = left.imshow(weights.numpy(), cmap="viridis", vmin=0)
    fig.colorbar(image, ax=left, fraction=0.046, pad=0.04)
    left.set_title(f"learned attention $w_{{ij}}$ (ε = {threshold:.3g})")
    right.imshow(influence.float().numpy(), cmap="Greys", vmin=0, vmax=1)
    right.set_title("ground-truth influence graph")
    for ax in (left, right):
        ax.set_xlabel("j (reward agent)")
        ax.set_ylabel("i (acting agent)")
        if n_agents <= 16:  # readable tick labels only for small teams
            ax.set_xticks(range(n_agents))
            ax.set_yticks(range(n_agents))
    default_title = f"{run.task} (M = {run.n_agents}) / {run.algorithm} / seed {run.seed}"
    fig.suptitle(args.title or default_title)
    fig.tight_layout()
    fig.savefig(args.out, dpi=args.dpi)
    print(f"wrote {args.out}")


def parse_args(argv: list[str]) -> argparse.Namespace:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", required=True, help="output PNG")
    common.add_argument("--title", default=None)
    common.add_argument("--dpi", type=int, default=120)

    if argv[:1] == ["attention"]:
        parser = argparse.ArgumentParser(
            prog="plot.py attention", parents=[common],
            description="Heat-map of a PRD run's learned attention vs the influence graph.",
        )
        parser.add_argument("run", help="run directory (holding .hydra/config.yaml)")
        parser.add_argument("--checkpoint", default=None,
                            help="checkpoint file (default: RUN/checkpoints/last.pt)")
        parser.add_argument("--num-envs", type=int, default=8, help="envs in the rollout")
        parser.add_argument("--steps", type=int, default=None,
                            help="rollout steps (default: one episode, task.max_steps)")
        parser.add_argument("--seed", type=int, default=0, help="seed of the rollout envs")
        parser.add_argument("--device", default=None, help="override the run's device")
        args = parser.parse_args(argv[1:])
        args.command = plot_attention
        return args

    parser = argparse.ArgumentParser(
        prog="plot.py", parents=[common],
        description="Reward vs episodes, mean ± std across seeds, per task and algorithm. "
        "`plot.py attention RUN --out PNG` draws a run's learned attention instead.",
    )
    parser.add_argument("runs", nargs="+", help="run directories or folders above them")
    parser.add_argument("--metric", default="train/episode_reward")
    parser.add_argument("--smooth", type=int, default=1,
                        help="moving-average window in logged points (per seed)")
    parser.add_argument("--csv", default=None, help="write final mean ± std per group here")
    parser.add_argument("--final-fraction", type=float, default=0.1,
                        help="last fraction of episodes averaged for --csv")
    args = parser.parse_args(argv)
    if args.smooth < 1:
        parser.error(f"--smooth must be >= 1, got {args.smooth}")
    args.command = plot_curves
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        args.command(args)
    # bad paths, runs that cannot be aligned, COMA runs in attention mode (NoAttentionError)
    except (FileNotFoundError, ValueError) as err:
        sys.exit(f"error: {err}")


if __name__ == "__main__":
    main()
