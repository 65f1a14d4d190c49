r"""PRD-AC and its actor-critic relatives (Freed et al. 2022, Sec. IV) as one TorchRL loss.

Every algorithm of the paper's family is one gate :math:`g_{ij}` in agent i's advantage

.. math::

    A_i = \sum_j g_{ij} \hat A_{ij},

see :func:`credit_gate`; :class:`PRDLoss` trains with it.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictModuleBase,
)
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.utils import _cache_values, distance_loss

from torchrl_prd.distributed import sample_mean
from torchrl_prd.modules.action_spaces import sum_action_dims
from torchrl_prd.modules.relevance import (
    ActionTestRelevance, AttentionRelevance, RunningRelevance,
)
from torchrl_prd.objectives.credit_assignment import CreditAssignmentLoss
from torchrl_prd.objectives.pairwise_gae import PairwiseGAE  # noqa: F401 (registers the estimator)
from torchrl_prd.objectives.relevance import relevant_pairs
from torchrl_prd.objectives.trajectory import time_dim_of
from torchrl_prd.objectives.utils import explained_variance, get_checked

__all__ = ["PRDLoss", "PRD_MODES", "credit_gate", "gated_advantage"]

#: credit-assignment modes: which pairwise advantages ``Â_ij`` agent i's gradient keeps
PRD_MODES = ("prd", "prd_soft", "shared", "greedy")


def credit_gate(
    attention_weight: torch.Tensor,
    mode: str = "prd",
    threshold: float | torch.Tensor = 0.01,
    relative_threshold: float = 0.0,
) -> torch.Tensor:
    r"""The gate :math:`g_{ij}` ``[*B, M, M]`` in :math:`A_i = \sum_j g_{ij} \hat A_{ij}`, detached.

    .. math::

        g_{ij} = \begin{cases}
            \mathbb{1}[j \in R_i] & \text{"prd" (PRD-AC)} \\
            w_{ij} / \max_k w_{kj} & \text{"prd\_soft"} \\
            1 & \text{"shared" (Shared-AC)} \\
            \mathbb{1}[i = j] & \text{"greedy" (Greedy-AC)}
        \end{cases}

    The relevant set :math:`R_i` is :func:`relevant_pairs`'s: the paper's
    :math:`w_{ij} > \epsilon` unless ``relative_threshold`` is set. ``"prd_soft"`` rescales
    the attention per reward stream so that the most-attended agent gets full credit: uniform
    attention gives Shared-AC, one-hot attention the hard relevant set.

    Args:
        attention_weight (torch.Tensor): ``[*B, M, M]``, ``[..., i, j] = w_ij``.
        mode (str): one of :data:`PRD_MODES`. Defaults to ``"prd"``.
        threshold (float or torch.Tensor): ε of ``"prd"``. Defaults to 0.01.
        relative_threshold (float): ρ in ``[0, 1]`` of ``"prd"``'s relevant sets
            (:func:`relevant_pairs`). Defaults to 0 (the paper).
    """
    if mode not in PRD_MODES:
        raise ValueError(f"mode must be one of {PRD_MODES}, got {mode!r}")
    w = attention_weight.detach()
    if mode == "shared":
        return torch.ones_like(w)
    if mode == "greedy":
        return torch.eye(w.shape[-1], dtype=w.dtype, device=w.device).expand_as(w)
    if mode == "prd":
        return relevant_pairs(w, threshold, relative_threshold).to(w.dtype)
    return w / w.amax(dim=-2, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)


def gated_advantage(pairwise_advantage: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """Agent advantages ``A_i = Σ_j g_ij Â_ij`` ``[*B, M, 1]``.

    ``pairwise_advantage`` is ``Â`` ``[*B, M, M, 1]``, ``gate`` is ``g`` ``[*B, M, M]``.
    """
    if pairwise_advantage.shape[:-1] != gate.shape or pairwise_advantage.shape[-1] != 1:
        raise ValueError(
            f"pairwise advantage {tuple(pairwise_advantage.shape)} and credit gate / attention "
            f"weights {tuple(gate.shape)} must be [*B, M, M, 1] and [*B, M, M]"
        )
    return (gate.unsqueeze(-1) * pairwise_advantage).sum(-2)


class PRDLoss(CreditAssignmentLoss):
    r"""Partial Reward Decoupling actor-critic loss (PRD-AC) and its baselines.

    Agent i's policy gradient keeps only the reward streams of its relevant set
    (paper, Sec. IV, "Actor Update"):

    .. math::

        g_i = \sum_t \nabla_{\theta} \log \pi_i(a_t^{(i)} | s_t)
              \sum_{j:\, w_{ij}(s_t) > \epsilon} \hat A_{ij}(s_t, a_t)

    where :math:`w_{ij}` is the attention agent j's value places on agent i and
    :math:`\hat A_{ij}` is the GAE of agent j's reward against the baseline :math:`V_{ij}`
    (not conditioned on :math:`a_i`), both from a :class:`~torchrl_prd.PRDCritic`. The critic
    regresses :math:`V_{ij}` on TD(λ) targets with a Huber loss. ``mode`` selects the gate
    :math:`g_{ij}` in :math:`A_i = \sum_j g_{ij} \hat A_{ij}` (:func:`credit_gate`):

    - ``"prd"``: :math:`\mathbb{1}[w_{ij} > \epsilon]` (PRD-AC; ε is
      :attr:`relevance_threshold`);
    - ``"prd_soft"``: :math:`w_{ij} / \max_k w_{kj}`, the attention rescaled per reward
      stream so that the most-attended agent gets full credit: uniform attention gives
      Shared-AC, one-hot attention the hard relevant set;
    - ``"shared"``: 1 (Shared-AC); with GAE λ = 1 it is Shared-AC-MC;
    - ``"greedy"``: :math:`\mathbb{1}[i = j]` (Greedy-AC); with ``team_reward=True`` it is
      Global-GAE.

    The shared machinery (validation, probabilities for the critic, keys, reduction) is
    :class:`~torchrl_prd.objectives.credit_assignment.CreditAssignmentLoss`'s.

    Continuous actions: give it a continuous actor (e.g. TorchRL's multi-agent
    ``ProbabilisticActor`` with ``TanhNormal``) and a critic built with
    ``PRDCritic(..., continuous_actions=True)``. The critic then reads the policy's expected
    action :math:`E_{\pi_i}[a_i]` in place of :math:`a_i`, where the discrete critic reads
    :math:`\pi_i` in place of :math:`\mathrm{onehot}(a_i)`; :math:`\log \pi_i(a_i)` sums over
    the action dims, and an entropy without closed form (``TanhNormal``) is estimated from
    ``samples_mc_entropy`` samples, as in TorchRL's ``ClipPPOLoss``
    (:mod:`~torchrl_prd.modules.action_spaces`, ``docs/continuous.md``).

    Args:
        actor_network (ProbabilisticTensorDictSequential): policy writing ``(group, "action")``:
            categorical (e.g. a :class:`~torchrl.modules.ProbabilisticActor` with
            ``torch.distributions.Categorical``) or continuous (``TanhNormal``, ``Normal``, ...).
        critic_network (TensorDictModule): a :class:`~torchrl_prd.PRDCritic` (built for the
            actor's kind of actions) or any module with its in_keys and out_keys.

    Keyword Args:
        mode (str): one of :data:`PRD_MODES`. Defaults to ``"prd"``.
        relevance_threshold (float): ε of the hard relevant set, ≥ 0, schedulable
            (``loss.relevance_threshold = 0.005``; see :class:`~torchrl_prd.LinearSchedule`).
            Defaults to 0.01.
        relative_threshold (float): ρ in ``[0, 1]``: a stream is in agent i's relevant set only
            if also ``r_ij ≥ ρ max_k r_kj`` (:func:`relevant_pairs`), in every use of the sets
            (the gate, :meth:`relevant_set`). Defaults to 0.2, measured on all six tasks
            (``docs/results.md``); 0 is the paper's ``r_ij > ε`` alone (:meth:`paper`).
        team_reward (bool): replace every reward stream by the sum of all agents' rewards.
        clip_epsilon (float, optional): ``None`` (default) is the paper's plain actor-critic; a
            float clips the ratio to the log-probs stored at collection (PRD-MAPPO style).
        center_advantage (bool): subtract from each ``Â_ij`` its mean over the batch's frames
            (default; :meth:`centred_advantage`), so that each agent's advantage ``A_i`` loses
            its batch mean. ``E_π[A_i | s] = 0`` for a true advantage, so the
            mean is the critic's error; left in, it pushes every sampled action of the batch
            up or down together (factory: batch means of std 0.2-0.3 beside a within-batch
            std of 0.17, and 3 of 5 ``prd_ppo`` seeds stalled, ``docs/results.md``).
            ``False`` (:meth:`paper`) is the paper's.
        entropy_coeff (float): entropy bonus weight. Defaults to 1e-3.
        critic_coeff (float): critic loss weight. Defaults to 1.0.
        loss_critic_type (str): ``"smooth_l1"`` (Huber, default), ``"l2"`` or ``"l1"``.
        group (str): agent group. Defaults to ``"agents"``.
        reduction (str, optional): ``"mean"``, ``"sum"`` or ``"none"``; ``None`` (default)
            means ``"mean"``, as in TorchRL.
        samples_mc_entropy (int): samples of the entropy estimate of a continuous policy
            without a closed-form entropy (``TanhNormal``). Defaults to 1, as in TorchRL.
        relevance_estimator (TensorDictModuleBase or str): writes the relevance
            ``("agents", "relevance")`` ``[*B, M, M]`` the gate reads, from the batch and the
            critic's outputs (:mod:`torchrl_prd.modules.relevance`). ``"action_test"``
            (default): :class:`~torchrl_prd.ActionTestRelevance` sized by the critic's
            ``n_agents``, a test of whether a_i moves stream j, measured ahead of the
            attention on all six tasks (``docs/results.md``); ``"attention"``:
            :class:`~torchrl_prd.modules.relevance.AttentionRelevance`, the paper's ``w_ij``
            (:meth:`paper`). A named estimator follows the loss's keys (``set_keys``); a
            module keeps its own.

    Value estimation: ``loss.make_value_estimator("pairwise_gae", gamma=0.99, lmbda=0.98,
    critic_lmbda=0.8)`` (these are the defaults).

    Output keys: ``loss_objective``, ``loss_critic``, ``loss_entropy`` and diagnostics
    ``entropy``, ``explained_variance`` (of :math:`V_{ij}`), ``relevance_threshold``,
    ``relevant_set_size`` (mean :math:`\sum_j g_{ij}`), ``value_out_of_range`` (see
    :meth:`value_out_of_range`), plus ``clip_fraction`` with clipping.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MLP, ProbabilisticActor
        >>> from torchrl_prd import PRDCritic, PRDLoss
        >>> n_agents, obs_dim, n_actions = 3, 4, 5
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(MLP(obs_dim, n_actions), [("agents", "observation")],
        ...                      [("agents", "logits")]),
        ...     in_keys=[("agents", "logits")], out_keys=[("agents", "action")],
        ...     distribution_class=torch.distributions.Categorical, return_log_prob=True)
        >>> loss = PRDLoss(actor, PRDCritic(n_agents, obs_dim, n_actions))
    """

    @dataclass
    class _AcceptedKeys(CreditAssignmentLoss._AcceptedKeys):
        """The shared keys (:class:`CreditAssignmentLoss`), PRD's layouts and its critic's.

        Attributes:
            advantage (NestedKey): pairwise GAE ``Â_ij`` ``[*B, M, M, 1]``; used as given if
                present (with the ``attention_weight`` that came with it).
                Defaults to ``("agents", "pairwise_advantage")``.
            value_target (NestedKey): pairwise TD(λ) targets ``[*B, M, M, 1]``.
                Defaults to ``("agents", "pairwise_value_target")``.
            value (NestedKey): the critic's ``V_ij`` ``[*B, M, M, 1]``.
                Defaults to ``("agents", "pairwise_value")``.
            attention_weight (NestedKey): the critic's ``w_ij`` ``[*B, M, M]``.
                Defaults to ``("agents", "attention_weight")``.
            relevance (NestedKey): the relevance estimator's ``[*B, M, M]`` (``[..., i, j]``: how
                much a_i matters to r_j), which the gate reads; used as given if present with
                a precomputed advantage. Defaults to ``("agents", "relevance")``.
            sample_log_prob (NestedKey): log-probs at collection ``[*B, M]`` (or per action dim
                ``[*B, M, D]``, summed), read with ``clip_epsilon``.
                Defaults to ``("agents", "action_log_prob")``.
        """

        advantage: NestedKey = ("agents", "pairwise_advantage")
        value_target: NestedKey = ("agents", "pairwise_value_target")
        value: NestedKey = ("agents", "pairwise_value")
        attention_weight: NestedKey = ("agents", "attention_weight")
        relevance: NestedKey = ("agents", "relevance")
        sample_log_prob: NestedKey = ("agents", "action_log_prob")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = "pairwise_gae"
    SUPPORTED_VALUE_ESTIMATORS = ("pairwise_gae",)
    _schedulable_buffers = frozenset({"relevance_threshold"})

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        critic_network: TensorDictModule,
        *,
        mode: str = "prd",
        relevance_threshold: float = 0.01,
        relative_threshold: float = 0.2,
        team_reward: bool = False,
        clip_epsilon: float | None = None,
        center_advantage: bool = True,
        entropy_coeff: float = 1e-3,
        critic_coeff: float = 1.0,
        loss_critic_type: str = "smooth_l1",
        group: str = "agents",
        reduction: str | None = None,
        samples_mc_entropy: int = 1,
        relevance_estimator: TensorDictModuleBase | None = None,
        **kwargs,
    ):
        self._reject_arguments(kwargs)
        if mode not in PRD_MODES:
            raise ValueError(f"mode must be one of {PRD_MODES}, got {mode!r}")
        if relevance_threshold < 0:
            raise ValueError(f"relevance_threshold must be >= 0, got {relevance_threshold}")
        if not 0 <= relative_threshold <= 1:
            raise ValueError(f"relative_threshold must be in [0, 1], got {relative_threshold}")
        if clip_epsilon is not None and not clip_epsilon > 0:
            raise ValueError(f"clip_epsilon must be None or > 0, got {clip_epsilon}")
        super().__init__(
            actor_network,
            critic_network,
            entropy_coeff=entropy_coeff,
            critic_coeff=critic_coeff,
            loss_critic_type=loss_critic_type,
            target_critic=False,
            group=group,
            reduction=reduction,
            samples_mc_entropy=samples_mc_entropy,
        )
        self.mode = mode
        self.team_reward = team_reward
        self.clip_epsilon = clip_epsilon
        self.center_advantage = center_advantage
        # set by DataParallel: a batch statistic's sum over the ranks; None: this batch alone
        self.sum_over_ranks = None
        self.register_coeff_buffer("relevance_threshold", float(relevance_threshold))
        self.relative_threshold = float(relative_threshold)
        # a named estimator is built here and follows the loss's keys (group, set_keys); a
        # given module keeps its own
        self._follows_keys = isinstance(relevance_estimator, (str, type(None)))
        self.relevance_estimator = (
            self._named_relevance_estimator(relevance_estimator or "action_test", critic_network)
            if self._follows_keys
            else relevance_estimator
        )
        self._forward_value_estimator_keys()

    def _named_relevance_estimator(self, name: str, critic_network) -> TensorDictModuleBase:
        """``"attention"``: the critic's ``w_ij``; ``"action_test"``: a test on actions, sized
        by the critic's ``n_agents``."""
        if name == "attention":
            return AttentionRelevance()
        if name != "action_test":
            raise ValueError(
                f"relevance_estimator must be 'action_test', 'attention' or a module, got {name!r}"
            )
        n_agents = getattr(critic_network, "n_agents", None)
        if n_agents is None:
            raise ValueError(
                f"PRDLoss: relevance_estimator='action_test' (the default) reads M from the "
                f"critic's n_agents, which {type(critic_network).__name__} does not have; pass "
                f"relevance_estimator=ActionTestRelevance(M) or 'attention'"
            )
        return ActionTestRelevance(n_agents, continuous_actions=self.action_space.continuous)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        super()._forward_value_estimator_keys(**kwargs)
        if not getattr(self, "_follows_keys", False):
            return
        keys = self.tensor_keys
        if isinstance(self.relevance_estimator, AttentionRelevance):
            self.relevance_estimator.in_keys = [keys.attention_weight]
        else:
            self.relevance_estimator.in_keys = [
                keys.observation, keys.action, keys.probs, keys.advantage,
                unravel_key(("next", keys.reward)),
            ]
        self.relevance_estimator.out_keys = [keys.relevance]

    @classmethod
    def paper(cls, actor_network, critic_network, **kwargs) -> PRDLoss:
        """The paper's loss: the relevant set is ``w_ij > ε`` alone (``relative_threshold=0``).

        Pair it with :meth:`PRDCritic.paper <torchrl_prd.PRDCritic.paper>`, ε raised from 0 to
        0.01 over the first 15k episodes (:class:`~torchrl_prd.LinearSchedule`) and one joint
        step per episode (batches of one episode, ``ActorCriticUpdater(...,
        critic_minibatch_episodes=0)``); ``kwargs`` override the rest.
        """
        paper = {
            "relative_threshold": 0.0,
            "relevance_estimator": "attention",
            "center_advantage": False,
        }
        return cls(actor_network, critic_network, **{**paper, **kwargs})

    def _extra_in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.sample_log_prob] if self.clip_epsilon is not None else []

    def _diagnostic_keys(self) -> list[str]:
        keys = ["relevance_threshold", "relevant_set_size", "value_out_of_range"]
        return keys + (["clip_fraction"] if self.clip_epsilon is not None else [])

    @property
    @_cache_values
    def _cached_critic_network_params_detached(self):
        return self.critic_network_params.detach()

    # -- credit assignment ---------------------------------------------------------------------

    def credit_gate(self, relevance: torch.Tensor) -> torch.Tensor:
        """:func:`credit_gate` ``g_ij`` ``[*B, M, M]`` of a relevance (by default the critic's
        attention) with this loss's mode, ε and ρ."""
        return credit_gate(
            relevance,
            mode=self.mode,
            threshold=self.relevance_threshold,
            relative_threshold=self.relative_threshold,
        )

    def agent_advantage(
        self, pairwise_advantage: torch.Tensor, relevance: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``A_i = Σ_j g_ij Â_ij`` ``[*B, M, 1]`` and the gate, from ``Â`` ``[*B, M, M, 1]``."""
        gate = self.credit_gate(relevance)
        return gated_advantage(pairwise_advantage, gate), gate

    def centred_advantage(self, pairwise_advantage: torch.Tensor) -> torch.Tensor:
        """``Â_ij`` less its mean over the batch's frames, per pair, with ``center_advantage``
        (as given without). Under :class:`~torchrl_prd.distributed.DataParallel` the mean is
        over every rank's batch (``sum_over_ranks``), so N ranks centre as one process would.
        With a gate constant over the frames (the action test's) ``A_i`` loses exactly its
        batch mean."""
        if not self.center_advantage or pairwise_advantage.dim() <= 3:  # no frames to average
            return pairwise_advantage
        frames = pairwise_advantage.reshape(-1, *pairwise_advantage.shape[-3:])
        mean = sample_mean(frames, self.sum_over_ranks)
        if self.sum_over_ranks is not None:
            # a rank whose batch overflowed fails its step (the updater says so on every rank);
            # the others keep their own mean: their loss stays finite and says "another rank"
            mean = torch.where(torch.isfinite(mean), mean, frames.mean(0))
        return pairwise_advantage - mean

    @torch.no_grad()
    def compute_advantage(
        self, tensordict: TensorDictBase, *, update_relevance: bool = True
    ) -> TensorDictBase:
        """A shallow copy of ``tensordict`` with pairwise advantages (centred:
        :meth:`centred_advantage`), targets, the critic's outputs and the relevance.

        :meth:`forward` reuses an advantage it finds, and the relevance that came with it, so
        several epochs on one batch (PPO style) keep the credit of the critic that was current
        at collection. ``update_relevance=False`` reads a relevance estimator with a running
        estimate (:class:`~torchrl_prd.modules.relevance.RunningRelevance`) without folding
        this batch in: for analysis.
        """
        tensordict = tensordict.clone(False)
        self._check_inputs(tensordict)
        self._write_probs(tensordict)
        self._estimate(tensordict)  # writes the critic's outputs too
        relevance = self._estimate_relevance(tensordict, update=update_relevance)
        tensordict.set(self.tensor_keys.relevance, relevance)
        advantage = tensordict.get(self.tensor_keys.advantage)  # the relevance read it raw
        tensordict.set(self.tensor_keys.advantage, self.centred_advantage(advantage))
        return tensordict

    @torch.no_grad()
    def attention_weight(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The current critic's ``w_ij`` ``[*B, M, M]`` on ``tensordict``'s steps (detached)."""
        tensordict = tensordict.clone(False)
        self._check_observation(tensordict)
        params = self._cached_critic_network_params_detached
        attention = getattr(self.critic_network, "attention_weight", None)
        with params.to_module(self.critic_network, preserve_module_state=False):
            if attention is not None:  # PRDCritic: the weights alone skip the values
                return attention(tensordict)
            self._write_probs(tensordict)
            return self.critic_network(tensordict).get(self.tensor_keys.attention_weight)

    @torch.no_grad()
    def relevance(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The relevance estimator's ``[*B, M, M]`` on ``tensordict``'s steps, with the current
        critic (detached). An estimator that reads only the attention skips the values; one
        with a running estimate (:class:`~torchrl_prd.modules.relevance.RunningRelevance`,
        e.g. :class:`~torchrl_prd.ActionTestRelevance`) is read, not updated."""
        keys = self.tensor_keys
        tensordict = tensordict.clone(False)
        if isinstance(self.relevance_estimator, RunningRelevance):
            self._check_observation(tensordict)
            return self._estimate_relevance(tensordict, update=False)
        if list(map(unravel_key, self.relevance_estimator.in_keys)) == [
            unravel_key(keys.attention_weight)
        ]:
            tensordict.set(keys.attention_weight, self.attention_weight(tensordict))
        else:
            self._check_inputs(tensordict)
            self._write_probs(tensordict)
            with self._cached_critic_network_params_detached.to_module(
                self.critic_network, preserve_module_state=False
            ):
                tensordict = self.critic_network(tensordict)
        return self._estimate_relevance(tensordict)

    @torch.no_grad()
    def relevant_set(
        self, tensordict: TensorDictBase, threshold: float | None = None
    ) -> torch.Tensor:
        """The learned relevant sets (bool ``[*B, M, M]``) on ``tensordict``'s steps.

        They are :func:`relevant_pairs` of :meth:`relevance` with this loss's ε and ρ.

        ``[..., i, j]`` true means agent j's reward stream is in agent i's relevant set;
        ``threshold`` defaults to the loss's current ε. This is PRD's set in every mode (only
        ``"prd"`` trains with it), for comparison with a task's influence graph.
        """
        threshold = self.relevance_threshold if threshold is None else threshold
        return relevant_pairs(self.relevance(tensordict), threshold, self.relative_threshold)

    def _estimate_relevance(self, outputs: TensorDictBase, update: bool = True) -> torch.Tensor:
        """The estimator's relevance on a batch that holds the critic's outputs, detached and
        checked against the ``[*B, M, M]`` layout; ``update=False`` reads a
        :class:`~torchrl_prd.modules.relevance.RunningRelevance` without folding the batch in."""
        keys = self.tensor_keys
        estimator = self.relevance_estimator
        read_only = isinstance(estimator, RunningRelevance) and not update
        with estimator.frozen() if read_only else contextlib.nullcontext():
            relevance = estimator(outputs.copy()).get(keys.relevance, None)
        observation = outputs.get(keys.observation)
        expected = observation.shape[:-1] + observation.shape[-2:-1]
        if relevance is None or relevance.shape != expected:
            got = "nothing" if relevance is None else tuple(relevance.shape)
            raise ValueError(
                f"the relevance estimator {type(self.relevance_estimator).__name__} must write "
                f"{keys.relevance!r} [*B, M, M] = {tuple(expected)}, got {got}"
            )
        return relevance.detach()

    # -- critic --------------------------------------------------------------------------------

    def _estimate(self, tensordict: TensorDictBase, value: torch.Tensor | None = None) -> None:
        """Pairwise advantages and TD(λ) targets, bootstrapped from the current critic."""
        self.value_estimator(
            tensordict,
            params=self._cached_critic_network_params_detached,
            target_params=None,  # bootstraps from the current critic, as in the paper
            value=value,
        )

    def _critic_values(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, TensorDictBase]:
        """``V_ij`` (with gradients into the critic), and ``tensordict`` with the critic's
        outputs on its steps."""
        with self.critic_network_params.to_module(self.critic_network):
            out = self.critic_network(tensordict.copy())
        return out.get(self.tensor_keys.value), out

    def loss_critic(
        self, tensordict: TensorDictBase, value: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Huber loss of ``V_ij`` against the TD(λ) target, and its explained variance.

        ``value`` is the critic's output on ``tensordict`` if already computed.
        """
        target = get_checked(
            tensordict, self.tensor_keys.value_target, what="pairwise TD(lambda) targets"
        )
        if value is None:
            value, _ = self._critic_values(tensordict)
        loss = distance_loss(value, target.detach(), loss_function=self.loss_critic_type)
        return self.critic_coeff * loss, explained_variance(value, target)

    def _critic_only_loss(self, tensordict, action):
        # the critic's own steps need neither the gate nor the relevance (nor update it)
        if tensordict.get(self.tensor_keys.value_target, None) is not None:
            value, _ = self._critic_values(tensordict)
        else:
            value = self._values_and_targets(tensordict)
        return self.loss_critic(tensordict, value)

    def _values_and_targets(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``V_ij`` on ``tensordict``'s steps (with gradients into the critic); writes their
        TD(λ) targets, bootstrapped from the current critic, but no ``Â_ij``.

        A frame's ``V_ij`` reads only that frame, so the steps and the states the targets
        bootstrap from go through one critic call: on a critic-only minibatch of 2 episodes
        the second call would cost as much as the first, most of it per-call overhead
        (``benchmarks/critic_steps.py``)."""
        keys = self.tensor_keys
        estimator = self.value_estimator
        time_dim = time_dim_of(tensordict)
        in_keys = self.critic_network.in_keys
        steps = tensordict.select(*in_keys)
        probs = steps.get(keys.probs)
        action = self.action_space.critic_input(
            steps.get(keys.action), probs.shape[-1], batch_shape=probs.shape[:-1], key=keys.action
        )
        steps.set(keys.action, action.to(probs.dtype))  # the same form as a bootstrap's soft action
        bootstrap = estimator.bootstrap_inputs(tensordict, time_dim).select(*in_keys)
        with self.critic_network_params.to_module(self.critic_network):
            both = self.critic_network(torch.cat([steps.reshape(-1), bootstrap])).get(keys.value)
        n_steps = steps.numel()
        value = both[:n_steps].reshape(tensordict.batch_size + both.shape[1:])
        tensordict.set(
            keys.value_target,
            estimator.value_targets(
                tensordict, value.detach(), both[n_steps:].detach(), time_dim=time_dim
            ),
        )
        return value

    @staticmethod
    def value_out_of_range(value: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Fraction of ``V_ij`` outside the batch's range of TD(λ) targets of stream j.

        The range of each stream is widened by 10 % of the spread of all targets (a constant
        stream has a range of zero width). A critic that fits its targets stays inside; a
        diverging one leaves it long before its loss says so (a Huber loss over M² streams).
        """
        value, target = value.detach(), target.detach()
        batch_dims = tuple(range(value.ndim - 3))
        low, high = target.amin(batch_dims + (-3,)), target.amax(batch_dims + (-3,))  # per j
        margin = 0.1 * (high.amax() - low.amin())
        outside = (value < (low - margin).unsqueeze(-3)) | (value > (high + margin).unsqueeze(-3))
        return outside.float().mean()

    # -- the loss's own terms ------------------------------------------------------------------

    def _policy_gain(self, log_prob, advantage, tensordict):
        if self.clip_epsilon is None:
            return super()._policy_gain(log_prob, advantage, tensordict)
        old_log_prob = get_checked(
            tensordict, self.tensor_keys.sample_log_prob, what="log-probs at collection"
        )
        old_log_prob = sum_action_dims(old_log_prob, log_prob.shape[:-1]).unsqueeze(-1)
        ratio = (log_prob - old_log_prob.detach()).exp()
        clipped = ratio.clamp(1 - self.clip_epsilon, 1 + self.clip_epsilon)
        gain = torch.minimum(ratio * advantage, clipped * advantage)
        return gain, {"clip_fraction": (clipped != ratio).float().mean()}

    def _advantage_and_critic_loss(self, tensordict, action):
        # one critic pass serves the critic loss and, detached, the advantages and relevance
        value, outputs = self._critic_values(tensordict)
        relevance = None
        precomputed = tensordict.get(self.tensor_keys.advantage, None) is not None
        if not precomputed:
            self._estimate(tensordict, value)
        else:  # precomputed (e.g. PPO epochs): keep the gate that came with the advantage
            relevance = tensordict.get(self.tensor_keys.relevance, None)
            if relevance is None and self.tensor_keys.attention_weight in tensordict.keys(True):
                outputs = tensordict  # the critic's outputs stored with the advantage
        pairwise_advantage = tensordict.get(self.tensor_keys.advantage)
        if relevance is None:  # an estimator may test actions against the advantages
            outputs.set(self.tensor_keys.advantage, pairwise_advantage)
            # a precomputed advantage comes back every minibatch and epoch: fold it in once,
            # where it was computed (compute_advantage), not here
            relevance = self._estimate_relevance(outputs, update=not precomputed)
        if not precomputed:  # a precomputed advantage is used as given (compute_advantage centres)
            pairwise_advantage = self.centred_advantage(pairwise_advantage)
        advantage, gate = self.agent_advantage(pairwise_advantage.detach(), relevance)
        loss_critic, ev = self.loss_critic(tensordict, value)
        target = tensordict.get(self.tensor_keys.value_target)
        return advantage, loss_critic, {
            "explained_variance": ev,
            "relevance_threshold": self.relevance_threshold.detach().clone(),
            "relevant_set_size": gate.sum(-1).mean(),
            "value_out_of_range": self.value_out_of_range(value, target),
        }
