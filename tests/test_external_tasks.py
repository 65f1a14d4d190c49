"""Tasks from outside the package in the example: VMAS built-in scenarios, PettingZoo envs."""
from __future__ import annotations

import sys

import pytest
import torch
from conftest import tiny_config
from omegaconf import OmegaConf

from torchrl_prd.envs import external_task_names, known_influence_graph, make_env
from torchrl_prd.training import ConfigError, load_checkpoint, restore, validate_config
from torchrl_prd.training.cli import register_external_tasks

register_external_tasks(pettingzoo=True)  # as the example does for +task=pettingzoo/<env>


@pytest.mark.parametrize("argv, pettingzoo", [
    ([], False),
    (["+task=vmas/navigation", "seed=1"], False),
    (["-m", "+task=pettingzoo/simple_spread,collision_v1"], True),
    (["--help"], True),
])
def test_the_pettingzoo_envs_are_looked_up_only_for_a_command_that_needs_them(
    monkeypatch, argv, pettingzoo
):
    import torchrl_prd.training.cli as cli

    asked = []
    monkeypatch.setattr(cli, "external_task_names", lambda pz: asked.append(pz) or [])
    monkeypatch.setattr(sys, "argv", ["prd_ac.py", *argv])
    cli.register_external_tasks()
    assert asked == [pettingzoo]


def train_and_restore(train, cfg, tmp_path) -> dict[str, float]:
    metrics = train(cfg)
    state = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert state["iteration"] == 2 and state["episodes"] == 6
    run = restore(tmp_path / "checkpoints" / "last.pt")
    assert run.cfg.task.name == cfg.task.name
    for key, value in state["loss"].items():
        assert torch.equal(run.loss.state_dict()[key], value), key
    assert known_influence_graph(run.env) is None
    return metrics


def test_vmas_scenario_trains_prd_with_per_agent_rewards(train, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = tiny_config("+task=vmas/navigation", "task.n_agents=2", "task.max_steps=5")
    assert cfg.task.kwargs == {"shared_rew": False}  # navigation's per-agent reward
    metrics = train_and_restore(train, cfg, tmp_path)
    assert "train/episode_reward_per_agent" in metrics
    assert not any("relevance/" in name for name in metrics)  # no influence graph to score
    logs = tmp_path / "logs" / "vmas-navigation_prd_ac_seed0" / "scalars" / "train"
    assert (logs / "episode_reward.csv").read_text().count("\n") == 2


def test_pettingzoo_mpe_task_trains_mappo(train, tmp_path, monkeypatch):
    pytest.importorskip("mpe2")
    monkeypatch.chdir(tmp_path)
    cfg = tiny_config("+task=pettingzoo/simple_spread", "task.max_steps=5", "+task.kwargs.N=2",
                      "algorithm=mappo")  # task.n_agents=2 checks the env's size
    metrics = train_and_restore(train, cfg, tmp_path)
    assert "train/clip_fraction" in metrics


def test_every_vmas_scenario_is_a_task_choice():
    scenarios = [name for name in external_task_names() if name.startswith("vmas/")]
    assert {"vmas/navigation", "vmas/balance", "vmas/transport"} <= set(scenarios)
    cfg = tiny_config("+task=vmas/balance", "task.n_agents=null")
    assert cfg.task.name == "vmas/balance" and cfg.task.kwargs == {}  # no shared_rew option
    env = make_env("vmas/balance", num_envs=2, seed=0, max_steps=3)  # its own 3 agents
    rollout = env.rollout(3)
    assert rollout["next", "agents", "reward"].shape == (2, 3, 3, 1)
    assert rollout["next", "truncated"][:, -1].all()  # the time limit truncates


def test_mpe_time_limit_follows_the_task():
    pytest.importorskip("mpe2")
    cfg = validate_config(tiny_config("+task=pettingzoo/simple_spread", "task.max_steps=7",
                                      "task.n_agents=null"))
    assert OmegaConf.to_container(cfg.task, resolve=True)["kwargs"] == {"max_cycles": 7}


@pytest.mark.parametrize(
    "task,kwargs,message",
    [
        ("vmas/navigationn", {}, "unknown VMAS scenario 'navigationn'; did you mean navigation"),
        ("vmas/navigation", {"continuous_actions": True}, "continuous_actions=True is not"),
        ("vmas/simple_adversary", {}, "of the same size for every agent"),
        ("pettingzoo/simple_spread", {"n_agents": 2}, "task.n_agents=2 but the env has 3"),
    ],
)
def test_unsupported_external_tasks_fail_clearly(task, kwargs, message):
    if task.startswith("pettingzoo/"):
        pytest.importorskip("mpe2")
    with pytest.raises(ValueError, match=message):
        make_env(task, num_envs=1, max_steps=5, **kwargs)


def test_unknown_external_task_is_a_config_error():
    with pytest.raises(ConfigError, match="task.name='vmas/nope' is unknown.*unknown VMAS"):
        validate_config(tiny_config("task.name=vmas/nope"))
