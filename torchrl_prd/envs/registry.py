"""Task registry and the TorchRL entry point :func:`make_env`.

``make_env(task)`` builds a :class:`~torchrl_prd.envs.vmas_env.PRDVmasEnv` (a
:class:`~torchrl.envs.libs.vmas.VmasEnv` with a batched step) over a *fresh* scenario
instance (VMAS shares state between environments built from one instance),
with the paper's five discrete (categorical) actions or, with ``continuous_actions=True``,
continuous forces (VMAS's continuous interface, :mod:`torchrl_prd.envs.dynamics`), and adds
two transforms:

* :class:`~torchrl.envs.transforms.StepCounter` with ``max_steps``: the time limit
  appears as ``truncated`` (and ``done``) while ``terminated`` stays False, so value
  targets bootstrap at the limit. VMAS's own ``max_steps`` is left unset because VMAS
  reports it as termination.
* :class:`~torchrl.envs.transforms.RewardSum` per agent into
  ``("agents", "episode_reward")``.

No task terminates on its own, so every environment of the batch resets at the same step
and VMAS's vectorised reset is used.

``make_env("vmas/<scenario>")`` and ``make_env("pettingzoo/<env>")`` build a task from outside
this package (:mod:`~torchrl_prd.envs.external`) with the same transforms and layout; such a
task has no known influence graph (:func:`known_influence_graph` gives ``None``).
"""
from __future__ import annotations

import torch
from torchrl.envs import Compose, EnvBase, RewardSum, StepCounter, TransformedEnv

from torchrl_prd.envs.base import check_int, PointMassScenario, scenario_of, TaskArgumentError
from torchrl_prd.envs.crossing import CollisionV1, CollisionV2, CollisionV3
from torchrl_prd.envs.external import check_external_task, is_external_task, make_external_env
from torchrl_prd.envs.factory import Factory
from torchrl_prd.envs.paired_agents import PairedAgents
from torchrl_prd.envs.social_dilemma import SocialDilemma
from torchrl_prd.envs.vmas_env import PRDVmasEnv

__all__ = [
    "TASKS",
    "check_task",
    "get_task",
    "influence_graph",
    "known_influence_graph",
    "make_env",
    "task_info_keys",
]

#: Task name -> scenario class.
TASKS: dict[str, type[PointMassScenario]] = {
    cls.task_name: cls
    for cls in (PairedAgents, CollisionV1, CollisionV2, CollisionV3, SocialDilemma, Factory)
}


def get_task(task: str) -> type[PointMassScenario]:
    """The scenario class registered as ``task``; ``ValueError`` listing names otherwise."""
    try:
        return TASKS[task]
    except (KeyError, TypeError):
        raise TaskArgumentError(f"unknown task {task!r}; available: {sorted(TASKS)}") from None


def check_task(task: str) -> None:
    """``ValueError`` unless ``task`` is a key of :data:`TASKS` or an installed external task
    (``vmas/<scenario>``, ``pettingzoo/<env>``)."""
    if is_external_task(task):
        check_external_task(task)
    else:
        get_task(task)


def task_info_keys(task: str) -> list[str]:
    """Names of the per-agent infos ``("agents", "info", name)`` that ``task`` emits (none
    logged for external tasks)."""
    return [] if is_external_task(task) else list(get_task(task).info_keys)


def make_env(
    task: str,
    *,
    num_envs: int = 1,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    max_steps: int = 50,
    continuous_actions: bool = False,
    **task_kwargs,
) -> TransformedEnv:
    """A batched TorchRL environment of one of the :data:`TASKS`.

    Args:
        task (str): A key of :data:`TASKS`, ``"vmas/<scenario>"`` (a VMAS built-in scenario)
            or ``"pettingzoo/<env>"`` (a PettingZoo parallel env, e.g. ``simple_spread``).

    Keyword Args:
        num_envs (int): Number of vectorised environments (the batch size ``[num_envs]``).
        device (str or torch.device): Where VMAS simulates and tensors live.
        seed (int, optional): Seeds VMAS (torch's CPU generator): the same seed gives the same
            spawns.
        max_steps (int): Episode length; reached, it is reported as ``truncated``.
        continuous_actions (bool): Act with forces ``5 u``, ``u`` in ``[-1, 1]^2`` (the discrete
            actions' force scale), instead of the five discrete actions.
        **task_kwargs: Task arguments such as ``n_agents`` or ``n_teams``; unknown ones raise
            ``TypeError``, invalid values ``ValueError``.

    Returns:
        TransformedEnv: Group ``"agents"``: ``("agents", "observation")`` ``[num_envs, M, obs_dim]``
            float32, ``("agents", "action")`` ``[num_envs, M]`` int64 in ``range(5)`` (with
            ``continuous_actions``, float32 ``[num_envs, M, 2]`` in ``[-1, 1]``),
            ``("next", "agents", "reward")`` ``[num_envs, M, 1]``, the infos of
            :func:`task_info_keys` under ``("agents", "info", name)`` ``[num_envs, M, 1]``,
            ``("agents", "episode_reward")`` and root ``done`` / ``terminated`` / ``truncated``
            ``[num_envs, 1]``. :func:`influence_graph` accepts it.

    Examples:
        >>> env = make_env("collision_v1", num_envs=4, seed=0)
        >>> env.rollout(50)["next", "agents", "reward"].shape
        torch.Size([4, 50, 8, 1])
        >>> env = make_env("paired_agents", continuous_actions=True)
        >>> env.full_action_spec["agents", "action"].shape
        torch.Size([1, 30, 2])
    """
    check_int("make_env", "num_envs", num_envs)
    check_int("make_env", "max_steps", max_steps)
    if is_external_task(task):
        if continuous_actions:
            raise TaskArgumentError(
                f"{task}: continuous_actions=True is not supported on external tasks yet"
            )
        base = make_external_env(
            task, num_envs=num_envs, device=device, seed=seed, **task_kwargs
        )
    else:
        scenario_cls = get_task(task)
        if task_kwargs.get("n_agents", 0) is None:  # the scenario's default size
            del task_kwargs["n_agents"]
        base = PRDVmasEnv(
            scenario=scenario_cls(),
            num_envs=num_envs,
            device=device,
            continuous_actions=continuous_actions,
            categorical_actions=True,
            max_steps=None,
            seed=seed,
            **task_kwargs,
        )
    reward_key = ("agents", "reward")
    return TransformedEnv(
        base,
        Compose(
            StepCounter(max_steps=max_steps),
            RewardSum(in_keys=[reward_key], out_keys=[("agents", "episode_reward")]),
        ),
    )


def influence_graph(env: EnvBase | PointMassScenario) -> torch.Tensor:
    """Ground-truth structural influence graph ``[M, M]`` (bool) of a task environment.

    ``[i, j]`` is True iff agent ``i``'s actions can change agent ``j``'s reward (the
    PRD layout: ``i`` acting, ``j`` rewarded). Accepts what :func:`make_env` or
    :func:`~torchrl_prd.envs.make_pettingzoo_env` return (also wrapped by TorchRL's
    ``PettingZooWrapper``), or a scenario.
    """
    return scenario_of(env).influence_graph()


def known_influence_graph(env: EnvBase) -> torch.Tensor | None:
    """:func:`influence_graph` of a task environment, ``None`` for a task without one (VMAS
    built-in scenarios, PettingZoo envs): training then skips the relevance metrics."""
    try:
        return influence_graph(env)
    except TypeError:  # no torchrl_prd scenario inside
        return None
