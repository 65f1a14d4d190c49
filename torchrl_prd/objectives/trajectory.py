"""Helpers along a trajectory's time axis: its dim, shifts to ``t+1``, returns and advantages.

Every loss and estimator of this package reads rollouts ``[*B, T]`` through these. TorchRL's
value functionals accept ``[*B, T, *F]`` tensors but need identical shapes and an
explicit ``time_dim`` (the default ``-2`` silently picks a feature axis on ``[B, T, M, M, 1]``).
These wrappers own that bookkeeping once: they take the root batch's time dimension, expand
``done``/``terminated`` and rewards to the value's shape, and refuse any other broadcast.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives.value.functional import (
    generalized_advantage_estimate,
    td_lambda_return_estimate,
    vec_generalized_advantage_estimate,
    vec_td_lambda_return_estimate,
)

# TorchRL's vectorised forms build a geometric series in γλ and fail when it underflows
# (γλ < 1e-7, e.g. λ = 0); the loop forms compute the same quantity there.
_MIN_VECTORISED_GAMMA_LAMBDA = 1e-7
# on CPU the loop over time wins from about this many elements on (benchmarks/value_estimators.py)
_LOOP_ON_CPU_FROM_ELEMENTS = 2**15


__all__ = [
    "time_dim_of",
    "expand_as_value",
    "gae",
    "td_lambda_return",
    "shift_to_next",
    "continues",
    "bootstrap_action_input",
]


def time_dim_of(tensordict: TensorDictBase) -> int:
    """The time dimension of a root batch ``[*B, T]``: a dim named ``"time"``, else the last."""
    names = tensordict.names if tensordict.batch_dims else []
    if "time" in names:
        return names.index("time")
    if tensordict.batch_dims == 0:
        raise ValueError(
            "expected a tensordict with a time dimension (batch [*B, T]), got batch_size=[]"
        )
    return tensordict.batch_dims - 1


def expand_as_value(signal: torch.Tensor, value: torch.Tensor, name: str) -> torch.Tensor:
    """Expand ``signal`` to ``value.shape`` without ever guessing where an agent dim goes.

    ``signal`` either has ``value``'s number of dims (size-1 dims are expanded), or is
    ``value.shape[:k] + (1,)`` — a root ``[*B, T, 1]`` done flag or team reward — and gets
    singletons inserted before its last dim. A per-agent signal meant for another axis (PRD's
    reward of agent ``j`` on ``[..., i, j, 1]``) must be unsqueezed by the caller first.
    """
    if signal.shape == value.shape:
        return signal
    k = signal.ndim - 1
    if signal.ndim < value.ndim and (
        signal.shape[-1] != 1 or signal.shape[:k] != value.shape[:k]
    ):
        raise ValueError(
            f"{name} of shape {tuple(signal.shape)} cannot be aligned with values of shape "
            f"{tuple(value.shape)}: expected the value's leading dims {tuple(value.shape[:k])} "
            "followed by a trailing 1"
        )
    s = signal
    while s.ndim < value.ndim:
        s = s.unsqueeze(-2)
    try:
        return s.expand(value.shape)
    except RuntimeError:
        raise ValueError(
            f"{name} of shape {tuple(signal.shape)} cannot be broadcast to values of shape "
            f"{tuple(value.shape)}"
        ) from None


def _vectorised(gamma: float, lmbda: float, value: torch.Tensor) -> bool:
    """Whether to use TorchRL's vectorised form (a convolution over time) or its loop over time.

    On CPU the loop is several times faster on large pairwise batches (T = 50,
    ``[32, 50, 30, 30, 1]``: GAE 13 ms vs 57 ms, TD(λ) 9 ms vs 59 ms) and slower on small ones
    (``[2, 50, 8, 8, 1]``: TD(λ) 1.5 ms vs 0.4 ms), see ``benchmarks/value_estimators.py``; on a
    GPU the vectorised form saves T kernel launches.
    """
    if gamma * lmbda < _MIN_VECTORISED_GAMMA_LAMBDA:
        return False
    return value.device.type != "cpu" or value.numel() < _LOOP_ON_CPU_FROM_ELEMENTS


def gae(
    gamma: float,
    lmbda: float,
    value: torch.Tensor,
    next_value: torch.Tensor,
    reward: torch.Tensor,
    done: torch.Tensor,
    terminated: torch.Tensor,
    *,
    time_dim: int,
) -> torch.Tensor:
    """GAE of ``reward`` against ``value`` along ``time_dim``; any trailing feature dims.

    ``reward``, ``done`` and ``terminated`` may be "shorter" than ``value`` (see
    :func:`expand_as_value`). Truncation (``done & ~terminated``) bootstraps from
    ``next_value``; termination does not.
    """
    reward = expand_as_value(reward, value, "reward")
    done = expand_as_value(done, value, "done")
    terminated = expand_as_value(terminated, value, "terminated")
    fn = (
        vec_generalized_advantage_estimate
        if _vectorised(gamma, lmbda, value)
        else generalized_advantage_estimate
    )
    advantage, _ = fn(gamma, lmbda, value, next_value, reward, done, terminated, time_dim=time_dim)
    return advantage


def td_lambda_return(
    gamma: float,
    lmbda: float,
    next_value: torch.Tensor,
    reward: torch.Tensor,
    done: torch.Tensor,
    terminated: torch.Tensor,
    *,
    time_dim: int,
) -> torch.Tensor:
    """TD(λ) return along ``time_dim`` bootstrapped from ``next_value`` (same rules as :func:`gae`)."""
    reward = expand_as_value(reward, next_value, "reward")
    done = expand_as_value(done, next_value, "done")
    terminated = expand_as_value(terminated, next_value, "terminated")
    fn = (
        vec_td_lambda_return_estimate
        if _vectorised(gamma, lmbda, next_value)
        else td_lambda_return_estimate
    )
    return fn(gamma, lmbda, next_value, reward, done, terminated, time_dim=time_dim)


def shift_to_next(x: torch.Tensor, time_dim: int) -> torch.Tensor:
    """``x[t+1]`` along ``time_dim`` (the last step wraps around; mask it with :func:`continues`)."""
    return torch.roll(x, shifts=-1, dims=time_dim)


def continues(done: torch.Tensor, time_dim: int) -> torch.Tensor:
    """Bool ``[*B, T]``: row ``t+1`` continues row ``t``'s trajectory (``t`` not last, not done).

    ``done`` is the root ``("next", "done")`` ``[*B, T, 1]`` of contiguous collector data.
    """
    done = done.squeeze(-1)
    exists = torch.ones(done.shape[time_dim], dtype=torch.bool, device=done.device)
    exists[-1] = False
    view = [1] * done.ndim
    view[time_dim] = -1
    return exists.view(view) & ~done


def bootstrap_action_input(
    action_onehot: torch.Tensor,
    next_probs: torch.Tensor,
    done: torch.Tensor,
    time_dim: int,
) -> torch.Tensor:
    """The action input for the critic at ``s_{t+1}``: ``a_{t+1}`` where the data has it.

    Action-conditioned critics (PRD's ``V_ij(s, a^{-i})``, COMA's ``Q(s, a)``) bootstrap from
    the actions taken at ``t+1``. The batch holds them in row ``t+1`` when ``t`` is not the last
    step and the episode did not end at ``t``. Elsewhere (a truncation, the batch's edge) no
    action was taken, so the policy's probabilities ``π(s_{t+1})`` stand in as a soft action.

    Args:
        action_onehot: ``[*B, T, M, A]`` one-hot actions taken at each step.
        next_probs: ``[*B, T, M, A]`` policy probabilities at the next observation.
        done: root ``("next", "done")`` ``[*B, T, 1]``.
        time_dim: the root batch's time dimension.
    """
    cont = continues(done, time_dim)[..., None, None]
    return torch.where(cont, shift_to_next(action_onehot, time_dim), next_probs)
