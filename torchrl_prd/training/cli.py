"""The Hydra command line of the training example: where a resumed run writes.

``conf/prd_ac.yaml`` sets ``hydra.run.dir: ${resumed_run_dir_or:<a new directory>}``, so that
``resume=<checkpoint or run dir>`` continues in the run's own directory (logs and checkpoints
together) instead of a new one. Call :func:`register_resolvers` before Hydra composes.
"""
from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_prd.training.checkpoint import RUN_CONFIG, run_dir_of

__all__ = ["register_resolvers", "resumed_run_dir_or"]


def resumed_run_dir_or(new_dir: str, *, _root_: DictConfig) -> str:
    """The directory of the run ``resume`` points at (a checkpoint in it, or the run
    directory itself), else ``new_dir``. Hydra resolves it in the directory the command was
    started in, so a relative ``resume`` works."""
    resume = _root_.get("resume")
    if not resume:
        return new_dir
    path = Path(resume)
    run_dir = path if (path / RUN_CONFIG).is_file() else run_dir_of(path)
    return str(run_dir) if run_dir is not None else new_dir


def register_resolvers() -> None:
    OmegaConf.register_new_resolver("resumed_run_dir_or", resumed_run_dir_or, replace=True)
