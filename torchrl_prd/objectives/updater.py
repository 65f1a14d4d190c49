"""PRD's update of one collected batch, for any training loop: :class:`ActorCriticUpdater`.

The paper updates actor and critic once per episode. Collecting many episodes per batch keeps
one actor step per batch (its gradient averages the batch's episodes) but starves the critic,
whose attention must leave uniform before PRD's relevant sets mean anything: on paired agents
(M = 8, 120 batches of 32 episodes) one critic step per batch leaves the relevant sets at chance
(precision 0.14 against 0.125), critic-only steps on minibatches of 2 episodes put 0.95-0.97
of the attention on the partners (``docs/experiments.md``). The action test's relevance needs
less of the critic: minibatches of 8 (4 steps per 32-episode batch, the default) give its
PRD-AC a reward level within seed noise or better on all six tasks, in 0.7x the time; the
attention loses with them on three tasks and keeps 2 (``docs/results.md``, "Four critic steps
per batch").
So the update of a batch is

1. a joint step: one backward pass of ``loss_objective + loss_entropy + loss_critic`` (each
   term reaches only its own network), one clipped Adam step per network
   (``epochs`` × ``minibatches`` of them for PPO-style losses); with
   ``critic_in_joint_step=False`` the actor's terms and step alone;
2. critic-only steps on disjoint random minibatches of ``critic_minibatch_episodes`` whole
   trajectories, each against TD(λ) targets recomputed with the current critic; the actor is
   fixed, so a credit-assignment loss runs it once for all of them;
3. the followers: a target network after every critic step, and each schedule (ε) by the
   number of episodes that ended in the batch (the paper schedules ε over episodes).

With ``data_parallel`` (:class:`~torchrl_prd.distributed.DataParallel`), ``data`` is this
rank's share of the batch and every step is the step of the global batch: the minibatches are
drawn over every rank's samples, the gradients summed over ranks, the episodes counted on all.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

from torchrl_prd.distributed import DataParallel, SingleProcess
from torchrl_prd.objectives.credit_assignment import CreditAssignmentLoss
from torchrl_prd.objectives.prd import PRDLoss
from torchrl_prd.objectives.schedules import LinearSchedule
from torchrl_prd.precision import autocast, data_device

__all__ = ["ActorCriticUpdater", "NonFiniteLossError", "clipped_step", "make_optimizers"]


class NonFiniteLossError(FloatingPointError):
    """A loss term became NaN or infinite; ``term`` names it."""

    def __init__(self, term: str, message: str):
        super().__init__(message)
        self.term = term


def make_optimizers(
    loss: LossModule, actor_lr: float = 1e-3, critic_lr: float = 1e-2
) -> tuple[torch.optim.Adam, torch.optim.Adam]:
    """Adam on the actor's and on the critic's parameters (paper: 1e-3 and 1e-2), fused where
    the parameters allow it."""
    actor = _adam(loss.actor_network_params.values(True, True), actor_lr)
    critic = _adam(loss.critic_network_params.values(True, True), critic_lr)
    return actor, critic


def _adam(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
    # the fused kernel updates every tensor in one call: at small M a step is per-tensor
    # overhead (0.25 against 0.55 ms for the M = 4 critic's 16 tensors, docs/benchmarks.md)
    params = list(params)
    fused = all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.Adam(params, lr=lr, fused=fused or None)


def clipped_step(optim: torch.optim.Optimizer, max_grad_norm: float) -> None:
    """Clip the gradient norm of ``optim``'s parameters to ``max_grad_norm``, then step."""
    params = [p for group in optim.param_groups for p in group["params"]]
    torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    optim.step()


def _non_finite_term(terms: TensorDictBase) -> str | None:
    """The name of the first loss term of ``terms`` that is NaN or infinite."""
    for name, value in terms.items():
        if name.startswith("loss_") and not torch.isfinite(value).all():
            return name
    return None


class ActorCriticUpdater:
    """The update of one collected batch (module docstring): ``terms = updater(data)``.

    Works with this package's losses (:class:`~torchrl_prd.PRDLoss`, COMA's) and with
    TorchRL's actor-critic losses (e.g. ``ClipPPOLoss`` for MAPPO), whose ``forward`` then
    also serves the critic-only steps.

    Args:
        loss (LossModule): the loss, with its value estimator made.

    Keyword Args:
        actor_lr, critic_lr (float): Adam's learning rates. Defaults to the paper's 1e-3
            and 1e-2. Ignored for an optimiser given as ``actor_optim`` / ``critic_optim``.
        max_grad_norm (float): gradient-norm clip of every step. Defaults to 0.5 (paper).
        critic_minibatch_episodes (int): trajectories per critic-only step; ``0``: none.
            Defaults to 8, the measured recipe (4 steps on a batch of 32 trajectories); use 2
            with the attention's relevance (``PRDLoss(relevance_estimator="attention")``). The
            data must be ``[trajectories, T]`` (a collector's batch of a vectorised env is
            ``[num_envs, T]``).
        epochs (int): passes of the joint step over the batch. Defaults to 1.
        minibatches (int): random minibatches of frames per epoch (PPO). Defaults to 1.
        critic_in_joint_step (bool): whether the joint step steps the critic too, on its
            ``loss_critic`` term. ``False``: the joint step steps the actor alone, and the
            critic learns in its own steps only (it needs ``critic_minibatch_episodes > 0``).
            Defaults to True.
        schedules (iterable of LinearSchedule): stepped by the episodes that ended in each
            batch, e.g. PRD's ε from 0 to 0.01 over the first 15k episodes.
        target_updater: a TorchRL target updater (``SoftUpdate``) of a loss with a target
            critic, stepped after every critic step.
        precision (str): ``"fp32"`` or ``"bf16"`` (matrix products under autocast,
            :mod:`torchrl_prd.precision`). Defaults to ``"fp32"``.
        actor_optim, critic_optim (torch.optim.Optimizer, optional): optimisers of the
            actor's and the critic's parameters; Adam at ``actor_lr`` / ``critic_lr`` if not
            given.
        data_parallel (DataParallel, optional): the ranks that share each batch (module
            docstring); it also starts them from rank 0's parameters. Defaults to one process.

    Examples:
        >>> updater = ActorCriticUpdater(loss, schedules=[LinearSchedule(loss, num_steps=15_000)])
        >>> for data in collector:
        ...     terms = updater(data)      # loss_objective, loss_critic, ... of the joint step
    """

    def __init__(
        self,
        loss: LossModule,
        *,
        actor_lr: float = 1e-3,
        critic_lr: float = 1e-2,
        max_grad_norm: float = 0.5,
        critic_minibatch_episodes: int = 8,
        epochs: int = 1,
        minibatches: int = 1,
        critic_in_joint_step: bool = True,
        schedules: Iterable[LinearSchedule] = (),
        target_updater=None,
        precision: str = "fp32",
        actor_optim: torch.optim.Optimizer | None = None,
        critic_optim: torch.optim.Optimizer | None = None,
        data_parallel: DataParallel | None = None,
    ):
        for name, value, minimum in (
            ("critic_minibatch_episodes", critic_minibatch_episodes, 0),
            ("epochs", epochs, 1),
            ("minibatches", minibatches, 1),
        ):
            if int(value) != value or value < minimum:
                raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")
        if not max_grad_norm > 0:
            raise ValueError(f"max_grad_norm must be > 0, got {max_grad_norm}")
        if not critic_in_joint_step and critic_minibatch_episodes == 0:
            raise ValueError(
                "critic_in_joint_step=False needs critic-only steps (critic_minibatch_episodes "
                "> 0): the critic would never learn"
            )
        if minibatches > 1 and isinstance(loss, CreditAssignmentLoss) and not isinstance(
            loss, PRDLoss
        ):
            raise ValueError(
                f"minibatches must be 1 for {type(loss).__name__}: its TD(λ) targets need "
                "whole trajectories"
            )
        autocast(precision)  # checks the name
        self.loss = loss
        if actor_optim is None or critic_optim is None:
            default_actor, default_critic = make_optimizers(loss, actor_lr, critic_lr)
            actor_optim = default_actor if actor_optim is None else actor_optim
            critic_optim = default_critic if critic_optim is None else critic_optim
        self.actor_optim = actor_optim
        self.critic_optim = critic_optim
        self.max_grad_norm = max_grad_norm
        self.critic_minibatch_episodes = int(critic_minibatch_episodes)
        self.epochs = int(epochs)
        self.minibatches = int(minibatches)
        self.critic_in_joint_step = bool(critic_in_joint_step)
        self.schedules = list(schedules)
        self.target_updater = target_updater
        self.precision = precision
        self.ranks = SingleProcess() if data_parallel is None else data_parallel
        self.ranks.attach(loss)

    def __call__(self, data: TensorDictBase) -> TensorDictBase:
        """Update on ``data`` (one collected batch); returns the joint step's loss terms,
        plus ``critic_loss_last`` and ``critic_explained_variance_last`` (the last
        critic-only step's fit) when there are critic-only steps."""
        self.ranks.check_same_batch(data)
        terms = self.joint_step(data)
        if self.target_updater is not None:
            self.target_updater.step()
        critic_terms = self.fit_critic(data)
        if critic_terms is not None:
            terms.set("critic_loss_last", critic_terms["loss_critic"])
            if "explained_variance" in critic_terms.keys():
                terms.set("critic_explained_variance_last", critic_terms["explained_variance"])
        episodes = int(self.ranks.sum(data["next", "done"].sum()))
        for schedule in self.schedules:
            schedule.step(episodes)
        return terms

    def critic_steps(self, n_trajectories: int) -> int:
        """Critic-only steps on a (global) batch of ``n_trajectories``: minibatches of
        ``critic_minibatch_episodes`` (the last one may be smaller)."""
        size = self.critic_minibatch_episodes
        return 0 if size == 0 else math.ceil(n_trajectories / size)

    def fixed_advantage(self, data: TensorDictBase) -> TensorDictBase:
        """A shallow copy of ``data`` with the advantages (and critic targets) of the current
        critic, which the loss then reuses: fixed across epochs and minibatches, as in PPO.

        COMA's losses compute their counterfactual advantage from the current critic in every
        step and need whole trajectories for their targets: ``data`` as it is."""
        loss = self.loss
        with autocast(self.precision, data_device(data)):
            if isinstance(loss, PRDLoss):  # the gate's attention comes with the advantages
                return loss.compute_advantage(data)
            if isinstance(loss, CreditAssignmentLoss):
                return data
            # TorchRL's losses: their value estimator on the detached critic, as in forward
            data = data.clone(False)
            with torch.no_grad():
                loss.value_estimator(
                    data,
                    params=loss.critic_network_params.detach(),
                    target_params=loss.target_critic_network_params,
                )
        return data

    def joint_step(self, data: TensorDictBase) -> TensorDictBase:
        """``epochs`` passes over ``data``, one actor and (``critic_in_joint_step``) one
        critic step per minibatch of frames; returns the first step's loss terms. Raises
        :class:`NonFiniteLossError` before stepping if a term is not finite."""
        if self.epochs > 1 or self.minibatches > 1:
            data = self.fixed_advantage(data)  # a frame carries its advantage from here on
        first = None
        if self.critic_in_joint_step:
            optimizers = (self.actor_optim, self.critic_optim)
            joint = ("loss_objective", "loss_entropy", "loss_critic")
        else:  # the critic's term is still computed (and returned), not stepped
            optimizers = (self.actor_optim,)
            joint = ("loss_objective", "loss_entropy")
        for _ in range(self.epochs):
            if self.minibatches == 1:  # the whole batch, an equal share on each rank
                batches = ((data, 1 / self.ranks.world_size),)
            else:
                frames = data.reshape(-1)
                n_frames = frames.shape[0]
                order = self.ranks.permutation(n_frames, frames.device)
                batches = tuple(
                    (frames[mine], share)
                    for mine, share in (
                        self.ranks.local_share(index, n_frames)
                        for index in order.tensor_split(self.minibatches)
                    )
                )
            for batch, share in batches:
                terms = self._step(
                    lambda: self.loss(batch), joint, optimizers, share, data_device(data)
                )
                first = terms if first is None else first
        return first

    def fit_critic(self, data: TensorDictBase) -> TensorDictBase | None:
        """The critic-only steps on ``data`` ``[trajectories, T]``: disjoint random
        minibatches of whole trajectories (the time axis and its returns stay intact), each
        with targets recomputed by the current critic; only the critic's optimiser steps.
        Returns the last step's terms (``None`` without critic-only steps)."""
        n_trajectories = data.shape[0]
        steps = self.critic_steps(n_trajectories * self.ranks.world_size)
        if steps == 0:
            return None
        if data.batch_dims < 2:
            raise ValueError(
                f"critic-only steps need data [trajectories, T], got batch size "
                f"{tuple(data.batch_size)}; set critic_minibatch_episodes=0 for flat data"
            )
        critic_loss = self.loss
        if isinstance(self.loss, CreditAssignmentLoss):  # the fixed actor runs once
            critic_loss = self.loss.critic_loss
            with autocast(self.precision, data_device(data)):
                data = self.loss.with_policy_inputs(data)
        order = self.ranks.permutation(n_trajectories, data.device)
        last = None
        for index in order.tensor_split(steps):
            mine, share = self.ranks.local_share(index, n_trajectories)
            terms = self._step(
                lambda: critic_loss(data[mine]),
                ("loss_critic",),
                (self.critic_optim,),
                share,
                data_device(data),
            )
            last = terms if terms is not None else last
            if self.target_updater is not None:
                self.target_updater.step()
        return last

    def _step(self, loss_terms, objective, optimizers, share, device) -> TensorDictBase | None:
        """One clipped step of ``optimizers`` on the sum of the ``objective`` terms of
        ``loss_terms()``, this rank's ``share`` of the minibatch (``0``: it holds none of it,
        and only adds to the sum of gradients). Returns the detached terms (``None`` for a
        share of 0). Raises :class:`NonFiniteLossError` before stepping, on every rank, if a
        term is not finite on any."""
        terms = None
        if share > 0:
            with autocast(self.precision, device):
                terms = loss_terms()
        problem = None if terms is None else _non_finite_term(terms)
        for optim in optimizers:
            optim.zero_grad(set_to_none=True)
        if terms is not None and problem is None:
            total = sum(terms[name] for name in objective)
            (total if share == 1 else total * share).backward()
        parameters = [
            p for optim in optimizers for group in optim.param_groups for p in group["params"]
        ]
        if not self.ranks.sum_gradients(parameters, finite=problem is None):
            if problem is None:
                raise NonFiniteLossError("loss", "a loss term is not finite on another rank")
            raise NonFiniteLossError(problem, f"{problem} is {terms[problem].item()}")
        for optim in optimizers:
            clipped_step(optim, self.max_grad_norm)
        return None if terms is None else terms.detach()

    def state_dict(self) -> dict[str, Any]:
        """The optimisers' and schedules' states (the loss keeps its own)."""
        return {
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "schedules": [schedule.state_dict() for schedule in self.schedules],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(state["schedules"]) != len(self.schedules):
            raise ValueError(
                f"the state holds {len(state['schedules'])} schedules, this updater has "
                f"{len(self.schedules)}"
            )
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        for schedule, schedule_state in zip(self.schedules, state["schedules"]):
            schedule.load_state_dict(schedule_state)
