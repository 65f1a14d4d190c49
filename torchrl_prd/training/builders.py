"""Config -> TorchRL objects: the env, actor, loss with its critic and value estimator, and
the updater, each from the config section that describes it."""
from __future__ import annotations

from typing import Any

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import ClipPPOLoss, LossModule, SoftUpdate, ValueEstimators

from torchrl_prd.distributed import DataParallel
from torchrl_prd.envs import make_env
from torchrl_prd.modules import COMACritic, COMAIndivCritic, make_prd_actor, PRDCritic
from torchrl_prd.modules.action_effect import ActionEffectRelevance
from torchrl_prd.modules.relevance import ActionTestRelevance
from torchrl_prd.objectives import (
    ActorCriticUpdater,
    COMAIndivLoss,
    COMALoss,
    LinearSchedule,
    PRDLoss,
)
from torchrl_prd.training.config import ConfigError

__all__ = [
    "env_dims",
    "make_task_env",
    "make_actor",
    "make_loss",
    "make_ppo_critic",
    "make_threshold_schedule",
    "make_target_updater",
    "make_updater",
]


def make_task_env(cfg: DictConfig, *, num_envs: int, seed: int | None) -> EnvBase:
    """The task of ``cfg.task`` with ``num_envs`` vectorised copies on ``cfg.device``."""
    return make_env(
        cfg.task.name,
        num_envs=num_envs,
        device=cfg.device,
        seed=seed,
        max_steps=cfg.task.max_steps,
        n_agents=cfg.task.n_agents,
        continuous_actions=cfg.task.continuous_actions,
        **cfg.task.kwargs,
    )


def env_dims(env: EnvBase) -> tuple[int, int, int]:
    """``(n_agents, observation_dim, n_actions)`` of a task environment (``n_actions``: the
    action vector's size for continuous actions)."""
    n_agents, obs_dim = env.observation_spec["agents", "observation"].shape[-2:]
    spec = env.full_action_spec["agents", "action"]
    n_actions = spec.shape[-1] if has_continuous_actions(env) else spec.space.n
    return int(n_agents), int(obs_dim), int(n_actions)


def has_continuous_actions(env: EnvBase) -> bool:
    """Whether the env's ``("agents", "action")`` is a bounded real vector (else categorical)."""
    return not hasattr(env.full_action_spec["agents", "action"].space, "n")


def make_actor(cfg: DictConfig, env: EnvBase):
    """The paper's shared-parameter actor over [own obs, others' obs]; a TanhNormal over the
    env's action bounds for continuous actions."""
    n_agents, obs_dim, n_actions = env_dims(env)
    bounds = {}
    if has_continuous_actions(env):
        space = env.full_action_spec["agents", "action"].space
        low, high = space.low.flatten()[0].item(), space.high.flatten()[0].item()
        if not ((space.low == low).all() and (space.high == high).all()):
            raise ConfigError(f"{cfg.task.name}: the actor needs one action range for every "
                              "agent and dimension")
        bounds = dict(continuous_actions=True, action_low=low, action_high=high)
    return make_prd_actor(
        n_agents, obs_dim, n_actions, num_cells=tuple(cfg.model.actor_cells), **bounds
    ).to(cfg.device)


def make_relevance_estimator(relevance: DictConfig, env: EnvBase):
    """The PRD family's relevance estimator (``algorithm.relevance``); ``"attention"``: the
    loss builds it, on the critic's weights."""
    if relevance.estimator == "attention":
        return "attention"
    n_agents, obs_dim, n_actions = env_dims(env)
    continuous = has_continuous_actions(env)
    if relevance.estimator == "action_effect":
        effect = relevance.effect
        return ActionEffectRelevance(
            n_agents, obs_dim, n_actions, continuous_actions=continuous,
            smoothing=relevance.smoothing, min_action_variance=relevance.min_action_variance,
            alpha=relevance.alpha, hold=relevance.hold,
            hidden=effect.hidden, fit_steps=effect.fit_steps,
            minibatch_pairs=effect.minibatch_pairs, lr=effect.fit_lr,
            weight_decay=effect.weight_decay,
        )
    options = {k: v for k, v in relevance.items() if k not in ("estimator", "effect")}
    return ActionTestRelevance(n_agents, continuous_actions=continuous, **options)


def make_loss(cfg: DictConfig, env: EnvBase, actor) -> LossModule:
    """The algorithm's loss with its critic and value estimator (DESIGN §7)."""
    algo = cfg.algorithm
    n_agents, obs_dim, n_actions = env_dims(env)
    common: dict[str, Any] = dict(
        entropy_coeff=algo.entropy_coeff, critic_coeff=algo.critic_coeff
    )
    if algo.loss == "ppo":
        return _make_ppo_loss(cfg, env, actor, common)
    if algo.loss == "prd":
        critic = PRDCritic(
            n_agents=n_agents,
            observation_dim=obs_dim,
            n_actions=n_actions,
            continuous_actions=has_continuous_actions(env),
            **cfg.model.prd_critic,  # the schema's PRDCriticConfig: PRDCriticNet's options
        )
        loss = PRDLoss(
            actor,
            critic.to(cfg.device),
            mode=algo.mode,
            relative_threshold=algo.relevance_threshold.relative,
            team_reward=algo.team_reward,
            clip_epsilon=algo.clip_epsilon,
            center_advantage=algo.center_advantage,
            relevance_estimator=make_relevance_estimator(algo.relevance, env),
            **common,
        )
        # GAE λ for the advantages Â_ij, TD(λ) for the critic's targets
        loss.make_value_estimator(
            gamma=algo.gamma, lmbda=algo.gae_lambda, critic_lmbda=algo.critic_lambda
        )
        return loss
    if has_continuous_actions(env):
        raise ConfigError(
            f"algorithm={algo.name} is discrete only: task.continuous_actions=true needs a PRD "
            "or PPO family algorithm"
        )
    critic_cls, loss_cls = {
        "coma": (COMACritic, COMALoss),
        "coma_indiv": (COMAIndivCritic, COMAIndivLoss),
    }[algo.loss]
    critic = critic_cls(
        n_agents=n_agents,
        observation_dim=obs_dim,
        n_actions=n_actions,
        num_cells=tuple(cfg.model.coma_critic.num_cells),
    ).to(cfg.device)
    loss = loss_cls(actor, critic, **common)
    # COMA's only λ is its critic's: TD(λ) targets from the target critic
    loss.make_value_estimator(gamma=algo.gamma, lmbda=algo.critic_lambda)
    return loss


def make_ppo_critic(cfg: DictConfig, env: EnvBase) -> TensorDictModule:
    """MAPPO's / IPPO's critic: a :class:`~torchrl.modules.MultiAgentMLP` from
    ``("agents", "observation")`` ``[*B, M, obs]`` to ``("agents", "state_value")`` ``[*B, M, 1]``.

    Centralised (``algorithm.centralised_critic``), agent i's value reads every agent's
    observation; decentralised, its own only. ``algorithm.share_critic_params`` gives all
    agents one MLP (centralised, that MLP gives every agent the same value).
    """
    n_agents, obs_dim, _ = env_dims(env)
    net = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=1,
        n_agents=n_agents,
        centralized=cfg.algorithm.centralised_critic,
        share_params=cfg.algorithm.share_critic_params,
        num_cells=list(cfg.model.ppo_critic.num_cells),
        activation_class=torch.nn.Tanh,
    )
    return TensorDictModule(
        net, in_keys=[("agents", "observation")], out_keys=[("agents", "state_value")]
    ).to(cfg.device)


def _make_ppo_loss(cfg: DictConfig, env: EnvBase, actor, common: dict) -> ClipPPOLoss:
    """TorchRL's ClipPPOLoss on per-agent rewards, as in its multi-agent PPO tutorial: done and
    terminated per agent (:func:`with_agent_done`), GAE per agent."""
    algo = cfg.algorithm
    loss = ClipPPOLoss(
        actor,
        make_ppo_critic(cfg, env),
        clip_epsilon=algo.clip_epsilon,
        normalize_advantage=algo.normalize_advantage,
        **common,
    )
    loss.set_keys(
        reward=("agents", "team_reward" if algo.team_reward else "reward"),
        action=("agents", "action"),
        sample_log_prob=("agents", "action_log_prob"),
        value=("agents", "state_value"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=algo.gamma, lmbda=algo.gae_lambda)
    return loss


def make_threshold_schedule(cfg: DictConfig, loss: LossModule) -> LinearSchedule | None:
    """ε from start to end over ``episodes`` episodes (paper: 0 -> 0.01 over 15k); PRD only."""
    if not isinstance(loss, PRDLoss):
        return None
    schedule = cfg.algorithm.relevance_threshold
    return LinearSchedule(
        loss, start=schedule.start, end=schedule.end, num_steps=schedule.episodes
    )


def make_target_updater(cfg: DictConfig, loss: LossModule) -> SoftUpdate | None:
    """COMA's target critic follows the online one by ``tau`` after every critic step."""
    tau = cfg.algorithm.get("target_update_tau")
    return None if tau is None else SoftUpdate(loss, tau=tau)


def make_updater(
    cfg: DictConfig, loss: LossModule, ranks: DataParallel | None = None
) -> ActorCriticUpdater:
    """The update of one batch: Adam at ``optim``'s rates, the critic's own minibatch steps,
    ``algorithm.epochs`` and ``minibatches``, the ε schedule and COMA's target critic, on
    one process or shared by data-parallel ``ranks``."""
    threshold = make_threshold_schedule(cfg, loss)
    return ActorCriticUpdater(
        loss,
        actor_lr=cfg.optim.actor_lr,
        critic_lr=cfg.optim.critic_lr,
        max_grad_norm=cfg.optim.max_grad_norm,
        critic_minibatch_episodes=cfg.algorithm.critic_minibatch_episodes,
        epochs=cfg.algorithm.epochs,
        minibatches=cfg.algorithm.minibatches,
        critic_in_joint_step=cfg.algorithm.critic_in_joint_step,
        schedules=[] if threshold is None else [threshold],
        target_updater=make_target_updater(cfg, loss),
        precision=cfg.optim.precision,
        data_parallel=ranks if isinstance(ranks, DataParallel) else None,
    )
