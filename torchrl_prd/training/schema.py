"""The training config's options: one dataclass per section, each field an option and its type.

:class:`TrainingConfig` is the schema :func:`~torchrl_prd.training.validate_config` checks a
config against (an unknown, missing or mistyped option fails before anything is built); the
``algorithm`` section is :class:`PRDAlgorithmConfig` for the PRD family
(``algorithm.loss: prd``), :class:`PPOAlgorithmConfig` for MAPPO / IPPO (``algorithm.loss: ppo``)
and :class:`AlgorithmConfig` for COMA's. The values themselves live
in ``conf/`` (``conf/prd_ac.yaml`` and its groups), not here.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, Optional

__all__ = [
    "AlgorithmConfig",
    "OPTIONAL",
    "PPOAlgorithmConfig",
    "PRD_ONLY_KEYS",
    "PRDAlgorithmConfig",
    "TrainingConfig",
    "option_names",
    "option_types",
]


@dataclass
class TaskConfig:
    name: str  # a task of torchrl_prd.envs.TASKS, vmas/<scenario> or pettingzoo/<env>
    n_agents: Optional[int]  # null: the scenario's own default
    max_steps: int  # the time limit (a truncation)
    kwargs: dict  # extra scenario arguments, free-form
    continuous_actions: bool  # forces in [-1, 1]^2 instead of 5 discrete moves


@dataclass
class CollectorConfig:
    num_envs: int  # vectorised envs per worker: episodes per iteration
    num_workers: int
    iterations: int  # collected batches, one update each


@dataclass
class PRDCriticConfig:
    embed_dim: int
    hidden_dim: Optional[int]
    null_attention: bool
    qk_norm: bool
    center_queries: bool
    normalizer: str  # softmax | entmax15 | sparsemax
    null_floor: float  # the weight a column's best agent keeps against the null (sparse only)


@dataclass
class COMACriticConfig:
    num_cells: list[int]


@dataclass
class PPOCriticConfig:
    num_cells: list[int]  # the MultiAgentMLP critic of MAPPO / IPPO


@dataclass
class ModelConfig:
    actor_cells: list[int]
    prd_critic: PRDCriticConfig
    coma_critic: COMACriticConfig
    ppo_critic: PPOCriticConfig


@dataclass
class AlgorithmConfig:
    """What every algorithm's loss, value estimator and target critic read."""

    name: str  # the label of runs and logs
    loss: str  # the LossModule: one of LOSSES
    gamma: float
    critic_lambda: float  # λ of the critic's TD(λ) targets
    entropy_coeff: float
    critic_coeff: float
    epochs: int  # optimisation passes over each batch
    target_update_tau: Optional[float]  # soft-update rate of a target critic; None: none


@dataclass
class ThresholdScheduleConfig:
    start: float
    end: float
    episodes: int
    per_agent: bool  # start and end are fractions of uniform attention, ε = c / M
    relative: float  # ρ: j ∈ R_i also needs w_ij ≥ ρ max_k w_kj (0: the paper's rule)


@dataclass
class PRDAlgorithmConfig(AlgorithmConfig):
    """The PRD family's options on top of every algorithm's (``algorithm.loss: prd``)."""

    mode: str  # the credit gate: one of PRD_MODES
    keep_own_stream: bool
    team_reward: bool
    gae_lambda: float  # λ of the pairwise GAE advantages
    clip_epsilon: Optional[float]
    relevance_threshold: ThresholdScheduleConfig
    shared_warmup_episodes: int  # dropped streams keep a weight 1 -> 0 over these episodes


@dataclass
class PPOAlgorithmConfig(AlgorithmConfig):
    """MAPPO / IPPO: TorchRL's ClipPPOLoss with a MultiAgentMLP critic (``algorithm.loss: ppo``)."""

    centralised_critic: bool  # true: every agent's value reads every observation (MAPPO)
    share_critic_params: bool  # one critic MLP for all agents
    gae_lambda: float  # λ of GAE; its λ-returns are the critic's targets (= critic_lambda)
    clip_epsilon: float
    minibatches: int  # random minibatches of frames per epoch
    team_reward: bool  # every agent learns from the team's summed reward (cooperative MAPPO)


@dataclass
class OptimConfig:
    actor_lr: float
    critic_lr: float
    max_grad_norm: float
    critic_minibatch_episodes: int  # episodes per critic-only step; 0: none
    precision: str  # fp32 | bf16 (autocast on the networks' forward passes)


@dataclass
class EvalConfig:
    interval: int
    episodes: int


@dataclass
class CheckpointConfig:
    interval: int
    dir: str


@dataclass
class LoggerConfig:
    backend: str
    project: Optional[str] = None  # W&B only
    offline: Optional[bool] = None  # W&B only


@dataclass
class TrainingConfig:
    """The whole config of ``examples/prd_ac.py`` (fields with a default may be left out)."""

    seed: int
    device: str
    task: TaskConfig
    collector: CollectorConfig
    model: ModelConfig
    algorithm: AlgorithmConfig  # PRD/PPOAlgorithmConfig for the PRD and PPO families
    optim: OptimConfig
    eval: EvalConfig
    checkpoint: CheckpointConfig
    logger: LoggerConfig
    resume: Optional[str]
    progress_bar: bool


def option_types(tree: dict[str, Any]) -> dict[str, Any]:
    """Every option of a config (a plain nested dict) with its type, by dotted name; the
    ``algorithm`` options follow the config's ``algorithm.loss``."""
    return _option_types(TrainingConfig, tree)


def option_names(loss: str = "prd") -> list[str]:
    """Every option's dotted name for a config whose ``algorithm.loss`` is ``loss``."""
    return sorted(option_types({"algorithm": {"loss": loss}}))


# the algorithm sections with options of their own, by ``algorithm.loss``
ALGORITHM_SCHEMAS = {"prd": PRDAlgorithmConfig, "ppo": PPOAlgorithmConfig}


def _option_types(schema: type, tree: Any, prefix: str = "") -> dict[str, Any]:
    out = {}
    for name, kind in typing.get_type_hints(schema).items():
        section = tree.get(name) if isinstance(tree, dict) else None
        if kind is AlgorithmConfig and isinstance(section, dict):
            kind = ALGORITHM_SCHEMAS.get(section.get("loss"), kind)
        if dataclasses.is_dataclass(kind):
            out.update(_option_types(kind, section, f"{prefix}{name}."))
        else:
            out[f"{prefix}{name}"] = kind
    return out


def _optional(schema: type, prefix: str = "") -> set[str]:
    names = set()
    for field in dataclasses.fields(schema):
        kind = typing.get_type_hints(schema)[field.name]
        if dataclasses.is_dataclass(kind):
            names |= _optional(kind, f"{prefix}{field.name}.")
        elif field.default is not dataclasses.MISSING:
            names.add(f"{prefix}{field.name}")
    return names


# the options a config may leave out (those with a default)
OPTIONAL = frozenset(_optional(TrainingConfig))
# the PRD family's own options (COMA's configs used to inherit them, unused)
PRD_ONLY_KEYS = tuple(
    f"algorithm.{f.name}"
    for f in dataclasses.fields(PRDAlgorithmConfig)
    if f.name not in {g.name for g in dataclasses.fields(AlgorithmConfig)}
)
