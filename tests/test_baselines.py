"""MAPPO and IPPO: TorchRL's ClipPPOLoss with centralised / decentralised MultiAgentMLP critics."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import load_example, tiny_config
from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss

from torchrl_prd.envs import with_agent_done
from torchrl_prd.training import (
    ConfigError,
    load_checkpoint,
    make_actor,
    make_loss,
    make_task_env,
    restore,
    validate_config,
)

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "prd_ac.py"
THREE_AGENTS = ("+task=collision_v1", "task.n_agents=3")  # agents 0 and 2 beside agent 1


def ppo_loss(algorithm: str, *overrides: str) -> ClipPPOLoss:
    cfg = validate_config(tiny_config(f"algorithm={algorithm}", *THREE_AGENTS, *overrides))
    env = make_task_env(cfg, num_envs=1, seed=0)
    return make_loss(cfg, env, make_actor(cfg, env))


@pytest.mark.parametrize("algorithm", ["mappo", "ippo"])
def test_trains_checkpoints_and_restores(train, tmp_path, monkeypatch, algorithm):
    monkeypatch.chdir(tmp_path)
    metrics = train(tiny_config(f"algorithm={algorithm}", "algorithm.minibatches=2"))
    assert {"train/loss_objective", "train/clip_fraction", "eval/episode_reward"} <= set(metrics)
    assert not any("relevance" in name for name in metrics)  # no attention critic
    state = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    # 4 epochs x 2 minibatches per batch for the actor, 2 iterations
    assert {int(s["step"]) for s in state["actor_optim"]["state"].values()} == {2 * 4 * 2}
    run = restore(tmp_path / "checkpoints" / "last.pt")
    assert isinstance(run.loss, ClipPPOLoss) and run.iteration == 2
    for key, value in state["loss"].items():
        assert torch.equal(run.loss.state_dict()[key], value), key


def test_resumed_mappo_run_ends_as_an_uninterrupted_one(train, tmp_path, monkeypatch):
    options = ("algorithm=mappo", "algorithm.minibatches=2", "eval.interval=0")
    for name in ("straight", "interrupted"):
        (tmp_path / name).mkdir()
    monkeypatch.chdir(tmp_path / "straight")
    train(tiny_config("collector.iterations=3", *options))
    monkeypatch.chdir(tmp_path / "interrupted")
    train(tiny_config("collector.iterations=2", *options))
    last = tmp_path / "interrupted" / "checkpoints" / "last.pt"
    train(tiny_config("collector.iterations=3", *options, f"resume={last}"))
    straight = load_checkpoint(tmp_path / "straight" / "checkpoints" / "last.pt")
    resumed = load_checkpoint(last)
    for key, value in straight["loss"].items():  # minibatch draws included
        assert torch.equal(resumed["loss"][key], value), key


@pytest.mark.parametrize("algorithm,centralised", [("mappo", True), ("ippo", False)])
def test_mappo_critic_reads_every_agent_and_ippo_only_its_own(algorithm, centralised):
    critic = ppo_loss(algorithm).critic_network
    observation = torch.randn(4, 3, critic.module.n_agent_inputs)
    moved = observation.clone()
    moved[:, 1] += 1.0  # agent 1's observation only

    def values(obs: torch.Tensor) -> torch.Tensor:
        td = TensorDict({("agents", "observation"): obs}, batch_size=[4])
        return critic(td)["agents", "state_value"].detach()  # [4, M, 1]

    before, after = values(observation), values(moved)
    assert not torch.allclose(before[:, 1], after[:, 1])  # its own value moves either way
    others = torch.allclose(before[:, [0, 2]], after[:, [0, 2]])
    assert others is not centralised
    # per-agent rewards need per-agent values: no two agents share a value
    assert not torch.allclose(before[:, 0], before[:, 2])


@pytest.mark.parametrize("normalize", [False, True])
def test_normalize_advantage_reaches_clip_ppo(normalize):
    """``algorithm.normalize_advantage``: TorchRL's own option, off by default (as measured)."""
    loss = ppo_loss("mappo", f"algorithm.normalize_advantage={str(normalize).lower()}")
    assert loss.normalize_advantage is normalize
    assert ppo_loss("mappo").normalize_advantage is False


def test_baselines_use_the_prd_actor():
    prd = ppo_loss("mappo").actor_network_params  # the same builder as PRD's actor
    cfg = validate_config(tiny_config(*THREE_AGENTS))
    env = make_task_env(cfg, num_envs=1, seed=0)
    reference = make_loss(cfg, env, make_actor(cfg, env)).actor_network_params
    shapes = {k: v.shape for k, v in prd.items(True, True)}
    assert shapes == {k: v.shape for k, v in reference.items(True, True)}


def test_agent_done_stops_the_per_agent_advantage_at_the_episode_end():
    loss = ppo_loss("mappo", "algorithm.gae_lambda=1.0", "algorithm.gamma=1.0",
                    "algorithm.team_reward=false")
    env = make_task_env(validate_config(tiny_config(*THREE_AGENTS)), num_envs=2, seed=0)
    data = with_agent_done(env.rollout(10, loss.actor_network, break_when_any_done=False))
    assert data["next", "agents", "done"].shape == data["next", "agents", "reward"].shape
    assert torch.equal(data["next", "agents", "done"][..., 0, :], data["next", "done"])
    data["next", "agents", "reward"] = torch.zeros_like(data["next", "agents", "reward"])
    data["next", "agents", "reward"][:, 5] = 1.0  # first step of the second episode
    with torch.no_grad():
        loss.value_estimator(data, params=loss.critic_network_params.detach(),
                             target_params=loss.target_critic_network_params)
    # λ = γ = 1: every step's return is its episode's rewards to go, bootstrapped at the
    # truncation from the value of the episode's last observation
    returns, next_value = data["value_target"], data["next", "agents", "state_value"]
    assert returns.shape == next_value.shape == (2, 10, 3, 1)
    first = next_value[:, 4:5].expand(-1, 5, -1, -1)
    assert torch.allclose(returns[:, :5], first, atol=1e-5)  # r_5 stays in its episode
    assert torch.allclose(returns[:, 5], 1 + next_value[:, 9], atol=1e-5)


@pytest.mark.parametrize(
    "override,message",
    [
        ("algorithm.critic_lambda=0.8", "algorithm.critic_lambda=0.8 must equal algorithm.gae"),
        ("+algorithm.target_update_tau=0.1",
         "algorithm.target_update_tau is an option of the COMA family"),
        ("algorithm.minibatches=0", "algorithm.minibatches must be an integer >= 1"),
        ("algorithm.clip_epsilon=1.5", "algorithm.clip_epsilon=1.5 must be in"),
        ("+algorithm.mode=prd", "algorithm.mode is an option of the PRD family"),
    ],
)
def test_ppo_options_are_checked(override, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        validate_config(tiny_config("algorithm=mappo", override))


@pytest.fixture(scope="module")
def reproduce():
    return load_example("reproduce")


def test_reproduce_baselines_trains_all_four_and_ends_in_a_table(reproduce, tmp_path):
    scale = reproduce.SCALES["cpu"]
    commands = reproduce.commands("baselines", scale, tmp_path, ["vmas/navigation"])
    algorithms = [arg for command in commands for arg in command if arg.startswith("algorithm=")]
    assert algorithms == ["algorithm=prd_ac,prd_ppo", "algorithm=mappo,ippo"]  # ε only for PRD
    assert "task.n_agents=4" in commands[0]  # runs of one size group together
    runs = tmp_path / "baselines"
    assert commands[-1][2:] == ["table", str(runs / "baselines_summary.csv"),
                                "--out", str(runs / "baselines.md")]
    rows = [
        {"task": task, "n_agents": "4", "algorithm": algorithm, "seeds": "3", "mean": mean,
         "std": "0.5"}
        for task, algorithm, mean in [("factory", "prd_ac", "2"), ("factory", "mappo", "1"),
                                      ("vmas/navigation", "mappo", "-1.25")]
    ]
    assert reproduce.summary_table(rows).splitlines() == [
        "| task | M | prd_ac | mappo |",
        "|---|---|---|---|",
        "| factory | 4 | 2.000 ± 0.500 (3) | 1.000 ± 0.500 (3) |",
        "| vmas/navigation | 4 | – | -1.250 ± 0.500 (3) |",
    ]


def test_team_reward_gives_every_agent_the_teams_sum_and_the_loss_reads_it():
    from torchrl_prd.envs import with_team_reward

    loss = ppo_loss("mappo")  # team_reward: true by default
    assert loss.tensor_keys.reward == ("agents", "team_reward")
    env = make_task_env(validate_config(tiny_config(*THREE_AGENTS)), num_envs=2, seed=0)
    data = with_team_reward(env.rollout(4, loss.actor_network, break_when_any_done=False))
    reward = data["next", "agents", "reward"]
    team = data["next", "agents", "team_reward"]
    assert team.shape == reward.shape
    torch.testing.assert_close(team, reward.sum(-2, keepdim=True).expand_as(reward))
    assert ppo_loss("ippo", "algorithm.team_reward=false").tensor_keys.reward == ("agents", "reward")
