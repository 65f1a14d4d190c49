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
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_prd.objectives import LinearSchedule
from torchrl_prd.training.builders import (
    critic_minibatches,
    make_actor,
    make_collector,
    make_loss,
    make_target_updater,
    make_task_env,
    make_threshold_schedule,
    make_warmup_schedule,
)
from torchrl_prd.training.checkpoint import (
    CheckpointError,
    find_checkpoint,
    load_checkpoint,
    RUN_CONFIG,
    run_dir_of,
    save_checkpoint,
    set_rng_state,
)
from torchrl_prd.training.config import check_resume, upgrade_config, validate_config
from torchrl_prd.training.update import make_optimizers, update

__all__ = ["TrainingRun", "build", "restore", "stored_config"]

# the parts of a checkpoint that a resumed run needs besides the loss
_TRAINING_STATE = ("actor_optim", "critic_optim", "threshold", "frames", "episodes", "rng")


@dataclass
class TrainingRun:
    """Everything one run is made of, from its config (see :func:`build`).

    Attributes:
        cfg (DictConfig): The run's checked config (today's layout).
        env (EnvBase): An evaluation env: ``eval.episodes`` copies (at least one) on a seed of
            its own; it also gives the task's sizes and influence graph.
        actor (ProbabilisticActor): The policy the collector runs; its parameters are the
            loss's actor parameters.
        loss (LossModule): The algorithm's loss with its critic, value estimator and (COMA, or
            PRD with ``target_update_tau``) target critic.
        actor_optim, critic_optim (torch.optim.Optimizer): Adam on each network.
        threshold (LinearSchedule or None): PRD's ε schedule, stepped per episode.
        warmup (LinearSchedule or None): PRD's Shared-AC warm-up (``dropped_stream_weight``
            from 1 to 0), stepped per episode; ``None`` without one.
        target_updater (SoftUpdate or None): Moves the target critic after every critic step.
        collector: Batches of whole episodes (``None`` when built without one).
        iteration, frames, episodes (int): Progress; 0 for a new run.
        logger_state (dict or None): A restored run's logger state, to continue its logs.
    """

    cfg: DictConfig
    env: EnvBase
    actor: ProbabilisticActor
    loss: LossModule
    actor_optim: torch.optim.Optimizer
    critic_optim: torch.optim.Optimizer
    threshold: LinearSchedule | None
    target_updater: SoftUpdate | None
    warmup: LinearSchedule | None = None
    collector: Any = None
    iteration: int = 0
    frames: int = 0
    episodes: int = 0
    logger_state: dict | None = field(default=None, repr=False)

    def update(self, data: TensorDictBase) -> TensorDictBase:
        """Count ``data`` (one collected batch) and run :func:`~torchrl_prd.training.update` on it.

        The actor steps once, the critic once plus its minibatch steps, the target critic
        follows every critic step and ε advances by the episodes that ended in ``data``.
        Returns the joint step's loss terms.
        """
        self.iteration += 1
        self.frames += data.numel()
        self.episodes += int(data["next", "done"].sum())
        cfg = self.cfg
        return update(
            self.loss, data, self.actor_optim, self.critic_optim,
            max_grad_norm=cfg.optim.max_grad_norm, epochs=cfg.algorithm.epochs,
            minibatches=cfg.algorithm.get("minibatches", 1),  # PPO's option (MAPPO, IPPO)
            critic_minibatches=critic_minibatches(cfg),
            target_updater=self.target_updater, threshold=self.threshold, warmup=self.warmup,
            precision=cfg.optim.precision,
        )

    def state_dict(self) -> dict[str, Any]:
        """The run's state: networks (with target critic and ε), optimisers, schedule,
        counters and config, in a ``torch.load(weights_only=True)``-readable form."""
        return {
            "loss": self.loss.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "threshold": None if self.threshold is None else self.threshold.state_dict(),
            "warmup": None if self.warmup is None else self.warmup.state_dict(),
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
        for name in ("actor_optim", "critic_optim"):
            if name in state:
                getattr(self, name).load_state_dict(state[name])
        for name in ("threshold", "warmup"):
            schedule = getattr(self, name)
            if schedule is not None and state.get(name) is not None:
                schedule.load_state_dict(state[name])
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
    estimator, optimisers, ε schedule, target updater and (unless ``collector=False``) the
    collector of ``collector.iterations`` batches.

    Raises :class:`~torchrl_prd.training.ConfigError` naming the option at fault.
    """
    cfg = validate_config(cfg)
    torch.manual_seed(cfg.seed)
    env = make_task_env(cfg, num_envs=max(cfg.eval.episodes, 1), seed=cfg.seed + 10_000)
    actor = make_actor(cfg, env)
    loss = make_loss(cfg, env, actor)
    actor_optim, critic_optim = make_optimizers(loss, cfg.optim.actor_lr, cfg.optim.critic_lr)
    return TrainingRun(
        cfg=cfg,
        env=env,
        actor=actor,
        loss=loss,
        actor_optim=actor_optim,
        critic_optim=critic_optim,
        threshold=make_threshold_schedule(cfg, loss),
        warmup=make_warmup_schedule(cfg, loss),
        target_updater=make_target_updater(cfg, loss),
        collector=make_collector(
            cfg, actor, iterations=cfg.collector.iterations, seed=cfg.seed
        ) if collector else None,
    )


def stored_config(checkpoint: str | Path, state: dict[str, Any] | None = None) -> DictConfig:
    """The config a checkpoint was trained with (today's layout): the one it stores, else
    its run directory's ``.hydra/config.yaml``."""
    state = load_checkpoint(checkpoint) if state is None else state
    if state.get("config"):
        return upgrade_config(OmegaConf.create(state["config"]), saved=True)
    run_dir = run_dir_of(checkpoint)
    if run_dir is None:
        raise FileNotFoundError(
            f"{checkpoint} stores no config and lies in no run directory (no {RUN_CONFIG} above it)"
        )
    return upgrade_config(OmegaConf.load(run_dir / RUN_CONFIG), saved=True)


def restore(
    path: str | Path,
    cfg: DictConfig | None = None,
    *,
    device: str | None = None,
    collector: bool = False,
) -> TrainingRun:
    """The run saved at ``path`` (a checkpoint, or a run directory: its latest checkpoint),
    rebuilt with :func:`build` and loaded.

    Without ``cfg``, the run is rebuilt from its stored config (configs of earlier versions
    are read in today's layout), to evaluate or analyse it; ``device`` builds it elsewhere.
    With ``cfg``, the run continues as ``cfg`` asks: ``cfg`` must agree with the stored
    config except for how long the run lasts and how it evaluates, logs and checkpoints
    (:func:`~torchrl_prd.training.config.check_resume`, a one-line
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
