"""How well learned relevant sets recover a task's ground-truth influence graph."""
from __future__ import annotations

import torch

__all__ = ["attention_recovery", "relevant_set_precision_recall"]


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


def attention_recovery(weight: torch.Tensor, influence: torch.Tensor) -> dict[str, float]:
    """How a critic's attention ``w_ij`` ``[*B, M, M]`` lines up with an influence graph.

    Threshold-free, so it shows partly learned attention that precision at a small ε hides.
    Over the reward streams j that some agent influences (column j of ``influence`` not
    empty):

    - ``influencer_mass``: ``Σ_{i influences j} w_ij``, the share of j's attention on its
      true influencers (chance: their number over M);
    - ``top1_accuracy``: whether the most-attended agent ``argmax_i w_ij`` is an influencer.

    Over the streams nobody influences (e.g. a constant reward), ``uninfluenced_mass`` is
    the attention they still put on agents, ``Σ_i w_ij``: always 1 for a softmax over agents,
    below 1 only for a critic that can attend to nobody (a null slot). Means over samples and
    streams; an empty set of streams gives ``nan``.
    """
    if weight.shape[-2:] != influence.shape[-2:] or weight.shape[-1] != weight.shape[-2]:
        raise ValueError(
            f"attention weights {tuple(weight.shape)} and influence graph "
            f"{tuple(influence.shape)} must both end in [M, M]"
        )
    influence = influence.bool().to(weight.device).expand_as(weight)
    influenced = influence.any(-2)  # [*B, M(j)]
    mass = (weight * influence).sum(-2)
    top = weight.argmax(-2, keepdim=True)
    hit = influence.gather(-2, top).squeeze(-2)

    def mean_over(values: torch.Tensor, columns: torch.Tensor) -> float:
        return values[columns].float().mean().item() if columns.any() else float("nan")

    return {
        "influencer_mass": mean_over(mass, influenced),
        "top1_accuracy": mean_over(hit, influenced),
        "uninfluenced_mass": mean_over(weight.sum(-2), ~influenced),
    }
