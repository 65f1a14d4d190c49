"""ActorCriticUpdater: the joint step, the critic's own minibatch steps, and their followers."""
from __future__ import annotations

import pytest
import torch
from conftest import make_actor, make_batch, PerAgentLogits
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import SoftUpdate

from torchrl_prd import (
    ActorCriticUpdater,
    COMACritic,
    COMALoss,
    LinearSchedule,
    PRDCritic,
    PRDLoss,
)
from torchrl_prd.analysis import attention_recovery
from torchrl_prd.envs import influence_graph, make_env

M, OBS, A = 3, 4, 5


def prd_loss(n_agents=M, obs_dim=OBS, embed_dim=16, **critic_kwargs):
    torch.manual_seed(0)
    critic = PRDCritic(n_agents, obs_dim, A, embed_dim=embed_dim, **critic_kwargs)
    loss = PRDLoss(make_actor(PerAgentLogits(n_agents, A)), critic)
    loss.make_value_estimator(gamma=0.9, lmbda=0.9, critic_lmbda=0.8)
    return loss


def snapshot(params):
    return [p.detach().clone() for p in params.values(True, True)]


def changed(before, params):
    return [not torch.equal(b, p) for b, p in zip(before, params.values(True, True))]


def test_critic_steps_touch_only_the_critic():
    loss = prd_loss()
    data = make_batch((8, 6), n_agents=M, obs_dim=OBS, n_actions=A)
    updater = ActorCriticUpdater(loss, critic_minibatch_episodes=2)  # 8 episodes: 4 steps
    actor_optim, critic_optim = updater.actor_optim, updater.critic_optim
    actor, critic = snapshot(loss.actor_network_params), snapshot(loss.critic_network_params)
    updater.fit_critic(data)
    assert not any(changed(actor, loss.actor_network_params))
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))
    assert all(changed(critic, loss.critic_network_params))
    steps = {int(s["step"]) for s in critic_optim.state.values()}
    assert steps == {4}  # one optimiser step per minibatch
    assert not actor_optim.state


def test_joint_step_without_the_critic_steps_the_actor_alone():
    loss = prd_loss()
    data = make_batch((8, 6), n_agents=M, obs_dim=OBS, n_actions=A)
    updater = ActorCriticUpdater(loss, critic_minibatch_episodes=4, critic_in_joint_step=False)
    actor, critic = snapshot(loss.actor_network_params), snapshot(loss.critic_network_params)
    terms = updater.joint_step(data)
    assert "loss_critic" in terms.keys()  # still computed and reported, not stepped
    assert all(changed(actor, loss.actor_network_params))
    assert not any(changed(critic, loss.critic_network_params))
    assert all(p.grad is None for p in loss.critic_network_params.values(True, True))
    assert not updater.critic_optim.state
    updater(data)  # the whole update: the critic learns in its own 2 steps only
    assert {int(s["step"]) for s in updater.critic_optim.state.values()} == {2}
    assert {int(s["step"]) for s in updater.actor_optim.state.values()} == {2}
    with pytest.raises(ValueError, match="critic_in_joint_step=False needs critic-only steps"):
        ActorCriticUpdater(loss, critic_minibatch_episodes=0, critic_in_joint_step=False)


@pytest.mark.parametrize("loss_name", ["prd", "coma"])
def test_critic_loss_is_the_forward_critic_term_without_running_the_actor(loss_name):
    """critic_loss on with_policy_inputs' data gives forward's loss_critic; the actor does not
    run per step, so a step reaches only the critic's parameters."""
    torch.manual_seed(0)
    if loss_name == "prd":
        loss = prd_loss()
    else:
        loss = COMALoss(make_actor(PerAgentLogits(M, A)), COMACritic(M, OBS, A, num_cells=[16]))
        loss.make_value_estimator(gamma=0.9, lmbda=0.8)
        SoftUpdate(loss, tau=0.1)
    data = make_batch((4, 6), n_agents=M, obs_dim=OBS, n_actions=A)
    full = loss(data)
    prepared = loss.with_policy_inputs(data)
    assert ("agents", "probs") not in data.keys(True)  # a copy: the caller's data is untouched
    calls = []
    handle = loss.actor_network.register_forward_hook(lambda *args: calls.append(1))
    critic_only = loss.critic_loss(prepared)
    handle.remove()
    assert not calls
    torch.testing.assert_close(critic_only["loss_critic"], full["loss_critic"])
    torch.testing.assert_close(critic_only["explained_variance"], full["explained_variance"])
    critic_only["loss_critic"].backward()
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))
    assert any(p.grad is not None for p in loss.critic_network_params.values(True, True))
    with pytest.raises(KeyError, match="with_policy_inputs"):
        loss.critic_loss(data)


class RecordingLoss(nn.Module):
    """A loss stand-in that records which environments (first dim) each call received."""

    def __init__(self):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(()))
        self.seen = []

    def forward(self, data):
        self.seen.append(data["env"][:, 0].tolist())
        return TensorDict({"loss_critic": (self.weight - data["x"].mean()) ** 2}, [])


def test_critic_minibatches_partition_the_environments():
    data = TensorDict(
        {"env": torch.arange(10).view(10, 1).expand(10, 4), "x": torch.randn(10, 4)}, [10, 4]
    )
    loss = RecordingLoss()

    def updater(size):
        optim = torch.optim.SGD(loss.parameters(), lr=0.1)
        return ActorCriticUpdater(
            loss, critic_minibatch_episodes=size, actor_optim=optim, critic_optim=optim
        )

    updater(4).fit_critic(data)  # ceil(10 / 4) = 3 minibatches
    assert len(loss.seen) == 3 and sorted(map(len, loss.seen)) == [3, 3, 4]
    assert sorted(sum(loss.seen, [])) == list(range(10))  # every episode once, whole
    assert updater(0).fit_critic(data) is None
    loss.seen.clear()
    updater(20).fit_critic(data)  # more than the batch holds: one step on all of it
    assert len(loss.seen) == 1 and sorted(loss.seen[0]) == list(range(10))
    with pytest.raises(ValueError, match="critic_minibatch_episodes must be an integer >= 0"):
        updater(-1)
    with pytest.raises(ValueError, match=r"need data \[trajectories, T\]"):
        updater(2).fit_critic(data.reshape(-1))


def test_update_reports_the_critic_fit_and_steps_the_critic_more():
    loss = prd_loss()
    data = make_batch((8, 6), n_agents=M, obs_dim=OBS, n_actions=A, ends={2: True, 5: False})
    epsilon = LinearSchedule(loss, start=0.0, end=0.01, num_steps=100)
    updater = ActorCriticUpdater(
        loss, actor_lr=1e-2, critic_lr=1e-2, critic_minibatch_episodes=2, schedules=[epsilon]
    )
    terms = updater(data)
    assert {"critic_loss_last", "critic_explained_variance_last"} <= set(terms.keys())
    assert {int(s["step"]) for s in updater.actor_optim.state.values()} == {1}
    assert {int(s["step"]) for s in updater.critic_optim.state.values()} == {5}
    episodes = int(data["next", "done"].sum())
    assert episodes > 0 and epsilon.step_count == episodes  # ε follows episodes, as in the paper
    torch.testing.assert_close(float(loss.relevance_threshold), 0.01 * episodes / 100)


def test_updater_state_round_trips_optimisers_and_schedules():
    data = make_batch((4, 6), n_agents=M, obs_dim=OBS, n_actions=A, ends={5: False})

    def make():
        loss = prd_loss()
        return loss, ActorCriticUpdater(loss, schedules=[LinearSchedule(loss, num_steps=50)])

    loss, updater = make()
    updater(data)
    state = updater.state_dict()
    fresh_loss, fresh = make()
    fresh.load_state_dict(state)
    assert fresh.schedules[0].step_count == updater.schedules[0].step_count > 0
    torch.testing.assert_close(fresh_loss.relevance_threshold, loss.relevance_threshold)
    assert fresh.critic_optim.state_dict()["state"].keys() == state["critic_optim"]["state"].keys()
    with pytest.raises(ValueError, match="holds 1 schedules, this updater has 0"):
        ActorCriticUpdater(prd_loss()).load_state_dict(state)


def test_bad_updater_options_name_the_option():
    loss = prd_loss()
    for kwargs, match in [
        (dict(epochs=0), "epochs must be an integer >= 1"),
        (dict(minibatches=1.5), "minibatches must be an integer >= 1"),
        (dict(max_grad_norm=0), "max_grad_norm must be > 0"),
        (dict(precision="fp16"), "precision must be one of"),
    ]:
        with pytest.raises(ValueError, match=match):
            ActorCriticUpdater(loss, **kwargs)


def goal_directed_policy(noise: float = 0.3):
    """Pushes each agent along the larger axis of (goal − pos), a random action w.p. ``noise``."""

    def policy(td):
        obs = td["agents", "observation"]
        to_goal = obs[..., 4:6] - obs[..., 0:2]
        x_axis = to_goal[..., 0].abs() >= to_goal[..., 1].abs()
        action = torch.where(
            x_axis,
            torch.where(to_goal[..., 0] > 0, 2, 1),  # +x, -x
            torch.where(to_goal[..., 1] > 0, 4, 3),  # +y, -y
        )
        random = torch.randint_like(action, A)
        td["agents", "action"] = torch.where(torch.rand(action.shape) < noise, random, action)
        return td

    return policy


@pytest.mark.parametrize("null_attention", [False, True])
def test_critic_trained_on_fixed_paired_rollouts_attends_to_partners(null_attention):
    """Agent j's reward is its partner's progress: its value must attend to the partner.

    Nothing in the observations names the partner; the critic has to learn that j's
    observed partner goal is the goal of the agent it should attend to.
    """
    env = make_env("paired_agents", num_envs=32, n_agents=4, max_steps=20, seed=0)
    torch.manual_seed(0)
    data = env.rollout(20, goal_directed_policy(), break_when_any_done=False)
    influence = influence_graph(env)
    n_agents, obs_dim = env.observation_spec["agents", "observation"].shape[-2:]
    loss = prd_loss(n_agents, obs_dim, embed_dim=32, null_attention=null_attention)
    updater = ActorCriticUpdater(loss, critic_minibatch_episodes=4)  # 32 episodes: 8 steps
    assert attention_recovery(loss.attention_weight(data), influence)["influencer_mass"] < 0.3
    for _ in range(60):  # 480 critic steps; 1/4 of the mass on partners at initialisation
        updater.fit_critic(data)
    recovery = attention_recovery(loss.attention_weight(data), influence)
    assert recovery["influencer_mass"] > 0.6, recovery  # the null slot, if any, holds some
    assert recovery["top1_accuracy"] > 0.8, recovery


def test_target_critic_follows_each_critic_step():
    """COMA's target critic moves after the joint step and after every critic-only step."""
    torch.manual_seed(0)
    loss = COMALoss(make_actor(PerAgentLogits(M, A)), COMACritic(M, OBS, A, num_cells=[16]))
    loss.make_value_estimator(gamma=0.9, lmbda=0.8)
    target = SoftUpdate(loss, tau=0.5)
    steps = []
    original_step = target.step
    target.step = lambda: (steps.append(1), original_step())
    data = make_batch((4, 6), n_agents=M, obs_dim=OBS, n_actions=A)
    before = snapshot(loss.target_critic_network_params)
    ActorCriticUpdater(loss, critic_minibatch_episodes=2, target_updater=target)(data)
    assert len(steps) == 1 + 2  # the joint step's, then one per critic-only step
    assert any(changed(before, loss.target_critic_network_params))
    gap = [(t - p).abs().max() for t, p in zip(
        loss.target_critic_network_params.values(True, True),
        loss.critic_network_params.values(True, True))]
    assert max(gap) > 0  # a soft copy, not the online critic


def test_per_episode_actor_steps_reuse_the_batch_advantages():
    """The paper's schedule at CPU scale: several joint steps per batch on random minibatches
    of frames, each against the advantages and gate computed once before the first step."""
    loss = prd_loss()
    data = make_batch((8, 6), n_agents=M, obs_dim=OBS, n_actions=A, ends={5: False})
    updater = ActorCriticUpdater(loss, minibatches=4, critic_minibatch_episodes=0)
    seen = []
    original_forward = loss.forward
    loss.forward = lambda batch: (seen.append(batch), original_forward(batch))[1]
    updater(data)
    assert len(seen) == 4 and sorted(b.numel() for b in seen) == [12, 12, 12, 12]
    assert all(("agents", "pairwise_advantage") in b.keys(True) for b in seen)
    assert {int(s["step"]) for s in updater.actor_optim.state.values()} == {4}


def test_coma_takes_several_epochs():
    torch.manual_seed(0)
    loss = COMALoss(make_actor(PerAgentLogits(M, A)), COMACritic(M, OBS, A, num_cells=[16]))
    loss.make_value_estimator(gamma=0.9, lmbda=0.8)
    updater = ActorCriticUpdater(loss, epochs=2, target_updater=SoftUpdate(loss, tau=0.1))
    updater(make_batch((4, 6), n_agents=M, obs_dim=OBS, n_actions=A))
    assert {int(s["step"]) for s in updater.actor_optim.state.values()} == {2}
    with pytest.raises(ValueError, match="minibatches must be 1 for COMALoss"):
        ActorCriticUpdater(loss, minibatches=2)
