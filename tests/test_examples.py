"""The training example: every algorithm from the command line, resume, seeding, bad configs."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TINY, load_example, tiny_config
from omegaconf import OmegaConf

from torchrl_prd.training import (
    ConfigError,
    load_checkpoint,
    validate_config,
)
from torchrl_prd.training.cli import config_error_line, CONFIG_ERRORS

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "prd_ac.py"
ALGORITHMS = sorted(p.stem for p in (ROOT / "conf" / "algorithm").glob("*.yaml"))


def run_script(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )


def test_every_algorithm_trains_from_the_command_line(tmp_path):
    assert {"prd_ac", "shared_ac", "greedy_ac", "shared_ac_mc", "global_gae", "coma",
            "coma_indiv", "prd_soft_ac", "prd_ppo", "prd_ac_attention"} <= set(ALGORITHMS)
    sweep = tmp_path / "sweep"
    proc = run_script(
        "-m", f"algorithm={','.join(ALGORITHMS)}", "+task=collision_v1", *TINY,
        f"hydra.sweep.dir={sweep}", cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for algorithm in ALGORITHMS:
        run = sweep / "collision_v1" / algorithm / "seed0"
        state = load_checkpoint(run / "checkpoints" / "last.pt")
        assert state["iteration"] == 2 and state["episodes"] == 6, algorithm
        rewards = (run / "logs" / f"collision_v1_{algorithm}_seed0" / "scalars" / "train"
                   / "episode_reward.csv").read_text().splitlines()
        assert len(rewards) == 2, algorithm


def test_bad_config_stops_before_training_in_one_line(tmp_path):
    proc = run_script(*TINY, "algorithm.relevance_threshold.end=1.5", cwd=tmp_path)
    assert proc.returncode != 0
    assert proc.stderr.strip().splitlines() == [
        "error: algorithm.relevance_threshold.end=1.5 must lie in [0, 1] "
        "(HYDRA_FULL_ERROR=1 shows the traceback)"
    ]
    assert not list(tmp_path.rglob("*.pt"))
    # with HYDRA_FULL_ERROR=1 the traceback stays
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *TINY, "algorithm=ppo_but_wrong"], cwd=tmp_path,
        capture_output=True, text=True, timeout=600, env={**os.environ, "HYDRA_FULL_ERROR": "1"},
    )
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr and "ppo_but_wrong" in proc.stderr


@pytest.mark.parametrize(
    "overrides,line",
    [
        (["bogus=1"], "unknown option bogus; valid: algorithm, checkpoint, collector, device"),
        (["+optim.actor_lrr=1"], "unknown option optim.actor_lrr; did you mean optim.actor_lr?"),
        (["optim.critic_minibatch_episodes=2"],  # the option's place before it moved
         "unknown option optim.critic_minibatch_episodes; did you mean "
         "algorithm.critic_minibatch_episodes?"),
        (["algorithm=coma", "algorithm.relevance_threshold.episodes=10"],
         "algorithm.relevance_threshold.episodes is an option of the PRD family"),
        (["algorithm=ppo_but_wrong"],
         "algorithm=ppo_but_wrong: no such choice in conf/algorithm/; available: coma, "),
        (["task=collision_v1"], "task has no default choice to override: write +task=collision_v1"),
        (["+seed=3"], "+seed: seed is already an option; set it without the +"),
    ],
)
def test_config_errors_read_as_one_line_naming_the_option(overrides, line):
    with pytest.raises(CONFIG_ERRORS) as err:
        validate_config(tiny_config(*overrides))  # Hydra composes, then the schema checks
    assert config_error_line(err.value).startswith(line)
    assert "\n" not in config_error_line(err.value)


def test_task_argument_errors_are_config_errors_in_one_line():
    from torchrl_prd.training import build

    with pytest.raises(CONFIG_ERRORS) as err:
        build(tiny_config("task.n_agents=3"), collector=False)  # paired agents come in pairs
    assert config_error_line(err.value) == "paired_agents: n_agents must be even, got 3"


@pytest.mark.parametrize(
    "override,message",
    [
        ("task.name=paired", "task.name='paired' is unknown"),
        ("collector.num_envs=0", "collector.num_envs must be an integer >= 1"),
        ("task.max_steps=2.5", "task.max_steps must be an integer"),
        ("algorithm.relevance_threshold.start=-0.1", "relevance_threshold.start=-0.1"),
        ("algorithm.mode=prd_hard", "algorithm.mode='prd_hard' must be one of"),
        ("algorithm.gamma=1.5", "algorithm.gamma=1.5 must lie in [0, 1]"),
        ("optim.actor_lr=0", "optim.actor_lr=0 must be > 0"),
        ("algorithm.critic_minibatch_episodes=-1",
         "algorithm.critic_minibatch_episodes must be an integer >= 0"),
    ],
)
def test_config_validation(override, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("(", r"\(")):
        validate_config(tiny_config(override))


def test_critic_minibatches_give_the_critic_its_own_steps(train, tmp_path, monkeypatch):
    steps = {}
    for size in (0, 1, 2):  # episodes per critic minibatch, of the 3 a batch holds
        (tmp_path / str(size)).mkdir()
        monkeypatch.chdir(tmp_path / str(size))
        train(tiny_config(f"algorithm.critic_minibatch_episodes={size}"))
        state = load_checkpoint(tmp_path / str(size) / "checkpoints" / "last.pt")
        steps[size] = {
            optim: {int(s["step"]) for s in state[optim]["state"].values()}
            for optim in ("actor_optim", "critic_optim")
        }
        # ε follows the 2 x 3 episodes, not the 2 batches
        assert state["schedules"][0]["step_count"] == state["episodes"] == 6
    # two iterations: the actor steps once per batch either way, the critic 1 + minibatches
    assert steps[0] == {"actor_optim": {2}, "critic_optim": {2}}
    assert steps[1] == {"actor_optim": {2}, "critic_optim": {2 * (1 + 3)}}
    assert steps[2] == {"actor_optim": {2}, "critic_optim": {2 * (1 + 2)}}  # ceil(3 / 2)


@pytest.mark.parametrize("algorithm", [
    ["algorithm=prd_ppo"],
    # the action test's running evidence (buffers sized by the first batch) is resumed too
    ["algorithm=prd_ac", "algorithm.relevance.estimator=action_test"],
])
def test_resumed_run_ends_with_the_uninterrupted_parameters(train, tmp_path, monkeypatch,
                                                            algorithm):
    for name in ("straight", "interrupted"):
        (tmp_path / name).mkdir()
    monkeypatch.chdir(tmp_path / "straight")
    train(tiny_config("collector.iterations=4", *algorithm))
    monkeypatch.chdir(tmp_path / "interrupted")
    train(tiny_config("collector.iterations=2", *algorithm))
    train(tiny_config("collector.iterations=4", *algorithm,
                      f"resume={tmp_path / 'interrupted' / 'checkpoints' / 'last.pt'}"))
    straight = load_checkpoint(tmp_path / "straight" / "checkpoints" / "last.pt")
    resumed = load_checkpoint(tmp_path / "interrupted" / "checkpoints" / "last.pt")
    assert resumed["iteration"] == straight["iteration"] == 4
    assert resumed["episodes"] == straight["episodes"]
    if "algorithm=prd_ac" in algorithm:
        assert straight["loss"]["relevance_estimator.sum"].numel() > 0
    for key, value in straight["loss"].items():
        assert torch.equal(resumed["loss"][key], value), key
    for optim in ("actor_optim", "critic_optim"):
        states = straight[optim]["state"], resumed[optim]["state"]
        assert states[0].keys() == states[1].keys() and states[0]
        for index, state in states[0].items():
            for name, value in state.items():
                assert torch.equal(states[1][index][name], value), (optim, index, name)
    assert resumed["schedules"] == straight["schedules"]


def test_resume_from_the_command_line_continues_in_the_run_directory(train, tmp_path,
                                                                    monkeypatch):
    run = tmp_path / "outputs" / "run"
    run.mkdir(parents=True)
    monkeypatch.chdir(run)
    cfg = tiny_config("collector.iterations=3")
    train(cfg)  # iterations 1, 2, 3: 3 episodes each, a checkpoint after each
    (run / ".hydra").mkdir()
    OmegaConf.save(cfg, run / ".hydra" / "config.yaml")  # as Hydra writes it
    # a relative path, from where the command starts (Hydra then runs in the run directory)
    proc = run_script(*TINY, "collector.iterations=4",
                      "resume=outputs/run/checkpoints/iteration1.pt", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert [p.name for p in (tmp_path / "outputs").iterdir()] == ["run"]  # no second run dir
    assert OmegaConf.load(run / ".hydra" / "config.yaml") == cfg  # the run's, as it started
    assert load_checkpoint(run / "checkpoints" / "last.pt")["iteration"] == 4
    log = run / "logs" / "paired_agents_prd_ac_seed0" / "scalars" / "train" / "episodes.csv"
    steps = [int(line.split(",")[0]) for line in log.read_text().splitlines()]
    assert steps == [3, 6, 9, 12]  # the first run's iterations 2 and 3 gave way to the resumed


def test_same_seed_same_metrics(train, tmp_path, monkeypatch):
    results = []
    for name in ("a", "b", "c"):
        (tmp_path / name).mkdir()
        monkeypatch.chdir(tmp_path / name)
        seed = 1 if name == "c" else 0
        metrics = train(tiny_config(f"seed={seed}"))
        results.append({k: v for k, v in metrics.items() if "per_s" not in k})
    assert results[0] == results[1]
    assert results[0] != results[2]


def test_nan_loss_stops_with_a_checkpoint_naming_the_term(train, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FloatingPointError, match="loss_critic is not finite at iteration 1"):
        train(tiny_config("algorithm.critic_coeff=nan"))
    state = load_checkpoint(tmp_path / "checkpoints" / "nan_iteration1.pt")
    assert state["iteration"] == 1
    assert math.isnan(state["loss"]["critic_coeff"].item())


@pytest.mark.parametrize("backend", ["tensorboard", "wandb"])
def test_other_loggers(train, tmp_path, monkeypatch, backend):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    train(tiny_config(f"logger={backend}", "eval.interval=0"))
    pattern = "events.out.tfevents.*" if backend == "tensorboard" else "offline-run-*"
    assert list((tmp_path / "logs").rglob(pattern)), sorted(tmp_path.rglob("*"))


def test_reproduce_fig4_before_fig2_says_so_in_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(SCRIPT.parent / "reproduce.py"), "fig4", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    line, = proc.stderr.strip().splitlines()
    assert "fig4 reads fig2's runs" in line and "run `reproduce.py fig2 --scale cpu` first" in line


def test_reproduce_variants_runs_each_experiment_in_its_own_sweep_with_its_options(tmp_path):
    reproduce = load_example("reproduce")
    commands = reproduce.commands("variants", reproduce.SCALES["cpu"], tmp_path)
    trains = [command for command in commands if command[1].endswith("prd_ac.py")]
    by_sweep = {}
    for command in trains:
        sweep = next(arg for arg in command if arg.startswith("hydra.sweep.dir="))
        assert sweep not in by_sweep  # variants of one task share its name: never one sweep
        by_sweep[sweep.rsplit("/", 1)[-1]] = command
    assert len(by_sweep) == 6 + len(reproduce.FIG2_TASKS)
    for name in ("collision_v3_24", "collision_v3_24_name_digit"):
        assert by_sweep[name].count("task.n_agents=24") == 1
    assert "+task=collision_v3_name_digit" in by_sweep["collision_v3_24_name_digit"]
    assert "task.n_agents=32" in by_sweep["social_dilemma_32"]
    assert not any(arg.startswith("task.n_agents") for arg in
                   by_sweep["social_dilemma_32_paper2022"])  # its config's 32
    for name in ("collision_v1_4x", "collision_v2_4x"):
        assert "collector.iterations=480" in by_sweep[name]
    for task in reproduce.FIG2_TASKS:
        command = by_sweep[f"{task}_paper_schedule"]
        assert {"algorithm.minibatches=32", "algorithm.clip_epsilon=0.2"} <= set(command)
        assert "collector.iterations=120" in command
    assert all("algorithm=prd_ac_attention,shared_ac,greedy_ac" in command for command in trains)
    plots = [command for command in commands if command[1].endswith("plot.py")]
    assert len(plots) == len(trains)
    only_v3 = reproduce.commands("variants", reproduce.SCALES["cpu"], tmp_path, ["collision_v3"])
    assert sorted(arg.rsplit("/", 1)[-1] for c in only_v3 for arg in c
                  if arg.startswith("hydra.sweep.dir=")) == [
        "collision_v3_24", "collision_v3_24_name_digit", "collision_v3_paper_schedule"]
