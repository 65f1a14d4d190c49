"""Continuous actions in PRD: the critic's policy input E_π[a_i], the loss's scores, the actor.

The discrete path is covered (unchanged) by test_prd_critic.py and test_prd_loss.py; here the
same properties are checked for continuous policies: V_ij independent of a_i, the naive
materialised form, log-probs summed over the action dims, entropies, and clear errors where
an action space does not fit (COMA, mismatched critic).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import make_actor, make_batch, PerAgentLogits, stub_critic
from tensordict.nn import TensorDictModule
from torch import distributions as D
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

from torchrl_prd import COMACritic, COMAIndivCritic, COMAIndivLoss, COMALoss
from torchrl_prd import make_prd_actor, PRDCritic, PRDLoss
from torchrl_prd.objectives import (
    action_space_of,
    CategoricalActions,
    ContinuousActions,
    expected_action,
)

M, OBS, ACT = 3, 4, 2
BATCH = (2, 6)
ENDS = {2: True, 4: False}  # terminated at t=2, truncated at t=4


class PerAgentGaussian(nn.Module):
    """Free ``loc`` and ``scale`` per agent and action dim: agent i's gradient lands in row i."""

    def __init__(self, n_agents: int = M, action_dim: int = ACT):
        super().__init__()
        self.loc = nn.Parameter(torch.randn(n_agents, action_dim) * 0.3)
        self.log_scale = nn.Parameter(torch.randn(n_agents, action_dim) * 0.2 - 0.5)

    def forward(self, observation):
        shape = (*observation.shape[:-1], self.loc.shape[-1])
        return self.loc.expand(shape), self.log_scale.exp().expand(shape)


def gaussian_actor(module=None, distribution_class=TanhNormal, group="agents"):
    params = [(group, "loc"), (group, "scale")]
    return ProbabilisticActor(
        TensorDictModule(module or PerAgentGaussian(), [(group, "observation")], params),
        in_keys=params,
        out_keys=[(group, "action")],
        distribution_class=distribution_class,
        return_log_prob=True,
    )


def continuous_batch(actor, batch=BATCH, seed=0, ends=ENDS):
    """``make_batch``'s rollout with the actor's own continuous actions and log-probs."""
    td = make_batch(batch, M, OBS, 5, ends=ends, seed=seed)
    del td["agents", "action"]
    torch.manual_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # as a collector does
        return actor(td)


def critic_input(batch=(3, 5), seed=0):
    g = torch.Generator().manual_seed(seed)
    td = make_batch(batch, M, OBS, 5, seed=seed)
    td["agents", "action"] = torch.rand(*batch, M, ACT, generator=g) * 2 - 1
    td["agents", "probs"] = torch.rand(*batch, M, ACT, generator=g) * 2 - 1
    return td


# -- the critic ------------------------------------------------------------------------------


def naive_continuous_values(net, obs, action, expected):
    """One attention output per i with a_i replaced by E_π[a_i] (the research code's form)."""
    e = net.state_embed(obs)
    w, w_null = net._attention(e)
    out = torch.empty(*obs.shape[:-2], M, M, 1)
    for i in range(M):
        acts = action.clone()
        acts[..., i, :] = expected[..., i, :]
        u = net.attention_values(net.value_state(e), acts)
        for j in range(M):
            h = (w[..., :, j, None] * u).sum(-2)
            if w_null is not None:
                h = h + w_null[..., 0, j, None] * net.null_value
            out[..., i, j, :] = net.head(h)
    return out


@pytest.mark.parametrize("null_attention", [False, True])
@pytest.mark.parametrize("hidden_dim", [16, None])
def test_continuous_critic_matches_naive_form_and_row_i_ignores_a_i(hidden_dim, null_attention):
    torch.manual_seed(0)
    critic = PRDCritic(M, OBS, ACT, continuous_actions=True, embed_dim=16, hidden_dim=hidden_dim,
                       null_attention=null_attention)
    if null_attention:
        with torch.no_grad():
            critic.module.null_key.normal_()
            critic.module.null_value.normal_()
    td = critic_input()
    out = critic(td.clone())
    value, weight = out["agents", "pairwise_value"], out["agents", "attention_weight"]
    assert value.shape == (3, 5, M, M, 1) and weight.shape == (3, 5, M, M)
    a = td["agents"]
    expected = naive_continuous_values(critic.module, a["observation"], a["action"], a["probs"])
    torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-5)
    for i in range(M):
        perturbed = td.clone()
        perturbed["agents", "action"][..., i, :] = -td["agents", "action"][..., i, :]
        moved = critic(perturbed)["agents", "pairwise_value"]
        torch.testing.assert_close(moved[..., i, :, :], value[..., i, :, :])
        others = [k for k in range(M) if k != i]
        assert (moved[..., others, :, :] - value[..., others, :, :]).abs().max() > 1e-6


def test_continuous_critic_reads_the_expected_action_in_row_i_only():
    torch.manual_seed(1)
    critic = PRDCritic(M, OBS, ACT, continuous_actions=True, embed_dim=8, hidden_dim=8)
    td = critic_input()
    base = critic(td.clone())["agents", "pairwise_value"]
    shifted = td.clone()
    shifted["agents", "probs"][..., 1, :] += 0.5  # agent 1's expected action
    moved = critic(shifted)["agents", "pairwise_value"]
    assert (moved[..., 1, :, :] - base[..., 1, :, :]).abs().max() > 1e-6
    torch.testing.assert_close(moved[..., [0, 2], :, :], base[..., [0, 2], :, :])


def test_continuous_critic_names_bad_actions():
    critic = PRDCritic(M, OBS, ACT, continuous_actions=True)
    assert critic.continuous_actions and not PRDCritic(M, OBS, 5).continuous_actions
    td = critic_input()
    indices = td.clone()
    indices["agents", "action"] = torch.randint(ACT, (3, 5, M))
    with pytest.raises(ValueError, match=r"\('agents', 'action'\): continuous actions must be "
                                         r"float vectors of shape \(3, 5, 3, 2\)"):
        critic(indices)
    wide = td.clone()
    wide["agents"].set("action", torch.zeros(3, 5, M, 3), inplace=False)
    with pytest.raises(ValueError, match="action_dim"):
        critic(wide)
    bad_probs = td.clone()
    bad_probs["agents"].set("probs", torch.zeros(3, 5, M, 5), inplace=False)
    with pytest.raises(ValueError, match=r"'probs'\) must have shape .* \(expected actions"):
        critic(bad_probs)


# -- the policy's expected action and the action spaces -----------------------------------------


def _tanh_normal_mean_by_integral(loc, scale, low, high, points=40001):
    """E[a] of a TanhNormal by a dense rectangle rule over the normal (float64)."""
    z = torch.linspace(-12, 12, points, dtype=torch.float64).view(-1, *[1] * loc.ndim)
    density = torch.exp(-z**2 / 2) / math.sqrt(2 * math.pi) * (z[1] - z[0])
    action = low + (high - low) * (torch.tanh(loc.double() + scale.double() * z) + 1) / 2
    return (action * density).sum(0)


def test_expected_action_of_a_tanh_normal_matches_the_integral():
    torch.manual_seed(0)
    loc, scale = torch.randn(50, ACT) * 2, torch.rand(50, ACT) * 2 + 0.05
    dist = TanhNormal(loc, scale, low=-2.0, high=0.5)
    mean = expected_action(dist)
    reference = _tanh_normal_mean_by_integral(loc, scale, -2.0, 0.5)
    assert mean.shape == (50, ACT)
    torch.testing.assert_close(mean.double(), reference, atol=2e-3, rtol=0)
    # a near-deterministic policy expects its squashed location, and the mean is not tanh(loc)
    sharp = TanhNormal(loc, torch.full_like(loc, 1e-4), low=-2.0, high=0.5)
    torch.testing.assert_close(
        expected_action(sharp), sharp.deterministic_sample, atol=1e-4, rtol=0
    )
    assert (mean - dist.deterministic_sample).abs().max() > 0.05


def test_expected_action_of_distributions_with_a_mean():
    loc, scale = torch.randn(4, ACT), torch.rand(4, ACT) + 0.1
    torch.testing.assert_close(expected_action(D.Normal(loc, scale)), loc)
    torch.testing.assert_close(expected_action(IndependentNormal(loc, scale)), loc)
    simplex = D.TransformedDistribution(D.Normal(loc, scale), [D.StickBreakingTransform()])
    with pytest.raises(TypeError, match="expected action of a TransformedDistribution"):
        expected_action(simplex)


def test_action_space_is_read_once_from_the_actor():
    assert isinstance(action_space_of(make_actor(PerAgentLogits(M, 5))), CategoricalActions)
    for cls in (TanhNormal, D.Normal, IndependentNormal):
        space = action_space_of(gaussian_actor(distribution_class=cls), samples_mc_entropy=3)
        assert isinstance(space, ContinuousActions) and space.samples_mc_entropy == 3
    one_hot = ProbabilisticActor(
        TensorDictModule(PerAgentLogits(M, 5), [("agents", "observation")], [("agents", "logits")]),
        in_keys=[("agents", "logits")], out_keys=[("agents", "action")],
        distribution_class=D.OneHotCategorical,
    )
    assert not action_space_of(one_hot).continuous
    factory = gaussian_actor(distribution_class=lambda loc, scale: D.Normal(loc, scale))
    with pytest.raises(TypeError, match="categorical or continuous.*distribution_class"):
        action_space_of(factory)
    with pytest.raises(ValueError, match="samples_mc_entropy must be an int >= 1"):
        ContinuousActions(samples_mc_entropy=0)


# -- the loss ----------------------------------------------------------------------------------


def zero_value_critic(weight=None):
    """A stub PRD critic with V = 0, so ``Â_ij`` is the discounted reward of stream j."""
    critic = stub_critic(torch.eye(M) if weight is None else weight, 5)
    critic.module.values = lambda obs: torch.zeros(*obs.shape[:-1], M, 1)
    return critic


@pytest.mark.parametrize("distribution_class", [TanhNormal, D.Normal])
def test_objective_scores_actions_summed_over_action_dims(distribution_class):
    torch.manual_seed(0)
    module = PerAgentGaussian()
    actor = gaussian_actor(module, distribution_class)
    loss = PRDLoss(
        actor, zero_value_critic(), mode="shared", entropy_coeff=0.0, center_advantage=False
    )
    loss.make_value_estimator(gamma=0.9, lmbda=0.7)
    td = continuous_batch(actor)
    out = loss(td)
    advantage = loss.compute_advantage(td)["agents", "pairwise_advantage"].sum(-2)  # shared
    loc, scale = module(td["agents", "observation"])
    dist = distribution_class(loc, scale)
    log_prob = dist.log_prob(td["agents", "action"])
    if log_prob.shape[-1] == ACT:  # Normal scores each dim: the agent's is their sum
        log_prob = log_prob.sum(-1)
    torch.testing.assert_close(out["loss_objective"], -(log_prob.unsqueeze(-1) * advantage).mean())
    out["loss_objective"].backward()
    assert module.loc.grad.abs().min() > 0 and module.log_scale.grad.abs().min() > 0


def test_entropy_closed_form_where_it_exists_else_sampled():
    torch.manual_seed(0)
    module = PerAgentGaussian()
    td = continuous_batch(gaussian_actor(module))
    normal = PRDLoss(gaussian_actor(module, D.Normal), zero_value_critic(), entropy_coeff=1.0)
    scale = module.log_scale.exp().detach()
    closed_form = (0.5 * torch.log(2 * math.pi * math.e * scale**2)).sum(-1).mean()
    out = normal(td)
    torch.testing.assert_close(out["entropy"], closed_form)
    torch.testing.assert_close(out["loss_entropy"], -closed_form)
    # TanhNormal: H = H(z) + E[log |da/dz|], here by quadrature, against the sampled estimate
    tanh = PRDLoss(gaussian_actor(module), zero_value_critic(), entropy_coeff=1.0,
                   samples_mc_entropy=4000)
    nodes, weights = (torch.as_tensor(x, dtype=torch.float64)
                      for x in np.polynomial.hermite.hermgauss(64))
    loc, s = module.loc.detach().double(), scale.double()
    z = loc + math.sqrt(2) * s * nodes.view(-1, 1, 1)
    log_jacobian = (weights.view(-1, 1, 1) * torch.log1p(-torch.tanh(z) ** 2)).sum(0) / math.sqrt(
        math.pi
    )
    reference = (0.5 * torch.log(2 * math.pi * math.e * s**2) + log_jacobian).sum(-1).mean()
    estimate = tanh(td)["entropy"]
    assert abs(estimate.item() - reference.item()) < 0.03
    module.zero_grad()
    tanh(td)["loss_entropy"].backward()  # reparameterised: the bonus trains the scale
    assert module.log_scale.grad.abs().min() > 0


def test_loss_writes_the_expected_action_for_the_critic():
    torch.manual_seed(0)
    module = PerAgentGaussian()
    actor = gaussian_actor(module)
    loss = PRDLoss(actor, PRDCritic(M, OBS, ACT, continuous_actions=True, embed_dim=8,
                                    hidden_dim=8))
    td = loss.compute_advantage(continuous_batch(actor))
    loc, scale = module(td["agents", "observation"])
    torch.testing.assert_close(td["agents", "probs"], expected_action(TanhNormal(loc, scale)))
    assert td["next", "agents", "probs"].shape == (*BATCH, M, ACT)
    assert td["agents", "pairwise_advantage"].shape == (*BATCH, M, M, 1)


def test_relevant_set_orientation_through_continuous_actor_gradients():
    """A reward that only agent j receives credits exactly the agents i with w_ij > ε."""
    weight = torch.tensor([[0.90, 0.005, 0.005], [0.095, 0.99, 0.005], [0.005, 0.005, 0.99]])
    for j, expected in [(0, {0, 1}), (1, {1}), (2, {2})]:
        torch.manual_seed(0)
        module = PerAgentGaussian()
        actor = gaussian_actor(module)
        loss = PRDLoss.paper(actor, zero_value_critic(weight), relevance_threshold=0.01)
        td = continuous_batch(actor)
        reward = torch.zeros(*BATCH, M, 1)
        reward[..., j, :] = torch.rand(*BATCH, 1) + 0.5
        td["next", "agents", "reward"] = reward
        loss(td)["loss_objective"].backward()
        credited = {i for i in range(M) if module.loc.grad[i].abs().sum() > 0}
        assert credited == expected


@pytest.mark.parametrize("hidden_dim", [None, 8])
def test_continuous_prd_trains_both_networks(hidden_dim):
    torch.manual_seed(0)
    actor = make_prd_actor(M, OBS, ACT, continuous_actions=True, num_cells=(16,))
    critic = PRDCritic(M, OBS, ACT, continuous_actions=True, embed_dim=8, hidden_dim=hidden_dim)
    loss = PRDLoss(actor, critic)
    td = continuous_batch(actor)
    out = loss(td)
    assert set(out.keys()) == set(loss.out_keys)
    assert all(out[k].isfinite() for k in out.keys())
    (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
    for network in ("actor_network_params", "critic_network_params"):
        grads = [p.grad for name, p in loss.named_parameters() if name.startswith(network)]
        assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0


def test_ppo_clip_with_per_dim_collection_log_probs():
    """A Normal actor stores ``[*B, M, D]`` log-probs; at ratio one nothing is clipped."""
    torch.manual_seed(0)
    actor = gaussian_actor(distribution_class=D.Normal)
    loss = PRDLoss(actor, zero_value_critic(), mode="shared", clip_epsilon=0.2,
                   entropy_coeff=0.0)
    td = continuous_batch(actor)
    assert td["agents", "action_log_prob"].shape == (*BATCH, M, ACT)
    out = loss(td)
    assert out["clip_fraction"] == 0
    advantage = loss.compute_advantage(td)["agents", "pairwise_advantage"].sum(-2)
    torch.testing.assert_close(out["loss_objective"], -advantage.mean())


def test_mismatched_critic_and_coma_are_named():
    continuous, discrete = gaussian_actor(), make_actor(PerAgentLogits(M, 5))
    with pytest.raises(ValueError, match="actor's policy is continuous but the critic was built "
                                         "for categorical actions.*continuous_actions=True"):
        PRDLoss(continuous, PRDCritic(M, OBS, 5))
    with pytest.raises(ValueError, match="categorical but the critic .* continuous"):
        PRDLoss(discrete, PRDCritic(M, OBS, ACT, continuous_actions=True))
    for loss_cls, critic_cls in ((COMALoss, COMACritic), (COMAIndivLoss, COMAIndivCritic)):
        with pytest.raises(TypeError, match=f"{loss_cls.__name__} needs a categorical policy.*"
                                            "TanhNormal.*PRDLoss"):
            loss_cls(continuous, critic_cls(M, OBS, 5))


def test_discrete_loss_names_continuous_actions():
    loss = PRDLoss(make_actor(PerAgentLogits(M, 5)), PRDCritic(M, OBS, 5))
    td = make_batch(BATCH, M, OBS, 5)
    td["agents", "action"] = torch.rand(*BATCH, M, ACT)
    with pytest.raises(ValueError, match=r"continuous actions are not supported here .*"
                                         r"continuous_actions=True"):
        loss(td)


# -- the actor ---------------------------------------------------------------------------------


def test_make_prd_actor_continuous_is_a_bounded_tanh_normal():
    torch.manual_seed(0)
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([0.5, 3.0])
    actor = make_prd_actor(M, OBS, ACT, continuous_actions=True, action_low=low,
                           action_high=high, num_cells=(16,))
    assert action_space_of(actor).continuous
    with set_exploration_type(ExplorationType.RANDOM):
        td = actor(make_batch((64,), M, OBS, 5))
    action = td["agents", "action"]
    assert action.shape == (64, M, ACT) and td["agents", "action_log_prob"].shape == (64, M)
    assert ((action >= low) & (action <= high)).all()
    assert (td["agents", "scale"] > 0).all()
    # one set of parameters serves every agent: equal observations give equal policies
    same = make_batch((2,), M, OBS, 5)
    same["agents", "observation"][:] = same["agents", "observation"][:, :1]
    loc = actor.get_dist_params(same)["agents", "loc"]
    torch.testing.assert_close(loc, loc[:, :1].expand_as(loc))


def test_non_finite_continuous_actions_are_named_before_any_network_runs():
    module = PerAgentGaussian()
    actor = gaussian_actor(module)
    loss = PRDLoss(actor, zero_value_critic())
    td = continuous_batch(actor)
    calls = []
    module.register_forward_hook(lambda *_: calls.append(1))
    loss(td)
    assert calls  # the hook sees the policy run
    calls.clear()
    td["agents", "action"][1, 3, 2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"\('agents', 'action'\) has a non-finite value \(nan\) "
                                         r"at index \(1, 3, 2, 0\)"):
        loss(td)
    assert not calls
