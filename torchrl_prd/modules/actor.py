"""The paper's actor: a shared MLP over an agent's own observation followed by everyone else's."""
from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

__all__ = ["Float32", "OwnFirstObservations", "make_prd_actor"]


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


class Float32(nn.Module):
    """Casts to fp32: under bf16 autocast the distribution's parameters (and so log-probs and
    entropies) stay fp32. A no-op on fp32 inputs."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.float()


def make_prd_actor(
    n_agents: int,
    observation_dim: int,
    n_actions: int,
    *,
    continuous_actions: bool = False,
    action_low: float | torch.Tensor = -1.0,
    action_high: float | torch.Tensor = 1.0,
    num_cells: tuple[int, ...] = (128, 128),
    activation_class: type[nn.Module] = nn.Tanh,
    group: str = "agents",
) -> ProbabilisticActor:
    """The paper's actor as a :class:`~torchrl.modules.ProbabilisticActor` with shared parameters.

    Reads ``(group, "observation")`` ``[*B, M, obs]`` and writes ``(group, "action")`` and
    ``(group, "action_log_prob")`` ``[*B, M]``. By default a ``Categorical`` over ``n_actions``
    actions from ``(group, "logits")``: actions ``[*B, M]``.

    With ``continuous_actions=True``, ``n_actions`` is the action dimension D and the policy a
    ``TanhNormal`` on ``[action_low, action_high]^D`` (TorchRL's usual multi-agent continuous
    actor: the MLP's 2D outputs split into ``(group, "loc")`` and a positive
    ``(group, "scale")`` by :class:`~tensordict.nn.NormalParamExtractor`): actions
    ``[*B, M, D]``, log-probs summed over the D dims.
    """
    n_outputs = 2 * n_actions if continuous_actions else n_actions
    net = nn.Sequential(
        OwnFirstObservations(n_agents),
        MLP(
            in_features=n_agents * observation_dim,
            out_features=n_outputs,
            num_cells=list(num_cells),
            activation_class=activation_class,
        ),
        Float32(),
    )
    observation = [(group, "observation")]
    if continuous_actions:
        params = [(group, "loc"), (group, "scale")]
        net.append(NormalParamExtractor())
        distribution = dict(
            distribution_class=TanhNormal,
            distribution_kwargs={"low": action_low, "high": action_high},
        )
    else:
        params = [(group, "logits")]
        distribution = dict(distribution_class=torch.distributions.Categorical)
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=observation, out_keys=params),
        in_keys=params,
        out_keys=[(group, "action")],
        return_log_prob=True,
        **distribution,
    )
