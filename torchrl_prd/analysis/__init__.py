"""Measurements on trained agents: relevant-set recovery and policy-gradient variance."""
from torchrl_prd.analysis.grad_variance import (
    checkpoint_gradient_variance,
    CheckpointGradientVariance,
    collect_episodes,
    gradient_variance_statistics,
    GradientVarianceResult,
    per_episode_policy_gradients,
    policy_gradient_variance,
    run_checkpoints,
)
from torchrl_prd.analysis.relevance import attention_recovery, relevant_set_precision_recall
from torchrl_prd.analysis.runs import (
    aggregate_curves,
    align_curves,
    attention_weights,
    Curve,
    final_summary,
    find_runs,
    group_runs,
    NoAttentionError,
    read_scalar,
    Run,
    smooth,
)

__all__ = [
    "attention_recovery",
    "relevant_set_precision_recall",
    "Run",
    "Curve",
    "NoAttentionError",
    "find_runs",
    "group_runs",
    "read_scalar",
    "smooth",
    "align_curves",
    "aggregate_curves",
    "final_summary",
    "attention_weights",
    "CheckpointGradientVariance",
    "GradientVarianceResult",
    "checkpoint_gradient_variance",
    "collect_episodes",
    "gradient_variance_statistics",
    "per_episode_policy_gradients",
    "policy_gradient_variance",
    "run_checkpoints",
]
