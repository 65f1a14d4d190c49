"""A relevance estimator that learns how each action moves each reward stream, and tests it.

:class:`ActionEffectRelevance` fits a small pairwise network to the pairwise advantage against
the agents' centred actions, and tests each pair's learned effect on the next batch, which the
network has not seen. Where :class:`~torchrl_prd.ActionTestRelevance` tests fixed features of
agent i's action and observation, this test's direction is learned per pair, from both
agents' observations, by a network shared by the pairs.
"""
from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_prd.modules.action_spaces import onehot_actions
from torchrl_prd.modules.relevance import RunningTest

__all__ = ["ActionEffectRelevance"]


class ActionEffectRelevance(RunningTest):
    r"""Relevance from a learned model of how agent i's action moves stream j's advantage,
    tested on data it was not fitted to.

    Decentralised agents draw their actions independently given the state, so agent i's
    centred action ``c_i = onehot(a_i) − π_i(s)`` (``a_i − E_π[a_i]`` for a continuous policy)
    has mean zero given the state and the other agents' actions, and ``V_ij`` does not see
    ``a_i``. A network fitted by least squares,

    .. math::

        \frac{\hat A_{ij}}{\sigma_j} \approx c_i^\top F_{ij}(s), \qquad
        F_{ij} = W \operatorname{relu}(\phi(o_i) + e_i + \psi(o_j) + e'_j) + b \in \mathbb{R}^A

    (σ_j a running std of stream j's advantage, ``e``, ``e'`` learned agent embeddings), learns
    in expectation only the part of ``Â_ij`` that ``a_i`` causes: whatever the critic gets
    wrong about the state is noise to it. Fitted, every pair also fits some noise, so the
    effect's size does not say which pairs are real. Its *prediction* does, on a batch the
    network has not seen: per trajectory,

    .. math::

        u_{ij} = \sum_t \frac{c_{i,t}^\top F_{ij}(s_t)}{\rho_{ij}}\, \hat A_{ij,t}

    (ρ_ij the batch's RMS of the prediction, so that each batch counts alike) has mean zero
    wherever ``a_i`` does not move stream j, whatever the network learned (``F`` depends on
    the state only, ``c_i`` has mean zero given it), and a positive mean where the learned
    direction is right, whatever its scale: a small but real effect (a supplier's on its
    assembler, beside the assembler's own) counts as much as a large one. The running sums
    (decay ``smoothing``, as :class:`~torchrl_prd.ActionTestRelevance`'s) give a one-sided
    ``z_ij = √n_eff · mean / std``, the soft significance ``s_ij = σ(z_ij − z*)`` with
    ``z* = Φ^{-1}(1 − α / M²)`` (Bonferroni over the M² pairs), and the relevance
    ``r_ij = s_ij + 1 − max_k s_kj``: a stream with an established influencer keeps the
    agents near significance, a stream with none keeps every agent until one emerges.

    Each batch is first gated by the evidence so far, then tested with the network as the
    earlier batches left it, then fitted with ``fit_steps`` Adam steps on random minibatches
    of its frames (inside :meth:`frozen`, only read). Before any batch every pair is relevant
    (all ones); the first batch only fits.

    Late in training a near-deterministic policy has ``c_i ≈ 0``: its pairs stop getting
    gradient, so the network keeps the effects it learned while agent i explored, and its rows
    of the evidence are frozen (their sums kept) while its action variance ``E Σ_a c_ia²`` is
    below ``min_action_variance``, so a converged agent keeps the pairs it was found to move.

    The observations and the streams' advantages are standardised with running statistics
    (decay ``smoothing`` per batch). In data-parallel training
    (:class:`~torchrl_prd.distributed.DataParallel`) the statistics and the fit's gradients
    are summed over the ranks through ``sum_over_ranks``, so every rank keeps the same network;
    each rank draws its steps' minibatches from its own frames, so the fit is not the one
    process's on the same global batch (the critic's and actor's steps are).
    The optimiser's state travels in :meth:`state_dict` (``_extra_state``), so a resumed run
    fits as the uninterrupted one.

    Cost per batch: one forward pass on the batch (the test, in chunks of
    ``minibatch_pairs / M²`` frames) and ``fit_steps`` forward and backward passes on as
    many frames, ``[minibatch_pairs / M², M, M, hidden]``; memory O(minibatch_pairs · hidden),
    whatever M.

    Args:
        n_agents (int): M.
        observation_dim (int): the size of each agent's observation.
        n_actions (int): A, the number of choices (the action's dimension for a continuous
            policy).

    Keyword Args:
        continuous_actions (bool): the policy is continuous. Defaults to False.
        hidden (int): the pairwise network's width. Defaults to 64.
        fit_steps (int): Adam steps per batch, ``≥ 1``. Defaults to 16.
        minibatch_pairs (int): the (frame, pair) samples of a step (and of a chunk of the
            test), ``≥ 1``: ``minibatch_pairs // M²`` frames (at least one). Defaults to
            16 384 (256 frames at M = 8, 18 at M = 30).
        lr (float): Adam's step size. Defaults to 3e-3.
        weight_decay (float): AdamW's decay. Defaults to 1e-4.
        smoothing (float): the running sums' decay per batch, in ``[0, 1)``. Defaults to 0.95.
        min_action_variance (float): the freeze floor, ``≥ 0``. Defaults to 0.05.
        alpha (float): the family-wise level of ``z*``, in ``(0, 1)``. Defaults to 0.05.
        hold (float): the held significance's decay per batch, in ``[0, 1]``
            (:class:`~torchrl_prd.modules.relevance.RunningTest`). Defaults to 1: an influence
            once established stays (0: the current significance).
        group (str): the agents' group key. Defaults to ``"agents"``.
        observation_key, action_key, probs_key, advantage_key, reward_key, relevance_key
            (NestedKey): default to ``(group, "observation")``, ``(group, "action")``,
            ``(group, "probs")``, ``(group, "pairwise_advantage")`` (``Â_ij``
            ``[*B, M, M, 1]``), ``("next", group, "reward")`` and ``(group, "relevance")``.

    Examples:
        >>> estimator = ActionEffectRelevance(n_agents, obs_dim, n_actions)
        >>> loss = PRDLoss(actor, critic, relevance_estimator=estimator)
    """

    def __init__(
        self,
        n_agents: int,
        observation_dim: int,
        n_actions: int,
        *,
        continuous_actions: bool = False,
        hidden: int = 64,
        fit_steps: int = 16,
        minibatch_pairs: int = 16384,
        lr: float = 3e-3,
        weight_decay: float = 1e-4,
        smoothing: float = 0.95,
        min_action_variance: float = 0.05,
        alpha: float = 0.05,
        hold: float = 1.0,
        group: str = "agents",
        observation_key: NestedKey | None = None,
        action_key: NestedKey | None = None,
        probs_key: NestedKey | None = None,
        advantage_key: NestedKey | None = None,
        reward_key: NestedKey | None = None,
        relevance_key: NestedKey | None = None,
    ):
        super().__init__(n_agents, smoothing=smoothing, min_action_variance=min_action_variance,
                         alpha=alpha, hold=hold)
        for name, value in [("observation_dim", observation_dim), ("n_actions", n_actions),
                            ("hidden", hidden), ("fit_steps", fit_steps),
                            ("minibatch_pairs", minibatch_pairs)]:
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value}")
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        if not weight_decay >= 0:
            raise ValueError(f"weight_decay must be >= 0, got {weight_decay}")
        self.observation_dim, self.n_actions = int(observation_dim), int(n_actions)
        self.continuous_actions = bool(continuous_actions)
        self.fit_steps = int(fit_steps)
        self.minibatch_frames = max(1, int(minibatch_pairs) // n_agents**2)
        self._set_keys(group, observation_key, action_key, probs_key, advantage_key, reward_key,
                       relevance_key)

        def features():
            return nn.Sequential(
                nn.Linear(observation_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden)
            )

        self.source, self.target = features(), features()  # φ(o_i), ψ(o_j)
        self.source_id = nn.Parameter(torch.zeros(n_agents, hidden))  # e_i
        self.target_id = nn.Parameter(torch.zeros(n_agents, hidden))  # e'_j
        nn.init.normal_(self.source_id, std=1.0)
        nn.init.normal_(self.target_id, std=1.0)
        self.head = nn.Linear(hidden, n_actions)
        nn.init.zeros_(self.head.weight)  # F = 0 until fitted
        nn.init.zeros_(self.head.bias)
        self.optimizer = torch.optim.AdamW(self.parameters(), lr=lr, weight_decay=weight_decay)
        # running statistics: observations (over agents and frames) and each stream's advantage
        self.register_buffer("batches", torch.zeros(()))
        self.register_buffer("observation_mean", torch.zeros(observation_dim))
        self.register_buffer("observation_var", torch.ones(observation_dim))
        self.register_buffer("advantage_var", torch.ones(n_agents))

    def get_extra_state(self):
        return {"optimizer": self.optimizer.state_dict()}

    def set_extra_state(self, state):
        # a copy: Optimizer.load_state_dict would otherwise share the moments with the source
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))

    # -- the model -----------------------------------------------------------------------------

    def effect(self, observation: torch.Tensor) -> torch.Tensor:
        """``F_ij`` ``[*B, M, M, A]`` (``[..., i, j, :]``: how agent i's actions move stream j's
        standardised advantage, up to a constant over the actions) from ``[*B, M, obs]``."""
        if observation.shape[-2:] != (self.n_agents, self.observation_dim):
            raise ValueError(
                f"{self.in_keys[0]!r} must be [*B, {self.n_agents}, {self.observation_dim}], "
                f"got {tuple(observation.shape)}"
            )
        std = self.observation_var.clamp_min(1e-8).sqrt()
        standardised = (observation.float() - self.observation_mean) / std
        source = self.source(standardised) + self.source_id  # [*B, M(i), H]
        target = self.target(standardised) + self.target_id  # [*B, M(j), H]
        pair = torch.relu(source.unsqueeze(-2) + target.unsqueeze(-3))  # [*B, M, M, H]
        return self.head(pair)

    def statistic(self) -> torch.Tensor:
        """The one-sided ``z_ij = √n_eff · mean / std`` ``[M, M]`` of the evidence so far:
        ``nan`` before any test, ``−inf`` for an agent with fewer than 2 effective
        trajectories of it."""
        if not self.count.any():
            return torch.full((self.n_agents, self.n_agents), float("nan"))
        mean, var, effective = self._moments()
        z = effective.sqrt().view(-1, 1) * mean / var.clamp_min(1e-30).sqrt()
        return torch.where((effective.view(-1, 1) >= 2) & (var > 0), z, float("-inf"))

    @torch.no_grad()
    def prediction(self, observation: torch.Tensor, centred: torch.Tensor) -> torch.Tensor:
        """``c_i · F_ij(s)`` ``[N, M, M]`` from frames ``[N, M, obs]`` and ``[N, M, A]``, in
        chunks of :attr:`minibatch_frames`."""
        size = self.minibatch_frames
        chunks = zip(observation.split(size), centred.split(size))
        return torch.cat([torch.einsum("nia,nija->nij", c, self.effect(o)) for o, c in chunks])

    # -- the fit -------------------------------------------------------------------------------

    def update(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        probs: torch.Tensor,
        advantage: torch.Tensor,
        reward: torch.Tensor | None = None,
    ) -> None:
        """Fit the network to one batch: ``observation`` ``[*B, M, obs]``, ``action`` as the
        data holds it, ``probs`` ``[*B, M, A]``, ``advantage`` ``[*B, M, M, 1]``, ``reward``
        ``[*B, M, 1]`` (``None``: every stream varies)."""
        batch_shape, n_agents = probs.shape[:-2], self.n_agents
        if advantage.shape != batch_shape + (n_agents, n_agents, 1):
            raise ValueError(
                f"{self.in_keys[3]!r} must be the pairwise advantage "
                f"{tuple(batch_shape + (n_agents, n_agents, 1))}, got {tuple(advantage.shape)}"
            )
        onehot = onehot_actions(
            action, probs.shape[-1], batch_shape=probs.shape[:-1], key=self.in_keys[1]
        )
        # a batch [trajectories, T] gives one sample per trajectory, a flat batch one per frame
        samples = batch_shape[0] if len(batch_shape) >= 2 else batch_shape.numel()
        with torch.no_grad(), torch.autocast(probs.device.type, enabled=False):
            observation = observation.reshape(-1, n_agents, observation.shape[-1]).float()
            centred = (onehot - probs).reshape(-1, n_agents, probs.shape[-1]).float()
            advantage = advantage.reshape(-1, n_agents, n_agents).float()
            self._note_rewards(reward)
            if self.batches > 0:  # a fitted network: test it on this batch, which it has not seen
                self._test(observation, centred, advantage, samples)
            self._update_statistics(observation, advantage)
            scaled = advantage / self.advantage_var.clamp_min(1e-12).sqrt()  # per stream j
        # the gradients are averaged over the ranks: their number, summed once per batch
        ranks = None if self.sum_over_ranks is None else self._total(observation.new_ones(()))
        with torch.enable_grad(), torch.autocast(probs.device.type, enabled=False):
            for _ in range(self.fit_steps):
                index = torch.randperm(len(observation), device=observation.device)
                index = index[: self.minibatch_frames]
                self.optimizer.zero_grad(set_to_none=True)
                fit = self.fit_loss(observation[index], centred[index], scaled[index])
                fit.backward()
                if ranks is not None:  # the mean of every rank's gradient
                    for parameter in self.parameters():
                        if parameter.grad is not None:
                            parameter.grad.copy_(self._total(parameter.grad) / ranks)
                self.optimizer.step()

    def _test(self, observation, centred, advantage, samples) -> None:
        """Fold the batch's ``u_ij`` (the predictions of the network as fitted so far, summed
        per sample) into the evidence."""
        prediction = self.prediction(observation, centred)  # [N, M, M]
        scale = self._mean(prediction.pow(2)).sqrt().clamp_min(1e-12)  # ρ_ij
        u = (prediction / scale * advantage).view(samples, -1, *advantage.shape[1:]).sum(1)
        self._fold(u, self._active(centred))

    def fit_loss(
        self, observation: torch.Tensor, centred: torch.Tensor, scaled_advantage: torch.Tensor
    ) -> torch.Tensor:
        """The mean squared error of ``c_i · F_ij`` against ``Â_ij / σ_j``, from frames
        ``[N, M, obs]``, ``[N, M, A]`` and ``[N, M, M]``."""
        predicted = torch.einsum("nia,nija->nij", centred, self.effect(observation))
        return (predicted - scaled_advantage).pow(2).mean()

    def _update_statistics(self, observation: torch.Tensor, advantage: torch.Tensor) -> None:
        frames = observation.flatten(0, 1)  # [N·M, obs]
        mean = self._mean(frames)
        # the population variance: ranks holding the same frames standardise exactly alike
        var = (self._mean(frames.pow(2)) - mean.pow(2)).clamp_min(0)
        stream = advantage.reshape(-1, self.n_agents)  # [N·M(i), M(j)]
        stream_var = self._mean(stream.pow(2))
        first = self.batches == 0
        beta = torch.where(first, 0.0, self.smoothing)
        self.observation_mean.copy_(beta * self.observation_mean + (1 - beta) * mean)
        self.observation_var.copy_(beta * self.observation_var + (1 - beta) * var)
        self.advantage_var.copy_(beta * self.advantage_var + (1 - beta) * stream_var)
        self.batches += 1
