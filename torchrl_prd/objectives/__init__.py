"""Losses, value estimators and schedules."""
from torchrl_prd.objectives.coma import COMAIndivLoss, COMALoss
from torchrl_prd.objectives.coma_td_lambda import COMATDLambdaEstimator
from torchrl_prd.objectives.credit_assignment import CreditAssignmentLoss
from torchrl_prd.objectives.pairwise_gae import PairwiseGAE
from torchrl_prd.objectives.prd import credit_gate, PRD_MODES, PRDLoss
from torchrl_prd.objectives.schedules import LinearSchedule

__all__ = [
    "COMAIndivLoss",
    "COMALoss",
    "COMATDLambdaEstimator",
    "CreditAssignmentLoss",
    "LinearSchedule",
    "PRDLoss",
    "PRD_MODES",
    "PairwiseGAE",
    "credit_gate",
]
