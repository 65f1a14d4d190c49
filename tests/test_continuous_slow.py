"""Continuous PRD learns (``-m slow``): paired agents M = 4 with TanhNormal forces.

Built from the library's pieces alone (``make_env``, ``make_prd_actor``, ``PRDCritic``,
``PRDLoss``), TorchRL's ``Collector`` and a plain Adam loop: PPO-style epochs over
advantages computed once per batch (``clip_epsilon``), minibatches of whole episodes.
"""
from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector

from torchrl_prd import make_prd_actor, PRDCritic, PRDLoss
from torchrl_prd.envs import make_env

pytestmark = pytest.mark.slow

N_AGENTS = 4


def train_continuous_prd(
    iterations: int,
    *,
    seed: int = 0,
    num_envs: int = 32,
    max_steps: int = 25,
    epochs: int = 2,
    minibatches: int = 2,
) -> list[float]:
    """Team episode reward (sum over agents, mean over the batch's episodes) per iteration."""
    torch.manual_seed(seed)
    env = make_env(
        "paired_agents", n_agents=N_AGENTS, continuous_actions=True, num_envs=num_envs,
        max_steps=max_steps, seed=seed,
    )
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    actor = make_prd_actor(N_AGENTS, obs_dim, 2, continuous_actions=True, num_cells=(64, 64))
    critic = PRDCritic(N_AGENTS, obs_dim, 2, continuous_actions=True, embed_dim=32,
                       hidden_dim=32)
    loss = PRDLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=1e-3)
    loss.make_value_estimator(gamma=0.99, lmbda=0.95, critic_lmbda=0.8)
    optimiser = torch.optim.Adam([
        {"params": list(loss.actor_network_params.values(True, True)), "lr": 1e-3},
        {"params": list(loss.critic_network_params.values(True, True)), "lr": 1e-3},
    ])
    frames = num_envs * max_steps  # one episode per environment and batch
    collector = Collector(
        env, actor, frames_per_batch=frames, total_frames=frames * iterations,
        auto_register_policy_transforms=False,  # the policy is stateless
    )
    team_reward = []
    for data in collector:
        done = data["next", "done"].squeeze(-1)
        episode_reward = data["next", "agents", "episode_reward"][done]  # [episodes, M, 1]
        team_reward.append(episode_reward.sum((-2, -1)).mean().item())
        data = loss.compute_advantage(data)  # fixed over the epochs, as in PPO
        for _ in range(epochs):
            for minibatch in data[torch.randperm(num_envs)].chunk(minibatches):
                terms = loss(minibatch)
                optimiser.zero_grad()
                (terms["loss_objective"] + terms["loss_entropy"] + terms["loss_critic"]).backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                optimiser.step()
        collector.update_policy_weights_()
    collector.shutdown()
    return team_reward


def test_continuous_prd_team_reward_rises_on_paired_agents():
    """30 batches of 32 episodes (25 steps): the team reward goes from below zero (a random
    TanhNormal policy drifts away from the goals) to well above it (docs/continuous.md)."""
    team_reward = train_continuous_prd(iterations=30)
    start, end = sum(team_reward[:5]) / 5, sum(team_reward[-5:]) / 5
    print(f"team reward: first 5 batches {start:.2f}, last 5 {end:.2f}; {team_reward}")
    assert end > 1.0 and end > start + 1.5, (start, end)
