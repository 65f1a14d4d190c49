"""Critics, relevance estimators and actor helpers."""
from torchrl_prd.modules.action_effect import ActionEffectRelevance
from torchrl_prd.modules.actor import make_prd_actor, OwnFirstObservations
from torchrl_prd.modules.coma_critic import COMACritic, COMAIndivCritic
from torchrl_prd.modules.prd_critic import PRDCritic, PRDCriticNet
from torchrl_prd.modules.relevance import ActionTestRelevance, AttentionRelevance, RunningRelevance

__all__ = [
    "ActionEffectRelevance",
    "ActionTestRelevance",
    "AttentionRelevance",
    "COMACritic",
    "COMAIndivCritic",
    "OwnFirstObservations",
    "PRDCritic",
    "PRDCriticNet",
    "RunningRelevance",
    "make_prd_actor",
]
