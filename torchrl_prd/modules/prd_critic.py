"""The attention critic of PRD-AC (Freed et al. 2022, Sec. IV-A): ``V_ij`` and ``w_ij`` for all pairs.

For every agent ``k`` the critic embeds its local observation ``e_k``, forms a key ``κ_k`` and a
query ``q_k``, and one value per action input: ``u_k^act = f([e_k, onehot(a_k)])`` and
``u_k^pol = f([e_k, π_k])``. Reward agent ``j`` attends over all agents with

    w_kj = normalize_k( q_j · κ_k / sqrt(d) )          (each column j sums to 1)

where ``normalize`` is the paper's softmax or, by default, the sparse 1.5-entmax (``normalizer``;
it gives exact zeros, so the relevant set ``w_ij > ε`` does not hinge on how small ε is), and
(by default keys and queries are layer-normalised, ``qk_norm``, and the queries centred over
agents, ``center_queries``, so that the softmax neither saturates onto one agent for good nor
lets one agent win every column whatever the query), and the value of agent j's reward stream
with agent i's action marginalised is

    h_ij = Σ_k w_kj u_k^act + w_ij (u_i^pol − u_i^act)     V_ij = g(h_ij)

i.e. the attention output of column j with agent i's action replaced by its policy. Everything
j's value knows, including j's own state, reaches it through attention: an agent whose
actions matter to j must be attended to, which is what makes ``w_ij`` a relevance signal. This is
the paper's critic computed in O(M²·d) memory; the research code materialises one attention
output per i, a ``[*, M, M, M, d]`` tensor. ``V_ij`` is independent of ``a_i`` by construction:
row i only sees ``u_i`` through ``u_i^pol``.

Continuous actions (``continuous_actions=True``). The action input is the action vector
itself, ``u_k^act = f([e_k, a_k])``, and agent i's policy enters as its expected action,
``u_i^pol = f([e_i, E_π[a_i]])``: the same relation ``π_i`` has to ``onehot(a_i)``, since
``π_i = E_π[onehot(a_i)]``. f's first layer is linear in the action, so in both cases ``u_i^pol``
is f applied to the expected pre-activation of ``u_i^act``. ``E_π[a_i]`` does not depend on
``a_i``, so ``V_ij`` stays independent of it, and nothing else changes: the same ``[i, j]``
layout, out_keys and O(M²·d) cost. The loss writes ``E_π[a_i]`` under the ``probs`` key (see
:mod:`torchrl_prd.modules.action_spaces` for how it is computed for a ``TanhNormal``).

Attending to nobody (``null_attention=True``, the default). A normaliser over agents must put each column's
mass on some agent, so a stream that no agent influences (a constant reward) still lands in
someone's relevant set. The null slot is a key ``κ_0``, a value ``u_0`` and a logit offset
``b_0``, all learned and belonging to no agent:

    w_kj = normalize over {agents k, null}( q_j · κ_k / sqrt(d);  q_j · κ_0 / sqrt(d) + b_0 )
    h_ij = Σ_k w_kj u_k^act + w_0j u_0 + w_ij (u_i^pol − u_i^act)

``attention_weight`` keeps its ``[*B, M, M]`` agents-only layout, so its columns sum to
``1 − w_0j`` (the share of stream j that no agent's state explains). ``u_0`` carries no action,
so ``V_ij`` stays independent of ``a_i`` and the cost stays O(M²·d).

A live null (``null_floor``, sparse normalisers). Once the null's score leads a column's best
agent by the normaliser's dead zone (2 for 1.5-entmax, 1 for sparsemax), every agent of that
column gets an exact zero weight *and an exact zero gradient*: the column can never reopen,
and when it happens to every column the critic is a constant for good (seen in training,
``docs/results.md``). So the null's score is capped at the best agent's score (detached) plus a
margin below the dead zone, chosen so that against the null alone the best agent keeps weight
``null_floor`` (default 1e-3, far below ε = 0.01: the stream still leaves every relevant set).
The best agent's score then keeps a gradient, and the column can reopen when the critic needs
it. With the softmax every weight is positive and nothing is capped.

Mixed precision. Under ``torch.autocast`` (e.g. ``bfloat16``) the embeddings, keys, queries
and values run in the autocast dtype, while the scores (the null slot's included) are
normalised in float32 and everything after attention, where ``u_i^act`` must cancel from row
i, runs in float32: ``pairwise_value`` and ``attention_weight`` are float32, the cancellation
holds to float32 rounding, and the parameters stay float32.

The defaults (1.5-entmax with a live null slot, layer-normalised keys and queries, centred
queries) are the measured winners of ``docs/results.md``; ``normalizer="softmax",
null_attention=False, qk_norm=False, center_queries=False`` is the paper's critic.
"""
from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.utils.checkpoint import checkpoint

from torchrl_prd.modules.entmax import entmax15, sparsemax
from torchrl_prd.modules.action_spaces import CategoricalActions, ContinuousActions

__all__ = ["PRDCritic", "PRDCriticNet"]


class PRDCriticNet(nn.Module):
    """The plain ``nn.Module`` behind :class:`PRDCritic`: ``(obs, action, probs) -> (V, W)``.

    Args:
        n_agents (int): number of agents M the data must have.
        observation_dim (int): size of each agent's local observation.
        n_actions (int): number of discrete actions A, or with ``continuous_actions`` the
            dimension D of an action vector.

    Keyword Args:
        continuous_actions (bool): actions are real vectors ``[*B, M, D]`` and ``probs`` holds
            the policy's expected action (module docstring). Defaults to ``False``.
        embed_dim (int): width d of embeddings, keys, queries and values. Defaults to 128
            (paper).
        hidden_dim (int, optional): width of an output MLP's hidden layer. Defaults to
            ``None``: a single linear output layer, as in the paper; V_ij is then
            ``A_j + w_ij c_i`` and costs O(M²) rather than O(M²·hidden) per step.
        activation_class (type): activation of every MLP (parameter-free). Defaults to
            ``nn.LeakyReLU``.
        pair_chunk_elements (int): most elements of the per-pair hidden layer built at once.
        null_attention (bool): add the null slot (module docstring): columns of W then sum to
            ``1 − w_0j`` instead of 1. Defaults to ``True``.
        qk_norm (bool): layer-normalise keys and queries before their dot product, which keeps
            the logits at the scale of LayerNorm's learned gain (at most ``sqrt(d)`` at unit
            gain). Without it, at the paper's critic learning rate, the softmax can saturate
            onto one agent for every column (seen on ``factory``). Defaults to ``True``.
        center_queries (bool): use ``q_j − mean_j q_j`` as the queries: the scores lose their
            part ``κ_k · mean_j q_j``, shared by every column j, which lets one agent win
            every column whatever the query (seen on ``social_dilemma``). Defaults to
            ``True``.
        normalizer (str): how a column's scores become weights: the sparse ``"entmax15"``
            (default) or ``"sparsemax"`` (:mod:`torchrl_prd.modules.entmax`), which give exact
            zeros, or ``"softmax"`` (the paper).
        null_floor (float): with the null slot and a sparse normaliser, the weight a column's
            best agent keeps against the null alone (module docstring), in ``[0, 0.5)``;
            ``0`` lets the null take a column outright, which is absorbing. Defaults to 1e-3.
    """

    def __init__(
        self,
        n_agents: int,
        observation_dim: int,
        n_actions: int,
        *,
        continuous_actions: bool = False,
        embed_dim: int = 128,
        hidden_dim: int | None = None,
        activation_class: type[nn.Module] = nn.LeakyReLU,
        pair_chunk_elements: int = 2**20,
        null_attention: bool = True,
        qk_norm: bool = True,
        center_queries: bool = True,
        normalizer: str = "entmax15",
        null_floor: float = 1e-3,
    ):
        super().__init__()
        if n_agents < 1 or observation_dim < 1 or n_actions < 1:
            raise ValueError(
                f"n_agents, observation_dim and n_actions must be positive, got "
                f"{n_agents}, {observation_dim}, {n_actions}"
            )
        if not 0 <= null_floor < 0.5:
            raise ValueError(f"null_floor must be in [0, 0.5), got {null_floor}")
        self.n_agents = n_agents
        self.observation_dim = observation_dim
        self.n_actions = n_actions
        # the one place the action space is chosen: how actions and π become critic inputs
        self.action_space = ContinuousActions() if continuous_actions else CategoricalActions()
        # how error messages name the inputs; PRDCritic puts its tensordict keys here
        self.input_names = ("observation", "action", "probs")
        self.embed_dim = embed_dim
        self.pair_chunk_elements = pair_chunk_elements
        self.state_embed = nn.Sequential(nn.Linear(observation_dim, embed_dim), activation_class())
        self.key = nn.Linear(embed_dim, embed_dim, bias=False)
        self.query = nn.Linear(embed_dim, embed_dim, bias=False)
        # normalised keys and queries keep the logits at a learned scale (<= sqrt(d) at unit gain)
        self.key_norm = nn.LayerNorm(embed_dim) if qk_norm else nn.Identity()
        self.query_norm = nn.LayerNorm(embed_dim) if qk_norm else nn.Identity()
        self.center_queries = center_queries
        self.normalizer = normalizer
        self._normalize = _normalizer(normalizer)
        self.null_floor = null_floor
        # how far the null's score may lead the best agent's (None: no cap)
        self._null_margin = _null_margin(normalizer, null_floor) if null_attention else None
        # f([e_k, a_k]) = act(W_e e_k + W_a a_k + b): the state part is shared by u^act, u^pol
        self.value_state = nn.Linear(embed_dim, embed_dim)
        self.value_action = nn.Linear(n_actions, embed_dim, bias=False)
        self.value_activation = activation_class()
        if null_attention:
            # a slot in every column's softmax that is no agent: a learned key, value and
            # offset; its weight is the part of stream j that no agent's state explains
            self.null_key = nn.Parameter(torch.zeros(embed_dim))
            self.null_value = nn.Parameter(torch.zeros(embed_dim))
            self.null_logit = nn.Parameter(torch.zeros(()))
        else:
            self.null_key = self.null_value = self.null_logit = None
        if hidden_dim is None:
            self.head = nn.Linear(embed_dim, 1)
        else:
            self.head = nn.Sequential(
                nn.Linear(embed_dim, hidden_dim), activation_class(), nn.Linear(hidden_dim, 1)
            )

    @property
    def continuous_actions(self) -> bool:
        return self.action_space.continuous

    def embed(self, observation: torch.Tensor) -> torch.Tensor:
        """``e_k`` ``[*B, M, d]``: :attr:`state_embed` of each agent's observation."""
        linear, activation = self.state_embed
        return activation(_narrow_linear(observation, linear))

    def attention(self, embedding: torch.Tensor) -> torch.Tensor:
        """``W[..., k, j] = w_kj``: softmax over k (dim -2) of ``q_j · κ_k / sqrt(d)``."""
        return self._attention(embedding)[0]

    def _attention(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Agents' weights ``[*B, M(k), M(j)]`` and the null slot's ``[*B, 1, M(j)]`` (or None),
        float32 whatever the embedding's dtype."""
        query = self.query_norm(self.query(embedding))
        scores = self.key_norm(self.key(embedding)) @ query.transpose(-1, -2)  # [*B, M(k), M(j)]
        if self.null_key is not None:  # one more row: κ_0 · q_j
            scores = torch.cat([scores, (query @ self.null_key).unsqueeze(-2)], -2)
        scores = scores.float()  # normalised in float32, also from bfloat16 under autocast
        # the 1/sqrt(d) scale, the centring and b_0 act on the [*B, M(+1), M] scores, not on
        # d-wide queries, in one pass: κ_k · (q_j − mean_j' q_j') = s_kj − mean_j' s_kj'
        scale = 1.0 / math.sqrt(self.embed_dim)
        offset = scores.new_zeros(scores.shape[-2], 1)  # per row k
        if self.null_key is not None:  # b_0 on the null row
            offset = torch.cat([offset[:-1], self.null_logit.reshape(1, 1)])
        if self.center_queries:  # drop κ_k · mean_j q_j: a preference every column shares
            offset = offset - scale * scores.mean(-1, keepdim=True)
        scores = torch.add(offset, scores, alpha=scale)
        if self._null_margin is not None:  # a live null: the best agent stays in the support
            best = scores[..., :-1, :].detach().amax(-2, keepdim=True)
            null = torch.minimum(scores[..., -1:, :], best + self._null_margin)
            scores = torch.cat([scores[..., :-1, :], null], -2)
        weight = self._normalize(scores, dim=-2)
        if self.null_key is None:
            return weight, None
        return weight[..., :-1, :], weight[..., -1:, :]

    def attention_values(self, state_value: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``u_k = f([e_k, a_k])`` from ``value_state(e_k)`` and a (one-hot or soft) action."""
        return self.value_activation(state_value + _narrow_linear(action, self.value_action))

    def _pair_values(self, per_column, per_agent, weight, activation, last) -> torch.Tensor:
        """``V_ij = last(act(per_column_j + w_ij · per_agent_i)))`` ``[*B, M, M, 1]``, in chunks.

        The ``[rows, M, M, H]`` hidden layer is the only per-pair tensor. It is built for at
        most ``pair_chunk_elements`` elements at a time and, when gradients are on,
        checkpointed (recomputed in backward), so memory stays bounded for large batches.
        """
        batch_shape, M, H = per_column.shape[:-2], per_column.shape[-2], per_column.shape[-1]
        rows = max(1, self.pair_chunk_elements // (M * M * H))
        chunks = zip(
            per_column.reshape(-1, M, H).split(rows),
            per_agent.reshape(-1, M, H).split(rows),
            weight.reshape(-1, M, M).split(rows),
        )
        if isinstance(activation, (nn.LeakyReLU, nn.ReLU)):
            slope = getattr(activation, "negative_slope", 0.0)
            out = [_LeakyPairHead.apply(*chunk, last.weight, last.bias, slope) for chunk in chunks]
        elif torch.is_grad_enabled():
            # weights are passed explicitly: a recomputation must not depend on module state
            args = (activation, last.weight, last.bias)
            out = [checkpoint(_pair_head, *chunk, *args, use_reentrant=False) for chunk in chunks]
        else:
            out = [_pair_head(*chunk, activation, last.weight, last.bias) for chunk in chunks]
        return torch.cat(out).reshape(*batch_shape, M, M, 1)

    def forward(
        self, observation: torch.Tensor, action: torch.Tensor, probs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        obs_name, action_name, probs_name = self.input_names
        batch_shape = observation.shape[:-1]
        if observation.ndim < 2 or observation.shape[-2:] != (
            self.n_agents,
            self.observation_dim,
        ):
            raise ValueError(
                f"{obs_name!r} must have shape [*B, n_agents={self.n_agents}, "
                f"observation_dim={self.observation_dim}], got {tuple(observation.shape)}"
            )
        action = self.action_space.critic_input(
            action, self.n_actions, batch_shape=batch_shape, key=action_name
        )
        if probs.shape != action.shape:
            raise ValueError(
                f"{probs_name!r} must have shape {tuple(action.shape)} "
                f"({self.action_space.policy_input_name} per agent), got {tuple(probs.shape)}"
            )
        embedding = self.embed(observation)  # [*B, M, d]
        weight, null_weight = self._attention(embedding)  # [*B, M(k), M(j)], [*B, 1, M(j)]
        state_value = self.value_state(embedding)
        u_act = self.attention_values(state_value, action)  # [*B, M, d]
        u_pol = self.attention_values(state_value, probs.to(embedding.dtype))
        if isinstance(self.head, nn.Linear):
            return self._linear_head_values(u_act, u_pol, weight, null_weight), weight
        # under autocast u is bfloat16; the rest runs in float32, where the a_i terms of
        # column_j and of the correction cancel to float32 rounding
        u_act, u_pol = u_act.float(), u_pol.float()
        with _no_autocast(u_act):
            column = weight.transpose(-1, -2) @ u_act  # [*B, M(j), d]: Σ_k w_kj u_k^act
            if null_weight is not None:  # + w_0j u_0: no action of anyone's in it
                column = column + null_weight.transpose(-1, -2) * self.null_value
            # g's first layer is linear, so apply it before expanding to pairs:
            # W h_ij + b = (W column_j + b) + w_ij · W (u_i^pol − u_i^act)
            first, activation, last = self.head
            per_column = first(column)  # [*B, M(j), H]
            per_agent = (u_pol - u_act) @ first.weight.T  # [*B, M(i), H]
            value = self._pair_values(per_column, per_agent, weight, activation, last)
        return value, weight

    def _linear_head_values(self, u_act, u_pol, weight, null_weight) -> torch.Tensor:
        """``V_ij`` ``[*B, M, M, 1]`` for the linear head ``g(h) = W_h h + b``.

        g is linear, so it is applied to every value before attention mixes them:

            V_ij = Σ_k w_kj s_k + w_0j s_0 + b  +  w_ij (σ_i − s_i),
            s_k = W_h u_k^act,   σ_i = W_h u_i^pol,   s_0 = W_h u_0

        a ``[*B, M, M] @ [*B, M]`` product: no d-wide attention output (``Σ_k w_kj u_k^act``,
        ``[*B, M, d]``) is built, in forward or backward. The projections follow autocast; the
        rest runs in float32, so that ``s_i`` cancels from ``V_ij`` to float32 rounding.
        """
        head = self.head.weight.squeeze(0)  # W_h [d]
        own = (u_act @ head).float()  # s_k [*B, M]
        swap = (u_pol @ head).float() - own  # σ_i − s_i: agent i's action replaced by π_i
        with _no_autocast(own):
            column = (own.unsqueeze(-2) @ weight).squeeze(-2)  # Σ_k s_k w_kj [*B, M(j)]
            if null_weight is not None:  # + w_0j s_0: no action of anyone's in it
                column = column + null_weight.squeeze(-2) * (self.null_value @ head)
            column = column + self.head.bias
            value = torch.addcmul(column.unsqueeze(-2), weight, swap.unsqueeze(-1))  # [*B, M, M]
        return value.unsqueeze(-1)


NORMALIZERS = ("softmax", "entmax15", "sparsemax")


def _no_autocast(tensor: torch.Tensor):
    """Autocast off on ``tensor``'s device: float32 inputs give float32 results inside."""
    return torch.autocast(tensor.device.type, enabled=False)


def _normalizer(name: str):
    """The column normaliser called ``name``: ``f(scores, dim) -> weights`` summing to 1.

    The sparse ones are :mod:`torchrl_prd.modules.entmax`'s sort-free versions, equal to the
    ``entmax`` package's to float rounding and several times faster on CPU.
    """
    if name not in NORMALIZERS:
        raise ValueError(f"normalizer must be one of {NORMALIZERS}, got {name!r}")
    return {"softmax": torch.softmax, "entmax15": entmax15, "sparsemax": sparsemax}[name]


def _null_margin(normalizer: str, floor: float) -> float | None:
    """The lead over the best agent's score at which the null leaves that agent ``floor``.

    For two scores a gap ``m`` apart, 1.5-entmax ``[x/2 − τ]²`` gives the lower one
    ``floor`` at ``m = 2(√(1 − floor) − √floor)`` and sparsemax ``[x − τ]`` at
    ``m = 1 − 2 floor``; beyond those gaps (2 and 1 at ``floor = 0``) it gets an exact zero.
    The softmax has no such gap (``None``), nor does a zero floor (the uncapped null).
    """
    if normalizer == "softmax" or floor == 0:
        return None
    if normalizer == "entmax15":
        return 2 * (math.sqrt(1 - floor) - math.sqrt(floor))
    return 1 - 2 * floor  # sparsemax


def _narrow_linear(x: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    """``layer(x)``, with the weight's gradient formed as ``(xᵀ g)ᵀ`` rather than ``gᵀ x``.

    For an input a few features wide (observations, one-hot actions) over many rows, CPU BLAS
    runs ``gᵀ x`` several times slower (``[128, 48 000] @ [48 000, 5]``: 23 ms against 7 ms,
    2 cores), and the two are equal from about 32 features on. Under autocast it is
    ``layer(x)`` as it is.
    """
    if torch.is_autocast_enabled(x.device.type):
        return layer(x)
    return _NarrowLinear.apply(x, layer.weight, layer.bias)


class _NarrowLinear(torch.autograd.Function):
    """``F.linear`` whose weight gradient is ``(xᵀ g)ᵀ`` (see :func:`_narrow_linear`)."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return nn.functional.linear(x, weight, bias)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        rows = grad.reshape(-1, grad.shape[-1])
        grad_x = grad @ weight if ctx.needs_input_grad[0] else None
        grad_weight = (
            (x.reshape(-1, x.shape[-1]).T @ rows).T if ctx.needs_input_grad[1] else None
        )
        grad_bias = rows.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias


def _pair_head(per_column, per_agent, weight, activation, last_weight, last_bias):
    hidden = torch.addcmul(per_column.unsqueeze(-3), weight.unsqueeze(-1), per_agent.unsqueeze(-2))
    return nn.functional.linear(activation(hidden), last_weight, last_bias)


class _LeakyPairHead(torch.autograd.Function):
    """:func:`_pair_head` for (leaky) ReLU with a hand-written backward.

    It saves only the ``[R, M, H]`` inputs and rebuilds the ``[R, M, M, H]`` hidden layer in
    backward, whose reductions over i, j and H run as batched matrix products instead of
    autograd's broadcast-multiply temporaries.
    """

    @staticmethod
    def forward(ctx, per_column, per_agent, weight, last_weight, last_bias, slope):
        hidden = torch.addcmul(
            per_column.unsqueeze(-3), weight.unsqueeze(-1), per_agent.unsqueeze(-2)
        )
        ctx.save_for_backward(per_column, per_agent, weight, last_weight)
        ctx.slope = slope
        return nn.functional.linear(nn.functional.leaky_relu_(hidden, slope), last_weight, last_bias)

    @staticmethod
    def backward(ctx, grad_value):
        per_column, per_agent, weight, last_weight = ctx.saved_tensors
        hidden = torch.addcmul(
            per_column.unsqueeze(-3), weight.unsqueeze(-1), per_agent.unsqueeze(-2)
        )
        activated = nn.functional.leaky_relu_(hidden, ctx.slope)  # [R, M, M, H]
        H = activated.shape[-1]
        grad_last_weight = grad_value.reshape(1, -1) @ activated.reshape(-1, H)  # [1, H]
        grad_last_bias = grad_value.sum().reshape(1)
        # d act / d hidden from the activation's sign (valid for slope >= 0)
        grad_hidden = torch.ops.aten.leaky_relu_backward(
            grad_value * last_weight.reshape(H), activated, ctx.slope, True
        )
        del activated, hidden
        grad_column = grad_hidden.sum(-3)  # Σ_i
        grad_agent = torch.einsum("rij,rijh->rih", weight, grad_hidden)  # Σ_j w_ij g_ij
        grad_weight = torch.einsum("rijh,rih->rij", grad_hidden, per_agent)  # Σ_h
        return grad_column, grad_agent, grad_weight, grad_last_weight, grad_last_bias, None


class PRDCritic(TensorDictModule):
    """PRD's attention critic as a :class:`~tensordict.nn.TensorDictModule`.

    Reads, for group ``group`` (default ``"agents"``):

    - ``(group, "observation")`` ``[*B, M, obs]``;
    - ``(group, "action")`` ``[*B, M]`` categorical ints, or ``[*B, M, A]`` one-hot / soft
      actions (a distribution stands in for an action not taken, e.g. at a bootstrap step);
      with ``continuous_actions``, float action vectors ``[*B, M, D]``;
    - ``(group, "probs")`` ``[*B, M, A]``: the policy's probabilities, or with
      ``continuous_actions`` its expected actions ``E_π[a]`` ``[*B, M, D]``.
      :class:`~torchrl_prd.PRDLoss` writes them (detached) before calling the critic.

    Writes ``(group, "pairwise_value")`` ``[*B, M, M, 1]`` with ``[..., i, j, 0] = V_ij`` (the
    value of agent j's reward stream given every action but agent i's) and
    ``(group, "attention_weight")`` ``[*B, M, M]`` with ``[..., i, j] = w_ij`` (the weight agent
    j's value places on agent i; each column sums to 1, or to ``1 − w_0j`` with the null slot).

    Args:
        n_agents (int): number of agents M.
        observation_dim (int): size of each agent's local observation.
        n_actions (int): number of discrete actions A, or with ``continuous_actions`` the
            dimension D of an action vector.

    Keyword Args:
        group (str): the agent group key. Defaults to ``"agents"``.
        **net_kwargs: the options of :class:`PRDCriticNet` (``continuous_actions``,
            ``embed_dim``, ``hidden_dim``, ``null_attention``, ``qk_norm``,
            ``center_queries``, ``normalizer``, ``null_floor``, ...). Their defaults are the
            measured recipe (``docs/results.md``): a linear head, a null slot, layer-normalised
            keys and queries, centred queries and 1.5-entmax; :meth:`paper` gives the paper's
            softmax critic.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = PRDCritic(n_agents=3, observation_dim=6, n_actions=5)
        >>> td = TensorDict({"agents": TensorDict({
        ...     "observation": torch.randn(10, 3, 6),
        ...     "action": torch.randint(5, (10, 3)),
        ...     "probs": torch.full((10, 3, 5), 0.2)}, [10, 3])}, [10])
        >>> critic(td)["agents", "pairwise_value"].shape
        torch.Size([10, 3, 3, 1])

        Continuous actions (e.g. a ``TanhNormal`` policy over forces in ``[-1, 1]²``):

        >>> critic = PRDCritic(n_agents=3, observation_dim=6, n_actions=2, continuous_actions=True)
        >>> td["agents", "action"] = torch.rand(10, 3, 2) * 2 - 1
        >>> td["agents", "probs"] = torch.zeros(10, 3, 2)  # E_π[a], written by PRDLoss
        >>> critic(td)["agents", "pairwise_value"].shape
        torch.Size([10, 3, 3, 1])
    """

    def __init__(
        self,
        n_agents: int,
        observation_dim: int,
        n_actions: int,
        *,
        group: str = "agents",
        **net_kwargs,
    ):
        net = PRDCriticNet(n_agents, observation_dim, n_actions, **net_kwargs)
        super().__init__(
            net,
            in_keys=[(group, "observation"), (group, "action"), (group, "probs")],
            out_keys=[(group, "pairwise_value"), (group, "attention_weight")],
        )
        net.input_names = tuple(self.in_keys)
        self.group = group

    @classmethod
    def paper(cls, n_agents: int, observation_dim: int, n_actions: int, **kwargs) -> PRDCritic:
        """The paper's critic: a softmax over the agents (no null slot, no key/query
        normalisation or centring) and a linear head; ``kwargs`` override any option."""
        paper = dict(
            null_attention=False, qk_norm=False, center_queries=False, normalizer="softmax"
        )
        return cls(n_agents, observation_dim, n_actions, **{**paper, **kwargs})

    def attention_weight(self, tensordict) -> torch.Tensor:
        """``w_ij`` ``[*B, M, M]`` from the observations alone (no values computed)."""
        observation = tensordict.get(self.in_keys[0])
        return self.module.attention(self.module.embed(observation))

    @property
    def n_agents(self) -> int:
        return self.module.n_agents

    @property
    def n_actions(self) -> int:
        return self.module.n_actions

    @property
    def continuous_actions(self) -> bool:
        return self.module.continuous_actions
