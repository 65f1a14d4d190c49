"""Tests of the PettingZoo face of the PRD tasks (``make_pettingzoo_env``)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from torchrl_prd.envs import influence_graph, make_env, make_pettingzoo_env, TASKS, task_info_keys

SMALL = {
    "paired_agents": {"n_agents": 6},
    "collision_v1": {"n_agents": 5},
    "collision_v2": {"n_agents": 5},
    "collision_v3": {"n_agents": 9, "n_teams": 3},
    "social_dilemma": {"n_agents": 4, "n_teams": 2},
    "factory": {"n_agents": 6},
}


@pytest.mark.parametrize("task", sorted(TASKS))
def test_parallel_api(task):
    parallel_api_test(make_pettingzoo_env(task, max_steps=8, **SMALL[task]), num_cycles=20)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_torchrl_wrapper(task):
    env = PettingZooWrapper(make_pettingzoo_env(task, max_steps=6, **SMALL[task]), seed=0)
    check_env_specs(env)
    m = SMALL[task]["n_agents"]
    td = env.rollout(10)
    assert td.batch_size == (6,)  # stops at the truncation
    assert td["next", "agent", "reward"].shape == (6, m, 1)
    assert td["next", "truncated"][-1].all() and not td["next", "terminated"].any()
    assert set(td["next", "agent", "info"].keys()) == set(task_info_keys(task))
    assert influence_graph(env).shape == (m, m)


def test_truncation_seeding_and_spaces():
    env = make_pettingzoo_env("factory", max_steps=3)
    obs, infos = env.reset(seed=5)
    assert env.agents == env.possible_agents == [f"agent_{i}" for i in range(9)]
    assert all(env.observation_space(a).contains(o) for a, o in obs.items())
    assert set(infos["agent_0"]) == {"at_goal"}
    actions = {a: 2 for a in env.agents}
    trajectory = [env.step(actions) for _ in range(3)]
    assert [all(t[3].values()) for t in trajectory] == [False, False, True]
    assert not any(any(t[2].values()) for t in trajectory)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step(actions)
    obs_again, _ = env.reset(seed=5)
    assert all(np.array_equal(obs[a], obs_again[a]) for a in obs)
    with pytest.raises(KeyError, match="agent_8"):
        env.step({a: 0 for a in env.agents[:-1]})
    assert (influence_graph(env) == env.influence_graph()).all()


def test_pettingzoo_matches_torchrl_env():
    """Same seed and actions give the same rewards through PettingZoo and make_env."""
    pz = make_pettingzoo_env("collision_v3", **SMALL["collision_v3"])
    tr = make_env("collision_v3", **SMALL["collision_v3"]).base_env
    obs, _ = pz.reset(seed=11)
    tr.set_seed(11)
    td = tr.reset()
    torch.testing.assert_close(
        td["agents", "observation"][0], torch.as_tensor(np.stack(list(obs.values())))
    )
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        action = torch.randint(0, 5, (9,), generator=gen)
        _, rew, *_ = pz.step({f"agent_{i}": int(a) for i, a in enumerate(action)})
        td["agents", "action"] = action.unsqueeze(0)
        td = tr.step(td)["next"]
        torch.testing.assert_close(
            td["agents", "reward"][0, :, 0], torch.tensor(list(rew.values())), atol=1e-6, rtol=0
        )
