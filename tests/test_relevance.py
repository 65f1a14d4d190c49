"""The relevance seam: PRDLoss credits with whatever relevance its estimator writes."""
from __future__ import annotations

import pytest
import torch
from conftest import make_actor, make_batch, PerAgentLogits, stub_critic
from tensordict.nn import TensorDictModuleBase

from torchrl_prd import PRDCritic, PRDLoss
from torchrl_prd.modules.relevance import AttentionRelevance, RunningRelevance

M, OBS, A = 3, 4, 5
UNIFORM = torch.full((M, M), 1.0 / M)


class FixedRelevance(TensorDictModuleBase):
    """A toy estimator: the same matrix at every step, whatever the critic says."""

    def __init__(self, matrix: torch.Tensor):
        super().__init__()
        self.matrix = matrix
        self.in_keys = [("agents", "observation")]
        self.out_keys = [("agents", "relevance")]

    def forward(self, tensordict):
        shape = tensordict.get(self.in_keys[0]).shape[:-2] + self.matrix.shape
        tensordict.set(self.out_keys[0], self.matrix.expand(shape))
        return tensordict


class ValueGap(TensorDictModuleBase):
    """A toy estimator that reads the critic's values: |V_ij − mean_i V_ij|."""

    def __init__(self):
        super().__init__()
        self.in_keys = [("agents", "pairwise_value")]
        self.out_keys = [("agents", "relevance")]

    def forward(self, tensordict):
        value = tensordict.get(self.in_keys[0])[..., 0]
        tensordict.set(self.out_keys[0], (value - value.mean(-2, keepdim=True)).abs())
        return tensordict


def credited_agents(loss, actor_module, stream: int) -> set[int]:
    td = make_batch((4, 6), M, OBS, A)
    reward = torch.zeros(4, 6, M, 1)
    reward[..., stream, :] = torch.rand(4, 6, 1) + 0.5
    td["next", "agents", "reward"] = reward
    loss(td)["loss_objective"].backward()
    return {i for i in range(M) if actor_module.logits.grad[i].abs().sum() > 0}


def test_the_gate_follows_the_estimator_not_the_attention():
    """The critic attends uniformly; a toy estimator says stream 0 is agent 2's alone and
    stream 2 is agents 0's and 1's: the actor gradients follow the estimator, oriented [i, j]."""
    relevance = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
    for stream, expected in [(0, {2}), (1, {1}), (2, {0, 1})]:
        actor_module = PerAgentLogits(M, A)
        critic = stub_critic(UNIFORM, A)
        critic.module.values = lambda obs: torch.zeros(*obs.shape[:-1], M, 1)  # Â_ij = G_j
        loss = PRDLoss(
            make_actor(actor_module), critic, relevance_estimator=FixedRelevance(relevance),
        )
        assert credited_agents(loss, actor_module, stream) == expected
    td = make_batch((2, 5), M, OBS, A)
    assert torch.equal(loss.relevant_set(td), (relevance > 0.5).expand(2, 5, M, M))
    assert torch.equal(loss.compute_advantage(td)["agents", "relevance"],
                       relevance.expand(2, 5, M, M))


def test_the_attention_by_name_is_the_critics_weights_and_changes_nothing():
    weight = torch.tensor([[0.70, 0.004, 0.60], [0.296, 0.50, 0.395], [0.004, 0.496, 0.005]])
    torch.manual_seed(0)
    loss = PRDLoss(make_actor(PerAgentLogits(M, A)), stub_critic(weight, A),
                   relevance_estimator="attention")
    assert isinstance(loss.relevance_estimator, AttentionRelevance)
    assert isinstance(PRDLoss.paper(make_actor(PerAgentLogits(M, A)), stub_critic(weight, A))
                      .relevance_estimator, AttentionRelevance)
    td = make_batch((2, 5), M, OBS, A)
    out = loss.compute_advantage(td)
    torch.testing.assert_close(out["agents", "relevance"], out["agents", "attention_weight"])
    torch.testing.assert_close(loss.relevance(td), weight.expand(2, 5, M, M))
    assert float(loss(td)["relevant_set_size"]) == pytest.approx(
        loss.credit_gate(weight).sum(-1).mean().item()
    )


def test_the_default_is_an_action_test_sized_by_the_critic():
    """``PRDLoss(actor, critic)`` tests actions: M from the critic, the actor's action kind;
    before any batch every pair is relevant (Shared-AC's credit), after one it has evidence."""
    from torchrl_prd import ActionTestRelevance

    torch.manual_seed(0)
    loss = PRDLoss(make_actor(PerAgentLogits(M, A)), PRDCritic(M, OBS, A, embed_dim=8))
    estimator = loss.relevance_estimator
    assert isinstance(estimator, ActionTestRelevance)
    assert estimator.n_agents == M and not estimator.continuous_actions and estimator.hold == 1
    td = make_batch((64, 5), M, OBS, A)  # 64 trajectories: past 2 samples per feature
    assert torch.equal(loss.relevant_set(td), torch.ones(64, 5, M, M, dtype=torch.bool))
    assert float(loss(td)["relevant_set_size"]) == M
    assert estimator.count.eq(64).all()  # the batch was folded in, one sample a trajectory
    assert torch.isfinite(estimator.statistic()).all()


def test_a_bad_estimator_name_or_a_critic_without_its_size_is_named():
    actor = make_actor(PerAgentLogits(M, A))
    with pytest.raises(ValueError, match="relevance_estimator must be 'action_test', "
                                         "'attention' or a module, got 'attn'"):
        PRDLoss(actor, stub_critic(UNIFORM, A), relevance_estimator="attn")
    critic = stub_critic(UNIFORM, A)
    del critic.n_agents, critic.module.n_agents  # a module's attributes are the wrapper's too
    with pytest.raises(ValueError, match="reads M from the critic's n_agents, which "
                                         "TensorDictModule does not have"):
        PRDLoss(actor, critic)
    PRDLoss(actor, critic, relevance_estimator="attention")  # the attention needs no M


def test_an_estimator_reading_values_gets_the_current_critic():
    torch.manual_seed(0)
    critic = PRDCritic(M, OBS, A, embed_dim=8)
    loss = PRDLoss(make_actor(PerAgentLogits(M, A)), critic, relevance_estimator=ValueGap())
    td = make_batch((2, 5), M, OBS, A)
    value = loss.compute_advantage(td)["agents", "pairwise_value"][..., 0]
    expected = (value - value.mean(-2, keepdim=True)).abs()
    torch.testing.assert_close(loss.relevance(td), expected)
    loss(td)["loss_objective"].backward()  # the relevance is detached: the gate passes nothing
    critic_grads = [p.grad for p in loss.critic_network_params.values(True, True)]
    assert all(g is None for g in critic_grads)


def test_an_estimator_writing_the_wrong_layout_is_named():
    loss = PRDLoss(
        make_actor(PerAgentLogits(M, A)), stub_critic(UNIFORM, A),
        relevance_estimator=FixedRelevance(torch.ones(M, M + 1)),
    )
    with pytest.raises(ValueError, match=r"FixedRelevance must write \('agents', 'relevance'\)"):
        loss(make_batch((2, 5), M, OBS, A))


def test_a_named_estimator_follows_the_loss_keys():
    """A critic writing its attention under another key, named with set_keys (and another
    group): the attention's gate still reads it, the action test reads the group's keys and
    the renamed advantage, and the relevance lands under the loss's key."""
    from conftest import StubPairwiseCritic
    from tensordict.nn import TensorDictModule

    weight = torch.tensor([[0.70, 0.004, 0.60], [0.296, 0.50, 0.395], [0.004, 0.496, 0.005]])
    group = "team"
    critic = TensorDictModule(
        StubPairwiseCritic(weight, A),
        in_keys=[(group, "observation"), (group, "action"), (group, "probs")],
        out_keys=[(group, "pairwise_value"), (group, "w")],
    )
    critic.n_agents = M
    loss = PRDLoss(make_actor(PerAgentLogits(M, A), group=group), critic, group=group,
                   relevance_estimator="attention")
    loss.set_keys(attention_weight=(group, "w"), relevance=(group, "r"))
    td = make_batch((2, 5), M, OBS, A, group=group)
    out = loss.compute_advantage(td)
    torch.testing.assert_close(out[group, "r"], weight.expand(2, 5, M, M))
    torch.testing.assert_close(loss.relevance(td), weight.expand(2, 5, M, M))
    assert torch.isfinite(loss(td)["loss_objective"])

    tested = PRDLoss(make_actor(PerAgentLogits(M, A), group=group), critic, group=group)
    tested.set_keys(advantage=(group, "adv"), relevance=(group, "r"))
    assert tested.relevance_estimator.in_keys == [
        (group, "observation"), (group, "action"), (group, "probs"), (group, "adv"),
        ("next", group, "reward"),
    ]
    out = tested.compute_advantage(td)
    assert out[group, "r"].shape == (2, 5, M, M) and tested.relevance_estimator.count.all()


class BatchCounter(RunningRelevance):
    """A new running estimator is two methods: agent i is relevant to stream (i + n) mod M
    after n batches."""

    def __init__(self, n_agents: int):
        super().__init__(n_agents)
        self.in_keys = [("agents", "observation")]
        self.out_keys = [("agents", "relevance")]
        self.register_buffer("batches", torch.zeros((), dtype=torch.long))

    def relevance(self) -> torch.Tensor:
        return torch.eye(self.n_agents).roll(int(self.batches), -1)

    def update(self, observation: torch.Tensor) -> None:
        self.batches += 1


def test_a_running_estimator_gates_with_earlier_batches_and_is_read_without_updating():
    torch.manual_seed(0)
    M, OBS, A = 3, 4, 2
    estimator = BatchCounter(M)
    loss = PRDLoss(make_actor(PerAgentLogits(M, A)), PRDCritic(M, OBS, A, embed_dim=8),
                   relevance_estimator=estimator)
    loss.make_value_estimator(gamma=0.9, lmbda=0.9)
    td = make_batch((2, 5), M, OBS, A)
    loss(td)  # gated by the estimate before the batch (the identity), then folded in
    assert int(estimator.batches) == 1
    shifted = torch.eye(M).roll(1, -1).bool().expand(2, 5, M, M)
    assert torch.equal(loss.relevant_set(td), shifted)  # read, not updated
    assert torch.equal(loss.compute_advantage(td, update_relevance=False)["agents", "relevance"],
                       shifted.float())
    assert int(estimator.batches) == 1
    loss.compute_advantage(td)
    assert int(estimator.batches) == 2
