"""Training checks at CPU scale (``-m slow``): PRD's mechanism engages with the defaults."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from torchrl_prd.analysis.runs import read_scalar

ROOT = Path(__file__).resolve().parents[1]
CPU_SCALE = [
    "collector.iterations=120",
    "collector.num_envs=32",
    "algorithm.relevance_threshold.episodes=1280",
    "checkpoint.interval=0",
    "eval.interval=0",
    "progress_bar=false",
]

pytestmark = pytest.mark.slow


def final_mean(run: Path, metric: str, fraction: float = 0.1) -> float:
    """Mean of the last ``fraction`` of a logged metric's points (docs/results.md's "final")."""
    _, values = read_scalar(run, metric)
    return float(values[-max(1, int(len(values) * fraction)):].mean())


def train_on_one_thread(train, cfg) -> None:
    """Train with one thread, as the documented runs: the thread count changes how reductions
    round, and so the trajectory."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(cfg)
    finally:
        torch.set_num_threads(threads)


def test_default_prd_ac_recovers_paired_agents_relevant_sets(train, tmp_path, monkeypatch):
    """3 840 episodes on paired agents (M = 8) with the default ActionTestRelevance: every
    stream keeps its partner and the test ranks the partners above every other pair.

    With one thread, as the documented runs, seeds 0-4 ended at recall 1.00, influence and
    evidence AUC 1.00 and precision 1.00, 1.00, 0.95, 1.00, 1.00 (docs/results.md, four
    critic steps per batch; with width 1 and 16 critic steps, 0.84, 0.54, 0.99, 1.00, 1.00).
    One thread pins the trajectory: at two threads the reductions round differently.
    """
    monkeypatch.chdir(tmp_path)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("prd_ac", overrides=["+task=paired_agents", "task.n_agents=8", *CPU_SCALE])
    train_on_one_thread(train, cfg)
    assert final_mean(tmp_path, "train/relevance/recall") >= 0.95
    assert final_mean(tmp_path, "train/relevance/influence_auc") >= 0.95
    assert final_mean(tmp_path, "train/relevance/evidence_auc") >= 0.95
    assert final_mean(tmp_path, "train/relevance/precision") >= 0.9
    assert final_mean(tmp_path, "train/value_out_of_range") < 0.05


def test_embedded_default_climbs_as_the_readme_says_and_holds(train, tmp_path, monkeypatch):
    """``python examples/prd_ac.py`` (4 paired agents, 300 iterations): the README's curve.

    On the development machine: −0.68 in the first batch, 3.4–3.7 over the last 10 %, the
    15-iteration moving average at most 0.2 below its running peak at any point.
    """
    monkeypatch.chdir(tmp_path)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("prd_ac", overrides=["checkpoint.interval=0", "progress_bar=false"])
    train(cfg)
    _, reward = read_scalar(tmp_path, "train/episode_reward")
    assert len(reward) == 300
    assert reward[:5].mean() < 0.5
    assert final_mean(tmp_path, "train/episode_reward") >= 3.0
    smoothed = np.convolve(reward, np.ones(15) / 15, mode="valid")
    drawdown = np.maximum.accumulate(smoothed) - smoothed  # below the best so far
    assert drawdown.max() <= 0.6, f"the curve fell by {drawdown.max():.2f} after rising"


def test_the_action_test_finds_factorys_supply_chain(train, tmp_path, monkeypatch):
    """3 840 episodes on factory (M = 9) with the default ActionTestRelevance: the evidence
    ranks every supplier of an assembler above every other pair, where the attention's AUC is
    0.47-0.88. With one thread, as the documented runs, and today's defaults, seed 0 ended at
    evidence AUC 1.00 and recall 1.00; seeds 0-4 at 0.53-1.00, two of them losing part of
    the chain late as its evidence fades (docs/results.md, four critic steps per batch). One
    thread pins the trajectory: at two, seed 0's reductions round differently (with the
    recipe of its day and without hold it then ended at AUC 0.90, recall 0.33)."""
    monkeypatch.chdir(tmp_path)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("prd_ac", overrides=["+task=factory", *CPU_SCALE])
    train_on_one_thread(train, cfg)
    assert final_mean(tmp_path, "train/relevance/evidence_auc") >= 0.95
    assert final_mean(tmp_path, "train/relevance/recall") >= 0.9


def test_the_learned_effect_finds_paired_agents_partners(train, tmp_path, monkeypatch):
    """3 840 episodes on paired agents (M = 8) with ActionEffectRelevance
    (algorithm=prd_ac_effect): the held-out test of the network's effects ranks the partners
    above nearly every other pair and the gate keeps them. This run ended at evidence AUC 0.98
    and recall 1.00 (the documented seeds 0-2: docs/results.md, a learned action effect). One
    thread, as the documented runs."""
    monkeypatch.chdir(tmp_path)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("prd_ac", overrides=["+task=paired_agents", "task.n_agents=8",
                                            "algorithm=prd_ac_effect", *CPU_SCALE])
    train_on_one_thread(train, cfg)
    assert final_mean(tmp_path, "train/relevance/evidence_auc") >= 0.95
    assert final_mean(tmp_path, "train/relevance/recall") >= 0.95
