"""Losses, value estimators, schedules and the action spaces they read from the actor."""
from torchrl_prd.objectives.action_spaces import (
    action_space_of,
    ActionSpace,
    CategoricalActions,
    ContinuousActions,
    expected_action,
)
from torchrl_prd.objectives.coma import COMAIndivLoss, COMALoss
from torchrl_prd.objectives.coma_td_lambda import COMATDLambdaEstimator
from torchrl_prd.objectives.credit_assignment import CreditAssignmentLoss
from torchrl_prd.objectives.pairwise_gae import PairwiseGAE
from torchrl_prd.objectives.prd import credit_gate, PRD_MODES, PRDLoss, relevant_pairs
from torchrl_prd.objectives.schedules import LinearSchedule

__all__ = [
    "ActionSpace",
    "CategoricalActions",
    "COMAIndivLoss",
    "COMALoss",
    "COMATDLambdaEstimator",
    "ContinuousActions",
    "CreditAssignmentLoss",
    "LinearSchedule",
    "PRDLoss",
    "PRD_MODES",
    "PairwiseGAE",
    "action_space_of",
    "credit_gate",
    "expected_action",
    "relevant_pairs",
]
