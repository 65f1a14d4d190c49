"""The PRD tasks with continuous actions: VMAS's continuous interface, the discrete force scale."""
from __future__ import annotations

import pytest
import torch
from pettingzoo.test import parallel_api_test
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.envs.utils import check_env_specs

from torchrl_prd.envs import make_env, make_pettingzoo_env, TASKS, task_info_keys

ALL_TASKS = sorted(TASKS)
SMALL = {
    "paired_agents": {"n_agents": 6},
    "collision_v1": {"n_agents": 5},
    "collision_v2": {"n_agents": 5},
    "collision_v3": {"n_agents": 9, "n_teams": 3},
    "social_dilemma": {"n_agents": 4, "n_teams": 2},
    "factory": {"n_agents": 6},
}
NOOP, LEFT, RIGHT, DOWN, UP = range(5)
# the force direction of each discrete action as a continuous action
AS_CONTINUOUS = {NOOP: (0, 0), LEFT: (-1, 0), RIGHT: (1, 0), DOWN: (0, -1), UP: (0, 1)}


def _scenario(env):
    return env.base_env.scenario


@pytest.mark.parametrize("task", ALL_TASKS)
def test_specs_and_rollout(task):
    env = make_env(task, num_envs=3, seed=0, max_steps=5, continuous_actions=True, **SMALL[task])
    check_env_specs(env)
    m = _scenario(env).n_agents
    spec = env.full_action_spec["agents", "action"]
    assert spec.dtype == torch.float32 and spec.shape == (3, m, 2)
    assert (spec.space.low == -1).all() and (spec.space.high == 1).all()
    td = env.rollout(7, break_when_any_done=False)
    assert td["agents", "action"].shape == (3, 7, m, 2)
    assert td["next", "agents", "reward"].shape == (3, 7, m, 1)
    assert set(td["next", "agents", "info"].keys()) == set(task_info_keys(task))
    assert td["next", "truncated"][0, :, 0].nonzero().flatten().tolist() == [4]
    assert not td["next", "terminated"].any()


@pytest.mark.parametrize("task", ALL_TASKS)
def test_batched_step_matches_vmas_continuous_path(task):
    """The lean batched step equals VmasEnv's per-agent path with continuous actions."""
    ours = make_env(task, num_envs=4, seed=3, continuous_actions=True, **SMALL[task]).base_env
    scenario = TASKS[task]()
    scenario.continuous_actions = True  # VMAS does not tell the scenario
    plain = VmasEnv(scenario=scenario, num_envs=4, continuous_actions=True, seed=3, **SMALL[task])
    ours.set_seed(3)
    a = ours.reset()
    plain.set_seed(3)
    b = plain.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(6):
        action = torch.rand(4, ours.scenario.n_agents, 2, generator=gen) * 2 - 1
        a["agents", "action"] = action
        b["agents", "action"] = action.clone()
        a, b = ours.step(a)["next"], plain.step(b)["next"]
        for key in [("agents", "observation"), ("agents", "reward")] + [
            ("agents", "info", k) for k in task_info_keys(task)
        ]:
            torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=0)


@pytest.mark.parametrize("task", ["paired_agents", "factory"])
def test_unit_actions_are_the_discrete_forces(task):
    """From one state, u = ±e_x, ±e_y and 0 move and reward exactly as the five actions do."""
    pos = torch.tensor([[0.0, 0.0], [0.2, 0.0], [1.0, 1.0], [-1.0, 0.5], [0.4, -0.9], [-0.5, -0.5]])
    goal = torch.rand(6, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    vel = torch.full((6, 2), 0.3)
    discrete = make_env(task, n_agents=6)
    continuous = make_env(task, n_agents=6, continuous_actions=True)
    actions = torch.tensor([[NOOP, LEFT, RIGHT, DOWN, UP, RIGHT]])
    outputs = []
    for env, action in (
        (discrete, actions),
        (continuous, torch.tensor([[AS_CONTINUOUS[a] for a in actions[0].tolist()]]).float()),
    ):
        td = env.reset()
        _scenario(env).set_state(pos, vel, goal)
        td["agents", "action"] = action
        outputs.append(env.step(td)["next", "agents"].select("observation", "reward"))
    torch.testing.assert_close(outputs[0], outputs[1])


def test_forces_are_linear_in_the_action():
    env = make_env("collision_v1", n_agents=3, continuous_actions=True)
    td = env.reset()
    _scenario(env).set_state(torch.zeros(3, 2))
    td["agents", "action"] = torch.tensor([[[0.5, 0.0], [1.0, 1.0], [-0.2, 0.6]]])
    pos = env.step(td)["next", "agents", "observation"][0, :, :2]
    # from rest one step moves F dt^2 / m with F = 5 u: 0.05 u
    torch.testing.assert_close(pos, 0.05 * td["agents", "action"][0])


def test_out_of_range_continuous_actions_raise_or_clamp():
    env = make_env("collision_v1", n_agents=2, continuous_actions=True)
    td = env.reset()
    td["agents", "action"] = torch.tensor([[[1.5, 0.0], [0.0, -0.2]]])
    with pytest.raises(ValueError, match=r"must lie in \[-1, 1\].*clamp_actions=True"):
        env.step(td.clone())
    clamped = make_env("collision_v1", n_agents=2, continuous_actions=True, clamp_actions=True)
    td = clamped.reset()
    _scenario(clamped).set_state(torch.zeros(2, 2))
    td["agents", "action"] = torch.tensor([[[1.5, 0.0], [0.0, -0.2]]])
    pos = clamped.step(td)["next", "agents", "observation"][0, :, :2]
    torch.testing.assert_close(pos, torch.tensor([[0.05, 0.0], [0.0, -0.01]]))


def test_spawns_do_not_depend_on_the_action_interface():
    for task in ("paired_agents", "social_dilemma"):
        discrete = make_env(task, num_envs=2, seed=7, **SMALL[task]).reset()
        continuous = make_env(task, num_envs=2, seed=7, continuous_actions=True,
                              **SMALL[task]).reset()
        torch.testing.assert_close(
            discrete["agents", "observation"], continuous["agents", "observation"]
        )


def test_pettingzoo_continuous_actions():
    env = make_pettingzoo_env("paired_agents", max_steps=6, continuous_actions=True, n_agents=4)
    space = env.action_space("agent_0")
    assert space.shape == (2,) and (space.low == -1).all() and (space.high == 1).all()
    parallel_api_test(env, num_cycles=10)
    wrapped = PettingZooWrapper(
        make_pettingzoo_env("factory", max_steps=4, continuous_actions=True, n_agents=3), seed=0
    )
    check_env_specs(wrapped)
    assert wrapped.rollout(4)["agent", "action"].shape == (4, 3, 2)
