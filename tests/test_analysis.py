"""Analysis tools on hand-built data: gradient variance per credit mode, relevant-set recovery."""
from __future__ import annotations

import csv
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from conftest import (
    load_example,
    make_actor,
    make_batch,
    naive_pairwise_gae,
    PerAgentLogits,
    stub_critic,
    StubPairwiseCritic,
)
from omegaconf import OmegaConf

from torchrl_prd import PRDLoss
from torchrl_prd.analysis import (
    attention_recovery,
    checkpoint_gradient_variance,
    collect_episodes,
    gradient_variance_statistics,
    per_episode_policy_gradients,
    policy_gradient_variance,
    relevant_set_precision_recall,
    run_checkpoints,
)
from torchrl_prd.envs import make_env

ROOT = Path(__file__).resolve().parents[1]
M, OBS, A = 3, 4, 5
GAMMA, LMBDA, CRITIC_LMBDA = 0.9, 0.7, 0.5
EPS = 0.01
# columns (reward streams j) sum to 1; w[0, 1] and w[2, 0] fall below ε
W = torch.tensor([[0.70, 0.004, 0.60], [0.296, 0.50, 0.395], [0.004, 0.496, 0.005]])


def build_loss(weight=W, mode="prd", threshold=EPS, n_agents=M):
    loss = PRDLoss.paper(  # the paper's gate w_ij > ε, which expected_gate writes out
        make_actor(PerAgentLogits(n_agents, A)), stub_critic(weight, A), mode=mode,
        relevance_threshold=threshold,
    )
    loss.make_value_estimator(gamma=GAMMA, lmbda=LMBDA, critic_lmbda=CRITIC_LMBDA)
    return loss


def expected_gate(weight, mode, eps=EPS):
    n = weight.shape[-1]
    return {
        "prd": (weight > eps).double(),
        "prd_soft": (weight / weight.amax(0, keepdim=True)).double(),
        "shared": torch.ones(n, n, dtype=torch.double),
        "greedy": torch.eye(n, dtype=torch.double),
    }[mode]


def analytic_episode_gradients(loss, td, gate):
    """``[E, M·A]`` actor gradients of ``-mean_{t,i} log π_i(a) A_i`` by the softmax formula.

    Advantages from the explicit per-pair GAE loops; ``∂ log π_i(a) / ∂ logits_i =
    onehot(a) - π_i`` for a per-agent-logit actor.
    """
    E, T = td.shape
    logits = loss.actor_network_params["module", "0", "module", "logits"].detach().double()
    probs = logits.softmax(-1)  # [M, A]
    value = StubPairwiseCritic.values(td["agents", "observation"])
    next_value = StubPairwiseCritic.values(td["next", "agents", "observation"])
    grads = []
    for e in range(E):
        adv, _ = naive_pairwise_gae(
            value[e], next_value[e], td["next", "agents", "reward"][e], td["next", "done"][e],
            td["next", "terminated"][e], GAMMA, LMBDA, CRITIC_LMBDA,
        )
        agent_adv = (gate * adv.squeeze(-1).double()).sum(-1)  # [T, M]: Σ_j g_ij Â_ij
        onehot = torch.nn.functional.one_hot(td["agents", "action"][e], A).double()
        score = onehot - probs  # [T, M, A]
        n = td["agents", "action"][e].numel()
        grads.append(-(score * agent_adv[..., None]).sum(0).reshape(-1) / n)
    return torch.stack(grads)


# -- policy-gradient variance --------------------------------------------------------------


@pytest.mark.parametrize("mode", ["prd", "prd_soft", "shared", "greedy"])
def test_trace_of_covariance_matches_explicit_per_episode_gradients(mode):
    torch.manual_seed(0)
    loss = build_loss()
    td = make_batch((6, 5), M, OBS, A, seed=1)
    res = policy_gradient_variance(loss, td, modes=(mode,), return_gradients=True)[mode]
    naive = analytic_episode_gradients(loss, td, expected_gate(W, mode))
    torch.testing.assert_close(res.gradients.double(), naive, rtol=1e-5, atol=1e-7)
    # naive statistics: full covariance matrix, its trace; norms from explicit loops
    assert res.num_estimates == 6
    assert res.trace_covariance == pytest.approx(torch.cov(naive.T).trace().item(), rel=1e-5)
    assert res.mean_squared_norm == pytest.approx(
        sum(g.dot(g).item() for g in naive) / len(naive), rel=1e-5
    )
    assert res.mean_gradient_norm == pytest.approx(naive.mean(0).norm().item(), rel=1e-5)
    assert res.variance == res.trace_covariance
    assert res.relevant_set_size == pytest.approx(expected_gate(W, mode).sum(-1).mean().item())


def test_statistics_identities():
    g = torch.randn(10, 7, generator=torch.Generator().manual_seed(0))
    stats = gradient_variance_statistics(g)
    # E/(E-1) (E[||g||²] - ||E g||²) is the unbiased trace of the covariance
    biased = stats["mean_squared_norm"] - stats["mean_gradient_norm"] ** 2
    assert stats["trace_covariance"] == pytest.approx(biased * 10 / 9, rel=1e-9)
    assert gradient_variance_statistics(torch.ones(5, 3))["trace_covariance"] == 0
    with pytest.raises(ValueError, match="E >= 2"):
        gradient_variance_statistics(g[:1])
    with pytest.raises(ValueError, match=r"\[E, P\]"):
        gradient_variance_statistics(g.flatten())


def test_prd_has_lower_variance_when_other_streams_are_pure_noise():
    """Agents' rewards are independent noise and each stream attends to its own agent only:
    PRD keeps one stream per agent, Shared sums M of them, so its variance is ~M times larger."""
    n = 4
    weight = torch.eye(n)  # w_ij = 1[i = j]
    loss = build_loss(weight, n_agents=n)
    td = make_batch((40, 8), n, OBS, A, seed=3)
    res = policy_gradient_variance(loss, td, modes=("prd", "shared", "greedy"))
    assert 2 < res["shared"].trace_covariance / res["prd"].trace_covariance < 2 * n
    # with one-hot attention the PRD relevant set is the agent itself: PRD == Greedy
    assert res["prd"].trace_covariance == res["greedy"].trace_covariance
    assert [res[m].relevant_set_size for m in ("prd", "shared", "greedy")] == [1, n, 1]
    # and every result reports the ε it used
    assert all(r.relevance_threshold == pytest.approx(EPS) for r in res.values())


def test_identical_results_when_modes_coincide():
    # all weights > 0: with ε = 0 the PRD gate keeps every stream, i.e. Shared-AC
    weight = torch.full((M, M), 1.0 / M)
    weight[0] = torch.tensor([0.02, 0.5, 0.9])
    weight = weight / weight.sum(0, keepdim=True)
    loss = build_loss(weight)
    td = make_batch((5, 6), M, OBS, A, ends={2: True}, seed=2)
    res = policy_gradient_variance(
        loss, td, modes=("prd", "shared"), relevance_threshold=0.0, return_gradients=True
    )
    assert torch.equal(res["prd"].gradients, res["shared"].gradients)
    assert res["prd"].trace_covariance == res["shared"].trace_covariance
    assert res["prd"].mean_gradient_norm == res["shared"].mean_gradient_norm
    # a larger ε prunes w[0, 0] and changes PRD only
    pruned = policy_gradient_variance(loss, td, relevance_threshold=0.05, return_gradients=True)
    assert torch.equal(pruned["shared"].gradients, res["shared"].gradients)
    assert not torch.equal(pruned["prd"].gradients, res["prd"].gradients)


def test_mode_and_threshold_are_restored_also_on_error():
    loss = build_loss(mode="greedy", threshold=0.02)
    td = make_batch((3, 4), M, OBS, A)
    policy_gradient_variance(loss, td, modes=("prd", "shared"), relevance_threshold=0.3)
    assert loss.mode == "greedy"
    assert loss.relevance_threshold.item() == pytest.approx(0.02)
    broken = td.clone()
    del broken["next", "agents", "reward"]
    with pytest.raises(KeyError):
        policy_gradient_variance(loss, broken, relevance_threshold=0.3)
    assert loss.mode == "greedy"
    assert loss.relevance_threshold.item() == pytest.approx(0.02)


def test_input_is_not_modified_and_actor_grads_untouched():
    loss = build_loss()
    td = make_batch((3, 4), M, OBS, A)
    keys = set(td.keys(True, True))
    policy_gradient_variance(loss, td)
    assert set(td.keys(True, True)) == keys
    assert all(p.grad is None for p in loss.parameters())


def test_episodes_are_cut_after_their_first_done():
    # rows hold an episode terminated at t=2 and the start of the next one (auto-reset)
    loss = build_loss()
    td = make_batch((4, 7), M, OBS, A, ends={2: True}, seed=5)
    whole = per_episode_policy_gradients(loss, td)
    first = per_episode_policy_gradients(loss, td[:, :3])
    torch.testing.assert_close(whole, first)


def test_bad_arguments():
    loss = build_loss()
    td = make_batch((3, 4), M, OBS, A)
    with pytest.raises(ValueError, match="modes"):
        policy_gradient_variance(loss, td, modes=("prd", "coma"))
    with pytest.raises(ValueError, match="modes"):
        policy_gradient_variance(loss, td, modes=())
    with pytest.raises(ValueError, match=">= 0"):
        policy_gradient_variance(loss, td, relevance_threshold=-0.1)
    with pytest.raises(ValueError, match=r"\[E, T\]"):
        policy_gradient_variance(loss, td[0])
    with pytest.raises(ValueError, match=r"E >= 2"):
        policy_gradient_variance(loss, td[:1])
    with pytest.raises(ValueError, match=r"\[E, T\]"):
        per_episode_policy_gradients(loss, make_batch((2, 2, 4), M, OBS, A))


def test_collect_episodes_is_seeded_samples_and_keeps_the_callers_rng():
    env = make_env("paired_agents", num_envs=3, seed=0, max_steps=4, n_agents=2)
    actor = make_actor(PerAgentLogits(2, 5))
    state = torch.get_rng_state()
    a = collect_episodes(env, actor, 4, seed=7)
    assert torch.equal(torch.get_rng_state(), state)
    b = collect_episodes(env, actor, 4, seed=7)
    c = collect_episodes(env, actor, 4, seed=8)
    assert a.shape == (3, 4)
    assert torch.equal(a["agents", "action"], b["agents", "action"])
    assert torch.equal(a["agents", "observation"], b["agents", "observation"])
    assert not torch.equal(a["agents", "action"], c["agents", "action"])
    # sampled, not the mode: near-uniform logits give more than one action per agent
    assert all(a["agents", "action"][..., i].unique().numel() > 1 for i in range(2))
    with pytest.raises(ValueError, match="one batch dim"):
        collect_episodes(SimpleNamespace(batch_dims=2, batch_size=(2, 3)), actor, 4)


# -- the Fig. 4 command on a hand-made run (no training) -----------------------------------


@pytest.fixture
def fake_run(tmp_path):
    """A run dir with a Shared-AC config and three checkpoints of random parameters (the
    attention's relevance: random weights prune streams, an action test without evidence
    would not)."""
    from hydra import compose, initialize_config_dir

    from torchrl_prd.training import make_actor as build_actor, make_loss, make_task_env
    from torchrl_prd.training import save_checkpoint

    overrides = [
        "algorithm=shared_ac", "algorithm.relevance.estimator=attention", "task.n_agents=2", "task.max_steps=4", "model.actor_cells=[8]",
        "model.prd_critic.embed_dim=8", "model.coma_critic.num_cells=[8]",
    ]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("prd_ac", overrides=overrides)
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    OmegaConf.save(cfg, run / ".hydra" / "config.yaml")
    env = make_task_env(cfg, num_envs=2, seed=0)
    loss = make_loss(cfg, env, build_actor(cfg, env))
    for iteration in (1, 2, 3):
        torch.manual_seed(iteration)
        loss.load_state_dict(make_loss(cfg, env, build_actor(cfg, env)).state_dict())
        name = "last.pt" if iteration == 3 else f"iteration{iteration}.pt"
        save_checkpoint(
            run / "checkpoints" / name, loss=loss.state_dict(), iteration=iteration,
            episodes=10 * iteration,
        )
    return run


def test_run_checkpoints_orders_and_dedupes(fake_run):
    assert [p.name for p in run_checkpoints(fake_run)] == [
        "iteration1.pt", "iteration2.pt", "last.pt"
    ]
    # last.pt at an iteration that already has its own checkpoint is not measured twice
    (fake_run / "checkpoints" / "last.pt").rename(fake_run / "checkpoints" / "iteration3.pt")
    (fake_run / "checkpoints" / "iteration10.pt").write_bytes(b"")  # sorted numerically
    assert [p.name for p in run_checkpoints(fake_run)] == [
        "iteration1.pt", "iteration2.pt", "iteration3.pt", "iteration10.pt"
    ]


def test_checkpoint_gradient_variance_loads_each_checkpoint(fake_run):
    out = checkpoint_gradient_variance(fake_run, episodes=3, relevance_threshold=0.6)
    assert [(p.iteration, p.episodes) for p in out] == [(1, 10), (2, 20), (3, 30)]
    for point in out:
        assert set(point.results) == {"prd", "shared"}
        assert all(r.num_estimates == 3 for r in point.results.values())
        assert all(math.isfinite(r.trace_covariance) for r in point.results.values())
        # ε = 0.6 > 1/M: PRD prunes streams, so the estimators differ
        assert point.results["prd"].trace_covariance != point.results["shared"].trace_covariance
    # different parameters per checkpoint
    assert out[0].results["shared"].trace_covariance != out[1].results["shared"].trace_covariance
    with pytest.raises(FileNotFoundError, match="not a training run"):
        checkpoint_gradient_variance(fake_run / "checkpoints")


def test_grad_variance_command_writes_csv_and_png(fake_run, tmp_path):
    module = load_example("grad_variance")
    out = tmp_path / "fig4"
    module.main([str(fake_run), "--episodes", "3", "--threshold", "0.01", "--out", str(out)])
    with open(out / "grad_variance.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert {"iteration", "episodes", "var_prd", "var_shared", "ratio"} <= set(rows[0])
    for r in rows:
        assert float(r["ratio"]) == pytest.approx(float(r["var_shared"]) / float(r["var_prd"]))
    assert (out / "grad_variance.png").stat().st_size > 0


# -- relevant-set precision / recall -------------------------------------------------------


def test_precision_recall_on_hand_built_matrices():
    influence = torch.tensor([[1, 1, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.bool)
    # keeps the diagonal, (0, 1) and a false (2, 0): tp = 4 of kept 5, of real 4
    relevant = torch.tensor([[1, 1, 0], [0, 1, 0], [1, 0, 1]], dtype=torch.bool)
    assert relevant_set_precision_recall(relevant, influence) == (4 / 5, 1.0)
    # only the diagonal: tp = 3 of kept 3, of real 4
    assert relevant_set_precision_recall(torch.eye(3, dtype=torch.bool), influence) == (1.0, 0.75)
    # pooled over a batch [2, 3, 3] against one graph: tp = 4 + 3, kept 5 + 3, real 4 + 4
    batch = torch.stack([relevant, torch.eye(3, dtype=torch.bool)])
    assert relevant_set_precision_recall(batch, influence) == (7 / 8, 7 / 8)
    # non-bool inputs are read as masks
    assert relevant_set_precision_recall(relevant.int(), influence.float()) == (4 / 5, 1.0)


def test_precision_recall_empty_denominators_are_nan():
    influence = torch.eye(3, dtype=torch.bool)
    nothing = torch.zeros(3, 3, dtype=torch.bool)
    precision, recall = relevant_set_precision_recall(nothing, influence)
    assert math.isnan(precision) and recall == 0.0
    precision, recall = relevant_set_precision_recall(influence, nothing)
    assert precision == 0.0 and math.isnan(recall)
    precision, recall = relevant_set_precision_recall(nothing, nothing)
    assert math.isnan(precision) and math.isnan(recall)


def test_precision_recall_shape_errors():
    with pytest.raises(ValueError, match=r"\[M, M\]"):
        relevant_set_precision_recall(torch.ones(3, 3, dtype=torch.bool), torch.ones(4, 4))
    with pytest.raises(ValueError, match=r"\[M, M\]"):
        relevant_set_precision_recall(torch.ones(3, 4, dtype=torch.bool), torch.ones(3, 4))


def naive_attention_recovery(weight, influence):
    """Per-sample, per-column (and per-pair) loops of :func:`attention_recovery`'s statistics."""
    mass, hits, uninfluenced = [], [], []
    for w in weight.reshape(-1, *weight.shape[-2:]):
        for j in range(w.shape[-1]):
            influencers = [i for i in range(w.shape[-2]) if influence[i, j]]
            if influencers:
                mass.append(sum(w[i, j].item() for i in influencers))
                hits.append(float(int(w[:, j].argmax()) in influencers))
            else:
                uninfluenced.append(w[:, j].sum().item())
    mean = lambda xs: sum(xs) / len(xs) if xs else math.nan  # noqa: E731
    pairs = [(w[i, j].item(), bool(influence[i, j]))
             for w in weight.reshape(-1, *weight.shape[-2:])
             for i in range(w.shape[-2]) for j in range(w.shape[-1])]
    wins = [float(p > n) + 0.5 * float(p == n)
            for p, p_in in pairs if p_in for n, n_in in pairs if not n_in]
    return {"influencer_mass": mean(mass), "top1_accuracy": mean(hits),
            "uninfluenced_mass": mean(uninfluenced), "influence_auc": mean(wins)}


def test_attention_recovery_matches_a_loop():
    g = torch.Generator().manual_seed(0)
    # column 2 has no influencer; columns sum to less than 1 (a null slot took the rest)
    influence = torch.tensor([[1, 0, 0, 1], [1, 1, 0, 0], [0, 0, 0, 1], [0, 1, 0, 0]]).bool()
    weight = torch.softmax(torch.randn(5, 2, 5, 4, generator=g), -2)[..., :4, :]
    weight[0, 0, 1:3] = 0.0  # exact zeros, as entmax gives: ties across both classes
    out = attention_recovery(weight, influence)
    expected = naive_attention_recovery(weight, influence)
    assert out.keys() == expected.keys()
    for name in out:
        assert out[name] == pytest.approx(expected[name], abs=1e-6), name


def test_attention_recovery_on_hand_built_attention():
    influence = torch.tensor([[1, 0, 0], [1, 1, 0], [0, 0, 0]]).bool()  # column 2: nobody
    # column 0 puts 0.3 + 0.5 on its influencers but its argmax (0.5) is one of them;
    # column 1 puts 0.2 on its influencer and its argmax on agent 2 (wrong)
    weight = torch.tensor([[0.3, 0.0, 0.1], [0.5, 0.2, 0.1], [0.2, 0.8, 0.3]])
    out = attention_recovery(weight, influence)
    assert out["influencer_mass"] == pytest.approx((0.8 + 0.2) / 2)
    assert out["top1_accuracy"] == pytest.approx(0.5)
    assert out["uninfluenced_mass"] == pytest.approx(0.5)
    # influencers' weights 0.3 0.5 0.2 against 0 0.1 0.1 0.2 0.8 0.3: 4.5 + 5 + 3.5 wins of 18
    assert out["influence_auc"] == pytest.approx(13 / 18)
    every = attention_recovery(weight, torch.ones(3, 3, dtype=torch.bool))
    assert math.isnan(every["uninfluenced_mass"]) and math.isnan(every["influence_auc"])
    separated = attention_recovery(influence.float(), influence)
    assert separated["influence_auc"] == 1.0
    assert attention_recovery(1.0 - influence.float(), influence)["influence_auc"] == 0.0
    broken = weight.clone()
    broken[0, 0] = math.nan
    assert math.isnan(attention_recovery(broken, influence)["influence_auc"])
    with pytest.raises(ValueError, match=r"\[M, M\]"):
        attention_recovery(weight, torch.ones(4, 4))


def test_variants_of_one_scenario_are_different_experiments():
    from omegaconf import OmegaConf

    from torchrl_prd.analysis.runs import task_label

    def cfg(kwargs):
        return OmegaConf.create({"task": {"name": "collision_v3", "kwargs": kwargs}})

    assert task_label(cfg({})) == "collision_v3"
    assert task_label(cfg({"reward_index": "name_digit", "n_teams": 3})) == (
        "collision_v3 (n_teams=3, reward_index=name_digit)"
    )
    assert task_label(cfg({"n_teams": 3})) != task_label(cfg({"n_teams": 3, "reward_index": "x"}))
