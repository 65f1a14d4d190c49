"""MPE point-mass dynamics and the two ways to act: five discrete actions or continuous forces.

The paper's tasks use the multi-agent particle environment (MPE) physics:
``v <- (1 - damping) v + F / m * dt`` then ``p <- p + v * dt`` with ``dt = 0.1``,
``damping = 0.25``, ``m = 1`` and five discrete actions (no-op, -x, +x, -y, +y), each a
force of 5. The terminal speed is ``5 * 0.1 / 0.25 = 2`` units/s and, from rest, a held
action covers 2 units in 13 steps. VMAS integrates exactly this update (``World.step``
with one substep, ``drag = damping``), so only the action mapping needs work here.

VMAS turns a discrete action ``a`` in ``range(n)`` into a scalar ``u`` in ``[-1, 1]``
(moving ``a = 0`` to the middle level so that it means "no force"). With one action
dimension of 5 levels the map is ``a -> u``: 0 -> 0, 1 -> -1, 2 -> -0.5, 3 -> 0.5,
4 -> 1. :func:`action_forces` inverts that map and looks the force up in one vectorised
call for all agents, so the per-step cost does not grow with Python work per agent.

Continuous actions (``continuous_actions=True``) use VMAS's own continuous interface: two
action dims ``u`` in ``[-1, 1]^2`` (VMAS's ``u_range = 1``, checked or clamped by VMAS) and
the force ``FORCE * u`` (:func:`continuous_forces`), so a full action along one axis is the
discrete action's force of 5 (MPE's continuous actions have the same scale; a diagonal
``(1, 1)`` reaches ``5 sqrt(2)``). :class:`FiveWayInterface` and
:class:`ContinuousForceInterface` hold each one's VMAS agent settings and force maps; a
scenario picks one when it builds its world.

Contact (``paired_agents``) is MPE's soft collision, computed here for all pairs at once
(VMAS's own collision loop visits agent pairs in Python and dominates a 30-agent step):
``F_ab = 100 * (p_a - p_b) / |p_a - p_b| * k * log(1 + exp((r_a + r_b - |p_a - p_b|) / k))``
with ``k = 1e-3``.
"""
from __future__ import annotations

import functools

import torch
from vmas.simulator.dynamics.common import Dynamics

__all__ = [
    "AGENT_RADIUS",
    "DAMPING",
    "DT",
    "FORCE",
    "MASS",
    "N_ACTIONS",
    "ActionInterface",
    "ContinuousForceInterface",
    "ContinuousForceDynamics",
    "FiveWayInterface",
    "FiveWayDynamics",
    "action_forces",
    "contact_forces",
    "continuous_forces",
    "discrete_forces",
]

DT = 0.1
DAMPING = 0.25
MASS = 1.0
FORCE = 5.0
N_ACTIONS = 5
AGENT_RADIUS = 0.15
CONTACT_FORCE = 100.0
CONTACT_MARGIN = 1e-3

# Unit force of each action: no-op, -x, +x, -y, +y.
_ACTION_DIRECTIONS = torch.tensor(
    [[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]]
)
# Unit force of each VMAS level ``round(2 u + 2)``; levels 0..4 are actions 1, 2, 0, 3, 4.
_LEVEL_DIRECTIONS = torch.tensor(
    [[-1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, -1.0], [0.0, 1.0]]
)


@functools.lru_cache(maxsize=None)
def _table(directions: torch.Tensor, device: torch.device) -> torch.Tensor:
    # Cached per device: no host-to-device copy in the step path.
    return (directions * FORCE).to(device)


class FiveWayDynamics(Dynamics):
    """One discrete action dimension of five levels whose force the scenario sets.

    VMAS processes actions agent by agent; the scenario converts all of them at once in
    its ``pre_step`` (see :func:`action_forces`), so this per-agent hook does nothing.
    """

    @property
    def needed_action_size(self) -> int:
        return 1

    def process_action(self) -> None:
        return


class ContinuousForceDynamics(Dynamics):
    """Two continuous action dims ``u`` in ``[-1, 1]^2`` whose force the scenario sets.

    Like :class:`FiveWayDynamics`, the scenario converts all agents' actions at once in its
    ``pre_step`` (see :func:`continuous_forces`).
    """

    @property
    def needed_action_size(self) -> int:
        return 2

    def process_action(self) -> None:
        return


def action_forces(u: torch.Tensor) -> torch.Tensor:
    """Forces ``[*B, 2]`` from VMAS's processed discrete actions ``u`` ``[*B]``.

    Args:
        u (torch.Tensor): The scalar VMAS wrote into ``agent.action.u`` for the five-level action,
            one of ``{-1, -0.5, 0, 0.5, 1}``.
    """
    level = (u * 2 + 2).round().long().clamp_(0, N_ACTIONS - 1)
    return _table(_LEVEL_DIRECTIONS, u.device)[level]


def discrete_forces(action: torch.Tensor) -> torch.Tensor:
    """Forces ``[*B, 2]`` of integer actions ``[*B]`` in ``range(5)``."""
    return _table(_ACTION_DIRECTIONS, action.device)[action]


def contact_forces(pos: torch.Tensor, min_dist: float) -> torch.Tensor:
    """MPE contact forces ``[*B, M, 2]`` on each of ``M`` discs at ``pos`` ``[*B, M, 2]``.

    Args:
        pos (torch.Tensor): Disc centres.
        min_dist (float): Sum of two radii: the distance below which discs interpenetrate.
    """
    x, y = pos[..., 0], pos[..., 1]
    dist = torch.hypot(x.unsqueeze(-1) - x.unsqueeze(-2), y.unsqueeze(-1) - y.unsqueeze(-2))
    penetration = torch.nn.functional.softplus(min_dist - dist, beta=1 / CONTACT_MARGIN)
    # Coincident centres (the diagonal included) push in no defined direction.
    scale = torch.where(dist > 1e-6, CONTACT_FORCE * penetration / dist.clamp_min(1e-6), 0.0)
    # sum_b scale_ab (p_a - p_b) = p_a sum_b scale_ab - (scale @ p)_a
    return pos * scale.sum(-1, keepdim=True) - scale @ pos


def continuous_forces(u: torch.Tensor) -> torch.Tensor:
    """Forces ``[*B, 2]`` of continuous actions ``u`` ``[*B, 2]`` in ``[-1, 1]^2``."""
    return FORCE * u


class ActionInterface:
    """One way of acting in the PRD tasks: the VMAS agent's settings and the force maps.

    A scenario picks one when it builds its world (``PointMassScenario.continuous_actions``);
    VMAS's per-agent step calls :meth:`vmas_forces`, the batched TorchRL step :meth:`forces`.
    """

    #: whether VMAS runs with ``continuous_actions=True``
    continuous: bool = False

    def agent_kwargs(self) -> dict:
        """The VMAS ``Agent`` arguments that fix its action: dynamics, discrete levels."""
        raise NotImplementedError

    def vmas_forces(self, u: torch.Tensor) -> torch.Tensor:
        """Forces ``[B, M, 2]`` from VMAS's processed ``agent.action.u`` stacked over agents."""
        raise NotImplementedError

    def forces(self, action: torch.Tensor, *, clamp: bool = False) -> torch.Tensor:
        """Forces ``[B, M, 2]`` of a TorchRL step's actions, checked as VMAS checks them."""
        raise NotImplementedError


class FiveWayInterface(ActionInterface):
    """The paper's five discrete actions: one five-level VMAS action dim, categorical ``[B, M]``."""

    continuous = False

    def agent_kwargs(self) -> dict:
        return {"dynamics": FiveWayDynamics(), "discrete_action_nvec": [N_ACTIONS]}

    def vmas_forces(self, u: torch.Tensor) -> torch.Tensor:
        return action_forces(u[..., 0])

    def forces(self, action: torch.Tensor, *, clamp: bool = False) -> torch.Tensor:
        action = action.long()
        # A negative index would silently pick another action's force.
        if action.numel() and (action.min() < 0 or action.max() >= N_ACTIONS):
            raise ValueError(f"actions must lie in range({N_ACTIONS}), got {action.unique()}")
        return discrete_forces(action)


class ContinuousForceInterface(ActionInterface):
    """VMAS's continuous interface: ``u`` ``[B, M, 2]`` in ``[-1, 1]^2``, force ``FORCE * u``.

    Out-of-range actions raise, as in VMAS, unless the environment clamps them
    (``clamp_actions=True``).
    """

    continuous = True

    def agent_kwargs(self) -> dict:
        return {"dynamics": ContinuousForceDynamics()}

    def vmas_forces(self, u: torch.Tensor) -> torch.Tensor:
        return continuous_forces(u)

    def forces(self, action: torch.Tensor, *, clamp: bool = False) -> torch.Tensor:
        if clamp:
            action = action.clamp(-1.0, 1.0)
        elif action.numel() and action.abs().max() > 1.0:
            raise ValueError(
                f"continuous actions must lie in [-1, 1] (VMAS's u_range), got values in "
                f"[{action.min().item():.3g}, {action.max().item():.3g}]; build the env with "
                "clamp_actions=True to clamp them"
            )
        return continuous_forces(action)
