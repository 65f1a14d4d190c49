"""PRDLoss on a user's own environment: VMAS's ``navigation`` through TorchRL's ``VmasEnv``.

The networks are TorchRL's usual multi-agent ones (``MultiAgentMLP`` with shared parameters,
as in TorchRL's MAPPO/IPPO example): a categorical actor over VMAS's 9 discrete actions, and
the continuous ``TanhNormal`` actor over its force actions.
"""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal

from torchrl_prd import PRDCritic, PRDLoss

N_AGENTS, NUM_ENVS, STEPS = 3, 4, 6


def navigation(continuous_actions: bool) -> VmasEnv:
    return VmasEnv(
        "navigation", num_envs=NUM_ENVS, continuous_actions=continuous_actions, max_steps=None,
        seed=0, n_agents=N_AGENTS, shared_rew=False,
    )


def multi_agent_actor(env: VmasEnv, continuous_actions: bool) -> ProbabilisticActor:
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    spec = env.full_action_spec_unbatched["agents", "action"]
    if continuous_actions:
        n_outputs, params = 2 * spec.shape[-1], [("agents", "loc"), ("agents", "scale")]
        head, distribution = [NormalParamExtractor()], dict(
            distribution_class=TanhNormal,
            distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        )
    else:
        n_outputs, params = spec.space.n, [("agents", "logits")]
        head, distribution = [], dict(distribution_class=torch.distributions.Categorical)
    net = nn.Sequential(
        MultiAgentMLP(
            n_agent_inputs=obs_dim, n_agent_outputs=n_outputs, n_agents=N_AGENTS,
            centralised=False, share_params=True, depth=1, num_cells=16,
            activation_class=nn.Tanh,
        ),
        *head,
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[("agents", "observation")], out_keys=params),
        in_keys=params, out_keys=[("agents", "action")], return_log_prob=True, **distribution,
    )


@pytest.mark.parametrize("continuous_actions", [False, True])
def test_prd_loss_on_vmas_navigation_with_torchrl_multi_agent_actor(continuous_actions):
    torch.manual_seed(0)
    env = navigation(continuous_actions)
    actor = multi_agent_actor(env, continuous_actions)
    spec = env.full_action_spec_unbatched["agents", "action"]
    n_actions = spec.shape[-1] if continuous_actions else spec.space.n
    assert n_actions == (2 if continuous_actions else 9)
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    critic = PRDCritic(N_AGENTS, obs_dim, n_actions, continuous_actions=continuous_actions,
                       embed_dim=16, hidden_dim=16)
    loss = PRDLoss(actor, critic)
    loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(STEPS, actor, break_when_any_done=False)
    assert data["agents", "action"].shape[:3] == (NUM_ENVS, STEPS, N_AGENTS)
    out = loss(data)
    assert set(out.keys()) == set(loss.out_keys)
    assert all(out[key].isfinite() for key in out.keys())
    (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
    for network in ("actor_network_params", "critic_network_params"):
        grads = [p.grad for name, p in loss.named_parameters() if name.startswith(network)]
        assert all(g is not None for g in grads), network
        assert sum(g.abs().sum() for g in grads) > 0, network
