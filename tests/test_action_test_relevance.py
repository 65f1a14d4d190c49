"""ActionTestRelevance: a running z-test of the pairwise advantage on each agent's action."""
from __future__ import annotations

import pytest
import torch
from conftest import make_actor, make_batch, PerAgentLogits

from torchrl_prd import ActorCriticUpdater, PRDCritic, PRDLoss
from torchrl_prd.modules.relevance import ActionTestRelevance
from torchrl_prd.objectives.relevance import relevant_pairs

A = 3
# a supplier -> assembler toy: agent 0's action pays streams 0 and 1, agent 1's stream 1,
# agent 2's stream 2; [i, j]: agent i's action changes stream j
SUPPLY = torch.tensor([[1, 1, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.bool)


def toy_batch(n_traj=32, steps=10, effect=1.0, sign_by_observation=False, generator=None):
    """Uniform random actions; ``Â_ij = effect · Σ_{i influences j} s_i [a_i = 0] + noise``
    with ``s_i`` = ±1 from agent i's observation (or 1), and the advantage's baseline (noise
    and a per-step offset) independent of the actions."""
    g = generator
    M = SUPPLY.shape[0]
    action = torch.randint(A, (n_traj, steps, M), generator=g)
    observation = torch.randn(n_traj, steps, M, 2, generator=g)
    sign = observation[..., 0].sign() if sign_by_observation else torch.ones(n_traj, steps, M)
    pays = (action == 0).float() * sign  # [E, T, M(i)]
    stream = effect * (pays.unsqueeze(-1) * SUPPLY.float()).sum(-2)  # [E, T, M(j)]
    noise = torch.randn(n_traj, steps, M, generator=g) + torch.randn(1, steps, 1, generator=g)
    stream = stream + noise
    advantage = stream.unsqueeze(-2).expand(n_traj, steps, M, M).unsqueeze(-1)
    probs = torch.full((n_traj, steps, M, A), 1.0 / A)
    return observation, action, probs, advantage


def naive_statistic(batches, beta, state_conditioned):
    """The running z-statistic by explicit loops over trajectories, pairs and features."""
    M = SUPPLY.shape[0]
    sums, sums_sq, count, count_sq = {}, {}, 0.0, 0.0
    for observation, action, probs, advantage in batches:
        flat = observation.flatten(0, 1)
        standardised = (observation - flat.mean(0)) / flat.std(0)
        n_traj, steps = action.shape[:2]
        u = {}
        for e in range(n_traj):
            for i in range(M):
                for j in range(M):
                    total = 0.0
                    for t in range(steps):
                        onehot = torch.nn.functional.one_hot(action[e, t, i], A).float()
                        c = (onehot - probs[e, t, i])[:-1]  # the last column is implied
                        x = c
                        if state_conditioned:
                            phi = torch.cat([torch.ones(1), standardised[e, t, i]])
                            x = torch.outer(c, phi).flatten()
                        total = total + x * advantage[e, t, i, j, 0]
                    u[e, i, j] = total
        for i in range(M):
            for j in range(M):
                stack = torch.stack([u[e, i, j] for e in range(n_traj)])
                sums[i, j] = beta * sums.get((i, j), 0.0) + stack.sum(0)
                sums_sq[i, j] = beta * sums_sq.get((i, j), 0.0) + stack.pow(2).sum(0)
        count = beta * count + n_traj
        count_sq = beta**2 * count_sq + n_traj  # Σ w² of the trajectories' weights
    z = torch.zeros(M, M)
    for (i, j), s in sums.items():
        mean = s / count
        effective = count**2 / count_sq
        var = (sums_sq[i, j] / count - mean**2) * effective / (effective - 1)
        chi2, k = (effective * mean**2 / var).sum(), s.numel()
        z[i, j] = ((chi2 / k) ** (1 / 3) - 1 + 2 / (9 * k)) / (2 / (9 * k)) ** 0.5
    return z


@pytest.mark.parametrize("state_conditioned", [False, True])
def test_the_statistic_matches_a_naive_loop(state_conditioned):
    g = torch.Generator().manual_seed(0)
    batches = [toy_batch(6, 4, generator=g) for _ in range(3)]
    estimator = ActionTestRelevance(3, state_conditioned=state_conditioned, smoothing=0.7)
    for batch in batches:
        estimator.update(*batch)
    expected = naive_statistic(batches, 0.7, state_conditioned)
    torch.testing.assert_close(estimator.statistic(), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("state_conditioned", [False, True])
def test_it_finds_the_supplier_and_not_the_reverse(state_conditioned):
    """Asymmetric: agent 0's action moves stream 1, agent 1's does not move stream 0."""
    g = torch.Generator().manual_seed(1)
    estimator = ActionTestRelevance(3, state_conditioned=state_conditioned)
    for _ in range(5):
        estimator.update(*toy_batch(generator=g, effect=1.0))
    relevance = estimator.significance()
    assert (relevance[SUPPLY] > 0.9).all(), relevance
    assert relevance[1, 0] < 0.5, relevance  # the reverse of the supply edge
    assert (relevance[~SUPPLY] > 0.5).sum() <= 1, relevance  # the level is family-wise 5 %


def test_state_conditioning_finds_an_effect_whose_sign_depends_on_the_state():
    """a_i = 0 helps stream j in half the states and hurts it in the other half: the mean
    policy-gradient term is zero, the state-conditioned test still finds every pair."""
    g = torch.Generator().manual_seed(2)
    marginal = ActionTestRelevance(3, state_conditioned=False)
    conditioned = ActionTestRelevance(3, state_conditioned=True)
    for _ in range(5):
        batch = toy_batch(generator=g, effect=1.0, sign_by_observation=True)
        marginal.update(*batch)
        conditioned.update(*batch)
    conditioned, marginal = conditioned.significance(), marginal.significance()
    assert (conditioned[SUPPLY] > 0.9).all(), conditioned
    assert (conditioned[~SUPPLY] > 0.5).sum() <= 1, conditioned
    assert (marginal[SUPPLY] > 0.5).sum() <= 1, marginal


@pytest.mark.parametrize("state_conditioned", [False, True])
def test_without_influence_few_pairs_pass(state_conditioned):
    """No action pays anything, and one observation dim is constant (like an agent's id): over
    20 toy runs of 9 pairs, the Bonferroni level (5 % family-wise) keeps the share of runs with
    a false pair small."""
    g = torch.Generator().manual_seed(5)
    runs_with_a_false_pair = 0
    for _ in range(20):
        estimator = ActionTestRelevance(3, state_conditioned=state_conditioned)
        for _ in range(3):
            observation, action, probs, advantage = toy_batch(generator=g, effect=0.0)
            observation = torch.cat([observation, torch.full_like(observation[..., :1], 0.7)], -1)
            estimator.update(observation, action, probs, advantage)
        runs_with_a_false_pair += int((estimator.significance() > 0.5).any())
    assert runs_with_a_false_pair <= 3


def test_an_agent_frozen_from_its_first_batch_has_no_evidence_and_breaks_nothing():
    g = torch.Generator().manual_seed(6)
    estimator = ActionTestRelevance(3)
    observation, action, probs, advantage = toy_batch(generator=g, effect=1.0)
    probs = probs.clone()
    probs[..., 1, :] = torch.nn.functional.one_hot(action[..., 1], A).float()  # decided
    estimator.update(observation, action, probs, advantage)
    assert estimator.count[1] == 0 and estimator.count[0] > 0
    assert torch.isneginf(estimator.statistic()[1]).all()
    relevance = estimator.relevance()
    assert torch.isfinite(relevance).all() and (relevance[1] >= 0).all()


def test_a_stream_without_an_established_influencer_keeps_every_agent():
    """Relevance s_ij + 1 − max_k s_kj: streams 0 and 2 have an influencer (agents 0 and 2),
    stream 1 none yet, so every agent keeps stream 1 (Shared-AC's credit) and PRD's relative
    rule reads the significance in the other two (the fallback by stream alone: agent 1,
    established nowhere, would keep every stream with ``agent_fallback``)."""
    estimator = ActionTestRelevance(3, agent_fallback=False)
    significance = torch.tensor([[0.99, 0.05, 0.02], [0.30, 0.10, 0.01], [0.01, 0.02, 0.98]])
    estimator.significance = lambda: significance  # as if measured
    estimator.count.fill_(1.0)
    estimator.movable.fill_(True)  # every stream varied
    relevance = estimator.relevance()
    torch.testing.assert_close(relevance[:, 1], significance[:, 1] + 0.90)
    torch.testing.assert_close(relevance[:, 0], significance[:, 0] + 0.01)
    kept = relevant_pairs(relevance, 0.01, 0.2)
    assert torch.equal(kept, torch.tensor([[True, True, False], [True, True, False],
                                           [False, True, True]]))


def test_a_stream_whose_reward_never_varied_is_relevant_to_no_agent():
    """Factory's suppliers pay a constant cost: no action moved that stream, so its column is
    0 (not every agent's, the fallback), until a batch in which it varies; ``None`` rewards
    (an update that does not know them) take every stream to vary."""
    g = torch.Generator().manual_seed(3)
    estimator = ActionTestRelevance(3)
    observation, action, probs, advantage = toy_batch(generator=g, effect=1.0)
    reward = torch.randn(*action.shape, 1, generator=g)
    reward[..., 1, :] = -0.01  # stream 1 constant
    estimator.update(observation, action, probs, advantage, reward)
    relevance = estimator.relevance()
    assert torch.equal(estimator.movable, torch.tensor([True, False, True]))
    assert (relevance[:, 1] == 0).all() and (relevance[:, [0, 2]].amax(0) > 0.9).all()
    assert not relevant_pairs(relevance, 0.0, 0.2)[:, 1].any()  # kept by no agent, even at ε=0
    # a later batch where stream 1 varies brings it back; one where stream 0 is constant
    # does not drop stream 0, which has varied before
    reward = torch.randn(*action.shape, 1, generator=g)
    reward[..., 0, :] = 0.0
    estimator.update(observation, action, probs, advantage, reward)
    assert estimator.movable.all()
    fresh = ActionTestRelevance(3)
    fresh.update(observation, action, probs, advantage)  # no rewards: every stream varies
    assert fresh.movable.all()
    restored = ActionTestRelevance(3)
    restored.load_state_dict(estimator.state_dict())
    assert torch.equal(restored.movable, estimator.movable)
    with pytest.raises(ValueError, match=r"must be the rewards \[\*B, 3, 1\]"):
        estimator.update(observation, action, probs, advantage, reward[..., 0])


def test_agent_fallback_keeps_every_varying_stream_for_an_agent_with_no_established_influence():
    """Factory's early batches: the assembler (agent 2) is established on its own stream,
    its suppliers (0, 1) on none yet, and stream 1 is a constant cost. By stream alone the
    suppliers lose the assembler's stream; with agent_fallback they keep every stream that
    varies (a spurious significance on the constant stream does not count as established),
    while the assembler's row stays its own."""
    significance = torch.tensor([[0.05, 0.99, 0.10], [0.02, 0.01, 0.05], [0.01, 0.01, 0.99]])
    movable = torch.tensor([True, False, True])
    kept = {}
    for fallback in (False, True):
        estimator = ActionTestRelevance(3, agent_fallback=fallback, hold=0.0)
        estimator.significance = lambda: significance  # as if measured
        estimator.count.fill_(1.0)
        estimator.movable.copy_(movable)
        relevance = estimator.relevance()
        varying = significance * movable
        expected = varying + 1 - varying.amax(-2, keepdim=True)
        if fallback:
            expected = expected.maximum(1 - varying.amax(-1, keepdim=True))
        torch.testing.assert_close(relevance, expected * movable)
        kept[fallback] = relevant_pairs(relevance, 0.01, 0.2)
    assert kept[False][:, 2].tolist() == [False, False, True]  # suppliers cut from the bonus
    assert kept[True][:2].tolist() == [[True, False, True]] * 2  # every stream that varies
    # the assembler's row is unchanged: stream 0, which nobody is established on, by stream
    assert kept[True][2].tolist() == kept[False][2].tolist() == [True, False, True]


def test_the_width_sets_how_far_below_the_critical_value_a_pair_is_kept():
    """s_ij = σ((z_ij − z*) / width): next to an established influencer (z* + 4), a pair at
    z* − 1 passes ρ = 0.2 (z ≥ z* − 1.39 width) at width 1 and not at 0.5 (the default); one
    at z* − 0.5 passes both."""
    z_star = ActionTestRelevance(3).critical_z
    statistic = torch.full((3, 3), -10.0)
    statistic[0, 0], statistic[1, 0], statistic[2, 0] = z_star + 4, z_star - 1, z_star - 0.5
    kept = {}
    for width in (1.0, 0.5):
        estimator = ActionTestRelevance(3, width=width, hold=0.0, agent_fallback=False)
        estimator.statistic = lambda: statistic  # as if measured
        estimator.count.fill_(1.0)
        estimator.movable.fill_(True)  # every stream varied
        expected = torch.sigmoid((statistic - z_star) / width)
        torch.testing.assert_close(estimator.significance(), expected)
        kept[width] = relevant_pairs(estimator.relevance(), 0.01, 0.2)[:, 0]
    assert ActionTestRelevance(3).width == 0.5
    assert kept[1.0].tolist() == [True, True, True]
    assert kept[0.5].tolist() == [True, False, True]


def test_hold_keeps_an_established_influence_after_its_evidence_fades():
    """The supply edges are found, then the actions stop mattering (an exploration that has
    shrunk): without hold the significance fades and every stream falls back to every agent;
    hold = 1 keeps the edges found (a null pair that crosses the critical value in one of the
    60 looks is held too: at most one here); a hold below 1 lets them go, later."""
    g = torch.Generator().manual_seed(7)
    strong = [toy_batch(generator=g, effect=1.0) for _ in range(5)]
    faded = [toy_batch(generator=g, effect=0.0) for _ in range(60)]
    estimators = {hold: ActionTestRelevance(3, hold=hold) for hold in (0.0, 0.9, 1.0)}

    def kept(estimator):  # PRD's rule on the relevance
        return relevant_pairs(estimator.relevance(), 0.01, 0.5)

    for hold, estimator in estimators.items():
        for batch in strong:
            estimator.update(*batch)
        assert torch.equal(kept(estimator), SUPPLY), hold
        for batch in faded:
            estimator.update(*batch)
    now = estimators[0.0]
    assert (now.significance()[SUPPLY] < 0.5).all()  # the evidence has faded
    assert kept(now).all()  # back to Shared-AC's credit
    held = kept(estimators[1.0])
    assert held[SUPPLY].all() and held[~SUPPLY].sum() <= 1, held
    assert kept(estimators[0.9]).all()  # 0.9^60: let go
    restored = ActionTestRelevance(3, hold=1.0)
    restored.load_state_dict(estimators[1.0].state_dict())
    torch.testing.assert_close(restored.relevance(), estimators[1.0].relevance())


def test_a_near_deterministic_agent_keeps_its_rows():
    g = torch.Generator().manual_seed(3)
    estimator = ActionTestRelevance(3, min_action_variance=0.05)
    for _ in range(3):
        estimator.update(*toy_batch(generator=g, effect=0.5))
    before = estimator.statistic().clone()
    observation, action, probs, advantage = toy_batch(generator=g, effect=0.0)
    probs = probs.clone()
    probs[..., 0, :] = torch.nn.functional.one_hot(action[..., 0], A).float()  # agent 0 decided
    estimator.update(observation, action, probs, advantage)
    after = estimator.statistic()
    torch.testing.assert_close(after[0], before[0])  # frozen: its evidence is kept
    assert estimator.count[0] < estimator.count[1] == estimator.count[2]  # the others learn


def test_before_any_batch_every_pair_is_relevant_and_flat_batches_work():
    estimator = ActionTestRelevance(3)
    assert torch.equal(estimator.relevance(), torch.ones(3, 3))
    observation, action, probs, advantage = toy_batch(8, 5)
    estimator.update(
        observation.flatten(0, 1), action.flatten(0, 1), probs.flatten(0, 1),
        advantage.flatten(0, 1),
    )
    assert estimator.count[0] == 40  # one sample per frame
    with pytest.raises(ValueError, match="pairwise advantage"):
        estimator.update(observation, action, probs, advantage[..., 0, :])


def test_the_state_survives_a_checkpoint():
    estimator = ActionTestRelevance(3)
    estimator.update(*toy_batch(generator=torch.Generator().manual_seed(4)))
    restored = ActionTestRelevance(3)
    restored.load_state_dict(estimator.state_dict())
    torch.testing.assert_close(restored.relevance(), estimator.relevance())


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"smoothing": 1.0}, "smoothing"),
        ({"min_action_variance": -1.0}, "min_action_variance"),
        ({"alpha": 0.0}, "alpha"),
        ({"hold": 1.5}, "hold"),
        ({"width": 0.0}, "width"),
    ],
)
def test_bad_options_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ActionTestRelevance(3, **kwargs)


def small_loss(M=3, OBS=4):
    """A PRDLoss on 3 agents with an ActionTestRelevance of its own, and the estimator."""
    torch.manual_seed(0)
    estimator = ActionTestRelevance(M)
    loss = PRDLoss(make_actor(PerAgentLogits(M, A)), PRDCritic(M, OBS, A, embed_dim=8),
                   relevance_estimator=estimator)
    loss.make_value_estimator(gamma=0.9, lmbda=0.9)
    return estimator, loss


def test_in_the_loss_it_learns_once_per_joint_step_and_reading_it_does_not_update():
    """The joint step folds the batch in once; the critic-only steps and the loss's
    relevance()/relevant_set() (metrics, analysis) read it; the gate follows it."""
    torch.manual_seed(0)
    M, OBS = 3, 4
    critic = PRDCritic(M, OBS, A, embed_dim=8)
    estimator = ActionTestRelevance(M)
    loss = PRDLoss(make_actor(PerAgentLogits(M, A)), critic, relevance_estimator=estimator)
    loss.make_value_estimator(gamma=0.9, lmbda=0.9)
    td = make_batch((4, 6), M, OBS, A)
    updater = ActorCriticUpdater(loss, critic_minibatch_episodes=1)
    updater(td)
    assert torch.equal(estimator.count, torch.full((M,), 4.0))  # 4 trajectories, once
    relevance = loss.relevance(td)
    assert relevance.shape == (4, 6, M, M)
    torch.testing.assert_close(relevance, estimator.relevance().expand(4, 6, M, M))
    loss.relevant_set(td)
    assert torch.equal(estimator.count, torch.full((M,), 4.0))
    expected = relevant_pairs(estimator.relevance(), loss.relevance_threshold,
                              loss.relative_threshold)
    assert torch.equal(loss.relevant_set(td), expected.expand(4, 6, M, M))


def test_in_the_loss_it_reads_the_rewards_so_a_constant_stream_is_nobodys():
    """PRDLoss feeds the test the batch's rewards next to the advantage: a stream that pays
    the same every step leaves every agent's set, through the loss's gate too."""
    estimator, loss = small_loss()
    M, OBS = 3, 4
    assert estimator.in_keys[3:] == [("agents", "pairwise_advantage"),
                                     ("next", "agents", "reward")]
    td = make_batch((4, 6), M, OBS, A)
    td["next", "agents", "reward"][..., 2, :] = 0.5
    loss(td)
    assert torch.equal(estimator.movable, torch.tensor([True, True, False]))
    assert not loss.relevant_set(td, threshold=0.0)[..., 2].any()
    assert loss.relevant_set(td, threshold=0.0)[..., :2].all()  # no evidence yet: all kept


def test_a_precomputed_advantage_is_folded_in_once_not_per_minibatch():
    """compute_advantage folds the batch in; the loss calls on its minibatches and epochs
    (the advantage they carry) only read the estimate; update_relevance=False reads too."""
    estimator, loss = small_loss()
    M, OBS = 3, 4
    td = make_batch((4, 6), M, OBS, A)
    loss.compute_advantage(td, update_relevance=False)
    assert estimator.count.sum() == 0
    data = loss.compute_advantage(td)
    assert torch.equal(estimator.count, torch.full((M,), 4.0))
    frames = data.reshape(-1)
    for _ in range(2):  # epochs
        for index in torch.randperm(frames.shape[0]).tensor_split(3):  # minibatches
            loss(frames[index])
    # TorchRL's pattern: the value estimator's advantage (with the attention), no relevance
    loss(data.exclude(loss.tensor_keys.relevance))
    assert torch.equal(estimator.count, torch.full((M,), 4.0))
