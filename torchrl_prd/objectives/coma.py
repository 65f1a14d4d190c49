r"""COMA and COMA-indiv as TorchRL losses (Foerster et al., AAAI 2018; Freed et al., RA-L 2022).

COMA's policy gradient weights :math:`\nabla \log \pi_i(a_i)` by the counterfactual advantage

.. math::

    A_i = Q(s, a) - \sum_b \pi_i(b)\, Q(s, (a^{-i}, b)),

the value of the joint action minus its expectation over agent i's own action, everybody
else's action held fixed; COMA-indiv sums it over one Q per reward stream j. The maths and the
critics' TD(λ) targets (from a **target** critic) live in
:mod:`~torchrl_prd.objectives.coma_td_lambda`.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch, ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import (
    _GAMMA_LMBDA_DEPREC_ERROR,
    _maybe_add_or_extend_key,
    dispatch_value_estimator,
    distance_loss,
)

from torchrl_prd.objectives.coma_td_lambda import (
    check_action_value,
    COMA_TD_LAMBDA,
    COMATDLambdaEstimator,
    counterfactual_advantage,
    expected_action_value,
)
from torchrl_prd.objectives.utils import (
    explained_variance,
    get_checked,
    group_keys,
    onehot_actions,
)

__all__ = [
    "COMALoss",
    "COMAIndivLoss",
    "COMATDLambdaEstimator",
    "expected_action_value",
    "counterfactual_advantage",
]


class _CounterfactualLoss(LossModule):
    """Everything COMA and COMA-indiv share; subclasses only set ``_individual``."""

    @dataclass
    class _AcceptedKeys:
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using
        ``.set_keys(key_name=key_value)`` and their default values. A ``group=`` other than
        ``"agents"`` replaces the leading ``"agents"`` of every default.

        Attributes:
            advantage (NestedKey): the advantage ``[*B, M, 1]``, used if present in the input,
                else computed from the current critic and policy.
                Defaults to ``("agents", "advantage")``.
            value_target (NestedKey): the critic's TD(λ) targets, used if present, else
                computed with the target critic. Defaults to ``("agents", "value_target")``.
            action_value (NestedKey): the critic's output ``[*B, M, A]`` / ``[*B, M, M, A]``.
                Defaults to ``("agents", "action_value")``.
            action (NestedKey): the taken actions ``[*B, M]`` (int) or one-hot ``[*B, M, A]``;
                also the critic's action input. Defaults to the actor's sample key,
                ``("agents", "action")``.
            probs (NestedKey): where the loss writes the policy's probabilities (detached) for
                the critic and the estimator. Defaults to ``("agents", "probs")``.
            reward (NestedKey): read under ``"next"``; per agent ``[*B, M, 1]``, or for
                :class:`COMALoss` also a root team reward ``[*B, 1]`` (e.g. ``"reward"``).
                Defaults to ``("agents", "reward")``.
            done (NestedKey): root done flag, read under ``"next"``. Defaults to ``"done"``.
            terminated (NestedKey): root terminated flag, read under ``"next"``.
                Defaults to ``"terminated"``.
        """

        advantage: NestedKey = ("agents", "advantage")
        value_target: NestedKey = ("agents", "value_target")
        action_value: NestedKey = ("agents", "action_value")
        action: NestedKey = ("agents", "action")
        probs: NestedKey = ("agents", "probs")
        reward: NestedKey = ("agents", "reward")
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = COMA_TD_LAMBDA
    SUPPORTED_VALUE_ESTIMATORS = (COMA_TD_LAMBDA,)
    _schedulable_buffers = frozenset({"entropy_coeff", "critic_coeff"})
    _individual: bool = False

    actor_network: ProbabilisticTensorDictSequential
    critic_network: TensorDictModule
    actor_network_params: TensorDictParams
    critic_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        critic_network: TensorDictModule,
        *,
        entropy_coeff: float = 1e-3,
        critic_coeff: float = 1.0,
        loss_critic_type: str = "l2",
        group: str = "agents",
        reduction: str | None = None,
        **kwargs,
    ) -> None:
        if "gamma" in kwargs or "lmbda" in kwargs:
            raise TypeError(_GAMMA_LMBDA_DEPREC_ERROR.replace("ValueEstimators.<value_fun>",
                                                              f'"{COMA_TD_LAMBDA}"'))
        for old in ("entropy_coef", "critic_coef"):
            if old in kwargs:
                raise TypeError(f"{old!r} is not accepted; use {old + 'f'!r} instead.")
        if kwargs:
            raise TypeError(f"{type(self).__name__} got unexpected arguments {sorted(kwargs)}")
        if loss_critic_type not in ("l2", "l1", "smooth_l1"):
            raise ValueError(
                f"loss_critic_type must be 'l2', 'l1' or 'smooth_l1', got {loss_critic_type!r}"
            )
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network")
        # The TD(λ) bootstrap uses a frozen copy, moved only by SoftUpdate / HardUpdate.
        self.convert_to_functional(critic_network, "critic_network", create_target_params=True)
        self.register_coeff_buffer("entropy_coeff", entropy_coeff)
        self.register_coeff_buffer("critic_coeff", critic_coeff)
        self.loss_critic_type = loss_critic_type
        self.reduction = reduction if reduction is not None else "mean"
        self._in_keys = None
        self._group = group
        if group != "agents":
            self.set_keys(**group_keys(self.default_keys, group))
        # Like PPO: take the action key from the actor (e.g. ("agents", "action")).
        sample_keys = getattr(self.actor_network, "dist_sample_keys", None)
        if sample_keys:
            self.set_keys(action=sample_keys[0])

    # -- keys ---------------------------------------------------------------------------------
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if getattr(self, "_value_estimator", None) is not None:
            self._value_estimator.set_keys(**self._estimator_keys())
        self._set_in_keys()

    def _estimator_keys(self) -> dict:
        keys = self.tensor_keys
        return {
            "advantage": keys.advantage,
            "value_target": keys.value_target,
            "value": keys.action_value,
            "action": keys.action,
            "probs": keys.probs,
            "reward": keys.reward,
            "done": keys.done,
            "terminated": keys.terminated,
        }

    def _set_in_keys(self) -> None:
        keys = []
        _maybe_add_or_extend_key(keys, self.actor_network.in_keys)
        _maybe_add_or_extend_key(keys, self.actor_network.in_keys, "next")
        critic_in = [k for k in self.critic_network.in_keys if k != self.tensor_keys.action]
        _maybe_add_or_extend_key(keys, critic_in)
        _maybe_add_or_extend_key(keys, critic_in, "next")
        _maybe_add_or_extend_key(keys, self.tensor_keys.action)
        for key in (self.tensor_keys.reward, self.tensor_keys.done, self.tensor_keys.terminated):
            _maybe_add_or_extend_key(keys, key, "next")
        self._in_keys = list(dict.fromkeys(unravel_key(k) for k in keys))

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    def out_keys(self):
        return [
            "loss_objective",
            "loss_critic",
            "loss_entropy",
            "entropy",
            "advantage_abs_mean",
            "explained_variance",
        ]

    @out_keys.setter
    def out_keys(self, values):
        pass

    # -- value estimator ------------------------------------------------------------------------
    def make_value_estimator(self, value_type=None, **hyperparams):
        """Builds the critic's target estimator; ``gamma`` and ``lmbda`` are set here.

        Examples:
            >>> loss.make_value_estimator(gamma=0.95, lmbda=0.9)  # "coma_td_lambda"
        """
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys=self._estimator_keys(),
            **hp,
        )
        return self

    # -- forward ---------------------------------------------------------------------------------
    def _policy(self, tensordict: TensorDictBase):
        """The current policy's distribution at ``s_t`` (with grads) and ``π(s_{t+1})`` (detached).

        Both probabilities are written, detached, under ``probs`` so that the critic and the
        estimator read them as ordinary tensordict entries.
        """
        next_td = get_checked(tensordict, "next", what="the next step")
        for key in self.actor_network.in_keys:  # a readable error before the actor's own
            get_checked(tensordict, key, what="an actor input")
            get_checked(next_td, key, what="an actor input, at the next step (under 'next')")
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            dist = self.actor_network.get_dist(tensordict)
            with torch.no_grad():
                next_probs = self.actor_network.get_dist(next_td).probs
        probs = dist.probs
        if probs.shape[:-2] != tensordict.batch_size:
            raise ValueError(
                f"the actor's probabilities must be [*B, M, A] with *B = "
                f"{tuple(tensordict.batch_size)}, got {tuple(probs.shape)}"
            )
        tensordict.set(self.tensor_keys.probs, probs.detach())
        next_td.set(self.tensor_keys.probs, next_probs)
        return dist

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Actor, critic and entropy losses of COMA (see the class docstring)."""
        tensordict = tensordict.clone(False)  # never mutate the caller's data
        keys = self.tensor_keys
        individual = self._individual
        dist = self._policy(tensordict)
        probs = tensordict.get(keys.probs)
        n_agents, n_actions = probs.shape[-2:]
        action = onehot_actions(
            get_checked(tensordict, keys.action, what="the taken actions [*B, M]"),
            n_actions,
            batch_shape=probs.shape[:-1],
            key=keys.action,
        ).to(probs.dtype)

        with self.critic_network_params.to_module(
            self.critic_network, preserve_module_state=False
        ):
            self.critic_network(tensordict)
        q = check_action_value(
            get_checked(tensordict, keys.action_value, what="the critic's output"),
            tensordict.batch_size, n_agents, n_actions, individual=individual,
            key=keys.action_value,
        )

        advantage = tensordict.get(keys.advantage, None)
        if advantage is None:
            # Detached: the actor's gradient must not flow into the critic.
            advantage = counterfactual_advantage(q.detach(), probs, action, individual=individual)
        elif advantage.shape != probs.shape[:-1] + (1,):
            raise ValueError(
                f"{keys.advantage!r} must be [*B, M, 1] = {tuple(probs.shape[:-1] + (1,))}, "
                f"got {tuple(advantage.shape)}"
            )
        advantage = advantage.detach()

        target = tensordict.get(keys.value_target, None)
        if target is None:
            with torch.no_grad():
                target = self.value_estimator.value_estimate(
                    tensordict, target_params=self.target_critic_network_params
                )
        q_taken = expected_action_value(q, action, individual=individual)
        if target.shape != q_taken.shape:
            raise ValueError(
                f"{keys.value_target!r} must have shape {tuple(q_taken.shape)}, "
                f"got {tuple(target.shape)}"
            )
        target = target.detach()

        log_prob = dist.log_prob(action.argmax(-1))  # [*B, M]
        entropy = dist.entropy()  # [*B, M]
        loss_objective = -(advantage.squeeze(-1) * log_prob)
        loss_critic = self.critic_coeff * distance_loss(q_taken, target, self.loss_critic_type)
        td_out = TensorDict(
            {
                "loss_objective": self._reduce_loss(loss_objective, tensordict),
                "loss_critic": self._reduce_loss(loss_critic, tensordict),
                "loss_entropy": -self.entropy_coeff * self._reduce_loss(entropy, tensordict),
                "entropy": entropy.detach().mean(),
                "advantage_abs_mean": advantage.abs().mean(),
                "explained_variance": explained_variance(q_taken, target),
            },
            batch_size=[],
        )
        self._clear_weakrefs(
            tensordict, td_out, "actor_network_params", "critic_network_params",
            "target_critic_network_params",
        )
        return td_out


class COMALoss(_CounterfactualLoss):
    """COMA: counterfactual multi-agent policy gradients (Foerster et al., AAAI 2018).

    Agent ``i``'s advantage (paper eq. 8) compares the joint action's value with its expectation
    over agent ``i``'s own action, the others' held fixed:

        A_i = Q(s, a) − Σ_b π_i(b) Q(s, (a^{-i}, b)),

    from the current critic and the current policy's probabilities (``get_dist(td).probs``; the
    loss never samples), detached. The actor minimises ``−A_i log π_i(a_i)``; the critic
    regresses ``Q(s, a)`` (every row ``i``) on TD(λ) targets of the **team reward** — the sum of
    ``("next", group, "reward")`` over agents, or a root reward set with
    ``loss.set_keys(reward="reward")`` — bootstrapped from a target critic (see
    :class:`COMATDLambdaEstimator`; update it with :class:`~torchrl.objectives.SoftUpdate` or
    :class:`~torchrl.objectives.HardUpdate`).

    Args:
        actor_network (ProbabilisticTensorDictSequential): a ``ProbabilisticActor`` with a
            ``Categorical`` over ``(group, "logits")`` writing ``(group, "action")``.
        critic_network (TensorDictModule): writes ``(group, "action_value")`` ``[*B, M, A]``,
            ``[..., i, b] = Q(s, (a^{-i}, b))``, e.g. :class:`~torchrl_prd.modules.COMACritic`.
            It reads the actions under the loss's ``action`` key (float one-hot or soft actions
            at the bootstrap step).

    Keyword Args:
        entropy_coeff (float, optional): entropy bonus weight. Defaults to ``1e-3``.
        critic_coeff (float, optional): critic loss weight. Defaults to ``1.0``.
        loss_critic_type (str, optional): ``"l2"``, ``"l1"`` or ``"smooth_l1"``.
            Defaults to ``"l2"`` (COMA's MSE).
        group (str, optional): the agents' group key. Defaults to ``"agents"``.
        reduction (str, optional): ``"mean"``, ``"sum"`` or ``"none"``. Defaults to ``"mean"``.

    The discount and λ are set with ``loss.make_value_estimator(gamma=..., lmbda=...)``
    (defaults 0.99 and 0.8); ``gamma=`` in the constructor raises ``TypeError``.

    Outputs: ``loss_objective``, ``loss_critic``, ``loss_entropy`` and the diagnostics
    ``entropy``, ``advantage_abs_mean`` (mean ``|A|``) and ``explained_variance`` (of ``Q(s, a)``
    against its targets), all scalars.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_prd.modules.coma_critic import COMACritic
        >>> M, A, O, T = 3, 4, 5, 10
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(torch.nn.Linear(O, A), [("agents", "observation")],
        ...                      [("agents", "logits")]),
        ...     in_keys=[("agents", "logits")], out_keys=[("agents", "action")],
        ...     distribution_class=torch.distributions.Categorical, return_log_prob=True)
        >>> critic = COMACritic(n_agents=M, n_actions=A, observation_dim=O)
        >>> loss = COMALoss(actor, critic)
        >>> loss.make_value_estimator(gamma=0.99, lmbda=0.8)
        >>> updater = SoftUpdate(loss, tau=0.01)
        >>> agents = lambda: TensorDict({"observation": torch.randn(T, M, O)}, [T, M])
        >>> data = TensorDict({"agents": agents(), "next": {"agents": agents()}}, [T])
        >>> data["agents", "action"] = torch.randint(A, (T, M))
        >>> data["next", "agents", "reward"] = torch.randn(T, M, 1)
        >>> data["next", "done"] = torch.zeros(T, 1, dtype=torch.bool)
        >>> data["next", "terminated"] = torch.zeros(T, 1, dtype=torch.bool)
        >>> out = loss(data)
        >>> (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
        >>> updater.step()
    """

    _individual = False


class COMAIndivLoss(_CounterfactualLoss):
    """COMA-indiv: COMA with one Q per reward stream (Freed et al., RA-L 2022, §V-C).

    The critic outputs ``Q_j(s, (a^{-i}, b))`` ``[*B, M, M, A]`` (``i`` acting agent, ``j``
    reward stream), each ``Q_j`` regressed on TD(λ) targets of agent ``j``'s own reward
    ``("next", group, "reward")[..., j, :]``, and

        A_i = Σ_j [Q_j(s, a) − Σ_b π_i(b) Q_j(s, (a^{-i}, b))].

    When every agent's reward is the team reward and ``Σ_j Q_j = Q`` this is exactly
    :class:`COMALoss`'s advantage. Arguments, keys and outputs are those of :class:`COMALoss`;
    the critic is e.g. :class:`~torchrl_prd.modules.COMAIndivCritic` and the reward must be
    per agent ``[*B, M, 1]``.

    Examples:
        >>> from torchrl_prd.modules.coma_critic import COMAIndivCritic
        >>> loss = COMAIndivLoss(actor, COMAIndivCritic(n_agents=M, n_actions=A,
        ...                                             observation_dim=O))
        >>> out = loss(data)  # the same data as in COMALoss's example
    """

    _individual = True
