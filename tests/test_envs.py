"""Tests of the PRD tasks (``torchrl_prd.envs``): API, specs, physics, spawns, rewards."""
from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.envs.utils import check_env_specs, step_mdp
from vmas.simulator.core import World

from torchrl_prd.envs import (
    get_vmas_rng_state,
    influence_graph,
    make_env,
    set_vmas_rng_state,
    TASKS,
    task_info_keys,
)

ALL_TASKS = sorted(TASKS)
# Small instances keep the tests fast; defaults are checked separately.
SMALL = {
    "paired_agents": {"n_agents": 6},
    "collision_v1": {"n_agents": 5},
    "collision_v2": {"n_agents": 5},
    "collision_v3": {"n_agents": 9, "n_teams": 3},
    "social_dilemma": {"n_agents": 4, "n_teams": 2},
    "factory": {"n_agents": 6},
}
DEFAULT_M = {
    "paired_agents": 30,
    "collision_v1": 8,
    "collision_v2": 8,
    "collision_v3": 24,
    "social_dilemma": 8,
    "factory": 9,
}
NOOP, LEFT, RIGHT, DOWN, UP = range(5)


def _scenario(env):
    return env.base_env.scenario


def _step_rewards(env, action, pos, vel=None, goal=None, **extra_state):
    """Rewards ``[B, M]`` of one step from a hand-placed state."""
    td = env.reset()
    for name, value in extra_state.items():  # e.g. social dilemma regions
        setattr(_scenario(env), name, value)
    _scenario(env).set_state(pos, vel, goal)
    shape = td["agents", "observation"].shape[:2]
    td["agents", "action"] = torch.as_tensor(action).expand(shape).clone()
    return env.step(td)["next", "agents", "reward"][..., 0]


def _far_apart(m):
    """``[M, 2]`` positions 1 unit apart on a line: no overlaps, no contact."""
    return torch.stack([torch.arange(m, dtype=torch.float32) * 1.0 - 5, torch.zeros(m)], -1)


# --- registry and arguments ------------------------------------------------------------
def test_registry_names():
    assert set(TASKS) == set(DEFAULT_M)
    with pytest.raises(ValueError, match="collision_v1.*factory.*paired_agents"):
        make_env("collision_v4")
    assert task_info_keys("collision_v3") == ["collisions", "at_goal"]
    assert task_info_keys("paired_agents") == ["collisions", "at_goal"]
    assert task_info_keys("social_dilemma") == ["at_goal"]
    assert task_info_keys("factory") == ["at_goal"]
    with pytest.raises(ValueError, match="unknown task"):
        task_info_keys("nope")


@pytest.mark.parametrize(
    "task, kwargs, error, match",
    [
        ("collision_v1", {"n_teams": 2}, TypeError, "unexpected keyword.*n_teams"),
        ("factory", {"n_agent": 9}, TypeError, "accepted"),
        ("paired_agents", {"n_agents": 7}, ValueError, "even"),
        ("paired_agents", {"n_agents": 0}, ValueError, "n_agents"),
        ("collision_v1", {"n_agents": True}, ValueError, "int"),
        ("collision_v1", {"n_agents": 2.0}, ValueError, "int"),
        ("collision_v1", {"n_agents": 20}, ValueError, "perimeter"),
        ("collision_v3", {"n_agents": 10, "n_teams": 3}, ValueError, "divisible"),
        ("collision_v3", {"n_teams": 0}, ValueError, "n_teams"),
        ("social_dilemma", {"n_teams": 1}, ValueError, "n_teams"),
        ("social_dilemma", {"n_teams": 5, "n_agents": 10}, ValueError, "n_teams"),
        ("social_dilemma", {"n_agents": 5}, ValueError, "divisible"),
        ("factory", {"n_agents": 10}, ValueError, "multiple of 3"),
        ("factory", {"n_agents": 9, "n_cells": 2}, ValueError, "n_cells"),
        ("factory", {"n_cells": 0}, ValueError, "n_cells"),
    ],
)
def test_bad_task_kwargs(task, kwargs, error, match):
    with pytest.raises(error, match=match):
        make_env(task, **kwargs)


def test_bad_env_kwargs():
    with pytest.raises(ValueError, match="num_envs"):
        make_env("factory", num_envs=0)
    with pytest.raises(ValueError, match="max_steps"):
        make_env("factory", max_steps=0)


def test_task_sizes():
    for task, m in DEFAULT_M.items():
        env = make_env(task)
        assert env.full_action_spec["agents", "action"].shape == (1, m)
        assert influence_graph(env).shape == (m, m)
    assert _scenario(make_env("factory", n_cells=2)).n_agents == 6
    teams = _scenario(make_env("collision_v3", n_agents=12, n_teams=2)).team
    assert teams.tolist() == [0] * 6 + [1] * 6


# --- specs, shapes, time limit ---------------------------------------------------------
@pytest.mark.parametrize("task", ALL_TASKS)
def test_specs_and_rollout(task):
    env = make_env(task, num_envs=3, seed=0, max_steps=5, **SMALL[task])
    check_env_specs(env)
    m = _scenario(env).n_agents
    spec = env.full_action_spec["agents", "action"]
    assert spec.dtype == torch.int64 and spec.space.n == 5
    td = env.rollout(12, break_when_any_done=False)
    assert td.batch_size == (3, 12)
    obs = td["agents", "observation"]
    assert obs.dtype == torch.float32 and obs.shape[:3] == (3, 12, m)
    assert td["agents", "action"].shape == (3, 12, m)
    assert td["agents", "action"].dtype == torch.int64
    assert td["next", "agents", "reward"].shape == (3, 12, m, 1)
    assert set(td["next", "agents", "info"].keys()) == set(task_info_keys(task))
    for name in task_info_keys(task):
        assert td["next", "agents", "info", name].shape == (3, 12, m, 1)
    for key in ("done", "terminated", "truncated"):
        assert td["next", key].shape == (3, 12, 1)
    # The time limit is a truncation at steps 5 and 10, never a termination.
    truncated = td["next", "truncated"][0, :, 0]
    assert truncated.nonzero().flatten().tolist() == [4, 9]
    assert not td["next", "terminated"].any()
    assert (td["next", "done"] == td["next", "truncated"]).all()
    # The per-agent episode return restarts with each episode.
    rewards = td["next", "agents", "reward"]
    assert torch.allclose(td["next", "agents", "episode_reward"][:, 4], rewards[:, :5].sum(1))
    assert torch.allclose(td["next", "agents", "episode_reward"][:, 6], rewards[:, 5:7].sum(1))


@pytest.mark.parametrize("task", ALL_TASKS)
def test_batched_step_matches_vmas_path(task):
    """The lean batched step equals VmasEnv's per-agent path (VMAS action mapping)."""
    ours = make_env(task, num_envs=4, seed=3, **SMALL[task]).base_env
    plain = VmasEnv(
        scenario=TASKS[task](), num_envs=4, continuous_actions=False, seed=3, **SMALL[task]
    )
    ours.set_seed(3)
    a = ours.reset()
    plain.set_seed(3)  # VMAS's generator is shared: seed right before each reset
    b = plain.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(6):
        action = torch.randint(0, 5, (4, ours.scenario.n_agents), generator=gen)
        a["agents", "action"] = action
        b["agents", "action"] = action.clone()
        a, b = ours.step(a)["next"], plain.step(b)["next"]
        for key in [("agents", "observation"), ("agents", "reward")] + [
            ("agents", "info", k) for k in task_info_keys(task)
        ]:
            torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=0)


# --- dynamics ----------------------------------------------------------------------------
def test_batched_integrator_matches_vmas_world_step():
    env = make_env("collision_v3", num_envs=4, seed=0, **SMALL["collision_v3"])
    env.reset()
    world = _scenario(env).world
    gen = torch.Generator().manual_seed(0)
    for agent in world.agents:
        agent.state.vel = torch.randn(4, 2, generator=gen)
        agent.state.force = torch.randn(4, 2, generator=gen) * 5
    start = [(a.state.pos.clone(), a.state.vel.clone()) for a in world.agents]
    world.step()
    ours = [(a.state.pos.clone(), a.state.vel.clone()) for a in world.agents]
    for agent, (pos, vel) in zip(world.agents, start):
        agent.state.pos, agent.state.vel = pos, vel
    World.step(world)  # VMAS's per-entity loop
    for agent, (pos, vel) in zip(world.agents, ours):
        torch.testing.assert_close(agent.state.pos, pos)
        torch.testing.assert_close(agent.state.vel, vel)


def test_crossing_takes_13_steps():
    env = make_env("collision_v1", n_agents=1, max_steps=100)
    td = env.reset()
    _scenario(env).set_state(torch.tensor([[-1.0, 0.0]]), goal=torch.tensor([[1.0, 0.0]]))
    xs = []
    for _ in range(13):
        td["agents", "action"] = torch.tensor([[RIGHT]])
        td = step_mdp(env.step(td))
        xs.append(td["agents", "observation"][0, 0, 0].item())
    # Distance covered from rest: 0.05, 0.1375, 0.2531, ... (v <- 0.75 v + 0.5).
    assert [x + 1 for x in xs[:3]] == pytest.approx([0.05, 0.1375, 0.253125], abs=1e-6)
    assert xs[11] < 1.0 <= xs[12]
    # Terminal speed 2 units/s: v_t = 2 (1 - 0.75^t).
    vx = td["agents", "observation"][0, 0, 2].item()
    assert vx == pytest.approx(2 * (1 - 0.75**13), abs=1e-5)


@pytest.mark.parametrize(
    "action, direction",
    [(NOOP, (0, 0)), (LEFT, (-1, 0)), (RIGHT, (1, 0)), (DOWN, (0, -1)), (UP, (0, 1))],
)
def test_action_directions(action, direction):
    env = make_env("factory", n_agents=3)
    td = env.reset()
    _scenario(env).set_state(torch.zeros(3, 2))
    td["agents", "action"] = torch.full((1, 3), action)
    pos = env.step(td)["next", "agents", "observation"][0, :, :2]
    # From rest one step moves F dt^2 / m = 0.05.
    expected = 0.05 * torch.tensor(direction, dtype=torch.float32).expand(3, 2)
    torch.testing.assert_close(pos, expected)


def test_paired_agents_push_each_other():
    env = make_env("paired_agents", n_agents=4)
    pos = torch.tensor([[0.0, 0.0], [0.2, 0.0], [5.0, 5.0], [-5.0, -5.0]])
    td = env.reset()
    _scenario(env).set_state(pos)
    assert _scenario(env).infos["collisions"][0].tolist() == [1, 1, 0, 0]
    td["agents", "action"] = torch.zeros(1, 4, dtype=torch.long)
    new = env.step(td)["next", "agents", "observation"][0, :, :2]
    # MPE contact: 100 * 1e-3 * log(1 + exp(0.1 / 1e-3)) = 10 units of force each way,
    # so from rest each moves 10 * dt^2 = 0.1 apart along x.
    torch.testing.assert_close(new[:2], torch.tensor([[-0.1, 0.0], [0.3, 0.0]]))
    torch.testing.assert_close(new[2:], pos[2:])
    # The other collision tasks have no contact forces.
    env = make_env("collision_v1", n_agents=2)
    td = env.reset()
    _scenario(env).set_state(pos[:2])
    td["agents", "action"] = torch.zeros(1, 2, dtype=torch.long)
    torch.testing.assert_close(env.step(td)["next", "agents", "observation"][0, :, :2], pos[:2])


# --- seeding -----------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["paired_agents", "collision_v3", "social_dilemma", "factory"])
def test_seed_determinism(task):
    def rollout(seed):
        env = make_env(task, num_envs=2, seed=seed, max_steps=4, **SMALL[task])
        gen = torch.Generator().manual_seed(1)
        td, out = env.reset(), []
        for _ in range(9):  # crosses a reset
            shape = td["agents", "observation"].shape[:2]
            td["agents", "action"] = torch.randint(0, 5, shape, generator=gen)
            step, td = env.step_and_maybe_reset(td)
            out.append(step["next"].select(("agents", "observation"), ("agents", "reward")))
        return torch.stack(out)

    first = rollout(0)
    assert (first == rollout(0)).all()
    assert not (first["agents", "observation"] == rollout(1)["agents", "observation"]).all()


def test_vmas_rng_state_round_trip():
    """Spawns come from VMAS's state (not torch's); restoring it replays them."""
    env = make_env("factory", num_envs=2, seed=0)
    state = get_vmas_rng_state()
    first = env.reset()["agents", "observation"]
    torch.manual_seed(123)  # irrelevant to the spawns
    assert not (env.reset()["agents", "observation"] == first).all()
    set_vmas_rng_state(state)
    assert (env.reset()["agents", "observation"] == first).all()
    with pytest.raises(ValueError, match="expected"):
        set_vmas_rng_state([])


# --- spawns ------------------------------------------------------------------------------
def _spawn(task, num_envs=64, **kwargs):
    env = make_env(task, num_envs=num_envs, seed=0, **kwargs)
    env.reset()
    return _scenario(env)


@pytest.mark.parametrize("task", ["collision_v1", "collision_v2", "collision_v3"])
def test_crossing_spawn(task):
    sc = _spawn(task)
    pos, goal = sc.pos, sc.goal
    for i in range(sc.n_agents):
        edge = i % 4
        axis, side = (0, 1) if edge % 2 == 0 else (1, 0)  # fixed axis, free axis
        sign = -1.0 if edge < 2 else 1.0
        assert (pos[:, i, axis] == sign).all()
        assert (goal[:, i, axis] == -sign).all()
        assert (goal[:, i, side] == pos[:, i, side]).all()
        assert (pos[:, i, side].abs() <= 1).all()
    dist = torch.linalg.vector_norm(pos.unsqueeze(1) - pos.unsqueeze(2), dim=-1)
    same = sc.team.unsqueeze(0) == sc.team.unsqueeze(1)
    off_diag = same & ~torch.eye(sc.n_agents, dtype=torch.bool)
    assert (dist[:, off_diag] >= 0.3).all()
    assert (sc.vel == 0).all()


def test_crossing_v3_spawn_checks_only_teammates():
    sc = _spawn("collision_v3", num_envs=256)
    dist = torch.linalg.vector_norm(sc.pos.unsqueeze(1) - sc.pos.unsqueeze(2), dim=-1)
    other_team = sc.team.unsqueeze(0) != sc.team.unsqueeze(1)
    assert (dist[:, other_team] < 0.3).any()  # cross-team overlaps are allowed


def test_social_dilemma_spawn():
    sc = _spawn("social_dilemma")
    assert (sc.pos[..., 0] == -1).all() and (sc.pos[..., 1].abs() <= 1).all()
    y = sc.regions[..., 1]
    assert (sc.regions[..., 0] == 0.8).all()
    assert (y[:, 0] <= -0.2).all() and (y[:, 1] >= 0.2).all() and (y[:, 0] >= -1).all()
    assert ((y[:, 1] - y[:, 0]).abs() >= 0.8).all()
    torch.testing.assert_close(sc.goal, sc.regions[:, sc.team])
    sc = _spawn("social_dilemma", n_agents=9, n_teams=3)
    assert sc.regions[..., 1].diff(dim=-1).min() >= 1.6 / 3


def test_paired_spawn():
    sc = _spawn("paired_agents")
    assert (sc.pos.abs() <= 1).all() and (sc.goal.abs() <= 1).all()
    assert sc.partner.tolist() == list(range(29, -1, -1))


def test_factory_spawn():
    sc = _spawn("factory")
    h = 2 / 3
    for i in range(9):
        c, slot = divmod(i, 3)
        y_c = -1 + (c + 0.5) * h
        gx = 0.8 if slot == 2 else -0.8
        gy = y_c + (h / 4, -h / 4, 0.0)[slot]
        assert (sc.goal[:, i, 0] - gx).abs().max() <= 0.1 + 1e-6
        assert (sc.goal[:, i, 1] - gy).abs().max() <= 0.1 + 1e-6
        assert (sc.pos[:, i, 0].abs() <= 0.3).all()
        assert ((sc.pos[:, i, 1] - y_c).abs() <= h / 4 + 1e-6).all()


def test_partial_reset_only_touches_that_env():
    env = make_env("collision_v1", num_envs=3, seed=0)
    td = env.reset()
    before = _scenario(env).pos.clone()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    env.reset(td)
    after = _scenario(env).pos
    assert (after[[0, 2]] == before[[0, 2]]).all() and not (after[1] == before[1]).all()


# --- rewards from hand-placed states -----------------------------------------------------
def test_paired_reward_is_partners_progress():
    env = make_env("paired_agents", n_agents=4)  # pairs (0, 3) and (1, 2)
    pos = _far_apart(4)
    goal = pos + torch.tensor([1.0, 0.0])  # everyone's goal is 1 unit to the right
    r = _step_rewards(env, [[RIGHT, NOOP, NOOP, NOOP]], pos, goal=goal)[0]
    # Agent 0 progresses 0.05: agent 3 is paid for it, agent 0 is not.
    torch.testing.assert_close(r, torch.tensor([0.0, 0.0, 0.0, 0.05]))
    # Agent 0's reward does not move when only agent 0's action changes...
    for action in range(5):
        r_own = _step_rewards(env, [[action, NOOP, NOOP, LEFT]], pos, goal=goal)[0]
        assert r_own[0] == pytest.approx(-0.05, abs=1e-6)
    # ...but agent 3's does.
    r = _step_rewards(env, [[LEFT, NOOP, NOOP, NOOP]], pos, goal=goal)[0]
    assert r[3] == pytest.approx(-0.05, abs=1e-6)


def test_collision_v1_reward_own_overlaps():
    env = make_env("collision_v1", n_agents=3)
    pos = torch.tensor([[0.0, 0.0], [0.2, 0.0], [3.0, 0.0]])
    r = _step_rewards(env, [[NOOP] * 3], pos, goal=pos)[0]
    torch.testing.assert_close(r, torch.tensor([-0.1, -0.1, 0.0]))
    assert _scenario(env).infos["collisions"][0].tolist() == [1, 1, 0]
    # Progress: agent 2 moves 0.05 toward its goal.
    goal = pos + torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    r = _step_rewards(env, [[NOOP, NOOP, RIGHT]], pos, goal=goal)[0]
    torch.testing.assert_close(r, torch.tensor([-0.1, -0.1, 0.05]))


def test_collision_v2_reward_is_externality():
    env = make_env("collision_v2", n_agents=4)
    # Agents 0-1 overlap; 2 is far; 3 overlaps nobody.
    pos = torch.tensor([[0.0, 0.0], [0.2, 0.0], [3.0, 0.0], [-3.0, 0.0]])
    r = _step_rewards(env, [[NOOP] * 4], pos, goal=pos)[0]
    torch.testing.assert_close(r, torch.tensor([0.0, 0.0, -0.1, -0.1]))
    # Three mutually overlapping agents make three pairs; one avoids each of them.
    pos = torch.tensor([[0.0, 0.0], [0.2, 0.0], [0.1, 0.1], [3.0, 0.0]])
    r = _step_rewards(env, [[NOOP] * 4], pos, goal=pos)[0]
    torch.testing.assert_close(r, torch.tensor([-0.1, -0.1, -0.1, -0.3]))


def test_collision_v3_reward_counts_teammate_pairs():
    env = make_env("collision_v3", n_agents=6, n_teams=2)  # teams {0, 1, 2}, {3, 4, 5}
    pos = torch.tensor(
        [[0.0, 0.0], [0.2, 0.0], [3.0, 0.0], [0.0, 0.2], [-3.0, 3.0], [3.0, -3.0]]
    )  # 0-1 teammates overlap; 3 (other team) overlaps 0 and 1
    r = _step_rewards(env, [[NOOP] * 6], pos, goal=pos)[0]
    torch.testing.assert_close(r, torch.tensor([0.0, 0.0, -0.1, 0.0, 0.0, 0.0]))
    assert _scenario(env).infos["collisions"][0].tolist() == [1, 1, 0, 0, 0, 0]


def test_social_dilemma_reward():
    env = make_env("social_dilemma", n_agents=4, n_teams=2)  # teams {0, 1}, {2, 3}
    sc = _scenario(env)
    regions = torch.tensor([[[0.8, -0.5], [0.8, 0.5]]])
    goal = regions[:, sc.team]
    # 0 in its own region, 2 intrudes in team 0's region, 1 mid-field, 3 on the left edge.
    pos = torch.tensor([[0.8, -0.5], [0.0, 0.0], [0.75, -0.45], [-1.0, 0.0]])
    r = _step_rewards(env, [[NOOP] * 4], pos, goal=goal, regions=regions)[0]
    expected = torch.tensor(
        [0.8 / 100 + 0.125 - 0.25, 0.0 - 0.25, 0.75 / 100 + 0.125, -1.0 / 100]
    )
    torch.testing.assert_close(r, expected)
    assert sc.infos["at_goal"][0].tolist() == [1, 0, 0, 0]
    # Two intruders cost each team-0 agent 0.5; standing in both regions pays twice.
    regions = torch.tensor([[[0.8, -0.1], [0.8, 0.1]]])
    pos = torch.tensor([[-1.0, 0.0], [-1.0, 0.5], [0.8, -0.05], [0.8, 0.0]])
    r = _step_rewards(env, [[NOOP] * 4], pos, goal=regions[:, sc.team], regions=regions)[0]
    # Agents 2 and 3 each stand in both regions (distance <= 0.15 < 0.2 to either centre).
    expected = torch.tensor([-0.01 - 0.5, -0.01 - 0.5, 0.008 + 0.25, 0.008 + 0.25])
    torch.testing.assert_close(r, expected)


def test_factory_reward():
    env = make_env("factory", n_agents=6)  # cells {0, 1 | 2}, {3, 4 | 5}
    goal = torch.tensor(
        [[-0.8, 0.5], [-0.8, 0.2], [0.8, 0.3], [-0.8, -0.2], [-0.8, -0.5], [0.8, -0.3]]
    )
    pos = goal.clone()
    pos[1] = torch.tensor([0.0, 0.3])  # supplier 1 away from its dock
    pos[2] = torch.tensor([0.0, 0.3])  # assembler 2 moving toward its station
    r = _step_rewards(env, [[NOOP, NOOP, RIGHT, NOOP, NOOP, NOOP]], pos, goal=goal)[0]
    torch.testing.assert_close(r, torch.tensor([-0.01, -0.01, 0.05 + 0.05, -0.01, -0.01, 0.1]))
    # Supplier 1 at its dock adds its assembler's bonus and leaves its own reward alone.
    pos[1] = goal[1]
    r = _step_rewards(env, [[NOOP, NOOP, RIGHT, NOOP, NOOP, NOOP]], pos, goal=goal)[0]
    torch.testing.assert_close(r, torch.tensor([-0.01, -0.01, 0.05 + 0.1, -0.01, -0.01, 0.1]))
    assert _scenario(env).infos["at_goal"][0].tolist() == [1, 1, 0, 1, 1, 1]


@pytest.mark.parametrize("task", ALL_TASKS)
def test_observation_layout(task):
    env = make_env(task, num_envs=2, seed=0, **SMALL[task])
    obs = env.reset()["agents", "observation"]
    sc = _scenario(env)
    torch.testing.assert_close(obs[..., 0:2], sc.pos)
    torch.testing.assert_close(obs[..., 2:4], sc.vel)
    torch.testing.assert_close(obs[..., 4:6], sc.goal)
    extra = obs[..., 6:]
    m = sc.n_agents
    if task == "paired_agents":
        torch.testing.assert_close(extra, sc.goal[:, sc.partner])
    elif task in ("collision_v1", "collision_v2"):
        assert extra.shape[-1] == 0
    elif task == "collision_v3":
        assert (extra.argmax(-1) == sc.team).all() and (extra.sum(-1) == 1).all()
    elif task == "social_dilemma":
        k = sc.n_teams
        regions = sc.regions.flatten(1).unsqueeze(1).expand(-1, m, -1)
        torch.testing.assert_close(extra[..., : 2 * k], regions)
        assert (extra[..., 2 * k :].argmax(-1) == sc.team).all()
    elif task == "factory":
        assert (extra[..., :2].argmax(-1) == sc.is_assembler.long()).all()
        assert (extra[..., 2:].argmax(-1) == sc.cell).all()


# --- influence graphs --------------------------------------------------------------------
def test_influence_graphs():
    eye = torch.eye
    g = influence_graph(make_env("paired_agents", n_agents=4))
    assert g.tolist() == [[False, False, False, True], [False, False, True, False],
                          [False, True, False, False], [True, False, False, False]]
    assert influence_graph(make_env("collision_v1")).all()
    assert influence_graph(make_env("collision_v2")).all()
    assert (influence_graph(make_env("collision_v2", n_agents=2)) == eye(2, dtype=torch.bool)).all()
    v3 = influence_graph(make_env("collision_v3"))
    blocks = torch.block_diag(*[torch.ones(8, 8)] * 3).bool()
    assert (v3 == blocks).all()
    sd = influence_graph(make_env("social_dilemma"))
    team = torch.arange(8) // 4
    assert (sd == (eye(8, dtype=torch.bool) | (team[:, None] != team[None]))).all()


def test_factory_influence_graph_is_asymmetric():
    g = influence_graph(make_env("factory"))
    expected = torch.zeros(9, 9, dtype=torch.bool)
    for c in range(3):
        s0, s1, a = 3 * c, 3 * c + 1, 3 * c + 2
        expected[s0, a] = expected[s1, a] = expected[a, a] = True
    assert (g == expected).all()
    assert g[0, 2] and not g[2, 0] and not g[0, 0]
    assert (g != g.T).any()


def test_influence_graph_reachable_everywhere():
    env = make_env("factory", n_agents=3)
    expected = influence_graph(_scenario(env))
    assert (env.influence_graph() == expected).all()
    assert (influence_graph(env.base_env) == expected).all()
    with pytest.raises(TypeError, match="scenario"):
        influence_graph(object())


@pytest.mark.parametrize("task", ALL_TASKS)
def test_influence_graph_is_sound(task):
    """Changing only agent i's action moves r_j only where the graph has [i, j]."""
    env = make_env(task, num_envs=32, seed=0, **SMALL[task])
    env.reset()
    sc = _scenario(env)
    m = sc.n_agents
    gen = torch.Generator().manual_seed(0)
    pos, goal = sc.pos.clone(), sc.goal.clone()
    if task == "paired_agents":
        pos = _far_apart(m).expand(32, m, 2) + torch.rand(32, m, 2, generator=gen) * 0.3
    else:
        pos = pos + torch.randn(pos.shape, generator=gen) * 0.1
    vel = torch.randn(pos.shape, generator=gen) * 0.5
    base_action = torch.randint(0, 5, (32, m), generator=gen)
    r0 = _step_rewards(env, base_action, pos, vel, goal)
    graph = influence_graph(env)
    for i in range(m):
        action = base_action.clone()
        action[:, i] = (action[:, i] + 1 + torch.randint(0, 4, (32,), generator=gen)) % 5
        moved = (_step_rewards(env, action, pos, vel, goal) - r0).abs().amax(0) > 1e-6
        assert not (moved & ~graph[i]).any(), (i, moved, graph[i])
    if task == "factory":  # and complete: suppliers near their dock matter to the assembler
        pos = goal + torch.tensor([0.19, 0.0])
        r0 = _step_rewards(env, torch.zeros(32, m, dtype=torch.long), pos, None, goal)
        action = torch.zeros(32, m, dtype=torch.long)
        action[:, 0] = RIGHT
        moved = (_step_rewards(env, action, pos, None, goal) - r0).abs().amax(0) > 1e-6
        assert moved.tolist() == graph[0].tolist()


def test_rewards_of_default_sizes_are_finite():
    for task in ALL_TASKS:
        td = make_env(task, num_envs=2, seed=0).rollout(3)
        assert td["next", "agents", "reward"].isfinite().all()
        assert not math.isnan(td["next", "agents", "episode_reward"].sum().item())


def test_out_of_range_actions_rejected():
    env = make_env("collision_v1", n_agents=2)
    td = env.reset()
    td["agents", "action"] = torch.tensor([[0, -1]])
    with pytest.raises(ValueError, match="range"):
        env.step(td)
    with pytest.raises(ValueError, match="categorical"):
        type(env.base_env)(
            scenario=TASKS["factory"](), num_envs=1, continuous_actions=False,
            categorical_actions=False,
        )
