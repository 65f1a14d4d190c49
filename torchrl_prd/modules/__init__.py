"""Critics and actor helpers."""
from torchrl_prd.modules.prd_critic import PRDCritic, PRDCriticNet

__all__ = ["PRDCritic", "PRDCriticNet"]
