"""The training config's schema: OmegaConf structured configs, one dataclass per section.

Each field is an option and its type. :func:`~torchrl_prd.training.validate_config` merges a
config into :func:`schema`, so OmegaConf checks both: an unknown option fails (struct mode),
a value that is not of the field's type fails, and an option left at ``MISSING`` is missing.
The ``algorithm`` section's dataclass follows ``algorithm.loss`` (:data:`ALGORITHMS`). The
values, with the user's documentation, live in ``conf/`` (``conf/prd_ac.yaml`` and its groups);
the ranges of the values in :mod:`~torchrl_prd.training.config`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional

from omegaconf import DictConfig, MISSING, OmegaConf

__all__ = [
    "ALGORITHMS",
    "AlgorithmConfig",
    "COMAAlgorithmConfig",
    "PPOAlgorithmConfig",
    "PRDAlgorithmConfig",
    "TrainingConfig",
    "schema",
]


@dataclass
class TaskConfig:
    name: str = MISSING  # a task of torchrl_prd.envs.TASKS, vmas/<scenario> or pettingzoo/<env>
    n_agents: Optional[int] = MISSING  # null: the scenario's own default
    max_steps: int = MISSING  # the time limit (a truncation)
    kwargs: dict[str, Any] = MISSING  # extra scenario arguments, free-form
    continuous_actions: bool = MISSING  # forces in [-1, 1]^2 instead of 5 discrete moves


@dataclass
class CollectorConfig:
    num_envs: int = MISSING  # vectorised envs per worker: episodes per iteration
    num_workers: int = MISSING  # collector processes (> 1: MultiSyncCollector)
    iterations: int = MISSING  # collected batches, one update each


@dataclass
class PRDCriticConfig:
    embed_dim: int = MISSING  # width of the embeddings, keys, queries and values
    hidden_dim: Optional[int] = MISSING  # null: a linear output layer; N: N hidden units
    null_attention: bool = MISSING  # a null slot in each column's normaliser
    qk_norm: bool = MISSING  # LayerNorm on keys and queries
    center_queries: bool = MISSING  # queries minus their mean over agents
    normalizer: str = MISSING  # the attention normaliser: one of NORMALIZERS
    null_floor: float = MISSING  # the weight a column's best agent keeps (sparse only)


@dataclass
class MLPCriticConfig:
    num_cells: list[int] = MISSING  # the hidden widths of the critic's MLP


@dataclass
class ModelConfig:
    actor_cells: list[int] = MISSING  # the hidden widths of the actor's MLP
    prd_critic: PRDCriticConfig = field(default_factory=PRDCriticConfig)  # the PRD family's
    coma_critic: MLPCriticConfig = field(default_factory=MLPCriticConfig)  # COMA's Q critic
    ppo_critic: MLPCriticConfig = field(default_factory=MLPCriticConfig)  # MAPPO / IPPO's


@dataclass
class AlgorithmConfig:
    """What every algorithm's loss and value estimator read."""

    family: ClassVar[str]  # the family's name in messages (not an option)
    name: str = MISSING  # the label of runs and logs
    loss: str = MISSING  # the LossModule: a key of ALGORITHMS
    gamma: float = MISSING  # the discount
    critic_lambda: float = MISSING  # λ of the critic's TD(λ) targets
    entropy_coeff: float = MISSING  # the weight of the entropy bonus
    critic_coeff: float = MISSING  # the weight of the critic's loss
    epochs: int = MISSING  # optimisation passes over each batch
    minibatches: int = MISSING  # random minibatches of frames per epoch (> 1: fixed advantages)
    critic_minibatch_episodes: int = MISSING  # episodes per critic-only step; 0: none
    critic_in_joint_step: bool = MISSING  # the joint step steps the critic too (false: own steps)


@dataclass
class ThresholdScheduleConfig:
    start: float = MISSING  # ε at the first episode
    end: float = MISSING  # ε from `episodes` episodes on
    episodes: int = MISSING  # the length of the linear schedule
    relative: float = MISSING  # ρ: j ∈ R_i also needs w_ij ≥ ρ max_k w_kj (0: the paper's)


@dataclass
class ActionEffectConfig:
    hidden: int = MISSING  # the width of the pairwise effect network
    fit_steps: int = MISSING  # its Adam steps per batch
    minibatch_pairs: int = MISSING  # (frame, pair) samples per step
    fit_lr: float = MISSING  # Adam's step size
    weight_decay: float = MISSING  # AdamW's decay


@dataclass
class RelevanceConfig:
    estimator: str = MISSING  # whose relevance gates the credit: one of RELEVANCE_ESTIMATORS
    state_conditioned: bool = MISSING  # action_test: c_i ⊗ [1, o_i] (true) or c_i alone
    smoothing: float = MISSING  # action_test, action_effect: the per-batch decay β
    min_action_variance: float = MISSING  # action_test, action_effect: rows below it frozen
    alpha: float = MISSING  # action_test, action_effect: the family-wise level over M² pairs
    hold: float = MISSING  # action_test, action_effect: the held significance's decay per batch
    width: float = MISSING  # action_test: the soft significance's width in z
    agent_fallback: bool = MISSING  # action_test: an agent with no established influence keeps all
    effect: ActionEffectConfig = field(default_factory=ActionEffectConfig)  # action_effect


@dataclass
class PRDAlgorithmConfig(AlgorithmConfig):
    """The PRD family (``algorithm.loss: prd``): PRDLoss on pairwise GAE advantages."""

    family: ClassVar[str] = "PRD"
    mode: str = MISSING  # the credit gate: one of PRD_MODES
    team_reward: bool = MISSING  # every stream is the team reward (Global-GAE)
    gae_lambda: float = MISSING  # λ of the pairwise GAE advantages
    clip_epsilon: Optional[float] = MISSING  # PPO-style ratio clipping; null: none
    center_advantage: bool = MISSING  # A_i minus its mean over the batch
    relevance_threshold: ThresholdScheduleConfig = field(  # ε's schedule and ρ
        default_factory=ThresholdScheduleConfig
    )
    relevance: RelevanceConfig = field(default_factory=RelevanceConfig)  # the estimator


@dataclass
class PPOAlgorithmConfig(AlgorithmConfig):
    """MAPPO / IPPO (``algorithm.loss: ppo``): TorchRL's ClipPPOLoss, a MultiAgentMLP critic."""

    family: ClassVar[str] = "PPO"
    centralised_critic: bool = MISSING  # true: every agent's value reads every observation
    share_critic_params: bool = MISSING  # one critic MLP for all agents
    gae_lambda: float = MISSING  # λ of GAE, whose λ-returns are the critic's targets
    clip_epsilon: float = MISSING  # the ratio clipping
    team_reward: bool = MISSING  # every agent learns from the team's summed reward
    normalize_advantage: bool = MISSING  # ClipPPOLoss's: the advantage standardised over the batch


@dataclass
class COMAAlgorithmConfig(AlgorithmConfig):
    """COMA, COMA-indiv (``algorithm.loss: coma | coma_indiv``): a counterfactual Q critic."""

    family: ClassVar[str] = "COMA"
    target_update_tau: float = MISSING  # the soft-update rate of the TD(λ) targets' critic


# the schema of the ``algorithm`` section, by ``algorithm.loss``
ALGORITHMS: dict[str, type[AlgorithmConfig]] = {
    "prd": PRDAlgorithmConfig,
    "ppo": PPOAlgorithmConfig,
    "coma": COMAAlgorithmConfig,
    "coma_indiv": COMAAlgorithmConfig,
}


@dataclass
class OptimConfig:
    actor_lr: float = MISSING  # Adam's learning rate for the actor
    critic_lr: float = MISSING  # Adam's learning rate for the critic
    max_grad_norm: float = MISSING  # the gradient clipping of both networks
    precision: str = MISSING  # one of PRECISIONS (bf16: autocast on the forward passes)


@dataclass
class EvalConfig:
    interval: int = MISSING  # iterations between deterministic evaluations; 0: never
    episodes: int = MISSING  # episodes per evaluation


@dataclass
class CheckpointConfig:
    interval: int = MISSING  # iterations between checkpoints; 0: only at the end
    dir: str = MISSING  # the checkpoints' folder, in the run directory


@dataclass
class LoggerConfig:
    backend: str = MISSING  # csv | tensorboard | wandb
    project: Optional[str] = None  # W&B only
    offline: Optional[bool] = None  # W&B only


@dataclass
class DistributedConfig:
    # a collective waiting longer (a rank died or hangs) fails; runs saved without it: 300
    timeout_s: float = 300.0


@dataclass
class TrainingConfig:
    """The whole config of ``examples/prd_ac.py``."""

    seed: int = MISSING  # seeds the networks, envs and collection
    device: str = MISSING  # where the networks and losses live
    task: TaskConfig = field(default_factory=TaskConfig)  # the environment
    collector: CollectorConfig = field(default_factory=CollectorConfig)  # the batches
    model: ModelConfig = field(default_factory=ModelConfig)  # the networks
    algorithm: AlgorithmConfig = MISSING  # ALGORITHMS[algorithm.loss]
    optim: OptimConfig = field(default_factory=OptimConfig)  # the optimisers, the update
    eval: EvalConfig = field(default_factory=EvalConfig)  # the evaluations
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)  # the checkpoints
    logger: LoggerConfig = field(default_factory=LoggerConfig)  # the logs
    distributed: DistributedConfig = field(default_factory=DistributedConfig)  # torchrun ranks
    resume: Optional[str] = MISSING  # a checkpoint or run directory to continue; null: none
    progress_bar: bool = MISSING  # a tqdm bar over the iterations


def schema(loss: str) -> DictConfig:
    """:class:`TrainingConfig` with ``algorithm.loss``'s algorithm section, a structured
    config whose options without a default are missing (``???``)."""
    return OmegaConf.structured(TrainingConfig(algorithm=ALGORITHMS[loss]()))
