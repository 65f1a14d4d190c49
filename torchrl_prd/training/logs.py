"""The run's logger: TorchRL's, in the run directory's ``logs/``, continued there on resume.

CSV scalars land in ``logs/<experiment>/scalars/<metric>.csv`` as ``step,value`` lines with
step = cumulative episodes (what ``torchrl_prd.analysis`` reads back).
"""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import get_logger, Logger

from torchrl_prd.training.metrics import flat_hparams

__all__ = ["experiment_name", "make_logger", "drop_scalars_after"]


def experiment_name(cfg: DictConfig) -> str:
    """``<task>_<algorithm>_seed<k>`` as one folder name (task ``vmas/x`` as ``vmas-x``)."""
    task = cfg.task.name.replace("/", "-")
    return f"{task}_{cfg.algorithm.name}_seed{cfg.seed}"


def make_logger(cfg: DictConfig, *, state: dict[str, Any] | None = None, step: int = 0) -> Logger:
    """A ``cfg.logger.backend`` logger writing under ``./logs`` (the run directory's).

    A new run's logger records the config as hyperparameters. With ``state`` (the logger
    state of the checkpoint a run resumes) it continues that experiment, in ``./logs`` even if
    the run directory has moved; CSV scalars logged after ``step`` (the checkpoint's episode
    count) are dropped first, so resuming from an earlier checkpoint logs no step twice.
    TensorBoard event files keep their later points.
    """
    log_dir = Path("logs").resolve()
    if state is not None:
        state = {**state, "log_dir": str(log_dir)}
        if cfg.logger.backend == "csv":
            drop_scalars_after(log_dir / state["exp_name"] / "scalars", step)
    logger = get_logger(
        cfg.logger.backend,
        logger_name=str(log_dir),
        experiment_name=experiment_name(cfg),
        state_dict=state,
        wandb_kwargs={
            "project": cfg.logger.get("project", "torchrl_prd"),
            "offline": cfg.logger.get("offline", True),
            "config": OmegaConf.to_container(cfg, resolve=True),
        },
    )
    if state is None:
        logger.log_hparams(flat_hparams(cfg))
    return logger


def drop_scalars_after(folder: str | Path, step: float) -> None:
    """Remove the lines of every ``step,value`` CSV file below ``folder`` whose step is
    beyond ``step`` (the partly written last line of an interrupted run too)."""
    for path in Path(folder).rglob("*.csv"):
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        kept = [row for row in rows if _step(row) is not None and _step(row) <= step]
        if len(kept) < len(rows):
            tmp = path.with_suffix(".csv.tmp")
            with open(tmp, "w", newline="") as f:
                csv.writer(f, lineterminator="\n").writerows(kept)
            tmp.replace(path)


def _step(row: list[str]) -> float | None:
    try:
        float(row[1])
        return float(row[0])
    except (ValueError, IndexError):
        return None
