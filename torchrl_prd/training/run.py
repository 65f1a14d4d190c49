"""One training run as objects: :func:`build` makes them from a config, :func:`restore` rebuilds
them from a checkpoint (to continue training, evaluate or analyse a run).

Every tool that needs a run's actor, loss or collector goes through these two functions, so a
run is assembled one way: the training example, the throughput benchmark and the analysis
tools (``analysis.attention_weights``, ``analysis.checkpoint_gradient_variance``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import LossModule

from torchrl_prd.objectives import ActorCriticUpdater
from torchrl_prd.training.builders import make_actor, make_loss, make_task_env, make_updater
from torchrl_prd.training.collect import make_collector
from torchrl_prd.training.checkpoint import (
    CheckpointError,
    find_checkpoint,
    load_checkpoint,
    RUN_CONFIG,
    run_dir_of,
    save_checkpoint,
    set_rng_state,
)
from torchrl_prd.distributed import SingleProcess
from torchrl_prd.training.config import validate_config
from torchrl_prd.training.distributed import join_ranks
from torchrl_prd.training.resume import check_resume

__all__ = ["TrainingRun", "build", "restore", "stored_config"]

# the parts of a checkpoint that a resumed run needs besides the loss
_TRAINING_STATE = ("actor_optim", "critic_optim", "schedules", "frames", "episodes", "rng")


@dataclass
class TrainingRun:
    """Everything one run is made of, from its config (see :func:`build`).

    Attributes:
        cfg (DictConfig): The run's checked config.
        env (EnvBase): An evaluation env: ``eval.episodes`` copies (at least one) on a seed of
            its own; it also gives the task's sizes and influence graph.
        actor (ProbabilisticActor): The policy the collector runs; its parameters are the
            loss's actor parameters.
        loss (LossModule): The algorithm's loss with its critic, value estimator and (COMA)
            target critic.
        updater (ActorCriticUpdater): The update of a collected batch: its optimisers, the
            critic's own minibatch steps, the ε schedule (PRD) and the target critic (COMA).
        collector: Batches of whole episodes (``None`` when built without one).
        iteration, frames, episodes (int): Progress; 0 for a new run.
        logger_state (dict or None): A restored run's logger state, to continue its logs.
    """

    cfg: DictConfig
    env: EnvBase
    actor: ProbabilisticActor
    loss: LossModule
    updater: ActorCriticUpdater
    collector: Any = None
    iteration: int = 0
    frames: int = 0
    episodes: int = 0
    logger_state: dict | None = field(default=None, repr=False)

    @property
    def ranks(self) -> SingleProcess:
        """The data-parallel ranks sharing each batch (one process outside torchrun)."""
        return self.updater.ranks

    def update(self, data: TensorDictBase) -> TensorDictBase:
        """Count ``data`` (this rank's share of one collected batch) and run the
        :attr:`updater` on it; returns the joint step's loss terms. The counters are the
        whole batch's, every rank's."""
        self.iteration += 1
        self.frames += int(self.ranks.sum(torch.tensor(data.numel())))
        self.episodes += int(self.ranks.sum(data["next", "done"].sum()))
        return self.updater(data)

    def state_dict(self) -> dict[str, Any]:
        """The run's state: networks (with target critic and ε), optimisers, schedules,
        counters and config, in a ``torch.load(weights_only=True)``-readable form."""
        return {
            "loss": self.loss.state_dict(),
            **self.updater.state_dict(),
            "iteration": self.iteration,
            "frames": self.frames,
            "episodes": self.episodes,
            "config": OmegaConf.to_yaml(self.cfg),
        }

    def load_state_dict(self, state: dict[str, Any], *, strict: bool = True) -> None:
        """Load a checkpoint's state; ``strict=False`` accepts one that holds only the loss
        (and counters), e.g. to look at its networks."""
        missing = [key for key in _TRAINING_STATE if key not in state]
        if strict and missing:
            raise CheckpointError(
                f"the checkpoint holds no {', '.join(missing)}: it cannot resume a run"
            )
        self.loss.load_state_dict(state["loss"])
        if all(key in state for key in ("actor_optim", "critic_optim", "schedules")):
            self.updater.load_state_dict(state)
        self.iteration = int(state["iteration"])
        self.frames = int(state.get("frames", 0))
        self.episodes = int(state.get("episodes", 0))

    def save(self, path: str | Path, **extra: Any) -> Path:
        """Write :meth:`state_dict` (plus ``extra``, e.g. the logger's state, and the RNG
        states) atomically to ``path``."""
        return save_checkpoint(path, **self.state_dict(), **extra)


def build(cfg: DictConfig, *, collector: bool = True) -> TrainingRun:
    """A new run of ``cfg``: checks the config, seeds torch with ``cfg.seed`` (the same config
    builds the same networks), then makes the evaluation env, actor, loss and value
    estimator, the updater (optimisers, critic steps, ε schedule, target critic) and, unless
    ``collector=False``, the collector of ``collector.iterations`` batches. Under torchrun it
    joins the job's ranks first (:func:`~torchrl_prd.training.distributed.join_ranks`): each
    collects its share of every batch.

    Raises :class:`~torchrl_prd.training.ConfigError` naming the option at fault.
    """
    cfg = validate_config(cfg)
    ranks = join_ranks(cfg)
    torch.manual_seed(cfg.seed)
    env = make_task_env(cfg, num_envs=max(cfg.eval.episodes, 1), seed=cfg.seed + 10_000)
    actor = make_actor(cfg, env)
    loss = make_loss(cfg, env, actor).to(cfg.device)  # its buffers too: ε, the estimators' sums
    return TrainingRun(
        cfg=cfg,
        env=env,
        actor=actor,
        loss=loss,
        updater=make_updater(cfg, loss, ranks),
        collector=make_collector(
            cfg, actor, iterations=cfg.collector.iterations, seed=cfg.seed, ranks=ranks
        ) if collector else None,
    )


def stored_config(checkpoint: str | Path, state: dict[str, Any] | None = None) -> DictConfig:
    """The config a checkpoint was trained with: the one it stores, else its run directory's
    ``.hydra/config.yaml``."""
    state = load_checkpoint(checkpoint) if state is None else state
    if state.get("config"):
        return OmegaConf.create(state["config"])
    run_dir = run_dir_of(checkpoint)
    if run_dir is None:
        raise FileNotFoundError(
            f"{checkpoint} stores no config and lies in no run directory (no {RUN_CONFIG} above it)"
        )
    return OmegaConf.load(run_dir / RUN_CONFIG)


def restore(
    path: str | Path,
    cfg: DictConfig | None = None,
    *,
    device: str | None = None,
    collector: bool = False,
) -> TrainingRun:
    """The run saved at ``path`` (a checkpoint, or a run directory: its latest checkpoint),
    rebuilt with :func:`build` and loaded.

    Without ``cfg``, the run is rebuilt from its stored config, to evaluate or analyse it;
    ``device`` builds it elsewhere.
    With ``cfg``, the run continues as ``cfg`` asks: ``cfg`` must agree with the stored
    config except for how long the run lasts and how it evaluates, logs and checkpoints
    (:func:`~torchrl_prd.training.resume.check_resume`, a one-line
    :class:`~torchrl_prd.training.ConfigError` otherwise), the checkpoint must hold the whole
    training state, and the RNG states are restored: the resumed run ends as an
    uninterrupted one would (in-process collector).
    """
    checkpoint = find_checkpoint(path)
    state = load_checkpoint(checkpoint)
    stored = stored_config(checkpoint, state)
    resuming = cfg is not None
    if resuming:
        cfg = validate_config(cfg)
        check_resume(stored, cfg, int(state["iteration"]))
    else:
        cfg = stored.copy()
        if device is not None:
            cfg.device = device
    run = build(cfg, collector=collector)
    run.load_state_dict(state, strict=resuming)
    if resuming:
        set_rng_state(state["rng"])
        same_backend = stored.logger.backend == cfg.logger.backend
        run.logger_state = state.get("logger") if same_backend else None
    return run


def load_policy(path: str | Path, *, device: str | None = None) -> ProbabilisticActor:
    """The trained policy of a checkpoint or run directory (its latest checkpoint): the
    TorchRL actor ``build`` made, with the saved parameters, ready to act on the task's env
    (``make_env(cfg.task.name, ...)`` with the run's task arguments; :func:`stored_config`
    gives them).

    Raises :class:`~torchrl_prd.training.CheckpointError` with a one-line message.
    """
    return restore(path, device=device).actor
