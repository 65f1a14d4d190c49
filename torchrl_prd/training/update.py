"""One optimisation step of an actor-critic loss: actor and critic with their own optimisers."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

__all__ = ["NonFiniteLossError", "make_optimizers", "optimise", "update"]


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


def optimise(
    loss: LossModule,
    data: TensorDictBase,
    actor_optim: torch.optim.Optimizer,
    critic_optim: torch.optim.Optimizer,
    *,
    max_grad_norm: float,
    epochs: int = 1,
) -> TensorDictBase:
    """``epochs`` full-batch updates on ``data``; returns the first epoch's loss terms.

    ``loss_objective + loss_entropy`` train the actor, ``loss_critic`` the critic (each term
    only reaches its own network's parameters, so one backward pass serves both). Raises
    :class:`NonFiniteLossError` before stepping if any term is not finite.
    """
    if epochs > 1 and hasattr(loss, "compute_advantage"):
        data = loss.compute_advantage(data)  # fixed across epochs, as in PPO
    first = None
    for _ in range(epochs):
        terms = loss(data)
        for name, value in terms.items():
            if name.startswith("loss_") and not torch.isfinite(value).all():
                raise NonFiniteLossError(name, f"{name} is {value.item()}")
        actor_optim.zero_grad(set_to_none=True)
        critic_optim.zero_grad(set_to_none=True)
        (terms["loss_objective"] + terms["loss_entropy"] + terms["loss_critic"]).backward()
        for optim in (actor_optim, critic_optim):
            params = [p for group in optim.param_groups for p in group["params"]]
            torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            optim.step()
        first = terms.detach() if first is None else first
    return first


def update(
    loss: LossModule,
    data: TensorDictBase,
    actor_optim: torch.optim.Optimizer,
    critic_optim: torch.optim.Optimizer,
    *,
    max_grad_norm: float,
    epochs: int = 1,
    target_updater=None,
    threshold=None,
) -> TensorDictBase:
    """The training update for one collected batch: :func:`optimise`, then the followers.

    A target network (COMA) moves after the step and the ε schedule advances by the number
    of episodes that ended in ``data`` (the paper schedules ε over episodes).
    """
    terms = optimise(
        loss, data, actor_optim, critic_optim, max_grad_norm=max_grad_norm, epochs=epochs
    )
    if target_updater is not None:
        target_updater.step()
    if threshold is not None:
        threshold.step(int(data["next", "done"].sum()))
    return terms
