"""How well learned relevant sets recover a task's ground-truth influence graph."""
from __future__ import annotations

import torch

__all__ = ["relevant_set_precision_recall"]


def relevant_set_precision_recall(
    relevant: torch.Tensor, influence: torch.Tensor
) -> tuple[float, float]:
    """Precision and recall of relevant sets against an influence graph, pooled over samples.

    Args:
        relevant: bool ``[*B, M, M]``, ``[..., i, j]`` true iff ``j ∈ R_i`` (agent j's stream
            is credited to agent i).
        influence: bool ``[M, M]`` (or ``[*B, M, M]``), ``[i, j]`` true iff agent i's action can
            change agent j's reward.

    Returns:
        ``(precision, recall)``: the fraction of kept pairs that are real influences, and the
        fraction of real influences kept. An empty denominator gives ``nan``.
    """
    if relevant.shape[-2:] != influence.shape[-2:] or relevant.shape[-1] != relevant.shape[-2]:
        raise ValueError(
            f"relevant sets {tuple(relevant.shape)} and influence graph "
            f"{tuple(influence.shape)} must both end in [M, M]"
        )
    relevant = relevant.bool()
    influence = influence.bool().to(relevant.device).expand_as(relevant)
    true_positive = (relevant & influence).sum().item()
    kept, real = relevant.sum().item(), influence.sum().item()
    precision = true_positive / kept if kept else float("nan")
    recall = true_positive / real if real else float("nan")
    return precision, recall
