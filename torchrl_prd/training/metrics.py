"""What a training iteration reports: episode rewards, task infos, relevant-set recovery."""
from __future__ import annotations

import math

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_prd.analysis import attention_recovery, relevant_set_precision_recall
from torchrl_prd.objectives import PRDLoss

__all__ = ["episode_metrics", "relevance_metrics", "evaluate", "flat_hparams"]


def flat_hparams(cfg: DictConfig) -> dict[str, int | float | str | bool]:
    """``{"a.b": value}`` with scalar values, the form every TorchRL logger's hparams accept."""
    flat = _flatten(OmegaConf.to_container(cfg, resolve=True))
    return {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in flat.items()}


def _flatten(tree, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def episode_metrics(data: TensorDictBase, info_keys: list[str], prefix: str) -> dict[str, float]:
    """Mean team reward of the episodes that ended in ``data``, per-agent reward and infos.

    The team reward of an episode is the sum over agents of their episode rewards (the
    quantity the paper plots); ``info/<name>`` are per-step, per-agent means.
    """
    done = data["next", "done"].squeeze(-1)
    episode_reward = data["next", "agents", "episode_reward"][done]  # [episodes, M, 1]
    metrics = {}
    if episode_reward.numel():
        team = episode_reward.sum((-2, -1))
        metrics[f"{prefix}/episode_reward"] = team.mean().item()
        metrics[f"{prefix}/episode_reward_std"] = team.std(unbiased=False).item()
        metrics[f"{prefix}/episode_reward_per_agent"] = episode_reward.mean().item()
    for name in info_keys:
        key = ("next", "agents", "info", name)
        if key in data.keys(True, True):
            metrics[f"{prefix}/info/{name}"] = data[key].float().mean().item()
    return metrics


def relevance_metrics(
    loss: PRDLoss, data: TensorDictBase, influence: torch.Tensor
) -> dict[str, float]:
    """The learned relevant sets ``w_ij > ε`` and the attention behind them, against the task.

    Set size (mean |R_i|) and precision/recall at the loss's ε, plus the threshold-free
    attention mass on true influencers, top-1 accuracy and the agent mass of uninfluenced
    streams (:func:`~torchrl_prd.analysis.attention_recovery`).
    """
    weight = loss.attention_weight(data)
    relevant = weight > loss.relevance_threshold
    precision, recall = relevant_set_precision_recall(relevant, influence)
    metrics = {
        "train/relevance/set_size": relevant.float().sum(-1).mean().item(),
        "train/relevance/precision": precision,
        "train/relevance/recall": recall,
    }
    recovery = attention_recovery(weight, influence)
    # a statistic over an empty set of streams (e.g. no uninfluenced stream) is not logged
    metrics.update(
        {f"train/relevance/{name}": v for name, v in recovery.items() if not math.isnan(v)}
    )
    return metrics


@torch.no_grad()
def evaluate(env: EnvBase, policy, max_steps: int, info_keys: list[str]) -> dict[str, float]:
    """One deterministic (greedy-action) episode in every env of ``env``."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(max_steps, policy, break_when_any_done=False)
    return episode_metrics(rollout, info_keys, prefix="eval")
