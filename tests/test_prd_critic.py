"""PRDCritic: layout, invariance of V_ij to a_i, and agreement with the paper's naive form."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_prd import PRDCritic

M, OBS, A = 4, 6, 5
PAPER = dict(normalizer="softmax", null_attention=False)  # the paper's attention


def critic_input(batch, seed=0, group="agents"):
    g = torch.Generator().manual_seed(seed)
    agents = TensorDict(
        {
            "observation": torch.randn(*batch, M, OBS, generator=g),
            "action": torch.randint(A, (*batch, M), generator=g),
            "probs": torch.softmax(torch.randn(*batch, M, A, generator=g), -1),
        },
        [*batch, M],
    )
    return TensorDict({group: agents}, list(batch))


def naive_values(net, obs, action, probs):
    """The research code's form: one attention output per i with a_i replaced by π_i."""
    e = net.state_embed(obs)
    w, w_null = net._attention(e)
    onehot = torch.nn.functional.one_hot(action, A).float()
    out = torch.empty(*obs.shape[:-2], M, M, 1)
    for i in range(M):
        acts = onehot.clone()
        acts[..., i, :] = probs[..., i, :]
        u = net.attention_values(net.value_state(e), acts)  # [*, M(k), d]
        for j in range(M):
            h = (w[..., :, j, None] * u).sum(-2)
            if w_null is not None:
                h = h + w_null[..., 0, j, None] * net.null_value
            out[..., i, j, :] = net.head(h)
    return out


def null_critic(normalizer="softmax", **kwargs):
    """A critic with a null slot whose parameters are not at their (zero) initialisation."""
    critic = PRDCritic(M, OBS, A, null_attention=True, normalizer=normalizer, **kwargs)
    with torch.no_grad():
        for name in ("null_key", "null_value"):
            getattr(critic.module, name).normal_()
        critic.module.null_logit.fill_(0.5)
    return critic


def test_is_a_tensordict_module_with_paper_keys():
    critic = PRDCritic(M, OBS, A)
    assert isinstance(critic, TensorDictModule)
    assert critic.in_keys == [("agents", "observation"), ("agents", "action"), ("agents", "probs")]
    assert critic.out_keys == [("agents", "pairwise_value"), ("agents", "attention_weight")]
    assert critic.module.embed_dim == 128


@pytest.mark.parametrize("batch", [(), (7,), (2, 7), (2, 3, 7)])
def test_shapes_and_columns_sum_to_one(batch):
    td = PRDCritic(M, OBS, A, **PAPER)(critic_input(batch))
    value = td["agents", "pairwise_value"]
    weight = td["agents", "attention_weight"]
    assert value.shape == (*batch, M, M, 1)
    assert weight.shape == (*batch, M, M)
    torch.testing.assert_close(weight.sum(-2), torch.ones(*batch, M))
    assert not torch.allclose(weight.sum(-1), torch.ones(*batch, M))  # rows do not


@pytest.mark.parametrize("normalizer", ["softmax", "entmax15"])
@pytest.mark.parametrize("null_attention", [False, True])
@pytest.mark.parametrize("hidden_dim", [128, None])
def test_value_row_i_independent_of_action_i(hidden_dim, null_attention, normalizer):
    torch.manual_seed(0)
    if null_attention:
        critic = null_critic(normalizer, hidden_dim=hidden_dim)
    else:
        critic = PRDCritic(M, OBS, A, hidden_dim=hidden_dim, null_attention=False,
                           normalizer=normalizer)
    td = critic_input((3, 5))
    base = critic(td.clone())["agents", "pairwise_value"]
    for i in range(M):
        perturbed = td.clone()
        perturbed["agents", "action"][..., i] = (td["agents", "action"][..., i] + 1) % A
        value = critic(perturbed)["agents", "pairwise_value"]
        torch.testing.assert_close(value[..., i, :, :], base[..., i, :, :])
        others = [k for k in range(M) if k != i]
        # the other rows condition on a_i and must move
        assert (value[..., others, :, :] - base[..., others, :, :]).abs().max() > 1e-6


@pytest.mark.parametrize("normalizer", ["softmax", "entmax15"])
@pytest.mark.parametrize("null_attention", [False, True])
@pytest.mark.parametrize("hidden_dim", [16, None])
def test_matches_naive_materialised_formulation(hidden_dim, null_attention, normalizer):
    torch.manual_seed(1)
    if null_attention:
        critic = null_critic(normalizer, embed_dim=16, hidden_dim=hidden_dim)
    else:
        critic = PRDCritic(M, OBS, A, embed_dim=16, hidden_dim=hidden_dim,
                           null_attention=False, normalizer=normalizer)
    td = critic_input((2, 3))
    out = critic(td.clone())["agents", "pairwise_value"]
    a = td["agents"]
    expected = naive_values(critic.module, a["observation"], a["action"], a["probs"])
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)


def test_onehot_actions_equal_categorical():
    critic = PRDCritic(M, OBS, A)
    td = critic_input((4,))
    onehot = td.clone()
    onehot["agents", "action"] = torch.nn.functional.one_hot(td["agents", "action"], A).float()
    torch.testing.assert_close(
        critic(td)["agents", "pairwise_value"], critic(onehot)["agents", "pairwise_value"]
    )


def test_custom_group():
    td = PRDCritic(M, OBS, A, group="team")(critic_input((3,), group="team"))
    assert td["team", "pairwise_value"].shape == (3, M, M, 1)


def test_bad_inputs_name_what_is_wrong():
    critic = PRDCritic(M, OBS, A)
    td = critic_input((3,))
    wrong_agents = TensorDict(
        {"agents": td["agents"][:, :3]}, [3]
    )  # 3 agents instead of 4
    with pytest.raises(ValueError, match="n_agents=4"):
        critic(wrong_agents)
    bad_action = td.clone()
    bad_action["agents"].set("action", torch.zeros(3, M, 2), inplace=False)
    with pytest.raises(ValueError, match=r"\('agents', 'action'\): float actions must be one-hot"):
        critic(bad_action)
    with pytest.raises(ValueError, match="must be positive"):
        PRDCritic(0, OBS, A)


def test_chunked_pair_head_matches_one_shot_values_and_gradients():
    torch.manual_seed(2)
    td = critic_input((3, 4))
    results = []
    for chunk in (M * M * 128 * 100, M * M * 128):  # one chunk vs one row per chunk
        torch.manual_seed(3)
        critic = PRDCritic(M, OBS, A, hidden_dim=128, pair_chunk_elements=chunk)
        value = critic(td.clone())["agents", "pairwise_value"]
        (value**2).sum().backward()
        results.append((value, [p.grad.clone() for p in critic.parameters()]))
    torch.testing.assert_close(results[0][0], results[1][0])
    for g0, g1 in zip(results[0][1], results[1][1]):
        torch.testing.assert_close(g0, g1)


def test_fused_pair_head_gradients_match_autograd():
    from torchrl_prd.modules.prd_critic import _LeakyPairHead, _pair_head

    torch.manual_seed(4)
    R, H = 3, 5
    inputs = [
        torch.randn(R, M, H, dtype=torch.double, requires_grad=True),
        torch.randn(R, M, H, dtype=torch.double, requires_grad=True),
        torch.rand(R, M, M, dtype=torch.double, requires_grad=True),
        torch.randn(1, H, dtype=torch.double, requires_grad=True),
        torch.randn(1, dtype=torch.double, requires_grad=True),
    ]
    for slope in (0.01, 0.0):
        assert torch.autograd.gradcheck(lambda *x: _LeakyPairHead.apply(*x, slope), inputs)
        reference = _pair_head(*inputs[:3], torch.nn.LeakyReLU(slope), *inputs[3:])
        torch.testing.assert_close(_LeakyPairHead.apply(*inputs, slope), reference)


def test_other_activations_take_the_checkpointed_path():
    torch.manual_seed(5)
    td = critic_input((2, 3))
    critic = PRDCritic(M, OBS, A, embed_dim=16, hidden_dim=16, activation_class=torch.nn.Tanh)
    value = critic(td.clone())["agents", "pairwise_value"]
    a = td["agents"]
    expected = naive_values(critic.module, a["observation"], a["action"], a["probs"])
    torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-5)
    value.sum().backward()
    assert all(p.grad is not None for p in critic.parameters())


def test_null_slot_takes_mass_off_the_agents_and_keeps_the_layout():
    critic = null_critic()
    td = critic(critic_input((6,)))
    weight = td["agents", "attention_weight"]
    assert weight.shape == (6, M, M) and td["agents", "pairwise_value"].shape == (6, M, M, 1)
    column_mass = weight.sum(-2)
    assert (column_mass < 1).all() and (column_mass > 0).all()
    # the null slot's share is exactly what the agents' columns miss
    _, null_weight = critic.module._attention(critic.module.state_embed(td["agents", "observation"]))
    torch.testing.assert_close(column_mass + null_weight.squeeze(-2), torch.ones(6, M))
    # the logit offset moves mass between the null and the agents, never among agents
    with torch.no_grad():
        critic.module.null_logit.fill_(-30.0)
    weight = critic(td.clone())["agents", "attention_weight"]
    torch.testing.assert_close(weight.sum(-2), torch.ones(6, M))


def test_null_slot_parameters_get_gradients():
    critic = null_critic()
    value = critic(critic_input((3, 2)))["agents", "pairwise_value"]
    value.square().sum().backward()
    for name in ("null_key", "null_value", "null_logit"):
        grad = getattr(critic.module, name).grad
        assert grad is not None and grad.abs().sum() > 0, name


@pytest.mark.parametrize("normalizer", ["entmax15", "sparsemax"])
def test_a_null_far_ahead_takes_columns_for_good_unless_it_is_live(normalizer):
    """Past the normaliser's dead zone an uncapped null (null_floor=0) takes every column:
    the agents' weights *and* the gradients of their scores are exactly zero, so no step can
    reopen them. The live null caps its lead: the best agent keeps a weight (far below
    ε = 0.01, so the streams still leave every relevant set) and the keys and queries a
    gradient."""
    td = critic_input((4,))
    for floor in (0.0, 1e-3):
        torch.manual_seed(3)
        critic = PRDCritic(M, OBS, A, normalizer=normalizer, null_floor=floor)
        with torch.no_grad():
            critic.module.null_logit.fill_(10.0)
        out = critic(td.clone())
        out["agents", "pairwise_value"].square().sum().backward()
        weight = out["agents", "attention_weight"]
        net = critic.module
        score_grad = net.query.weight.grad.abs().sum() + net.key.weight.grad.abs().sum()
        if floor == 0:
            assert (weight == 0).all() and score_grad == 0
        else:
            assert (weight.amax(-2) > 0).all() and (weight.sum(-2) < 0.01).all()
            assert score_grad > 0


@pytest.mark.parametrize("normalizer", ["entmax15", "sparsemax"])
def test_live_null_leaves_a_lone_agent_exactly_its_floor(normalizer):
    critic = PRDCritic(1, OBS, A, normalizer=normalizer, null_floor=0.02)
    with torch.no_grad():
        critic.module.null_logit.fill_(10.0)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(5, 1, OBS, generator=g)
    weight = critic.module.attention(critic.module.state_embed(obs))
    torch.testing.assert_close(weight, torch.full((5, 1, 1), 0.02), rtol=1e-4, atol=1e-6)


def test_live_null_leaves_the_softmax_and_a_null_within_reach_untouched():
    td = critic_input((6,))
    for normalizer, logit in (("softmax", 10.0), ("entmax15", 0.5)):
        weights = []
        for floor in (0.0, 1e-3):
            torch.manual_seed(4)
            critic = PRDCritic(M, OBS, A, normalizer=normalizer, null_floor=floor)
            with torch.no_grad():
                critic.module.null_logit.fill_(logit)
            weights.append(critic(td.clone())["agents", "attention_weight"])
        torch.testing.assert_close(weights[0], weights[1])


def test_bad_null_floor_is_named():
    with pytest.raises(ValueError, match=r"null_floor must be in \[0, 0.5\), got 0.5"):
        PRDCritic(M, OBS, A, null_floor=0.5)


def test_centred_queries_leave_no_preference_shared_by_every_column():
    """With q_j − mean_j q_j the scores of agent k sum to 0 over columns j, so Σ_j log w_kj
    is the same for every agent k: no agent can be favoured by all streams at once."""
    td = critic_input((5,))
    for centred in (False, True):
        torch.manual_seed(6)
        critic = PRDCritic(M, OBS, A, center_queries=centred, **PAPER)  # log w needs w > 0
        weight = critic(td.clone())["agents", "attention_weight"]  # [5, M(k), M(j)]
        per_agent = weight.log().sum(-1)  # Σ_j log w_kj, [5, M(k)]
        spread = (per_agent - per_agent.mean(-1, keepdim=True)).abs().max()
        assert (spread < 1e-4) == centred, (centred, spread)


def sharp_critic(normalizer, null_attention=False):
    """A critic whose attention logits are large enough for a sparse normaliser to cut agents."""
    torch.manual_seed(2)
    critic = PRDCritic(M, OBS, A, embed_dim=16, hidden_dim=16, normalizer=normalizer,
                       null_attention=null_attention)
    with torch.no_grad():
        critic.module.key_norm.weight.mul_(4.0)
        critic.module.query_norm.weight.mul_(4.0)
    return critic


@pytest.mark.parametrize("null_attention", [False, True])
@pytest.mark.parametrize("normalizer", ["entmax15", "sparsemax"])
def test_sparse_normalizers_cut_agents_and_keep_the_paper_properties(normalizer, null_attention):
    critic = sharp_critic(normalizer, null_attention)
    td = critic_input((3, 5))
    out = critic(td.clone())
    weight = out["agents", "attention_weight"]
    assert (weight == 0).float().mean() > 0.2  # exact zeros: agents outside the support
    assert (weight >= 0).all()
    if null_attention:
        null = critic.module._attention(critic.module.state_embed(td["agents", "observation"]))[1]
        torch.testing.assert_close(weight.sum(-2) + null[..., 0, :], torch.ones(3, 5, M))
    else:
        torch.testing.assert_close(weight.sum(-2), torch.ones(3, 5, M))
    a = td["agents"]
    expected = naive_values(critic.module, a["observation"], a["action"], a["probs"])
    torch.testing.assert_close(out["agents", "pairwise_value"], expected, rtol=1e-5, atol=1e-5)
    base = out["agents", "pairwise_value"]
    for i in range(M):  # V_ij independent of a_i with a sparse support too
        perturbed = td.clone()
        perturbed["agents", "action"][..., i] = (td["agents", "action"][..., i] + 1) % A
        value = critic(perturbed)["agents", "pairwise_value"]
        torch.testing.assert_close(value[..., i, :, :], base[..., i, :, :])


def test_softmax_keeps_every_agent_where_sparse_normalizers_do_not():
    td = critic_input((3, 5))
    assert (sharp_critic("softmax")(td.clone())["agents", "attention_weight"] > 0).all()


def test_unknown_normalizer_is_named():
    with pytest.raises(ValueError, match="normalizer must be one of .*'softmaxx'"):
        PRDCritic(M, OBS, A, normalizer="softmaxx")


def test_defaults_are_the_measured_critic_entmax_with_a_null_slot():
    critic = PRDCritic(M, OBS, A)
    net = critic.module
    assert net.normalizer == "entmax15" and net.null_key is not None
    assert net.null_floor == 1e-3  # the live null
    td = critic(critic_input((6,)))
    _, null = net._attention(net.state_embed(td["agents", "observation"]))
    torch.testing.assert_close(td["agents", "attention_weight"].sum(-2) + null[..., 0, :],
                               torch.ones(6, M))


@pytest.mark.parametrize("normalizer", ["entmax15", "softmax"])
@pytest.mark.parametrize("hidden_dim", [None, 16])
def test_bfloat16_autocast_gives_float32_outputs_with_the_paper_properties(hidden_dim, normalizer):
    """Under autocast the layers run in bfloat16, but W is normalised in float32 and V comes
    back in float32 (GAE and the Huber loss must not run in bfloat16); V_ij still ignores a_i."""
    torch.manual_seed(7)
    critic = null_critic(normalizer, hidden_dim=hidden_dim)
    td = critic_input((3, 5))
    reference = critic(td.clone())["agents", "pairwise_value"]
    with torch.autocast("cpu", torch.bfloat16):
        out = critic(td.clone())
        net = critic.module
        _, null = net._attention(net.state_embed(td["agents", "observation"]))
        perturbed = []
        for i in range(M):
            moved = td.clone()
            moved["agents", "action"][..., i] = (td["agents", "action"][..., i] + 1) % A
            perturbed.append(critic(moved)["agents", "pairwise_value"])
    value, weight = out["agents", "pairwise_value"], out["agents", "attention_weight"]
    assert value.dtype == weight.dtype == null.dtype == torch.float32
    torch.testing.assert_close(weight.sum(-2) + null[..., 0, :], torch.ones(3, 5, M), atol=1e-5,
                               rtol=0)
    # bfloat16 keeps ~3 significant digits per layer
    assert (value - reference).abs().max() < 2e-2 * reference.abs().max()
    for i, moved in enumerate(perturbed):
        torch.testing.assert_close(moved[..., i, :, :], value[..., i, :, :], atol=1e-6, rtol=0)
        others = [k for k in range(M) if k != i]
        assert (moved[..., others, :, :] - value[..., others, :, :]).abs().max() > 1e-4
    value.square().sum().backward()
    for name, parameter in critic.named_parameters():
        assert parameter.dtype == parameter.grad.dtype == torch.float32, name
        assert parameter.grad.abs().sum() > 0, name


def test_defaults_are_the_recipe_and_paper_is_the_softmax_critic():
    recipe = PRDCritic(M, OBS, A).module
    assert isinstance(recipe.head, torch.nn.Linear)  # the linear head
    assert recipe.normalizer == "entmax15" and recipe.null_key is not None
    assert recipe.center_queries and isinstance(recipe.key_norm, torch.nn.LayerNorm)
    paper = PRDCritic.paper(M, OBS, A)
    net = paper.module
    assert net.normalizer == "softmax" and net.null_key is None and not net.center_queries
    assert isinstance(net.key_norm, torch.nn.Identity) and isinstance(net.head, torch.nn.Linear)
    weight = paper(critic_input((2, 3)))["agents", "attention_weight"]
    torch.testing.assert_close(weight.sum(-2), torch.ones(2, 3, M))  # columns sum to 1
    assert (weight > 0).all()  # a softmax: no exact zeros
    assert PRDCritic.paper(M, OBS, A, hidden_dim=8).module.head[0].out_features == 8


@pytest.mark.parametrize("bias", [True, False])
def test_narrow_linear_matches_linear_with_its_gradients(bias):
    # the critic's narrow layers (observations, actions) form their weight gradient as (xᵀ g)ᵀ
    from torchrl_prd.modules.prd_critic import _narrow_linear

    layer = torch.nn.Linear(5, 16, bias=bias).double()
    x = torch.randn(3, 7, 5, dtype=torch.double, requires_grad=True)
    torch.autograd.gradcheck(lambda x, w: _narrow_linear(x, layer), (x, layer.weight))
    grad = torch.randn(3, 7, 16, dtype=torch.double)
    ours = torch.autograd.grad(_narrow_linear(x, layer), [x, *layer.parameters()], grad)
    theirs = torch.autograd.grad(layer(x), [x, *layer.parameters()], grad)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b)
