"""Reproduce the paper's figures: one command per figure, at CPU or paper scale.

    python examples/reproduce.py fig2 [--scale cpu|paper] [--out results]   # reward curves
    python examples/reproduce.py fig3 [--scale ...]    # COMA ablations, paired agents M = 8
    python examples/reproduce.py fig4 [--scale ...]    # gradient variance, PRD vs Shared
    python examples/reproduce.py relevance [...]      # relevant-set recovery plots
    python examples/reproduce.py paired30 [...]       # PRD vs Shared at M = 30, long runs + Fig. 4
    python examples/reproduce.py baselines [...]      # PRD-AC, prd_ppo, MAPPO, IPPO: a table
    python examples/reproduce.py variants [...]       # why our Fig. 2 differs: task variants, scale
    python examples/reproduce.py table SUMMARY.csv --out TABLE.md  # a summary CSV as a table
    python examples/reproduce.py fig2 --dry-run        # print the commands only
    python examples/reproduce.py fig2 --tasks paired_agents,factory --algorithms prd_ac,shared_ac

Each figure is a Hydra multirun of ``examples/prd_ac.py`` (runs land in
``<out>/<figure>/<task>/<algorithm>/seed<k>/``) followed by ``examples/plot.py`` or
``examples/grad_variance.py``; ``--tasks``, ``--algorithms`` and ``--seeds`` run a subset.
``fig3`` reuses the paired-agents PRD-AC, Shared-AC and COMA runs
of ``fig2`` at CPU scale (same task size and settings), ``fig4`` the Shared-AC run's
checkpoints, ``relevance`` the PRD-AC runs' logs (both estimators): run ``fig2`` first. ``paired30`` is
self-contained: PRD-AC and Shared-AC on paired agents at the paper's M = 30 for 10 240
episodes (3 seeds at CPU scale), then the gradient-variance ratio along the Shared-AC run.
``baselines`` is self-contained too: PRD-AC and ``prd_ppo`` next to the users' baselines MAPPO
and IPPO (TorchRL's ClipPPOLoss, same actor) on the paper's tasks and two tasks from outside
(VMAS navigation, PettingZoo/mpe2 simple_spread), ending in ``baselines.md``: final team reward,
mean ± std across seeds, one row per task and one column per algorithm. ``variants`` (self-
contained) runs the paper's PRD-AC (``prd_ac_attention``), Shared-AC and Greedy-AC where our
Fig. 2 and the paper's differ:
collision v3 at the paper's 24 agents with our and the published indexing, social dilemma at
its 32 agents in both layouts, collision v1 and v2 at 4x the episodes, and the six tasks with
the paper's update schedule (about one actor step per episode); one sweep directory and one
figure per experiment (``docs/results.md``, "Why our Fig. 2 differs from the paper's").

Scales (``docs/results.md`` lists the exact numbers):

- ``cpu``: 5 seeds, 120 iterations of 32 episodes (3 840 episodes), ε 0 -> 0.01 over the first
  1 280 episodes, paired agents with M = 8 and collision v3 with 3 teams of 4 (M = 12); about
  an hour on 2 CPU cores for fig2.
- ``paper``: 5 seeds, 30 000 episodes, ε over the first 15 000, the paper's M (30 and 24).
"""
from __future__ import annotations

import argparse
import csv
import shlex
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent
SCALES = {
    "cpu": dict(seeds="0,1,2,3,4", iterations=120, envs=32, eps_episodes=1280, paired=8, v3=12),
    "paper": dict(seeds="0,1,2,3,4", iterations=940, envs=32, eps_episodes=15000, paired=30, v3=24),
}
# paired30: the paper's M = 30 for longer than the CPU-scale figures, ε over the first 3 200
PAIRED30 = {
    "cpu": dict(seeds="0,1,2", iterations=320, envs=32, eps_episodes=3200, paired=30, v3=24),
    "paper": dict(seeds="0,1,2,3,4", iterations=940, envs=32, eps_episodes=15000, paired=30,
                  v3=24),
}
FIG2_TASKS = ["paired_agents", "collision_v1", "collision_v2", "collision_v3", "social_dilemma",
              "factory"]
# the paper's PRD-AC is prd_ac_attention; prd_ac is the library's (relevance that tests actions)
FIG2_ALGORITHMS = "prd_ac,prd_ac_attention,shared_ac,greedy_ac,coma"
FIG3_EXTRA = "shared_ac_mc,global_gae,coma_indiv"
BASELINE_TASKS = [*FIG2_TASKS, "vmas/navigation", "pettingzoo/simple_spread"]
BASELINE_ALGORITHMS = "prd_ac,prd_ppo,mappo,ippo"
# the external tasks at their own default sizes, written out so that runs group by size
EXTERNAL_SIZES = {"vmas/navigation": 4, "pettingzoo/simple_spread": 3}
FIGURES = ("fig2", "fig3", "fig4", "relevance", "paired30", "baselines", "variants")
VARIANT_ALGORITHMS = "prd_ac_attention,shared_ac,greedy_ac"  # the paper's PRD-AC, as published
# the paper's update schedule: 32 joint steps per 32-episode batch, PPO's ratio clip
PAPER_SCHEDULE = ("algorithm.minibatches=32", "algorithm.clip_epsilon=0.2")
RELEVANCE_METRICS = ("precision", "recall", "influencer_mass", "top1_accuracy", "set_size")
# algorithms outside the PRD family: no ε schedule to rescale (conf/algorithm/coma*.yaml,
# mappo.yaml, ippo.yaml)
WITHOUT_THRESHOLD = {"coma", "coma_indiv", "mappo", "ippo"}


def task_size(task: str, scale: dict) -> list[str]:
    if task == "paired_agents":
        return [f"task.n_agents={scale['paired']}"]
    if task == "collision_v3":
        return [f"task.n_agents={scale['v3']}"]
    if task in EXTERNAL_SIZES:
        return [f"task.n_agents={EXTERNAL_SIZES[task]}"]
    return []


def train_commands(task: str, algorithms: str, scale: dict, sweep_dir: Path, *extra: str):
    """Multiruns of ``algorithms`` (comma-separated) on ``task``: one for the PRD family with
    its ε schedule at this scale, one for the algorithms without an ε."""
    names = algorithms.split(",")
    families = [
        ([a for a in names if a not in WITHOUT_THRESHOLD],
         [f"algorithm.relevance_threshold.episodes={scale['eps_episodes']}"]),
        ([a for a in names if a in WITHOUT_THRESHOLD], []),
    ]
    return [
        train_command(task, ",".join(group), scale, sweep_dir, *options, *extra)
        for group, options in families if group
    ]


def train_command(task: str, algorithms: str, scale: dict, sweep_dir: Path, *extra: str):
    checkpoints = max(scale["iterations"] // 6, 1)  # six points for Fig. 4
    return [
        sys.executable, str(EXAMPLES / "prd_ac.py"), "-m", f"+task={task}",
        *task_size(task, scale), f"algorithm={algorithms}", f"seed={scale['seeds']}",
        f"collector.iterations={scale['iterations']}", f"collector.num_envs={scale['envs']}",
        f"checkpoint.interval={checkpoints}", "progress_bar=false", f"hydra.sweep.dir={sweep_dir}",
        *extra,
    ]


def plot_command(*args: str):
    return [sys.executable, str(EXAMPLES / "plot.py"), *args]


def commands(figure: str, scale: dict, out: Path, tasks: list[str] | None = None,
             algorithms: str | None = None) -> list[list[str]]:
    fig2 = out / "fig2"
    if figure == "fig2":
        runs = [command for task in tasks or FIG2_TASKS
                for command in train_commands(task, algorithms or FIG2_ALGORITHMS, scale, fig2)]
        return runs + [plot_command(str(fig2), "--out", str(fig2 / "fig2.png"),
                                    "--csv", str(fig2 / "fig2_summary.csv"), "--smooth", "5")]
    if figure == "fig3":
        fig3 = out / "fig3"
        paired = [f"task.n_agents={scale['paired']}"]
        runs = train_commands("paired_agents", algorithms or FIG3_EXTRA, scale, fig3)
        if scale["paired"] != 8:  # fig2's paired runs have another size: run the rest too
            runs = train_commands("paired_agents", f"prd_ac,shared_ac,coma,{FIG3_EXTRA}",
                                  {**scale, "paired": 8}, fig3)
            paired = []
        reused = [str(fig2 / "paired_agents" / name) for name in ("prd_ac", "shared_ac", "coma")]
        return runs + [plot_command(str(fig3), *(reused if paired else []),
                                    "--out", str(fig3 / "fig3.png"),
                                    "--csv", str(fig3 / "fig3_summary.csv"), "--smooth", "5")]
    if figure == "fig4":
        return [variance_command(fig2 / "paired_agents" / "shared_ac" / "seed0", out / "fig4")]
    if figure == "relevance":
        prd_runs = [str(fig2 / task / name) for task in tasks or FIG2_TASKS
                    for name in ("prd_ac", "prd_ac_attention")]
        return [
            plot_command(*prd_runs, "--metric", f"train/relevance/{metric}", "--out",
                         str(out / "relevance" / f"{metric}.png"), "--csv",
                         str(out / "relevance" / f"{metric}.csv"), "--smooth", "5")
            for metric in RELEVANCE_METRICS
        ]
    if figure == "paired30":
        runs = out / "paired30"
        return [
            *train_commands("paired_agents", algorithms or "prd_ac,shared_ac", scale, runs),
            plot_command(str(runs), "--out", str(runs / "reward.png"),
                         "--csv", str(runs / "reward_summary.csv"), "--smooth", "5"),
            variance_command(runs / "paired_agents" / "shared_ac" / "seed0", runs / "fig4"),
        ]
    if figure == "baselines":
        runs = out / "baselines"
        summary = runs / "baselines_summary.csv"
        return [
            *[command for task in tasks or BASELINE_TASKS
              for command in train_commands(task, algorithms or BASELINE_ALGORITHMS, scale, runs)],
            plot_command(str(runs), "--out", str(runs / "baselines.png"), "--csv", str(summary),
                         "--smooth", "5"),
            [sys.executable, str(Path(__file__).resolve()), "table", str(summary),
             "--out", str(runs / "baselines.md")],
        ]
    if figure == "variants":
        return variant_commands(scale, out / "variants", tasks, algorithms or VARIANT_ALGORITHMS)
    raise SystemExit(f"unknown figure {figure!r}; choose one of {FIGURES}")


def variant_commands(scale: dict, out: Path, tasks: list[str] | None, algorithms: str):
    """``variants``' experiments, each in its own sweep directory (variants of one task share
    its name, which names the runs' directories), each followed by its figure."""
    # 4x the CPU scale's episodes (the paper scale's 30 000 are more already)
    longer = {**scale, "iterations": max(scale["iterations"], 4 * SCALES["cpu"]["iterations"])}
    experiments = [  # (name, task, scale, extra overrides)
        ("collision_v3_24", "collision_v3", {**scale, "v3": 24}, ()),
        ("collision_v3_24_name_digit", "collision_v3_name_digit", {**scale, "v3": 24}, ()),
        ("social_dilemma_32", "social_dilemma", scale, ("task.n_agents=32",)),
        ("social_dilemma_32_paper2022", "social_dilemma_paper2022", scale, ()),
        ("collision_v1_4x", "collision_v1", longer, ()),
        ("collision_v2_4x", "collision_v2", longer, ()),
        *((f"{task}_paper_schedule", task, scale, PAPER_SCHEDULE) for task in FIG2_TASKS),
    ]
    wanted = set(tasks) if tasks else None
    result = []
    for name, task, experiment_scale, extra in experiments:
        if wanted is not None and task.removesuffix("_name_digit").removesuffix(
            "_paper2022"
        ) not in wanted:
            continue
        runs = out / name
        if task == "collision_v3_name_digit":  # task_size knows the plain task's size only
            extra = (f"task.n_agents={experiment_scale['v3']}", *extra)
        result += [
            *train_commands(task, algorithms, experiment_scale, runs, *extra),
            plot_command(str(runs), "--out", str(runs / f"{name}.png"),
                         "--csv", str(runs / f"{name}_summary.csv"), "--smooth", "5"),
        ]
    return result


def summary_table(rows: list[dict[str, str]]) -> str:
    """A Markdown table of ``plot.py --csv`` rows: one row per task (and size), one column per
    algorithm (the PRD family first), cells ``mean ± std (seeds)`` of the final team reward."""
    preferred = BASELINE_ALGORITHMS.split(",")
    algorithms = sorted(
        dict.fromkeys(row["algorithm"] for row in rows),
        key=lambda name: preferred.index(name) if name in preferred else len(preferred),
    )
    tasks = list(dict.fromkeys((row["task"], row["n_agents"]) for row in rows))
    cells = {
        (row["task"], row["n_agents"], row["algorithm"]):
            f"{float(row['mean']):.3f} ± {float(row['std']):.3f} ({row['seeds']})"
        for row in rows
    }
    lines = [
        "| task | M | " + " | ".join(algorithms) + " |",
        "|---|---|" + "---|" * len(algorithms),
    ]
    for task, n_agents in tasks:
        values = [cells.get((task, n_agents, algorithm), "–") for algorithm in algorithms]
        lines.append(f"| {task} | {n_agents} | " + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"


def write_table(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(
        prog="reproduce.py table",
        description="A plot.py --csv summary as a task x algorithm Markdown table.",
    )
    parser.add_argument("summary", type=Path, help="CSV written by plot.py --csv")
    parser.add_argument("--out", type=Path, required=True, help="Markdown file to write")
    args = parser.parse_args(argv)
    if not args.summary.is_file():
        parser.error(f"{args.summary}: no such file")
    with open(args.summary, newline="") as f:
        rows = list(csv.DictReader(f))
    columns = set(rows[0]) if rows else set()
    missing = sorted({"task", "n_agents", "algorithm", "seeds", "mean", "std"} - columns)
    if missing:
        parser.error(f"{args.summary}: not a plot.py --csv summary (no {', '.join(missing)})")
    table = summary_table(rows)
    args.out.write_text(table)
    print(table, end="")


def variance_command(run: Path, out: Path) -> list[str]:
    return [sys.executable, str(EXAMPLES / "grad_variance.py"), str(run), "--episodes", "100",
            "--out", str(out)]


def fig2_inputs(figure: str, scale: dict, out: Path, tasks: list[str] | None) -> list[Path]:
    """The runs of ``fig2`` that ``figure`` reads (fig3, fig4 and relevance reuse them)."""
    fig2 = out / "fig2"
    if figure == "fig4":
        return [fig2 / "paired_agents" / "shared_ac" / "seed0"]
    if figure == "relevance":
        return [fig2 / task / name for task in tasks or FIG2_TASKS
                for name in ("prd_ac", "prd_ac_attention")]
    if figure == "fig3" and scale["paired"] == 8:
        return [fig2 / "paired_agents" / name for name in ("prd_ac", "shared_ac", "coma")]
    return []


def main() -> None:
    if sys.argv[1:2] == ["table"]:
        return write_table(sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("figure", choices=FIGURES, help="fig3, fig4 and relevance read the "
                        "runs of fig2 (same --scale and --out): run fig2 first")
    parser.add_argument("--scale", choices=sorted(SCALES), default="cpu")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--tasks", default=None, help=f"comma-separated subset of {FIG2_TASKS} "
                        "(baselines: also vmas/<scenario>, pettingzoo/<env>)")
    parser.add_argument("--algorithms", default=None, help="comma-separated algorithm names")
    parser.add_argument("--seeds", default=None, help="comma-separated seeds (e.g. 0,1,2)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands only")
    args = parser.parse_args()
    tasks = args.tasks.split(",") if args.tasks else None
    known = set(FIG2_TASKS)
    if args.figure == "baselines":  # the example checks which external tasks exist
        known |= {task for task in tasks or () if task.startswith(("vmas/", "pettingzoo/"))}
    unknown = sorted(set(tasks or ()) - known)
    if unknown:
        parser.error(f"unknown tasks {unknown}; choose from {FIG2_TASKS}")
    scale = dict((PAIRED30 if args.figure == "paired30" else SCALES)[args.scale])
    if args.seeds:
        scale["seeds"] = args.seeds
    out = args.out.resolve() / args.scale
    missing = [path for path in fig2_inputs(args.figure, scale, out, tasks) if not path.exists()]
    if missing and not args.dry_run:
        parser.exit(2, f"reproduce.py: error: {args.figure} reads fig2's runs and {missing[0]} "
                       f"is missing: run `reproduce.py fig2 --scale {args.scale}` first\n")
    for command in commands(args.figure, scale, out, tasks, args.algorithms):
        print("$", shlex.join(command), flush=True)
        if not args.dry_run:
            (out / "relevance").mkdir(parents=True, exist_ok=True)
            if subprocess.run(command).returncode:  # its own error is printed above
                parser.exit(1, f"reproduce.py: error: this command failed: {shlex.join(command)}\n")


if __name__ == "__main__":
    main()
