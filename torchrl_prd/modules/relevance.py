"""Relevance estimators: how much agent i's action matters to reward stream j.

PRD credits agent i with stream j iff j is in its relevant set, read off a relevance
``("agents", "relevance")`` ``[*B, M, M]`` (``[..., i, j]``; larger: a_i matters more to r_j;
:func:`~torchrl_prd.objectives.relevance.relevant_pairs` thresholds it). A relevance estimator is
a :class:`~tensordict.nn.TensorDictModuleBase` that :class:`~torchrl_prd.PRDLoss` runs on the
batch after its critic, so it reads the data (observations, actions, the policy's ``probs``)
and the critic's outputs (``pairwise_value``, ``attention_weight``) and writes ``relevance``.
The loss detaches it: the gate passes no gradient. A new idea for relevance is one new module
here.

- :class:`AttentionRelevance` is the paper's: the critic's attention ``w_ij``. It reads
  states: whose state predicts stream j, not whose action moves it.
- :class:`ActionTestRelevance`, the default of :class:`~torchrl_prd.PRDLoss`, tests actions:
  a running z-test of the pairwise advantage ``Â_ij`` against agent i's centred action, a
  randomised experiment because decentralised actions are drawn independently given the state.
- :class:`~torchrl_prd.modules.action_effect.ActionEffectRelevance` tests a learned direction
  instead: a pairwise network, shared by the pairs, fitted to ``Â_ij`` against agent i's
  centred action, its predictions tested on the next batch.

An estimator that learns across batches subclasses :class:`RunningRelevance` (like TorchRL's
``VecNorm``, a running estimate in buffers): its forward gates a batch with the estimate of the
batches before it and folds the batch in, and inside :meth:`RunningRelevance.frozen` it only
reads it, which is how :meth:`PRDLoss.relevance <torchrl_prd.PRDLoss.relevance>` reports it
without updating. The two action tests share :class:`RunningTest`: their evidence as running
sums, its significance against a Bonferroni level, and the relevance read off it.
"""
from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_prd.distributed import sample_mean
from torchrl_prd.modules.action_spaces import onehot_actions

__all__ = [
    "ActionTestRelevance", "AttentionRelevance", "RELEVANCE_ESTIMATORS", "RunningRelevance",
    "RunningTest",
]

#: the estimators by name (the training config's ``algorithm.relevance.estimator``)
RELEVANCE_ESTIMATORS = ("attention", "action_test", "action_effect")


def _upper_normal_quantile(level: float) -> float:
    """``Φ⁻¹(1 − level)``, in float64 and without forming ``1 − level`` (a tiny level)."""
    return float(-torch.special.ndtri(torch.tensor(level, dtype=torch.float64)))


class AttentionRelevance(TensorDictModuleBase):
    """Relevance = the critic's attention, ``r_ij = w_ij`` (paper, Sec. IV-A).

    It says whose *state* the critic uses to predict stream j; on tasks where that is also
    whose action moves it (paired agents) it recovers the influence graph, elsewhere it need
    not (``docs/results.md``, relevant sets).

    Args:
        attention_key (NestedKey): where the critic writes ``w_ij``. Defaults to
            ``("agents", "attention_weight")``.
        relevance_key (NestedKey): where the relevance goes. Defaults to
            ``("agents", "relevance")``.
    """

    def __init__(
        self,
        attention_key: NestedKey = ("agents", "attention_weight"),
        relevance_key: NestedKey = ("agents", "relevance"),
    ):
        super().__init__()
        self.in_keys = [attention_key]
        self.out_keys = [relevance_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], tensordict.get(self.in_keys[0]).detach())
        return tensordict


class RunningRelevance(TensorDictModuleBase):
    """A relevance estimator with a running estimate across batches.

    Its forward writes the estimate of the batches before this one, ``[*B, M, M]`` (a gate
    chosen on a batch's own data would select the very gradient terms it multiplies), then,
    unless inside :meth:`frozen`, folds the batch in. A subclass writes what is new: its
    ``in_keys`` (the first ``[*B, M, ...]``, for the batch's shape), :meth:`relevance` (the
    estimate ``[M, M]``) and :meth:`update` (one batch's ``in_keys`` tensors folded in), and
    keeps its estimate in buffers, so that checkpoints carry it. In data-parallel training
    (:class:`~torchrl_prd.distributed.DataParallel`) the batch is every rank's: ``update`` sums
    its batch statistics with :meth:`_total` (or :meth:`_mean`, :meth:`_std`), which sum over
    the ranks through ``sum_over_ranks``, so every rank keeps the same estimate.

    Args:
        n_agents (int): M.
    """

    def __init__(self, n_agents: int):
        super().__init__()
        if int(n_agents) != n_agents or n_agents < 1:
            raise ValueError(f"n_agents must be a positive integer, got {n_agents}")
        self.n_agents = int(n_agents)
        self._frozen = False
        # set by DataParallel: a batch statistic's sum over the ranks; None: this batch alone
        self.sum_over_ranks = None

    @contextlib.contextmanager
    def frozen(self):
        """Read the running estimate without updating it (``forward`` then needs only the
        first of its ``in_keys``, for the batch shape)."""
        previous, self._frozen = self._frozen, True
        try:
            yield self
        finally:
            self._frozen = previous

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        first = tensordict.get(self.in_keys[0])
        if first.shape[-2] != self.n_agents:
            raise ValueError(
                f"{self.in_keys[0]!r} has {first.shape[-2]} agents {tuple(first.shape)}, "
                f"this estimator was built for {self.n_agents}"
            )
        relevance = self.relevance().to(first.device)
        if not self._frozen:
            self.update(*(tensordict.get(key) for key in self.in_keys))
        shape = first.shape[:-2] + (self.n_agents, self.n_agents)
        tensordict.set(self.out_keys[0], relevance.expand(shape))
        return tensordict

    def relevance(self) -> torch.Tensor:
        """The estimate ``[M, M]`` (``[i, j]``: how much a_i matters to r_j)."""
        raise NotImplementedError

    def update(self, *batch: torch.Tensor) -> None:
        """Fold one batch (its ``in_keys`` tensors, in order) into the running estimate."""
        raise NotImplementedError

    def _total(self, tensor: torch.Tensor) -> torch.Tensor:
        """A sum over this batch's samples, summed over the ranks' batches."""
        return tensor if self.sum_over_ranks is None else self.sum_over_ranks(tensor)

    def _mean(self, values: torch.Tensor) -> torch.Tensor:
        """The mean over the samples ``[N, ...]`` of every rank's batch."""
        return sample_mean(values, self.sum_over_ranks)

    def _std(self, values: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """The unbiased std over the samples ``[N, ...]`` of every rank's batch."""
        if self.sum_over_ranks is None:
            return values.std(0)
        n = self._total(values.new_tensor(float(len(values))))
        return (self._total((values - mean).pow(2).sum(0)) / (n - 1).clamp_min(1)).sqrt()


class RunningTest(RunningRelevance):
    """A running estimator whose estimate is a test per pair of whether a_i moves stream j.

    It owns what :class:`ActionTestRelevance` and
    :class:`~torchrl_prd.modules.action_effect.ActionEffectRelevance` share: the evidence, per
    sample (a trajectory, or a frame) a statistic ``u_ij`` (``[M, M, ...]``) of mean zero
    without influence, kept as decayed running sums (β = ``smoothing``; a near-deterministic
    agent's rows frozen, their sums kept, while its action variance is below
    ``min_action_variance``); a subclass's :meth:`statistic` ``z_ij`` from them; the soft
    significance ``s_ij = σ((z_ij − z*) / width)``, ``z* = Φ^{-1}(1 − α / M²)`` (Bonferroni
    over the M² pairs); and the relevance ``s_ij + 1 − max_k s_kj``, all ones before any
    evidence, so a stream with an established influencer keeps the agents near significance
    (PRD's ρ = 0.2 keeps ``z_ij ≥ z* − 1.39 width``) and a stream with none keeps every agent
    until one emerges.

    The evidence follows the current policy, and an influence's evidence can fade as the
    policy changes; when a stream's influencers have all faded below the gate's share, the
    stream falls back to every agent. ``hold`` keeps what was found: the relevance reads
    ``max(s_ij, h_ij)``, with ``h_ij ← max([z_ij > z*_t], hold · h_ij)`` after batch t (0: the
    current significance; 1: an influence once established stays, as if fully significant).
    A pair is held only past ``z*_t = Φ^{-1}(1 − α / (M² t (t + 1)))``, levels that sum to α
    over the pairs and batches, so that looking once a batch holds no null pair with
    probability about ``1 − α`` or more (a union bound).

    A stream whose reward has not varied in any batch so far (factory's suppliers pay a
    constant time cost) is one no action has moved: it is relevant to no agent, where the
    fallback would give it to every agent. An ``update`` given no rewards takes every stream
    to vary.

    ``agent_fallback`` also falls back by agent: ``max(s_ij + 1 − max_k s_kj, 1 − max_l
    s_il)`` (l over the streams that vary), so an agent none of whose influences is
    established yet keeps every stream that varies, instead of losing a stream to another
    agent's evidence (factory's suppliers, whose assembler's own effect is found first).

    Args:
        n_agents (int): M.
        smoothing (float): β in ``[0, 1)``.
        min_action_variance (float): the freeze floor, ``≥ 0``.
        alpha (float): the family-wise level of ``z*``, in ``(0, 1)``.
        hold (float): the held significance's decay per batch, in ``[0, 1]``.
        width (float): the soft significance's width in z, ``> 0``.
        agent_fallback (bool): an agent with no established influence keeps every stream that
            varies.
        evidence_shape (tuple): the trailing shape of ``u_ij`` past ``[M, M]``; ``None``: known
            at the first batch (the buffers are then sized by it, and by a checkpoint).
    """

    def __init__(
        self,
        n_agents: int,
        *,
        smoothing: float,
        min_action_variance: float,
        alpha: float,
        hold: float = 0.0,
        width: float = 1.0,
        agent_fallback: bool = False,
        evidence_shape: tuple[int, ...] | None = (),
    ):
        super().__init__(n_agents)
        if not 0 <= smoothing < 1:
            raise ValueError(f"smoothing must be in [0, 1), got {smoothing}")
        if not min_action_variance >= 0:
            raise ValueError(f"min_action_variance must be >= 0, got {min_action_variance}")
        if not 0 < alpha < 1:
            raise ValueError(f"alpha must be in (0, 1), got {alpha}")
        if not 0 <= hold <= 1:
            raise ValueError(f"hold must be in [0, 1], got {hold}")
        if not width > 0:
            raise ValueError(f"width must be > 0, got {width}")
        self.hold = float(hold)
        self.width = float(width)
        self.agent_fallback = bool(agent_fallback)
        self.smoothing = float(smoothing)
        self.min_action_variance = float(min_action_variance)
        self.alpha = float(alpha)
        self.critical_z = _upper_normal_quantile(alpha / n_agents**2)  # Φ⁻¹(1 − α/M²)
        # per agent i: the running (decayed) sample count and the sum of its squared weights
        # [M], and the sums of u_ij, u_ij² [M, M, ...]
        self.register_buffer("count", torch.zeros(self.n_agents))
        self.register_buffer("count_sq", torch.zeros(self.n_agents))
        shape = (0,) if evidence_shape is None else (n_agents, n_agents, *evidence_shape)
        self.register_buffer("sum", torch.zeros(shape))
        self.register_buffer("sum_sq", torch.zeros(shape))
        # per stream j: whether its reward has varied in a batch so far (every update marks
        # its streams before folding, so the relevance, all ones before any fold, reads it set)
        self.register_buffer("movable", torch.zeros(n_agents, dtype=torch.bool))
        if self.hold > 0:  # the held significance h_ij after the last batch, and the batches
            self.register_buffer("held", torch.zeros(n_agents, n_agents))
            self.register_buffer("looks", torch.zeros(()))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("sum", "sum_sq"):  # sized by the first batch: take the saved size
            if prefix + name in state_dict:
                saved = state_dict[prefix + name]
                setattr(self, name, saved.new_empty(saved.shape, device=self.count.device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _set_keys(self, group, observation_key, action_key, probs_key, advantage_key,
                  reward_key, relevance_key) -> None:
        """What a test reads, the batch's observations, actions, policy (``probs``),
        pairwise advantage ``[*B, M, M, 1]`` and rewards ``[*B, M, 1]``, and where it writes
        the relevance."""
        self.in_keys = [
            observation_key or (group, "observation"),
            action_key or (group, "action"),
            probs_key or (group, "probs"),
            advantage_key or (group, "pairwise_advantage"),
            reward_key or ("next", group, "reward"),
        ]
        self.out_keys = [relevance_key or (group, "relevance")]

    def statistic(self) -> torch.Tensor:
        """The test's ``z_ij`` ``[M, M]`` of the evidence so far (``nan`` before any)."""
        raise NotImplementedError

    def significance(self) -> torch.Tensor:
        """The soft significance ``s_ij = σ((z_ij − z*) / width)`` ``[M, M]`` of the evidence
        so far."""
        return torch.sigmoid((self.statistic() - self.critical_z) / self.width)

    def relevance(self) -> torch.Tensor:
        """``s_ij + 1 − max_k s_kj`` ``[M, M]`` (``s`` raised to the held significance with
        ``hold``; at least ``1 − max_l s_il`` with ``agent_fallback``), 0 in the columns of
        the streams that have not varied; all ones before any evidence."""
        if not self.count.any():
            return torch.ones(self.n_agents, self.n_agents, device=self.count.device)
        significance = self.significance()
        if self.hold > 0:
            significance = torch.maximum(significance, self.held)
        significance = significance * self.movable  # a constant stream: nobody's influence
        relevance = significance + 1 - significance.amax(-2, keepdim=True)
        if self.agent_fallback:
            relevance = torch.maximum(relevance, 1 - significance.amax(-1, keepdim=True))
        return relevance * self.movable

    def _note_rewards(self, reward: torch.Tensor | None) -> None:
        """Mark the streams whose reward ``[*B, M, 1]`` varies over every rank's batch (std
        above 1e-6 of the rewards' rms); ``None``: every stream."""
        if reward is None:
            self.movable.fill_(True)
            return
        if reward.shape[-2:] != (self.n_agents, 1):
            raise ValueError(
                f"{self.in_keys[4]!r} must be the rewards [*B, {self.n_agents}, 1], "
                f"got {tuple(reward.shape)}"
            )
        frames = reward.detach().reshape(-1, self.n_agents).double()
        mean = self._mean(frames)
        rms = self._mean(frames.pow(2)).mean().sqrt()
        self.movable |= self._std(frames, mean) > 1e-6 * rms

    def _active(self, centred: torch.Tensor) -> torch.Tensor:
        """Whether each agent's action variance ``E Σ_a c_ia²`` over the samples ``[N, M, A]``
        of every rank's batch reaches ``min_action_variance`` ``[M]``."""
        return self._mean(centred.pow(2).sum(-1).flatten(0, -2)) >= self.min_action_variance

    def _fold(self, u: torch.Tensor, active: torch.Tensor) -> None:
        """Fold one batch's evidence ``u`` ``[samples, M, M, ...]`` (every rank's) into the
        running sums, the rows of the agents not ``active`` ``[M]`` keeping theirs, and update
        what is held."""
        if self.sum.shape != u.shape[1:]:
            if self.count.any():
                raise ValueError(
                    f"the evidence changed shape: {tuple(self.sum.shape)} before, "
                    f"{tuple(u.shape[1:])} now"
                )
            self.sum, self.sum_sq = u.new_zeros(u.shape[1:]), u.new_zeros(u.shape[1:])
        samples = self._total(u.new_tensor(float(u.shape[0])))
        keep = (~active).view(-1, *[1] * (u.dim() - 2))  # a frozen agent's rows
        beta = self.smoothing
        self.sum.copy_(torch.where(keep, self.sum, beta * self.sum + self._total(u.sum(0))))
        self.sum_sq.copy_(
            torch.where(keep, self.sum_sq, beta * self.sum_sq + self._total(u.pow(2).sum(0)))
        )
        self.count.copy_(torch.where(active, beta * self.count + samples, self.count))
        self.count_sq.copy_(torch.where(active, beta**2 * self.count_sq + samples, self.count_sq))
        if self.hold > 0:
            self._update_held()

    def _update_held(self) -> None:
        """After batch t's evidence: hold the pairs past ``z*_t = Φ⁻¹(1 − α / (M² t (t + 1)))``,
        decay the others' held value by ``hold``."""
        self.looks += 1
        t = float(self.looks)
        held_z = _upper_normal_quantile(self.alpha / (self.n_agents**2 * t * (t + 1)))
        established = self.statistic().nan_to_num(float("-inf")) > held_z
        self.held.copy_(torch.maximum(established.float(), self.hold * self.held))

    def _moments(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The evidence's weighted mean and variance (unbiased for ``n_eff`` samples), like
        ``sum``, and ``n_eff = (Σw)² / Σw²`` ``[M]``."""
        trailing = [1] * (self.sum.dim() - 1)
        count = self.count.clamp_min(1e-12).view(-1, *trailing)
        # a weighted mean's variance is var Σw² / (Σw)²: n_eff = (Σw)² / Σw² samples
        effective = self.count**2 / self.count_sq.clamp_min(1e-12)
        n_eff = effective.view(-1, *trailing)
        mean = self.sum / count
        var = (self.sum_sq / count - mean**2) * n_eff / (n_eff - 1).clamp_min(1e-12)
        return mean, var, effective


class ActionTestRelevance(RunningTest):
    r"""Relevance from a randomised experiment on each agent's action: a running z-test.

    Decentralised agents draw their actions independently given the state, so agent i's
    centred action ``c_i = onehot(a_i) − π_i(s)`` (``a_i − E_π[a_i]`` for a continuous policy)
    has mean zero given the state and the other agents' actions, and any correlation between
    it and the pairwise advantage ``Â_ij = G^λ_j − V_ij(s, a_{-i})`` was caused by ``a_i``:
    ``V_ij`` does not see ``a_i``. That correlation is stream j's share of agent i's policy
    gradient, ``E[∇ log π_i · Â_ij]``; where it is zero for every state, dropping j from i's
    credit costs no bias and removes j's variance. Per pair, each trajectory gives

    .. math::

        u_{ij} = \sum_t x_{i,t}\, \hat A_{ij,t}, \qquad x_i = c_i \otimes [1, o_i]

    (the effect's sign may depend on agent i's standardised observation;
    ``state_conditioned=False`` keeps ``c_i`` alone, a test of the mean policy-gradient term).
    Trajectories are independent, so the P features' (weighted) means have a chi-square
    statistic ``χ²_ij = Σ_p n_eff mean_p² / var_p`` (≈ χ²_P without influence; the
    features' correlation is ignored), made near normal by Wilson–Hilferty,
    ``z_ij = ((χ²_ij / P)^{1/3} − 1 + 2 / 9P) / √(2 / 9P)``. With the soft significance
    ``s_ij = σ(z_ij − z*)``, ``z* = Φ^{-1}(1 − α / M²)`` (Bonferroni over the M² pairs: about
    1 for a pair whose influence is established, about 0 for one without, ½ at the critical
    value), the relevance is

    .. math::

        r_{ij} = \max\Big(s_{ij} + 1 - \max_k s_{kj},\; 1 - \max_l s_{il}\Big)

    so a stream with an established influencer keeps the agents near significance (PRD's
    relative rule ρ reads ``s``), a stream with none keeps every agent, Shared-AC's credit,
    until one emerges, and so does an agent with none (``agent_fallback``; factory's
    suppliers, whose effect on their assembler shows only once they learn to dock, which
    they cannot learn without that stream): a missed influence costs bias, a kept null only
    variance. A stream whose reward has never varied (a constant cost) no action moves: it is
    nobody's, and does not count in ``max_l``. The band
    "near significance" is the soft significance's, ``s_ij = σ((z_ij − z*) / width)``: at
    ρ = 0.2 it keeps ``z_ij ≥ z* − 1.39 width``. The default ``width = 0.5`` keeps paired
    agents' sets to the partners (precision 0.94 against 0.87 at width 1, 5 seeds; 0.99 with
    the recipe's 4 critic steps per batch, ``docs/results.md``, "A narrower band below
    significance").

    The sums are running over batches with decay ``smoothing`` (β: about ``1 / (1 − β)``
    batches of evidence; ``n_eff = (Σw)² / Σw²`` of the weights), so evidence accumulates
    while the policy moves. Late in training a policy becomes near-deterministic and ``c_i``
    vanishes: agent i's rows are frozen (their sums kept) while its action variance
    ``E Σ_a c_ia²`` (``1 − Σ_a π_a²`` for a categorical policy) is below
    ``min_action_variance``, so a converged policy keeps the pairs it learned from. A pair's
    evidence can also fade while the policy still explores (at paired agents M = 30 the
    partners' z fell from 20 to about 2 over 10 000 episodes): ``hold`` keeps an influence
    once established (:class:`RunningTest`). Before any batch every pair is relevant (all
    ones).

    In data-parallel training (:class:`~torchrl_prd.distributed.DataParallel`) the batch is
    every rank's: the sums, the observations' standardisation and the action variance are
    summed over ranks through ``sum_over_ranks``, so every rank keeps the same estimate.

    Cost per batch: O(frames · M² · P) for the trajectories' sums, ``P = (A − 1)(1 + obs)``
    (``A − 1`` without state features; ``D`` for D-dim continuous actions); memory
    O(trajectories · M² · P) for one batch and O(M² · P) across batches.

    Args:
        n_agents (int): M.

    Keyword Args:
        state_conditioned (bool): features ``c_i ⊗ [1, o_i]`` (True) or ``c_i`` alone.
            Defaults to True.
        continuous_actions (bool): the policy is continuous (``c_i = a_i − E_π[a_i]``);
            for a categorical one the last action's column of ``c_i`` is dropped (the
            columns sum to 0). Defaults to False.
        smoothing (float): β in ``[0, 1)``. Defaults to 0.95.
        min_action_variance (float): the freeze floor, ``≥ 0``. Defaults to 0.05.
        alpha (float): the family-wise level of ``z*``, in ``(0, 1)``. Defaults to 0.05.
        hold (float): the held significance's decay per batch, in ``[0, 1]``
            (:class:`~torchrl_prd.modules.relevance.RunningTest`). Defaults to 1: an influence
            once established stays (0: the current significance).
        width (float): the soft significance's width in z, ``> 0``. Defaults to 0.5.
        agent_fallback (bool): an agent with no established influence keeps every stream
            that varies (:class:`RunningTest`). Defaults to True.
        group (str): the agents' group key. Defaults to ``"agents"``.
        observation_key, action_key, probs_key, advantage_key, reward_key, relevance_key
            (NestedKey): default to ``(group, "observation")``, ``(group, "action")``,
            ``(group, "probs")`` (the policy's probabilities, or expected action, that the loss
            writes), ``(group, "pairwise_advantage")`` (``Â_ij`` ``[*B, M, M, 1]``),
            ``("next", group, "reward")`` and ``(group, "relevance")``.

    Examples:
        >>> loss = PRDLoss(actor, critic, relevance_estimator=ActionTestRelevance(n_agents))
    """

    def __init__(
        self,
        n_agents: int,
        *,
        state_conditioned: bool = True,
        continuous_actions: bool = False,
        smoothing: float = 0.95,
        min_action_variance: float = 0.05,
        alpha: float = 0.05,
        hold: float = 1.0,
        width: float = 0.5,
        agent_fallback: bool = True,
        group: str = "agents",
        observation_key: NestedKey | None = None,
        action_key: NestedKey | None = None,
        probs_key: NestedKey | None = None,
        advantage_key: NestedKey | None = None,
        reward_key: NestedKey | None = None,
        relevance_key: NestedKey | None = None,
    ):
        # the sums of u_ij are [M, M, P]: P is known at the first batch
        super().__init__(n_agents, smoothing=smoothing, min_action_variance=min_action_variance,
                         alpha=alpha, hold=hold, width=width,
                         agent_fallback=agent_fallback, evidence_shape=None)
        self.state_conditioned = bool(state_conditioned)
        self.continuous_actions = bool(continuous_actions)
        self._set_keys(group, observation_key, action_key, probs_key, advantage_key, reward_key,
                       relevance_key)

    def statistic(self) -> torch.Tensor:
        """The standardised chi-square ``z_ij`` ``[M, M]`` of the evidence so far: ``nan``
        before any batch, ``−inf`` for an agent without evidence yet (frozen from its first
        batch, or fewer than ``2k`` effective samples for its ``k`` informative features)."""
        if not self.count.any():
            return torch.full((self.n_agents, self.n_agents), float("nan"))
        mean, var, effective = self._moments()
        n_eff = effective.view(-1, 1, 1)
        # a feature that never varies (a constant observation) carries no evidence: not in k
        informative = var > 1e-8 * var.amax(-1, keepdim=True).clamp_min(1e-30)
        k = informative.sum(-1).double()
        chi2 = torch.where(informative, n_eff * mean**2 / var.clamp_min(1e-30), 0.0).sum(-1)
        # Wilson-Hilferty: (χ²/k)^(1/3) is near normal, which a plain (χ² − k)/√(2k) is not
        # in the tail a Bonferroni level reads when k is small
        k = k.clamp_min(1)
        z = ((chi2.double() / k) ** (1 / 3) - (1 - 2 / (9 * k))) / (2 / (9 * k)) ** 0.5
        enough = (effective.view(-1, 1) >= 2 * k) & (self.count.view(-1, 1) > 0)
        return torch.where(enough & informative.any(-1), z, float("-inf")).float()

    @torch.no_grad()
    def update(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        probs: torch.Tensor,
        advantage: torch.Tensor,
        reward: torch.Tensor | None = None,
    ) -> None:
        """Fold one batch into the running sums.

        ``observation`` ``[*B, M, obs]``, ``action`` as the data holds it, ``probs``
        ``[*B, M, A]``, ``advantage`` ``[*B, M, M, 1]``, ``reward`` ``[*B, M, 1]`` (``None``:
        every stream varies). A batch ``[trajectories, T]`` gives one sample per trajectory;
        a flat batch one per frame.
        """
        batch_shape, n_agents = probs.shape[:-2], self.n_agents
        if advantage.shape != batch_shape + (n_agents, n_agents, 1):
            raise ValueError(
                f"{self.in_keys[3]!r} must be the pairwise advantage "
                f"{tuple(batch_shape + (n_agents, n_agents, 1))}, got {tuple(advantage.shape)}"
            )
        onehot = onehot_actions(
            action, probs.shape[-1], batch_shape=probs.shape[:-1], key=self.in_keys[1]
        )
        with torch.autocast(probs.device.type, enabled=False):
            centred = (onehot - probs).float()
            active = self._active(centred)
            if not self.continuous_actions:  # Σ_a c_a = 0: the last choice adds nothing
                centred = centred[..., :-1]
            features = self._features(observation.float(), centred)  # [*B, M, P]
            advantage = advantage[..., 0].float()
            if len(batch_shape) >= 2:  # [samples, frames per sample, ...]: trajectories
                features, advantage = features.flatten(1, -3), advantage.flatten(1, -3)
            else:  # frames
                features, advantage = features.unsqueeze(1), advantage.unsqueeze(1)
            u = torch.einsum("stip,stij->sijp", features, advantage)  # [samples, M, M, P]
        self._note_rewards(reward)
        self._fold(u, active)

    def _features(self, observation: torch.Tensor, centred: torch.Tensor) -> torch.Tensor:
        if not self.state_conditioned:
            return centred
        frames = observation.flatten(0, -3)  # [N, M, obs]
        mean = self._mean(frames)
        std = self._std(frames, mean)
        varies = std > 1e-6 * mean.abs().clamp_min(1.0)  # a constant dim is not a feature
        standardised = torch.where(varies, (observation - mean) / std.clamp_min(1e-12), 0.0)
        basis = torch.cat([torch.ones_like(standardised[..., :1]), standardised], -1)
        return (centred.unsqueeze(-1) * basis.unsqueeze(-2)).flatten(-2)  # c_i ⊗ [1, o_i]
