"""``PRDVmasEnv``: TorchRL's :class:`~torchrl.envs.libs.vmas.VmasEnv` with a batched step.

``VmasEnv`` steps VMAS through per-agent lists: VMAS converts each agent's action, asks
the scenario for each agent's observation, reward and info (cloning each), and TorchRL
then builds one TensorDict per agent and stacks them. For the PRD tasks (up to 30 agents,
one group) that Python work costs more than the physics. Our scenarios already hold every
quantity as a ``[B, M, ...]`` tensor, so this subclass keeps ``VmasEnv``'s construction,
specs and seeding and replaces only ``_step`` / ``_reset``' data path: the actions (categorical
``[B, M]``, or continuous ``[B, M, 2]``) become forces in one batched call, the VMAS world
integrates them
(:class:`~torchrl_prd.envs.base.PointMassWorld`: VMAS's update batched over agents), and
the output TensorDict is filled from the scenario's caches. The result is identical to
the per-agent path (``tests/test_envs.py`` checks it) and the specs are ``VmasEnv``'s.

``render(mode="rgb_array")`` draws a frame headlessly (:mod:`torchrl_prd.envs.render`) in
place of VMAS's pyglet viewer, which needs a display.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.libs.vmas import VmasEnv

from torchrl_prd.envs.base import PointMassScenario
from torchrl_prd.envs.render import FRAME_SIZE, render_frame

__all__ = ["PRDVmasEnv"]


class PRDVmasEnv(VmasEnv):
    """``VmasEnv`` over a :class:`~torchrl_prd.envs.base.PointMassScenario`.

    Takes ``VmasEnv``'s arguments. With ``continuous_actions=True`` (``VmasEnv``'s default)
    actions are forces ``[B, M, 2]`` in ``[-1, 1]`` (out-of-range values raise unless
    ``clamp_actions=True``); with ``False``, the five discrete actions, which must be
    categorical (``categorical_actions=True``). The scenario is ``self.scenario``.
    """

    def __init__(self, scenario: PointMassScenario, **kwargs):
        if not isinstance(scenario, PointMassScenario):
            raise TypeError(f"expected a PointMassScenario instance, got {type(scenario)}")
        continuous = kwargs.get("continuous_actions", True)
        if not continuous and not kwargs.get("categorical_actions", True):
            raise ValueError(
                "the PRD tasks' discrete actions are categorical only (categorical_actions=True)"
            )
        # VMAS does not pass its action mode to the scenario, which builds the agents
        scenario.continuous_actions = bool(continuous)
        super().__init__(scenario=scenario, **kwargs)
        self._group = "agents"
        if list(self.group_map) != [self._group]:
            raise RuntimeError(f"unexpected group map {self.group_map}")

    @property
    def scenario(self) -> PointMassScenario:
        return self._env.scenario

    def influence_graph(self) -> torch.Tensor:
        """The task's structural influence graph ``[M, M]`` (see the scenario)."""
        return self.scenario.influence_graph()

    def render(
        self,
        mode: str = "rgb_array",
        env_index: int = 0,
        relevant: torch.Tensor | np.ndarray | None = None,
        *,
        size: int = FRAME_SIZE,
    ) -> np.ndarray:
        """Environment ``env_index`` as a ``uint8 [H, size, 3]`` frame, without a display.

        ``relevant`` (``[M, M]``, ``[i, j]``: agent i credited with agent j's reward stream) adds
        arrows ``i -> j``; see :func:`~torchrl_prd.envs.render.render_frame`.
        """
        if mode != "rgb_array":
            raise ValueError(
                f"render mode {mode!r} is not supported; supported: ['rgb_array'] (headless "
                "frames; torchrl_prd.envs.render.write_gif turns them into a GIF)"
            )
        steps = self._env.steps
        # a bad env_index is reported by render_frame
        step = int(steps[env_index]) if 0 <= env_index < len(steps) else None
        return render_frame(self.scenario, env_index, relevant, step=step, size=size)

    def _output(self, *, with_reward: bool) -> TensorDictBase:
        scenario = self.scenario
        group = {"observation": scenario.observations.clone()}
        if with_reward:
            group["reward"] = scenario.rewards.unsqueeze(-1).clone()
        if scenario.infos:
            group["info"] = {k: v.unsqueeze(-1).clone() for k, v in scenario.infos.items()}
        done = torch.zeros(self.batch_size + (1,), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "done": done,
                "terminated": done.clone(),
                self._group: TensorDict(group, batch_size=self.batch_size + (scenario.n_agents,)),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None or reset.all():
            self._env.reset(return_observations=False)
        else:
            for env_index in torch.nonzero(reset.reshape(-1)).flatten().tolist():
                self._env.reset_at(env_index, return_observations=False)
        return self._output(with_reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((self._group, "action")).to(self.device)
        forces = self.scenario.action_interface.forces(action, clamp=self._env.clamp_action)
        self.scenario.apply_forces(forces)
        self._env.world.step()
        self.scenario.post_step()
        self._env.steps += 1
        return self._output(with_reward=True)
