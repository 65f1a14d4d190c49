r"""What the credit-assignment losses of this package share (PRD, COMA, COMA-indiv).

Each loss trains one policy per agent with a policy gradient

.. math::

    g_i = \sum_t \nabla_\theta \log \pi_i(a_t^{(i)} | s_t)\, A_i(s_t, a_t)

and fits a critic from which it builds agent i's advantage :math:`A_i`. The losses differ only
in that critic and in how :math:`A_i` comes out of it (PRD: gated pairwise GAE; COMA: a
counterfactual baseline). :class:`CreditAssignmentLoss` owns everything else, once:

- the options every loss takes and their checks (``entropy_coeff``, ``critic_coeff``,
  ``loss_critic_type``, ``group``, ``reduction``; ``gamma=`` in a constructor raises);
- input validation before any network runs: missing keys, agent count, action format, reward
  shape, NaN or infinite observations, actions and rewards (each named with its key and index);
- the policy's input to the critic at ``s_t`` and ``s_{t+1}``, written (detached) under
  ``probs``: its probabilities, or for a continuous policy its expected action;
- the action space (:mod:`~torchrl_prd.modules.action_spaces`), read once from the actor:
  how actions are checked and scored (log-probs of multi-dim actions sum over the action dims)
  and how the entropy is computed (in closed form where the distribution has one, else a
  sampled estimate, as in TorchRL's ``ClipPPOLoss``);
- the value estimator: ``make_value_estimator`` and the forwarding of the loss's keys;
- ``in_keys``, ``out_keys``, the actor's terms and the reduction.

The actor minimises :math:`-\log \pi_i(a_i)\, A_i` with :math:`A_i` detached, plus the entropy
bonus :math:`-c_H\, H(\pi_i)`; the critic's own loss is scaled by :math:`c_V`. Every ``loss_*``
term is reduced over all its entries (batch, agents, streams) by TorchRL's ``_reduce_loss``,
which honours masks. As in TorchRL's losses, ``reduction=None`` (the default) means ``"mean"``;
``"sum"`` and ``"none"`` are the alternatives, ``"none"`` keeping the per-agent ``[*B, M, 1]``
actor terms and the critic's own layout.

A new credit-assignment loss subclasses :class:`CreditAssignmentLoss` and writes only what is
new: its ``_AcceptedKeys`` (extending this class's), its value estimator's name, and
:meth:`~CreditAssignmentLoss._advantage_and_critic_loss`.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch, ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import dispatch_value_estimator

from torchrl_prd.modules.action_spaces import action_space_of
from torchrl_prd.objectives.trajectory import continues, shift_to_next, time_dim_of
from torchrl_prd.objectives.utils import check_finite, get_checked, group_keys

__all__ = ["CreditAssignmentLoss", "LOSS_CRITIC_TYPES", "REDUCTIONS"]

LOSS_CRITIC_TYPES = ("smooth_l1", "l2", "l1")
REDUCTIONS = ("mean", "sum", "none")


class CreditAssignmentLoss(LossModule):
    """Base class of the multi-agent actor-critic losses (module docstring).

    Subclasses set ``default_value_estimator`` and ``SUPPORTED_VALUE_ESTIMATORS``, extend
    ``_AcceptedKeys`` with their critic's keys and implement
    :meth:`_advantage_and_critic_loss`. Optional hooks: :meth:`_diagnostic_keys` (their extra
    scalar outputs), :meth:`_policy_gain` (e.g. PPO clipping), :meth:`_extra_in_keys`, and
    the class attributes ``_estimator_key_renames`` (estimator key name -> loss key name where
    they differ) and ``_accepts_team_reward`` (a root ``[*B, 1]`` reward may stand in for the
    per-agent one).

    Args:
        actor_network (ProbabilisticTensorDictSequential): a policy writing
            ``(group, "action")``, e.g. a :class:`~torchrl.modules.ProbabilisticActor` with
            ``torch.distributions.Categorical``, or (where the loss supports it) a continuous
            one such as ``TanhNormal``; its ``distribution_class`` fixes the action space.
        critic_network (TensorDictModule): the loss's critic. If it has a
            ``continuous_actions`` attribute (:class:`~torchrl_prd.PRDCritic`), it must agree
            with the actor.

    Keyword Args:
        entropy_coeff (float): entropy bonus weight :math:`c_H`, schedulable.
        critic_coeff (float): critic loss weight :math:`c_V`, schedulable.
        loss_critic_type (str): one of :data:`LOSS_CRITIC_TYPES`.
        target_critic (bool): keep a target copy of the critic
            (``target_critic_network_params``), moved by TorchRL's target updaters.
        group (str): the agents' group key: every default ``("agents", ...)`` key moves to
            ``(group, ...)``.
        reduction (str, optional): one of :data:`REDUCTIONS`; ``None`` means ``"mean"``.
        samples_mc_entropy (int): samples of the entropy estimate of a continuous policy
            without a closed-form entropy (e.g. ``TanhNormal``). Defaults to 1.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys every credit-assignment loss reads or writes (``group`` replaces ``"agents"``).

        Attributes:
            observation (NestedKey): per-agent observations ``[*B, M, obs]``, validated (agent
                count, finite values). Defaults to ``("agents", "observation")``.
            action (NestedKey): the actions taken, categorical ``[*B, M]`` or one-hot
                ``[*B, M, A]``, or continuous vectors ``[*B, M, D]``. Defaults to the actor's
                sample key, ``("agents", "action")``.
            probs (NestedKey): where the loss writes the policy's probabilities ``[*B, M, A]``,
                or a continuous policy's expected actions ``[*B, M, D]`` (detached), at the
                root and under ``"next"``, for the critic and the estimator.
                Defaults to ``("agents", "probs")``.
            reward (NestedKey): rewards, read under ``"next"``, per agent ``[*B, M, 1]``.
                Defaults to ``("agents", "reward")``.
            done (NestedKey): root done flag ``[*B, 1]``, read under ``"next"``.
                Defaults to ``"done"``.
            terminated (NestedKey): root terminated flag ``[*B, 1]``, read under ``"next"``.
                Defaults to ``"terminated"``.
            advantage (NestedKey): the estimator's advantage; used as given if present.
                Defaults to ``("agents", "advantage")``.
            value_target (NestedKey): the critic's regression target; used as given if
                present. Defaults to ``("agents", "value_target")``.
        """

        observation: NestedKey = ("agents", "observation")
        action: NestedKey = ("agents", "action")
        probs: NestedKey = ("agents", "probs")
        reward: NestedKey = ("agents", "reward")
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        advantage: NestedKey = ("agents", "advantage")
        value_target: NestedKey = ("agents", "value_target")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _schedulable_buffers = frozenset({"entropy_coeff", "critic_coeff"})
    _estimator_key_renames: dict[str, str] = {}
    _accepts_team_reward = False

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
        entropy_coeff: float,
        critic_coeff: float,
        loss_critic_type: str,
        target_critic: bool,
        group: str,
        reduction: str | None,
        samples_mc_entropy: int = 1,
        **kwargs,
    ):
        self._reject_arguments(kwargs)
        action_space = action_space_of(actor_network, samples_mc_entropy=samples_mc_entropy)
        self._check_critic_action_space(critic_network, action_space)
        if loss_critic_type not in LOSS_CRITIC_TYPES:
            raise ValueError(
                f"loss_critic_type must be one of {LOSS_CRITIC_TYPES}, got {loss_critic_type!r}"
            )
        reduction = "mean" if reduction is None else reduction
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS} or None, got {reduction!r}")
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(
            critic_network, "critic_network", create_target_params=target_critic
        )
        self.register_coeff_buffer("entropy_coeff", float(entropy_coeff))
        self.register_coeff_buffer("critic_coeff", float(critic_coeff))
        self.loss_critic_type = loss_critic_type
        self.action_space = action_space
        self.target_critic = target_critic
        self.reduction = reduction
        self.group = group
        self.n_agents = getattr(critic_network, "n_agents", None)
        self._in_keys = None
        if group != "agents":
            self.set_keys(**group_keys(self.default_keys, group))
        # like PPO: the action key is the one the actor samples into
        sample_keys = getattr(self.actor_network, "dist_sample_keys", None)
        if sample_keys:
            self.set_keys(action=sample_keys[0])

    def _reject_arguments(self, kwargs: dict) -> None:
        name = type(self).__name__
        if {"gamma", "lmbda"} & set(kwargs):
            raise TypeError(
                f"{name} takes no gamma/lmbda: set them with loss.make_value_estimator("
                f"{self.default_value_estimator!r}, gamma=..., lmbda=...)"
            )
        for old in ("entropy_coef", "critic_coef"):
            if old in kwargs:
                raise TypeError(f"{name}: {old!r} is not accepted; use {old + 'f'!r} instead")
        if kwargs:
            raise TypeError(f"{name} got unexpected keyword arguments {sorted(kwargs)}")

    def _check_critic_action_space(self, critic_network, action_space) -> None:
        critic_continuous = getattr(critic_network, "continuous_actions", None)
        if critic_continuous is None or critic_continuous == action_space.continuous:
            return
        kinds = {True: "continuous", False: "categorical"}
        raise ValueError(
            f"{type(self).__name__}: the actor's policy is {kinds[action_space.continuous]} but "
            f"the critic was built for {kinds[critic_continuous]} actions; build it with "
            f"continuous_actions={action_space.continuous}"
        )

    # -- keys and value estimator ------------------------------------------------------------

    def _estimator_keys(self) -> dict[str, NestedKey]:
        """The loss's keys under the estimator's names, for every key the estimator accepts."""
        loss_keys = vars(self.tensor_keys)
        accepted = self._value_estimator._AcceptedKeys.__dataclass_fields__
        renames = {name: self._estimator_key_renames.get(name, name) for name in accepted}
        return {name: loss_keys[own] for name, own in renames.items() if own in loss_keys}

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if getattr(self, "_value_estimator", None) is not None:
            self._value_estimator.set_keys(**self._estimator_keys())
        self._in_keys = None

    def make_value_estimator(self, value_type=None, **hyperparams):
        """Build the value estimator (``default_value_estimator`` if ``value_type`` is None).

        Its hyperparameters (``gamma``, ``lmbda``, ...) are set here, never in the constructor;
        the loss's keys are forwarded to it, now and on every later ``set_keys``.
        """
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        dispatch_value_estimator(
            self, value_type, supported=self.SUPPORTED_VALUE_ESTIMATORS, **hp
        )
        self._forward_value_estimator_keys()
        return self

    def _network_inputs(self) -> list[NestedKey]:
        """What the actor and critic read from the data (not what the loss writes for them)."""
        keys = self.tensor_keys
        written = {unravel_key(keys.probs), unravel_key(keys.action)}
        inputs = [*self.actor_network.in_keys, *self.critic_network.in_keys]
        return [k for k in dict.fromkeys(map(unravel_key, inputs)) if k not in written]

    def _extra_in_keys(self) -> list[NestedKey]:
        """Inputs a subclass reads beyond the shared ones (e.g. log-probs for PPO clipping)."""
        return []

    @property
    def in_keys(self):
        if getattr(self, "_in_keys", None) is None:
            k = self.tensor_keys
            root = [*self._network_inputs(), k.observation, k.action]
            next_step = [*self._network_inputs(), k.observation, k.reward, k.done, k.terminated]
            keys = [*root, *(("next", key) for key in next_step), *self._extra_in_keys()]
            self._in_keys = list(dict.fromkeys(map(unravel_key, keys)))
        return self._in_keys

    def _diagnostic_keys(self) -> list[str]:
        """The subclass's scalar outputs besides the shared ones."""
        return []

    @property
    def out_keys(self):
        shared = ["loss_objective", "loss_critic", "loss_entropy", "entropy"]
        return shared + ["explained_variance", *self._diagnostic_keys()]

    # -- input validation ----------------------------------------------------------------------

    def _check_observation(self, tensordict: TensorDictBase) -> int:
        """The number of agents M, after checking the observations' layout against the critic."""
        key = self.tensor_keys.observation
        obs = get_checked(tensordict, key, what="per-agent observations [*B, M, obs]")
        if obs.ndim < tensordict.batch_dims + 2:
            raise ValueError(
                f"{key!r} must be [*B, M, obs] with root batch {tuple(tensordict.batch_size)}, "
                f"got {tuple(obs.shape)}"
            )
        n_agents = obs.shape[tensordict.batch_dims]
        if self.n_agents is not None and n_agents != self.n_agents:
            raise ValueError(
                f"{key!r} holds {n_agents} agents but the critic was built for "
                f"n_agents={self.n_agents}"
            )
        return n_agents

    def _check_inputs(self, tensordict: TensorDictBase) -> None:
        """Named errors for missing, misshaped or non-finite inputs, before any network runs.

        The networks' inputs, the observations and the rewards are required; under ``"next"``
        the actor's inputs and the observations too (the actor runs there at episode ends),
        the critic's other inputs are checked where present, and so are the actions taken
        (continuous ones can be NaN). One ``isfinite`` pass per tensor.
        """
        keys = self.tensor_keys
        n_agents = self._check_observation(tensordict)
        next_td = get_checked(tensordict, "next", what="the next step's entries")
        required = [*map(unravel_key, self.actor_network.in_keys), unravel_key(keys.observation)]
        inputs = {}
        for key in dict.fromkeys([*self._network_inputs(), *required]):
            inputs[key] = get_checked(tensordict, key, what="an input of the actor or critic")
            if key in required:
                inputs[("next", key)] = get_checked(
                    next_td, key, what="an input of the actor or critic, under 'next'"
                )
            elif next_td.get(key, None) is not None:
                inputs[("next", key)] = next_td.get(key)
        action = tensordict.get(keys.action, None)  # a missing one is named where it is read
        if action is not None:
            inputs[unravel_key(keys.action)] = action
        reward_key = unravel_key(("next", keys.reward))
        reward = get_checked(tensordict, reward_key, what="rewards [*B, M, 1]")
        inputs[reward_key] = reward
        check_finite(inputs)
        self._check_reward_shape(reward, tensordict.batch_size, n_agents)

    def _check_reward_shape(
        self, reward: torch.Tensor, batch_size: torch.Size, n_agents: int
    ) -> None:
        per_agent = batch_size + (n_agents, 1)
        team = batch_size + (1,)
        if reward.shape == per_agent or (self._accepts_team_reward and reward.shape == team):
            return
        expected = f"per-agent rewards [*B, M, 1] = {tuple(per_agent)}"
        if self._accepts_team_reward:
            expected += f" or a root team reward [*B, 1] = {tuple(team)}"
        hint = ""
        if reward.shape == batch_size + (n_agents,):
            hint = "; the trailing reward dim is missing: add it with reward.unsqueeze(-1)"
        raise ValueError(
            f"{unravel_key(('next', self.tensor_keys.reward))!r} must hold {expected}, "
            f"got {tuple(reward.shape)}{hint}"
        )

    def _taken_action(
        self, tensordict: TensorDictBase, policy_input: torch.Tensor
    ) -> torch.Tensor:
        """The actions taken, checked against the policy input's ``[*B, M, A or D]`` layout.

        Indices ``[*B, M]`` for a categorical policy (categorical or one-hot in the data), the
        action vectors ``[*B, M, D]`` for a continuous one.
        """
        key = self.tensor_keys.action
        action = get_checked(tensordict, key, what="the actions taken [*B, M]")
        return self.action_space.taken(
            action, policy_input.shape[-1], batch_shape=policy_input.shape[:-1], key=key
        )

    # -- the policy ------------------------------------------------------------------------------

    def _write_probs(self, tensordict: TensorDictBase):
        """Write the policy input (detached) at ``s_t`` and ``s_{t+1}`` under ``probs``.

        The policy input is π itself for a categorical policy, ``E_π[a]`` for a continuous one
        (:meth:`ActionSpace.policy_input`). Returns the policy at ``s_t``.
        ``π(s_{t+1})`` is row t+1's policy wherever the trajectory continues, so the actor
        only runs on the next observations at episode ends and the batch's edge.
        """
        keys = self.tensor_keys
        policy_input = self.action_space.policy_input
        with self.actor_network_params.to_module(self.actor_network):
            dist = self.actor_network.get_dist(tensordict)
            probs = policy_input(dist).detach()
            if probs.shape[:-2] != tensordict.batch_size:
                raise ValueError(
                    f"the actor's {self.action_space.policy_input_name} must be [*B, M, n] with "
                    f"*B = {tuple(tensordict.batch_size)}, got {tuple(probs.shape)}"
                )
            done = get_checked(tensordict, ("next", keys.done), what="done flags [*B, 1]")
            time_dim = time_dim_of(tensordict)
            boundary = ~continues(done, time_dim)
            next_probs = shift_to_next(probs, time_dim).clone()
            with torch.no_grad():
                boundary_td = tensordict.get("next")[boundary]
                next_probs[boundary] = policy_input(self.actor_network.get_dist(boundary_td))
        tensordict.set(keys.probs, probs)
        tensordict.set(unravel_key(("next", keys.probs)), next_probs)
        return dist

    def _policy_gain(
        self, log_prob: torch.Tensor, advantage: torch.Tensor, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The per-agent term the actor maximises, ``log π_i(a_i) A_i``, and its diagnostics."""
        return log_prob * advantage, {}

    def _actor_terms(self, dist, action, advantage, tensordict) -> dict[str, torch.Tensor]:
        """Unreduced ``loss_objective`` and ``loss_entropy`` ``[*B, M, 1]``, and ``entropy``."""
        log_prob = self.action_space.log_prob(dist, action).unsqueeze(-1)
        if advantage.shape != log_prob.shape:
            raise ValueError(
                f"agent advantages must be [*B, M, 1] = {tuple(log_prob.shape)}, "
                f"got {tuple(advantage.shape)}"
            )
        gain, diagnostics = self._policy_gain(log_prob, advantage.detach(), tensordict)
        entropy = self.action_space.entropy(dist, log_prob.shape[:-1]).unsqueeze(-1)
        return {
            "loss_objective": -gain,
            "loss_entropy": -self.entropy_coeff * entropy,
            "entropy": entropy.detach().mean(),
            **diagnostics,
        }

    def _reduced(self, terms: dict[str, torch.Tensor], tensordict: TensorDictBase) -> TensorDict:
        return TensorDict(
            {
                name: self._reduce_loss(value, tensordict) if name.startswith("loss_") else value
                for name, value in terms.items()
            },
            batch_size=[],
        )

    def actor_loss(self, tensordict: TensorDictBase, advantage: torch.Tensor) -> TensorDictBase:
        """The actor's terms for a given advantage ``A_i`` ``[*B, M, 1]``, reduced as in forward.

        ``loss_objective``, ``loss_entropy`` and ``entropy`` (plus the subclass's policy
        diagnostics); the critic is not run. Used to compare credit assignments on the same
        data and parameters (e.g. :mod:`torchrl_prd.analysis.grad_variance`).
        """
        with self.actor_network_params.to_module(self.actor_network):
            dist = self.actor_network.get_dist(tensordict)
        action = self._taken_action(tensordict, self.action_space.policy_input(dist))
        return self._reduced(self._actor_terms(dist, action, advantage, tensordict), tensordict)

    # -- what each loss writes -------------------------------------------------------------------

    @abc.abstractmethod
    def _advantage_and_critic_loss(
        self, tensordict: TensorDictBase, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Agent advantages, the critic's loss and diagnostics on validated data.

        ``tensordict`` holds the policy's probabilities under ``probs`` (root and ``"next"``);
        ``action`` is the actions taken as indices ``[*B, M]``. Returns the advantage
        ``A_i`` ``[*B, M, 1]`` (detached by the caller), the critic's loss unreduced and
        already weighted by ``critic_coeff``, and the scalar diagnostics:
        ``explained_variance`` and those of :meth:`_diagnostic_keys`.
        """

    @torch.no_grad()
    def with_policy_inputs(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A shallow copy of ``tensordict``, validated, with the current policy's input to the
        critic written under ``probs`` (root and ``"next"``), for :meth:`critic_loss`.

        Several critic-only steps on parts of one batch (the actor fixed) then share one
        actor pass instead of running it on every part.
        """
        tensordict = tensordict.clone(False)
        self._check_inputs(tensordict)
        self._write_probs(tensordict)
        return tensordict

    def critic_loss(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_critic`` (reduced as in :meth:`forward`) and ``explained_variance``, from the
        critic alone, on data from :meth:`with_policy_inputs` (or a part of it).

        The critic's targets are recomputed with its current parameters (unless ``tensordict``
        carries them); the actor does not run, so only the critic's parameters get gradients.
        """
        probs = get_checked(
            tensordict, self.tensor_keys.probs,
            what="the policy's input to the critic (prepare the data with with_policy_inputs)",
        )
        tensordict = tensordict.clone(False)
        action = self._taken_action(tensordict, probs)
        loss_critic, explained = self._critic_only_loss(tensordict, action)
        terms = {"loss_critic": loss_critic, "explained_variance": explained}
        return self._reduced(terms, tensordict)

    def _critic_only_loss(
        self, tensordict: TensorDictBase, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The critic's loss (unreduced) and explained variance for :meth:`critic_loss`; a
        subclass whose advantage costs more than its critic loss skips the advantage here."""
        _, loss_critic, diagnostics = self._advantage_and_critic_loss(tensordict, action)
        return loss_critic, diagnostics["explained_variance"]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = tensordict.clone(False)  # never write into the caller's data
        self._check_inputs(tensordict)
        dist = self._write_probs(tensordict)
        action = self._taken_action(tensordict, tensordict.get(self.tensor_keys.probs))
        advantage, loss_critic, diagnostics = self._advantage_and_critic_loss(tensordict, action)
        terms = self._actor_terms(dist, action, advantage, tensordict)
        terms["loss_critic"] = loss_critic
        td_out = self._reduced({**terms, **diagnostics}, tensordict)
        self._clear_weakrefs(
            tensordict, td_out, "actor_network_params", "critic_network_params",
            "target_critic_network_params",
        )
        return td_out
