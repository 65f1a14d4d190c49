"""How well learned relevant sets recover a task's ground-truth influence graph.

The measures live in :mod:`torchrl_prd.training.metrics` (training logs them every iteration,
and training must not import analysis); this module keeps their old import path.
"""
from torchrl_prd.training.metrics import attention_recovery, relevant_set_precision_recall

__all__ = ["attention_recovery", "relevant_set_precision_recall"]
