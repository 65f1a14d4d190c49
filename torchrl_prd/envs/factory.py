"""``factory``: an asymmetric task where suppliers work only for their assembler.

Every paper task has a symmetric influence graph, so a PRD implementation that uses the
transposed relevant set passes all of them. Here influence runs one way: a supplier's
action moves only its assembler's reward, the assembler's action moves only its own.

Layout
    ``n_cells`` cells (default 3, ``M = 3 * n_cells``) stacked as horizontal bands of
    ``[-1, 1]^2``, cell ``c`` centred at ``y_c = -1 + (c + 0.5) h`` with ``h = 2 / n_cells``.
    Cell ``c`` holds agents ``3c`` and ``3c + 1`` (suppliers) and ``3c + 2`` (its
    assembler)::

        y_c + h/4   S0-dock o                               (band of cell c)
        y_c                    S0 S1 A spawn        o station
        y_c - h/4   S1-dock o
                   x = -0.8     x in [-0.3, 0.3]   x = 0.8

    Supplier docks sit on the left at ``(-0.8, y_c +- h/4)``, the assembler's station on
    the right at ``(0.8, y_c)``, each jittered by ``U(-d, d)^2`` with
    ``d = min(0.1, h / 8)``. All three agents spawn at ``x ~ U(-0.3, 0.3)``,
    ``y ~ y_c + U(-h/4, h/4)``. No contact (agents pass through each other), no walls.
Reward
    supplier: ``-0.01`` every step (a constant time cost: nothing it or anyone does
    changes it). Assembler: one-step progress toward its station ``+ 0.05`` per step for
    each of its two suppliers standing at its own dock (centre closer than 0.2).
Observation
    ``[pos (2), vel (2), goal (2), role one-hot (2: supplier, assembler), cell one-hot
    (n_cells)]`` -- 11 by default; a supplier's goal is its dock, the assembler's its
    station.
Info
    ``at_goal``: goal distance below 0.2 (a supplier at its dock earns its assembler the
    bonus).
Influence graph (asymmetric)
    ``[s, assembler(s)]`` for each supplier ``s`` and ``[a, a]`` for each assembler; no
    supplier influences itself, nothing influences a supplier, and an assembler does
    not influence its suppliers.
"""
from __future__ import annotations

import torch

from torchrl_prd.envs.base import check_int, PointMassScenario, TaskArgumentError, uniform

__all__ = ["Factory"]

_CELL = 3  # two suppliers, one assembler
_TIME_COST = 0.01
_SUPPLY_BONUS = 0.05
_DOCK_RADIUS = 0.2


class Factory(PointMassScenario):
    """``factory`` (default M = 9: three cells of two suppliers and one assembler).

    Keyword arguments: ``n_agents`` (a multiple of 3, default 9) and/or ``n_cells``
    (``n_agents // 3``); when both are given they must agree.
    """

    task_name = "factory"
    goal_radius = _DOCK_RADIUS

    def configure(self, *, n_agents: int | None = None, n_cells: int | None = None) -> int:
        if n_cells is not None:
            check_int(self.task_name, "n_cells", n_cells)
        if n_agents is None:
            n_agents = _CELL * (3 if n_cells is None else n_cells)
        check_int(self.task_name, "n_agents", n_agents, minimum=_CELL)
        if n_agents % _CELL:
            raise TaskArgumentError(
                f"{self.task_name}: n_agents must be a multiple of 3, got {n_agents}"
            )
        if n_cells is not None and n_cells * _CELL != n_agents:
            raise TaskArgumentError(
                f"{self.task_name}: n_agents ({n_agents}) != 3 * n_cells ({n_cells})"
            )
        self.n_cells = n_agents // _CELL
        index = torch.arange(n_agents)
        self.cell = index // _CELL
        self.is_assembler = index % _CELL == _CELL - 1
        self._assemblers = torch.nonzero(self.is_assembler).flatten().to(self._device)
        self._suppliers = torch.nonzero(~self.is_assembler).flatten().to(self._device)
        return n_agents

    def sample_layout(self, n: int) -> dict[str, torch.Tensor]:
        c, m = self.n_cells, self.n_agents
        h = 2.0 / c
        y_c = (-1.0 + (torch.arange(c) + 0.5) * h).repeat_interleave(_CELL)  # [M]
        slot = torch.arange(m) % _CELL
        # Supplier 0 dock above the cell's centre line, supplier 1 below, station on it.
        goal_x = torch.where(self.is_assembler, 0.8, -0.8)
        goal_y = y_c + torch.tensor([h / 4, -h / 4, 0.0])[slot]
        d = min(0.1, h / 8)
        goal = torch.stack([goal_x, goal_y], -1) + uniform(-d, d, n, m, 2)
        pos = torch.stack(
            [uniform(-0.3, 0.3, n, m), y_c + uniform(-h / 4, h / 4, n, m)], dim=-1
        )
        return {"pos": pos, "goal": goal}

    def compute_reward(self, progress: torch.Tensor) -> torch.Tensor:
        docked = (self.dist[:, self._suppliers] < _DOCK_RADIUS).float()
        docked_per_cell = docked.view(self._batch_dim, self.n_cells, _CELL - 1).sum(-1)
        reward = torch.full_like(progress, -_TIME_COST)
        reward[:, self._assemblers] = (
            progress[:, self._assemblers] + _SUPPLY_BONUS * docked_per_cell
        )
        return reward

    def observation_features(self) -> list[torch.Tensor]:
        return [
            self._one_hot(self.is_assembler.long(), 2),
            self._one_hot(self.cell, self.n_cells),
        ]

    def colour_groups(self) -> tuple[str, torch.Tensor]:
        return "cell", self.cell

    def agent_roles(self) -> tuple[tuple[str, ...], torch.Tensor]:
        return ("supplier", "assembler"), self.is_assembler.long()

    def influence_graph(self) -> torch.Tensor:
        m = self.n_agents
        index = torch.arange(m)
        assembler_of = self.cell * _CELL + (_CELL - 1)
        graph = torch.zeros(m, m, dtype=torch.bool)
        graph[index, assembler_of] = True  # suppliers -> their assembler, assembler -> itself
        return graph
