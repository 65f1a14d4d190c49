"""The pairwise value estimator of PRD: ``Â_ij`` for every (acting agent i, reward agent j).

``Â_ij`` is the GAE of agent j's reward stream against the baseline ``V_ij`` (the critic's value
of j's stream with agent i's action marginalised); the critic's regression target is the
TD(λ') return of the same stream (paper: λ = 0.98 for GAE, λ' = 0.8 for the critic). Both are
computed with TorchRL's vectorised functionals over the ``[*B, T, M, M, 1]`` layout.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives.utils import hold_out_net, register_value_estimator
from torchrl.objectives.value.advantages import ValueEstimatorBase

from torchrl_prd.modules.action_spaces import onehot_actions
from torchrl_prd.objectives.utils import get_checked
from torchrl_prd.objectives.trajectory import (
    bootstrap_action_input,
    continues,
    gae,
    shift_to_next,
    td_lambda_return,
    time_dim_of,
)

__all__ = ["PairwiseGAE"]


@register_value_estimator(
    "pairwise_gae", default_kwargs={"gamma": 0.99, "lmbda": 0.98, "critic_lmbda": 0.8}
)
class PairwiseGAE(ValueEstimatorBase):
    r"""GAE advantages ``Â_ij`` and TD(λ') value targets for a pairwise critic.

    For acting agent i and reward agent j,

    .. math::

        \delta_{ij,t} = r^{(j)}_t + \gamma (1 - \mathrm{term}_t)\, V_{ij}(s_{t+1})
                        - V_{ij}(s_t), \qquad
        \hat A_{ij,t} = \sum_{l \ge 0} (\gamma \lambda)^l\, \delta_{ij,t+l}

    within an episode, and the critic's target is the TD(λ') return of the same stream.
    The critic (e.g. :class:`~torchrl_prd.PRDCritic`) is evaluated at ``s_t`` with the actions
    taken and at ``s_{t+1}`` with the actions taken at ``t+1`` — or, where no action was taken
    (a truncation, the batch's last step), the policy input the loss wrote under ``probs``:
    the probabilities as a soft action, or a continuous policy's expected action. Agent
    j's reward ``("next", group, "reward")[..., j, :]`` is broadcast over rows i. Truncation
    bootstraps from ``V(s_{t+1})``; termination does not.

    A bootstrap value the batch does not hold (a truncation, the batch's edge) is clipped to
    the range of discounted returns whose rewards stay within the batch's,
    ``[min(0, min r_j), max(0, max r_j)] / (1 − γ)`` per stream: the critic never trains on
    those states, and where states drift (an agent that keeps running, social dilemma's
    ``x / 100`` reward) its extrapolated values feed back into its own targets and TD
    diverges (values of 10⁵ after 2 000 episodes, every seed). Clipped, the time limit acts
    as a termination with a bounded final value, and a critic that stays in range is
    untouched.

    Keyword Args:
        gamma (float): discount. Defaults to 0.99.
        lmbda (float): GAE λ of the advantages (1.0 gives Monte-Carlo returns minus ``V_ij``).
            Defaults to 0.98.
        critic_lmbda (float): λ of the critic's TD(λ) target. Defaults to 0.8.
        value_network (TensorDictModule): the pairwise critic.
        team_reward (bool): replace every stream by the sum of all agents' rewards.

    Writes ``advantage`` (``("agents", "pairwise_advantage")``), ``value_target``
    (``("agents", "pairwise_value_target")``) and the critic's outputs into the tensordict.
    :class:`~torchrl_prd.PRDLoss` forwards its own keys (``group``, ``set_keys``) to it.
    """

    @dataclass
    class _AcceptedKeys:
        advantage: NestedKey = ("agents", "pairwise_advantage")
        value_target: NestedKey = ("agents", "pairwise_value_target")
        value: NestedKey = ("agents", "pairwise_value")
        attention_weight: NestedKey = ("agents", "attention_weight")
        reward: NestedKey = ("agents", "reward")
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        action: NestedKey = ("agents", "action")
        probs: NestedKey = ("agents", "probs")
        steps_to_next_obs: NestedKey = "steps_to_next_obs"
        sample_log_prob: NestedKey = ("agents", "action_log_prob")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    value_network: TensorDictModule

    def __init__(
        self,
        *,
        gamma: float,
        lmbda: float,
        critic_lmbda: float,
        value_network: TensorDictModule,
        team_reward: bool = False,
        **kwargs,
    ):
        super().__init__(value_network=value_network, **kwargs)
        for name, x in (("gamma", gamma), ("lmbda", lmbda), ("critic_lmbda", critic_lmbda)):
            if not 0.0 <= float(x) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {x}")
        self.gamma = float(gamma)
        self.lmbda = float(lmbda)
        self.critic_lmbda = float(critic_lmbda)
        self.team_reward = team_reward

    @classmethod
    def for_loss(cls, loss_module, **hyperparams):
        hyperparams.setdefault("team_reward", loss_module.team_reward)
        return super().for_loss(loss_module, **hyperparams)

    def _critic(self, td: TensorDictBase, params: TensorDictBase | None) -> TensorDictBase:
        # preserve_module_state=False: plain (detached) tensors stay plain tensors
        ctx = hold_out_net(self.value_network) if params is None else params.to_module(
            self.value_network, preserve_module_state=False
        )
        with ctx:
            return self.value_network(td)

    def stream_rewards(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``("next", reward)`` as one stream per reward agent j, shaped ``[*B, 1, M, 1]``."""
        reward = get_checked(
            tensordict, ("next", self.tensor_keys.reward), what="per-agent reward [*B, M, 1]"
        )
        if self.team_reward:
            reward = reward.sum(-2, keepdim=True)
        return reward.unsqueeze(-3)  # column j of [..., i, j, 1]

    @torch.no_grad()
    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        params: TensorDictBase | None = None,
        target_params: TensorDictBase | None = None,
        time_dim: int | None = None,
        value: torch.Tensor | None = None,
    ) -> TensorDictBase:
        """Write ``Â_ij`` and the TD(λ') targets into ``tensordict``.

        ``value``: the critic's ``V_ij(s_t)`` if the caller has just computed it (with the
        same parameters); it is otherwise computed here, with the attention weights.
        """
        keys = self.tensor_keys
        time_dim = time_dim_of(tensordict) if time_dim is None else time_dim
        done = get_checked(tensordict, ("next", keys.done), what="done flags [*B, 1]")
        terminated = get_checked(
            tensordict, ("next", keys.terminated), what="terminated flags [*B, 1]"
        )
        if value is None:
            value = self._critic(tensordict, params).get(keys.value)
        reward = self.stream_rewards(tensordict)
        bounds = self.return_bounds(reward)
        if target_params is None:
            next_value = self._next_value(
                tensordict, value.detach(), done, time_dim, params, bounds
            )
        else:  # a target network: every bootstrap value comes from it
            next_value = self._next_value_all(tensordict, done, time_dim, target_params, bounds)

        # [*B, M, M, 1]: TD(λ) returns and GAE of r_j against V_ij for every pair
        reward = reward.expand(value.shape)
        value = value.detach()
        advantage = gae(
            self.gamma, self.lmbda, value, next_value, reward, done, terminated, time_dim=time_dim
        )
        value_target = td_lambda_return(
            self.gamma, self.critic_lmbda, next_value, reward, done, terminated, time_dim=time_dim
        )
        tensordict.set(keys.advantage, advantage)
        tensordict.set(keys.value_target, value_target)
        return tensordict

    @torch.no_grad()
    def value_targets(
        self,
        tensordict: TensorDictBase,
        value: torch.Tensor,
        bootstrap_value: torch.Tensor,
        *,
        time_dim: int | None = None,
    ) -> torch.Tensor:
        """The TD(λ') targets ``[*B, M, M, 1]`` alone, from values the caller computed:
        ``value`` ``V_ij(s_t)`` and ``bootstrap_value`` the critic's values on
        :meth:`bootstrap_inputs` ``[rows, M, M, 1]``. A critic-only step needs no ``Â_ij``,
        and one critic call can serve both (a frame's ``V_ij`` reads only that frame)."""
        keys = self.tensor_keys
        time_dim = time_dim_of(tensordict) if time_dim is None else time_dim
        done = get_checked(tensordict, ("next", keys.done), what="done flags [*B, 1]")
        terminated = get_checked(
            tensordict, ("next", keys.terminated), what="terminated flags [*B, 1]"
        )
        reward = self.stream_rewards(tensordict)
        next_value = _bootstrapped_next_value(
            value, bootstrap_value, done, time_dim, self.return_bounds(reward)
        )
        reward = reward.expand(value.shape)
        return td_lambda_return(
            self.gamma, self.critic_lmbda, next_value, reward, done, terminated, time_dim=time_dim
        )

    def return_bounds(self, reward: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Per stream j, ``[min(0, min r_j), max(0, max r_j)] / (1 − γ)`` ``[M, 1]`` from the
        batch's :meth:`stream_rewards` ``[*B, 1, M, 1]``: where every discounted return lies
        whose rewards stay within the batch's range. ``None`` for γ = 1 (no bound)."""
        if self.gamma >= 1:
            return None
        rewards = reward.detach().reshape(-1, *reward.shape[-2:])  # [N, M, 1]
        scale = 1 / (1 - self.gamma)
        return rewards.amin(0).clamp_max(0) * scale, rewards.amax(0).clamp_min(0) * scale

    def bootstrap_inputs(self, tensordict: TensorDictBase, time_dim: int) -> TensorDictBase:
        """The next states of the rows whose trajectory does not continue in the batch
        (truncations, the batch's edge) ``[rows]``, with the policy's input as the soft action:
        where the targets bootstrap from a critic value the batch does not hold."""
        keys = self.tensor_keys
        done = get_checked(tensordict, ("next", keys.done), what="done flags [*B, 1]")
        boundary_td = tensordict.get("next")[~continues(done, time_dim)]
        next_probs = get_checked(boundary_td, keys.probs, what="next policy probabilities")
        boundary_td.set(keys.action, next_probs)
        return boundary_td

    def _next_value(self, tensordict, value, done, time_dim, params, bounds) -> torch.Tensor:
        """``V_ij(s_{t+1}, a_{t+1}^{-i})``: row t+1's value where the trajectory continues.

        Only the other rows (:meth:`bootstrap_inputs`) need the critic, on the next
        observation with the policy's probabilities as a soft action.
        """
        boundary_td = self.bootstrap_inputs(tensordict, time_dim)
        bootstrap_value = self._critic(boundary_td, params).get(self.tensor_keys.value)
        return _bootstrapped_next_value(value, bootstrap_value, done, time_dim, bounds)

    def _next_value_all(self, tensordict, done, time_dim, params, bounds) -> torch.Tensor:
        keys = self.tensor_keys
        next_td = tensordict.get("next").clone(False)
        probs = get_checked(tensordict, keys.probs, what="policy probabilities [*B, M, A]")
        action = onehot_actions(
            get_checked(tensordict, keys.action, what="actions [*B, M]"),
            probs.shape[-1],
            batch_shape=probs.shape[:-1],
            key=keys.action,
        )
        next_probs = get_checked(next_td, keys.probs, what="next policy probabilities")
        next_td.set(keys.action, bootstrap_action_input(action, next_probs, done, time_dim))
        next_value = self._critic(next_td, params).get(keys.value)
        if bounds is None:
            return next_value
        boundary = (~continues(done, time_dim))[..., None, None, None]  # [*B, T, 1, 1, 1]
        return torch.where(boundary, next_value.clamp(*bounds), next_value)

    def value_estimate(self, tensordict, target_params=None, next_value=None, **kwargs):
        """TD(λ') targets only; see :meth:`forward`."""
        return self.forward(tensordict, params=target_params).get(self.tensor_keys.value_target)


def _bootstrapped_next_value(value, bootstrap_value, done, time_dim, bounds) -> torch.Tensor:
    """``V(s_{t+1})``: row t+1's ``value`` where the trajectory continues, else the critic's
    ``bootstrap_value`` on :meth:`PairwiseGAE.bootstrap_inputs` (in their order), clipped to
    ``bounds`` (:meth:`PairwiseGAE.return_bounds`; ``None``: not clipped)."""
    if bounds is not None:
        bootstrap_value = bootstrap_value.clamp(*bounds)
    next_value = shift_to_next(value, time_dim).clone()
    next_value[~continues(done, time_dim)] = bootstrap_value.to(next_value.dtype)
    return next_value
