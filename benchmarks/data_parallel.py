"""Data-parallel scaling of the training example: env-steps/s at 1, 2, ... torchrun ranks.

Each rank count runs ``torchrun --standalone --nproc-per-node N examples/prd_ac.py`` on the
same task and the same global batch (``collector.num_envs`` episodes over all ranks) for
``--iterations`` batches, with ``--threads`` torch threads per rank (default: the machine's
cores over N, so every row uses the same cores), and reads rank 0's logged
``train/env_steps_per_s`` (whole iterations: collection, update, metrics); the first
``--warmup`` iterations are dropped. The rows run one after another, each in its own fresh
processes.

Columns: ``ranks``, ``threads`` per rank, ``env-steps/s`` (the median over the timed
iterations), ``speed-up`` over the first row, ``efficiency`` (speed-up / ranks × the first
row's ranks), and, per iteration, the optimiser ``steps`` every rank takes in lockstep (one
joint step, the critic's own steps) and the ``all-reduce`` bytes each rank sends and
receives: one gradient buffer per step, ``4 ×`` the parameters of the networks it steps
(plus a few counters). A ring all-reduce moves about ``2 (N − 1) / N`` of a buffer per rank,
so the traffic per rank stays flat as N grows while the compute per rank falls as 1 / N.

Usage::

    python benchmarks/data_parallel.py                                 # paired agents M = 30
    python benchmarks/data_parallel.py --ranks 1 2 --task collision_v1 --n-agents 8
    python benchmarks/data_parallel.py --ranks 1 2 4 --threads 4 -- algorithm=mappo
"""
from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from hydra import compose, initialize_config_dir

from torchrl_prd.training import build

ROOT = Path(__file__).resolve().parents[1]


def parameter_counts(overrides: list[str]) -> tuple[int, int, int]:
    """The actor's and critic's parameter counts, and the critic's own steps per batch."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("prd_ac", overrides=overrides)
    run = build(cfg, collector=False)
    actor = sum(p.numel() for p in run.loss.actor_network_params.values(True, True))
    critic = sum(p.numel() for p in run.loss.critic_network_params.values(True, True))
    return actor, critic, run.updater.critic_steps(cfg.collector.num_envs)


def run_ranks(ranks: int, threads: int, overrides: list[str], out: Path) -> list[float]:
    """Rank 0's env-steps/s per iteration of a torchrun job of ``ranks`` ranks."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc-per-node={ranks}", str(ROOT / "examples" / "prd_ac.py"), *overrides,
               "eval.interval=0", "checkpoint.interval=0", "progress_bar=false",
               f"hydra.run.dir={out}"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"{ranks} ranks failed:\n{done.stderr[-3000:]}")
    (log,) = out.glob("logs/*/scalars/train/env_steps_per_s.csv")
    with open(log) as rows:
        return [float(row[-1]) for row in csv.reader(rows)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads per rank (default: cores / ranks)")
    parser.add_argument("--task", default="paired_agents")
    parser.add_argument("--n-agents", type=int, default=30)
    parser.add_argument("--num-envs", type=int, default=32, help="episodes per batch, all ranks")
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides, after --")
    args = parser.parse_args()

    overrides = [f"+task={args.task}", f"task.n_agents={args.n_agents}",
                 f"collector.num_envs={args.num_envs}",
                 f"collector.iterations={args.iterations}", *args.overrides]
    actor, critic, critic_steps = parameter_counts(overrides)
    cores = os.cpu_count() or 1
    joint_bytes = 4 * (actor + critic)
    per_iteration = joint_bytes + critic_steps * 4 * critic
    print(f"{args.task} M={args.n_agents}, {args.num_envs} episodes per batch over all ranks, "
          f"{args.iterations} iterations ({args.warmup} warm-up), {cores} cores; parameters: "
          f"actor {actor:,}, critic {critic:,}")
    print(f"{'ranks':>5} {'threads':>7} {'env-steps/s':>11} {'speed-up':>8} {'efficiency':>10} "
          f"{'steps':>5} {'all-reduce':>12}")
    base = None
    with tempfile.TemporaryDirectory() as tmp:
        for ranks in args.ranks:
            threads = args.threads or max(cores // ranks, 1)
            rates = run_ranks(ranks, threads, overrides, Path(tmp) / f"ranks{ranks}")
            rate = statistics.median(rates[args.warmup:] or rates)
            base = base or (rate, ranks)
            speed_up = rate / base[0]
            efficiency = speed_up * base[1] / ranks
            traffic = "-" if ranks == 1 else f"{per_iteration / 2**20:.1f} MiB"
            print(f"{ranks:>5} {threads:>7} {rate:>11.0f} {speed_up:>7.2f}x {efficiency:>10.2f} "
                  f"{1 + critic_steps:>5} {traffic:>12}")


if __name__ == "__main__":
    main()
