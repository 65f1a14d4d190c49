"""The behavioural oracle: branching one agent's action finds whom it moves."""
from __future__ import annotations

import torch

from torchrl_prd.analysis.oracle import behavioural_graph, behavioural_influence
from torchrl_prd.envs import influence_graph, make_env
from torchrl_prd.objectives.relevance import attention_recovery


def random_policy(n_actions):
    def policy(td):
        td["agents", "action"] = torch.randint(n_actions, td["agents", "observation"].shape[:-1])
        return td
    return policy


def test_on_factory_only_structural_influences_move_a_return():
    """Factory's rewards follow its supply chain: a branch of agent i moves stream j only
    where the structural graph has (i, j) (exactly: the other streams' returns are equal in
    every branch), and every assembler's stream is moved by someone."""
    env = make_env("factory", num_envs=4, n_agents=9, max_steps=50, seed=0)
    n_actions = env.full_action_spec["agents", "action"].space.n
    state = torch.get_rng_state()
    influence = behavioural_influence(env, random_policy(n_actions), branch_steps=(5, 15),
                                      horizon=6)
    assert torch.equal(torch.get_rng_state(), state)  # the caller's RNG is untouched
    structural = influence_graph(env)
    assert (influence[~structural] == 0).all()
    assert (influence[:, structural.any(0)].amax(0) > 0).all()  # every paid stream is moved
    graph = behavioural_graph(influence, tolerance=0.0)
    assert not (graph & ~structural).any()
    assert attention_recovery(influence.unsqueeze(0), structural)["influence_auc"] > 0.5


def test_the_graph_is_a_share_of_each_streams_strongest_influence():
    influence = torch.tensor([[1.0, 0.0, 0.2], [0.04, 0.5, 0.0], [0.0, 0.0, 0.0]])
    expected = torch.tensor([[True, False, True], [False, True, False], [False, False, False]])
    assert torch.equal(behavioural_graph(influence, tolerance=0.05), expected)


def test_the_example_grades_a_trained_runs_relevance(train, tmp_path, monkeypatch, capsys):
    """examples/relevance_oracle.py on a tiny action-test run: one row with the oracle's
    graph and the AUCs of the relevance and of the test's evidence."""
    import csv

    from conftest import load_example, tiny_config
    from omegaconf import OmegaConf

    monkeypatch.chdir(tmp_path)
    cfg = tiny_config("algorithm.relevance.estimator=action_test", "collector.iterations=2")
    train(cfg)
    (tmp_path / ".hydra").mkdir()
    OmegaConf.save(cfg, tmp_path / ".hydra" / "config.yaml")  # as Hydra writes it
    oracle = load_example("relevance_oracle")
    oracle.main([str(tmp_path), "--envs", "2", "--branch-steps", "1", "--horizon", "2",
                 "--csv", str(tmp_path / "oracle.csv"), "--save", str(tmp_path / "saved")])
    rows = list(csv.DictReader((tmp_path / "oracle.csv").read_text().splitlines()))
    assert len(rows) == 1 and rows[0]["task"] == "paired_agents"
    assert int(rows[0]["structural_edges"]) == 2
    assert "evidence_auc_vs_structural" in capsys.readouterr().out
    (saved,) = (tmp_path / "saved").iterdir()
    assert torch.load(saved)["influence"].shape == (2, 2)
