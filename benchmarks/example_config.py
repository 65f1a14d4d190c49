"""The training example's config for a benchmark row ``task:M``, as its command line composes it."""
from __future__ import annotations

from pathlib import Path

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
