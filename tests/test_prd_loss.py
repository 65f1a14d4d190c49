"""PRDLoss: advantages per mode against hand-computed formulas, orientation, isolation, keys."""
from __future__ import annotations

import itertools

import pytest
import torch
from conftest import (
    PerAgentLogits,
    StubPairwiseCritic,
    make_actor,
    make_batch,
    naive_pairwise_gae,
    stub_critic,
)
from torchrl.objectives import LossModule

from torchrl_prd import LinearSchedule, PRDCritic, PRDLoss

M, OBS, A = 3, 4, 5
GAMMA, LMBDA, CRITIC_LMBDA = 0.9, 0.7, 0.5
# asymmetric: w[0, 2] is high while w[2, 0] is low (columns sum to 1)
W = torch.tensor([[0.70, 0.004, 0.60], [0.296, 0.50, 0.395], [0.004, 0.496, 0.005]])
EPS = 0.01
BATCHES = [(7,), (2, 7), (2, 2, 7)]
ENDS = {2: True, 4: False}  # terminated at t=2, truncated at t=4


def expected_gate(mode, team=False):
    if mode == "prd":
        return (W > EPS).float()
    if mode == "prd_soft":
        return W / W.amax(0, keepdim=True)
    if mode == "shared":
        return torch.ones(M, M)
    return torch.eye(M)


def build_loss(mode="prd", team_reward=False, **kwargs):
    """The loss on the stub critic, its gate reading the stub's attention ``W``."""
    actor = make_actor(PerAgentLogits(M, A))
    loss = PRDLoss(
        actor, stub_critic(W, A), mode=mode, relevance_threshold=EPS, team_reward=team_reward,
        relevance_estimator="attention", **kwargs,
    )
    loss.make_value_estimator(gamma=GAMMA, lmbda=LMBDA, critic_lmbda=CRITIC_LMBDA)
    return loss


def naive_expected(td, team_reward):
    """Pairwise GAE / TD(λ) by explicit loops over every leading index and pair."""
    obs, next_obs = td["agents", "observation"], td["next", "agents", "observation"]
    reward = td["next", "agents", "reward"]
    if team_reward:
        reward = reward.sum(-2, keepdim=True).expand_as(reward)
    value, next_value = StubPairwiseCritic.values(obs), StubPairwiseCritic.values(next_obs)
    done, term = td["next", "done"], td["next", "terminated"]
    lead = td.batch_size[:-1]
    adv, ret = torch.zeros_like(value), torch.zeros_like(value)
    for idx in itertools.product(*map(range, lead)):
        a, r = naive_pairwise_gae(
            value[idx], next_value[idx], reward[idx], done[idx], term[idx],
            GAMMA, LMBDA, CRITIC_LMBDA,
        )
        adv[idx], ret[idx] = a, r
    return adv, ret


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("team_reward", [False, True])
def test_pairwise_gae_and_td_lambda_match_naive_loops(batch, team_reward):
    loss = build_loss(team_reward=team_reward)
    td = make_batch(batch, M, OBS, A, ends=ENDS)
    out = loss.value_estimator(_with_probs(loss, td))
    adv, ret = naive_expected(td, team_reward)
    torch.testing.assert_close(out["agents", "pairwise_advantage"], adv, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["agents", "pairwise_value_target"], ret, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("batch", BATCHES)
def test_bootstrap_values_the_batch_does_not_hold_are_clipped_to_the_return_range(batch):
    """At truncations and the batch's edge ``V_ij(s_{t+1})`` is clipped to ``[min(0, min r_j),
    max(0, max r_j)] / (1 − γ)``; values of rows the batch holds are used as they are."""
    loss = build_loss()
    td = make_batch(batch, M, OBS, A, ends=ENDS)
    td["next", "agents", "reward"] *= 1e-3  # a range the stub critic's values leave
    out = loss.value_estimator(_with_probs(loss, td))
    obs, next_obs = td["agents", "observation"], td["next", "agents", "observation"]
    reward = td["next", "agents", "reward"]
    value, next_value = StubPairwiseCritic.values(obs), StubPairwiseCritic.values(next_obs)
    flat = reward.reshape(-1, M, 1)
    low = flat.amin(0).clamp_max(0) / (1 - GAMMA)
    high = flat.amax(0).clamp_min(0) / (1 - GAMMA)
    done, term = td["next", "done"], td["next", "terminated"]
    T = td.batch_size[-1]
    boundary = done.clone()
    boundary[..., T - 1, :] = True  # the batch's edge
    clipped = torch.where(boundary[..., None, None], next_value.clamp(low, high), next_value)
    assert not torch.equal(clipped, next_value)  # the bound is active here
    adv, ret = torch.zeros_like(value), torch.zeros_like(value)
    for idx in itertools.product(*map(range, td.batch_size[:-1])):
        adv[idx], ret[idx] = naive_pairwise_gae(
            value[idx], clipped[idx], reward[idx], done[idx], term[idx],
            GAMMA, LMBDA, CRITIC_LMBDA,
        )
    torch.testing.assert_close(out["agents", "pairwise_advantage"], adv, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["agents", "pairwise_value_target"], ret, rtol=1e-5, atol=1e-6)


def _with_probs(loss, td):
    td = td.clone(False)
    loss._write_probs(td)
    return td


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize(
    "mode,team_reward",
    [("prd", False), ("prd_soft", False), ("shared", False), ("greedy", False), ("greedy", True)],
)
@pytest.mark.parametrize("center", [False, True])
def test_objective_uses_the_formula_advantage(batch, mode, team_reward, center):
    """A_i = Σ_j g_ij Â_ij; with ``center_advantage``, less its mean over the batch, per agent."""
    loss = build_loss(mode, team_reward, center_advantage=center)
    td = make_batch(batch, M, OBS, A, ends=ENDS)
    out = loss(td)
    adv, _ = naive_expected(td, team_reward)
    agent_adv = (expected_gate(mode).unsqueeze(-1) * adv).sum(-2)  # [*B, M, 1]
    mean = agent_adv.reshape(-1, M, 1).mean(0)
    assert mean.abs().max() > 1e-3  # the two cases differ
    if center:
        agent_adv = agent_adv - mean
    dist = loss.actor_network.get_dist(td)
    log_prob = dist.log_prob(td["agents", "action"]).unsqueeze(-1)
    torch.testing.assert_close(out["loss_objective"], -(log_prob * agent_adv).mean())
    assert out["relevant_set_size"] == pytest.approx(expected_gate(mode).sum(-1).mean().item())


def test_relevant_set_orientation_through_actor_gradients():
    """A reward that only agent j receives credits exactly the agents i with w_ij > ε."""
    torch.manual_seed(0)
    weight = torch.tensor([[0.90, 0.005, 0.005], [0.095, 0.99, 0.005], [0.005, 0.005, 0.99]])
    # column j=0 attends to agents 0 and 1; row 0 (what agent 0 attends to) is agent 0 only
    for j, expected in [(0, {0, 1}), (1, {1}), (2, {2})]:
        actor_module = PerAgentLogits(M, A)
        critic = stub_critic(weight, A)
        critic.module.values = lambda obs: torch.zeros(*obs.shape[:-1], M, 1)
        loss = PRDLoss.paper(make_actor(actor_module), critic, relevance_threshold=EPS)
        td = make_batch((4, 6), M, OBS, A)
        reward = torch.zeros(4, 6, M, 1)
        reward[..., j, :] = torch.rand(4, 6, 1) + 0.5
        td["next", "agents", "reward"] = reward
        loss(td)["loss_objective"].backward()
        credited = {i for i in range(M) if actor_module.logits.grad[i].abs().sum() > 0}
        assert credited == expected


def test_monte_carlo_advantages_with_lambda_one():
    loss = build_loss("shared")
    loss.make_value_estimator(gamma=GAMMA, lmbda=1.0)
    td = make_batch((6,), M, OBS, A, ends={5: True})
    out = loss.value_estimator(_with_probs(loss, td))
    r = td["next", "agents", "reward"][..., 0]  # [T, M]
    returns = torch.zeros_like(r)
    running = torch.zeros(M)
    for t in reversed(range(6)):
        running = r[t] + GAMMA * running
        returns[t] = running
    value = StubPairwiseCritic.values(td["agents", "observation"])[..., 0]
    torch.testing.assert_close(
        out["agents", "pairwise_advantage"][..., 0], returns.unsqueeze(-2) - value
    )


def test_gradients_reach_only_their_networks(mlp_actor):
    torch.manual_seed(0)
    loss = PRDLoss(mlp_actor(OBS, A), PRDCritic(M, OBS, A, embed_dim=8, hidden_dim=8))
    td = make_batch((2, 5), M, OBS, A, ends={3: False})
    actor_params = set(map(id, loss.actor_network_params.values(True, True)))
    critic_params = set(map(id, loss.critic_network_params.values(True, True)))
    for name, owner in [
        ("loss_critic", critic_params), ("loss_objective", actor_params),
        ("loss_entropy", actor_params),
    ]:
        loss.zero_grad()
        loss(td)[name].backward()
        with_grad = {
            id(p) for p in loss.parameters() if p.grad is not None and p.grad.abs().sum() > 0
        }
        assert with_grad and with_grad <= owner, name


def test_loss_is_a_loss_module_and_does_not_mutate_input(mlp_actor):
    loss = PRDLoss(mlp_actor(OBS, A), PRDCritic(M, OBS, A, embed_dim=8))
    assert isinstance(loss, LossModule)
    td = make_batch((2, 5), M, OBS, A)
    before = {k: v.clone() for k, v in td.items(True, True)}
    out = loss(td)
    assert set(td.keys(True, True)) == set(before)
    for k, v in before.items():
        assert torch.equal(td[k], v), k
    assert set(out.keys()) == set(loss.out_keys)
    assert all(v.shape == () for v in out.values())


def test_set_keys_and_group_renames(mlp_actor):
    group = "team"
    loss = PRDLoss(
        mlp_actor(OBS, A, group=group),
        PRDCritic(M, OBS, A, embed_dim=8, group=group),
        group=group,
    )
    loss.set_keys(reward=(group, "individual_reward"))
    td = make_batch((2, 5), M, OBS, A, group=group)
    td["next", group].rename_key_("reward", "individual_reward")
    out = loss(td)
    assert torch.isfinite(out["loss_objective"])
    with pytest.raises(KeyError, match="individual_reward"):
        loss(make_batch((2, 5), M, OBS, A, group=group))


def test_ppo_clip_matches_plain_gradient_at_ratio_one_and_clips_away():
    loss = build_loss("shared", clip_epsilon=0.2)
    plain = build_loss("shared")
    plain.load_state_dict(loss.state_dict())
    td = make_batch((2, 5), M, OBS, A)
    td["agents", "action_log_prob"] = (
        plain.actor_network.get_dist(td).log_prob(td["agents", "action"]).detach()
    )
    grads = []
    for module in (loss, plain):
        out = module(td)
        out["loss_objective"].backward()
        grads.append(module.actor_network.module[0].module.logits.grad.clone())
    # d(ratio·A)/dθ = d(log π·A)/dθ at ratio 1
    torch.testing.assert_close(grads[0], grads[1])
    assert out["loss_objective"] != 0 and loss(td)["clip_fraction"] == 0
    td["agents", "action_log_prob"] = td["agents", "action_log_prob"] - 5.0  # ratio e^5
    assert loss(td)["clip_fraction"] == 1


def test_bad_options_and_inputs(mlp_actor):
    actor, critic = mlp_actor(OBS, A), PRDCritic(M, OBS, A, embed_dim=8)
    with pytest.raises(ValueError, match="mode must be one of"):
        PRDLoss(actor, critic, mode="prd_hard")
    with pytest.raises(ValueError, match="relevance_threshold must be >= 0"):
        PRDLoss(actor, critic, relevance_threshold=-0.1)
    with pytest.raises(TypeError, match="make_value_estimator"):
        PRDLoss(actor, critic, gamma=0.9)
    loss = PRDLoss(actor, critic)
    with pytest.raises(ValueError, match="critic was built for n_agents=3"):
        loss(make_batch((2, 5), 4, OBS, A))
    td = make_batch((2, 5), M, OBS, A)
    del td["next", "agents", "reward"]
    with pytest.raises(KeyError, match="'agents', 'reward'"):
        loss(td)


def test_relevance_threshold_is_schedulable_and_schedule_round_trips():
    loss = build_loss()
    loss.relevance_threshold = 0.5
    assert loss.relevance_threshold.item() == 0.5
    schedule = LinearSchedule(loss, start=0.0, end=0.01, num_steps=100)
    assert loss.relevance_threshold.item() == 0.0
    values = [schedule.step(25) for _ in range(5)]
    assert values == pytest.approx([0.0025, 0.005, 0.0075, 0.01, 0.01])
    assert loss.relevance_threshold.item() == pytest.approx(0.01)
    state = schedule.state_dict()
    fresh = LinearSchedule(build_loss(), start=0.0, end=0.01, num_steps=100)
    fresh.load_state_dict(state)
    assert fresh.value == schedule.value and fresh.loss.relevance_threshold.item() == pytest.approx(
        0.01
    )
    with pytest.raises(ValueError, match="num_steps=100"):
        LinearSchedule(build_loss(), num_steps=50).load_state_dict(state)
    with pytest.raises(ValueError, match="no schedulable buffer"):
        LinearSchedule(loss, "clip_epsilon")


def test_threshold_changes_the_relevant_set():
    loss = build_loss(relative_threshold=0.0)  # the paper's rule: w_ij > ε alone
    td = make_batch((2, 5), M, OBS, A)
    loss.relevance_threshold = 0.0
    assert loss(td)["relevant_set_size"] == M  # ε = 0 is Shared-AC
    loss.relevance_threshold = 0.45
    assert torch.equal(loss.relevant_set(td)[0, 0], W > 0.45)
    assert torch.equal(loss.relevant_set(td, threshold=0.1)[1, 3], W > 0.1)


def test_precomputed_advantage_is_reused_by_forward():
    loss = build_loss("shared")
    td = make_batch((2, 5), M, OBS, A)
    with_adv = loss.compute_advantage(td)
    assert ("agents", "pairwise_advantage") not in td.keys(True, True)
    expected = loss(td)["loss_objective"]
    scaled = with_adv.clone(False)
    scaled["agents", "pairwise_advantage"] = 2 * with_adv["agents", "pairwise_advantage"]
    torch.testing.assert_close(loss(with_adv)["loss_objective"], expected)
    torch.testing.assert_close(loss(scaled)["loss_objective"], 2 * expected)


@pytest.mark.parametrize("batch", BATCHES)
def test_shifted_bootstrap_equals_a_full_next_state_pass(batch, mlp_actor):
    """V(s_{t+1}) read from row t+1 (plus the critic at episode ends) = the critic on every next step."""
    torch.manual_seed(0)
    loss = PRDLoss(mlp_actor(OBS, A), PRDCritic(M, OBS, A, embed_dim=8, hidden_dim=8))
    td = _with_probs(loss, make_batch(batch, M, OBS, A, ends=ENDS))
    estimator, done = loss.value_estimator, td["next", "done"]
    time_dim = td.ndim - 1
    value = estimator._critic(td.clone(False), None)["agents", "pairwise_value"]
    bounds = estimator.return_bounds(estimator.stream_rewards(td))
    tight = (bounds[0] * 1e-3, bounds[1] * 1e-3)  # clips most of the bootstrap values
    for clip in (None, bounds, tight):
        shifted = estimator._next_value(td, value, done, time_dim, None, clip)
        full = estimator._next_value_all(td, done, time_dim, None, clip)
        torch.testing.assert_close(shifted, full)


@pytest.mark.parametrize("hidden_dim", [None, 8])
@pytest.mark.parametrize("batch", BATCHES)
def test_critic_only_step_equals_the_joint_steps_critic_loss_and_gradient(
    batch, hidden_dim, mlp_actor
):
    """The critic-only step's one critic call on the steps and the bootstrap states (truncations,
    the batch's edge) gives the joint step's TD(λ) targets, critic loss and critic gradient."""
    torch.manual_seed(0)
    critic = PRDCritic(M, OBS, A, embed_dim=8, hidden_dim=hidden_dim)
    loss = PRDLoss(mlp_actor(OBS, A), critic)
    loss.make_value_estimator(gamma=GAMMA, lmbda=LMBDA, critic_lmbda=CRITIC_LMBDA)
    td = make_batch(batch, M, OBS, A, ends=ENDS)
    results = []
    for terms_of in (loss, lambda data: loss.critic_loss(loss.with_policy_inputs(data))):
        loss.zero_grad()
        terms = terms_of(td)
        terms["loss_critic"].backward()
        grads = [p.grad.clone() for p in loss.critic_network_params.values(True, True)]
        results.append((terms["loss_critic"].detach(), terms["explained_variance"], grads))
    (joint, joint_ev, joint_grads), (alone, alone_ev, alone_grads) = results
    torch.testing.assert_close(alone, joint)
    torch.testing.assert_close(alone_ev, joint_ev)
    for a, b in zip(alone_grads, joint_grads, strict=True):
        torch.testing.assert_close(a, b)
    data = loss.with_policy_inputs(td)
    loss._values_and_targets(data)
    reference = loss.compute_advantage(td)
    torch.testing.assert_close(
        data["agents", "pairwise_value_target"], reference["agents", "pairwise_value_target"]
    )
    assert ("agents", "pairwise_advantage") not in data.keys(True)  # no GAE in it


@pytest.mark.parametrize("batch", BATCHES)
def test_next_policy_read_from_next_row_equals_the_actor_on_next_observations(batch, mlp_actor):
    loss = PRDLoss(mlp_actor(OBS, A), PRDCritic(M, OBS, A, embed_dim=8))
    td = make_batch(batch, M, OBS, A, ends=ENDS)
    written = _with_probs(loss, td)["next", "agents", "probs"]
    expected = loss.actor_network.get_dist(td["next"]).probs
    torch.testing.assert_close(written, expected)


def test_value_out_of_range_counts_values_outside_each_streams_targets():
    g = torch.Generator().manual_seed(0)
    target = torch.randn(4, 6, 3, 3, 1, generator=g)  # [B, T, M(i), M(j), 1]
    target[..., 2, :] = -1.0  # stream 2 is constant: a zero-width range, widened by the margin
    inside = target.clone()
    assert PRDLoss.value_out_of_range(inside, target) == 0
    diverged = inside.clone()
    diverged[0, 0, :, 1] = 1e3  # 3 of the 4 * 6 * 3 * 3 values
    diverged[1, 0, 0, 2] = -1.01  # within the margin of the constant stream
    assert PRDLoss.value_out_of_range(diverged, target) == pytest.approx(3 / (4 * 6 * 9))
    # a value inside another stream's range but outside its own is out of range
    swapped = inside.clone()
    swapped[0, 0, 0, 2] = target[..., 0, :].max()
    assert PRDLoss.value_out_of_range(swapped, target) > 0
