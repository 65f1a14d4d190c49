"""The paper's actor: a shared MLP over an agent's own observation followed by everyone else's."""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor

__all__ = ["OwnFirstObservations", "make_prd_actor"]


class OwnFirstObservations(nn.Module):
    """``[*B, M, obs] -> [*B, M, M·obs]``: row i is ``[obs_i, obs_0, …, obs_{i-1}, obs_{i+1}, …]``.

    Putting the agent's own observation first lets one set of parameters serve every agent
    (paper, Sec. IV-A: "the local observation of the current agent, concatenated with all
    other agents' local observations").
    """

    def __init__(self, n_agents: int):
        super().__init__()
        order = [[i] + [k for k in range(n_agents) if k != i] for i in range(n_agents)]
        self.register_buffer("order", torch.tensor(order), persistent=False)
        self.n_agents = n_agents

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-2] != self.n_agents:
            raise ValueError(
                f"observation has {observation.shape[-2]} agents, the actor was built for "
                f"n_agents={self.n_agents}"
            )
        return observation[..., self.order, :].flatten(-2)


def make_prd_actor(
    n_agents: int,
    observation_dim: int,
    n_actions: int,
    *,
    num_cells: tuple[int, ...] = (128, 128),
    activation_class: type[nn.Module] = nn.Tanh,
    group: str = "agents",
) -> ProbabilisticActor:
    """A categorical :class:`~torchrl.modules.ProbabilisticActor` with shared parameters.

    Reads ``(group, "observation")`` ``[*B, M, obs]``, writes ``(group, "logits")``,
    ``(group, "action")`` ``[*B, M]`` and ``(group, "action_log_prob")``.
    """
    net = nn.Sequential(
        OwnFirstObservations(n_agents),
        MLP(
            in_features=n_agents * observation_dim,
            out_features=n_actions,
            num_cells=list(num_cells),
            activation_class=activation_class,
        ),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[(group, "observation")], out_keys=[(group, "logits")]),
        in_keys=[(group, "logits")],
        out_keys=[(group, "action")],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )
