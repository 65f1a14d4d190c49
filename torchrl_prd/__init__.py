"""torchrl_prd: Partial Reward Decoupling and COMA credit assignment for TorchRL."""
from torchrl_prd.modules import PRDCritic
from torchrl_prd.objectives import LinearSchedule, PairwiseGAE, PRDLoss

__version__ = "0.1.0"

__all__ = ["PRDCritic", "PRDLoss", "PairwiseGAE", "LinearSchedule"]
