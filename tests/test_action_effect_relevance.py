"""ActionEffectRelevance: a pairwise network fitted to Â_ij against agent i's centred action,
its predictions tested on the next batch."""
from __future__ import annotations

import pytest
import torch
from conftest import make_actor, make_batch, PerAgentLogits
from tensordict import TensorDict
from test_action_test_relevance import A, SUPPLY, toy_batch

from torchrl_prd import ActionEffectRelevance, ActorCriticUpdater, PRDCritic, PRDLoss
from torchrl_prd.objectives.relevance import attention_recovery, relevant_pairs

M, OBS = SUPPLY.shape[0], 2


def as_td(observation, action, probs, advantage):
    return TensorDict(
        {("agents", "observation"): observation, ("agents", "action"): action,
         ("agents", "probs"): probs, ("agents", "pairwise_advantage"): advantage},
        batch_size=observation.shape[:2],
    )


def randomised(estimator):
    """The estimator with every parameter and statistic random (F = 0 at construction)."""
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for parameter in estimator.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=g))
        estimator.observation_mean.copy_(torch.randn(OBS, generator=g))
        estimator.observation_var.copy_(torch.rand(OBS, generator=g) + 0.5)
    return estimator


def test_the_effect_and_the_fit_loss_match_a_naive_loop():
    estimator = randomised(ActionEffectRelevance(M, OBS, A, hidden=5))
    observation, action, probs, advantage = toy_batch(2, 3, generator=torch.Generator())
    frames = observation.flatten(0, 1)
    centred = (torch.nn.functional.one_hot(action, A).float() - probs).flatten(0, 1)
    target = advantage[..., 0].flatten(0, 1)
    std = estimator.observation_var.sqrt()
    effect = torch.zeros(len(frames), M, M, A)
    loss = 0.0
    for n in range(len(frames)):
        for i in range(M):
            for j in range(M):
                o_i = (frames[n, i] - estimator.observation_mean) / std
                o_j = (frames[n, j] - estimator.observation_mean) / std
                pair = (estimator.source(o_i) + estimator.source_id[i]
                        + estimator.target(o_j) + estimator.target_id[j])
                effect[n, i, j] = estimator.head(torch.relu(pair))
                predicted = (centred[n, i] * effect[n, i, j]).sum()
                loss = loss + (predicted - target[n, i, j]) ** 2
    torch.testing.assert_close(estimator.effect(frames), effect)
    torch.testing.assert_close(
        estimator.fit_loss(frames, centred, target), loss / (len(frames) * M * M)
    )


def test_the_evidence_matches_a_naive_loop():
    """After a first (fitting) batch, each batch adds u_ij = Σ_t c_i·F_ij(s_t) / ρ_ij · Â_ij,t
    per trajectory, with the network as the batches before left it; z = √n_eff mean / std."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(8)
    estimator = ActionEffectRelevance(M, OBS, A, smoothing=0.7, fit_steps=2)
    estimator(as_td(*toy_batch(6, 4, generator=g)))  # the first batch only fits
    assert estimator.count.sum() == 0 and torch.isnan(estimator.statistic()).all()
    sums, sums_sq, count, count_sq = torch.zeros(M, M), torch.zeros(M, M), 0.0, 0.0
    for _ in range(3):
        observation, action, probs, advantage = toy_batch(6, 4, generator=g)
        std = (estimator.observation_var.clamp_min(1e-8)).sqrt()
        mean = estimator.observation_mean.clone()
        prediction = torch.zeros(6, 4, M, M)
        for e in range(6):
            for t in range(4):
                for i in range(M):
                    for j in range(M):
                        o_i = (observation[e, t, i] - mean) / std
                        o_j = (observation[e, t, j] - mean) / std
                        with torch.no_grad():
                            pair = (estimator.source(o_i) + estimator.source_id[i]
                                    + estimator.target(o_j) + estimator.target_id[j])
                            effect = estimator.head(torch.relu(pair))
                        c = torch.nn.functional.one_hot(action[e, t, i], A).float() - probs[e, t, i]
                        prediction[e, t, i, j] = (c * effect).sum()
        rho = prediction.pow(2).mean((0, 1)).sqrt()
        u = (prediction / rho * advantage[..., 0]).sum(1)  # [trajectories, M, M]
        sums, sums_sq = 0.7 * sums + u.sum(0), 0.7 * sums_sq + u.pow(2).sum(0)
        count, count_sq = 0.7 * count + 6, 0.49 * count_sq + 6
        estimator(as_td(observation, action, probs, advantage))
    n_eff = count**2 / count_sq
    mean_u = sums / count
    var = (sums_sq / count - mean_u**2) * n_eff / (n_eff - 1)
    torch.testing.assert_close(estimator.statistic(), n_eff**0.5 * mean_u / var.sqrt(),
                               rtol=1e-4, atol=1e-4)


def test_it_finds_the_supplier_and_not_the_reverse():
    """Asymmetric: agent 0's action moves stream 1, agent 1's does not move stream 0; every
    supply edge is significant and no other pair is, whether the effect's sign is fixed or
    depends on the state (3 seeds each)."""
    for sign_by_observation in (False, True):
        for seed in range(3):
            torch.manual_seed(seed)
            g = torch.Generator().manual_seed(seed + 10)
            estimator = ActionEffectRelevance(M, OBS, A)
            for _ in range(10):
                estimator(as_td(*toy_batch(generator=g, effect=1.0,
                                           sign_by_observation=sign_by_observation)))
            significance = estimator.significance()
            assert (significance[SUPPLY] > 0.9).all(), significance
            assert (significance[~SUPPLY] > 0.5).sum() <= 1, significance  # 5 % family-wise
            assert significance[0, 1] > 0.9 > 0.5 > significance[1, 0]
            assert relevant_pairs(estimator.relevance(), 0.01, 0.2)[SUPPLY].all()


def test_without_influence_few_pairs_pass():
    """No action pays anything: over 10 toy runs of 9 pairs, the Bonferroni level (5 %
    family-wise) keeps the runs with a significant pair rare."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(3)
    runs_with_a_false_pair = 0
    for _ in range(10):
        estimator = ActionEffectRelevance(M, OBS, A, fit_steps=4)
        for _ in range(4):
            estimator(as_td(*toy_batch(generator=g, effect=0.0)))
        runs_with_a_false_pair += int((estimator.significance() > 0.5).any())
    assert runs_with_a_false_pair <= 2


def test_before_any_batch_every_pair_is_relevant_and_reading_does_not_fit():
    estimator = ActionEffectRelevance(M, OBS, A)
    assert torch.equal(estimator.relevance(), torch.ones(M, M))
    td = as_td(*toy_batch(4, 5, generator=torch.Generator().manual_seed(0)))
    before = {k: v.clone() for k, v in estimator.state_dict().items() if k != "_extra_state"}
    with estimator.frozen():
        relevance = estimator(td.select(("agents", "observation"))).get(("agents", "relevance"))
    assert torch.equal(relevance, torch.ones(4, 5, M, M))
    after = estimator.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    out = estimator(td).get(("agents", "relevance"))
    assert torch.equal(out, torch.ones(4, 5, M, M))  # the batch is gated before the fit
    assert estimator.count.sum() == 0 and estimator.batches == 1  # the first batch only fits
    assert not torch.equal(estimator.head.weight, torch.zeros_like(estimator.head.weight))


def test_a_near_deterministic_agent_keeps_its_rows():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(4)
    estimator = ActionEffectRelevance(M, OBS, A, min_action_variance=0.05)
    for _ in range(3):
        estimator(as_td(*toy_batch(generator=g, effect=1.0)))
    before = estimator.statistic().clone()
    observation, action, probs, advantage = toy_batch(generator=g, effect=0.0)
    probs = probs.clone()
    probs[..., 0, :] = torch.nn.functional.one_hot(action[..., 0], A).float()  # agent 0 decided
    estimator(as_td(observation, action, probs, advantage))
    after = estimator.statistic()
    torch.testing.assert_close(after[0], before[0])  # frozen: its evidence is kept
    assert not torch.allclose(after[1:], before[1:])
    assert estimator.count[0] < estimator.count[1] == estimator.count[2]


def test_continuous_actions_find_the_supplier():
    """a_i − E[a_i] for a D-dim action: agent i's first action dim pays the streams it
    supplies."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(9)
    estimator = ActionEffectRelevance(M, OBS, 2, continuous_actions=True)
    for _ in range(10):
        observation = torch.randn(32, 10, M, OBS, generator=g)
        action = torch.randn(32, 10, M, 2, generator=g)
        stream = (action[..., :1] * SUPPLY.float()).sum(-2) + torch.randn(32, 10, M, generator=g)
        advantage = stream.unsqueeze(-2).expand(32, 10, M, M).unsqueeze(-1)
        estimator(as_td(observation, action, torch.zeros_like(action), advantage))
    significance = estimator.significance()
    assert (significance[SUPPLY] > 0.9).all() and (significance[~SUPPLY] < 0.5).all()


def test_the_fit_resumes_exactly_from_a_checkpoint():
    """The optimiser's moments and the held significance travel in the state dict: a
    restored estimator fits and holds on the next batch as the original does."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(5)
    estimator = ActionEffectRelevance(M, OBS, A, hold=1.0)
    estimator(as_td(*toy_batch(generator=g)))
    restored = ActionEffectRelevance(M, OBS, A, hold=1.0)
    restored.load_state_dict(estimator.state_dict())
    batch = as_td(*toy_batch(generator=g))
    torch.manual_seed(1)
    estimator(batch.clone())
    torch.manual_seed(1)
    restored(batch.clone())
    torch.testing.assert_close(restored.statistic(), estimator.statistic())
    torch.testing.assert_close(restored.relevance(), estimator.relevance())  # and what it held
    torch.testing.assert_close(restored.head.weight, estimator.head.weight)


def test_data_parallel_ranks_with_the_same_data_fit_as_one_process():
    """Two ranks holding identical shares: statistics and gradients summed over them and
    divided by their number give the single process's fit, and evidence from twice the
    trajectories, z × √2 (up to the unbiased variance's 2n − 1 against n − 1)."""
    g = torch.Generator().manual_seed(6)
    batches = [as_td(*toy_batch(generator=g)) for _ in range(3)]
    fits = []
    for ranks in (None, lambda tensor: 2 * tensor):
        torch.manual_seed(0)
        estimator = ActionEffectRelevance(M, OBS, A)
        estimator.sum_over_ranks = ranks
        for batch in batches:
            estimator(batch.clone())
        fits.append(estimator)
    torch.testing.assert_close(fits[1].statistic(), 2**0.5 * fits[0].statistic(), rtol=3e-2,
                               atol=1e-2)
    torch.testing.assert_close(fits[1].head.weight, fits[0].head.weight)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"hidden": 0}, "hidden"),
        ({"fit_steps": 0}, "fit_steps"),
        ({"minibatch_pairs": 1.5}, "minibatch_pairs"),
        ({"lr": 0.0}, "lr"),
        ({"weight_decay": -1.0}, "weight_decay"),
        ({"smoothing": 1.0}, "smoothing"),
        ({"min_action_variance": -1.0}, "min_action_variance"),
        ({"alpha": 0.0}, "alpha"),
    ],
)
def test_bad_options_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ActionEffectRelevance(M, OBS, A, **kwargs)


def test_bad_inputs_are_named():
    estimator = ActionEffectRelevance(M, OBS, A)
    observation, action, probs, advantage = toy_batch(4, 5)
    with pytest.raises(ValueError, match="pairwise advantage"):
        estimator.update(observation, action, probs, advantage[..., 0, :])
    with pytest.raises(ValueError, match=r"observation.*\[\*B, 3, 2\]"):
        estimator.effect(observation[..., :1])


def test_in_the_loss_only_its_own_parameters_learn_once_per_batch():
    """The joint step fits it once; its fit leaves no gradient on the actor or the critic, the
    critic's and actor's steps leave none on it; reading the loss's relevance does not fit."""
    torch.manual_seed(0)
    obs_dim = 4
    estimator = ActionEffectRelevance(M, obs_dim, A, fit_steps=2)
    loss = PRDLoss(make_actor(PerAgentLogits(M, A)), PRDCritic(M, obs_dim, A, embed_dim=8),
                   relevance_estimator=estimator)
    loss.make_value_estimator(gamma=0.9, lmbda=0.9)
    td = make_batch((4, 6), M, obs_dim, A)
    loss.compute_advantage(td)
    networks = list(loss.actor_network_params.values(True, True)) + list(
        loss.critic_network_params.values(True, True)
    )
    assert all(p.grad is None for p in networks)
    assert estimator.batches == 1 and estimator.count.eq(0).all()  # fitted, not yet tested
    head = estimator.head.weight.detach().clone()
    ActorCriticUpdater(loss, critic_minibatch_episodes=1)(td)
    assert estimator.batches == 2  # once for the batch, not per critic step
    assert torch.equal(estimator.count, torch.full((M,), 4.0))  # tested on 4 trajectories
    assert not torch.equal(estimator.head.weight, head)
    fitted = estimator.head.weight.detach().clone()
    relevance = loss.relevance(td)
    torch.testing.assert_close(relevance, estimator.relevance().expand(4, 6, M, M))
    assert torch.equal(estimator.head.weight, fitted) and estimator.batches == 2
