"""Tests of COMA / COMA-indiv: critics, counterfactual advantages, TD(λ) targets, loss plumbing.

Most tests use stub networks so that the expected numbers can be written down independently of
the implementation: an "identity" actor whose observation *is* the logits (so π is chosen by the
test) and a "table" critic that copies a Q table stored in the data.
"""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import HardUpdate, LossModule, SoftUpdate

from torchrl_prd.modules.coma_critic import COMACritic, COMAIndivCritic
from torchrl_prd.objectives.coma import COMAIndivLoss, COMALoss, COMATDLambdaEstimator

LOSSES = {False: COMALoss, True: COMAIndivLoss}
CRITICS = {False: COMACritic, True: COMAIndivCritic}


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def make_actor(obs_dim: int | None = None, n_actions: int = 3, group: str = "agents"):
    """Categorical actor; ``obs_dim=None`` gives the identity actor (observation = logits)."""
    net = nn.Identity() if obs_dim is None else nn.Linear(obs_dim, n_actions)
    module = TensorDictModule(net, [(group, "observation")], [(group, "logits")])
    return ProbabilisticActor(
        module,
        in_keys=[(group, "logits")],
        out_keys=[(group, "action")],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )


class _Table(nn.Module):
    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))  # a parameter, so that target updaters apply

    def forward(self, q_table):
        return q_table * self.scale


def table_critic(group: str = "agents"):
    """A critic that returns the Q table stored under ``(group, "q_table")`` (root or next)."""
    return TensorDictModule(_Table(), [(group, "q_table")], [(group, "action_value")])


def make_loss(individual, actor, critic, **kwargs):
    """A loss with a target updater attached (else TorchRL warns on every forward)."""
    loss = LOSSES[individual](actor, critic, **kwargs)
    SoftUpdate(loss, tau=0.01)
    return loss


def agents_td(batch, M, **entries):
    return TensorDict(entries, list(batch) + [M])


def make_data(batch, M, A, *, individual, seed=0, group="agents"):
    """Random table-critic data ``[*batch]`` (time last) with an episode end and a truncation.

    Row ``n`` terminates at ``t = 1 + n % 3`` and is truncated at ``t = 4``; the last step
    ``T - 1`` is neither (the batch's edge). Needs ``T >= 6``.
    """
    g = torch.Generator().manual_seed(seed)
    B = tuple(batch[:-1])
    q_shape = (M, M, A) if individual else (M, A)

    def rand(*shape):
        return torch.randn(*batch, *shape, generator=g)

    done = torch.zeros(*batch, 1, dtype=torch.bool)
    terminated = torch.zeros(*batch, 1, dtype=torch.bool)
    for n, idx in enumerate(torch.cartesian_prod(*[torch.arange(b) for b in B]) if B else [()]):
        idx = tuple(torch.as_tensor(idx).view(-1).tolist())
        end = 1 + n % 3
        terminated[idx + (end,)] = True
        done[idx + (end,)] = True
        done[idx + (4,)] = True
    data = TensorDict(
        {
            group: agents_td(
                batch, M,
                observation=rand(M, A),
                action=torch.randint(A, (*batch, M), generator=g),
                q_table=rand(*q_shape),
            ),
            "next": TensorDict(
                {
                    group: agents_td(
                        batch, M, observation=rand(M, A), q_table=rand(*q_shape),
                        reward=rand(M, 1),
                    ),
                    "done": done,
                    "terminated": terminated,
                },
                list(batch),
            ),
        },
        list(batch),
    )
    return data


def naive_targets(data, gamma, lmbda, *, individual, team_reward=None):
    """TD(λ) targets by an explicit backward loop over each trajectory row, agent and stream."""
    batch = data.batch_size
    T = batch[-1]
    rows = lambda x: x.reshape(-1, T, *x.shape[len(batch):])  # noqa: E731  [N, T, ...]
    q_next = rows(data["next", "agents", "q_table"])  # [N, T, M, (M,) A]
    pi_next = rows(data["next", "agents", "observation"]).softmax(-1)  # identity actor
    action = rows(data["agents", "action"])
    reward = rows(data["next", "agents", "reward"])[..., 0]
    team = None if team_reward is None else rows(team_reward)[..., 0]
    done = rows(data["next", "done"])[..., 0]
    term = rows(data["next", "terminated"])[..., 0]
    N, _, M = action.shape
    out = torch.zeros(N, T, M, M) if individual else torch.zeros(N, T, M)
    streams = range(M) if individual else [None]
    for n in range(N):
        for i in range(M):
            for j in streams:
                G = 0.0
                for t in reversed(range(T)):
                    q = q_next[n, t, i] if j is None else q_next[n, t, i, j]
                    if t + 1 < T and not done[n, t]:
                        v_next = float(q[action[n, t + 1, i]])
                    else:  # truncation / batch edge: the policy's expectation at s_{t+1}
                        v_next = sum(float(pi_next[n, t, i, b] * q[b]) for b in range(len(q)))
                    if j is not None:
                        r = float(reward[n, t, j])
                    elif team is not None:
                        r = float(team[n, t])
                    else:
                        r = sum(float(reward[n, t, k]) for k in range(M))
                    cont = 0.0 if term[n, t] else 1.0
                    if t + 1 < T and not done[n, t]:
                        G = r + gamma * cont * ((1 - lmbda) * v_next + lmbda * G)
                    else:
                        G = r + gamma * cont * v_next
                    if j is None:
                        out[n, t, i] = G
                    else:
                        out[n, t, i, j] = G
    return out.reshape(*batch, *out.shape[2:], 1)


def estimator_inputs(loss, data):
    """What the loss writes before calling its estimator: detached π at s_t and s_{t+1}."""
    td = data.clone(False)
    td.set(("agents", "probs"), td["agents", "observation"].softmax(-1))
    td.set(("next", "agents", "probs"), td["next", "agents", "observation"].softmax(-1))
    return td


def real_setup(individual, M=3, A=4, O=5, batch=(2, 6), seed=0):
    torch.manual_seed(seed)
    actor = make_actor(O, A)
    critic = CRITICS[individual](n_agents=M, n_actions=A, observation_dim=O, num_cells=(16,))
    loss = make_loss(individual, actor, critic)
    data = TensorDict(
        {
            "agents": agents_td(batch, M, observation=torch.randn(*batch, M, O),
                                action=torch.randint(A, (*batch, M))),
            "next": TensorDict(
                {
                    "agents": agents_td(batch, M, observation=torch.randn(*batch, M, O),
                                        reward=torch.randn(*batch, M, 1)),
                    "done": torch.zeros(*batch, 1, dtype=torch.bool),
                    "terminated": torch.zeros(*batch, 1, dtype=torch.bool),
                },
                list(batch),
            ),
        },
        list(batch),
    )
    data["next", "done"][..., 2, :] = True
    data["next", "done"][..., -1, :] = True
    data["next", "terminated"][..., 2, :] = True
    return loss, data


# ---------------------------------------------------------------------------------------------
# critics
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("individual", [False, True])
def test_critic_counterfactual_structure(individual):
    torch.manual_seed(0)
    M, A, O = 3, 4, 2
    critic = CRITICS[individual](n_agents=M, n_actions=A, observation_dim=O, num_cells=(32,))
    obs = torch.randn(5, M, O)
    action = torch.randint(A, (5, M))
    td = TensorDict({"agents": agents_td([5], M, observation=obs, action=action)}, [5])
    q = critic(td.clone())["agents", "action_value"]
    assert q.shape == ((5, M, M, A) if individual else (5, M, A))

    # Changing agent 0's action leaves row 0 (its counterfactual row) untouched, moves the others.
    moved = action.clone()
    moved[:, 0] = (moved[:, 0] + 1) % A
    q2 = critic(td.clone().set(("agents", "action"), moved))["agents", "action_value"]
    torch.testing.assert_close(q2[:, 0], q[:, 0])
    assert not torch.allclose(q2[:, 1], q[:, 1])

    # Categorical, float one-hot and integer one-hot actions are the same input.
    onehot = torch.nn.functional.one_hot(action, A)
    for a in (onehot.float(), onehot):
        qa = critic(td.clone().set(("agents", "action"), a))["agents", "action_value"]
        torch.testing.assert_close(qa, q)

    # The agent id separates agents with identical inputs.
    same = TensorDict({"agents": agents_td([1], M, observation=torch.zeros(1, M, O),
                                           action=torch.zeros(1, M, dtype=torch.long))}, [1])
    qs = critic(same)["agents", "action_value"]
    assert not torch.allclose(qs[:, 0], qs[:, 1])


# ---------------------------------------------------------------------------------------------
# advantages on hand-built tables
# ---------------------------------------------------------------------------------------------
def _hand_data(q_table, probs, action):
    """One terminal step ``[T=1]`` with the given tables (bootstrap irrelevant)."""
    M, A = probs.shape
    batch = [1]
    return TensorDict(
        {
            "agents": agents_td(batch, M, observation=probs.log()[None], action=action[None],
                                q_table=q_table[None]),
            "next": TensorDict(
                {
                    "agents": agents_td(batch, M, observation=torch.zeros(1, M, A),
                                        q_table=torch.zeros_like(q_table)[None],
                                        reward=torch.zeros(1, M, 1)),
                    "done": torch.ones(1, 1, dtype=torch.bool),
                    "terminated": torch.ones(1, 1, dtype=torch.bool),
                },
                batch,
            ),
        },
        batch,
    )


HAND_PROBS = torch.tensor([[0.5, 0.25, 0.25], [0.2, 0.3, 0.5]])
HAND_ACTION = torch.tensor([2, 0])


@pytest.mark.parametrize(
    "individual,q_table,expected",
    [
        # agent 0: 4 − (.5·1 + .25·2 + .25·4) = 2;  agent 1: 3 − (.2·3 + .3·0 − .5·1) = 2.9
        (False, torch.tensor([[1.0, 2.0, 4.0], [3.0, 0.0, -1.0]]), [2.0, 2.9]),
        # stream 1 adds 0 − .25·1 = −.25 to agent 0 and 1 − 1 = 0 to agent 1
        (
            True,
            torch.tensor(
                [[[1.0, 2.0, 4.0], [0.0, 1.0, 0.0]], [[3.0, 0.0, -1.0], [1.0, 1.0, 1.0]]]
            ),
            [1.75, 2.9],
        ),
    ],
)
def test_counterfactual_baseline_hand_built(individual, q_table, expected):
    loss = make_loss(individual, make_actor(), table_critic())
    data = _hand_data(q_table, HAND_PROBS, HAND_ACTION)

    td = loss.value_estimator(estimator_inputs(loss, data))
    torch.testing.assert_close(td["agents", "advantage"], torch.tensor(expected).view(1, 2, 1))

    out = loss(data)
    log_pi = [math.log(0.25), math.log(0.2)]
    expected_obj = -(expected[0] * log_pi[0] + expected[1] * log_pi[1]) / 2
    torch.testing.assert_close(out["loss_objective"], torch.tensor(expected_obj))
    torch.testing.assert_close(out["advantage_abs_mean"],
                               torch.tensor((abs(expected[0]) + abs(expected[1])) / 2))
    entropy = -(HAND_PROBS * HAND_PROBS.log()).sum(-1).mean()
    torch.testing.assert_close(out["entropy"], entropy)
    torch.testing.assert_close(out["loss_entropy"], -1e-3 * entropy)
    loss.entropy_coeff = 0.5  # schedulable buffer
    torch.testing.assert_close(loss(data)["loss_entropy"], -0.5 * entropy)


@pytest.mark.parametrize("individual", [False, True])
def test_advantage_zero_for_deterministic_policy(individual):
    M, A = 3, 4
    data = make_data([6], M, A, individual=individual)
    loss = make_loss(individual, make_actor(), table_critic())
    # A soft policy gives a non-zero advantage ...
    assert loss(data)["advantage_abs_mean"] > 1e-3
    # ... one-hot on the chosen action makes Q(s, a) − Σ_b π(b) Q(b) vanish exactly.
    onehot = torch.nn.functional.one_hot(data["agents", "action"], A).bool()
    data["agents", "observation"] = torch.where(onehot, 0.0, -1e4)
    out = loss(data)
    assert out["advantage_abs_mean"] == 0
    assert out["loss_objective"] == 0


def test_indiv_reduces_to_coma():
    """Per-agent rewards r/M, heads Q_j = Q/M: COMA-indiv's advantage is COMA's on Σ_j r_j."""
    M, A = 3, 4
    data = make_data([2, 6], M, A, individual=False, seed=3)
    team = data["next", "agents", "reward"].sum(-2, keepdim=True)
    indiv = data.clone()
    indiv["next", "agents", "reward"] = (team / M).expand(*team.shape[:-2], M, 1).clone()
    for key in (("agents", "q_table"), ("next", "agents", "q_table")):
        indiv[key] = (data[key] / M).unsqueeze(-2).expand(2, 6, M, M, A).clone()
    data["next", "agents", "reward"] = indiv["next", "agents", "reward"]  # same Σ_j r_j

    coma = make_loss(False, make_actor(), table_critic())
    coma_indiv = make_loss(True, make_actor(), table_critic())
    td_c = coma.value_estimator(estimator_inputs(coma, data))
    td_i = coma_indiv.value_estimator(estimator_inputs(coma_indiv, indiv))
    torch.testing.assert_close(td_i["agents", "advantage"], td_c["agents", "advantage"])
    # Each stream's target is the team target / M.
    torch.testing.assert_close(
        td_i["agents", "value_target"],
        (td_c["agents", "value_target"] / M).unsqueeze(-2).expand(2, 6, M, M, 1),
    )
    out_c, out_i = coma(data), coma_indiv(indiv)
    torch.testing.assert_close(out_i["loss_objective"], out_c["loss_objective"])
    torch.testing.assert_close(out_i["advantage_abs_mean"], out_c["advantage_abs_mean"])
    # The check can fail: with different heads the advantages differ.
    indiv["agents", "q_table"][..., 0, :] += torch.arange(A).float()
    td_i = coma_indiv.value_estimator(estimator_inputs(coma_indiv, indiv))
    assert not torch.allclose(td_i["agents", "advantage"], td_c["agents", "advantage"])


# ---------------------------------------------------------------------------------------------
# TD(λ) targets
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("individual", [False, True])
@pytest.mark.parametrize("batch", [[6], [2, 6], [2, 2, 6]], ids=["T", "B,T", "B1,B2,T"])
def test_targets_match_naive_td_lambda(batch, individual):
    M, A = 2, 3
    gamma, lmbda = 0.9, 0.7
    data = make_data(batch, M, A, individual=individual, seed=len(batch))
    loss = make_loss(individual, make_actor(), table_critic())
    loss.make_value_estimator(gamma=gamma, lmbda=lmbda)
    assert isinstance(loss.value_estimator, COMATDLambdaEstimator)

    expected = naive_targets(data, gamma, lmbda, individual=individual)
    target = loss.value_estimator.value_estimate(
        estimator_inputs(loss, data), target_params=loss.target_critic_network_params
    )
    torch.testing.assert_close(target, expected)

    # The loss regresses Q(s, a) on exactly these targets.
    q = data["agents", "q_table"]
    idx = data["agents", "action"]
    if individual:
        idx = idx.unsqueeze(-1).expand(*batch, M, M)
    q_taken = q.gather(-1, idx.unsqueeze(-1))
    torch.testing.assert_close(loss(data)["loss_critic"], ((q_taken - expected) ** 2).mean())


def test_default_hyperparameters_and_root_team_reward():
    data = make_data([2, 6], 2, 3, individual=False)
    loss = make_loss(False, make_actor(), table_critic())
    est = loss.value_estimator
    assert float(est.gamma) == pytest.approx(0.99) and float(est.lmbda) == pytest.approx(0.8)
    expected = naive_targets(data, 0.99, 0.8, individual=False)
    torch.testing.assert_close(est.value_estimate(estimator_inputs(loss, data)), expected)

    # A configurable root team reward replaces the sum over agents.
    team = torch.randn(2, 6, 1)
    data["next", "team_reward"] = team
    loss.set_keys(reward="team_reward")
    expected = naive_targets(data, 0.99, 0.8, individual=False, team_reward=team)
    torch.testing.assert_close(est.value_estimate(estimator_inputs(loss, data)), expected)


@pytest.mark.parametrize("individual", [False, True])
def test_bootstrap_feeds_taken_or_soft_actions_to_the_target_critic(individual):
    """λ = 0: continuing steps bootstrap with a_{t+1}, truncations with π(s_{t+1}) as input."""
    loss, data = real_setup(individual, batch=(2, 4))
    data["next", "done"][:] = False
    data["next", "terminated"][:] = False
    data["next", "done"][:, 1] = True  # truncation mid-batch; t = 3 is the batch edge
    loss.make_value_estimator(gamma=0.5, lmbda=0.0)
    td = _with_probs(loss, data)
    target_params = loss.target_critic_network_params
    target = loss.value_estimator.value_estimate(td, target_params=target_params)
    pi_next = td["next", "agents", "probs"]
    critic = loss.critic_network
    next_td = data["next"].clone(False)
    a_next = torch.nn.functional.one_hot(data["agents", "action"].roll(-1, 1), 4).float()
    q_taken = critic(next_td.clone(False).set(("agents", "action"), a_next))["agents",
                                                                              "action_value"]
    q_soft = critic(next_td.clone(False).set(("agents", "action"), pi_next))["agents",
                                                                            "action_value"]
    w_taken, w_soft = (a_next, pi_next) if not individual else (a_next[..., None, :],
                                                                pi_next[..., None, :])
    v_taken = (w_taken * q_taken).sum(-1, keepdim=True)
    v_soft = (w_soft * q_soft).sum(-1, keepdim=True)
    r = data["next", "agents", "reward"]
    r = r.unsqueeze(-3) if individual else r.sum(-2, keepdim=True)
    for t, v in ((0, v_taken), (1, v_soft), (2, v_taken), (3, v_soft)):
        torch.testing.assert_close(target[:, t], (r + 0.5 * v)[:, t].expand_as(target[:, t]))


def _with_probs(loss, data):
    """Probabilities of the loss's real actor, as the loss writes them."""
    td = data.clone(False)
    with torch.no_grad():
        td.set(("agents", "probs"), loss.actor_network.get_dist(td).probs)
        td.set(("next", "agents", "probs"), loss.actor_network.get_dist(td["next"]).probs)
    return td


# ---------------------------------------------------------------------------------------------
# target network, gradients, purity
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("individual", [False, True])
def test_target_params_frozen_until_updater(individual):
    loss, data = real_setup(individual)
    # Updaters sync target <- online when built, so build them before anything moves.
    soft, hard = SoftUpdate(loss, tau=0.25), HardUpdate(loss, value_network_update_interval=1)
    online, target = loss.critic_network_params, loss.target_critic_network_params
    assert all(not p.requires_grad for p in target.values(True, True))
    target_before = target.clone()
    targets_before = loss.value_estimator.value_estimate(_with_probs(loss, data),
                                                         target_params=target)
    learned = [k for k, p in online.items(True, True) if p.requires_grad]
    assert learned
    with torch.no_grad():  # an optimiser step on the online critic
        for key in learned:
            online[key].add_(0.1)
    assert (target == target_before).all()
    torch.testing.assert_close(
        loss.value_estimator.value_estimate(_with_probs(loss, data), target_params=target),
        targets_before,
    )
    # The loss bootstraps from the target critic, not the online one.
    out = loss(data)
    td = _with_probs(loss, data)
    q = loss.critic_network(td)["agents", "action_value"]
    a = torch.nn.functional.one_hot(data["agents", "action"], 4).float()
    q_taken = (a[..., None, :] if individual else a) * q
    err = (q_taken.sum(-1, keepdim=True) - targets_before) ** 2
    torch.testing.assert_close(out["loss_critic"], err.mean())

    soft.step()
    for key in learned:
        torch.testing.assert_close(target[key], 0.75 * target_before[key] + 0.25 * online[key])
    hard.step()  # TorchRL's HardUpdate copies on the interval-th call after the first
    assert not (target == online.detach()).all()
    hard.step()
    assert (target == online.detach()).all()
    assert not torch.allclose(
        loss.value_estimator.value_estimate(_with_probs(loss, data), target_params=target),
        targets_before,
    )


@pytest.mark.parametrize("individual", [False, True])
def test_gradient_isolation(individual):
    loss, data = real_setup(individual)
    actor_p = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic_p = [p for p in loss.critic_network_params.values(True, True) if p.requires_grad]
    assert actor_p and critic_p

    def grads(term):
        for p in actor_p + critic_p:
            p.grad = None
        loss(data)[term].backward()
        nonzero = lambda ps: [p.grad is not None and p.grad.abs().sum() > 0 for p in ps]  # noqa
        return nonzero(actor_p), nonzero(critic_p)

    a, c = grads("loss_critic")
    assert not any(a) and all(c)
    for term in ("loss_objective", "loss_entropy"):
        a, c = grads(term)
        assert all(a) and not any(c), term


@pytest.mark.parametrize("individual", [False, True])
def test_loss_does_not_mutate_input(individual):
    loss, data = real_setup(individual)
    before = data.clone()
    keys = set(data.keys(True, True))
    loss(data)
    loss.value_estimator  # noqa: B018
    assert set(data.keys(True, True)) == keys
    assert (data == before).all()


def test_outputs_and_module_contract():
    loss, data = real_setup(False)
    assert isinstance(loss, LossModule)
    out = loss(data)
    assert set(out.keys()) == set(loss.out_keys)
    assert all(v.shape == () for v in out.values())
    assert ("next", "agents", "reward") in loss.in_keys
    assert ("agents", "observation") in loss.in_keys
    with pytest.raises(TypeError, match="make_value_estimator"):
        COMALoss(make_actor(5, 4), loss.critic_network, gamma=0.9)
    with pytest.raises(TypeError, match="critic_coeff"):
        COMALoss(make_actor(5, 4), loss.critic_network, critic_coef=0.9)
    with pytest.raises(NotImplementedError, match="coma_td_lambda"):
        loss.make_value_estimator("gae")


# ---------------------------------------------------------------------------------------------
# keys and errors
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("individual", [False, True])
def test_group_and_key_renames(individual):
    data = make_data([2, 6], 2, 3, individual=individual)
    reference = make_loss(individual, make_actor(), table_critic())(data)

    renamed = data.clone().rename_key_("agents", "agent")
    renamed["next"].rename_key_("agents", "agent")
    loss = make_loss(individual, make_actor(group="agent"), table_critic("agent"), group="agent")
    torch.testing.assert_close(loss(renamed), reference)

    # Rename individual keys after the estimator exists: the estimator follows.
    loss.value_estimator  # noqa: B018
    renamed.rename_key_(("next", "agent", "reward"), ("next", "agent", "r"))
    renamed.rename_key_(("next", "done"), ("next", "end"))
    loss.set_keys(reward=("agent", "r"), done="end", probs=("agent", "pi"))
    assert loss.value_estimator.tensor_keys.reward == ("agent", "r")
    assert ("next", "end") in loss.in_keys
    torch.testing.assert_close(loss(renamed), reference)

    # A precomputed value_target is used as given.
    loss.set_keys(value_target=("agent", "my_target"))
    renamed["agent", "my_target"] = torch.zeros(
        *renamed["agent", "q_table"].shape[:-1], 1)
    q = renamed["agent", "q_table"]
    idx = renamed["agent", "action"]
    if individual:
        idx = idx.unsqueeze(-1).expand(*idx.shape, 2)
    expected = (q.gather(-1, idx.unsqueeze(-1)) ** 2).mean()
    torch.testing.assert_close(loss(renamed)["loss_critic"], expected)


@pytest.mark.parametrize("individual", [False, True])
def test_clear_errors(individual):
    M, A = 2, 3
    data = make_data([6], M, A, individual=individual)
    loss = make_loss(individual, make_actor(), table_critic())

    missing = data.clone()
    del missing["next", "agents", "reward"]
    with pytest.raises(KeyError, match="reward"):
        loss(missing)
    missing = data.clone()
    del missing["next", "terminated"]
    with pytest.raises(KeyError, match="terminated"):
        loss(missing)

    bad = data.clone()
    bad["agents", "action"] = torch.zeros(6, M, 2, dtype=torch.long)
    with pytest.raises(ValueError, match=r"'agents', 'action'"):
        loss(bad)

    # A critic whose output is laid out for another number of agents.
    bad = data.clone()
    bad["bad_q"] = torch.zeros(6, M + 1, M + 1, A) if individual else torch.zeros(6, M + 1, A)
    bad_loss = make_loss(individual, make_actor(), TensorDictModule(_Table(), ["bad_q"], ["q"]))
    bad_loss.set_keys(action_value="q")
    with pytest.raises(ValueError, match="n_agents=2"):
        bad_loss(bad)

    # Our critic names n_agents when the data has another agent count.
    torch.manual_seed(0)
    loss3 = make_loss(individual, make_actor(4, A), CRITICS[individual](
        n_agents=3, n_actions=A, observation_dim=4))
    data2 = data.clone()
    data2["agents", "observation"] = torch.randn(6, M, 4)
    data2["next", "agents", "observation"] = torch.randn(6, M, 4)
    with pytest.raises(ValueError, match="n_agents=3"):
        loss3(data2)

    if individual:  # COMA-indiv cannot use a team reward
        loss.set_keys(reward="reward")
        data["next", "reward"] = torch.zeros(6, 1)
        with pytest.raises(ValueError, match="per-agent rewards"):
            loss(data)
