"""Tasks from outside this package: VMAS's built-in scenarios and PettingZoo parallel envs.

A task named ``vmas/<scenario>`` is a VMAS built-in scenario through TorchRL's
:class:`~torchrl.envs.libs.vmas.VmasEnv`; ``pettingzoo/<env>`` is a PettingZoo parallel env
(the ``mpe2`` particle tasks, e.g. ``simple_spread``, or ``pettingzoo.sisl`` / ``butterfly``)
through :class:`~torchrl.envs.libs.pettingzoo.PettingZooWrapper`, ``num_envs`` copies in a
:class:`~torchrl.envs.SerialEnv`. Both come in the layout of the paper's tasks (DESIGN §3): one
group ``"agents"``, categorical actions ``("agents", "action")`` ``[*B, M]``, per-agent rewards
``("agents", "reward")`` ``[*B, M, 1]`` and root ``done`` ``[*B, 1]``. Actions are discrete
(what the PRD actor and critics take). These tasks carry no known influence graph.
"""
from __future__ import annotations

import difflib
import importlib
import pkgutil
from typing import Callable

import torch
import vmas
from torchrl.envs import EnvBase, SerialEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.envs.utils import MarlGroupMapType

__all__ = [
    "EXTERNAL_TASK_DEFAULTS",
    "PETTINGZOO_FAMILIES",
    "check_external_task",
    "external_task_names",
    "is_external_task",
    "make_external_env",
]

VMAS, PETTINGZOO = "vmas/", "pettingzoo/"
# where ``pettingzoo/<env>`` is looked up, in order (``<env>`` with or without its ``_vN``)
PETTINGZOO_FAMILIES = ("mpe2", "pettingzoo.sisl", "pettingzoo.butterfly")
# VMAS scenarios (vmas 1.5) whose reward is shared unless ``shared_rew=False``: per-agent here
_VMAS_WITH_SHARED_REW = ("discovery", "multi_give_way", "navigation", "passage", "sampling")
GROUP = "agents"


def is_external_task(task: str) -> bool:
    """Whether ``task`` names a VMAS built-in scenario or a PettingZoo env (by its prefix)."""
    return isinstance(task, str) and task.startswith((VMAS, PETTINGZOO))


def _vmas_scenarios() -> list[str]:
    return sorted({*vmas.scenarios, *vmas.mpe_scenarios, *vmas.debug_scenarios})


def _pettingzoo_modules() -> dict[str, str]:
    """``{env name: module}`` of every parallel env of :data:`PETTINGZOO_FAMILIES` installed;
    an env without its version suffix names its newest version."""
    modules: dict[str, str] = {}
    for family in PETTINGZOO_FAMILIES:
        try:
            package = importlib.import_module(family)
        except ImportError:  # an optional family (mpe2 is a dev extra)
            continue
        for info in pkgutil.iter_modules(package.__path__):
            base, _, version = info.name.rpartition("_v")
            if not base or not version.isdigit():
                continue
            module = f"{family}.{info.name}"
            modules.setdefault(info.name, module)
            newest = modules.get(base)
            if newest is None or int(newest.rpartition("_v")[2]) < int(version):
                modules[base] = module
    return modules


def external_task_names(pettingzoo: bool = True) -> list[str]:
    """Every external task installed here: ``vmas/<scenario>`` and, with ``pettingzoo``,
    ``pettingzoo/<env>`` (each env once, without its version suffix; finding them imports
    every installed family)."""
    envs = sorted(_pettingzoo_modules()) if pettingzoo else []
    return [VMAS + name for name in _vmas_scenarios()] + [
        PETTINGZOO + name for name in envs if not _versioned(name)
    ]


def _did_you_mean(name: str, names: list[str]) -> str:
    close = difflib.get_close_matches(name, names, n=3)
    return f"; did you mean {', '.join(close)}? " if close else "; "


def _versioned(name: str) -> bool:
    return name.rpartition("_v")[2].isdigit() and "_v" in name


def check_external_task(task: str) -> None:
    """``ValueError`` unless ``task`` is an installed external task, naming what is."""
    if task.startswith(VMAS):
        scenario = task[len(VMAS):]
        if scenario not in _vmas_scenarios():
            raise ValueError(
                f"unknown VMAS scenario {scenario!r}{_did_you_mean(scenario, _vmas_scenarios())}"
                f"available: {', '.join(_vmas_scenarios())}"
            )
    elif task.startswith(PETTINGZOO):
        env = task[len(PETTINGZOO):]
        modules = _pettingzoo_modules()
        if env not in modules:
            hint = "" if "simple_spread" in modules else " (pip install mpe2 for the MPE tasks)"
            names = [name for name in sorted(modules) if not _versioned(name)]
            raise ValueError(
                f"unknown PettingZoo env {env!r}{_did_you_mean(env, names)}available: "
                f"{', '.join(names) or 'none'}{hint}"
            )
    else:
        raise ValueError(f"{task!r} is not an external task (vmas/<scenario> or pettingzoo/<env>)")


# the task section of `+task=vmas/<scenario>` and `+task=pettingzoo/<env>` (conf/prd_ac.yaml):
# the scenario's own agent count, a truncating time limit; PettingZoo's own limit follows ours
EXTERNAL_TASK_DEFAULTS: dict[str, Callable[[str], dict]] = {
    VMAS: lambda scenario: {
        "n_agents": None,
        "max_steps": 100,
        "kwargs": {"shared_rew": False} if scenario in _VMAS_WITH_SHARED_REW else {},
    },
    PETTINGZOO: lambda env: {
        "n_agents": None,
        "max_steps": 25,
        "kwargs": {"max_cycles": "${task.max_steps}"},  # MPE, SISL and Butterfly envs take it
    },
}


def make_external_env(
    task: str,
    *,
    num_envs: int,
    device: str | torch.device,
    seed: int | None,
    n_agents: int | None = None,
    **task_kwargs,
) -> EnvBase:
    """The base env of an external ``task`` (before the time limit and return transforms of
    :func:`~torchrl_prd.envs.make_env`), batch ``[num_envs]``, checked to be in our layout.

    ``n_agents`` is VMAS's ``n_agents`` argument (``None``: the scenario's default). PettingZoo
    envs size themselves through their own arguments in ``task_kwargs`` (``N`` for
    ``simple_spread``). ``n_agents``, when given, must match the env's size.
    """
    check_external_task(task)
    if task_kwargs.get("continuous_actions"):
        raise ValueError(
            f"{task}: continuous_actions=True is not supported; the actors here are categorical "
            "(leave task.kwargs.continuous_actions unset)"
        )
    task_kwargs.pop("continuous_actions", None)
    if task.startswith(VMAS):
        if n_agents is not None:
            task_kwargs["n_agents"] = n_agents
        env = VmasEnv(
            scenario=task[len(VMAS):],
            num_envs=num_envs,
            device=device,
            continuous_actions=False,
            categorical_actions=True,
            max_steps=None,  # VMAS reports its limit as termination: ours truncates
            seed=seed,
            group_map=MarlGroupMapType.ALL_IN_ONE_GROUP,  # "agents", whatever their names
            **task_kwargs,
        )
    else:
        module = importlib.import_module(_pettingzoo_modules()[task[len(PETTINGZOO):]])

        def create() -> PettingZooWrapper:
            parallel_env = module.parallel_env(**task_kwargs)  # MPE: discrete by default
            return PettingZooWrapper(
                parallel_env,
                group_map={GROUP: list(parallel_env.possible_agents)},
                categorical_actions=True,
                device=device,
            )

        env = SerialEnv(num_envs, create, device=device)
        if seed is not None:
            env.set_seed(seed)
    _check_layout(task, env)
    size = env.observation_spec[GROUP, "observation"].shape[-2]
    if n_agents is not None and n_agents != size:
        raise ValueError(
            f"{task}: task.n_agents={n_agents} but the env has {size} agents (PettingZoo envs "
            "size themselves through their own argument in task.kwargs, e.g. N for "
            "simple_spread; some VMAS scenarios have a fixed size): set it, or task.n_agents=null"
        )
    return env


def _check_layout(task: str, env: EnvBase) -> None:
    """A short error unless ``env`` has one group of same-sized observations and categorical
    actions (what the actor and critics here take)."""
    groups = [key for key in env.observation_spec.keys() if key != GROUP]
    if groups:
        raise ValueError(f"{task}: expected one agent group {GROUP!r}, also got {groups}")
    observation = env.observation_spec.get((GROUP, "observation"), None)
    vector = len(env.batch_size) + 2  # [*B, M, obs]
    if observation is None or len(observation.shape) != vector or observation.shape[-1] < 0:
        got = "none" if observation is None else tuple(observation.shape)  # -1: sizes differ
        raise ValueError(
            f"{task}: expected one observation vector per agent at ({GROUP!r}, 'observation') "
            f"[*B, M, obs], of the same size for every agent; got {got}"
        )
    action = env.full_action_spec[GROUP, "action"]
    if not hasattr(action.space, "n"):
        raise ValueError(f"{task}: expected discrete actions, got {type(action).__name__}")
