"""torchrl_prd: Partial Reward Decoupling and COMA credit assignment for TorchRL.

Losses (:class:`PRDLoss`, :class:`COMALoss`, :class:`COMAIndivLoss`), the critics they need
(:class:`PRDCritic`, :class:`COMACritic`, :class:`COMAIndivCritic`), and the paper's tasks as
VMAS environments (:mod:`torchrl_prd.envs`), :class:`ActorCriticUpdater` (the update of a
collected batch, with the critic's own minibatch steps) and :func:`load_policy` for a trained
team.
"""
from torchrl_prd.modules import (
    ActionEffectRelevance,
    ActionTestRelevance,
    AttentionRelevance,
    COMACritic,
    COMAIndivCritic,
    make_prd_actor,
    PRDCritic,
    RunningRelevance,
)
from torchrl_prd.objectives import (
    ActorCriticUpdater,
    COMAIndivLoss,
    COMALoss,
    COMATDLambdaEstimator,
    LinearSchedule,
    PairwiseGAE,
    PRDLoss,
)

__version__ = "0.1.0"


def __getattr__(name: str):
    # load_policy rebuilds a run through the Hydra example's plumbing (torchrl_prd.training):
    # imported on first use, so that the library alone does not load Hydra
    if name == "load_policy":
        from torchrl_prd.training import load_policy

        return load_policy
    raise AttributeError(f"module 'torchrl_prd' has no attribute {name!r}")

__all__ = [
    "ActionEffectRelevance",
    "ActionTestRelevance",
    "AttentionRelevance",
    "ActorCriticUpdater",
    "COMACritic",
    "COMAIndivCritic",
    "COMAIndivLoss",
    "COMALoss",
    "COMATDLambdaEstimator",
    "LinearSchedule",
    "PRDCritic",
    "PRDLoss",
    "PairwiseGAE",
    "RunningRelevance",
    "load_policy",
    "make_prd_actor",
]
