"""Shared fixtures: tiny actors, stub critics and hand-built batches for the loss tests, and
tiny training configs for the training tests."""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor

# the example scripts the tests start as subprocesses import this checkout's package, not an
# installed copy of another one
ROOT = Path(__file__).resolve().parents[1]
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))



def load_example(name: str):
    """``examples/<name>.py`` as a module: its functions, without running its main."""
    spec = importlib.util.spec_from_file_location(f"{name}_example", ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def train():
    """The training example's ``train(cfg)``."""
    return load_example("prd_ac").train


# a training run of a few seconds: 3 episodes of 5 steps per iteration, 2 agents, tiny networks
TINY = [
    "task.n_agents=2",
    "task.max_steps=5",
    "collector.num_envs=3",
    "collector.iterations=2",
    "eval.interval=1",
    "eval.episodes=2",
    "checkpoint.interval=1",
    "model.actor_cells=[16]",
    "model.prd_critic.embed_dim=8",
    "model.coma_critic.num_cells=[8]",
    "progress_bar=false",
]


def tiny_config(*overrides: str):
    """``conf/prd_ac.yaml`` composed with :data:`TINY` and ``overrides``, as the CLI would."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("prd_ac", overrides=[*TINY, *overrides])


class PerAgentLogits(nn.Module):
    """A policy with one free logit vector per agent: agent i's gradient lands in row i only."""

    def __init__(self, n_agents: int, n_actions: int):
        super().__init__()
        self.logits = nn.Parameter(torch.randn(n_agents, n_actions) * 0.1)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.logits.expand(*observation.shape[:-1], self.logits.shape[-1])


def make_actor(module: nn.Module, group: str = "agents") -> ProbabilisticActor:
    return ProbabilisticActor(
        TensorDictModule(module, [(group, "observation")], [(group, "logits")]),
        in_keys=[(group, "logits")],
        out_keys=[(group, "action")],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )


@pytest.fixture
def mlp_actor():
    def _make(obs_dim: int, n_actions: int, group: str = "agents"):
        return make_actor(MLP(obs_dim, n_actions, num_cells=[16]), group)

    return _make


def make_batch(
    batch: tuple[int, ...],
    n_agents: int,
    obs_dim: int,
    n_actions: int,
    *,
    ends: dict[int, bool] | None = None,
    group: str = "agents",
    seed: int = 0,
) -> TensorDict:
    """A ``[*batch]`` rollout (last dim = time); ``ends`` maps step -> terminated (True) or
    truncated (False) for every leading index."""
    g = torch.Generator().manual_seed(seed)
    *lead, T = batch
    obs = torch.randn(*batch, n_agents, obs_dim, generator=g)
    next_obs = torch.randn(*batch, n_agents, obs_dim, generator=g)
    # the next observation is the next row's, except across an episode end
    done = torch.zeros(*batch, 1, dtype=torch.bool)
    terminated = torch.zeros(*batch, 1, dtype=torch.bool)
    for t, is_terminal in (ends or {}).items():
        done[..., t, :] = True
        terminated[..., t, :] = is_terminal
    cont = ~done[..., :-1, :].unsqueeze(-1)
    next_obs[..., :-1, :, :] = torch.where(cont, obs[..., 1:, :, :], next_obs[..., :-1, :, :])
    agents = lambda **kw: TensorDict(kw, [*batch, n_agents])  # noqa: E731
    return TensorDict(
        {
            group: agents(
                observation=obs, action=torch.randint(n_actions, (*batch, n_agents), generator=g)
            ),
            "next": TensorDict(
                {
                    group: agents(
                        observation=next_obs,
                        reward=torch.randn(*batch, n_agents, 1, generator=g),
                    ),
                    "done": done,
                    "terminated": terminated,
                },
                list(batch),
            ),
        },
        list(batch),
    )


class StubPairwiseCritic(nn.Module):
    """``V_ij = obs_j[0] · (1 + i) + 0.1·i·j`` and a fixed attention matrix ``W``.

    Values depend on observations only, so a naive per-pair loop can recompute them.
    """

    def __init__(self, weight: torch.Tensor, n_actions: int):
        super().__init__()
        self.register_buffer("weight", weight)
        self.n_agents = weight.shape[-1]
        self.n_actions = n_actions
        self.dummy = nn.Parameter(torch.zeros(()))  # so the loss has critic params

    @staticmethod
    def values(obs: torch.Tensor) -> torch.Tensor:
        M = obs.shape[-2]
        i = torch.arange(M, dtype=obs.dtype).view(M, 1)
        j = torch.arange(M, dtype=obs.dtype).view(1, M)
        return (obs[..., None, :, 0] * (1 + i) + 0.1 * i * j).unsqueeze(-1)

    def forward(self, observation, action, probs):
        value = self.values(observation) + 0 * self.dummy
        return value, self.weight.expand(*observation.shape[:-1], self.n_agents)


def stub_critic(weight: torch.Tensor, n_actions: int, group: str = "agents") -> TensorDictModule:
    module = StubPairwiseCritic(weight, n_actions)
    critic = TensorDictModule(
        module,
        in_keys=[(group, "observation"), (group, "action"), (group, "probs")],
        out_keys=[(group, "pairwise_value"), (group, "attention_weight")],
    )
    critic.n_agents = module.n_agents
    return critic


def naive_pairwise_gae(value, next_value, reward, done, terminated, gamma, lmbda, critic_lmbda):
    """Per-(i, j) Python loops over ``[T, M, M, 1]`` values, ``[T, M, 1]`` rewards, ``[T, 1]`` flags."""
    T, M = value.shape[0], value.shape[1]
    adv = torch.zeros_like(value)
    ret = torch.zeros_like(value)
    for i in range(M):
        for j in range(M):
            running_adv, running_ret = 0.0, 0.0
            for t in reversed(range(T)):
                r, v, nv = reward[t, j, 0], value[t, i, j, 0], next_value[t, i, j, 0]
                not_term = 1.0 - float(terminated[t, 0])
                last = bool(done[t, 0]) or t == T - 1
                delta = r + gamma * nv * not_term - v
                running_adv = delta + (0.0 if last else gamma * lmbda * running_adv)
                if last:
                    running_ret = r + gamma * not_term * nv
                else:
                    running_ret = r + gamma * (
                        (1 - critic_lmbda) * nv + critic_lmbda * running_ret
                    )
                adv[t, i, j, 0] = running_adv
                ret[t, i, j, 0] = running_ret
    return adv, ret
