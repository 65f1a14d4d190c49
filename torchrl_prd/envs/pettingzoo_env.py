"""The PRD tasks as PettingZoo ``ParallelEnv`` objects (one environment, numpy I/O).

:func:`make_pettingzoo_env` runs a task through VMAS's own per-agent step with
``num_envs=1``: gymnasium spaces (``Box`` observations, ``Discrete(5)`` actions, or with
``continuous_actions=True`` ``Box(-1, 1, (2,))`` forces), seeding
through ``reset(seed=...)``, no terminations and a truncation of every agent at
``max_steps``. It passes ``pettingzoo.test.parallel_api_test`` and TorchRL's
:class:`~torchrl.envs.libs.pettingzoo.PettingZooWrapper` accepts it (its default group
is ``"agent"``; infos appear under ``("agent", "info", name)``). Built with
``render_mode="rgb_array"``, ``render()`` returns a headless ``uint8 [H, W, 3]`` frame
(:mod:`torchrl_prd.envs.render`).
"""
from __future__ import annotations

import numpy as np
import torch
import vmas
from gymnasium import logger, spaces
from pettingzoo import ParallelEnv

from torchrl_prd.envs.base import check_int, PointMassScenario
from torchrl_prd.envs.dynamics import N_ACTIONS
from torchrl_prd.envs.registry import get_task
from torchrl_prd.envs.render import render_frame

__all__ = ["PRDParallelEnv", "make_pettingzoo_env"]


class PRDParallelEnv(ParallelEnv):
    """A PRD task as a PettingZoo parallel environment.

    Args:
        task (str): A key of :data:`~torchrl_prd.envs.TASKS`.

    Keyword Args:
        max_steps (int): Steps after which every agent is truncated.
        continuous_actions (bool): ``Box(-1, 1, (2,))`` force actions instead of
            ``Discrete(5)`` (see :mod:`torchrl_prd.envs.dynamics`).
        render_mode (str, optional): ``"rgb_array"`` makes :meth:`render` return frames.
        **task_kwargs: Task arguments (``n_agents``, ``n_teams`` ...).
    """

    metadata = {"name": "torchrl_prd", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        task: str,
        *,
        max_steps: int = 50,
        continuous_actions: bool = False,
        render_mode: str | None = None,
        **task_kwargs,
    ):
        self.max_steps = check_int("make_pettingzoo_env", "max_steps", max_steps)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode={render_mode!r} is not supported; supported: "
                f"{self.metadata['render_modes']} or None"
            )
        self.scenario: PointMassScenario = get_task(task)()
        self.scenario.continuous_actions = continuous_actions  # VMAS does not tell the scenario
        self.metadata = {**self.metadata, "name": f"torchrl_prd_{task}"}
        self.render_mode = render_mode
        self._env = vmas.make_env(
            self.scenario,
            num_envs=1,
            device="cpu",
            continuous_actions=continuous_actions,
            max_steps=None,  # the time limit is ours, as a truncation
            **task_kwargs,
        )
        self.possible_agents = [agent.name for agent in self._env.agents]
        self.agents: list[str] = []
        self._t = 0
        obs_dim = self.scenario.observation_dim
        self._observation_spaces = {
            name: spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
            for name in self.possible_agents
        }
        if continuous_actions:
            make_space = lambda: spaces.Box(-1.0, 1.0, (2,), np.float32)  # noqa: E731
            # one environment: VMAS wants [1, action_size] per agent
            self._vmas_action = lambda a: torch.as_tensor(a, dtype=torch.float32).reshape(1, 2)
        else:
            make_space = lambda: spaces.Discrete(N_ACTIONS)  # noqa: E731
            self._vmas_action = lambda a: torch.tensor([[int(a)]], dtype=torch.long)
        self._action_spaces = {name: make_space() for name in self.possible_agents}

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete | spaces.Box:
        return self._action_spaces[agent]

    def influence_graph(self) -> torch.Tensor:
        """The task's structural influence graph ``[M, M]``."""
        return self.scenario.influence_graph()

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._env.seed(seed)
            for i, name in enumerate(self.possible_agents):
                self._action_spaces[name].seed(seed + i)
        self._env.reset(return_observations=False)
        self._t = 0
        self.agents = list(self.possible_agents)
        return self._observations(), self._infos()

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("step() called after the episode ended; call reset()")
        missing = [name for name in self.possible_agents if name not in actions]
        if missing:
            raise KeyError(f"no action for agents {missing}")
        action_list = [self._vmas_action(actions[name]) for name in self.possible_agents]
        _, rewards, _, _ = self._env.step(action_list)
        self._t += 1
        truncated = self._t >= self.max_steps
        names = self.possible_agents
        out = (
            self._observations(),
            {name: float(r[0]) for name, r in zip(names, rewards)},
            dict.fromkeys(names, False),
            dict.fromkeys(names, truncated),
            self._infos(),
        )
        if truncated:
            self.agents = []
        return out

    def render(self, relevant: torch.Tensor | np.ndarray | None = None) -> np.ndarray | None:
        """The current state as a ``uint8 [H, W, 3]`` frame in ``render_mode="rgb_array"``.

        ``relevant`` (``[M, M]``, ``[i, j]``: agent i credited with agent j's reward stream) adds
        arrows ``i -> j`` (:func:`~torchrl_prd.envs.render.render_frame`). Without a render
        mode it warns and returns None, as gymnasium environments do.
        """
        if self.render_mode is None:
            logger.warn(
                "render() called without a render mode; build the env with "
                "render_mode='rgb_array' to get frames"
            )
            return None
        return render_frame(self.scenario, 0, relevant, step=self._t)

    def _observations(self) -> dict[str, np.ndarray]:
        obs = self.scenario.observations[0].cpu().numpy().astype(np.float32)
        return {name: obs[i] for i, name in enumerate(self.possible_agents)}

    def _infos(self) -> dict[str, dict[str, float]]:
        info = {k: v[0].cpu().tolist() for k, v in self.scenario.infos.items()}
        return {
            name: {k: v[i] for k, v in info.items()} for i, name in enumerate(self.possible_agents)
        }

    def close(self) -> None:
        return


def make_pettingzoo_env(
    task: str,
    *,
    max_steps: int = 50,
    continuous_actions: bool = False,
    render_mode: str | None = None,
    **task_kwargs,
) -> PRDParallelEnv:
    """A PettingZoo ``ParallelEnv`` of ``task`` (see :class:`PRDParallelEnv`).

    Examples:
        >>> from torchrl.envs.libs.pettingzoo import PettingZooWrapper
        >>> env = PettingZooWrapper(make_pettingzoo_env("factory"), seed=0)
        >>> env.rollout(10)["next", "agent", "reward"].shape
        torch.Size([10, 9, 1])
    """
    return PRDParallelEnv(
        task,
        max_steps=max_steps,
        continuous_actions=continuous_actions,
        render_mode=render_mode,
        **task_kwargs,
    )
