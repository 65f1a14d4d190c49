"""A relevance estimator that learns each action's effect on each reward stream.

:class:`ActionEffectRelevance` fits a small pairwise network to the pairwise advantage against
the agents' centred actions: a regression where :class:`~torchrl_prd.ActionTestRelevance` runs
a test per pair. The network is shared by the pairs, so what it learns of one pair (on
collision tasks, that agents near each other interact) informs the others.
"""
from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_prd.modules.action_spaces import onehot_actions
from torchrl_prd.modules.relevance import RunningRelevance

__all__ = ["ActionEffectRelevance"]


class ActionEffectRelevance(RunningRelevance):
    r"""Relevance from a learned model of how agent i's action moves stream j's advantage.

    Decentralised agents draw their actions independently given the state, so agent i's
    centred action ``c_i = onehot(a_i) − π_i(s)`` (``a_i − E_π[a_i]`` for a continuous policy)
    has mean zero given the state and the other agents' actions, and ``V_ij`` does not see
    ``a_i``. A least-squares fit of the pairwise advantage on it,

    .. math::

        \frac{\hat A_{ij}}{\sigma_j} \approx c_i^\top F_\theta(o_i, o_j)_{ij}, \qquad
        F_{ij} = W \operatorname{relu}(\phi(o_i) + e_i + \psi(o_j) + e'_j) + b \in \mathbb{R}^A

    (σ_j a running std of stream j's advantage, ``e``, ``e'`` learned agent embeddings) is a
    randomised experiment: in expectation only the part of ``Â_ij`` that ``a_i`` causes can be
    fitted, whatever the critic gets wrong about the state is noise to it. ``F_ij``'s spread
    over the actions is the effect's size in a state, the variance over uniformly drawn
    actions ``I_ij(s) = mean_b (F_ijb − mean_c F_ijc)²`` (``‖F_ij‖²``, the effect of a unit of
    action, for a continuous policy). Its mean over each batch's states is kept as a running
    mean over batches (decay ``smoothing``), and the relevance is ``r_ij = Ī_ij / max_k Ī_kj``:
    1 for stream j's strongest influencer, which PRD's relative rule ρ reads. (Read per state
    instead, the fitted noise of single states blurs the ranking: on the supplier toy of the
    tests, AUC 0.83–0.94 per state against 1.00 averaged.)

    A batch is gated by the estimate of the batches before it, then fitted with ``fit_steps``
    Adam steps on random minibatches of its frames (inside :meth:`frozen`, only read). Before
    any fit every pair is relevant (all ones).

    Late in training a near-deterministic policy has ``c_i ≈ 0``, so its pairs stop getting
    gradient and the network keeps the effects it learned while agent i explored (a freeze,
    up to what the other pairs' data move in the shared parameters); its rows of the running
    mean are frozen too, while its action variance ``E Σ_a c_ia²`` is below
    ``min_action_variance``. Reading the variance over uniform actions rather than over π_i
    keeps such an agent's pairs at their size, so a converged agent is not dropped from every
    stream.

    The observations and the streams' advantages are standardised with running statistics
    (decay ``smoothing`` per batch). In data-parallel training
    (:class:`~torchrl_prd.distributed.DataParallel`) the statistics and the fit's gradients
    are summed over the ranks through ``sum_over_ranks``, so every rank keeps the same network;
    each rank draws its steps' minibatches from its own frames, so the fit is not the one
    process's on the same global batch (the critic's and actor's steps are).
    The optimiser's state travels in :meth:`state_dict` (``_extra_state``), so a resumed run
    fits as the uninterrupted one.

    Cost per batch: ``fit_steps`` forward and backward passes on ``[minibatch_frames, M, M,
    hidden]`` and one forward pass on the batch, in chunks of ``minibatch_frames`` frames;
    memory O(minibatch_frames · M² · hidden).

    Args:
        n_agents (int): M.
        observation_dim (int): the size of each agent's observation.
        n_actions (int): A, the number of choices (the action's dimension for a continuous
            policy).

    Keyword Args:
        continuous_actions (bool): the policy is continuous. Defaults to False.
        hidden (int): the pairwise network's width. Defaults to 64.
        fit_steps (int): Adam steps per batch, ``≥ 1``. Defaults to 16.
        minibatch_frames (int): frames per step (and per chunk of a read), ``≥ 1``. Defaults
            to 256.
        lr (float): Adam's step size. Defaults to 3e-3.
        weight_decay (float): AdamW's decay. Defaults to 1e-4.
        smoothing (float): the running means' decay per batch, in ``[0, 1)``. Defaults to 0.95.
        min_action_variance (float): the freeze floor, ``≥ 0``. Defaults to 0.05.
        group (str): the agents' group key. Defaults to ``"agents"``.
        observation_key, action_key, probs_key, advantage_key, relevance_key (NestedKey):
            default to ``(group, "observation")``, ``(group, "action")``, ``(group, "probs")``,
            ``(group, "pairwise_advantage")`` (``Â_ij`` ``[*B, M, M, 1]``) and
            ``(group, "relevance")``.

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
        minibatch_frames: int = 256,
        lr: float = 3e-3,
        weight_decay: float = 1e-4,
        smoothing: float = 0.95,
        min_action_variance: float = 0.05,
        group: str = "agents",
        observation_key: NestedKey | None = None,
        action_key: NestedKey | None = None,
        probs_key: NestedKey | None = None,
        advantage_key: NestedKey | None = None,
        relevance_key: NestedKey | None = None,
    ):
        super().__init__(n_agents)
        for name, value in [("observation_dim", observation_dim), ("n_actions", n_actions),
                            ("hidden", hidden), ("fit_steps", fit_steps),
                            ("minibatch_frames", minibatch_frames)]:
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value}")
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        if not weight_decay >= 0:
            raise ValueError(f"weight_decay must be >= 0, got {weight_decay}")
        if not 0 <= smoothing < 1:
            raise ValueError(f"smoothing must be in [0, 1), got {smoothing}")
        if not min_action_variance >= 0:
            raise ValueError(f"min_action_variance must be >= 0, got {min_action_variance}")
        self.observation_dim, self.n_actions = int(observation_dim), int(n_actions)
        self.continuous_actions = bool(continuous_actions)
        self.fit_steps, self.minibatch_frames = int(fit_steps), int(minibatch_frames)
        self.smoothing = float(smoothing)
        self.min_action_variance = float(min_action_variance)
        self.in_keys = [
            observation_key or (group, "observation"),
            action_key or (group, "action"),
            probs_key or (group, "probs"),
            advantage_key or (group, "pairwise_advantage"),
        ]
        self.out_keys = [relevance_key or (group, "relevance")]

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
        # the running mean of the batches' mean effect size Ī_ij, and its weight per agent i
        self.register_buffer("effect_mean", torch.zeros(n_agents, n_agents))
        self.register_buffer("count", torch.zeros(n_agents))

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

    def effect_size(self, observation: torch.Tensor) -> torch.Tensor:
        """``I_ij`` ``[*B, M, M]``: the effect's variance over uniformly drawn actions
        (``‖F_ij‖²`` for a continuous policy)."""
        effect = self.effect(observation)
        if self.continuous_actions:
            return effect.pow(2).sum(-1)
        return effect.var(-1, unbiased=False)

    def relevance(self) -> torch.Tensor:
        """``Ī_ij / max_k Ī_kj`` ``[M, M]``; all ones before any fit (and in a stream whose
        effects are all zero)."""
        strongest = self.effect_mean.amax(-2, keepdim=True)
        ratio = self.effect_mean / strongest.clamp_min(1e-12)
        return torch.where(strongest > 1e-12, ratio, torch.ones_like(ratio))

    @torch.no_grad()
    def mean_effect_size(self, observation: torch.Tensor) -> torch.Tensor:
        """``I_ij`` averaged over the frames of ``observation`` ``[*B, M, obs]``, ``[M, M]``,
        in chunks of ``minibatch_frames``."""
        frames = observation.reshape(-1, *observation.shape[-2:])
        total = sum(self.effect_size(chunk).sum(0) for chunk in frames.split(self.minibatch_frames))
        return self._total(total) / self._total(frames.new_tensor(float(len(frames))))

    # -- the fit -------------------------------------------------------------------------------

    def update(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        probs: torch.Tensor,
        advantage: torch.Tensor,
    ) -> None:
        """Fit the network to one batch: ``observation`` ``[*B, M, obs]``, ``action`` as the
        data holds it, ``probs`` ``[*B, M, A]``, ``advantage`` ``[*B, M, M, 1]``."""
        batch_shape, n_agents = probs.shape[:-2], self.n_agents
        if advantage.shape != batch_shape + (n_agents, n_agents, 1):
            raise ValueError(
                f"{self.in_keys[3]!r} must be the pairwise advantage "
                f"{tuple(batch_shape + (n_agents, n_agents, 1))}, got {tuple(advantage.shape)}"
            )
        onehot = onehot_actions(
            action, probs.shape[-1], batch_shape=probs.shape[:-1], key=self.in_keys[1]
        )
        with torch.no_grad(), torch.autocast(probs.device.type, enabled=False):
            observation = observation.reshape(-1, n_agents, observation.shape[-1]).float()
            centred = (onehot - probs).reshape(-1, n_agents, probs.shape[-1]).float()
            advantage = advantage.reshape(-1, n_agents, n_agents).float()
            self._update_statistics(observation, advantage)
            scaled = advantage / self.advantage_var.clamp_min(1e-12).sqrt()  # per stream j
        with torch.enable_grad(), torch.autocast(probs.device.type, enabled=False):
            for _ in range(self.fit_steps):
                index = torch.randperm(len(observation), device=observation.device)
                index = index[: self.minibatch_frames]
                self.optimizer.zero_grad(set_to_none=True)
                fit = self.fit_loss(observation[index], centred[index], scaled[index])
                fit.backward()
                if self.sum_over_ranks is not None:  # the mean of every rank's gradient
                    ranks = self._total(fit.new_ones(()))
                    for parameter in self.parameters():
                        if parameter.grad is not None:
                            parameter.grad.copy_(self._total(parameter.grad) / ranks)
                self.optimizer.step()
            size = self.mean_effect_size(observation)
        # a near-deterministic agent's rows keep their estimate (its c_i carries no evidence)
        active = self._mean(centred.pow(2).sum(-1)) >= self.min_action_variance  # [M]
        weight = torch.where(self.count > 0, 1 - self.smoothing, 1.0)  # the first batch: all
        weight = torch.where(active, weight, 0.0).view(-1, 1)
        self.effect_mean.lerp_(size, weight)
        self.count.add_(active.float())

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
        var = self._std(frames, mean).pow(2)
        stream = advantage.reshape(-1, self.n_agents)  # [N·M(i), M(j)]
        stream_var = self._total(stream.pow(2).sum(0)) / self._total(
            stream.new_tensor(float(len(stream)))
        )
        first = self.batches == 0
        beta = torch.where(first, 0.0, self.smoothing)
        self.observation_mean.copy_(beta * self.observation_mean + (1 - beta) * mean)
        self.observation_var.copy_(beta * self.observation_var + (1 - beta) * var)
        self.advantage_var.copy_(beta * self.advantage_var + (1 - beta) * stream_var)
        self.batches += 1
