"""torchrl_prd: Partial Reward Decoupling and COMA credit assignment for TorchRL.

Losses (:class:`PRDLoss`, :class:`COMALoss`, :class:`COMAIndivLoss`), the critics they need
(:class:`PRDCritic`, :class:`COMACritic`, :class:`COMAIndivCritic`), and the paper's tasks as
VMAS environments (:mod:`torchrl_prd.envs`), and :func:`load_policy` for a trained team.
"""
from torchrl_prd.modules import COMACritic, COMAIndivCritic, make_prd_actor, PRDCritic
from torchrl_prd.objectives import (
    COMAIndivLoss,
    COMALoss,
    COMATDLambdaEstimator,
    LinearSchedule,
    PairwiseGAE,
    PRDLoss,
)
from torchrl_prd.training import load_policy

__version__ = "0.1.0"

__all__ = [
    "COMACritic",
    "COMAIndivCritic",
    "COMAIndivLoss",
    "COMALoss",
    "COMATDLambdaEstimator",
    "LinearSchedule",
    "PRDCritic",
    "PRDLoss",
    "PairwiseGAE",
    "load_policy",
    "make_prd_actor",
]
