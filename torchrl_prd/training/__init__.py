"""Training plumbing shared by the examples: builders, update step, metrics, checkpoints."""
from torchrl_prd.training.builders import (
    critic_minibatches,
    env_dims,
    frames_per_batch,
    make_actor,
    make_collector,
    make_loss,
    make_target_updater,
    make_task_env,
    make_threshold_schedule,
    start_batch,
)
from torchrl_prd.training.checkpoint import (
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchrl_prd.training.config import ConfigError, validate_config
from torchrl_prd.training.metrics import (
    attention_recovery,
    episode_metrics,
    evaluate,
    flat_hparams,
    relevance_metrics,
    relevant_set_precision_recall,
)
from torchrl_prd.training.update import (
    fit_critic,
    make_optimizers,
    NonFiniteLossError,
    optimise,
    update,
)

__all__ = [
    "attention_recovery",
    "ConfigError",
    "critic_minibatches",
    "NonFiniteLossError",
    "env_dims",
    "episode_metrics",
    "fit_critic",
    "evaluate",
    "flat_hparams",
    "frames_per_batch",
    "load_checkpoint",
    "make_actor",
    "make_collector",
    "make_loss",
    "make_optimizers",
    "make_target_updater",
    "make_task_env",
    "make_threshold_schedule",
    "optimise",
    "relevance_metrics",
    "relevant_set_precision_recall",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
    "start_batch",
    "update",
    "validate_config",
]
