"""What a training iteration reports: episode rewards, task infos, relevant-set recovery
(the measures are :mod:`torchrl_prd.objectives.relevance`'s)."""
from __future__ import annotations

import math

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_prd.objectives import PRDLoss
from torchrl_prd.objectives.relevance import (
    attention_recovery,
    relevant_pairs,
    relevant_set_precision_recall,
)
from torchrl_prd.precision import autocast, data_device
from torchrl_prd.training.config import options

__all__ = [
    "episode_metrics",
    "evaluate",
    "flat_hparams",
    "relevance_metrics",
]


def flat_hparams(cfg: DictConfig) -> dict[str, int | float | str | bool]:
    """``{"a.b": value}`` with scalar values, the form every TorchRL logger's hparams accept."""
    return {
        k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in options(cfg).items()
    }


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
    loss: PRDLoss, data: TensorDictBase, influence: torch.Tensor, *, precision: str = "fp32"
) -> dict[str, float]:
    """The learned relevant sets and the relevance behind them (the critic's attention by
    default), against the task.

    Set size (mean |R_i|) and precision/recall of the sets the loss's gate uses (its ε and ρ,
    :func:`~torchrl_prd.objectives.relevant_pairs`), plus the threshold-free attention mass on
    true influencers, top-1 accuracy, influence AUC and the agent mass of uninfluenced streams
    (:func:`~torchrl_prd.analysis.attention_recovery`); with
    :class:`~torchrl_prd.ActionTestRelevance`, ``evidence_auc``: the AUC of its significance
    ``s_ij``, before the fallback that lifts streams without an established influencer. The
    critic runs at the training's ``precision`` (its weights come out fp32 either way).
    """
    with autocast(precision, data_device(data)):
        weight = loss.relevance(data)
    if influence.ndim == 2:
        weight = _without_replicas(weight)
    relevant = relevant_pairs(weight, loss.relevance_threshold, loss.relative_threshold)
    precision, recall = relevant_set_precision_recall(relevant, influence)
    metrics = {
        "train/relevance/set_size": relevant.float().sum(-1).mean().item(),
        "train/relevance/precision": precision,
        "train/relevance/recall": recall,
    }
    recovery = attention_recovery(weight, influence)
    significance = getattr(loss.relevance_estimator, "significance", None)
    if significance is not None:  # ActionTestRelevance: the evidence behind the relevance
        evidence = attention_recovery(significance().unsqueeze(0), influence)
        recovery["evidence_auc"] = evidence["influence_auc"]
    # a statistic over an empty set of streams (e.g. no uninfluenced stream) is not logged
    metrics.update(
        {f"train/relevance/{name}": v for name, v in recovery.items() if not math.isnan(v)}
    )
    return metrics


def _without_replicas(relevance: torch.Tensor) -> torch.Tensor:
    """``relevance`` ``[*B, M, M]`` with each batch dim it is expanded over cut to size 1.

    A running estimate (:class:`~torchrl_prd.modules.relevance.RunningRelevance`) is one
    ``[M, M]`` expanded over every frame; against a fixed influence graph, pooled precision,
    recall, means and the AUC are the same on one copy (replicas scale every count alike), and
    at paired agents M = 30 scoring the 1 600 copies cost 60 ms per iteration.
    """
    return relevance[tuple(slice(0, 1) if stride == 0 else slice(None)
                           for stride in relevance.stride()[:-2])]


@torch.no_grad()
def evaluate(env: EnvBase, policy, max_steps: int, info_keys: list[str]) -> dict[str, float]:
    """One deterministic (greedy-action) episode in every env of ``env``."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(max_steps, policy, break_when_any_done=False)
    return episode_metrics(rollout, info_keys, prefix="eval")
