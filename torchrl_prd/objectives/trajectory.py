"""Helpers along a trajectory's time axis: its dim, shifts to ``t+1``, returns and advantages.

Every loss and estimator of this package reads rollouts ``[*B, T]`` through these. TorchRL's
value functionals accept ``[*B, T, *F]`` tensors but need identical shapes and an
explicit ``time_dim`` (the default ``-2`` silently picks a feature axis on ``[B, T, M, M, 1]``).
These wrappers own that bookkeeping once: they take the root batch's time dimension, expand
``done``/``terminated`` and rewards to the value's shape, and refuse any other broadcast. On
CPU, GAE and TD(λ) run as one reverse scan (:func:`_reverse_scan`), equal to TorchRL's loops
and several times faster on PRD's pairwise layout; elsewhere, TorchRL's vectorised forms.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives.value.functional import (
    vec_generalized_advantage_estimate,
    vec_td_lambda_return_estimate,
)

# TorchRL's vectorised forms build a geometric series in γλ and fail when it underflows
# (γλ < 1e-7, e.g. λ = 0); the scan computes the same quantity there.
_MIN_VECTORISED_GAMMA_LAMBDA = 1e-7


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
    """Whether to use TorchRL's vectorised form (a convolution over time) or :func:`_reverse_scan`.

    On CPU the scan wins at every size measured (``benchmarks/value_estimators.py``): TorchRL's
    own loop runs a dozen operators per step on strided slices of the time-last layout, the
    scan one ``addcmul`` per step on contiguous time-major slices. On a GPU the vectorised form
    saves T kernel launches.
    """
    if gamma * lmbda < _MIN_VECTORISED_GAMMA_LAMBDA:
        return False
    return value.device.type != "cpu"


def _reverse_scan(
    base: torch.Tensor, coeff: torch.Tensor, time_dim: int, last: torch.Tensor | None = None
) -> torch.Tensor:
    """``x_t = base_t + coeff_t · x_{t+1}`` backwards along ``time_dim``, from
    ``x_T = last`` (zero if None); ``coeff`` broadcasts to ``base``. Returns ``base``'s layout.

    GAE and the TD(λ) return are both this recurrence (:func:`gae`, :func:`td_lambda_return`).
    ``base`` is the callers' own temporary: already time-major and contiguous, it is written in
    place.
    """
    base = base.movedim(time_dim, 0).contiguous()  # the output, written step by step
    coeff = coeff.movedim(time_dim, 0)
    if last is not None:
        base[-1].addcmul_(coeff[-1], last.movedim(time_dim, 0)[-1])
    for t in range(base.shape[0] - 2, -1, -1):
        base[t].addcmul_(coeff[t], base[t + 1])
    return base.movedim(0, time_dim).contiguous()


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
    ``next_value``; termination does not. Equal to TorchRL's
    ``generalized_advantage_estimate`` (tested).
    """
    reward = expand_as_value(reward, value, "reward")
    done = expand_as_value(done, value, "done")
    terminated = expand_as_value(terminated, value, "terminated")
    if _vectorised(gamma, lmbda, value):
        advantage, _ = vec_generalized_advantage_estimate(
            gamma, lmbda, value, next_value, reward, done, terminated, time_dim=time_dim
        )
        return advantage
    # A_t = δ_t + γλ (1 − d_t) A_{t+1},  δ_t = r_t + γ (1 − term_t) V(s_{t+1}) − V(s_t)
    delta = torch.where(terminated, reward, reward + gamma * next_value) - value
    return _reverse_scan(delta, (~done) * (gamma * lmbda), time_dim)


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
    """TD(λ) return along ``time_dim`` bootstrapped from ``next_value`` (same rules as
    :func:`gae`). Equal to TorchRL's ``td_lambda_return_estimate`` (tested)."""
    reward = expand_as_value(reward, next_value, "reward")
    done = expand_as_value(done, next_value, "done")
    terminated = expand_as_value(terminated, next_value, "terminated")
    if _vectorised(gamma, lmbda, next_value):
        return vec_td_lambda_return_estimate(
            gamma, lmbda, next_value, reward, done, terminated, time_dim=time_dim
        )
    # G_t = r_t + γ [(1 − λ') V(s_{t+1}) + λ' G_{t+1}] within a trajectory, r_t + γ V(s_{t+1})
    # at its end (V = 0 past a termination), and G_T = V(s_T) past the batch's last step
    bootstrap = next_value.masked_fill(terminated, 0.0)
    keep = (~done) * (gamma * lmbda)
    base = reward + bootstrap * (gamma - keep)
    return _reverse_scan(base, keep, time_dim, last=bootstrap)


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
