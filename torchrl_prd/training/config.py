"""Checks a training config before anything is built, naming the option at fault."""
from __future__ import annotations

from omegaconf import DictConfig

from torchrl_prd.envs import TASKS
from torchrl_prd.objectives import PRD_MODES

__all__ = ["ConfigError", "validate_config"]

LOSSES = ("prd", "coma", "coma_indiv")


class ConfigError(ValueError):
    """A training option with an impossible value."""


def _positive_int(cfg: DictConfig, path: str, *, minimum: int = 1) -> None:
    value = _get(cfg, path)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{path} must be an integer >= {minimum}, got {value!r}")


def _get(cfg: DictConfig, path: str):
    node = cfg
    for part in path.split("."):
        node = node[part]
    return node


def validate_config(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` for an unknown task/loss/mode or an impossible size or rate."""
    if cfg.task.name not in TASKS:
        raise ConfigError(f"task.name={cfg.task.name!r} is unknown; available: {sorted(TASKS)}")
    algo = cfg.algorithm
    if algo.loss not in LOSSES:
        raise ConfigError(f"algorithm.loss={algo.loss!r} is unknown; available: {list(LOSSES)}")
    if algo.loss == "prd":
        if algo.mode not in PRD_MODES:
            raise ConfigError(f"algorithm.mode={algo.mode!r} must be one of {list(PRD_MODES)}")
        eps = algo.relevance_threshold
        for name in ("start", "end"):
            if not 0.0 <= eps[name] <= 1.0:
                raise ConfigError(
                    f"algorithm.relevance_threshold.{name}={eps[name]} must lie in [0, 1]"
                )
        _positive_int(cfg, "algorithm.relevance_threshold.episodes", minimum=0)
        if algo.clip_epsilon is not None and not 0 < algo.clip_epsilon < 1:
            raise ConfigError(f"algorithm.clip_epsilon={algo.clip_epsilon} must be in (0, 1)")
    for path in ("algorithm.gae_lambda", "algorithm.critic_lambda", "loss.gamma"):
        if not 0.0 <= _get(cfg, path) <= 1.0:
            raise ConfigError(f"{path}={_get(cfg, path)} must lie in [0, 1]")
    for path in ("task.n_agents", "task.max_steps", "collector.num_envs",
                 "collector.num_workers", "collector.iterations", "algorithm.epochs"):
        _positive_int(cfg, path)
    _positive_int(cfg, "optim.critic_minibatch_episodes", minimum=0)
    for path in ("eval.interval", "checkpoint.interval", "eval.episodes"):
        _positive_int(cfg, path, minimum=0)
    for path in ("optim.actor_lr", "optim.critic_lr", "optim.max_grad_norm"):
        if not _get(cfg, path) > 0:
            raise ConfigError(f"{path}={_get(cfg, path)} must be > 0")
    if cfg.algorithm.get("target_update_tau") is not None and not 0 < algo.target_update_tau <= 1:
        raise ConfigError(f"algorithm.target_update_tau={algo.target_update_tau} must be in (0, 1]")
