"""The update for one collected batch: a joint actor-critic step, then critic-only steps.

The paper updates actor and critic once per episode. Collecting many episodes per batch keeps
the actor's step per batch (its gradient averages the batch's episodes) but would starve the
critic, which must move its attention off uniform before PRD's relevant sets mean anything;
:func:`fit_critic` gives it minibatch steps of its own. ``precision`` runs the networks'
forward passes in fp32 or under bf16 autocast (:mod:`~torchrl_prd.training.precision`).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

from torchrl_prd.training.precision import autocast, data_device

__all__ = [
    "NonFiniteLossError",
    "clipped_step",
    "fit_critic",
    "fixed_advantage",
    "make_optimizers",
    "optimise",
    "update",
]


class NonFiniteLossError(FloatingPointError):
    """A loss term became NaN or infinite; ``term`` names it."""

    def __init__(self, term: str, message: str):
        super().__init__(message)
        self.term = term


def make_optimizers(loss: LossModule, actor_lr: float, critic_lr: float):
    """Adam for the actor's and the critic's parameters (paper: 1e-3 and 1e-2)."""
    actor = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=actor_lr)
    critic = torch.optim.Adam(loss.critic_network_params.values(True, True), lr=critic_lr)
    return actor, critic


def fixed_advantage(
    loss: LossModule, data: TensorDictBase, precision: str = "fp32"
) -> TensorDictBase:
    """A shallow copy of ``data`` with the advantages (and critic targets) of the current
    critic, which the loss then reuses: fixed across epochs and minibatches, as in PPO.

    PRD's losses compute them with ``compute_advantage``; TorchRL's PPO losses with their value
    estimator on the detached critic, as their ``forward`` does when none is given.
    """
    if hasattr(loss, "compute_advantage"):
        with autocast(precision, data_device(data)):
            return loss.compute_advantage(data)
    data = data.clone(False)
    with torch.no_grad(), autocast(precision, data_device(data)):
        loss.value_estimator(
            data,
            params=loss.critic_network_params.detach(),
            target_params=loss.target_critic_network_params,
        )
    return data


def optimise(
    loss: LossModule,
    data: TensorDictBase,
    actor_optim: torch.optim.Optimizer,
    critic_optim: torch.optim.Optimizer,
    *,
    max_grad_norm: float,
    epochs: int = 1,
    minibatches: int = 1,
    precision: str = "fp32",
) -> TensorDictBase:
    """``epochs`` passes over ``data``, each one step per minibatch; returns the first step's
    loss terms.

    With ``minibatches > 1`` each epoch splits ``data``'s frames at random into that many
    minibatches (after :func:`fixed_advantage`: a frame carries its advantage, the time axis is
    no longer needed). ``loss_objective + loss_entropy`` train the actor, ``loss_critic`` the
    critic (each term only reaches its own network's parameters, so one backward pass serves
    both). Raises :class:`NonFiniteLossError` before stepping if any term is not finite.
    """
    if minibatches < 1:
        raise ValueError(f"minibatches must be >= 1, got {minibatches}")
    if epochs > 1 or minibatches > 1:
        data = fixed_advantage(loss, data, precision)
    first = None
    for _ in range(epochs):
        if minibatches == 1:
            batches = (data,)
        else:
            frames = data.reshape(-1)
            order = torch.randperm(frames.shape[0], device=frames.device)
            batches = tuple(frames[index] for index in order.tensor_split(minibatches))
        for batch in batches:
            with autocast(precision, data_device(batch)):
                terms = loss(batch)
            _check_finite(terms)
            actor_optim.zero_grad(set_to_none=True)
            critic_optim.zero_grad(set_to_none=True)
            (terms["loss_objective"] + terms["loss_entropy"] + terms["loss_critic"]).backward()
            for optim in (actor_optim, critic_optim):
                clipped_step(optim, max_grad_norm)
            first = terms.detach() if first is None else first
    return first


def _check_finite(terms: TensorDictBase) -> None:
    for name, value in terms.items():
        if name.startswith("loss_") and not torch.isfinite(value).all():
            raise NonFiniteLossError(name, f"{name} is {value.item()}")


def clipped_step(optim: torch.optim.Optimizer, max_grad_norm: float) -> None:
    """Clip the gradient norm of ``optim``'s parameters to ``max_grad_norm``, then step."""
    params = [p for group in optim.param_groups for p in group["params"]]
    torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    optim.step()


def fit_critic(
    loss: LossModule,
    data: TensorDictBase,
    critic_optim: torch.optim.Optimizer,
    *,
    minibatches: int,
    max_grad_norm: float,
    target_updater=None,
    precision: str = "fp32",
) -> TensorDictBase | None:
    """``minibatches`` critic-only steps on disjoint random subsets of ``data``'s environments.

    Each step splits along the first batch dimension (whole trajectories, so the time axis
    and its returns stay intact) and recomputes the critic's TD(λ) targets on its minibatch
    with the current critic (the loss does so whenever ``data`` carries no precomputed
    targets). Only ``loss_critic`` is back-propagated and only the critic's optimiser steps:
    the actor is untouched; a target network (``target_updater``) follows after every step.
    The actor being fixed, a loss with ``with_policy_inputs`` / ``critic_loss`` (this package's)
    runs it once on the whole batch and then only the critic per step; any other loss (e.g.
    TorchRL's PPO) runs its ``forward``. Returns the last step's loss terms (``None`` for 0
    minibatches).
    """
    if minibatches < 0:
        raise ValueError(f"minibatches must be >= 0, got {minibatches}")
    if minibatches == 0:
        return None
    n_envs = data.shape[0]
    if minibatches > n_envs:
        raise ValueError(
            f"critic minibatches ({minibatches}) must not exceed the batch's "
            f"{n_envs} environments (its first dimension)"
        )
    critic_loss = loss
    if hasattr(loss, "with_policy_inputs"):  # CreditAssignmentLoss: the actor runs once
        critic_loss = loss.critic_loss
        with autocast(precision, data_device(data)):
            data = loss.with_policy_inputs(data)
    for index in torch.randperm(n_envs, device=data.device).tensor_split(minibatches):
        with autocast(precision, data_device(data)):
            terms = critic_loss(data[index])
        _check_finite(terms)
        critic_optim.zero_grad(set_to_none=True)
        terms["loss_critic"].backward()
        clipped_step(critic_optim, max_grad_norm)
        if target_updater is not None:
            target_updater.step()
    return terms.detach()


def update(
    loss: LossModule,
    data: TensorDictBase,
    actor_optim: torch.optim.Optimizer,
    critic_optim: torch.optim.Optimizer,
    *,
    max_grad_norm: float,
    epochs: int = 1,
    minibatches: int = 1,
    critic_minibatches: int = 0,
    target_updater=None,
    threshold=None,
    warmup=None,
    precision: str = "fp32",
) -> TensorDictBase:
    """The training update for one collected batch: :func:`optimise`, :func:`fit_critic`, then
    the followers.

    The joint step's terms are returned (the actor's view of the batch); with critic
    minibatches, ``critic_loss_last`` and ``critic_explained_variance_last`` add the last
    critic-only step's fit. A target network (COMA's, or PRD's with a target critic) moves
    after every critic step, and the ε schedule (``threshold``) and the Shared-AC warm-up
    (``warmup``, PRD's ``dropped_stream_weight``) advance by the number of episodes that ended
    in ``data`` (the paper schedules ε over episodes). ``precision`` (``"fp32"`` or ``"bf16"``)
    is the networks' arithmetic in every step.
    """
    terms = optimise(
        loss, data, actor_optim, critic_optim, max_grad_norm=max_grad_norm, epochs=epochs,
        minibatches=minibatches, precision=precision,
    )
    if target_updater is not None:
        target_updater.step()
    critic_terms = fit_critic(
        loss, data, critic_optim, minibatches=critic_minibatches, max_grad_norm=max_grad_norm,
        target_updater=target_updater, precision=precision,
    )
    if critic_terms is not None:
        terms.set("critic_loss_last", critic_terms["loss_critic"])
        if "explained_variance" in critic_terms.keys():
            terms.set("critic_explained_variance_last", critic_terms["explained_variance"])
    episodes = int(data["next", "done"].sum())
    for schedule in (threshold, warmup):
        if schedule is not None:
            schedule.step(episodes)
    return terms
