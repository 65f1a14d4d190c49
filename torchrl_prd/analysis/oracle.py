r"""A behavioural oracle of influence: branch one agent's action, replay, compare returns.

The structural influence graph (``influence_graph``: can a_i *ever* move r_j) overstates what
matters under a given policy where agents rarely meet (collision v3) and says nothing of
influence through other agents' reactions. :func:`behavioural_influence` measures it under the
current policy: from states the policy reaches, for each agent i and each of its actions b it
copies the vectorised env (``copy.deepcopy``: the simulator's state is its tensors), takes the
policy's joint action with ``a_i`` replaced by ``b``, continues ``horizon − 1`` steps with the
policy and records every stream's discounted return. All branches replay the policy's sampling
noise from one seed (common random numbers), so two branches differ only through what ``b``
changed. The influence is the variance of ``G_j`` across agent i's actions, averaged over the
states:

.. math::

    I_{ij} = \mathbb{E}_s\, \mathrm{Var}_{b \sim \mathcal U(A)} G_j(s, a_{-i}, b)

A pair with ``I_ij`` above ``tolerance`` times stream j's strongest influence is a behavioural
influence (:func:`behavioural_graph`). Categorical actions only. ``examples/relevance_oracle.py``
grades trained runs' relevance against it and against the structural graph.
"""
from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

__all__ = ["behavioural_influence", "behavioural_graph"]


@torch.no_grad()
def behavioural_influence(
    env: EnvBase,
    policy,
    *,
    branch_steps: tuple[int, ...] = (5, 15, 25),
    horizon: int = 10,
    gamma: float = 0.99,
    seed: int = 0,
    group: str = "agents",
) -> torch.Tensor:
    """``I_ij`` ``[M, M]`` (module docstring) from ``env.batch_size`` states at each step of
    ``branch_steps`` (steps of an episode the policy plays from a reset; a branch collects
    no reward after its episode ends).

    Args:
        env: a vectorised env with batch size ``[N]`` whose state ``copy.deepcopy`` copies
            (a VMAS env does), categorical actions under ``(group, "action")`` and per-agent
            rewards ``(group, "reward")`` ``[N, M, 1]``.
        policy: a TensorDict module writing ``(group, "action")`` (e.g. the trained actor).
        branch_steps: the steps at which to branch, increasing.
        horizon: steps of each branch, the first with the replaced action.
        gamma: the discount of the branches' returns.
        seed: the seed of the reset and of the common random numbers.
    """
    if list(branch_steps) != sorted(branch_steps) or branch_steps[0] < 0:
        raise ValueError(f"branch_steps must be increasing and >= 0, got {branch_steps}")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    action_key = (group, "action")
    n_actions = env.full_action_spec[action_key].space.n
    devices = [env.device] if env.device is not None and env.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):  # the caller's RNG is left as it was
        torch.manual_seed(seed)
        env.set_seed(seed)  # (the env itself is reset: it is the caller's no more)
        return _influence(env, policy, branch_steps, horizon, gamma, seed, group, n_actions)


def _influence(env, policy, branch_steps, horizon, gamma, seed, group, n_actions):
    action_key = (group, "action")
    td = env.reset()
    n_agents = td[group, "observation"].shape[-2]
    influence, states, step = torch.zeros(n_agents, n_agents), 0, 0
    for branch_at in branch_steps:
        while step < branch_at:
            td = env.step(policy(td))
            if td["next", "done"].any():
                raise ValueError(
                    f"an episode ended at step {step + 1}, before the branch at {branch_at}: "
                    "branch_steps must lie inside the episodes"
                )
            td = td["next"].exclude("reward", (group, "reward"))
            step += 1
        joint = policy(td.clone())[action_key]  # the policy's actions at the branch point
        for i in range(n_agents):
            returns = torch.stack(
                [_branch_return(env, td, joint, i, b, horizon, gamma, seed, policy, group)
                 for b in range(n_actions)]
            )  # [A, N, M]
            influence[i] += returns.var(0, unbiased=False).mean(0)
        states += 1
    return influence / states


def _branch_return(env, td, joint, agent, action, horizon, gamma, seed, policy, group):
    branch = copy.deepcopy(env)
    current: TensorDictBase = td.clone()
    first = joint.clone()
    first[..., agent] = action
    current[group, "action"] = first
    torch.manual_seed(seed + 1)  # the same continuation noise in every branch
    total, discount = 0.0, 1.0
    running = torch.ones(td.batch_size, dtype=torch.bool, device=td.device)  # [N]
    for t in range(horizon):
        if t > 0:
            current = policy(current)
        out = branch.step(current)
        reward = out["next", group, "reward"][..., 0]  # [N, M]
        total = total + discount * reward * running.unsqueeze(-1)  # nothing after an end
        running = running & ~out["next", "done"].reshape(running.shape)
        discount *= gamma
        current = out["next"].exclude("reward", (group, "reward"))
    return total  # [N, M]


def behavioural_graph(influence: torch.Tensor, tolerance: float = 0.05) -> torch.Tensor:
    """Bool ``[M, M]``: ``I_ij > tolerance · max_k I_kj``, a share of stream j's strongest
    influence (a stream nobody moves has none)."""
    column_max = influence.amax(-2, keepdim=True)
    return (influence > tolerance * column_max) & (column_max > 0)
