"""One run built and restored: the loop's schedules and followers, and checkpoint round trips."""
from __future__ import annotations

import pytest
import torch
from conftest import tiny_config
from omegaconf import OmegaConf

from torchrl_prd.objectives import relevant_pairs
from torchrl_prd.objectives.relevance import attention_recovery
from torchrl_prd.training import (
    build,
    CheckpointError,
    ConfigError,
    find_checkpoint,
    relevance_metrics,
    restore,
    TrainingRun,
)

def collect(run: TrainingRun, batches: int) -> list:
    data = iter(run.collector)
    return [next(data) for _ in range(batches)]


def params(tensors) -> list[torch.Tensor]:
    return [t.detach().clone() for t in tensors.values(True, True)]


def test_epsilon_advances_per_episode_not_per_batch():
    # 3 episodes per batch: after 2 batches ε has covered 6 of its 10 episodes
    run = build(tiny_config("algorithm.relevance_threshold.episodes=10"))
    for data in collect(run, 2):
        run.update(data)
    assert run.episodes == 6 and run.updater.schedules[0].step_count == 6
    assert float(run.loss.relevance_threshold) == pytest.approx(0.01 * 6 / 10)


def test_the_relative_threshold_reaches_the_loss_and_the_logged_sets(tmp_path):
    run = build(tiny_config("algorithm.relevance_threshold.relative=0.95",
                            "algorithm.relevance_threshold.start=0.01",
                            "algorithm.relevance.estimator=attention"))  # ρ on the weights
    assert run.loss.relative_threshold == 0.95
    assert build(tiny_config()).loss.relative_threshold == 0.2  # conf/algorithm/prd_ac.yaml
    (data,) = collect(run, 1)
    weight = run.loss.attention_weight(data)
    expected = relevant_pairs(weight, 0.01, 0.95)
    assert not torch.equal(expected, weight > 0.01)  # ρ drops pairs that ε keeps
    M = weight.shape[-1]
    logged = relevance_metrics(run.loss, data, torch.eye(M, dtype=torch.bool))
    assert logged["train/relevance/set_size"] == pytest.approx(
        expected.float().sum(-1).mean().item())
    assert restore(run.save(tmp_path / "last.pt")).loss.relative_threshold == 0.95


def test_an_action_test_run_logs_its_evidence_beside_the_gates_relevance():
    run = build(tiny_config())  # the default estimator, the action test
    for data in collect(run, 2):
        run.update(data)
    M = data["agents", "observation"].shape[-2]
    graph = torch.eye(M, dtype=torch.bool)
    logged = relevance_metrics(run.loss, data, graph)
    evidence = run.loss.relevance_estimator.significance()
    assert logged["train/relevance/evidence_auc"] == pytest.approx(
        attention_recovery(evidence.unsqueeze(0), graph)["influence_auc"])
    assert "train/relevance/evidence_auc" not in relevance_metrics(
        build(tiny_config("algorithm=prd_ac_attention")).loss, data, graph)


def test_a_running_estimate_is_scored_once_with_the_same_metrics(monkeypatch):
    run = build(tiny_config())  # the action test: one [M, M] estimate expanded over frames
    for data in collect(run, 2):
        run.update(data)
    M = data["agents", "observation"].shape[-2]
    graph = torch.rand(M, M, generator=torch.Generator().manual_seed(0)) < 0.4
    once = relevance_metrics(run.loss, data, graph)
    expanded = run.loss.relevance(data)
    assert expanded.stride()[:2] == (0, 0)
    # the same relevance materialised on every frame: nothing to cut, the same numbers
    monkeypatch.setattr(run.loss, "relevance", lambda td: expanded.clone())
    assert relevance_metrics(run.loss, data, graph) == pytest.approx(once)


@pytest.mark.parametrize("algorithm", ["coma", "coma_indiv"])  # their target critics
def test_target_critic_moves_by_a_soft_update_after_each_update(algorithm):
    cfg = tiny_config(f"algorithm={algorithm}", "algorithm.critic_minibatch_episodes=0")
    run = build(cfg)
    tau = cfg.algorithm.target_update_tau
    (data,) = collect(run, 1)
    before = params(run.loss.target_critic_network_params)
    run.update(data)
    online = params(run.loss.critic_network_params)
    after = params(run.loss.target_critic_network_params)
    # one critic step (the joint one), then target <- (1 - tau) target + tau online
    for t0, t1, theta in zip(before, after, online):
        torch.testing.assert_close(t1, (1 - tau) * t0 + tau * theta)
    assert any(not torch.equal(t0, t1) for t0, t1 in zip(before, after))


def test_target_critic_follows_every_critic_step(monkeypatch):
    # one episode per critic minibatch: 3 critic-only steps after the joint one
    run = build(tiny_config("algorithm=coma", "algorithm.critic_minibatch_episodes=1"))
    steps = []
    monkeypatch.setattr(run.updater.target_updater, "step", lambda: steps.append(1))
    for data in collect(run, 2):
        run.update(data)
    assert len(steps) == 2 * (1 + 3)
    critic_steps = {int(s["step"]) for s in run.updater.critic_optim.state.values()}
    assert critic_steps == {len(steps)}


def assert_same_tensors(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key, value in a.items():
        if isinstance(value, dict):
            assert_same_tensors(value, b[key])
        elif isinstance(value, torch.Tensor):
            assert torch.equal(value, b[key]), key
        else:
            assert value == b[key], key


@pytest.mark.parametrize("algorithm", ["coma", "coma_indiv", "prd_ac"])
def test_restore_gives_back_the_state_of_everything_build_made(algorithm, tmp_path):
    run = build(tiny_config(f"algorithm={algorithm}"))
    for data in collect(run, 2):
        run.update(data)
    path = run.save(tmp_path / "checkpoints" / "last.pt")

    restored = restore(path)
    saved, loaded = run.state_dict(), restored.state_dict()
    assert_same_tensors(saved["loss"], loaded["loss"])  # networks, target critic, ε, coeffs
    for optim in ("actor_optim", "critic_optim"):
        assert saved[optim]["state"]  # the optimisers have stepped
        assert_same_tensors(saved[optim], loaded[optim])
    assert saved["schedules"] == loaded["schedules"]  # PRD's ε; none for COMA
    assert (restored.iteration, restored.frames, restored.episodes) == (2, 30, 6)
    assert OmegaConf.to_container(restored.cfg) == OmegaConf.to_container(run.cfg)
    # the restored actor is the trained one (its parameters are the loss's)
    observation = data.select(("agents", "observation"))
    torch.testing.assert_close(
        restored.actor(observation.clone())["agents", "logits"],
        run.actor(observation.clone())["agents", "logits"],
    )
    assert restored.collector is None  # analysis needs none


def test_restore_to_resume_restores_the_rng_and_checks_the_config(tmp_path):
    cfg = tiny_config()
    run = build(cfg)
    run.update(collect(run, 1)[0])
    path = run.save(tmp_path / "last.pt")
    rng = torch.get_rng_state()
    torch.manual_seed(123)
    resumed = restore(path, tiny_config("collector.iterations=3", "eval.interval=0"))
    assert torch.equal(torch.get_rng_state(), rng)
    assert resumed.iteration == 1 and resumed.cfg.collector.iterations == 3
    with pytest.raises(ConfigError, match=r"task.max_steps=5 \(requested 6\), "
                                          r"task.n_agents=2 \(requested 3\); resume with"):
        restore(path, tiny_config("task.n_agents=3", "task.max_steps=6"))
    with pytest.raises(ConfigError, match=r"collector.iterations=1 is not beyond the "
                                          r"checkpoint's iteration 1"):
        restore(path, tiny_config("collector.iterations=1"))


def test_paths_that_hold_no_checkpoint_say_so(tmp_path):
    (tmp_path / "notes.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="notes.pt is not a checkpoint"):
        restore(tmp_path / "notes.pt")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "weights.pt")
    with pytest.raises(CheckpointError, match="not a training checkpoint: it holds no loss"):
        restore(tmp_path / "weights.pt")
    with pytest.raises(FileNotFoundError, match="no such checkpoint file or run directory"):
        restore(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="holds no checkpoint"):
        find_checkpoint(tmp_path)


def test_checkpoint_rng_states_cover_every_generator_and_round_trip(tmp_path):
    import random

    import numpy as np

    from torchrl_prd.training import load_checkpoint, save_checkpoint, set_rng_state

    path = save_checkpoint(tmp_path / "rng.pt", loss={}, iteration=0)  # adds the RNG states
    state = load_checkpoint(path)["rng"]  # weights_only-loadable
    assert set(state) == {"torch", "cuda", "numpy", "python"}
    draws = torch.rand(3), np.random.rand(3), random.random()
    set_rng_state(state)
    again = torch.rand(3), np.random.rand(3), random.random()
    assert torch.equal(draws[0], again[0]) and (draws[1] == again[1]).all()
    assert draws[2] == again[2]
