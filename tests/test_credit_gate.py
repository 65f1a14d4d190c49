"""credit_gate as a pure function: the paper's gates, and the analysis that asks for them."""
from __future__ import annotations

import pytest
import torch
from conftest import make_actor, make_batch, PerAgentLogits, stub_critic

from torchrl_prd import PRDLoss
from torchrl_prd.analysis import policy_gradient_variance
from torchrl_prd.objectives import credit_gate, relevant_pairs

M, A = 3, 5
# asymmetric, columns sum to 1: w[0, 1] and w[2, 0] fall below ε = 0.01
W = torch.tensor([[0.70, 0.004, 0.60], [0.296, 0.50, 0.395], [0.004, 0.496, 0.005]])


@pytest.mark.parametrize(
    "mode,expected",
    [
        ("prd", (W > 0.01).float()),
        ("prd_soft", W / W.amax(0, keepdim=True)),
        ("shared", torch.ones(M, M)),
        ("greedy", torch.eye(M)),
    ],
)
def test_gates_of_the_paper_family(mode, expected):
    weight = W.expand(2, 4, M, M)
    gate = credit_gate(weight, mode=mode, threshold=0.01)
    torch.testing.assert_close(gate, expected.expand_as(weight))


def test_threshold_option():
    assert torch.equal(credit_gate(W, threshold=0.45), (W > 0.45).float())
    with pytest.raises(ValueError, match="mode must be one of"):
        credit_gate(W, mode="coma")


def test_the_loss_gates_with_the_function():
    for mode in ("prd", "prd_soft"):
        loss = PRDLoss(make_actor(PerAgentLogits(M, A)), stub_critic(W, A), mode=mode)
        expected = credit_gate(W, mode=mode, threshold=0.01, relative_threshold=0.2)
        assert torch.equal(loss.credit_gate(W), expected)


def test_defaults_are_the_recipe_and_paper_is_one_call_away():
    actor, critic = make_actor(PerAgentLogits(M, A)), stub_critic(W, A)
    assert PRDLoss(actor, critic).relative_threshold == 0.2
    assert PRDLoss.paper(actor, critic).relative_threshold == 0.0
    assert PRDLoss.paper(actor, critic, relative_threshold=0.5).relative_threshold == 0.5


def naive_relevant_pairs(weight, eps, rho):
    """j ∈ R_i by one loop over the leading index, pairs and column entries."""
    flat = weight.reshape(-1, M, M)
    out = torch.zeros_like(flat, dtype=torch.bool)
    for b, w in enumerate(flat):
        for i in range(M):
            for j in range(M):
                strongest = max(w[k, j].item() for k in range(M))
                out[b, i, j] = w[i, j].item() > eps and w[i, j].item() >= rho * strongest
    return out.reshape(weight.shape)


def test_relative_threshold_keeps_what_is_near_the_stream_s_strongest_weight():
    g = torch.Generator().manual_seed(0)
    weight = torch.softmax(3 * torch.randn(4, 2, M, M, generator=g), -2)
    for eps, rho in ((0.01, 0.0), (0.01, 0.2), (0.0, 0.5), (0.3, 0.9)):
        expected = naive_relevant_pairs(weight, eps, rho)
        assert torch.equal(relevant_pairs(weight, eps, rho), expected), (eps, rho)
        gate = credit_gate(weight, mode="prd", threshold=eps, relative_threshold=rho)
        assert torch.equal(gate, expected.float())
    assert torch.equal(relevant_pairs(weight, 0.01), weight > 0.01)  # ρ = 0: the paper
    # on W: column 2 (0.60, 0.395, 0.005) keeps agent 1 at ρ = 0.6 (0.395 ≥ 0.36), not at 0.7
    assert relevant_pairs(W, 0.01, 0.6)[1, 2] and not relevant_pairs(W, 0.01, 0.7)[1, 2]
    with pytest.raises(ValueError, match=r"relative_threshold must be in \[0, 1\], got 1.5"):
        relevant_pairs(W, 0.01, 1.5)
    # the other modes do not read ρ
    for mode in ("prd_soft", "shared", "greedy"):
        gate = credit_gate(W, mode=mode, relative_threshold=0.9)
        assert torch.equal(gate, credit_gate(W, mode=mode))


def test_the_loss_uses_its_relative_threshold_for_the_gate_and_the_sets():
    loss = PRDLoss(make_actor(PerAgentLogits(M, A)), stub_critic(W, A), relative_threshold=0.6,
                   relevance_estimator="attention")
    loss.make_value_estimator(gamma=0.9, lmbda=0.7, critic_lmbda=0.5)
    expected = relevant_pairs(W, 0.01, 0.6)
    assert not torch.equal(expected, W > 0.01)  # the rule drops something here
    assert torch.equal(loss.credit_gate(W), expected.float())
    batch = make_batch((2, 4), M, 4, A)
    assert torch.equal(loss.relevant_set(batch), expected.expand(2, 4, M, M))
    out = loss(batch)
    assert float(out["relevant_set_size"]) == pytest.approx(expected.float().sum(-1).mean().item())
    with pytest.raises(ValueError, match=r"relative_threshold must be in \[0, 1\], got -0.1"):
        PRDLoss(make_actor(PerAgentLogits(M, A)), stub_critic(W, A), relative_threshold=-0.1)


class ReadOnlyModeLoss(PRDLoss):
    """A PRDLoss whose mode and ε cannot change once built."""

    def __setattr__(self, name, value):
        if name in ("mode", "relevance_threshold") and "_built" in self.__dict__:
            raise AssertionError(f"{name} was written")
        super().__setattr__(name, value)


def test_gradient_variance_asks_for_gates_instead_of_changing_the_loss():
    def build(cls):
        torch.manual_seed(0)
        loss = cls(make_actor(PerAgentLogits(M, A)), stub_critic(W, A), mode="greedy")
        loss.make_value_estimator(gamma=0.9, lmbda=0.7, critic_lmbda=0.5)
        return loss

    frozen = build(ReadOnlyModeLoss)
    frozen._built = True
    td = make_batch((4, 5), M, 4, A, seed=1)
    kwargs = dict(modes=("prd", "shared", "prd_soft"), relevance_threshold=0.3,
                  return_gradients=True)
    results = policy_gradient_variance(frozen, td, **kwargs)
    reference = policy_gradient_variance(build(PRDLoss), td, **kwargs)
    for mode, result in results.items():
        torch.testing.assert_close(result.gradients, reference[mode].gradients)
        assert result.relevance_threshold == pytest.approx(0.3)
    assert frozen.mode == "greedy" and frozen.relevance_threshold.item() == pytest.approx(0.01)
