"""torchrl_prd: Partial Reward Decoupling and COMA credit assignment for TorchRL."""
__version__ = "0.1.0"
