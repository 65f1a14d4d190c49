"""Where the tasks' randomness lives, and how to checkpoint it.

VMAS runs every reset (and so every spawn of the PRD tasks) under its own random state:
one process-wide list ``[torch CPU state, numpy state, python random state]`` held by
``vmas.simulator.environment.Environment.vmas_random_state`` and swapped in around each
call. ``make_env(seed=...)`` / ``env.set_seed(...)`` seed that state; ``torch.manual_seed``
does not touch it. All VMAS environments of a process share it, so resets of one
environment (an evaluation env, say) advance the spawns of the others.

A run that must resume exactly therefore checkpoints :func:`get_vmas_rng_state` next to
torch's state and restores it with :func:`set_vmas_rng_state` after building its envs.
"""
from __future__ import annotations

import copy

from vmas.simulator.environment.environment import Environment

__all__ = ["get_vmas_rng_state", "set_vmas_rng_state"]


def get_vmas_rng_state() -> list:
    """A copy of VMAS's shared random state (picklable; ``torch.save`` it)."""
    return copy.deepcopy(list(Environment.vmas_random_state))


def set_vmas_rng_state(state: list) -> None:
    """Restore a state from :func:`get_vmas_rng_state` for every VMAS environment."""
    if len(state) != 3:
        raise ValueError("expected [torch state, numpy state, python random state]")
    Environment.vmas_random_state[:] = copy.deepcopy(list(state))
