"""examples/evaluate.py end to end on a tiny run trained here: metrics, GIF, arrows, errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from conftest import load_example, tiny_config

from torchrl_prd.training import load_checkpoint, make_task_env, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def evaluate():
    return load_example("evaluate")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A PRD-AC run of two tiny iterations (2 paired agents, 5-step episodes)."""
    path = tmp_path_factory.mktemp("run")
    with pytest.MonkeyPatch.context() as monkeypatch:
        monkeypatch.chdir(path)  # the run writes checkpoints/ and logs/ where it starts
        load_example("prd_ac").train(tiny_config())
    return path


def test_evaluate_prints_metrics_and_writes_the_gif(evaluate, run_dir, tmp_path, capsys):
    gif = tmp_path / "episode.gif"
    metrics = evaluate.main(
        [str(run_dir), "--episodes", "3", "--gif", str(gif), "--env-index", "2"]
    )
    out = capsys.readouterr().out
    assert "paired_agents (M = 2) prd_ac" in out and "3 deterministic episodes of 5 steps" in out
    assert f"{metrics['eval/episode_reward']:.4f}" in out
    saved = load_checkpoint(run_dir / "checkpoints" / "last.pt")["loss"]
    epsilon = float(saved["relevance_threshold"])  # the run's ε when it stopped
    for name in ("team reward per episode", "collisions", "at_goal", f"r_ij > ε = {epsilon:.4g}"):
        assert name in out
    assert np.isfinite(metrics["eval/episode_reward"])
    with Image.open(gif) as frames:
        assert frames.n_frames == 5 + 1  # the reset and the state after every step
    # greedy play is reproducible, and the seed changes the spawns
    again = evaluate.main([str(run_dir), "--episodes", "3"])
    other = evaluate.main([str(run_dir), "--episodes", "3", "--seed", "1"])
    assert again == metrics and other != metrics


def test_the_checkpoint_actor_is_loaded(evaluate, run_dir):
    run, checkpoint = evaluate.load_run(run_dir)
    saved = load_checkpoint(run_dir / "checkpoints" / "last.pt")["loss"]
    for name, value in run.actor.state_dict().items():
        assert torch.equal(value, saved[f"actor_network_params.{name}"]), name
    # the final state (iteration2.pt and last.pt hold the same one)
    assert checkpoint.parent == run_dir / "checkpoints" and run.episodes == 6
    # an interrupted run (no last.pt) falls back to its latest iteration
    interrupted = run_dir.parent / "interrupted"
    (interrupted / "checkpoints").mkdir(parents=True)
    for iteration in (2, 10, 9):
        save_checkpoint(interrupted / "checkpoints" / f"iteration{iteration}.pt",
                        **load_checkpoint(run_dir / "checkpoints" / "last.pt"))
    assert evaluate.load_run(interrupted)[1].name == "iteration10.pt"


def test_gif_frames_show_the_critics_relevant_sets(evaluate, run_dir, tmp_path):
    gif = tmp_path / "episode.gif"
    evaluate.main([str(run_dir), "--episodes", "2", "--gif", str(gif), "--env-index", "1"])
    with Image.open(gif) as frames:
        first = np.asarray(frames.convert("RGB"), dtype=int)
    # the reset state evaluate.py saw, drawn with and without the relevant sets w_ij > ε
    run, _ = evaluate.load_run(run_dir)
    torch.manual_seed(0)
    env = make_task_env(run.cfg, num_envs=2, seed=0)
    state = env.reset()
    relevant = run.loss.relevant_set(state)[1]
    assert relevant.any()
    with_arrows = env.render(env_index=1, relevant=relevant).astype(int)
    without = env.render(env_index=1).astype(int)
    assert np.abs(first - with_arrows).mean() < 2  # GIF palette quantisation only
    assert np.abs(first - without).mean() > 2 * np.abs(first - with_arrows).mean()


def test_a_run_without_attention_critic_gets_no_arrows(evaluate, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    load_example("prd_ac").train(tiny_config("algorithm=coma"))
    gif = tmp_path / "coma.gif"
    evaluate.main([str(tmp_path), "--episodes", "2", "--gif", str(gif)])
    out = capsys.readouterr().out
    assert "coma" in out and f"wrote {gif}: 6 frames of episode 0\n" in out
    with Image.open(gif) as frames:
        assert frames.n_frames == 6


def test_stochastic_play_samples(evaluate, run_dir):
    greedy = [evaluate.main([str(run_dir), "--episodes", "4", "--seed", "3"]) for _ in range(2)]
    sampled = evaluate.main([str(run_dir), "--episodes", "4", "--seed", "3", "--stochastic"])
    assert greedy[0] == greedy[1] != sampled


def test_bad_paths_fail_in_one_line(evaluate, run_dir, tmp_path):
    not_a_checkpoint = tmp_path / "notes.txt"
    not_a_checkpoint.write_text("hello")
    foreign = tmp_path / "weights.pt"
    torch.save({"weight": torch.zeros(2)}, foreign)
    (tmp_path / "empty_run").mkdir()
    cases = {
        tmp_path / "missing": "no such checkpoint file or run directory",
        tmp_path / "empty_run": "holds no checkpoint",
        not_a_checkpoint: "is not a checkpoint",
        foreign: "is not a training checkpoint",
    }
    for path, message in cases.items():
        with pytest.raises(SystemExit) as exit_info:
            evaluate.main([str(path)])
        text = str(exit_info.value.code)
        assert message in text and str(path) in text and "\n" not in text, text
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main([str(run_dir), "--episodes", "2", "--env-index", "2"])
    assert exit_info.value.code == 2  # argparse's usage error


def test_load_policy_gives_the_trained_actor_ready_to_act(run_dir):
    from torchrl_prd import load_policy
    from torchrl_prd.envs import make_env
    from torchrl_prd.training import stored_config

    actor = load_policy(run_dir)
    saved = load_checkpoint(run_dir / "checkpoints" / "last.pt")["loss"]
    for name, value in actor.state_dict().items():
        assert torch.equal(value, saved[f"actor_network_params.{name}"]), name
    task = stored_config(run_dir / "checkpoints" / "last.pt").task
    env = make_env(task.name, num_envs=3, max_steps=task.max_steps, seed=0,
                   n_agents=task.n_agents, **task.kwargs)
    data = env.rollout(task.max_steps, actor)
    assert data["agents", "action"].shape == (3, task.max_steps, task.n_agents)
    with pytest.raises(ValueError, match="no such checkpoint file or run directory"):
        load_policy(run_dir / "missing")
