"""What every loss shares (CreditAssignmentLoss): input errors that name the key, reduction, keys.

Each check runs on PRDLoss, COMALoss and COMAIndivLoss with their real (tiny) critics, and on
a toy loss written against the base class to show what a new credit-assignment loss inherits.
"""
from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch
from conftest import make_actor, make_batch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP
from torchrl.objectives import SoftUpdate

from torchrl_prd import COMACritic, COMAIndivCritic, COMAIndivLoss, COMALoss, PRDCritic, PRDLoss
from torchrl_prd.objectives import CreditAssignmentLoss

M, OBS, A = 3, 4, 5
BATCH = (2, 5)
LOSSES = ["prd", "coma", "coma_indiv"]


def build(name, reduction=None):
    torch.manual_seed(0)
    actor = make_actor(MLP(OBS, A, num_cells=[8]))
    if name == "prd":
        return PRDLoss(actor, PRDCritic(M, OBS, A, embed_dim=8, hidden_dim=8), reduction=reduction)
    loss_cls, critic_cls = {"coma": (COMALoss, COMACritic),
                            "coma_indiv": (COMAIndivLoss, COMAIndivCritic)}[name]
    loss = loss_cls(actor, critic_cls(M, OBS, A, num_cells=(8,)), reduction=reduction)
    SoftUpdate(loss, tau=0.1)  # a target updater, else TorchRL warns on every forward
    return loss


def batch():
    return make_batch(BATCH, M, OBS, A, ends={2: True, 3: False})


class CountCalls:
    """Counts forward calls of a module (the networks must not run on invalid data)."""

    def __init__(self, module: nn.Module):
        self.calls = 0
        module.register_forward_hook(lambda *_: setattr(self, "calls", self.calls + 1))


@pytest.mark.parametrize("name", LOSSES)
def test_integer_and_bool_one_hot_actions_equal_categorical(name):
    loss, td = build(name), batch()
    expected = loss(td)
    for dtype in (torch.long, torch.bool):
        onehot = td.clone()
        action = torch.nn.functional.one_hot(td["agents", "action"], A)
        onehot["agents", "action"] = action.to(dtype)
        torch.testing.assert_close(loss(onehot), expected)
    not_onehot = td.clone()
    not_onehot["agents", "action"] = torch.ones(*BATCH, M, A, dtype=torch.long)
    with pytest.raises(ValueError, match=r"\('agents', 'action'\): .* must be one-hot"):
        loss(not_onehot)


@pytest.mark.parametrize("name", LOSSES)
def test_float_actions_are_named_and_explained(name):
    loss, td = build(name), batch()
    td["agents", "action"] = td["agents", "action"].float()
    with pytest.raises(ValueError, match=r"'action'\): got float actions .* \.long\(\)"):
        loss(td)
    td["agents", "action"] = torch.randn(*BATCH, M, 2)
    with pytest.raises(ValueError, match="continuous actions are not supported"):
        loss(td)


@pytest.mark.parametrize("critic", [PRDCritic(M, OBS, A), COMACritic(M, OBS, A)])
def test_critics_name_float_index_actions(critic):
    td = batch()
    td["agents", "probs"] = torch.full((*BATCH, M, A), 1 / A)
    td["agents", "action"] = td["agents", "action"].float()
    with pytest.raises(ValueError, match=r"\('agents', 'action'\): float actions must be one-hot"
                                         r" or policy probabilities .* cast them with \.long\(\)"):
        critic(td)


@pytest.mark.parametrize("name", LOSSES)
def test_reward_without_its_trailing_dim(name):
    loss, td = build(name), batch()
    td["next", "agents", "reward"] = td["next", "agents", "reward"].squeeze(-1)
    with pytest.raises(ValueError, match=r"\('next', 'agents', 'reward'\) must hold per-agent "
                                         r"rewards \[\*B, M, 1\] = \(2, 5, 3, 1\).*unsqueeze"):
        loss(td)


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize(
    "key,index,value",
    [
        (("next", "agents", "reward"), (1, 3, 2, 0), float("nan")),
        (("agents", "observation"), (0, 4, 1, 2), float("inf")),
        (("next", "agents", "observation"), (1, 0, 0, 3), -float("inf")),
    ],
)
def test_non_finite_inputs_name_key_and_index_before_any_network_runs(name, key, index, value):
    loss, td = build(name), batch()
    td[key][index] = value
    actor_calls, critic_calls = CountCalls(loss.actor_network), CountCalls(loss.critic_network)
    message = f"{key!r} has a non-finite value ({value}) at index {index}"
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        loss(td)
    assert actor_calls.calls == critic_calls.calls == 0
    if name == "prd":  # the precomputation for PPO epochs checks the same
        with pytest.raises(ValueError, match="non-finite"):
            loss.compute_advantage(td)


def test_one_reduction_convention_for_every_loss():
    td = batch()
    for name in LOSSES:
        mean, total, none = (build(name, r) for r in (None, "sum", "none"))
        assert mean.reduction == "mean"
        out_mean, out_sum, out_none = mean(td), total(td), none(td)
        assert out_none["loss_objective"].shape == (*BATCH, M, 1), name
        assert out_none["loss_entropy"].shape == (*BATCH, M, 1), name
        for term in ("loss_objective", "loss_critic", "loss_entropy"):
            torch.testing.assert_close(out_sum[term], out_none[term].sum())
            torch.testing.assert_close(out_mean[term], out_none[term].mean())
    with pytest.raises(ValueError, match=r"reduction must be one of \('mean', 'sum', 'none'\)"):
        build("coma", "average")


# -- a third loss written against the base class ---------------------------------------------


class _PerAgentValue(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = nn.Linear(OBS, 1)

    def forward(self, observation):
        return self.net(observation)


class OneStepLoss(CreditAssignmentLoss):
    """Independent actor-critic with one-step advantages ``A_i = r_i - V_i(s)``: only the keys
    and the advantage are written here, everything else is the base class's."""

    @dataclass
    class _AcceptedKeys(CreditAssignmentLoss._AcceptedKeys):
        value: NestedKey = ("agents", "state_value")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = None
    SUPPORTED_VALUE_ESTIMATORS = ()

    def __init__(self, actor, critic, **kwargs):
        super().__init__(actor, critic, entropy_coeff=0.0, critic_coeff=1.0,
                         loss_critic_type="l2", target_critic=False, group="agents",
                         reduction=None, **kwargs)

    def _advantage_and_critic_loss(self, tensordict, action):
        with self.critic_network_params.to_module(self.critic_network):
            value = self.critic_network(tensordict.copy()).get(self.tensor_keys.value)
        reward = tensordict.get(("next", *self.tensor_keys.reward))
        return (reward - value).detach(), (value - reward) ** 2, {
            "explained_variance": torch.zeros(())
        }


def test_a_new_loss_inherits_validation_probs_keys_and_reduction():
    torch.manual_seed(0)
    critic = TensorDictModule(_PerAgentValue(), [("agents", "observation")],
                              [("agents", "state_value")])
    loss = OneStepLoss(make_actor(MLP(OBS, A, num_cells=[8])), critic)
    td = batch()
    out = loss(td)
    assert set(out.keys()) == set(loss.out_keys)
    value = critic(td.clone())["agents", "state_value"]
    reward = td["next", "agents", "reward"]
    log_prob = loss.actor_network.get_dist(td).log_prob(td["agents", "action"]).unsqueeze(-1)
    torch.testing.assert_close(out["loss_objective"], -(log_prob * (reward - value)).mean())
    torch.testing.assert_close(out["loss_critic"], ((value - reward) ** 2).mean())
    assert ("next", "agents", "reward") in loss.in_keys
    td["next", "agents", "reward"] = reward.squeeze(-1)
    with pytest.raises(ValueError, match="trailing reward dim is missing"):
        loss(td)
    with pytest.raises(TypeError, match="takes no gamma/lmbda"):
        OneStepLoss(make_actor(MLP(OBS, A)), critic, gamma=0.9)
    with pytest.raises(TypeError, match="abstract"):
        CreditAssignmentLoss(make_actor(MLP(OBS, A)), critic, entropy_coeff=0.0,
                             critic_coeff=1.0, loss_critic_type="l2", target_critic=False,
                             group="agents", reduction=None)
