"""The resume policy: which options a resumed run may change, and :func:`check_resume`."""
from __future__ import annotations

from omegaconf import DictConfig

from torchrl_prd.training.config import ConfigError, options

__all__ = ["RESUME_MAY_CHANGE", "check_resume"]

# what a resumed run may change: how long it runs and how it evaluates, logs and checkpoints
RESUME_MAY_CHANGE = (
    "collector.iterations", "eval.*", "logger.*", "checkpoint.interval", "progress_bar",
    "device", "distributed.*", "resume",
)


def _may_change_on_resume(key: str) -> bool:
    return any(
        key.startswith(allowed[:-1]) if allowed.endswith("*") else key == allowed
        for allowed in RESUME_MAY_CHANGE
    )


def check_resume(stored: DictConfig, requested: DictConfig, iteration: int) -> None:
    """Raise a one-line :class:`~torchrl_prd.training.ConfigError` unless ``requested``
    continues the run of ``stored`` (a checkpoint's config, at ``iteration``): every option
    outside :data:`RESUME_MAY_CHANGE` must agree, and ``collector.iterations`` must lie beyond
    it."""
    old, new = options(stored), options(requested)
    absent = "(absent)"
    differ = [
        key for key in sorted(old.keys() | new.keys())
        if old.get(key, absent) != new.get(key, absent) and not _may_change_on_resume(key)
    ]
    if differ:
        shown = ", ".join(
            f"{key}={old.get(key, absent)} (requested {new.get(key, absent)})" for key in differ
        )
        raise ConfigError(
            f"the checkpoint's run was trained with other options: {shown}; resume with the "
            f"run's options (only {', '.join(RESUME_MAY_CHANGE[:-1])} may change)"
        )
    if requested.collector.iterations <= iteration:
        raise ConfigError(
            f"collector.iterations={requested.collector.iterations} is not beyond the "
            f"checkpoint's iteration {iteration}: nothing left to train (set "
            f"collector.iterations > {iteration} to continue)"
        )
