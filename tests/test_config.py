"""The training config: configs of earlier versions read back, unknown options named."""
from __future__ import annotations

import pytest
import torch
import yaml
from conftest import tiny_config
from omegaconf import OmegaConf

from torchrl_prd.analysis import Run
from torchrl_prd.training import (
    build,
    ConfigError,
    restore,
    upgrade_config,
    validate_config,
)
from torchrl_prd.training.config import ADDED_SINCE

# .hydra/config.yaml of a COMA run saved by the layout before this one (γ and the
# coefficients in a `loss` section; COMA carrying PRD-AC's options)
PREVIOUS_COMA = """
algorithm: {name: coma, loss: coma, mode: null, keep_own_stream: false, team_reward: false,
            gae_lambda: 0.98, critic_lambda: 0.8, clip_epsilon: null, epochs: 1,
            relevance_threshold: {start: 0.0, end: 0.01, episodes: 15000, per_agent: false},
            target_update_tau: 0.01}
logger: {backend: csv}
seed: 0
device: cpu
task: {name: paired_agents, n_agents: 2, max_steps: 5, kwargs: {}}
collector: {num_envs: 3, num_workers: 1, iterations: 2}
model:
  actor_cells: [16]
  prd_critic: {embed_dim: 8, hidden_dim: null, null_attention: false, qk_norm: true,
               center_queries: true, normalizer: softmax}
  coma_critic: {num_cells: [8]}
optim: {actor_lr: 0.001, critic_lr: 0.01, max_grad_norm: 0.5, critic_minibatch_episodes: 2}
loss: {gamma: 0.95, entropy_coeff: 0.002, critic_coeff: 0.5}
eval: {interval: 1, episodes: 2}
checkpoint: {interval: 1, dir: checkpoints}
resume: null
progress_bar: false
"""

# the first layout: one critic width for both critics, before the critic options existed
FIRST_PRD = """
algorithm: {name: prd_ac, loss: prd, mode: prd, team_reward: false, gae_lambda: 0.98,
            critic_lambda: 0.8, clip_epsilon: null, epochs: 1,
            relevance_threshold: {start: 0.0, end: 0.01, episodes: 15000},
            target_update_tau: null}
logger: {backend: csv}
seed: 0
device: cpu
task: {name: paired_agents, n_agents: 2, max_steps: 5, kwargs: {}}
collector: {num_envs: 3, num_workers: 1, iterations: 2}
model: {actor_cells: [16], critic_embed_dim: 8, critic_hidden_dim: 12}
optim: {actor_lr: 0.001, critic_lr: 0.01, max_grad_norm: 0.5}
loss: {gamma: 0.99, entropy_coeff: 0.001, critic_coeff: 1.0}
eval: {interval: 1, episodes: 2}
checkpoint: {interval: 1, dir: checkpoints}
resume: null
progress_bar: false
"""


def test_previous_layout_reads_with_the_same_meaning():
    cfg = validate_config(upgrade_config(OmegaConf.create(PREVIOUS_COMA)))
    assert (cfg.algorithm.gamma, cfg.algorithm.entropy_coeff, cfg.algorithm.critic_coeff) == (
        0.95, 0.002, 0.5
    )
    assert "loss" not in cfg
    # COMA keeps only its own options
    assert set(cfg.algorithm) == {
        "name", "loss", "gamma", "critic_lambda", "entropy_coeff", "critic_coeff", "epochs",
        "target_update_tau",
    }


def test_first_layout_reads_with_the_options_it_trained_without():
    cfg = validate_config(upgrade_config(OmegaConf.create(FIRST_PRD)))
    assert cfg.model.prd_critic == {
        "embed_dim": 8, "hidden_dim": 12, "null_attention": False, "qk_norm": False,
        "center_queries": False, "normalizer": "softmax", "null_floor": 0.0,
    }
    assert cfg.model.coma_critic.num_cells == [12, 12]  # the one width served both critics
    assert cfg.optim.critic_minibatch_episodes == 0  # one critic step per batch back then
    assert cfg.algorithm.keep_own_stream is False
    assert cfg.algorithm.relevance_threshold.per_agent is False
    assert cfg.algorithm.relevance_threshold.relative == 0.0
    assert cfg.algorithm.shared_warmup_episodes == 0


def test_a_config_written_in_an_old_layout_warns_naming_the_new_keys():
    with pytest.warns(FutureWarning, match="loss.gamma -> algorithm.gamma"):
        cfg = validate_config(OmegaConf.create(PREVIOUS_COMA))
    assert cfg.algorithm.gamma == 0.95


@pytest.mark.parametrize("layout", [PREVIOUS_COMA, FIRST_PRD])
def test_checkpoints_and_runs_of_earlier_versions_restore(layout, tmp_path):
    """A run directory as an earlier version left it: its config and a checkpoint."""
    old = OmegaConf.create(layout)
    run_dir = tmp_path / "run"
    (run_dir / ".hydra").mkdir(parents=True)
    OmegaConf.save(old, run_dir / ".hydra" / "config.yaml")
    trained = build(upgrade_config(old))
    state = trained.state_dict()
    state["config"] = OmegaConf.to_yaml(old)
    (run_dir / "checkpoints").mkdir()
    torch.save(state, run_dir / "checkpoints" / "last.pt")

    run = Run.load(run_dir)
    assert (run.task, run.n_agents, run.algorithm) == (
        "paired_agents", 2, yaml.safe_load(layout)["algorithm"]["name"]
    )
    restored = restore(run_dir)
    assert type(restored.loss) is type(trained.loss)
    for key, value in trained.loss.state_dict().items():
        assert torch.equal(restored.loss.state_dict()[key], value), key


def test_a_run_saved_in_todays_layout_before_an_option_existed_restores(tmp_path):
    """A run saved before the last options were added: same layout, fewer keys."""
    saved = OmegaConf.to_container(tiny_config())
    del saved["model"]["prd_critic"]["null_floor"]
    del saved["algorithm"]["shared_warmup_episodes"]
    del saved["algorithm"]["relevance_threshold"]["relative"]
    saved = OmegaConf.create(saved)
    run_dir = tmp_path / "run"
    (run_dir / ".hydra").mkdir(parents=True)
    OmegaConf.save(saved, run_dir / ".hydra" / "config.yaml")
    trained = build(upgrade_config(saved, saved=True))
    (run_dir / "checkpoints").mkdir()
    torch.save(trained.state_dict(), run_dir / "checkpoints" / "last.pt")

    restored = restore(run_dir)
    assert restored.cfg.model.prd_critic.null_floor == ADDED_SINCE["model.prd_critic.null_floor"]
    assert restored.cfg.algorithm.shared_warmup_episodes == 0
    assert restored.loss.relative_threshold == 0.0  # the paper's rule, which it trained with
    assert Run.load(run_dir).config.model.prd_critic.null_floor == 0.0
    # a config written today must still name what it lacks
    with pytest.raises(ConfigError, match="missing option.*null_floor"):
        validate_config(saved)


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["+algorithm.gae_lamda=0.9"],
         "unknown option algorithm.gae_lamda; did you mean algorithm.gae_lambda"),
        (["+optim.lr=0.1"], "unknown option optim.lr; valid: optim.actor_lr, optim.critic_lr"),
        (["algorithm=coma", "+algorithm.mode=shared"],
         "algorithm.mode is an option of the PRD family"),
        (["+loss.gamma=0.9"], "loss.gamma is now algorithm.gamma: set only algorithm.gamma"),
        (["~optim.actor_lr"], "missing option(s): optim.actor_lr"),
        (["model.prd_critic.qk_norm=maybe"],
         "model.prd_critic.qk_norm must be true or false, got 'maybe'"),
        (["model.prd_critic.normalizer=softmaxx"],
         "model.prd_critic.normalizer='softmaxx' must be one of ['softmax', 'entmax15'"),
        (["model.prd_critic.null_floor=0.5"],
         "model.prd_critic.null_floor=0.5 must be in [0, 0.5)"),
        (["algorithm.relevance_threshold.relative=1.5"],
         "algorithm.relevance_threshold.relative=1.5 must lie in [0, 1]"),
        (["algorithm=coma", "algorithm.target_update_tau=null"],
         "algorithm.target_update_tau must be set for algorithm.loss=coma"),
    ],
)
def test_unknown_missing_or_mistyped_options_are_named(overrides, message):
    with pytest.raises(ConfigError) as err:
        validate_config(tiny_config(*overrides))
    assert message in str(err.value) and "\n" not in str(err.value)
