"""The crossing tasks ``collision_v1``, ``collision_v2`` and ``collision_v3``.

Agents start on the perimeter of ``[-1, 1]^2`` and must cross to the opposite edge while
avoiding each other (no physical contact: overlaps are only penalised).

Spawn
    agent ``i`` starts on the edge ``i mod 4`` (0 left ``(-1, y)``, 1 bottom ``(x, -1)``,
    2 right ``(1, y)``, 3 top ``(x, 1)``, ``x, y ~ U(-1, 1)``) and its goal is straight
    across on the opposite edge (``(1, y)``, ``(x, 1)``, ``(-1, y)``, ``(x, -1)``), as in
    the research code. The start is resampled while it overlaps an already placed agent of
    its spawn group (everyone in v1/v2, its team in v3).
Overlap
    centres closer than two radii (0.3). Penalty 0.1 per counted overlap.
Reward of agent ``j`` (``progress`` = one-step decrease of ``j``'s goal distance)
    * ``collision_v1``: ``progress_j - 0.1 * #{k != j overlapping j}``.
    * ``collision_v2``: ``progress_j - 0.1 * #{overlapping pairs not involving j}`` -- a
      pure externality: ``j`` is never penalised for its own overlaps.
    * ``collision_v3``: as v2 restricted to ``j``'s team: ``progress_j - 0.1 *
      #{overlapping teammate pairs not involving j}``; teams are contiguous blocks
      (0-7, 8-15, 16-23 by default).
Observation
    ``[pos (2), vel (2), goal (2)]``, v3 adds the team one-hot (``n_teams``).
Info
    ``collisions``: number of agents overlapping ``j`` that the task counts (teammates in
    v3, everyone otherwise); ``at_goal``: goal distance below 0.1.
Influence graph
    v1: dense (anyone can reach ``j`` and overlap it). v2: dense when ``M >= 3`` (a pair
    ``(i, k)`` with ``k != j`` exists), else the diagonal. v3: block diagonal by team (dense
    within a team of at least 3).
"""
from __future__ import annotations

from typing import ClassVar

import torch

from torchrl_prd.envs.base import (
    check_int,
    pairwise_distance,
    PointMassScenario,
    TaskArgumentError,
    uniform,
)

__all__ = ["CollisionV1", "CollisionV2", "CollisionV3"]

_COLLISION_PENALTY = 0.1
# Random sequential placement on one edge (length 2, spacing 0.3) can jam from 4 agents
# up; at most 4 per edge and spawn group always leaves room for the next one.
_MAX_PER_EDGE = 4
_MAX_RESAMPLES = 1000


class _CrossingScenario(PointMassScenario):
    """Perimeter spawn, overlap counting and the (team-)externality penalty."""

    info_keys = ("collisions", "at_goal")
    #: Penalise the overlaps of others (v2, v3) instead of one's own (v1).
    externality: ClassVar[bool] = False
    #: Whether observations carry the team one-hot (v3).
    observe_team: ClassVar[bool] = False

    def _set_teams(self, n_agents: int, n_teams: int) -> int:
        if n_agents % n_teams:
            raise TaskArgumentError(
                f"{self.task_name}: n_agents ({n_agents}) must be divisible by "
                f"n_teams ({n_teams})"
            )
        team_size = n_agents // n_teams
        if -(-team_size // 4) > _MAX_PER_EDGE:
            raise TaskArgumentError(
                f"{self.task_name}: at most {4 * _MAX_PER_EDGE} agents per spawn group fit "
                f"on the perimeter without overlap, got {team_size}"
            )
        self.n_teams = n_teams
        self.team = torch.arange(n_agents) // team_size
        self._same_team = self.team.unsqueeze(0) == self.team.unsqueeze(1)
        # Device copies for the step path: pairs that count, and the group-sum matrix.
        self._counted = (self._same_team & ~torch.eye(n_agents, dtype=torch.bool)).to(
            self._device
        )
        self._group_sum = self._same_team.float().to(self._device)
        return n_agents

    def sample_layout(self, n: int) -> dict[str, torch.Tensor]:
        m = self.n_agents
        edge = torch.arange(m) % 4
        pos = torch.empty(n, m, 2)
        min_sep = 2 * self.agent_radius
        for i in range(m):
            # Sequential in agents, vectorised over environments.
            pos[:, i] = self._edge_point(edge[i], uniform(-1.0, 1.0, n))
            earlier = torch.nonzero(self._same_team[i, :i]).flatten()
            for _ in range(_MAX_RESAMPLES):
                gap = torch.linalg.vector_norm(pos[:, earlier] - pos[:, i : i + 1], dim=-1)
                bad = (gap < min_sep).any(-1)
                if not bad.any():
                    break
                pos[bad, i] = self._edge_point(edge[i], uniform(-1.0, 1.0, int(bad.sum())))
            else:
                raise RuntimeError(f"{self.task_name}: could not place agent {i}")
        # The goal is straight across: the edge coordinate flips sign.
        flip = torch.where((edge % 2 == 0).unsqueeze(-1), torch.tensor([-1.0, 1.0]),
                           torch.tensor([1.0, -1.0]))
        return {"pos": pos, "goal": pos * flip}

    @staticmethod
    def _edge_point(edge: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        side = torch.full_like(t, -1.0 if int(edge) < 2 else 1.0)
        return torch.stack([side, t] if int(edge) % 2 == 0 else [t, side], dim=-1)

    def update_state_cache(self) -> None:
        overlap = (pairwise_distance(self.pos) < 2 * self.agent_radius) & self._counted
        # Overlaps of j with the agents its task counts (everyone, or teammates).
        self._n_overlaps = overlap.sum(-1).float()

    def compute_reward(self, progress: torch.Tensor) -> torch.Tensor:
        if not self.externality:
            return progress - _COLLISION_PENALTY * self._n_overlaps
        # Overlapping pairs within j's group, minus the pairs j is part of.
        group_pairs = self._n_overlaps @ self._group_sum / 2
        return progress - _COLLISION_PENALTY * (group_pairs - self._n_overlaps)

    def compute_info(self) -> dict[str, torch.Tensor]:
        return {"collisions": self._n_overlaps, **super().compute_info()}

    def observation_features(self) -> list[torch.Tensor]:
        return [self._one_hot(self.team, self.n_teams)] if self.observe_team else []

    def colour_groups(self) -> tuple[str, torch.Tensor]:
        # with one team (v1, v2) a colour per agent tells them apart instead
        return ("team", self.team) if self.n_teams > 1 else super().colour_groups()

    def influence_graph(self) -> torch.Tensor:
        m = self.n_agents
        eye = torch.eye(m, dtype=torch.bool)
        if not self.externality:
            return self._same_team | eye
        # i moves r_j through a pair (i, k) with k != j: needs a third group member.
        team_size = m // self.n_teams
        return eye | (self._same_team & (team_size >= 3))


class CollisionV1(_CrossingScenario):
    """``collision_v1``: own progress minus 0.1 per agent overlapping it (default M = 8).

    Keyword arguments: ``n_agents`` (default 8, at most 16).
    """

    task_name = "collision_v1"

    def configure(self, *, n_agents: int = 8) -> int:
        return self._set_teams(check_int(self.task_name, "n_agents", n_agents), 1)


class CollisionV2(_CrossingScenario):
    """``collision_v2``: own progress minus 0.1 per overlapping pair of *other* agents.

    Keyword arguments: ``n_agents`` (default 8, at most 16).
    """

    task_name = "collision_v2"
    externality = True

    def configure(self, *, n_agents: int = 8) -> int:
        return self._set_teams(check_int(self.task_name, "n_agents", n_agents), 1)


class CollisionV3(_CrossingScenario):
    """``collision_v3``: own progress minus 0.1 per overlapping pair of other teammates.

    Keyword arguments: ``n_agents`` (default 24) and ``n_teams`` (default 3); teams are
    contiguous blocks of ``n_agents // n_teams`` agents (at most 16 each).
    """

    task_name = "collision_v3"
    externality = True
    observe_team = True

    def configure(self, *, n_agents: int = 24, n_teams: int = 3) -> int:
        return self._set_teams(
            check_int(self.task_name, "n_agents", n_agents),
            check_int(self.task_name, "n_teams", n_teams),
        )
