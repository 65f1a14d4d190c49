"""The training example's config for a benchmark row ``task:M``, as its command line composes it."""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


def example_config(task: str, n_agents: int, iterations: int, *extra: str) -> DictConfig:
    """``examples/prd_ac.py``'s config for ``task`` at ``n_agents``, ``iterations`` batches, no
    evaluation, checkpoints or progress bar; paired agents at M = 4 is the embedded default."""
    overrides = [f"task.n_agents={n_agents}", "eval.interval=0", "checkpoint.interval=0",
                 "progress_bar=false", f"collector.iterations={iterations}", *extra]
    if task != "paired_agents" or n_agents != 4:
        overrides.insert(0, f"+task={task}")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("prd_ac", overrides=overrides)


def row_arguments(description: str, default_rows: list[str], overrides_help: str):
    """A parser with the benchmark rows' shared options: ``--rows task:M``, ``--threads`` and
    trailing Hydra overrides; :func:`parse_rows` reads it."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--rows", nargs="+", default=default_rows, help="task:M")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("overrides", nargs="*", help=f"Hydra overrides {overrides_help}, after --")
    return parser


def parse_rows(parser: argparse.ArgumentParser) -> argparse.Namespace:
    """The parsed arguments, with torch's intra-op threads set from ``--threads``."""
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    return args
